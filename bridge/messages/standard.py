"""The standard ROS 2 types of the bus: command, state, force, pose, image.

Use them through :mod:`bridge.messages` (which encodes and decodes them).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any, ClassVar

import numpy as np

from bridge.messages.base import (
    _UINT32,
    _from_header,
    _header,
    _int,
    _quat,
    _rotate,
    _stamp,
    _str,
    _t,
    _vec,
    _vec3,
    _vector3,
    _xyz,
)
from lfh_casadi.errors import ValidationError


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

    @classmethod
    def _from_checked(cls, stamp_ns: int, frame_id: str, pose7: Sequence[float]) -> Pose:
        """Return the pose of the fast reader's finite numbers (:func:`bridge.cdr.read_pose`).

        The same checks as :meth:`__post_init__` that can fail on finite
        numbers (the quaternion's norm), the same normalisation; mocap bodies
        stream at 120-240 Hz each.
        """
        pos = np.array(pose7[:3], dtype=np.float64)
        pos.flags.writeable = False
        msg = object.__new__(cls)
        object.__setattr__(msg, "pos_m", pos)
        object.__setattr__(msg, "quat_xyzw", _quat("quat_xyzw", pose7[3:7]))
        object.__setattr__(msg, "stamp_ns", stamp_ns)
        object.__setattr__(msg, "frame_id", frame_id)
        return msg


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
        """Return an image from a (height, width[, channels]) array of ``encoding``."""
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
        """Return the pixels as a read-only (height, width[, channels]) array."""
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
