"""What every bus message type shares: the typestore and the field checks.

The ``rosbags`` typestore (ROS 2 standard types plus ``lfh_msgs``), the
helpers that validate a field when a message is built (raising
:class:`~lfh_casadi.errors.ValidationError` naming it) and the header and
vector conversions. The types are in :mod:`bridge.messages.standard` and
:mod:`bridge.messages.lfh`; use them through :mod:`bridge.messages`.
"""

from __future__ import annotations

import functools
import math
import re
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
from rosbags.typesys import Stores, get_types_from_msg, get_typestore
from rosbags.typesys.store import Typestore

from lfh_casadi.errors import ValidationError

#: Where the ``lfh_msgs`` package lives (``package.xml``, ``msg/*.msg``).
MSG_PACKAGE_DIR = Path(__file__).resolve().parents[1] / "msg" / "lfh_msgs"
#: ROS 2 distribution whose standard message definitions we use.
ROS_STORE = Stores.ROS2_JAZZY
#: ``Sample`` as recorded before its last field ``f_max`` (decoding only).
SAMPLE_V1 = "lfh_msgs/msg/SampleV1"
#: The project's own message types, in dependency order.
LFH_TYPES = (
    "lfh_msgs/msg/ClockOffsets",
    "lfh_msgs/msg/ConstraintArray",
    "lfh_msgs/msg/Gains",
    "lfh_msgs/msg/Replay",
    "lfh_msgs/msg/Sample",
    "lfh_msgs/msg/Status",
)

_UINT32 = 2**32
_UINT64 = 2**64
_INT32_MAX = 2**31 - 1
_NS = 1_000_000_000


def msg_definitions() -> dict[str, str]:
    """Return the ``.msg`` text of every ``lfh_msgs`` type, by full type name."""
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
    """Return the bus typestore: ROS 2 standard types plus ``lfh_msgs`` (built once).

    It also holds :data:`SAMPLE_V1`, the ``Sample`` of recordings made
    before its last field ``f_max`` (the same definition without that line),
    so those recordings still decode.
    """
    store = get_typestore(ROS_STORE)
    types: dict[str, Any] = {}
    defs = msg_definitions()
    for name, text in defs.items():
        types.update(get_types_from_msg(text, name))
    v1 = re.sub(r"^float64 f_max\b.*$", "", defs["lfh_msgs/msg/Sample"], flags=re.M)
    types.update(get_types_from_msg(v1, SAMPLE_V1))
    store.register(types)
    return store


def _t(name: str) -> Any:
    return typestore().types[name]


# ---------------------------------------------------------------- validation


def _vec(name: str, value: Any, n: int | Sequence[int] | None = None,
         finite: bool = True) -> np.ndarray:
    """Return a float64 1-D copy of ``value``, length ``n`` (or one of ``n``)."""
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
