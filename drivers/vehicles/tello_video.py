"""The Tello's video: H.264 over UDP, decoded with PyAV, published as ``image/<camera>``.

Wire format
-----------
After the SDK command ``streamon`` (answered ``ok``) the Tello sends its
camera as a raw H.264 elementary stream (Annex B: NAL units behind
``00 00 00 01`` start codes, SPS and PPS before each IDR frame, no
container, no timestamps) to UDP port ``11111`` of the host that sent
``command``: 960×720 at 30 frames/s (SDK 2.0 / 3.0), each frame cut into
datagrams of :data:`DATAGRAM_SIZE` (1460) bytes, the last one shorter.
``streamoff`` stops it.

Decoding
--------
PyAV (the FFmpeg bindings; its wheels bundle FFmpeg's libraries, extra
``tello``): FFmpeg's H.264 parser (``CodecContext.parse``) cuts the byte
stream into frames wherever the datagrams split it, and FFmpeg's ``h264``
decoder (``CodecContext.decode``) turns each into an RGB array. The parser
alone can only end a frame when the next one begins, one frame period
(33 ms) late; the Tello's own framing says it sooner, so with
``frame_end_datagram`` (default) a datagram shorter than
:data:`DATAGRAM_SIZE` ends the frame at once (a parser flush). Slice
threads only: frame threads would hold back a frame per thread. A frame
that does not decode (lost datagrams, a stream joined between two IDR
frames) is counted (``decode_errors``), never raised.

Address form
------------
``(ip, port)`` where the video datagrams arrive: ``("0.0.0.0", 11111)`` by
default (the Tello sends there; it is not configurable on the drone in SDK
2.0), ``("127.0.0.1", PORT)`` against a peer. One :class:`TelloVideoReceiver`
owns its socket and its thread.

On the bus (:class:`TelloVideoFeed`, part of ``lfh run tello --video``)
----------------------------------------------------------------------
Each decoded frame is published at once (so at the stream rate) as a
``sensor_msgs/Image`` ``rgb8`` on ``lfh/<robot>/image/<camera>`` (camera
``rgb`` by default, the simulator's colour camera name), stamped with the
wall time at which its last datagram arrived (the stream has no
timestamps); the recorder records it like any image and ``lfh annotate``
shows it. ``scale`` < 1 publishes smaller frames (960×720 rgb8 is 2 MB a
frame, 62 MB/s at 30 frames/s).

Failsafe: no frame for ``timeout_s`` (or none ``first_frame_s`` after the
start: the stream decodes from its next IDR frame) → counter
``fault/video_lost`` (once per loss), status WARN ``"no video from the
Tello for X s; ..."``, ``streamon`` sent again every ``streamon_retry_s``
(on a thread of its own); the node keeps flying and forwarding commands.
Frames that come back clear the warning (``"video back"`` in the log).
"""

from __future__ import annotations

import logging
import math
import selectors
import socket
import threading
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from bridge import messages as M
from bridge.keys import Keys
from bridge.nodes.base import Node, RateMeter
from drivers.errors import CommandRejected, DriverTimeout, MissingExtra
from lfh_casadi.checks import require_positive
from lfh_casadi.errors import ValidationError

if TYPE_CHECKING:
    from drivers.vehicles.tello import TelloClient

log = logging.getLogger(__name__)

#: UDP port the Tello sends its video to.
VIDEO_PORT = 11111
#: Payload bytes of a full video datagram; a shorter one ends a frame.
DATAGRAM_SIZE = 1460
#: Largest datagram read [bytes].
MAX_DATAGRAM = 65536
#: Receive buffer asked of the kernel [bytes] (an IDR frame is tens of datagrams).
RCVBUF_BYTES = 4 * 1024 * 1024


def import_av() -> Any:
    """Return the ``av`` module (PyAV), or raise :class:`MissingExtra` naming the extra."""
    try:
        import av
    except ImportError as exc:
        raise MissingExtra("av", "tello") from exc
    return av


# ---------------------------------------------------------------- decoder


class H264Decoder:
    """A raw H.264 Annex-B byte stream → RGB frames, fed datagram by datagram (no I/O).

    Parameters
    ----------
    frame_end_datagram
        A datagram shorter than ``datagram_size`` ends a frame (the Tello's
        framing): the frame is decoded at once instead of when the next one
        starts.
    datagram_size
        Size of a full datagram [bytes].
    scale
        Output size relative to the stream's (1: as sent); rounded to even pixels.

    Attributes
    ----------
    frames, decode_errors
        Frames decoded; packets the decoder refused.
    """

    def __init__(self, frame_end_datagram: bool = True, datagram_size: int = DATAGRAM_SIZE,
                 scale: float = 1.0) -> None:
        av = import_av()
        if isinstance(datagram_size, bool) or not isinstance(datagram_size, int) or \
                datagram_size < 1:
            raise ValidationError("datagram_size", f"expected an int >= 1, got {datagram_size!r}")
        if not (isinstance(scale, (int, float)) and math.isfinite(scale) and 0 < scale <= 1):
            raise ValidationError("scale", f"expected a number in (0, 1], got {scale!r}")
        self.frame_end_datagram = bool(frame_end_datagram)
        self.datagram_size = datagram_size
        self.scale = float(scale)
        self._codec = av.CodecContext.create("h264", "r")
        self._codec.thread_type = "SLICE"   # frame threads delay every frame by one per thread
        self._error = av.FFmpegError
        self.frames = 0
        self.decode_errors = 0

    def feed(self, data: bytes) -> list[np.ndarray]:
        """Take one datagram; return the (H, W, 3) uint8 RGB frames it completes."""
        if not data:
            return []
        packets = list(self._codec.parse(data))
        if self.frame_end_datagram and len(data) < self.datagram_size:
            packets += self._codec.parse(None)    # the frame ends here: flush the parser
        return self._decode(packets)

    def flush(self) -> list[np.ndarray]:
        """End of stream: return the frames still held (the decoder takes no more after)."""
        out = self._decode(list(self._codec.parse(None)))
        return out + self._decode([None])

    def _decode(self, packets: list[Any]) -> list[np.ndarray]:
        out = []
        for packet in packets:
            try:
                frames = self._codec.decode(packet)
            except self._error as exc:
                self.decode_errors += 1
                log.debug("tello video: a packet does not decode: %s", exc)
                continue
            for frame in frames:
                out.append(self._pixels(frame))
        self.frames += len(out)
        return out

    def _pixels(self, frame: Any) -> np.ndarray:
        if self.scale == 1.0:
            return frame.to_ndarray(format="rgb24")
        w = max(2, 2 * round(frame.width * self.scale / 2))
        h = max(2, 2 * round(frame.height * self.scale / 2))
        return frame.to_ndarray(format="rgb24", width=w, height=h,
                                interpolation="AREA")   # area: no aliasing when shrinking


# ---------------------------------------------------------------- receiver


@dataclass(frozen=True, eq=False)
class DecodedFrame:
    """One decoded video frame.

    Attributes
    ----------
    pixels
        (H, W, 3) uint8 RGB.
    t_received
        ``time.monotonic()`` when its last datagram arrived [s].
    stamp_ns
        ``time.time_ns()`` at the same instant (the bus stamp).
    seq
        Frames decoded before this one by the same receiver.
    """

    pixels: np.ndarray
    t_received: float
    stamp_ns: int
    seq: int


class TelloVideoReceiver:
    """Receives the Tello's video datagrams and decodes them on a thread of its own.

    Parameters
    ----------
    address
        Where to bind ``(ip, port)``; port 0 picks a free one (see :attr:`address`).
    on_frame
        Called as ``on_frame(frame)`` with each :class:`DecodedFrame`, on the
        receive thread (keep it short; an exception is logged and counted).
    frame_end_datagram, datagram_size, scale
        See :class:`H264Decoder`.
    rcvbuf_bytes
        Socket receive buffer asked for [bytes].

    Examples
    --------
    >>> with TelloVideoReceiver(("127.0.0.1", 11111), on_frame=print) as rx:  # doctest: +SKIP
    ...     time.sleep(5.0)
    ...     print(rx.stats())
    """

    def __init__(self, address: tuple[str, int] = ("0.0.0.0", VIDEO_PORT),
                 on_frame: Callable[[DecodedFrame], None] | None = None,
                 frame_end_datagram: bool = True, datagram_size: int = DATAGRAM_SIZE,
                 scale: float = 1.0, rcvbuf_bytes: int = RCVBUF_BYTES) -> None:
        self.address = _address("address", address)
        self.on_frame = on_frame
        self._decoder_args = (frame_end_datagram, datagram_size, scale)
        H264Decoder(*self._decoder_args)     # PyAV present and the arguments valid, now
        self.rcvbuf_bytes = int(rcvbuf_bytes)
        self._sock: socket.socket | None = None
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._lock = threading.Lock()
        self._latest: DecodedFrame | None = None
        self._decoder: H264Decoder | None = None
        self._counts = {"datagrams": 0, "bytes": 0, "frames": 0, "callback_errors": 0}

    def __repr__(self) -> str:
        return f"TelloVideoReceiver(address={self.address})"

    def start(self) -> None:
        """Bind the socket and start the receive thread (a new decoder each start)."""
        if self._thread is not None:
            return
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, self.rcvbuf_bytes)
            sock.bind(self.address)
        except OSError as exc:
            sock.close()
            raise OSError(exc.errno, f"cannot bind the Tello video socket {self.address}: "
                                     f"{exc.strerror}; is another Tello program running? "
                                     "pick another video address") from exc
        self._sock = sock
        self.address = sock.getsockname()
        self._decoder = H264Decoder(*self._decoder_args)
        self._stop.clear()
        self._thread = threading.Thread(target=self._receive, name="tello-video", daemon=True)
        self._thread.start()

    def stop(self, timeout_s: float = 1.0) -> None:
        """Stop the thread (bounded wait) and close the socket."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout_s)
            if self._thread.is_alive():
                log.warning("tello video thread did not stop within %.1f s", timeout_s)
            self._thread = None
        if self._sock is not None:
            self._sock.close()
            self._sock = None

    def __enter__(self) -> TelloVideoReceiver:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    @property
    def latest(self) -> DecodedFrame | None:
        """The newest decoded frame (None before the first)."""
        with self._lock:
            return self._latest

    def frame_age_s(self, now: float | None = None) -> float:
        """Seconds since the newest frame's last datagram (``inf`` before the first)."""
        latest = self.latest
        if latest is None:
            return math.inf
        return (time.monotonic() if now is None else now) - latest.t_received

    def stats(self) -> dict[str, int]:
        """Counters ``datagrams``, ``bytes``, ``frames``, ``decode_errors``, ``callback_errors``."""
        with self._lock:
            out = dict(self._counts)
        dec = self._decoder
        out["decode_errors"] = dec.decode_errors if dec is not None else 0
        return out

    def _receive(self) -> None:
        sock, dec = self._sock, self._decoder
        assert sock is not None and dec is not None   # set by start() before the thread
        sel = selectors.DefaultSelector()
        sel.register(sock, selectors.EVENT_READ)
        try:
            while not self._stop.is_set():
                if not sel.select(timeout=0.1):
                    continue
                try:
                    data = sock.recv(MAX_DATAGRAM)
                except OSError:
                    continue
                t, stamp = time.monotonic(), time.time_ns()
                try:
                    pixels = dec.feed(data)
                except Exception:  # noqa: BLE001 - the receive thread must keep running
                    dec.decode_errors += 1
                    log.exception("tello video: decoding a datagram failed")
                    pixels = []
                with self._lock:
                    self._counts["datagrams"] += 1
                    self._counts["bytes"] += len(data)
                for px in pixels:
                    self._deliver(px, t, stamp)
        finally:
            sel.close()

    def _deliver(self, pixels: np.ndarray, t: float, stamp: int) -> None:
        with self._lock:
            frame = DecodedFrame(pixels, t, stamp, self._counts["frames"])
            self._counts["frames"] += 1
            self._latest = frame
        if self.on_frame is None:
            return
        try:
            self.on_frame(frame)
        except Exception:  # noqa: BLE001 - a callback must not kill the receive thread
            with self._lock:
                self._counts["callback_errors"] += 1
            log.exception("tello video: on_frame callback failed")


def _address(name: str, value: tuple[str, int]) -> tuple[str, int]:
    try:
        ip, port = value
    except (TypeError, ValueError):
        raise ValidationError(name, f"expected an (ip, port) pair, got {value!r}") from None
    if not isinstance(ip, str) or isinstance(port, bool) or not isinstance(port, int) or \
            not 0 <= port <= 65535:
        raise ValidationError(name, f"expected (ip str, port int in [0, 65535]), got {value!r}")
    return ip, port


# ---------------------------------------------------------------- on the bus


@dataclass(frozen=True)
class TelloVideoSettings:
    """Settings of the Tello video (``lfh run tello --video``; validated when built)."""

    #: where the video datagrams arrive (ip, port)
    address: tuple[str, int] = ("0.0.0.0", VIDEO_PORT)
    #: camera name: frames go to ``lfh/<robot>/image/<camera>``
    camera: str = "rgb"
    #: frame name of the images
    frame_id: str = "tello_camera"
    #: no frame for this long -> fault/video_lost, status WARN [s]
    timeout_s: float = 1.0
    #: the first frame may take this long after the start (a stream joined between
    #: two IDR frames decodes from the next one) [s]
    first_frame_s: float = 3.0
    #: while the video is lost, send ``streamon`` again this often [s]
    streamon_retry_s: float = 2.0
    #: published size relative to the stream's (0.5: 480x360 of 960x720)
    scale: float = 1.0
    #: a short datagram ends a frame (the Tello's framing; see H264Decoder)
    frame_end_datagram: bool = True

    def __post_init__(self) -> None:
        require_positive(self, "timeout_s", "first_frame_s", "streamon_retry_s", "scale")
        if self.scale > 1:
            raise ValidationError("scale", f"expected a number in (0, 1], got {self.scale!r}")
        _address("video.address", self.address)
        Keys("r").image(self.camera)       # a camera name the keys accept (raises naming it)
        if not isinstance(self.frame_id, str) or not self.frame_id:
            raise ValidationError("frame_id", f"expected a frame name, got {self.frame_id!r}")


class TelloVideoFeed:
    """The video part of the Tello node: ``streamon``, receiver, publisher, loss watch.

    The node calls :meth:`start` from its ``_declare``, :meth:`watch` from its
    ``_periodic``, :meth:`problem` from its ``_warning`` and :meth:`stop`
    from its ``_finish`` (see :class:`drivers.vehicles.tello_node.TelloNode`).

    Parameters
    ----------
    node
        The bus node (its ``keys``, ``counters``, ``rates`` and ``fault``).
    client
        The drone's command client (``streamon`` goes through it).
    settings
        Address, camera, timeouts, scale.
    """

    def __init__(self, node: Node, client: TelloClient, settings: TelloVideoSettings) -> None:
        self.node, self.client, self.settings = node, client, settings
        self.receiver = TelloVideoReceiver(settings.address, self._on_frame,
                                           settings.frame_end_datagram, scale=settings.scale)
        self.rate = RateMeter()
        node.rates["video"] = self.rate        # type: ignore[attr-defined]  # -> video_hz
        self._pub: Any = None
        self._started = math.inf
        self._lost = False
        self._next_streamon = math.inf
        self._streamon_thread: threading.Thread | None = None
        self._synced: dict[str, int] = {}
        #: the last image published
        self.last_image: Any = None

    def start(self, session: Any) -> None:
        """Declare the image publisher, start receiving, send ``streamon`` (a refusal: counted)."""
        self._pub = session.declare_publisher(self.node.keys.image(self.settings.camera).key)
        self.receiver.start()
        self._started = time.monotonic()
        self._streamon()
        self._next_streamon = time.monotonic() + self.settings.streamon_retry_s

    def stop(self) -> None:
        """Stop receiving (no ``streamoff``: the land on exit must not wait behind it)."""
        self.receiver.stop()
        self._pub = None

    def problem(self, now: float) -> str | None:
        """``"no video from the Tello for X s; ..."`` while the stream is lost, else None."""
        s = self.settings
        age = self.receiver.frame_age_s(now)
        if math.isinf(age):         # no frame yet: the first one has first_frame_s
            if now - self._started <= max(s.timeout_s, s.first_frame_s):
                return None
        elif age <= s.timeout_s:
            return None
        since = "ever" if math.isinf(age) else f"{age:.1f} s"
        return (f"no video from the Tello for {since}; streamon again every "
                f"{self.settings.streamon_retry_s:g} s")

    def watch(self, now: float) -> None:
        """On the node's thread: loss and recovery, ``streamon`` retries, the counters."""
        problem = self.problem(now)
        if problem is not None and not self._lost:
            self._lost = True
            self.node.fault("fault/video_lost", problem)
            self._next_streamon = now
        elif problem is None and self._lost:
            self._lost = False
            log.info("%s: video back", self.node.name)
        busy = self._streamon_thread is not None and self._streamon_thread.is_alive()
        if self._lost and now >= self._next_streamon and not busy:
            self._next_streamon = now + self.settings.streamon_retry_s
            self._streamon_thread = threading.Thread(target=self._streamon, args=(0,),
                                                     name="tello-streamon", daemon=True)
            self._streamon_thread.start()
        self._sync_counts(self.receiver.stats())

    def _streamon(self, retries: int | None = None) -> None:
        try:
            self.client.send("streamon", retries=retries)
            self.node.counters.add("video/streamon")
        except (DriverTimeout, CommandRejected, OSError, ValidationError) as exc:
            self.node.fault("fault/video_streamon", str(exc))

    def _sync_counts(self, stats: Mapping[str, int]) -> None:
        for key in ("datagrams", "frames", "decode_errors", "callback_errors"):
            n = stats.get(key, 0) - self._synced.get(key, 0)
            if n > 0:
                self.node.counters.add(f"video/{key}", n)
                self._synced[key] = stats[key]

    def _on_frame(self, frame: DecodedFrame) -> None:
        pub = self._pub
        if pub is None:
            return
        img = M.Image.from_array(frame.pixels, "rgb8", frame.stamp_ns, self.settings.frame_id)
        try:
            pub.put(M.encode(img))
        except Exception as exc:  # noqa: BLE001 - a closing session while stopping
            self.node.fault("fault/publish/image", str(exc))
            return
        self.last_image = img
        self.rate.tick()
