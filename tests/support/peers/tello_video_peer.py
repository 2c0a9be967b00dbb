"""A Tello video peer: streams a real H.264 clip over UDP the way the drone does.

The clip is encoded here with the library the driver decodes with (PyAV's
``libx264``): Annex-B access units (SPS and PPS before each IDR frame, no
B frames, ``tune=zerolatency``), each cut into datagrams of 1460 bytes with
a shorter last one, sent to ``(host, port)`` at ``fps`` (see
:mod:`drivers.vehicles.tello_video`). :meth:`TelloVideoPeer.pause` stops the
stream (a lost video link) and :meth:`TelloVideoPeer.resume` carries on
from the next frame, as a drone whose packets were lost in the air does.

Every frame's send time is logged (:attr:`TelloVideoPeer.sent`:
``(time.monotonic() after its last datagram, clip index)``).
"""

from __future__ import annotations

import fractions
import socket
import threading
import time

import numpy as np

from tests.support.peers.threaded import ThreadedPeer

#: Payload bytes of a full datagram (as the Tello sends).
DATAGRAM_SIZE = 1460


def clip_frames(n: int, width: int = 320, height: int = 240, seed: int = 0) -> list[np.ndarray]:
    """``n`` RGB uint8 frames: a grey random texture panning, a blue ramp, a moving square.

    The texture gives the encoder real work (no flat picture); each frame
    differs from the next, so a frame mix-up shows in the PSNR.
    """
    rng = np.random.default_rng(seed)
    tile = rng.integers(0, 256, size=(height // 8 + 1, width // 8 + 2, 1), dtype=np.uint8)
    texture = np.repeat(np.repeat(tile, 8, axis=0), 8, axis=1).repeat(3, axis=2)  # grey 8x8 blocks
    yy, xx = np.mgrid[0:height, 0:width]
    out = []
    for k in range(n):
        shift = (2 * k) % 8
        img = texture[:height, shift:shift + width].copy()
        img[..., 2] = (img[..., 2] // 2 + (xx + yy + 6 * k) % 128).astype(np.uint8)
        s = max(8, height // 6)
        x0 = (7 * k) % (width - s)
        y0 = (3 * k) % (height - s)
        img[y0:y0 + s, x0:x0 + s] = (255, 255, 255)
        out.append(img)
    return out


def encode_clip(frames: list[np.ndarray], fps: int = 30, gop: int | None = None,
                bit_rate: int | None = None, crf: int = 18) -> list[bytes]:
    """Encode RGB frames with PyAV's ``libx264``: one Annex-B access unit per frame, in order.

    ``gop`` frames between IDR frames (default ``fps``: one a second);
    ``bit_rate`` [bit/s] (default: x264's constant quality ``crf``).
    """
    import av

    h, w = frames[0].shape[:2]
    enc = av.CodecContext.create("libx264", "w")
    enc.width, enc.height, enc.pix_fmt = w, h, "yuv420p"
    enc.framerate = fractions.Fraction(fps, 1)
    enc.time_base = fractions.Fraction(1, fps)
    enc.gop_size = gop if gop is not None else fps
    enc.max_b_frames = 0
    opts = {"preset": "ultrafast", "tune": "zerolatency"}   # SPS/PPS at each IDR (no global)
    if bit_rate is not None:
        enc.bit_rate = bit_rate
    else:
        opts["crf"] = str(crf)
    enc.options = opts
    units = []
    for k, img in enumerate(frames):
        f = av.VideoFrame.from_ndarray(np.ascontiguousarray(img), format="rgb24")
        f.pts = k
        units.extend(bytes(p) for p in enc.encode(f))
    units.extend(bytes(p) for p in enc.encode(None))
    if len(units) != len(frames):
        raise RuntimeError(f"expected one access unit per frame, got {len(units)} for "
                           f"{len(frames)} frames")
    return units


def datagrams(unit: bytes, size: int = DATAGRAM_SIZE) -> list[bytes]:
    """One access unit cut as the Tello cuts it: full datagrams, then a shorter last one.

    (A unit of a multiple of ``size`` bytes ends on a full datagram; the
    receiver's parser then ends that frame when the next one starts.)
    """
    return [unit[i:i + size] for i in range(0, len(unit), size)]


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
