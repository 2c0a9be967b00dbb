"""A MAVLink 2 vehicle peer (pymavlink): heartbeats, telemetry, setpoints integrated.

It plays a PX4 (or ArduPilot copter) autopilot on loopback with the real
wire format: MAVLink 2 frames, ``HEARTBEAT`` at 1 Hz (armed flag and mode in
``base_mode`` / ``custom_mode`` as the autopilot encodes them),
``LOCAL_POSITION_NED`` and ``ATTITUDE`` (optionally ``ODOMETRY``) at
``rate_hz`` (10 Hz by default, an autopilot's usual stream rate) until a
``MAV_CMD_SET_MESSAGE_INTERVAL`` sets a message's own interval. It answers
``COMMAND_LONG`` arm/disarm, ``DO_SET_MODE``, ``NAV_LAND`` and
``SET_MESSAGE_INTERVAL`` with ``COMMAND_ACK`` (``refuse_intervals`` names
messages it refuses with ``MAV_RESULT_DENIED``; ``ignore_intervals`` acks
them but keeps its rate, as an autopilot capped by its stream settings;
``silent_intervals`` drops the command unanswered). With a signing key it
accepts only frames signed with that key. The ids of every heartbeat it
hears are in :attr:`MavlinkVehicle.heartbeat_ids`. When armed in OFFBOARD (PX4) or
GUIDED (ArduPilot), tracks the velocity of ``SET_POSITION_TARGET_LOCAL_NED``
messages whose ``type_mask`` asks for velocity, with a first-order lag
``tau_s``. Like the real autopilots it holds (zero velocity) when setpoints
stop for ``offboard_timeout_s``. Every setpoint is logged with its receive
time in :attr:`MavlinkVehicle.setpoints`.
"""

from __future__ import annotations

import math
import threading
import time
from dataclasses import dataclass

from pymavlink import mavutil
from pymavlink.dialects.v20 import ardupilotmega as mav2

from tests.support.peers.threaded import ThreadedPeer

_VEL_BITS = 8 | 16 | 32
_MESSAGE_NAMES = {mav2.MAVLINK_MSG_ID_LOCAL_POSITION_NED: "LOCAL_POSITION_NED",
                  mav2.MAVLINK_MSG_ID_ATTITUDE: "ATTITUDE",
                  mav2.MAVLINK_MSG_ID_ODOMETRY: "ODOMETRY"}


@dataclass(frozen=True)
class Setpoint:
    """One received ``SET_POSITION_TARGET_LOCAL_NED``."""

    t: float
    frame: int
    type_mask: int
    vel_ned_m_s: tuple[float, float, float]
    yaw_rate_rad_s: float
    target_system: int
    signed: bool


class MavlinkVehicle(ThreadedPeer):
    """A simulated autopilot on a pymavlink connection (own socket and thread).

    Parameters
    ----------
    address
        pymavlink connection string (``udpout:127.0.0.1:P`` sends to a driver
        listening there; ``udpin:127.0.0.1:P`` waits for the driver).
    autopilot
        ``"px4"`` or ``"ardupilot"``.
    armed, mode
        Initial arming state and mode name.
    rate_hz
        Telemetry rate.
    tau_s
        Velocity lag [s] (0: the setpoint is the velocity).
    odometry
        Also send ``ODOMETRY`` (velocity in the body FRD frame).
    signing_key
        Require MAVLink 2 signing with this key (unsigned messages are dropped).
    refuse_intervals, ignore_intervals, silent_intervals
        Message names whose ``SET_MESSAGE_INTERVAL`` is denied, acked but not
        applied, or left unanswered.
    pos_ned_m
        Start position, local NED [m].
    """

    def __init__(self, address: str, autopilot: str = "px4", armed: bool = False,
                 mode: str | None = None, rate_hz: float = 10.0, tau_s: float = 0.05,
                 offboard_timeout_s: float = 0.5, odometry: bool = False,
                 signing_key: bytes | None = None, system: int = 1, component: int = 1,
                 pos_ned_m: tuple[float, float, float] = (0.0, 0.0, 0.0),
                 refuse_intervals: tuple[str, ...] = (), ignore_intervals: tuple[str, ...] = (),
                 silent_intervals: tuple[str, ...] = ()) -> None:
        self.conn = mavutil.mavlink_connection(address, source_system=system,
                                               source_component=component)
        self.conn.mav = mav2.MAVLink(self.conn, srcSystem=system, srcComponent=component)
        self.conn.mav.robust_parsing = True
        self.conn.WIRE_PROTOCOL_VERSION = "2.0"
        self.conn.first_byte = False
        if signing_key is not None:
            self.conn.setup_signing(signing_key, sign_outgoing=True, link_id=1)
        self.px4 = autopilot == "px4"
        self.mode = mode or ("POSCTL" if self.px4 else "LOITER")
        self.armed = armed
        self.rate_hz = rate_hz
        self.tau_s = tau_s
        self.offboard_timeout_s = offboard_timeout_s
        self.odometry = odometry
        self.pos = [float(c) for c in pos_ned_m]
        self.vel = [0.0, 0.0, 0.0]
        self.yaw = 0.0
        self.yaw_rate = 0.0
        self.setpoints: list[Setpoint] = []
        self.commands: list[tuple[float, int, tuple[float, ...]]] = []
        self.gcs_heartbeats: list[float] = []
        self.heartbeat_ids: set[tuple[int, int]] = set()
        self.refuse_intervals = set(refuse_intervals)
        self.ignore_intervals = set(ignore_intervals)
        self.silent_intervals = set(silent_intervals)
        #: message name -> period [s] set by SET_MESSAGE_INTERVAL
        self.intervals_s: dict[str, float] = {}
        #: message name -> send times (``time.monotonic``)
        self.sent: dict[str, list[float]] = {}
        self._next_send: dict[str, float] = {}
        self.bad_data = 0
        self.trajectory: list[tuple[float, float, float, float]] = []   # t, north, east, down
        self._lock = threading.Lock()
        self._t0 = time.monotonic()
        super().__init__("mavlink-vehicle")

    def _close(self) -> None:
        self.conn.close()

    @property
    def active(self) -> bool:
        """Whether setpoints are followed (armed in OFFBOARD / GUIDED)."""
        return self.armed and self.mode == ("OFFBOARD" if self.px4 else "GUIDED")

    def snapshot(self) -> tuple[list[float], list[float]]:
        """Current (position NED, velocity NED)."""
        with self._lock:
            return list(self.pos), list(self.vel)

    # ------------------------------------------------------------ internals

    def _run(self) -> None:
        last = time.monotonic()
        next_hb = last
        while not self._stop.is_set():
            while True:
                try:
                    msg = self.conn.recv_match(blocking=False)
                except Exception:  # noqa: BLE001 - bad bytes
                    self.bad_data += 1
                    continue
                if msg is None:
                    break
                self._on_message(msg)
            now = time.monotonic()
            self._integrate(now, now - last)
            last = now
            if now >= next_hb:
                next_hb = now + 1.0
                self._send_heartbeat()
            self._send_telemetry(now)
            self.conn.select(0.002)

    def _on_message(self, msg) -> None:
        kind = msg.get_type()
        now = time.monotonic()
        if kind == "BAD_DATA":
            self.bad_data += 1
        elif kind == "HEARTBEAT":
            self.gcs_heartbeats.append(now)
            self.heartbeat_ids.add((msg.get_srcSystem(), msg.get_srcComponent()))
        elif kind == "SET_POSITION_TARGET_LOCAL_NED":
            with self._lock:
                self.setpoints.append(Setpoint(now, msg.coordinate_frame, msg.type_mask,
                                               (msg.vx, msg.vy, msg.vz), msg.yaw_rate,
                                               msg.target_system, bool(msg._signed)))
        elif kind == "COMMAND_LONG":
            self._on_command(msg, now)

    def _on_command(self, msg, now: float) -> None:
        params = (msg.param1, msg.param2, msg.param3, msg.param4, msg.param5, msg.param6,
                  msg.param7)
        self.commands.append((now, msg.command, params))
        result = mav2.MAV_RESULT_ACCEPTED
        if msg.command == mav2.MAV_CMD_COMPONENT_ARM_DISARM:
            self.armed = params[0] == 1.0
        elif msg.command == mav2.MAV_CMD_DO_SET_MODE:
            name = self._mode_name(int(params[1]), int(params[2]))
            if name is None:
                result = mav2.MAV_RESULT_DENIED
            else:
                self.mode = name
        elif msg.command == mav2.MAV_CMD_NAV_LAND:
            self.mode = "LAND"
        elif msg.command == mav2.MAV_CMD_SET_MESSAGE_INTERVAL:
            name = _MESSAGE_NAMES.get(int(params[0]))
            if name in self.silent_intervals:
                return
            if name is None:
                result = mav2.MAV_RESULT_FAILED
            elif name in self.refuse_intervals:
                result = mav2.MAV_RESULT_DENIED
            elif name not in self.ignore_intervals:
                if params[1] > 0:
                    self.intervals_s[name] = params[1] * 1e-6
                    if name == "ODOMETRY":
                        self.odometry = True
                elif params[1] == 0:
                    self.intervals_s.pop(name, None)
        else:
            result = mav2.MAV_RESULT_UNSUPPORTED
        self.conn.mav.command_ack_send(msg.command, result)

    def _mode_name(self, main: int, sub: int) -> str | None:
        if self.px4:
            for name, (_, m, s) in mavutil.px4_map.items():
                if (m, s) == (main, sub):
                    return name
            return None
        return (mavutil.mode_mapping_bynumber(mav2.MAV_TYPE_QUADROTOR) or {}).get(main)

    def _custom_mode(self) -> int:
        if self.px4:
            _, main, sub = mavutil.px4_map[self.mode]
            return (main << 16) | (sub << 24)
        return mavutil.mode_mapping_byname(mav2.MAV_TYPE_QUADROTOR)[self.mode]

    def _integrate(self, now: float, dt: float) -> None:
        target = (0.0, 0.0, 0.0)
        rate = 0.0
        with self._lock:
            last = self.setpoints[-1] if self.setpoints else None
        if (self.active and last is not None and now - last.t <= self.offboard_timeout_s
                and last.type_mask & _VEL_BITS == 0
                and last.frame == mav2.MAV_FRAME_LOCAL_NED):
            target, rate = last.vel_ned_m_s, last.yaw_rate_rad_s
        a = 1.0 if self.tau_s <= 0 else min(1.0, dt / self.tau_s)
        with self._lock:
            for i in range(3):
                self.vel[i] += a * (target[i] - self.vel[i])
                self.pos[i] += self.vel[i] * dt
            self.yaw_rate = rate
            self.yaw = (self.yaw + rate * dt + math.pi) % (2 * math.pi) - math.pi

    def _send_heartbeat(self) -> None:
        base = mav2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | (
            mav2.MAV_MODE_FLAG_SAFETY_ARMED if self.armed else 0)
        autopilot = mav2.MAV_AUTOPILOT_PX4 if self.px4 else mav2.MAV_AUTOPILOT_ARDUPILOTMEGA
        self.conn.mav.heartbeat_send(mav2.MAV_TYPE_QUADROTOR, autopilot, base,
                                     self._custom_mode(), mav2.MAV_STATE_ACTIVE)

    def _due(self, name: str, now: float) -> bool:
        due = self._next_send.get(name, 0.0)
        if now < due:
            return False
        period = self.intervals_s.get(name, 1.0 / self.rate_hz)
        self._next_send[name] = max(due + period, now - period)   # no drift, no long burst
        self.sent.setdefault(name, []).append(now)
        return True

    def rate_of(self, name: str, since: float) -> float:
        """Send rate of a message since a ``time.monotonic`` instant [Hz]."""
        ts = [t for t in self.sent.get(name, []) if t >= since]
        return (len(ts) - 1) / (ts[-1] - ts[0]) if len(ts) > 2 else 0.0

    def _send_telemetry(self, now: float) -> None:
        t_ms = int((now - self._t0) * 1000)
        with self._lock:
            pos, vel, yaw, rate = list(self.pos), list(self.vel), self.yaw, self.yaw_rate
        m = self.conn.mav
        if self._due("LOCAL_POSITION_NED", now):
            with self._lock:
                self.trajectory.append((now, *pos))
            m.local_position_ned_send(t_ms, *pos, *vel)
        if self._due("ATTITUDE", now):
            m.attitude_send(t_ms, 0.0, 0.0, yaw, 0.0, 0.0, rate)
        if self.odometry and self._due("ODOMETRY", now):
            c, s = math.cos(yaw), math.sin(yaw)
            vel_frd = (c * vel[0] + s * vel[1], -s * vel[0] + c * vel[1], vel[2])
            q = (math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2))
            m.odometry_send(t_ms * 1000, mav2.MAV_FRAME_LOCAL_NED, mav2.MAV_FRAME_BODY_FRD,
                            *pos, q, *vel_frd, 0.0, 0.0, rate, [math.nan] * 21,
                            [math.nan] * 21)
