"""MAVLink's side of the driver without I/O: type masks, frames, decoded messages, signing keys.

* :data:`VELOCITY_YAW_RATE_MASK`: the ``SET_POSITION_TARGET_LOCAL_NED``
  ``type_mask`` of a velocity + yaw-rate setpoint;
* :func:`world_to_ned` and :func:`ned_frd_to_world_flu`: the whole frame
  mapping between the bus world (ENU-like: x east, y north, z up; FLU
  bodies) and MAVLink's local NED with FRD bodies;
* :class:`MavlinkState`, :class:`Heartbeat` and the decoders
  :func:`decode_heartbeat`, :func:`merge_state` (``LOCAL_POSITION_NED``,
  ``ATTITUDE``, ``ODOMETRY`` folded into one state);
* :func:`load_signing_key`: the MAVLink 2 signing key of a file.

The connection, its threads and the commands are :mod:`drivers.vehicles.mavlink`;
pymavlink (the ``mavlink`` extra) is imported by :func:`load_pymavlink` only.
"""

from __future__ import annotations

import hashlib
import math
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from drivers.errors import MissingExtra
from drivers.frames import euler_to_quat_xyzw, xyzw_to_wxyz
from lfh_casadi.errors import ValidationError

# POSITION_TARGET_TYPEMASK bits (common.xml)
_X, _Y, _Z = 1, 2, 4
_VX, _VY, _VZ = 8, 16, 32
_AX, _AY, _AZ = 64, 128, 256
_FORCE, _YAW, _YAW_RATE = 512, 1024, 2048
#: type_mask of a velocity + yaw-rate setpoint (0x05C7 = 1479)
VELOCITY_YAW_RATE_MASK = _X | _Y | _Z | _AX | _AY | _AZ | _YAW

def load_pymavlink() -> tuple[Any, Any]:
    """Return ``(mavutil, the MAVLink 2 ardupilotmega dialect)``, or raise :class:`MissingExtra`."""
    try:
        from pymavlink import mavutil
        from pymavlink.dialects.v20 import ardupilotmega
    except ImportError as exc:
        raise MissingExtra("pymavlink", "mavlink") from exc
    return mavutil, ardupilotmega


# ---------------------------------------------------------------- frames


def world_to_ned(v: np.ndarray) -> np.ndarray:
    """Swap a vector between the world frame (ENU: x east, y north, z up) and NED.

    The map (x, y, z) -> (y, x, -z) is its own inverse, so this also turns a
    NED vector into a world one. Yaw rates flip sign (about up vs about down).
    """
    v = np.asarray(v, dtype=float)
    return np.array([v[1], v[0], -v[2]])


def ned_frd_to_world_flu(q_wxyz: np.ndarray) -> np.ndarray:
    """Attitude of an FRD body in NED (MAVLink ``w, x, y, z``) as FLU body in ENU (``x, y, z, w``).

    ``q_enu_flu = q_enu_ned * q_ned_frd * q_frd_flu`` with ``q_enu_ned`` a half
    turn about (1, 1, 0)/sqrt(2) and ``q_frd_flu`` a half turn about x.
    """
    w, x, y, z = (float(c) for c in q_wxyz)
    # q_ned_frd * q_frd_flu, q_frd_flu = (w 0, x 1, y 0, z 0)
    a = (-x, w, z, -y)
    # q_enu_ned * a, q_enu_ned = (0, s, s, 0)
    s = math.sqrt(0.5)
    aw, ax, ay, az = a
    qw = -s * ax - s * ay
    qx = s * aw + s * az
    qy = s * aw - s * az
    qz = s * ay - s * ax
    return np.array([qx, qy, qz, qw])


def _rotate_wxyz(q: np.ndarray, v: np.ndarray) -> np.ndarray:
    w, x, y, z = q
    r = np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                  [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                  [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])
    return r @ np.asarray(v, dtype=float)


# ---------------------------------------------------------------- state


@dataclass(frozen=True, eq=False)
class MavlinkState:
    """What the vehicle last reported (MAVLink frames, SI units).

    Attributes
    ----------
    pos_ned_m
        (3,) local position, NED [m].
    vel_ned_m_s
        (3,) velocity, NED [m/s].
    quat_ned_frd_wxyz
        (4,) attitude of the FRD body in NED, ``w, x, y, z``.
    ang_vel_frd_rad_s
        (3,) body rates (roll, pitch, yaw rate) [rad/s].
    t_monotonic
        When the newest of these fields arrived (``time.monotonic``).
    source
        The message that updated it last (``"LOCAL_POSITION_NED"``,
        ``"ATTITUDE"``, ``"ODOMETRY"``).
    """

    pos_ned_m: np.ndarray
    vel_ned_m_s: np.ndarray
    quat_ned_frd_wxyz: np.ndarray
    ang_vel_frd_rad_s: np.ndarray
    t_monotonic: float
    source: str


@dataclass(frozen=True)
class Heartbeat:
    """The vehicle's last ``HEARTBEAT``, decoded."""

    autopilot: int
    vehicle_type: int
    armed: bool
    mode: str
    base_mode: int
    custom_mode: int
    system_status: int
    system: int
    component: int
    t_monotonic: float


def load_signing_key(path: str | Path) -> bytes:
    """Read the 32-byte MAVLink 2 secret key stored in a file.

    The file holds 32 raw bytes, 64 hex digits, or a passphrase whose SHA-256
    is the key (the convention of MAVProxy's ``signing setup PASSPHRASE``).

    Raises
    ------
    ValidationError
        If the file is empty or cannot be read.
    """
    path = Path(path)
    try:
        raw = path.read_bytes()
    except OSError as exc:
        raise ValidationError("signing_key", f"cannot read {path}: {exc.strerror}") from exc
    if len(raw) == 32:
        return raw
    text = raw.decode("utf-8", errors="strict").strip() if raw else ""
    if not text:
        raise ValidationError("signing_key", f"{path} is empty; expected 32 bytes, 64 hex "
                                             "digits or a passphrase")
    if re.fullmatch(r"[0-9a-fA-F]{64}", text):
        return bytes.fromhex(text)
    return hashlib.sha256(text.encode("utf-8")).digest()


def decode_heartbeat(msg: Any, now: float) -> Heartbeat | None:
    """Return the :class:`Heartbeat` of a ``HEARTBEAT``, or ``None`` if not from a vehicle.

    Ground stations and companion computers (``MAV_TYPE_GCS``,
    ``MAV_TYPE_ONBOARD_CONTROLLER``, autopilot invalid) are not the vehicle.
    """
    mavutil, mav2 = load_pymavlink()
    if msg.autopilot == mav2.MAV_AUTOPILOT_INVALID or msg.type in (
            mav2.MAV_TYPE_GCS, mav2.MAV_TYPE_ONBOARD_CONTROLLER):
        return None
    return Heartbeat(int(msg.autopilot), int(msg.type),
                     bool(msg.base_mode & mav2.MAV_MODE_FLAG_SAFETY_ARMED),
                     mavutil.mode_string_v10(msg), int(msg.base_mode), int(msg.custom_mode),
                     int(msg.system_status), msg.get_srcSystem(), msg.get_srcComponent(), now)


def merge_state(old: MavlinkState | None, kind: str, msg: Any,
                now: float) -> MavlinkState | None:
    """Fold one state message into the previous state.

    Parameters
    ----------
    old
        The state so far (``None``: at rest at the origin, level).
    kind
        ``"LOCAL_POSITION_NED"`` (position, velocity), ``"ATTITUDE"``
        (attitude, rates) or ``"ODOMETRY"`` (all four; a body-FRD velocity
        is rotated into NED).
    msg
        The pymavlink message.
    now
        Its receive time (``time.monotonic``).

    Returns
    -------
    MavlinkState or None
        The new state; ``None`` for an ``ODOMETRY`` in a frame other than
        local NED/FRD.

    Raises
    ------
    ValidationError
        If a value is not finite.
    """
    _, mav2 = load_pymavlink()
    pos = old.pos_ned_m if old else np.zeros(3)
    vel = old.vel_ned_m_s if old else np.zeros(3)
    q = old.quat_ned_frd_wxyz if old else np.array([1.0, 0.0, 0.0, 0.0])
    rates = old.ang_vel_frd_rad_s if old else np.zeros(3)
    if kind == "LOCAL_POSITION_NED":
        pos = np.array([msg.x, msg.y, msg.z], dtype=float)
        vel = np.array([msg.vx, msg.vy, msg.vz], dtype=float)
    elif kind == "ATTITUDE":
        q = xyzw_to_wxyz(euler_to_quat_xyzw(msg.roll, msg.pitch, msg.yaw))
        rates = np.array([msg.rollspeed, msg.pitchspeed, msg.yawspeed], dtype=float)
    else:  # ODOMETRY
        if msg.frame_id not in (mav2.MAV_FRAME_LOCAL_NED, mav2.MAV_FRAME_LOCAL_FRD):
            return None
        pos = np.array([msg.x, msg.y, msg.z], dtype=float)
        q = np.array(msg.q, dtype=float)
        q = q / np.linalg.norm(q) if np.linalg.norm(q) > 0 else np.array([1.0, 0, 0, 0])
        vel = np.array([msg.vx, msg.vy, msg.vz], dtype=float)
        if msg.child_frame_id == mav2.MAV_FRAME_BODY_FRD:
            vel = _rotate_wxyz(q, vel)
        rates = np.array([msg.rollspeed, msg.pitchspeed, msg.yawspeed], dtype=float)
    if not all(np.all(np.isfinite(a)) for a in (pos, vel, q, rates)):
        raise ValidationError(kind, "a value is not finite")
    return MavlinkState(pos, vel, q, rates, now, kind)
