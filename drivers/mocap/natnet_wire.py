"""OptiTrack NatNet 3.1 packets: decoded types, decoding and packing (no I/O).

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

The sockets, the requests and the receiver thread are :mod:`drivers.mocap.natnet`.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass, field

import numpy as np

from drivers.errors import ProtocolError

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
    """Return an ``sSender`` payload (used by ``NAT_CONNECT``)."""
    raw = name.encode()[:MAX_NAMELENGTH - 1]
    return raw.ljust(MAX_NAMELENGTH, b"\0") + bytes(version) + bytes(natnet_version)


def pack_packet(msg_id: int, payload: bytes = b"") -> bytes:
    """One NatNet packet: header and payload."""
    return struct.pack("<HH", msg_id, len(payload)) + payload
