"""OptiTrack NatNet client: rigid-body poses from Motive over UDP (unicast).

Wire format
-----------
NatNet **3.1** bitstream (Motive 2.1+; set *Streaming > Bitstream Version*
to 3.1 if Motive offers newer), little endian. Every packet is
``uint16 message id, uint16 payload bytes, payload``; the length is checked
against the datagram. Messages used:

* ``NAT_CONNECT`` (0), client -> command port: an ``sSender`` payload
  (``char name[256]``, ``uint8 version[4]``, ``uint8 natnet_version[4]``);
* ``NAT_SERVERINFO`` (1), reply: ``sSender`` of the server, then (3.0+)
  ``uint64`` high-resolution clock [ticks/s], ``uint16`` data port,
  ``uint8`` is-multicast, ``uint8[4]`` multicast group;
* ``NAT_REQUEST_MODELDEF`` (4) / ``NAT_MODELDEF`` (5): ``int32`` count,
  then per data set an ``int32`` type; marker sets (0: name, marker names),
  rigid bodies (1: name, ``int32`` id, ``int32`` parent id, ``float32[3]``
  offset, ``int32`` n markers, ``float32[3n]`` positions, ``int32[n]``
  labels), skeletons (2: name, id, n bodies, bodies as in 1). Types after
  a 3 (force plate) are not needed and end the parse;
* ``NAT_FRAMEOFDATA`` (7), server -> our data port: frame number; marker
  sets; "other" markers; **rigid bodies** (``int32`` id, ``float32[3]``
  position [m], ``float32[4]`` quaternion ``qx qy qz qw``, ``float32`` mean
  marker error [m], ``int16`` params, bit 0 = tracking valid); skeletons;
  labeled markers; force plates; devices; timecode; ``float64`` timestamp
  [s]; three ``uint64`` high-resolution stamps (mid-exposure, received,
  transmit); ``int16`` params; an optional ``int32`` end-of-data tag;
* ``NAT_KEEPALIVE`` (10), client -> command port, once a second (a unicast
  server drops clients that stop sending it); ``NAT_DISCONNECT`` (9) on close.

Frames may also arrive on the command socket (Motive answers
``NAT_REQUEST_FRAMEOFDATA`` there); both sockets are read.

Address form
------------
``server=(host, command_port)`` (default ``127.0.0.1:1510``),
``local_ip`` (the interface Motive streams to, default ``127.0.0.1``) and
``data_port`` (default 1511, where our data socket binds). Unicast only;
multicast (``239.255.42.99``) is not used.

Units and frames: positions [m] and quaternions in Motive's frame as
streamed (y up by default); :mod:`drivers.mocap.node` converts them to the
bus world frame.
"""

from __future__ import annotations

import logging
import math
import select
import socket
import struct
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from drivers.errors import DriverTimeout, ProtocolError

log = logging.getLogger(__name__)

NAT_CONNECT = 0
NAT_SERVERINFO = 1
NAT_REQUEST = 2
NAT_RESPONSE = 3
NAT_REQUEST_MODELDEF = 4
NAT_MODELDEF = 5
NAT_REQUEST_FRAMEOFDATA = 6
NAT_FRAMEOFDATA = 7
NAT_MESSAGESTRING = 8
NAT_DISCONNECT = 9
NAT_KEEPALIVE = 10
NAT_UNRECOGNIZED_REQUEST = 100

#: NatNet bitstream version this client decodes.
NATNET_VERSION = (3, 1, 0, 0)
COMMAND_PORT = 1510
DATA_PORT = 1511
#: Largest datagram read.
MAX_PACKET = 65_535 + 4
#: ``char szName[MAX_NAMELENGTH]`` of ``sSender``.
MAX_NAMELENGTH = 256
_SENDER_LEN = MAX_NAMELENGTH + 8
_RIGID_BODY = struct.Struct("<i3f4ffh")            # 38 bytes
_LABELED_MARKER = struct.Struct("<i3ffhf")         # 26 bytes
_FRAME_TAIL = struct.Struct("<IIdQQQh")            # timecode, sub, timestamp, 3 stamps, params


# ---------------------------------------------------------------- decoded types


@dataclass(frozen=True)
class ServerInfo:
    """The ``NAT_SERVERINFO`` reply."""

    app_name: str
    app_version: tuple[int, int, int, int]
    natnet_version: tuple[int, int, int, int]
    clock_hz: int = 0
    data_port: int = 0
    multicast: bool = False
    multicast_group: str = ""


@dataclass(frozen=True, eq=False)
class RigidBodyData:
    """One rigid body of a frame, in Motive's frame.

    Attributes
    ----------
    id
        Streaming id.
    pos_m
        (3,) position [m].
    quat_xyzw
        (4,) orientation quaternion (x, y, z, w).
    mean_error_m
        Mean marker error [m].
    tracking_valid
        Params bit 0: the body was tracked in this frame.
    """

    id: int
    pos_m: np.ndarray
    quat_xyzw: np.ndarray
    mean_error_m: float
    tracking_valid: bool


@dataclass(frozen=True)
class FrameOfData:
    """A decoded ``NAT_FRAMEOFDATA`` (rigid bodies and timing; other data skipped)."""

    frame_number: int
    rigid_bodies: tuple[RigidBodyData, ...]
    timestamp_s: float
    stamp_exposure_ticks: int = 0
    stamp_transmit_ticks: int = 0
    params: int = 0


@dataclass(frozen=True)
class ModelDefs:
    """Names from ``NAT_MODELDEF``: rigid-body id -> name (skeleton bones included)."""

    rigid_bodies: dict[int, str] = field(default_factory=dict)
    marker_sets: tuple[str, ...] = ()
    complete: bool = True


# ---------------------------------------------------------------- decoding


class _Reader:
    """Bounds-checked little-endian reads of one payload."""

    def __init__(self, data: bytes | memoryview, what: str) -> None:
        self.data = memoryview(data)
        self.pos = 0
        self.what = what

    def remaining(self) -> int:
        return len(self.data) - self.pos

    def take(self, n: int) -> memoryview:
        if n < 0 or self.pos + n > len(self.data):
            raise ProtocolError(self.what, f"needs {n} more bytes at offset {self.pos}, "
                                           f"{self.remaining()} left of {len(self.data)}")
        out = self.data[self.pos:self.pos + n]
        self.pos += n
        return out

    def unpack(self, st: struct.Struct) -> tuple:
        return st.unpack(self.take(st.size))

    def i32(self) -> int:
        return int.from_bytes(self.take(4), "little", signed=True)

    def count(self, item_bytes: int, name: str) -> int:
        n = self.i32()
        if n < 0 or n * max(item_bytes, 1) > self.remaining():
            raise ProtocolError(self.what, f"{name} count {n} does not fit in the "
                                           f"{self.remaining()} bytes left")
        return n

    def cstring(self, max_len: int = MAX_NAMELENGTH) -> str:
        end = bytes(self.data[self.pos:self.pos + max_len + 1]).find(b"\0")
        if end < 0:
            raise ProtocolError(self.what, f"unterminated string at offset {self.pos}")
        s = bytes(self.take(end)).decode("utf-8", errors="replace")
        self.take(1)
        return s


def split_packet(packet: bytes) -> tuple[int, memoryview]:
    """``(message id, payload)`` of one datagram; raises ProtocolError on a bad length."""
    if len(packet) < 4:
        raise ProtocolError("NatNet packet", f"{len(packet)} bytes, shorter than the 4-byte "
                                             "header")
    msg_id, n = struct.unpack_from("<HH", packet)
    body = len(packet) - 4
    if n != body and n != (body & 0xFFFF):
        raise ProtocolError("NatNet packet", f"header says {n} payload bytes, datagram has "
                                             f"{body} (message {msg_id})")
    return msg_id, memoryview(packet)[4:]


def parse_server_info(payload: bytes | memoryview) -> ServerInfo:
    """Decode a ``NAT_SERVERINFO`` payload."""
    if len(payload) < _SENDER_LEN:
        raise ProtocolError("NAT_SERVERINFO", f"{len(payload)} bytes, expected >= {_SENDER_LEN}")
    raw = bytes(payload)
    name = raw[:MAX_NAMELENGTH].split(b"\0", 1)[0].decode("utf-8", errors="replace")
    ver = tuple(raw[MAX_NAMELENGTH:MAX_NAMELENGTH + 4])
    nn = tuple(raw[MAX_NAMELENGTH + 4:MAX_NAMELENGTH + 8])
    extra = raw[_SENDER_LEN:]
    if len(extra) >= 15:
        clock, port, mc = struct.unpack_from("<QHB", extra)
        group = ".".join(str(b) for b in extra[11:15])
        return ServerInfo(name, ver, nn, clock, port, bool(mc), group)  # type: ignore[arg-type]
    return ServerInfo(name, ver, nn)  # type: ignore[arg-type]


def _rigid_body_description(r: _Reader) -> tuple[int, str]:
    name = r.cstring()
    rb_id, _parent = r.i32(), r.i32()
    r.take(12)                                   # offset from parent
    n = r.count(16, "rigid-body marker")
    r.take(12 * n + 4 * n)                       # marker positions, required labels
    return rb_id, name


def parse_model_defs(payload: bytes | memoryview) -> ModelDefs:
    """Decode a ``NAT_MODELDEF`` payload (NatNet 3.x): rigid-body names by id."""
    r = _Reader(payload, "NAT_MODELDEF")
    n = r.count(4, "data set")
    bodies: dict[int, str] = {}
    sets: list[str] = []
    for _ in range(n):
        kind = r.i32()
        if kind == 0:                            # marker set
            sets.append(r.cstring())
            for _ in range(r.count(1, "marker name")):
                r.cstring()
        elif kind == 1:                          # rigid body
            rb_id, name = _rigid_body_description(r)
            bodies[rb_id] = name
        elif kind == 2:                          # skeleton: its bones are rigid bodies
            r.cstring()
            r.i32()
            for _ in range(r.count(4, "skeleton bone")):
                rb_id, name = _rigid_body_description(r)
                bodies.setdefault(rb_id, name)
        else:                                    # force plate, device, camera: no sizes in 3.x
            return ModelDefs(bodies, tuple(sets), complete=False)
    return ModelDefs(bodies, tuple(sets))


def _rigid_bodies(r: _Reader, n: int) -> list[RigidBodyData]:
    out = []
    for _ in range(n):
        rb_id, x, y, z, qx, qy, qz, qw, err, params = r.unpack(_RIGID_BODY)
        out.append(RigidBodyData(rb_id, np.array([x, y, z]), np.array([qx, qy, qz, qw]),
                                 float(err), bool(params & 0x01)))
    return out


def parse_frame(payload: bytes | memoryview) -> FrameOfData:
    """Decode a ``NAT_FRAMEOFDATA`` payload (NatNet 3.x); see the module docstring."""
    r = _Reader(payload, "NAT_FRAMEOFDATA")
    frame = r.i32()
    for _ in range(r.count(5, "marker set")):
        r.cstring()
        r.take(12 * r.count(12, "marker"))
    r.take(12 * r.count(12, "other marker"))
    bodies = _rigid_bodies(r, r.count(_RIGID_BODY.size, "rigid body"))
    for _ in range(r.count(8, "skeleton")):
        r.i32()
        bodies.extend(_rigid_bodies(r, r.count(_RIGID_BODY.size, "skeleton bone")))
    r.take(_LABELED_MARKER.size * r.count(_LABELED_MARKER.size, "labeled marker"))
    for what in ("force plate", "device"):
        for _ in range(r.count(8, what)):
            r.i32()
            for _ in range(r.count(4, f"{what} channel")):
                r.take(4 * r.count(4, f"{what} sample"))
    _tc, _sub, ts, exposure, _received, transmit, params = r.unpack(_FRAME_TAIL)
    if r.remaining() not in (0, 4):              # optional int32 end-of-data tag
        raise ProtocolError("NAT_FRAMEOFDATA", f"{r.remaining()} trailing bytes after the "
                                               "frame (expected 0 or a 4-byte tag); is the "
                                               "server streaming NatNet 3.x?")
    return FrameOfData(frame, tuple(bodies), float(ts), int(exposure), int(transmit),
                       int(params))


def pack_sender(name: str = "lfh", version: tuple[int, ...] = (0, 1, 0, 0),
                natnet_version: tuple[int, ...] = NATNET_VERSION) -> bytes:
    """An ``sSender`` payload (used by ``NAT_CONNECT``)."""
    raw = name.encode()[:MAX_NAMELENGTH - 1]
    return raw.ljust(MAX_NAMELENGTH, b"\0") + bytes(version) + bytes(natnet_version)


def pack_packet(msg_id: int, payload: bytes = b"") -> bytes:
    """One NatNet packet: header and payload."""
    return struct.pack("<HH", msg_id, len(payload)) + payload


# ---------------------------------------------------------------- client


class NatNetClient:
    """A unicast NatNet 3.x client owning its two UDP sockets and receiver thread.

    Parameters
    ----------
    server
        ``(host, command port)`` of Motive.
    local_ip
        Our address Motive streams to (binds both sockets).
    data_port
        Port our data socket binds (Motive sends frames there).
    on_frame
        ``on_frame(frame, rx_monotonic_s)``, called on the receiver thread.
    keepalive_s
        ``NAT_KEEPALIVE`` period [s].
    """

    def __init__(self, server: tuple[str, int] = ("127.0.0.1", COMMAND_PORT),
                 local_ip: str = "127.0.0.1", data_port: int = DATA_PORT,
                 on_frame: Callable[[FrameOfData, float], None] | None = None,
                 keepalive_s: float = 1.0) -> None:
        self.server = (str(server[0]), int(server[1]))
        self.local_ip = local_ip
        self.data_port = int(data_port)
        self.on_frame = on_frame
        self.keepalive_s = float(keepalive_s)
        self.server_info: ServerInfo | None = None
        self.model_defs = ModelDefs()
        self.counts: dict[str, int] = {"frames": 0, "malformed": 0, "other": 0,
                                       "callback_errors": 0}
        self.last_frame_number = -1
        self._cmd: socket.socket | None = None
        self._data: socket.socket | None = None
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._replies: dict[int, tuple[bytes, threading.Event]] = {}
        self._lock = threading.Lock()
        self._last_frame_rx = -math.inf
        self._warned: set[str] = set()

    @property
    def peer(self) -> str:
        """``host:port`` of the server's command port."""
        return f"{self.server[0]}:{self.server[1]}"

    def __enter__(self) -> NatNetClient:
        self.open()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def open(self) -> None:
        """Bind the command socket (any port) and the data socket; start the receiver."""
        if self._thread is not None:
            return
        cmd = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        data = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            cmd.bind((self.local_ip, 0))
            data.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            data.bind((self.local_ip, self.data_port))
            for s in (cmd, data):
                s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
        except OSError:
            cmd.close()
            data.close()
            raise
        self._cmd, self._data = cmd, data
        self._stop.clear()
        self._thread = threading.Thread(target=self._receive, name="lfh-natnet", daemon=True)
        self._thread.start()

    def close(self) -> None:
        """Send ``NAT_DISCONNECT`` (best effort), stop the receiver, close the sockets."""
        if self._cmd is not None:
            try:
                self._cmd.sendto(pack_packet(NAT_DISCONNECT), self.server)
            except OSError:
                pass
        self._stop.set()
        if self._thread is not None:
            self._thread.join(1.0)
            self._thread = None
        for s in (self._cmd, self._data):
            if s is not None:
                s.close()
        self._cmd = self._data = None

    # -------------------------------------------------------------- requests

    def _request(self, msg_id: int, payload: bytes, reply_id: int, what: str,
                 timeout_s: float, attempts: int = 3) -> bytes:
        if self._cmd is None:
            raise ProtocolError(what, "the client is not open")
        ev = threading.Event()
        with self._lock:
            self._replies[reply_id] = (b"", ev)
        try:
            for _ in range(attempts):
                self._cmd.sendto(pack_packet(msg_id, payload), self.server)
                if ev.wait(timeout_s / attempts):
                    with self._lock:
                        return self._replies[reply_id][0]
        finally:
            with self._lock:
                self._replies.pop(reply_id, None)
        raise DriverTimeout(what, timeout_s, self.peer)

    def connect(self, timeout_s: float = 2.0) -> ServerInfo:
        """``NAT_CONNECT`` -> ``NAT_SERVERINFO``; checks the bitstream version.

        Raises
        ------
        DriverTimeout
            If the server does not answer.
        ProtocolError
            If it streams a NatNet version other than 3.x.
        """
        info = parse_server_info(self._request(NAT_CONNECT, pack_sender(), NAT_SERVERINFO,
                                               "NAT_SERVERINFO", timeout_s))
        if info.natnet_version[0] != 3:
            raise ProtocolError("NAT_SERVERINFO", f"server streams NatNet "
                                f"{'.'.join(map(str, info.natnet_version))}, this client "
                                "decodes 3.x; set Motive's bitstream version to 3.1")
        self.server_info = info
        log.info("natnet: connected to %s (%s %s, NatNet %s)", self.peer, info.app_name,
                 ".".join(map(str, info.app_version)), ".".join(map(str, info.natnet_version)))
        return info

    def request_model_defs(self, timeout_s: float = 2.0) -> ModelDefs:
        """``NAT_REQUEST_MODELDEF`` -> :class:`ModelDefs` (also kept in :attr:`model_defs`)."""
        defs = parse_model_defs(self._request(NAT_REQUEST_MODELDEF, b"", NAT_MODELDEF,
                                              "NAT_MODELDEF", timeout_s))
        if not defs.complete:
            log.info("natnet: model definitions end with a data set type we skip; "
                     "rigid bodies read so far: %s", defs.rigid_bodies)
        self.model_defs = defs
        return defs

    def send_connect(self) -> None:
        """Send one ``NAT_CONNECT`` without waiting (re-connecting after a silence)."""
        if self._cmd is not None:
            self._cmd.sendto(pack_packet(NAT_CONNECT, pack_sender()), self.server)

    def keepalive(self) -> None:
        """Send one ``NAT_KEEPALIVE``."""
        if self._cmd is not None:
            self._cmd.sendto(pack_packet(NAT_KEEPALIVE), self.server)

    def frame_age_s(self, now: float | None = None) -> float:
        """Seconds since the last valid frame (``inf`` before the first)."""
        return (time.monotonic() if now is None else now) - self._last_frame_rx

    # -------------------------------------------------------------- receiver

    def _count(self, what: str, exc: Exception | None = None) -> None:
        self.counts[what] = self.counts.get(what, 0) + 1
        if exc is not None:
            if what not in self._warned:
                self._warned.add(what)
                log.warning("natnet: %s packet dropped: %s (counted; further ones at debug)",
                            what, exc)
            else:
                log.debug("natnet: %s packet dropped: %s", what, exc)

    def _receive(self) -> None:
        next_keepalive = time.monotonic()
        socks = [s for s in (self._cmd, self._data) if s is not None]
        while not self._stop.is_set():
            now = time.monotonic()
            if now >= next_keepalive and self.server_info is not None:
                try:
                    self.keepalive()
                except OSError as exc:
                    self._count("send_errors", exc)
                next_keepalive = now + self.keepalive_s
            try:
                ready, _, _ = select.select(socks, [], [], 0.05)
            except (OSError, ValueError):
                return                              # closed under us
            for s in ready:
                try:
                    packet, _addr = s.recvfrom(MAX_PACKET)
                except OSError:
                    continue
                self._handle(packet, time.monotonic())

    def _handle(self, packet: bytes, rx: float) -> None:
        try:
            msg_id, payload = split_packet(packet)
        except ProtocolError as exc:
            self._count("malformed", exc)
            return
        if msg_id == NAT_FRAMEOFDATA:
            try:
                frame = parse_frame(payload)
            except ProtocolError as exc:
                self._count("malformed", exc)
                return
            self.counts["frames"] += 1
            self.last_frame_number = frame.frame_number
            self._last_frame_rx = rx
            if self.on_frame is not None:
                try:
                    self.on_frame(frame, rx)
                except Exception as exc:  # noqa: BLE001 - keep receiving
                    self._count("callback_errors", exc)
            return
        with self._lock:
            waiter = self._replies.get(msg_id)
            if waiter is not None:
                self._replies[msg_id] = (bytes(payload), waiter[1])
                waiter[1].set()
                return
        if msg_id == NAT_SERVERINFO:                # answer to a reconnect (send_connect)
            try:
                self.server_info = parse_server_info(payload)
                self.counts["reconnects"] = self.counts.get("reconnects", 0) + 1
            except ProtocolError as exc:
                self._count("malformed", exc)
            return
        self._count("other")
