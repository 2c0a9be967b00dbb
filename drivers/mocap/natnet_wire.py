"""OptiTrack NatNet 3.x and 4.x packets: decoded types, decoding and packing (no I/O).

Wire format
-----------
NatNet **3.x** (Motive 2.x) and **4.x** (Motive 3.x) bitstreams, little
endian; the version is the one ``NAT_SERVERINFO`` announces, and every
decoder takes it (:data:`SUPPORTED_MAJOR`). Every packet is
``uint16 message id, uint16 payload bytes, payload``; the length is checked
against the datagram. Messages used (3.x layout, then what 4.x changes):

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

NatNet 4.x changes, as the NatNet SDK's ``NatNetClient.py`` decodes them:

* **4.0**: the frame's tail gains ``uint32`` precision timestamp seconds and
  ``uint32`` fractional seconds (after the three high-resolution stamps,
  before ``params``; 0 when Motive has no precision clock); a rigid-body
  description gains one marker name (C string) per marker after the labels;
* **4.1**: every frame section count (marker sets, "other" markers, rigid
  bodies, skeletons, assets, labeled markers, force plates, devices) is
  followed by an ``int32`` **bytes in that section**; a new **assets**
  section (trained markersets: ``int32`` id, rigid bodies as in a frame,
  markers of 26 bytes) sits between skeletons and labeled markers; in
  ``NAT_MODELDEF`` every data set's type is followed by an ``int32`` size,
  so every type (force plates, devices, cameras, assets) can be skipped.
  Section sizes are checked against what was decoded (a mismatch says the
  version is not the one announced); sections this client skips are skipped
  by their size. Rigid bodies keep their 38-byte layout.

Timestamps: ``timestamp`` is Motive's frame time [s]; the high-resolution
stamps are ticks of the server's clock, ``clock_hz`` ticks per second
(``HighResClockFrequency`` of ``NAT_SERVERINFO``): mid-exposure of the
cameras, camera data received, and transmit. :class:`HostClock` maps them
to the host's clock (see there).

Frames may also arrive on the command socket (Motive answers
``NAT_REQUEST_FRAMEOFDATA`` there); both sockets are read.

The sockets, the requests and the receiver thread are :mod:`drivers.mocap.natnet`.
"""

from __future__ import annotations

import math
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

#: NatNet bitstream version announced in ``NAT_CONNECT`` (the newest this module decodes).
NATNET_VERSION = (4, 1, 0, 0)
#: NatNet major versions the decoders read.
SUPPORTED_MAJOR = (3, 4)
#: Motive's default multicast group.
MULTICAST_GROUP = "239.255.42.99"
COMMAND_PORT = 1510
DATA_PORT = 1511
#: Largest datagram read.
MAX_PACKET = 65_535 + 4
#: ``char szName[MAX_NAMELENGTH]`` of ``sSender``.
MAX_NAMELENGTH = 256
_SENDER_LEN = MAX_NAMELENGTH + 8
_RIGID_BODY = struct.Struct("<i3f4ffh")            # 38 bytes
_LABELED_MARKER = struct.Struct("<i3ffhf")         # 26 bytes
_FRAME_TAIL = struct.Struct("<IIdQQQ")             # timecode, sub, timestamp, 3 stamps
_PRECISION = struct.Struct("<II")                  # 4.0+: precision seconds, fraction
_PARAMS = struct.Struct("<h")
_ASSET_MARKER = 26                                 # id, pos, size, params, residual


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

    @property
    def version(self) -> tuple[int, int]:
        """``(major, minor)`` of the bitstream the server streams."""
        return int(self.natnet_version[0]), int(self.natnet_version[1])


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
    stamp_received_ticks: int = 0
    #: 4.0+: precision timestamp seconds and fraction (0 if Motive has none)
    precision_s: int = 0
    precision_frac: int = 0
    #: mid-exposure on the host's wall clock [ns since the epoch]; set by the
    #: receiving client (:class:`HostClock`), 0 as decoded
    exposure_host_ns: int = 0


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

    def section(self, item_bytes: int, name: str, sized: bool) -> tuple[int, int]:
        """``(count, end offset or -1)``: a count and, with ``sized`` (4.1+), its byte size."""
        n = self.count(item_bytes, name)
        if not sized:
            return n, -1
        size = self.i32()
        if size < 0 or size > self.remaining():
            raise ProtocolError(self.what, f"{name} section of {size} bytes does not fit in "
                                           f"the {self.remaining()} bytes left")
        return n, self.pos + size

    def end_section(self, end: int, name: str) -> None:
        """Check that a sized section ended where its size said (no-op unsized)."""
        if end >= 0 and self.pos != end:
            raise ProtocolError(self.what, f"{name} section decoded to offset {self.pos}, its "
                                           f"size says {end}; is the server streaming the "
                                           "NatNet version it announced?")

    def skip_to(self, end: int) -> None:
        self.take(end - self.pos)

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


def check_version(version: tuple[int, ...]) -> tuple[int, int]:
    """Return ``(major, minor)`` of a version this module decodes, or raise ProtocolError."""
    major, minor = int(version[0]), int(version[1])
    if major not in SUPPORTED_MAJOR:
        raise ProtocolError("NatNet version", f"{'.'.join(map(str, version))} is not decoded "
                                              "here (NatNet 3.x and 4.x are); set Motive's "
                                              "bitstream version to 4.1 or 3.1")
    return major, minor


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


def _rigid_body_description(r: _Reader, major: int) -> tuple[int, str]:
    name = r.cstring()
    rb_id, _parent = r.i32(), r.i32()
    r.take(12)                                   # offset from parent
    n = r.count(16, "rigid-body marker")
    r.take(12 * n + 4 * n)                       # marker positions, required labels
    if major >= 4:                               # 4.0+: marker names
        for _ in range(n):
            r.cstring()
    return rb_id, name


def parse_model_defs(payload: bytes | memoryview,
                     version: tuple[int, ...] = (3, 1)) -> ModelDefs:
    """Decode a ``NAT_MODELDEF`` payload of this NatNet version: rigid-body names by id.

    Raises
    ------
    ProtocolError
        If the payload does not fit the version's layout.
    """
    major, minor = check_version(version)
    sized = (major, minor) >= (4, 1)
    r = _Reader(payload, "NAT_MODELDEF")
    n = r.count(4, "data set")
    bodies: dict[int, str] = {}
    sets: list[str] = []
    for _ in range(n):
        kind = r.i32()
        end = -1
        if sized:
            size = r.i32()
            if size < 0 or size > r.remaining():
                raise ProtocolError("NAT_MODELDEF", f"data set of {size} bytes does not fit "
                                                    f"in the {r.remaining()} bytes left")
            end = r.pos + size
        if kind == 0:                            # marker set
            sets.append(r.cstring())
            for _ in range(r.count(1, "marker name")):
                r.cstring()
        elif kind == 1:                          # rigid body
            rb_id, name = _rigid_body_description(r, major)
            bodies[rb_id] = name
        elif kind == 2:                          # skeleton: its bones are rigid bodies
            r.cstring()
            r.i32()
            for _ in range(r.count(4, "skeleton bone")):
                rb_id, name = _rigid_body_description(r, major)
                bodies.setdefault(rb_id, name)
        elif sized:                              # force plate, device, camera, asset
            r.skip_to(end)
        else:                                    # no sizes before 4.1: the parse ends here
            return ModelDefs(bodies, tuple(sets), complete=False)
        r.end_section(end, f"data set type {kind}")
    return ModelDefs(bodies, tuple(sets))


def _rigid_bodies(r: _Reader, n: int) -> list[RigidBodyData]:
    out = []
    for _ in range(n):
        rb_id, x, y, z, qx, qy, qz, qw, err, params = r.unpack(_RIGID_BODY)
        out.append(RigidBodyData(rb_id, np.array([x, y, z]), np.array([qx, qy, qz, qw]),
                                 float(err), bool(params & 0x01)))
    return out


def parse_frame(payload: bytes | memoryview, version: tuple[int, ...] = (3, 1)) -> FrameOfData:
    """Decode a ``NAT_FRAMEOFDATA`` payload of this NatNet version (see the module docstring).

    Raises
    ------
    ProtocolError
        If the payload does not fit the version's layout (a count or a
        section size that does not fit, trailing bytes).
    """
    major, minor = check_version(version)
    sized = (major, minor) >= (4, 1)
    r = _Reader(payload, "NAT_FRAMEOFDATA")
    frame = r.i32()
    n, end = r.section(5, "marker set", sized)
    for _ in range(n):
        r.cstring()
        r.take(12 * r.count(12, "marker"))
    r.end_section(end, "marker set")
    n, end = r.section(12, "other marker", sized)
    r.take(12 * n)
    r.end_section(end, "other marker")
    n, end = r.section(_RIGID_BODY.size, "rigid body", sized)
    bodies = _rigid_bodies(r, n)
    r.end_section(end, "rigid body")
    n, end = r.section(8, "skeleton", sized)
    for _ in range(n):
        r.i32()
        bodies.extend(_rigid_bodies(r, r.count(_RIGID_BODY.size, "skeleton bone")))
    r.end_section(end, "skeleton")
    if sized:                                    # 4.1+: assets (skipped by their size)
        n, end = r.section(8, "asset", sized)
        r.skip_to(end)
    n, end = r.section(_LABELED_MARKER.size, "labeled marker", sized)
    r.take(_LABELED_MARKER.size * n)
    r.end_section(end, "labeled marker")
    for what in ("force plate", "device"):
        n, end = r.section(8, what, sized)
        for _ in range(n):
            r.i32()
            for _ in range(r.count(4, f"{what} channel")):
                r.take(4 * r.count(4, f"{what} sample"))
        r.end_section(end, what)
    _tc, _sub, ts, exposure, received, transmit = r.unpack(_FRAME_TAIL)
    prec_s = prec_frac = 0
    if major >= 4:
        prec_s, prec_frac = r.unpack(_PRECISION)
    (params,) = r.unpack(_PARAMS)
    if r.remaining() not in (0, 4):              # optional int32 end-of-data tag
        raise ProtocolError("NAT_FRAMEOFDATA", f"{r.remaining()} trailing bytes after the "
                                               "frame (expected 0 or a 4-byte tag); is the "
                                               f"server streaming NatNet {major}.{minor}?")
    return FrameOfData(frame, tuple(bodies), float(ts), int(exposure), int(transmit),
                       int(params), int(received), int(prec_s), int(prec_frac))


# ---------------------------------------------------------------- clocks


class HostClock:
    """Maps the server's high-resolution clock to the host's clock (no I/O).

    Each frame gives one sample of ``offset = rx_host − transmit / clock_hz``:
    the true offset between the clocks plus the network transit and the
    receiver's scheduling delay, never less. The estimate is the **lower
    envelope** of the samples, allowed to rise by ``drift_s_per_s`` (clock
    drift; 100 ppm is ten times a quartz's) and reset on a jump larger than
    ``reset_s`` (a restarted server). A frame's mid-exposure on the host
    clock is then ``stamp_camera_mid_exposure / clock_hz + offset``: Motive's
    own latency (exposure → transmit) is taken out exactly, the receive
    jitter is filtered out, and what remains is the smallest transit seen
    (tens of µs on a LAN, the same on loopback).

    Parameters
    ----------
    clock_hz
        Server ticks per second (``NAT_SERVERINFO``); 0: unknown.
    drift_s_per_s
        How fast the estimate may rise [s/s].
    reset_s
        A sample this far from the estimate restarts it [s].
    """

    def __init__(self, clock_hz: int = 0, drift_s_per_s: float = 1e-4,
                 reset_s: float = 0.5) -> None:
        self.clock_hz = int(clock_hz)
        self.drift_s_per_s = float(drift_s_per_s)
        self.reset_s = float(reset_s)
        self.offset_s = math.nan
        self._last_rx = math.nan
        #: estimate restarts (the first sample included)
        self.resets = 0

    def update(self, frame: FrameOfData, rx_host_s: float) -> None:
        """Fold in one frame received at ``rx_host_s`` (host clock [s])."""
        if self.clock_hz <= 0 or frame.stamp_transmit_ticks <= 0:
            return
        sample = rx_host_s - frame.stamp_transmit_ticks / self.clock_hz
        if math.isnan(self.offset_s) or abs(sample - self.offset_s) > self.reset_s:
            self.offset_s = sample
            self.resets += 1
        else:
            risen = self.offset_s + self.drift_s_per_s * max(0.0, rx_host_s - self._last_rx)
            self.offset_s = min(risen, sample)
        self._last_rx = rx_host_s

    def exposure_s(self, frame: FrameOfData, rx_host_s: float) -> float:
        """Return the frame's mid-exposure on the host clock [s] (``rx_host_s`` if unknown)."""
        if math.isnan(self.offset_s) or frame.stamp_exposure_ticks <= 0:
            return rx_host_s
        return frame.stamp_exposure_ticks / self.clock_hz + self.offset_s


def pack_sender(name: str = "lfh", version: tuple[int, ...] = (0, 1, 0, 0),
                natnet_version: tuple[int, ...] = NATNET_VERSION) -> bytes:
    """Return an ``sSender`` payload (used by ``NAT_CONNECT``)."""
    raw = name.encode()[:MAX_NAMELENGTH - 1]
    return raw.ljust(MAX_NAMELENGTH, b"\0") + bytes(version) + bytes(natnet_version)


def pack_packet(msg_id: int, payload: bytes = b"") -> bytes:
    """One NatNet packet: header and payload."""
    return struct.pack("<HH", msg_id, len(payload)) + payload
