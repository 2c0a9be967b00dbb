"""Fast CDR for the 1 kHz messages: ``TwistStamped``, ``WrenchStamped`` and the sample.

The generic codec (``rosbags``) builds a Python object per nested message and
costs 15-60 µs per 1 kHz message, most of the haptic loop's step. These
functions write and read the same bytes with :mod:`struct`, at fixed
offsets, for the messages the loop handles every step:

* :func:`pack_stamped_pair` / :func:`unpack_stamped_pair`: a header and two
  3-vectors, the layout of ``geometry_msgs/TwistStamped`` and
  ``geometry_msgs/WrenchStamped``;
* :class:`Writer` with :func:`write_rows` / :func:`write_gains`: an appending
  CDR writer (alignment, sequences, strings) for the rows and gains nested
  in the sample, whose other fields the haptic loop packs at fixed offsets;
* :func:`read_odometry` / :func:`read_rows`: bounds-checked readers of the
  state and the constraint rows (:class:`Reader`).

Layout (OMG CDR, little endian, as ROS 2 and ``rosbags`` write it): a 4-byte
encapsulation header ``00 01 00 00``, then each field aligned to its own size
counted from the end of the encapsulation header; a string is a ``uint32``
length including the terminating NUL, the UTF-8 bytes and the NUL; a
sequence is a ``uint32`` count followed by the elements.

The readers accept only the canonical encoding (the one these writers and
``rosbags`` produce) and return ``None`` for anything else, so a caller can
hand unusual bytes to the generic codec, which decides and explains.
``tests/bridge/test_cdr.py`` checks every function byte for byte against
``rosbags``.
"""

from __future__ import annotations

import math
import struct
from typing import Any

import numpy as np

from bridge.errors import PayloadError

#: Encapsulation header of little-endian plain CDR.
CDR_LE = b"\x00\x01\x00\x00"

_NS = 1_000_000_000
_U32 = struct.Struct("<I")
_TIME = struct.Struct("<iI")
_SIX = struct.Struct("<6d")
_NAN_FREE = math.isfinite


def _pad(offset: int, align: int) -> int:
    """Bytes of padding before a field of ``align`` bytes at body offset ``offset``."""
    return -offset % align


def _header_bytes(stamp_ns: int, frame_id: str) -> bytes:
    """``std_msgs/Header`` body bytes (stamp, frame_id), starting at offset 0."""
    sec, nanosec = divmod(stamp_ns, _NS)
    raw = frame_id.encode("utf-8")
    return _TIME.pack(sec, nanosec) + _U32.pack(len(raw) + 1) + raw + b"\x00"


def pack_stamped_pair(stamp_ns: int, frame_id: str, a: tuple[float, float, float],
                      b: tuple[float, float, float]) -> bytes:
    """CDR bytes of a header followed by two ``Vector3`` (TwistStamped / WrenchStamped).

    Parameters
    ----------
    stamp_ns
        Header stamp [ns], ``0 <= stamp_ns < 2**31 * 1e9``.
    frame_id
        Header frame.
    a, b
        The two vectors (linear/angular or force/torque), floats.
    """
    head = _header_bytes(stamp_ns, frame_id)
    return CDR_LE + head + bytes(_pad(len(head), 8)) + _SIX.pack(*a, *b)


def unpack_stamped_pair(payload: bytes | bytearray | memoryview
                        ) -> tuple[int, str, tuple[float, ...]] | None:
    """``(stamp_ns, frame_id, six floats)`` of canonical TwistStamped / WrenchStamped bytes.

    ``None`` when the bytes are not exactly the canonical encoding with a
    valid stamp (``sec >= 0``, ``nanosec < 1e9``), a UTF-8 frame id and
    finite numbers; the generic decoder then judges them.
    """
    n = len(payload)
    if n < 64 or bytes(payload[:4]) != CDR_LE:
        return None
    sec, nanosec = _TIME.unpack_from(payload, 4)
    (slen,) = _U32.unpack_from(payload, 12)
    end = 16 + slen  # absolute end of the string (NUL included)
    if slen < 1 or n != end + _pad(end - 4, 8) + 48 or payload[end - 1] != 0:
        return None
    if sec < 0 or nanosec >= _NS:
        return None
    try:
        frame_id = bytes(payload[16:end - 1]).decode("utf-8")
    except UnicodeDecodeError:
        return None
    if "\x00" in frame_id:
        return None
    values = _SIX.unpack_from(payload, n - 48)
    if not all(map(_NAN_FREE, values)):
        return None
    return sec * _NS + nanosec, frame_id, values


class Writer:
    """An appending little-endian CDR writer (body offsets count from after the header).

    >>> w = Writer(); w.u8(2); w.seq(bytes(8), 1, 8); len(w.getvalue())
    20
    """

    __slots__ = ("_buf",)

    def __init__(self) -> None:
        self._buf = bytearray(CDR_LE)

    @property
    def offset(self) -> int:
        """Body offset of the next byte."""
        return len(self._buf) - 4

    def align(self, n: int) -> None:
        """Pad to a multiple of ``n`` bytes."""
        self._buf += bytes(-(len(self._buf) - 4) % n)

    def u8(self, x: int) -> None:
        """Return a ``uint8``."""
        self._buf.append(x)

    def u32(self, x: int) -> None:
        """Return a ``uint32``."""
        self.align(4)
        self._buf += _U32.pack(x)

    def string(self, s: str) -> None:
        """Return a ``string``."""
        raw = s.encode("utf-8")
        self.u32(len(raw) + 1)
        self._buf += raw + b"\x00"

    def header(self, stamp_ns: int, frame_id: str) -> None:
        """Return a ``std_msgs/Header``."""
        self.align(4)
        self._buf += _header_bytes(stamp_ns, frame_id)

    def seq(self, data: bytes, count: int, item: int) -> None:
        """Return a sequence of ``count`` primitives of ``item`` bytes, given as their bytes."""
        self.u32(count)
        if count:
            self.align(item)
            self._buf += data

    def strings(self, items: list[str] | tuple[str, ...]) -> None:
        """Return a ``string[]``."""
        self.u32(len(items))
        for s in items:
            self.string(s)

    def getvalue(self) -> bytes:
        """Return the message bytes, encapsulation header included."""
        return bytes(self._buf)


def f64_bytes(a: Any) -> bytes:
    """Little-endian float64 bytes of an array (any shape, row-major)."""
    return np.ascontiguousarray(a, dtype="<f8").tobytes()


def write_rows(w: Writer, stamp_ns: int, frame_id: str, h: Any, grad: Any, hess: Any,
               group: Any) -> None:
    """Return an ``lfh_msgs/ConstraintArray`` (m rows in d dimensions; see its ``.msg``)."""
    m, d = np.shape(grad)
    w.header(stamp_ns, frame_id)
    w.u8(d)
    w.seq(f64_bytes(h), m, 8)
    w.seq(f64_bytes(grad), m * d, 8)
    w.seq(f64_bytes(hess), m * d * d, 8)
    w.seq(np.ascontiguousarray(group, dtype="<i4").tobytes(), m, 4)


def write_gains(w: Writer, stamp_ns: int, names: Any, k1: Any, k2: Any, source: str) -> None:
    """Return an ``lfh_msgs/Gains`` (header frame empty)."""
    w.header(stamp_ns, "")
    w.strings(list(names))
    w.seq(f64_bytes(k1), len(k1), 8)
    w.seq(f64_bytes(k2), len(k2), 8)
    w.string(source)


class Reader:
    """A bounds-checked little-endian CDR reader over canonical bytes.

    Every method raises :class:`bridge.errors.PayloadError` (a
    :class:`ValueError`) past the end or on a malformed string; :meth:`done`
    says whether the bytes ended exactly there.
    """

    __slots__ = ("_b", "_pos")

    def __init__(self, payload: bytes | bytearray | memoryview) -> None:
        if bytes(payload[:4]) != CDR_LE:
            raise PayloadError("encapsulation header", f"expected {CDR_LE.hex(' ')} (little-endian "
                               f"plain CDR), got {bytes(payload[:4]).hex(' ')}; publish with "
                               "bridge.messages.encode")
        self._b = bytes(payload)
        self._pos = 4

    def _take(self, n: int, align: int) -> int:
        pos = self._pos + (-(self._pos - 4) % align)
        if pos + n > len(self._b):
            raise PayloadError("payload", f"a field of {n} bytes at byte {pos} runs past the end "
                               f"({len(self._b)} bytes): truncated; send the whole message")
        self._pos = pos + n
        return pos

    def u8(self) -> int:
        """Return a ``uint8``."""
        return self._b[self._take(1, 1)]

    def u32(self) -> int:
        """Return a ``uint32``."""
        return _U32.unpack_from(self._b, self._take(4, 4))[0]

    def f64s(self, n: int) -> tuple[float, ...]:
        """``n`` consecutive ``float64`` fields."""
        return struct.unpack_from(f"<{n}d", self._b, self._take(8 * n, 8))

    def skip_f64s(self, n: int) -> None:
        """Step over ``n`` consecutive ``float64`` fields."""
        self._take(8 * n, 8)

    def string(self) -> str:
        """Return a ``string`` (UTF-8, NUL-terminated, no NUL inside)."""
        n = self.u32()
        pos = self._take(n, 1)
        if n < 1 or self._b[pos + n - 1] != 0:
            raise PayloadError("string", f"the string at byte {pos} is not NUL-terminated (CDR "
                               "strings end with one NUL byte, counted in their length)")
        s = self._b[pos:pos + n - 1].decode("utf-8")
        if "\x00" in s:
            raise PayloadError("string", f"the string at byte {pos} holds a NUL before its end; "
                               "names and frame ids must not contain NUL")
        return s

    def stamp(self) -> int:
        """Return a ``builtin_interfaces/Time`` as ns (``sec >= 0``, ``nanosec < 1e9``)."""
        sec, nanosec = _TIME.unpack_from(self._b, self._take(8, 4))
        if sec < 0 or nanosec >= _NS:
            raise PayloadError("stamp", f"expected sec >= 0 and nanosec < 1e9, got sec={sec}, "
                               f"nanosec={nanosec}")
        return sec * _NS + nanosec

    def seq(self, dtype: str, item: int) -> np.ndarray:
        """Return a sequence of primitives as a read-only array (``dtype`` e.g. ``"<f8"``)."""
        n = self.u32()
        if n == 0:
            return np.zeros(0, dtype=dtype)
        pos = self._take(n * item, item)
        return np.frombuffer(self._b, dtype=dtype, count=n, offset=pos)

    def done(self) -> bool:
        """Whether every byte was read."""
        return self._pos == len(self._b)


def read_odometry(payload: bytes | bytearray | memoryview) -> tuple | None:
    """``(stamp_ns, frame_id, child_frame_id, pose7, twist6)`` of a canonical ``Odometry``.

    ``pose7`` is position and quaternion (x, y, z, w), ``twist6`` the body
    linear and angular velocity; the covariances are skipped. ``None``
    when the bytes are not canonical or a used number is not finite.
    """
    try:
        r = Reader(payload)
        stamp, frame = r.stamp(), r.string()
        child = r.string()
        pose = r.f64s(7)
        r.skip_f64s(36)
        twist = r.f64s(6)
        r.skip_f64s(36)
        if not r.done():
            return None
    except (ValueError, UnicodeDecodeError):
        return None
    if not all(map(_NAN_FREE, pose + twist)):
        return None
    return stamp, frame, child, pose, twist


def read_pose(payload: bytes | bytearray | memoryview) -> tuple | None:
    """``(stamp_ns, frame_id, pose7)`` of a canonical ``PoseStamped`` (position, quaternion xyzw).

    ``None`` when the bytes are not canonical or a number is not finite.
    """
    try:
        r = Reader(payload)
        stamp, frame = r.stamp(), r.string()
        pose = r.f64s(7)
        if not r.done():
            return None
    except (ValueError, UnicodeDecodeError):
        return None
    if not all(map(_NAN_FREE, pose)):
        return None
    return stamp, frame, pose


def read_rows(payload: bytes | bytearray | memoryview) -> tuple | None:
    """``(stamp_ns, frame_id, dim, h, grad, hess, group)`` of a canonical ``ConstraintArray``.

    Arrays are flat read-only views; sizes are not checked against ``dim``
    here (the message class does that). ``None`` when not canonical.
    """
    try:
        r = Reader(payload)
        stamp, frame = r.stamp(), r.string()
        dim = r.u8()
        h, grad, hess = r.seq("<f8", 8), r.seq("<f8", 8), r.seq("<f8", 8)
        group = r.seq("<i4", 4)
        if not r.done():
            return None
    except (ValueError, UnicodeDecodeError):
        return None
    return stamp, frame, dim, h, grad, hess, group
