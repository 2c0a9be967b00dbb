"""Bus payloads: typed Python messages and their CDR encoding.

Every payload on the bus is a CDR-encoded ROS 2 message (little endian, with
the 4-byte encapsulation header), serialized by the ``rosbags`` library
without a ROS install; the 1 kHz types take a faster road to the same bytes
(:mod:`bridge.cdr`, canonical bytes only, anything else goes to rosbags). Standard types are used where one fits; the project's
own types live in the ROS 2 package ``lfh_msgs`` whose ``.msg`` files ship in
``bridge/msg/lfh_msgs/msg`` (build it with ``colcon build`` to read our topics
from ROS 2). The key each message travels on is in :mod:`bridge.keys`.

=======================  ==================================  =====================
Python type              ROS 2 type                          key
=======================  ==================================  =====================
:class:`VelocityCommand` ``geometry_msgs/msg/TwistStamped``  ``cmd_vel``
:class:`State`           ``nav_msgs/msg/Odometry``           ``state``
:class:`ConstraintArray` ``lfh_msgs/msg/ConstraintArray``    ``constraints``
:class:`Force`           ``geometry_msgs/msg/WrenchStamped`` ``force``
:class:`Sample`          ``lfh_msgs/msg/Sample``             ``sample``
:class:`Gains`           ``lfh_msgs/msg/Gains``              ``gains``
:class:`Image`           ``sensor_msgs/msg/Image``           ``image/<camera>``
:class:`Pose`            ``geometry_msgs/msg/PoseStamped``   ``pose/<body>``
:class:`Status`          ``lfh_msgs/msg/Status``             ``status/<node>``
=======================  ==================================  =====================

Each type validates itself when built (raising
:class:`~lfh_casadi.errors.ValidationError` naming the field) and has
``encode_<key>(msg) -> bytes`` / ``decode_<key>(payload) -> msg`` functions;
:func:`encode` and :func:`decode` dispatch on the type. Decoding raises
``ValidationError`` for bytes that are not a valid message. At the bus edge use
:class:`bridge.decoding.Decoder`, which never raises: malformed and oversized payloads are
dropped and counted per key.

Times are ``stamp_ns`` (integer nanoseconds, ROS ``builtin_interfaces/Time``
on the wire). Vectors are 3-vectors on the standard types (a 2-vector is
padded with ``z = 0``); the ``lfh_msgs`` types carry ``dim`` entries.
Constraint rows travel as flat parallel arrays (see ``ConstraintArray.msg``):
an array of nested row messages encodes about seven times slower, too slow
for the 1 kHz sample.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, ClassVar

import numpy as np
from rosbags.typesys import Stores, get_types_from_msg, get_typestore
from rosbags.typesys.store import Typestore

from lfh_casadi.constraints import ConstraintSet
from lfh_casadi.errors import ValidationError

from . import cdr
from .keys import NAME_RE, Keys

#: Where the ``lfh_msgs`` package lives (``package.xml``, ``msg/*.msg``).
MSG_PACKAGE_DIR = Path(__file__).resolve().parent / "msg" / "lfh_msgs"
#: ROS 2 distribution whose standard message definitions we use.
ROS_STORE = Stores.ROS2_JAZZY
#: The project's own message types, in dependency order.
LFH_TYPES = (
    "lfh_msgs/msg/ConstraintArray",
    "lfh_msgs/msg/Gains",
    "lfh_msgs/msg/Sample",
    "lfh_msgs/msg/Status",
)

_UINT32 = 2**32
_UINT64 = 2**64
_INT32_MAX = 2**31 - 1
_NS = 1_000_000_000


def msg_definitions() -> dict[str, str]:
    """The ``.msg`` text of every ``lfh_msgs`` type, by full type name."""
    out = {}
    for name in LFH_TYPES:
        path = MSG_PACKAGE_DIR / "msg" / (name.rsplit("/", 1)[1] + ".msg")
        try:
            out[name] = path.read_text(encoding="utf-8")
        except FileNotFoundError as exc:
            raise FileNotFoundError(
                f"{path} is missing: the lfh_msgs .msg files must be installed with the "
                "bridge package (package data bridge/msg/lfh_msgs/msg/*.msg)") from exc
    return out


@functools.lru_cache(maxsize=1)
def typestore() -> Typestore:
    """The bus typestore: ROS 2 standard types plus ``lfh_msgs`` (built once)."""
    store = get_typestore(ROS_STORE)
    types: dict[str, Any] = {}
    for name, text in msg_definitions().items():
        types.update(get_types_from_msg(text, name))
    store.register(types)
    return store


def _t(name: str) -> Any:
    return typestore().types[name]


# ---------------------------------------------------------------- validation


def _vec(name: str, value: Any, n: int | Sequence[int] | None = None,
         finite: bool = True) -> np.ndarray:
    """A float64 1-D copy of ``value``, length ``n`` (or one of ``n``)."""
    if (isinstance(value, np.ndarray) and value.dtype == np.float64 and value.ndim == 1
            and not value.flags.writeable):
        arr = value  # already a read-only vector (e.g. a view of a received payload)
    else:
        try:
            arr = np.array(value, dtype=np.float64).reshape(-1)
        except (TypeError, ValueError) as exc:
            raise ValidationError(name, f"expected a vector of numbers, got {value!r}") from exc
    if n is not None:
        allowed = (n,) if isinstance(n, int) else tuple(n)
        if arr.shape[0] not in allowed:
            raise ValidationError(name, f"expected length {' or '.join(map(str, allowed))}, "
                                        f"got {arr.shape[0]}")
    if finite and not (all(map(math.isfinite, arr.tolist())) if arr.shape[0] <= 8
                       else np.isfinite(arr).all()):  # short vectors: no ufunc call
        raise ValidationError(name, f"expected finite values, got {arr}")
    arr.flags.writeable = False
    return arr


def _vec3(name: str, value: Any) -> np.ndarray:
    arr = _vec(name, value, (2, 3))
    if arr.shape[0] == 2:
        arr = np.append(arr, 0.0)
        arr.flags.writeable = False
    return arr


def _quat(name: str, value: Any) -> np.ndarray:
    q = _vec(name, value, 4)
    norm = float(np.linalg.norm(q))
    if abs(norm - 1.0) > 1e-3:
        raise ValidationError(name, f"expected a unit quaternion (x, y, z, w), got norm {norm:.6g}")
    if abs(norm - 1.0) > 1e-15:  # leave (near-)unit input bit-exact
        q = q / norm
        q.flags.writeable = False
    return q


def _float(name: str, value: Any, lo: float | None = None, lo_open: bool = False) -> float:
    try:
        x = float(value)
    except (TypeError, ValueError) as exc:
        raise ValidationError(name, f"expected a number, got {value!r}") from exc
    if not math.isfinite(x):
        raise ValidationError(name, f"expected a finite number, got {x}")
    if lo is not None and (x < lo or (lo_open and x == lo)):
        raise ValidationError(name, f"expected {'>' if lo_open else '>='} {lo}, got {x}")
    return x


def _int(name: str, value: Any, lo: int, hi: int) -> int:
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, np.integer)):
        raise ValidationError(name, f"expected an integer, got {value!r}")
    if not lo <= int(value) < hi:
        raise ValidationError(name, f"expected an integer in [{lo}, {hi}), got {value}")
    return int(value)


def _str(name: str, value: Any) -> str:
    if not isinstance(value, str):
        raise ValidationError(name, f"expected a string, got {value!r}")
    return value


def _stamp(value: Any) -> int:
    return _int("stamp_ns", value, 0, (_INT32_MAX + 1) * _NS)


def _header(stamp_ns: int, frame_id: str) -> Any:
    sec, nanosec = divmod(stamp_ns, _NS)
    return _t("std_msgs/msg/Header")(
        stamp=_t("builtin_interfaces/msg/Time")(sec=sec, nanosec=nanosec), frame_id=frame_id)


def _from_header(header: Any) -> tuple[int, str]:
    sec, nanosec = int(header.stamp.sec), int(header.stamp.nanosec)
    if sec < 0 or not 0 <= nanosec < _NS:
        raise ValidationError("header.stamp", f"expected sec >= 0 and nanosec < 1e9, "
                                              f"got {sec}, {nanosec}")
    return sec * _NS + nanosec, header.frame_id


def _xyz(v: Any) -> np.ndarray:
    return np.array([v.x, v.y, v.z], dtype=np.float64)


def _vector3(name: str, a: np.ndarray) -> Any:
    return _t(name)(x=float(a[0]), y=float(a[1]), z=float(a[2]))


def _rotate(q_xyzw: np.ndarray, v: np.ndarray, inverse: bool = False) -> np.ndarray:
    """Rotate ``v`` by the unit quaternion ``q`` (or by its inverse)."""
    # scalar arithmetic: numpy's cross of two 3-vectors costs about 50 us
    x, y, z, w = (float(c) for c in q_xyzw)
    if inverse:
        x, y, z = -x, -y, -z
    a, b, c = (float(e) for e in v)
    tx, ty, tz = 2.0 * (y * c - z * b), 2.0 * (z * a - x * c), 2.0 * (x * b - y * a)
    return np.array([a + w * tx + (y * tz - z * ty), b + w * ty + (z * tx - x * tz),
                     c + w * tz + (x * ty - y * tx)])


# ---------------------------------------------------------------- standard types


@dataclass(frozen=True, eq=False)
class VelocityCommand:
    """The operator's commanded velocity ``x_vd`` (``cmd_vel``).

    Attributes
    ----------
    vel_m_s
        (3,) commanded velocity [m/s] in ``frame_id`` (a 2-vector gets ``z = 0``).
    ang_vel_rad_s
        (3,) commanded angular velocity [rad/s]; ``[2]`` is the yaw rate.
    stamp_ns
        Time of the command [ns].
    frame_id
        Frame of the vectors.
    """

    ros_type: ClassVar[str] = "geometry_msgs/msg/TwistStamped"

    vel_m_s: np.ndarray
    ang_vel_rad_s: np.ndarray = field(default_factory=lambda: np.zeros(3))
    stamp_ns: int = 0
    frame_id: str = "world"

    def __post_init__(self) -> None:
        object.__setattr__(self, "vel_m_s", _vec3("vel_m_s", self.vel_m_s))
        object.__setattr__(self, "ang_vel_rad_s", _vec3("ang_vel_rad_s", self.ang_vel_rad_s))
        object.__setattr__(self, "stamp_ns", _stamp(self.stamp_ns))
        _str("frame_id", self.frame_id)

    def _to_ros(self) -> Any:
        twist = _t("geometry_msgs/msg/Twist")(
            linear=_vector3("geometry_msgs/msg/Vector3", self.vel_m_s),
            angular=_vector3("geometry_msgs/msg/Vector3", self.ang_vel_rad_s))
        return _t(self.ros_type)(header=_header(self.stamp_ns, self.frame_id), twist=twist)

    @classmethod
    def _from_ros(cls, m: Any) -> VelocityCommand:
        stamp_ns, frame_id = _from_header(m.header)
        return cls(_xyz(m.twist.linear), _xyz(m.twist.angular), stamp_ns, frame_id)


@dataclass(frozen=True, eq=False)
class State:
    """Drone state (``state``), a ``nav_msgs/Odometry`` on the wire.

    Following REP 105 the wire twist is in ``child_frame_id`` (the body);
    this class holds the world-frame velocity and converts on the way.

    Attributes
    ----------
    pos_m
        (3,) position ``x_p`` [m] in ``frame_id``.
    vel_m_s
        (3,) velocity ``x_v`` [m/s] in ``frame_id`` (world).
    quat_xyzw
        (4,) unit quaternion, body orientation in ``frame_id``.
    ang_vel_rad_s
        (3,) angular velocity [rad/s] in the body frame.
    stamp_ns
        Time of the state [ns].
    frame_id, child_frame_id
        World and body frame names.
    """

    ros_type: ClassVar[str] = "nav_msgs/msg/Odometry"

    pos_m: np.ndarray
    vel_m_s: np.ndarray
    quat_xyzw: np.ndarray = field(default_factory=lambda: np.array([0.0, 0.0, 0.0, 1.0]))
    ang_vel_rad_s: np.ndarray = field(default_factory=lambda: np.zeros(3))
    stamp_ns: int = 0
    frame_id: str = "world"
    child_frame_id: str = "base_link"

    def __post_init__(self) -> None:
        object.__setattr__(self, "pos_m", _vec3("pos_m", self.pos_m))
        object.__setattr__(self, "vel_m_s", _vec3("vel_m_s", self.vel_m_s))
        object.__setattr__(self, "quat_xyzw", _quat("quat_xyzw", self.quat_xyzw))
        object.__setattr__(self, "ang_vel_rad_s", _vec3("ang_vel_rad_s", self.ang_vel_rad_s))
        object.__setattr__(self, "stamp_ns", _stamp(self.stamp_ns))
        _str("frame_id", self.frame_id)
        _str("child_frame_id", self.child_frame_id)

    def _to_ros(self) -> Any:
        v3 = "geometry_msgs/msg/Vector3"
        q = self.quat_xyzw
        pose = _t("geometry_msgs/msg/Pose")(
            position=_t("geometry_msgs/msg/Point")(
                x=float(self.pos_m[0]), y=float(self.pos_m[1]), z=float(self.pos_m[2])),
            orientation=_t("geometry_msgs/msg/Quaternion")(
                x=float(q[0]), y=float(q[1]), z=float(q[2]), w=float(q[3])))
        vel_body = _rotate(q, self.vel_m_s, inverse=True)
        twist = _t("geometry_msgs/msg/Twist")(linear=_vector3(v3, vel_body),
                                              angular=_vector3(v3, self.ang_vel_rad_s))
        return _t(self.ros_type)(
            header=_header(self.stamp_ns, self.frame_id),
            child_frame_id=self.child_frame_id,
            pose=_t("geometry_msgs/msg/PoseWithCovariance")(pose=pose, covariance=np.zeros(36)),
            twist=_t("geometry_msgs/msg/TwistWithCovariance")(twist=twist,
                                                                covariance=np.zeros(36)))

    @classmethod
    def _from_ros(cls, m: Any) -> State:
        stamp_ns, frame_id = _from_header(m.header)
        p, o = m.pose.pose.position, m.pose.pose.orientation
        lin, ang = m.twist.twist.linear, m.twist.twist.angular
        return cls._from_wire(stamp_ns, frame_id, m.child_frame_id,
                              (p.x, p.y, p.z, o.x, o.y, o.z, o.w),
                              (lin.x, lin.y, lin.z, ang.x, ang.y, ang.z))

    @classmethod
    def _from_wire(cls, stamp_ns: int, frame_id: str, child_frame_id: str,
                   pose7: Sequence[float], twist6: Sequence[float]) -> State:
        """From the wire's numbers: position, quaternion, body linear and angular velocity."""
        q = _quat("quat_xyzw", pose7[3:7])
        vel_body = _vec("vel_m_s", twist6[:3])
        return cls(np.array(pose7[:3], dtype=np.float64), _rotate(q, vel_body), q,
                   np.array(twist6[3:6], dtype=np.float64), stamp_ns, frame_id,
                   child_frame_id)

    @classmethod
    def _from_checked(cls, stamp_ns: int, frame_id: str, child_frame_id: str,
                      pose7: Sequence[float], twist6: Sequence[float]) -> State:
        """:meth:`_from_wire` for finite numbers (the fast reader's), without re-validation.

        The same arithmetic in the same order, so the result is bit for bit
        the one of :meth:`_from_wire`; only checks that cannot fail are left out.
        """
        q = _quat("quat_xyzw", pose7[3:7])
        vel = _rotate(q, np.array(twist6[:3], dtype=np.float64))
        msg = object.__new__(cls)
        for name, value in (("pos_m", np.array(pose7[:3], dtype=np.float64)), ("vel_m_s", vel),
                            ("ang_vel_rad_s", np.array(twist6[3:6], dtype=np.float64))):
            if not all(map(math.isfinite, value.tolist())):  # a rotation can overflow
                return cls._from_wire(stamp_ns, frame_id, child_frame_id, pose7, twist6)
            value.flags.writeable = False
            object.__setattr__(msg, name, value)
        object.__setattr__(msg, "quat_xyzw", _quat("quat_xyzw", q))  # as __post_init__ does
        object.__setattr__(msg, "stamp_ns", stamp_ns)
        object.__setattr__(msg, "frame_id", frame_id)
        object.__setattr__(msg, "child_frame_id", child_frame_id)
        return msg


@dataclass(frozen=True, eq=False)
class Force:
    """Haptic force to render (``force``), a ``WrenchStamped``.

    Attributes
    ----------
    force_n
        (3,) force ``F = k_f (u_cbf - u_ref)`` [N] in ``frame_id``.
    torque_nm
        (3,) torque [N m] (zero for a 3-DoF device).
    stamp_ns
        Time of the sample the force was computed for [ns].
    frame_id
        Frame of the vectors.
    """

    ros_type: ClassVar[str] = "geometry_msgs/msg/WrenchStamped"

    force_n: np.ndarray
    torque_nm: np.ndarray = field(default_factory=lambda: np.zeros(3))
    stamp_ns: int = 0
    frame_id: str = "world"

    def __post_init__(self) -> None:
        object.__setattr__(self, "force_n", _vec3("force_n", self.force_n))
        object.__setattr__(self, "torque_nm", _vec3("torque_nm", self.torque_nm))
        object.__setattr__(self, "stamp_ns", _stamp(self.stamp_ns))
        _str("frame_id", self.frame_id)

    def _to_ros(self) -> Any:
        v3 = "geometry_msgs/msg/Vector3"
        wrench = _t("geometry_msgs/msg/Wrench")(force=_vector3(v3, self.force_n),
                                                torque=_vector3(v3, self.torque_nm))
        return _t(self.ros_type)(header=_header(self.stamp_ns, self.frame_id), wrench=wrench)

    @classmethod
    def _from_ros(cls, m: Any) -> Force:
        stamp_ns, frame_id = _from_header(m.header)
        return cls(_xyz(m.wrench.force), _xyz(m.wrench.torque), stamp_ns, frame_id)


@dataclass(frozen=True, eq=False)
class Pose:
    """Pose of a tracked body (``pose/<body>``), a ``PoseStamped``.

    Attributes
    ----------
    pos_m
        (3,) position [m] in ``frame_id``.
    quat_xyzw
        (4,) unit quaternion, orientation in ``frame_id``.
    stamp_ns
        Time of the measurement [ns].
    frame_id
        Frame of the pose.
    """

    ros_type: ClassVar[str] = "geometry_msgs/msg/PoseStamped"

    pos_m: np.ndarray
    quat_xyzw: np.ndarray = field(default_factory=lambda: np.array([0.0, 0.0, 0.0, 1.0]))
    stamp_ns: int = 0
    frame_id: str = "world"

    def __post_init__(self) -> None:
        object.__setattr__(self, "pos_m", _vec3("pos_m", self.pos_m))
        object.__setattr__(self, "quat_xyzw", _quat("quat_xyzw", self.quat_xyzw))
        object.__setattr__(self, "stamp_ns", _stamp(self.stamp_ns))
        _str("frame_id", self.frame_id)

    def _to_ros(self) -> Any:
        q = self.quat_xyzw
        pose = _t("geometry_msgs/msg/Pose")(
            position=_t("geometry_msgs/msg/Point")(
                x=float(self.pos_m[0]), y=float(self.pos_m[1]), z=float(self.pos_m[2])),
            orientation=_t("geometry_msgs/msg/Quaternion")(
                x=float(q[0]), y=float(q[1]), z=float(q[2]), w=float(q[3])))
        return _t(self.ros_type)(header=_header(self.stamp_ns, self.frame_id), pose=pose)

    @classmethod
    def _from_ros(cls, m: Any) -> Pose:
        stamp_ns, frame_id = _from_header(m.header)
        o = m.pose.orientation
        return cls(_xyz(m.pose.position), [o.x, o.y, o.z, o.w], stamp_ns, frame_id)


#: Image encodings we can view as arrays: encoding -> (numpy dtype, channels).
IMAGE_ENCODINGS: dict[str, tuple[str, int]] = {
    "mono8": ("u1", 1), "8UC1": ("u1", 1), "mono16": ("u2", 1), "16UC1": ("u2", 1),
    "32FC1": ("f4", 1), "rgb8": ("u1", 3), "bgr8": ("u1", 3), "rgba8": ("u1", 4),
    "bgra8": ("u1", 4),
}


@dataclass(frozen=True, eq=False)
class Image:
    """A camera frame (``image/<camera>``), a ``sensor_msgs/Image``.

    Attributes
    ----------
    height, width
        Size [px].
    encoding
        ROS image encoding, e.g. ``"32FC1"`` (depth [m]), ``"mono8"`` (labels).
    data
        Row-major pixel bytes, ``step * height`` of them (read-only uint8 array).
    step
        Bytes per row; by default ``width`` times the pixel size of ``encoding``.
    is_bigendian
        Byte order of multi-byte pixels.
    stamp_ns
        Exposure time [ns].
    frame_id
        Camera frame.
    """

    ros_type: ClassVar[str] = "sensor_msgs/msg/Image"

    height: int
    width: int
    encoding: str
    data: np.ndarray
    step: int | None = None
    is_bigendian: bool = False
    stamp_ns: int = 0
    frame_id: str = "camera"

    def __post_init__(self) -> None:
        height = _int("height", self.height, 0, _UINT32)
        width = _int("width", self.width, 0, _UINT32)
        _str("encoding", self.encoding)
        pixel = IMAGE_ENCODINGS.get(self.encoding)
        min_step = width * np.dtype(pixel[0]).itemsize * pixel[1] if pixel else width
        step = min_step if self.step is None else _int("step", self.step, 0, _UINT32)
        if step < min_step:
            raise ValidationError("step", f"expected >= {min_step} bytes per row for "
                                          f"{width} px of {self.encoding}, got {step}")
        data = self.data
        if isinstance(data, (bytes, bytearray, memoryview)):
            data = np.frombuffer(data, dtype=np.uint8)
        data = np.asarray(data)
        if data.dtype != np.uint8 or data.ndim != 1:
            raise ValidationError("data", f"expected 1-D bytes, got {data.dtype} {data.shape}")
        if data.shape[0] != step * height:
            raise ValidationError("data", f"expected step * height = {step * height} bytes, "
                                          f"got {data.shape[0]}")
        if data.flags.writeable:
            data = data.copy()
            data.flags.writeable = False
        object.__setattr__(self, "step", step)
        object.__setattr__(self, "data", data)
        object.__setattr__(self, "is_bigendian", bool(self.is_bigendian))
        object.__setattr__(self, "stamp_ns", _stamp(self.stamp_ns))
        _str("frame_id", self.frame_id)

    @classmethod
    def from_array(cls, pixels: np.ndarray, encoding: str, stamp_ns: int = 0,
                   frame_id: str = "camera") -> Image:
        """An image from a (height, width[, channels]) array of ``encoding``."""
        if encoding not in IMAGE_ENCODINGS:
            raise ValidationError("encoding", f"expected one of {sorted(IMAGE_ENCODINGS)}, "
                                              f"got {encoding!r}")
        dtype, channels = IMAGE_ENCODINGS[encoding]
        arr = np.ascontiguousarray(pixels, dtype=np.dtype(dtype).newbyteorder("<"))
        if arr.ndim == 2 and channels == 1:
            arr = arr[:, :, None]
        if arr.ndim != 3 or arr.shape[2] != channels:
            raise ValidationError("pixels", f"expected shape (h, w, {channels}) for {encoding}, "
                                            f"got {np.shape(pixels)}")
        h, w = arr.shape[:2]
        return cls(h, w, encoding, arr.reshape(-1).view(np.uint8), None, False, stamp_ns,
                   frame_id)

    def to_array(self) -> np.ndarray:
        """The pixels as a read-only (height, width[, channels]) array."""
        if self.encoding not in IMAGE_ENCODINGS:
            raise ValidationError("encoding", f"cannot view {self.encoding!r} as an array; "
                                              f"known: {sorted(IMAGE_ENCODINGS)}")
        dtype, channels = IMAGE_ENCODINGS[self.encoding]
        dt = np.dtype(dtype).newbyteorder(">" if self.is_bigendian else "<")
        row = self.width * dt.itemsize * channels
        rows = self.data.reshape(self.height, self.step)[:, :row]
        arr = np.ascontiguousarray(rows).view(dt).reshape(self.height, self.width, channels)
        return arr[:, :, 0] if channels == 1 else arr

    def _to_ros(self) -> Any:
        return _t(self.ros_type)(
            header=_header(self.stamp_ns, self.frame_id), height=self.height, width=self.width,
            encoding=self.encoding, is_bigendian=int(self.is_bigendian), step=self.step,
            data=self.data)

    @classmethod
    def _from_ros(cls, m: Any) -> Image:
        stamp_ns, frame_id = _from_header(m.header)
        return cls(int(m.height), int(m.width), m.encoding, m.data, int(m.step),
                   bool(m.is_bigendian), stamp_ns, frame_id)


# ---------------------------------------------------------------- lfh_msgs types


@dataclass(frozen=True, eq=False)
class ConstraintArray:
    """CBF constraint rows at one instant (``constraints``).

    Attributes
    ----------
    constraints
        The rows (``h, grad, hess, group``); all entries finite.
    stamp_ns
        Time the rows hold for [ns].
    frame_id
        Frame of the positions the rows are differentiated in.
    """

    ros_type: ClassVar[str] = "lfh_msgs/msg/ConstraintArray"

    constraints: ConstraintSet
    stamp_ns: int = 0
    frame_id: str = "world"

    def __post_init__(self) -> None:
        c = self.constraints
        if not isinstance(c, ConstraintSet):
            raise ValidationError("constraints", f"expected a ConstraintSet, got {type(c)}")
        for name in ("h", "grad", "hess"):
            if not np.isfinite(getattr(c, name)).all():
                raise ValidationError(name, "expected finite constraint rows")
        if c.m and c.group.max() > _INT32_MAX:
            raise ValidationError("group", f"expected group indices <= {_INT32_MAX}")
        object.__setattr__(self, "stamp_ns", _stamp(self.stamp_ns))
        _str("frame_id", self.frame_id)

    @property
    def dim(self) -> int:
        """Spatial dimension ``d``."""
        return self.constraints.d

    def _to_ros(self) -> Any:
        c = self.constraints
        return _t(self.ros_type)(
            header=_header(self.stamp_ns, self.frame_id), dim=c.d, h=c.h,
            grad=c.grad.reshape(-1), hess=c.hess.reshape(-1), group=c.group.astype(np.int32))

    @classmethod
    def _from_ros(cls, m: Any) -> ConstraintArray:
        stamp_ns, frame_id = _from_header(m.header)
        return cls._from_wire(stamp_ns, frame_id, int(m.dim), m.h, m.grad, m.hess, m.group)

    @classmethod
    def _from_wire(cls, stamp_ns: int, frame_id: str, d: int, h: np.ndarray,
                   grad: np.ndarray, hess: np.ndarray, group: np.ndarray) -> ConstraintArray:
        """From the wire's flat arrays (sizes checked against ``dim`` here)."""
        n = len(h)
        if d not in (2, 3):
            raise ValidationError("dim", f"expected 2 or 3, got {d}")
        for name, arr, size in (("grad", grad, n * d), ("hess", hess, n * d * d),
                                ("group", group, n)):
            if len(arr) != size:
                raise ValidationError(name, f"expected {size} entries for {n} rows in {d} "
                                            f"dimensions, got {len(arr)}")
        rows = ConstraintSet(h, grad.reshape(n, d), hess.reshape(n, d, d),
                             group.astype(np.int64))
        return cls(rows, stamp_ns, frame_id)

    @classmethod
    def _from_checked(cls, stamp_ns: int, frame_id: str, d: int, h: np.ndarray,
                      grad: np.ndarray, hess: np.ndarray, group: np.ndarray) -> ConstraintArray:
        """:meth:`_from_wire` for the fast reader's float64 / int32 arrays, checked once.

        Builds the same values; anything :meth:`_from_wire` would refuse goes to it.
        """
        n = len(h)
        if (d not in (2, 3) or len(grad) != n * d or len(hess) != n * d * d
                or len(group) != n or not (np.isfinite(h).all() and np.isfinite(grad).all()
                                           and np.isfinite(hess).all())
                or (n and group.min() < 0)):
            return cls._from_wire(stamp_ns, frame_id, d, h, grad, hess, group)
        rows = object.__new__(ConstraintSet)
        for name, value in (("h", h), ("grad", grad.reshape(n, d)),
                            ("hess", hess.reshape(n, d, d)), ("group", group.astype(np.int64))):
            object.__setattr__(rows, name, value)
        msg = object.__new__(cls)
        object.__setattr__(msg, "constraints", rows)
        object.__setattr__(msg, "stamp_ns", stamp_ns)
        object.__setattr__(msg, "frame_id", frame_id)
        return msg


@dataclass(frozen=True, eq=False)
class Gains:
    """CBF gains per constraint group (``gains``).

    Attributes
    ----------
    group_names
        Name of each group; group index ``g`` is ``group_names[g]``.
    k1
        (G,) clearance gains [1/s^2], finite and > 0.
    k2
        (G,) approach-rate gains [1/s], finite and > 0.
    source
        Where the gains come from (``"nominal"``, ``"fit:<run>"``).
    stamp_ns
        Time the gains were made [ns].
    """

    ros_type: ClassVar[str] = "lfh_msgs/msg/Gains"

    group_names: tuple[str, ...]
    k1: np.ndarray
    k2: np.ndarray
    source: str = ""
    stamp_ns: int = 0

    def __post_init__(self) -> None:
        if isinstance(self.group_names, str):
            raise ValidationError("group_names", "expected a sequence of names, got one string")
        names = tuple(_str("group_names", n) for n in self.group_names)
        if not names:
            raise ValidationError("group_names", "expected at least one group")
        if any(not n for n in names) or len(set(names)) != len(names):
            raise ValidationError("group_names", f"expected unique non-empty names, got {names}")
        for name in ("k1", "k2"):
            k = _vec(name, getattr(self, name), len(names))
            if (k <= 0).any():
                raise ValidationError(name, f"expected gains > 0, got {k}")
            object.__setattr__(self, name, k)
        object.__setattr__(self, "group_names", names)
        _str("source", self.source)
        object.__setattr__(self, "stamp_ns", _stamp(self.stamp_ns))

    def as_dict(self) -> dict[str, tuple[float, float]]:
        """``{group name: (k1, k2)}``."""
        return {n: (float(a), float(b)) for n, a, b in zip(self.group_names, self.k1, self.k2)}

    def _to_ros(self) -> Any:
        return _t(self.ros_type)(header=_header(self.stamp_ns, ""),
                                 group_names=list(self.group_names), k1=self.k1, k2=self.k2,
                                 source=self.source)

    @classmethod
    def _from_ros(cls, m: Any) -> Gains:
        stamp_ns, _ = _from_header(m.header)
        return cls(tuple(m.group_names), m.k1, m.k2, m.source, stamp_ns)


@dataclass(frozen=True, eq=False)
class Sample:
    """One haptic-loop step with every QP input (``sample``).

    The QP inputs are recorded as the loop saw them, so ``x_p``, ``x_v``,
    ``x_vd`` and ``u_ref`` may hold non-finite values (the loop then reports
    ``BAD_INPUT``); the output ``force_n`` and the scalars must be finite.

    Attributes
    ----------
    stamp_ns
        Sample time [ns].
    t
        Loop time [s] since the loop started.
    x_p, x_v
        (d,) position [m] and velocity [m/s], ``d`` in {2, 3}.
    x_vd
        (d,) operator's commanded velocity [m/s].
    u_ref
        (d,) reference acceleration ``(x_vd - x_v) / dt_ref`` [m/s^2].
    constraints
        The rows the QP used (their own stamp says when they were computed).
    gains
        The gains the QP used; every row's group indexes them.
    k_f
        Force gain [N/(m/s^2)], >= 0.
    dt_ref
        Reference time constant [s], > 0.
    force_n
        (d,) haptic force [N].
    status
        QP status bits (``lfh_casadi.cbf_qp.Status``; ``STATUS_*`` in Sample.msg).
    seq
        Step counter of the loop.
    frame_id
        Frame of the vectors.
    """

    ros_type: ClassVar[str] = "lfh_msgs/msg/Sample"

    stamp_ns: int
    t: float
    x_p: np.ndarray
    x_v: np.ndarray
    x_vd: np.ndarray
    u_ref: np.ndarray
    constraints: ConstraintArray
    gains: Gains
    k_f: float
    dt_ref: float
    force_n: np.ndarray
    status: int = 0
    seq: int = 0
    frame_id: str = "world"

    def __post_init__(self) -> None:
        x_p = _vec("x_p", self.x_p, (2, 3), finite=False)
        d = x_p.shape[0]
        object.__setattr__(self, "x_p", x_p)
        for name in ("x_v", "x_vd", "u_ref"):
            object.__setattr__(self, name, _vec(name, getattr(self, name), d, finite=False))
        object.__setattr__(self, "force_n", _vec("force_n", self.force_n, d))
        if not isinstance(self.constraints, ConstraintArray):
            raise ValidationError("constraints", f"expected a ConstraintArray, "
                                                 f"got {type(self.constraints)}")
        rows = self.constraints.constraints
        if rows.d != d:
            raise ValidationError("constraints", f"expected rows in {d} dimensions (len(x_p)), "
                                                 f"got {rows.d}")
        if not isinstance(self.gains, Gains):
            raise ValidationError("gains", f"expected a Gains, got {type(self.gains)}")
        if rows.m and rows.group.max() >= len(self.gains.group_names):
            raise ValidationError("group", f"row group {rows.group.max()} has no gains "
                                           f"({len(self.gains.group_names)} groups)")
        object.__setattr__(self, "stamp_ns", _stamp(self.stamp_ns))
        object.__setattr__(self, "t", _float("t", self.t))
        object.__setattr__(self, "k_f", _float("k_f", self.k_f, lo=0.0))
        object.__setattr__(self, "dt_ref", _float("dt_ref", self.dt_ref, lo=0.0, lo_open=True))
        object.__setattr__(self, "status", _int("status", self.status, 0, _UINT32))
        object.__setattr__(self, "seq", _int("seq", self.seq, 0, _UINT64))
        _str("frame_id", self.frame_id)

    @property
    def dim(self) -> int:
        """Spatial dimension ``d``."""
        return int(self.x_p.shape[0])

    def _to_ros(self) -> Any:
        return _t(self.ros_type)(
            header=_header(self.stamp_ns, self.frame_id), t=self.t, x_p=self.x_p, x_v=self.x_v,
            x_vd=self.x_vd, u_ref=self.u_ref, constraints=self.constraints._to_ros(),
            gains=self.gains._to_ros(), k_f=self.k_f, dt_ref=self.dt_ref, force_n=self.force_n,
            status=self.status, seq=self.seq)

    @classmethod
    def _from_ros(cls, m: Any) -> Sample:
        stamp_ns, frame_id = _from_header(m.header)
        return cls(stamp_ns, m.t, m.x_p, m.x_v, m.x_vd, m.u_ref,
                   ConstraintArray._from_ros(m.constraints), Gains._from_ros(m.gains),
                   m.k_f, m.dt_ref, m.force_n, int(m.status), int(m.seq), frame_id)


#: Watchdog states of :class:`Status` (``WATCHDOG_*`` in Status.msg).
WATCHDOG_OK, WATCHDOG_WARN, WATCHDOG_TRIPPED = 0, 1, 2


@dataclass(frozen=True, eq=False)
class Status:
    """Health of one node (``status/<node>``).

    Attributes
    ----------
    node
        Node name (letters, digits, ``_``, ``-``).
    rates_hz
        Measured loop / topic rates [Hz], finite and >= 0, by name.
    counters
        Fault and drop counters (>= 0), by name.
    watchdog
        ``WATCHDOG_OK``, ``WATCHDOG_WARN`` or ``WATCHDOG_TRIPPED``.
    message
        Human-readable state.
    stamp_ns
        Time of the report [ns].
    """

    ros_type: ClassVar[str] = "lfh_msgs/msg/Status"

    node: str
    rates_hz: Mapping[str, float] = field(default_factory=dict)
    counters: Mapping[str, int] = field(default_factory=dict)
    watchdog: int = WATCHDOG_OK
    message: str = ""
    stamp_ns: int = 0

    def __post_init__(self) -> None:
        if not isinstance(self.node, str) or NAME_RE.fullmatch(self.node) is None:
            raise ValidationError("node", f"expected letters, digits, '_' or '-', "
                                          f"got {self.node!r}")
        rates = {_str("rates_hz", k): _float(f"rates_hz[{k}]", v, lo=0.0)
                 for k, v in dict(self.rates_hz).items()}
        counters = {_str("counters", k): _int(f"counters[{k}]", v, 0, _UINT64)
                    for k, v in dict(self.counters).items()}
        object.__setattr__(self, "rates_hz", rates)
        object.__setattr__(self, "counters", counters)
        if self.watchdog not in (WATCHDOG_OK, WATCHDOG_WARN, WATCHDOG_TRIPPED):
            raise ValidationError("watchdog", f"expected 0 (ok), 1 (warn) or 2 (tripped), "
                                              f"got {self.watchdog!r}")
        object.__setattr__(self, "watchdog", int(self.watchdog))
        _str("message", self.message)
        object.__setattr__(self, "stamp_ns", _stamp(self.stamp_ns))

    def _to_ros(self) -> Any:
        return _t(self.ros_type)(
            header=_header(self.stamp_ns, ""), node=self.node,
            rate_names=list(self.rates_hz), rates_hz=np.array(list(self.rates_hz.values()),
                                                              dtype=np.float64),
            counter_names=list(self.counters),
            counter_values=np.array(list(self.counters.values()), dtype=np.uint64),
            watchdog=self.watchdog, message=self.message)

    @classmethod
    def _from_ros(cls, m: Any) -> Status:
        stamp_ns, _ = _from_header(m.header)
        for names, values in (("rate_names", "rates_hz"), ("counter_names", "counter_values")):
            if len(getattr(m, names)) != len(getattr(m, values)):
                raise ValidationError(values, f"expected one value per name in {names}")
        rates = dict(zip(m.rate_names, (float(x) for x in m.rates_hz)))
        counters = dict(zip(m.counter_names, (int(x) for x in m.counter_values)))
        if len(rates) != len(m.rate_names) or len(counters) != len(m.counter_names):
            raise ValidationError("rate_names", "expected unique names")
        return cls(m.node, rates, counters, int(m.watchdog), m.message, stamp_ns)


# ---------------------------------------------------------------- encode / decode

Message = (VelocityCommand | State | ConstraintArray | Force | Sample | Gains | Image | Pose
           | Status)

#: Python message class of each ROS 2 type on the bus.
MESSAGE_TYPES: dict[str, type] = {
    cls.ros_type: cls
    for cls in (VelocityCommand, State, ConstraintArray, Force, Sample, Gains, Image, Pose,
                Status)
}


#: The 1 kHz types with a header and two 3-vectors: their fields, for :mod:`bridge.cdr`.
_PAIR_FIELDS: dict[type, tuple[str, str]] = {VelocityCommand: ("vel_m_s", "ang_vel_rad_s"),
                                             Force: ("force_n", "torque_nm")}
_PAIR_TYPES = {cls.ros_type: cls for cls in _PAIR_FIELDS}


def _pair_from(cls: type, stamp_ns: int, frame_id: str, v: tuple[float, ...]) -> Any:
    """A VelocityCommand / Force from already checked values (bypasses re-validation)."""
    msg = object.__new__(cls)
    for name, part in zip(_PAIR_FIELDS[cls], (v[:3], v[3:])):
        arr = np.array(part, dtype=np.float64)
        arr.flags.writeable = False
        object.__setattr__(msg, name, arr)
    object.__setattr__(msg, "stamp_ns", stamp_ns)
    object.__setattr__(msg, "frame_id", frame_id)
    return msg


#: Canonical-bytes readers of :mod:`bridge.cdr` and the constructor they feed, by type.
_FAST_READERS: dict[str, tuple[Callable[[Any], Any], Callable[..., Any]]] = {
    State.ros_type: (cdr.read_odometry, State._from_checked),
    ConstraintArray.ros_type: (cdr.read_rows, ConstraintArray._from_checked),
}


def encode(msg: Message) -> bytes:
    """CDR bytes (little endian, with encapsulation header) of a bus message."""
    pair = _PAIR_FIELDS.get(type(msg))
    if pair is not None:  # the 1 kHz types: struct-packed, the same bytes as rosbags
        a, b = getattr(msg, pair[0]), getattr(msg, pair[1])
        return cdr.pack_stamped_pair(msg.stamp_ns, msg.frame_id,
                                     (float(a[0]), float(a[1]), float(a[2])),
                                     (float(b[0]), float(b[1]), float(b[2])))
    if type(msg) not in MESSAGE_TYPES.values():
        names = [c.__name__ for c in MESSAGE_TYPES.values()]
        raise ValidationError("msg", f"expected one of {names}, got {type(msg).__name__}")
    return bytes(typestore().serialize_cdr(msg._to_ros(), msg.ros_type))


def decode(ros_type: str, payload: bytes | bytearray | memoryview) -> Message:
    """The bus message of ``ros_type`` in ``payload``.

    Raises
    ------
    ValidationError
        ``field="payload"`` if the bytes are not a CDR ``ros_type``, or the
        field whose value is invalid.
    """
    cls = _PAIR_TYPES.get(ros_type)
    if cls is not None:  # canonical bytes of a 1 kHz type: read at fixed offsets
        fast = cdr.unpack_stamped_pair(payload)
        if fast is not None:
            return _pair_from(cls, *fast)
    reader = _FAST_READERS.get(ros_type)
    if reader is not None:  # state and constraints share the loop's receive thread
        parts = reader[0](payload)
        if parts is not None:
            return reader[1](*parts)
    cls = MESSAGE_TYPES.get(ros_type)
    if cls is None:
        raise ValidationError("ros_type", f"expected one of {sorted(MESSAGE_TYPES)}, "
                                          f"got {ros_type!r}")
    try:
        raw = typestore().deserialize_cdr(payload, ros_type)
    except Exception as exc:  # noqa: BLE001 - any failure of the parser means bad bytes
        raise ValidationError("payload", f"not a CDR {ros_type} ({len(payload)} bytes): "
                                         f"{type(exc).__name__}: {exc}") from exc
    return cls._from_ros(raw)


def _pair(cls: type) -> tuple[Callable[[Any], bytes], Callable[[Any], Any]]:
    def enc(msg: Any) -> bytes:
        if not isinstance(msg, cls):
            raise ValidationError("msg", f"expected a {cls.__name__}, got {type(msg).__name__}")
        return encode(msg)

    def dec(payload: bytes | bytearray | memoryview) -> Any:
        return decode(cls.ros_type, payload)

    enc.__doc__ = f"CDR bytes of a :class:`{cls.__name__}` ({cls.ros_type})."
    dec.__doc__ = (f"The :class:`{cls.__name__}` in CDR bytes ({cls.ros_type}); "
                   "raises ValidationError if they are not one.")
    return enc, dec


encode_cmd_vel, decode_cmd_vel = _pair(VelocityCommand)
encode_state, decode_state = _pair(State)
encode_constraints, decode_constraints = _pair(ConstraintArray)
encode_force, decode_force = _pair(Force)
encode_sample, decode_sample = _pair(Sample)
encode_gains, decode_gains = _pair(Gains)
encode_image, decode_image = _pair(Image)
encode_pose, decode_pose = _pair(Pose)
encode_status, decode_status = _pair(Status)


def examples() -> list[Message]:
    """One small valid message of every bus type (for warm-ups and smoke tests)."""
    rows = ConstraintArray(ConstraintSet([0.5], [[-1.0, 0.0, 0.0]], np.zeros((1, 3, 3)), [0]))
    gains = Gains(("walls",), [1.0], [2.0], "nominal")
    v = np.zeros(3)
    return [VelocityCommand(v), State(v, v), rows, Force(v),
            Sample(0, 0.0, v, v, v, v, rows, gains, 1.0, 0.5, v), gains,
            Image(1, 1, "mono8", np.zeros(1, dtype=np.uint8)), Pose(v), Status("warmup")]


def warm_up() -> None:
    """Build the codec of every bus type now, through the generic path too.

    ``rosbags`` generates each type's (de)serializer on first use, which
    takes milliseconds; a node calls this while it starts so that its first
    1 kHz messages do not pay for it.
    """
    store = typestore()
    for msg in examples():
        wire = bytes(store.serialize_cdr(msg._to_ros(), msg.ros_type))
        decode(msg.ros_type, encode(msg))
        type(msg)._from_ros(store.deserialize_cdr(wire, msg.ros_type))
