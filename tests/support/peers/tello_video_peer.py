"""A Tello video peer: streams a real H.264 clip over UDP the way the drone does.

The clip is encoded in the test with the library the driver decodes with
(PyAV's ``libx264``, :mod:`drivers.vehicles.tello_video_clip`): Annex-B
access units, each cut into datagrams of 1460 bytes with a shorter last
one, sent to ``(host, port)`` at ``fps`` (see
:mod:`drivers.vehicles.tello_video`). :meth:`TelloVideoPeer.pause` stops the
stream (a lost video link) and :meth:`TelloVideoPeer.resume` carries on
from the next frame, as a drone whose packets were lost in the air does.

Every frame's send time is logged (:attr:`TelloVideoPeer.sent`:
``(time.monotonic() after its last datagram, clip index)``).
"""

from __future__ import annotations

import socket
import threading
import time

from drivers.vehicles.tello_video_clip import clip_frames, datagrams, encode_clip
from tests.support.peers.threaded import ThreadedPeer

__all__ = ["TelloVideoPeer", "clip_frames", "datagrams", "encode_clip"]


class TelloVideoPeer(ThreadedPeer):
    """Streams encoded access units to ``(host, port)`` at ``fps`` from its own thread.

    Parameters
    ----------
    units
        Access units (:func:`encode_clip`).
    port
        The receiver's port.
    host
        The receiver's address.
    fps
        Frames per second.
    loop
        Start the clip over at its end (its first unit is an IDR frame);
        otherwise stop after the last unit (:attr:`done` is set).
    drop
        Datagram indexes (counted over the whole stream) not sent: lost in the air.
    """

    def __init__(self, units: list[bytes], port: int, host: str = "127.0.0.1",
                 fps: float = 30.0, loop: bool = True, drop: frozenset[int] = frozenset()) -> None:
        self.units = [datagrams(u) for u in units]
        self.target = (host, port)
        self.period_s = 1.0 / fps
        self.loop = loop
        self.drop = frozenset(drop)
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sent: list[tuple[float, int]] = []
        self.datagrams_sent = 0
        self.done = threading.Event()
        self._playing = threading.Event()
        self._playing.set()
        super().__init__("tello-video-peer")

    def pause(self) -> None:
        """Stop sending (the video link is lost)."""
        self._playing.clear()

    def resume(self) -> None:
        """Send again, from the next frame of the clip."""
        self._playing.set()

    def _close(self) -> None:
        self.sock.close()

    def _run(self) -> None:
        k = 0
        n_dgram = 0
        next_t = time.monotonic()
        while not self._stop.is_set():
            if not self._playing.is_set():
                self._stop.wait(0.01)
                next_t = time.monotonic()
                continue
            i = k % len(self.units)
            if k >= len(self.units) and not self.loop:
                self.done.set()
                return
            for d in self.units[i]:
                if n_dgram not in self.drop:
                    try:
                        self.sock.sendto(d, self.target)
                    except OSError:
                        pass
                    self.datagrams_sent += 1
                n_dgram += 1
            self.sent.append((time.monotonic(), i))
            k += 1
            next_t += self.period_s
            self._stop.wait(max(0.0, next_t - time.monotonic()))
