"""Bus payloads: typed Python messages and their CDR encoding.

Every payload on the bus is a CDR-encoded ROS 2 message (little endian, with
the 4-byte encapsulation header), serialized by the ``rosbags`` library
without a ROS install; the 1 kHz types take a faster road to the same bytes
(:mod:`bridge.cdr`, canonical bytes only, anything else goes to rosbags).
Standard types are used where one fits (:mod:`bridge.messages.standard`); the
project's own types (:mod:`bridge.messages.lfh`) live in the ROS 2 package
``lfh_msgs`` whose ``.msg`` files ship in ``bridge/msg/lfh_msgs/msg`` (build
it with ``colcon build`` to read our topics from ROS 2). This module gathers
them all with their encoding; the key each message travels on is in
:mod:`bridge.keys`.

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

from collections.abc import Callable
from typing import Any

import numpy as np

from bridge import cdr

# the types and the typestore are defined in these modules and used from here
from bridge.messages.base import (
    LFH_TYPES,
    MSG_PACKAGE_DIR,
    ROS_STORE,
    SAMPLE_V1,
    msg_definitions,
    typestore,
)
from bridge.messages.lfh import (
    WATCHDOG_OK,
    WATCHDOG_TRIPPED,
    WATCHDOG_WARN,
    ClockOffsets,
    ConstraintArray,
    Gains,
    Replay,
    Sample,
    Status,
)
from bridge.messages.standard import IMAGE_ENCODINGS, Force, Image, Pose, State, VelocityCommand
from lfh_casadi.constraints.rows import ConstraintSet
from lfh_casadi.errors import ValidationError

__all__ = [
    "ClockOffsets", "ConstraintArray", "Force", "Gains", "IMAGE_ENCODINGS", "Image", "LFH_TYPES",
    "MESSAGE_TYPES", "MSG_PACKAGE_DIR", "Message", "Pose", "ROS_STORE", "Replay", "Sample", "State",
    "Status", "VelocityCommand", "WATCHDOG_OK", "WATCHDOG_TRIPPED", "WATCHDOG_WARN", "decode",
    "decode_clock_offsets", "decode_cmd_vel", "decode_constraints", "decode_force",
    "decode_gains", "decode_image",
    "decode_pose", "decode_replay", "decode_sample", "decode_state", "decode_status", "encode",
    "encode_clock_offsets", "encode_cmd_vel", "encode_constraints", "encode_force",
    "encode_gains", "encode_image",
    "encode_pose", "encode_replay", "encode_sample", "encode_state", "encode_status", "examples",
    "msg_definitions", "typestore", "warm_up", "SAMPLE_V1",
]

# ---------------------------------------------------------------- encode / decode

Message = (VelocityCommand | State | ConstraintArray | Force | Sample | Gains | Image | Pose
           | Status | Replay | ClockOffsets)

#: Python message class of each ROS 2 type on the bus.
MESSAGE_TYPES: dict[str, type] = {
    cls.ros_type: cls
    for cls in (VelocityCommand, State, ConstraintArray, Force, Sample, Gains, Image, Pose,
                Status, Replay, ClockOffsets)
}


#: The 1 kHz types with a header and two 3-vectors: their fields, for :mod:`bridge.cdr`.
_PAIR_FIELDS: dict[type, tuple[str, str]] = {VelocityCommand: ("vel_m_s", "ang_vel_rad_s"),
                                             Force: ("force_n", "torque_nm")}
_PAIR_TYPES = {cls.ros_type: cls for cls in _PAIR_FIELDS}


def _pair_from(cls: type, stamp_ns: int, frame_id: str, v: tuple[float, ...]) -> Any:
    """Return a VelocityCommand / Force from already checked values (bypasses re-validation)."""
    msg = object.__new__(cls)
    for name, part in zip(_PAIR_FIELDS[cls], (v[:3], v[3:]), strict=True):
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
    Pose.ros_type: (cdr.read_pose, Pose._from_checked),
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
    """Return the bus message of ``ros_type`` in ``payload``.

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
        raw = _legacy(ros_type, payload)
        if raw is None:
            raise ValidationError("payload", f"not a CDR {ros_type} ({len(payload)} bytes): "
                                             f"{type(exc).__name__}: {exc}") from exc
    return cls._from_ros(raw)


def _legacy(ros_type: str, payload: bytes | bytearray | memoryview) -> Any:
    """Return a ``Sample`` recorded before ``f_max`` (``f_max`` unknown), else None."""
    if ros_type != Sample.ros_type:
        return None
    try:
        return typestore().deserialize_cdr(payload, SAMPLE_V1)
    except Exception:  # noqa: BLE001
        return None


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
encode_replay, decode_replay = _pair(Replay)
encode_clock_offsets, decode_clock_offsets = _pair(ClockOffsets)


def examples() -> list[Message]:
    """One small valid message of every bus type (for warm-ups and smoke tests)."""
    rows = ConstraintArray(ConstraintSet([0.5], [[-1.0, 0.0, 0.0]], np.zeros((1, 3, 3)), [0]))
    gains = Gains(("walls",), [1.0], [2.0], "nominal")
    v = np.zeros(3)
    return [VelocityCommand(v), State(v, v), rows, Force(v),
            Sample(0, 0.0, v, v, v, v, rows, gains, 1.0, 0.5, v), gains,
            Image(1, 1, "mono8", np.zeros(1, dtype=np.uint8)), Pose(v), Status("warmup"),
            Replay(0.0, 1.0, v, v), ClockOffsets({"h": (0, 0)})]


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
