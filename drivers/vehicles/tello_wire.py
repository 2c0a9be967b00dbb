r"""The Tello SDK's formats: state packets and ``rc`` sticks, and the frame mapping (no I/O).

Wire format (Tello SDK 1.3 / 2.0, plain ASCII over UDP)
------------------------------------------------------
* **rc a b c d** sets the four stick channels, integers in ``-100..100``:
  ``a`` left(-)/right(+), ``b`` back(-)/forward(+), ``c`` down(-)/up(+),
  ``d`` yaw counter-clockwise(-)/clockwise(+). :func:`world_to_rc` computes
  them from a world-frame velocity.
* **State** packets: ``key:value;`` pairs ending in ``\r\n``, e.g.
  ``pitch:0;roll:0;yaw:12;vgx:3;vgy:0;vgz:0;templ:60;temph:62;tof:10;h:0;
  bat:87;baro:41.37;time:0;agx:0.00;agy:0.00;agz:-1000.00;`` (SDK 2.0 adds
  ``mid;x;y;z;mpry`` for mission pads). Units: angles [deg], ``vg*`` [dm/s]
  (the SDK leaves this unit unstated; :func:`tello_to_world` takes it as a
  parameter), ``tof``/``h`` [cm], ``bat`` [%], ``baro`` [m], ``time`` [s]
  of motor run time, ``ag*`` [mg]. :func:`parse_state` validates them.

The commands, their replies and the sockets are :mod:`drivers.vehicles.tello`.

Frames
------
:func:`world_to_rc` and :func:`tello_to_world` are the whole frame
mapping. The bus world frame for a Tello is its takeoff frame: x forward
at yaw 0, y left, z up (ENU-like, z up). The Tello's own frame for ``yaw``
and ``vg*`` is taken as x forward, y right, z down with yaw clockwise
(NED-like, as the Tello reports yaw); ``rc`` is body-frame.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from lfh_casadi.errors import ValidationError

#: Keys every state packet must carry.
REQUIRED_STATE_KEYS = ("pitch", "roll", "yaw", "vgx", "vgy", "vgz", "h", "bat")


# ---------------------------------------------------------------- state packets


@dataclass(frozen=True)
class TelloState:
    """One parsed state packet (units as the SDK sends them, named).

    Attributes
    ----------
    pitch_deg, roll_deg, yaw_deg
        Attitude [deg]; yaw clockwise from the heading at power-on.
    vel_units
        ``(vgx, vgy, vgz)`` as sent (x forward, y right, z down; see
        :func:`tello_to_world` for the unit).
    height_cm
        Height above the takeoff point ``h`` [cm].
    battery_pct
        Battery ``bat`` [%].
    tof_cm
        Time-of-flight ground distance [cm] (``nan`` if absent).
    baro_m
        Barometric altitude [m] (``nan`` if absent).
    motor_time_s
        Motor run time [s] (``nan`` if absent).
    acc_mg
        ``(agx, agy, agz)`` [mg] (``nan`` if absent).
    fields
        Every numeric field of the packet by key (``mpry`` excluded).
    """

    pitch_deg: float
    roll_deg: float
    yaw_deg: float
    vel_units: tuple[float, float, float]
    height_cm: float
    battery_pct: float
    tof_cm: float = math.nan
    baro_m: float = math.nan
    motor_time_s: float = math.nan
    acc_mg: tuple[float, float, float] = (math.nan, math.nan, math.nan)
    fields: dict[str, float] = field(default_factory=dict, compare=False)


def parse_state(packet: bytes | str) -> TelloState:
    r"""Parse and validate one state packet.

    Parameters
    ----------
    packet
        The datagram, e.g. ``b"pitch:0;roll:0;yaw:12;...;\r\n"``.

    Raises
    ------
    ValidationError
        If it is not ASCII ``key:value;`` pairs, a required key
        (:data:`REQUIRED_STATE_KEYS`) is missing, a value is not a finite
        number, or a value is out of range (angles beyond ±360°, battery
        outside 0..100 %).
    """
    if isinstance(packet, (bytes, bytearray)):
        try:
            text = bytes(packet).decode("ascii")
        except UnicodeDecodeError as exc:
            raise ValidationError("packet", f"expected ASCII, got {bytes(packet[:40])!r}") from exc
    else:
        text = packet
    text = text.strip()
    if not text:
        raise ValidationError("packet", "expected 'key:value;' pairs, got an empty packet")
    values: dict[str, float] = {}
    for chunk in text.split(";"):
        chunk = chunk.strip()
        if not chunk:
            continue
        key, sep, raw = chunk.partition(":")
        if not sep or not key:
            raise ValidationError("packet", f"expected 'key:value', got {chunk[:40]!r}")
        if key == "mpry":  # mission-pad pitch,roll,yaw triple: not used
            continue
        try:
            value = float(raw)
        except ValueError:
            raise ValidationError(key, f"expected a number, got {raw[:20]!r}") from None
        if not math.isfinite(value):
            raise ValidationError(key, f"expected a finite number, got {raw!r}")
        values[key] = value
    missing = [k for k in REQUIRED_STATE_KEYS if k not in values]
    if missing:
        raise ValidationError("packet", f"missing keys {missing} in {text[:60]!r}")
    for key in ("pitch", "roll", "yaw"):
        if abs(values[key]) > 360.0:
            raise ValidationError(key, f"expected an angle in [-360, 360] deg, got {values[key]}")
    if not 0.0 <= values["bat"] <= 100.0:
        raise ValidationError("bat", f"expected a battery level in [0, 100] %, "
                                     f"got {values['bat']}")
    nan = math.nan
    return TelloState(
        values["pitch"], values["roll"], values["yaw"],
        (values["vgx"], values["vgy"], values["vgz"]), values["h"], values["bat"],
        values.get("tof", nan), values.get("baro", nan), values.get("time", nan),
        (values.get("agx", nan), values.get("agy", nan), values.get("agz", nan)), values)


# ---------------------------------------------------------------- frames


def world_to_rc(vel_world_m_s: np.ndarray, yaw_rate_rad_s: float, yaw_rad: float,
                full_scale_m_s: float, full_scale_yaw_rad_s: float) -> tuple[int, int, int, int]:
    """Return the ``rc a b c d`` sticks of a world-frame velocity command (direction kept).

    Parameters
    ----------
    vel_world_m_s
        (3,) commanded velocity in the world frame (x forward at yaw 0,
        y left, z up) [m/s].
    yaw_rate_rad_s
        Commanded yaw rate about world z (counter-clockwise seen from above) [rad/s].
    yaw_rad
        The drone's current heading in the world frame (counter-clockwise) [rad].
    full_scale_m_s, full_scale_yaw_rad_s
        Speed and yaw rate that stick value 100 gives.

    Returns
    -------
    tuple of int
        ``(a, b, c, d)``: right, forward, up, clockwise yaw, each in
        ``-100..100``; non-finite inputs give 0.

    Notes
    -----
    A velocity beyond full scale is scaled down as a vector (all three
    translation sticks by one factor, so that the largest is ±100), as the
    MAVLink node scales a command above ``max_speed_m_s``: the direction is
    kept. Clamping each stick on its own would turn it (world ``(3, -1)``
    at heading 90° would fly 45° off the body axis instead of 18.4°). The
    yaw stick is clamped on its own (it is a separate axis).
    """
    vx, vy, vz = (float(v) for v in vel_world_m_s)
    if not all(math.isfinite(v) for v in (vx, vy, vz)):
        vx = vy = vz = 0.0
    c, s = math.cos(yaw_rad), math.sin(yaw_rad)
    forward = c * vx + s * vy
    left = -s * vx + c * vy
    sticks = [100.0 * v / full_scale_m_s for v in (-left, forward, vz)]
    peak = max(abs(v) for v in sticks)
    if peak > 100.0:
        sticks = [v * (100.0 / peak) for v in sticks]

    def stick(value: float) -> int:
        if not math.isfinite(value):
            return 0
        return int(max(-100, min(100, round(value))))

    yaw = 100.0 * -yaw_rate_rad_s / full_scale_yaw_rad_s
    return (stick(sticks[0]), stick(sticks[1]), stick(sticks[2]), stick(yaw))


def tello_to_world(state: TelloState, vel_unit_m_s: float = 0.1) -> tuple[np.ndarray, float]:
    """World-frame velocity [m/s] and heading [rad] of a state packet.

    Parameters
    ----------
    state
        A parsed packet.
    vel_unit_m_s
        Metres per second of one ``vg*`` unit (0.1: decimetres per second).

    Returns
    -------
    vel_world_m_s, yaw_rad
        (3,) velocity in the world frame (x forward at yaw 0, y left, z up)
        and the heading counter-clockwise from world x.
    """
    vgx, vgy, vgz = state.vel_units
    vel = np.array([vgx, -vgy, -vgz], dtype=float) * vel_unit_m_s
    return vel, -math.radians(state.yaw_deg)
