"""The MAVLink drone driver as a bus node (``lfh run mavlink``), for PX4 and ArduPilot.

Wire format
-----------
Bus side: subscribes ``lfh/<robot>/cmd_vel`` (``VelocityCommand``, world
frame), publishes ``lfh/<robot>/state`` (``State``, at the vehicle's
``LOCAL_POSITION_NED`` / ``ODOMETRY`` rate) and ``lfh/<robot>/status/mavlink``.
Vehicle side: MAVLink 2 through :mod:`drivers.vehicles.mavlink` (heartbeats,
``SET_POSITION_TARGET_LOCAL_NED`` velocity setpoints at >= 20 Hz, optional
signing).

Address form
------------
``--address`` takes a pymavlink connection string: ``udpin:127.0.0.1:14540``
(default; PX4 SITL's offboard port), ``udpout:HOST:PORT``, ``tcp:HOST:PORT``
or a serial device; plus the bus flags of :func:`bridge.config.add_bus_arguments`.

Telemetry rates and ids
-----------------------
At start the node asks for the telemetry the loop needs with
``MAV_CMD_SET_MESSAGE_INTERVAL`` (``--state-rate``, default 50 Hz for
``LOCAL_POSITION_NED`` and ``ATTITUDE``; ``--message-rate NAME=HZ`` adds or
overrides one, e.g. ``ODOMETRY=100``; ``--state-rate 0`` leaves the
autopilot's rates). Each request waits for its ``COMMAND_ACK``; a refusal or
no ack is counted (``fault/message_rate``) and the status is WARN
``"telemetry rate refused: ..."``; a state rate below half the one asked for
(an autopilot that acks but does not stream, e.g. ArduPilot capped by its
``SRn_*`` parameters) is WARN ``"state at X Hz, asked for Y Hz"``.
``--source-system`` / ``--source-component`` set our ids (default 1 / 191, a
companion computer of vehicle 1; 255 would pose as the ground station).

Frames
------
World (bus) = ENU-like, x east, y north, z up; vehicle = local NED.
``vel_ned = (v_y, v_x, -v_z)``, ``yaw_rate_ned = -yaw_rate_world``; state
comes back the same way and the attitude is turned from FRD-in-NED to
FLU-in-ENU (:func:`drivers.vehicles.mavlink_wire.world_to_ned`,
:func:`drivers.vehicles.mavlink_wire.ned_frd_to_world_flu`).

Safety
------
The generic vehicle node (:mod:`drivers.vehicles.node`) runs the failsafes
around a :class:`MavlinkVehicle`:

* Arming and mode changes happen only with ``--arm`` and ``--set-mode MODE``
  (e.g. ``OFFBOARD`` on PX4, ``GUIDED`` on ArduPilot; ArduPilot also needs a
  takeoff before it follows velocity setpoints, which this driver does not send).
* **commands stop**: no ``cmd_vel`` for ``cmd_timeout_s`` (default 0.25 s) →
  the setpoint stream sends zero velocity (hold), counter ``watchdog/hold``,
  watchdog WARN ``"no cmd_vel: holding (zero velocity); MODE, armed"``.
* **exit** → zero velocity; with ``--land-on-exit`` (and the vehicle's
  heartbeat present) a ``MAV_CMD_NAV_LAND`` (1 s for its ack); zero velocity
  for ``hold_on_exit_s``; then the stream stops and the autopilot's own
  offboard-loss failsafe takes over.
* **vehicle silent**: no ``HEARTBEAT`` for ``heartbeat_timeout_s`` → watchdog
  TRIPPED, message ``"vehicle lost: no HEARTBEAT for X s"``, counter
  ``link/lost``; the node keeps
  running and recovers when heartbeats return. At start, no heartbeat within
  ``wait_heartbeat_s`` is an error (exit code 2), not a hang.
* Commands faster than ``max_speed_m_s`` are scaled down to it (counter
  ``cmd_vel/clamped``).

Status: rates ``cmd_vel_hz``, ``commands_hz`` (setpoints handed to the
stream), ``state_hz``; the link's message counters as ``mavlink/<key>``
(:attr:`drivers.vehicles.mavlink.MavlinkClient.counts`).
"""

from __future__ import annotations

import argparse
import logging
import time
from collections import deque
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from bridge.config import BusSettings
from bridge.keys import Keys
from drivers.errors import CommandRejected, DriverTimeout, MissingExtra
from drivers.node_cli import driver_parser, finish_parser, run_driver
from drivers.vehicles.base import Vehicle, VehicleState, VehicleTexts
from drivers.vehicles.mavlink import DEFAULT_MESSAGE_RATES_HZ, MavlinkClient
from drivers.vehicles.mavlink_wire import (
    MavlinkState,
    load_signing_key,
    ned_frd_to_world_flu,
    world_to_ned,
)
from drivers.vehicles.node import VehicleNode, VehicleNodeSettings
from lfh_casadi.checks import require_positive
from lfh_casadi.errors import ValidationError

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class MavlinkSettings:
    """Settings of the MAVLink driver (validated when built)."""

    #: pymavlink connection string
    address: str = "udpin:127.0.0.1:14540"
    #: velocity setpoint rate [Hz] (>= 20)
    setpoint_rate_hz: float = 50.0
    #: no cmd_vel for this long -> zero-velocity hold [s]
    cmd_timeout_s: float = 0.25
    #: vehicle heartbeat age that counts as link lost [s]
    heartbeat_timeout_s: float = 3.0
    #: wait this long for the first heartbeat at start [s]
    wait_heartbeat_s: float = 10.0
    #: switch to this mode at start (None: leave the mode alone)
    set_mode: str | None = None
    #: arm at start
    arm: bool = False
    #: send MAV_CMD_NAV_LAND on exit
    land_on_exit: bool = False
    #: stream zero velocity this long on exit [s]
    hold_on_exit_s: float = 0.5
    #: commanded speeds above this are scaled down to it [m/s]
    max_speed_m_s: float = 2.0
    #: MAVLink 2 signing key (32 bytes), None for unsigned
    signing_key: bytes | None = None
    #: frame name of commands and state
    frame_id: str = "world"
    #: telemetry asked for at start with SET_MESSAGE_INTERVAL: (message, Hz); 0 Hz: not asked
    message_rates_hz: tuple[tuple[str, float], ...] = DEFAULT_MESSAGE_RATES_HZ
    #: our MAVLink system id (1..255; 255 is the usual ground station's)
    source_system: int = 1
    #: our MAVLink component id (191 = MAV_COMP_ID_ONBOARD_COMPUTER)
    source_component: int = 191
    #: publish the autopilot's state on ``state`` (False where mocap is the state source)
    publish_state: bool = True

    def __post_init__(self) -> None:
        require_positive(self, "cmd_timeout_s", "heartbeat_timeout_s", "wait_heartbeat_s",
                         "max_speed_m_s")
        for name in ("source_system", "source_component"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or not 1 <= v <= 255:
                raise ValidationError(name, f"expected an int in 1..255, got {v!r}")
        rates = []
        for item in self.message_rates_hz:      # pairs (lists too, as a TOML file gives them)
            ok = isinstance(item, (tuple, list)) and len(item) == 2 and isinstance(item[0], str)
            rate = item[1] if ok else None
            if not ok or isinstance(rate, bool) or not isinstance(rate, (int, float)) or not (
                    0 <= rate <= 1000):
                raise ValidationError("message_rates_hz", f"expected (message name, 0..1000 "
                                                          f"Hz) pairs, got {item!r}")
            rates.append((item[0].upper(), float(rate)))
        object.__setattr__(self, "message_rates_hz", tuple(rates))
        if not (isinstance(self.hold_on_exit_s, (int, float)) and 0 <= self.hold_on_exit_s < 10):
            raise ValidationError("hold_on_exit_s",
                                  f"expected 0..10 s, got {self.hold_on_exit_s!r}")


    def node_settings(self) -> VehicleNodeSettings:
        """Return the generic node's part of these settings."""
        return VehicleNodeSettings(cmd_timeout_s=self.cmd_timeout_s,
                                   command_rate_hz=self.setpoint_rate_hz,
                                   max_speed_m_s=self.max_speed_m_s,
                                   land_on_exit=self.land_on_exit, frame_id=self.frame_id,
                                   publish_state=self.publish_state)


class MavlinkVehicle(Vehicle):
    """A MAVLink vehicle behind the vehicle interface, over one :class:`MavlinkClient`.

    The client streams the setpoints from its own thread; commands here only
    change what it streams (world → NED, yaw rate about down).

    Parameters
    ----------
    settings
        Address, rates, timeouts, mode/arm requests, signing key.
    """

    name = "mavlink"
    texts = VehicleTexts(hold_word="hold", hold_text="holding (zero velocity)",
                         command_rate="commands", send_fault="fault/send")

    def __init__(self, settings: MavlinkSettings = MavlinkSettings()) -> None:
        super().__init__()
        self.settings = settings
        self.client = MavlinkClient(settings.address, settings.setpoint_rate_hz,
                                    command_timeout_s=settings.cmd_timeout_s,
                                    heartbeat_timeout_s=settings.heartbeat_timeout_s,
                                    source_system=settings.source_system,
                                    source_component=settings.source_component,
                                    signing_key=settings.signing_key,
                                    on_state=self._on_mavlink_state)
        #: telemetry rate requests the vehicle refused or left unanswered
        self.rate_problems: list[str] = []
        #: the state rate asked for [Hz] (the slowest state message; 0: none asked)
        self.state_rate_asked_hz = 0.0
        #: when the connect finished (``time.monotonic``)
        self.connected_t = 0.0
        self._state_times: deque[float] = deque(maxlen=2000)

    def connect(self) -> None:
        """Open the link, wait for the vehicle's heartbeat, set the mode and arm if asked."""
        s = self.settings
        self.client.open()
        hb = self.client.wait_heartbeat(s.wait_heartbeat_s)
        log.info("mavlink: vehicle %d (autopilot %d, type %d) in %s, %s", hb.system,
                 hb.autopilot, hb.vehicle_type, hb.mode, "armed" if hb.armed else "disarmed")
        if (hb.system, hb.component) == (s.source_system, s.source_component):
            raise ValidationError("source_component",
                                  f"the vehicle uses our ids {hb.system}/{hb.component}; pick "
                                  "another --source-component (191 for an onboard computer)")
        if hb.system != s.source_system:
            log.warning("mavlink: vehicle is system %d, we are %d; a companion computer "
                        "usually shares its vehicle's id (--source-system %d)", hb.system,
                        s.source_system, hb.system)
        self.rate_problems = self.client.request_message_rates(s.message_rates_hz)
        state_rates = [r for name, r in s.message_rates_hz
                       if name.upper() in ("LOCAL_POSITION_NED", "ODOMETRY") and r > 0]
        self.state_rate_asked_hz = max(state_rates, default=0.0)
        self.connected_t = time.monotonic()
        if s.set_mode:
            self.client.set_mode(s.set_mode)
        if s.arm:
            self.client.arm()

    def close(self) -> None:
        """Stream zero velocity for ``hold_on_exit_s`` (if the vehicle is there), then stop."""
        self.client.close(hold_s=self.settings.hold_on_exit_s if self.client.link_ok else 0.0)

    def send_velocity(self, vel_world_m_s: np.ndarray, yaw_rate_rad_s: float,
                      stamp_ns: int) -> None:
        """Stream this velocity (sent as NED) and yaw rate (about down)."""
        self.client.set_velocity_ned(world_to_ned(vel_world_m_s), -float(yaw_rate_rad_s))

    def hold(self) -> None:
        """Stream zero velocity."""
        self.client.hold()

    def land(self) -> bool:
        """Send ``MAV_CMD_NAV_LAND`` (1 s for the ack) if the vehicle is there; log failures."""
        if not self.client.link_ok:
            log.error("mavlink: land not sent: vehicle lost")
            return False
        try:
            self.client.land(timeout_s=1.0)
            return True
        except (DriverTimeout, CommandRejected) as exc:
            log.error("mavlink: land failed: %s", exc)
            return False

    def link_problem(self, now: float) -> str | None:
        """Return ``"vehicle lost: no HEARTBEAT for X s"`` after ``heartbeat_timeout_s``."""
        age = self.client.heartbeat_age_s()
        if age > self.settings.heartbeat_timeout_s:
            return f"vehicle lost: no HEARTBEAT for {age:.1f} s"
        return None

    def counts(self) -> Mapping[str, int]:
        """Return the link's message counters."""
        return dict(self.client.counts)

    def describe(self) -> str:
        """Return the vehicle's mode and arming state, e.g. ``"OFFBOARD, armed"``."""
        hb = self.client.heartbeat
        return f"{hb.mode}, {'armed' if hb.armed else 'disarmed'}" if hb else "?"

    def state_rate_hz(self, now: float, window_s: float = 1.0) -> float:
        """States received per second over the last ``window_s``."""
        times = list(self._state_times)
        return sum(1 for t in times if now - t <= window_s) / window_s

    def _on_mavlink_state(self, st: MavlinkState) -> None:
        self._state_times.append(st.t_monotonic)
        p, q, r = st.ang_vel_frd_rad_s
        state = VehicleState(world_to_ned(st.pos_ned_m), world_to_ned(st.vel_ned_m_s),
                             ned_frd_to_world_flu(st.quat_ned_frd_wxyz), np.array([p, -q, -r]),
                             st.t_monotonic)
        self._emit(state)


class MavlinkNode(VehicleNode):
    """The ``lfh run mavlink`` node: a :class:`VehicleNode` around a :class:`MavlinkVehicle`.

    Built from the robot's ``keys``, the driver ``settings``, the ``bus``
    settings and the status period; ``client`` is the vehicle's
    :class:`~drivers.vehicles.mavlink.MavlinkClient` (see the module docstring).
    """

    #: seconds after the connect before a low state rate is reported
    RATE_GRACE_S = 2.0

    def __init__(self, keys: Keys, settings: MavlinkSettings = MavlinkSettings(),
                 bus: BusSettings | None = None, status_period_s: float = 1.0) -> None:
        vehicle = MavlinkVehicle(settings)
        self.settings, self.client, self.mavlink = settings, vehicle.client, vehicle
        super().__init__(keys, vehicle, settings.node_settings(), bus, status_period_s)

    def start(self) -> None:
        """Connect (heartbeat, mode, arming, telemetry rates), count refused rates, start."""
        super().start()
        for line in self.mavlink.rate_problems:
            self.fault("fault/message_rate", line)

    def _warning(self) -> str | None:
        v = self.mavlink
        if v.rate_problems:
            return "telemetry rate refused: " + "; ".join(v.rate_problems)
        if self.client.counts["signed_rx"] and self.settings.signing_key is None:
            return "the vehicle signs its messages and we do not: it likely drops ours " \
                   "(set --signing-key)"
        now = time.monotonic()
        asked = v.state_rate_asked_hz
        if asked > 0 and now - v.connected_t > self.RATE_GRACE_S:
            got = v.state_rate_hz(now)
            if got < 0.5 * asked:
                return f"state at {got:.0f} Hz, asked for {asked:g} Hz (the autopilot " \
                       "acked but does not stream that fast)"
        return None


# ---------------------------------------------------------------- command line


def build_parser() -> argparse.ArgumentParser:
    """Build the ``lfh run mavlink`` argument parser."""
    d = MavlinkSettings()
    p = driver_parser("lfh run mavlink", __doc__, "mav")
    p.add_argument("--address", default=d.address,
                   help="pymavlink connection string (default udpin:127.0.0.1:14540)")
    p.add_argument("--setpoint-rate", type=float, default=d.setpoint_rate_hz, metavar="HZ",
                   help="velocity setpoint rate, >= 20 (default 50)")
    p.add_argument("--cmd-timeout", type=float, default=d.cmd_timeout_s, metavar="S",
                   help="hold (zero velocity) after this long without cmd_vel (default 0.25)")
    p.add_argument("--wait-heartbeat", type=float, default=d.wait_heartbeat_s, metavar="S",
                   help="give up if the vehicle sends no heartbeat within this (default 10)")
    p.add_argument("--max-speed", type=float, default=d.max_speed_m_s, metavar="M_S",
                   help="scale faster commands down to this speed (default 2.0)")
    p.add_argument("--arm", action="store_true", help="arm the vehicle at start")
    p.add_argument("--set-mode", metavar="MODE",
                   help="switch mode at start (PX4: OFFBOARD, ArduPilot: GUIDED)")
    p.add_argument("--land-on-exit", action="store_true", help="send MAV_CMD_NAV_LAND on exit")
    p.add_argument("--signing-key", metavar="FILE",
                   help="MAVLink 2 signing key file (32 bytes, 64 hex digits or a passphrase)")
    p.add_argument("--state-rate", type=float, default=DEFAULT_MESSAGE_RATES_HZ[0][1],
                   metavar="HZ", help="ask for LOCAL_POSITION_NED and ATTITUDE at this rate "
                                      "(SET_MESSAGE_INTERVAL; 0: leave the autopilot's rates; "
                                      "default 50)")
    p.add_argument("--message-rate", action="append", default=[], metavar="NAME=HZ",
                   help="also ask for this message at this rate, e.g. ODOMETRY=100 "
                        "(repeatable; overrides --state-rate for that message)")
    p.add_argument("--source-system", type=int, default=d.source_system, metavar="ID",
                   help="our MAVLink system id (default 1: a companion computer of vehicle 1; "
                        "255 is the ground station's and can mask its loss on ArduPilot)")
    p.add_argument("--source-component", type=int, default=d.source_component, metavar="ID",
                   help="our MAVLink component id (default 191, MAV_COMP_ID_ONBOARD_COMPUTER)")
    p.add_argument("--no-state", action="store_true",
                   help="keep the autopilot's state off the bus (mocap-state provides it)")
    return finish_parser(p)


def main(argv: Sequence[str] | None = None) -> int:
    """Run the MAVLink driver until Ctrl-C / SIGTERM; 0 on a clean stop, 2 on an error."""
    args = build_parser().parse_args(argv)
    return run_driver(args, _build_node,
                      (DriverTimeout, CommandRejected, ValidationError, MissingExtra, OSError),
                      lambda exc: log.error("mavlink: %s", exc))


def message_rates(state_rate_hz: float, extra: Sequence[str]) -> tuple[tuple[str, float], ...]:
    """Return the ``(message, Hz)`` requests of ``--state-rate`` and ``--message-rate``.

    Raises
    ------
    ValidationError
        If a ``--message-rate`` value is not ``NAME=HZ``.
    """
    rates = {name: float(state_rate_hz) for name, _ in DEFAULT_MESSAGE_RATES_HZ}
    for item in extra:
        name, sep, raw = item.partition("=")
        try:
            hz = float(raw)
        except ValueError:
            hz = None
        if not sep or not name.strip() or hz is None:
            raise ValidationError("--message-rate", f"expected NAME=HZ (e.g. ODOMETRY=100), "
                                                    f"got {item!r}")
        rates[name.strip().upper()] = hz
    return tuple(rates.items())


def _build_node(args: argparse.Namespace, bus: BusSettings) -> MavlinkNode:
    key = load_signing_key(args.signing_key) if args.signing_key else None
    settings = MavlinkSettings(address=args.address, setpoint_rate_hz=args.setpoint_rate,
                               cmd_timeout_s=args.cmd_timeout,
                               wait_heartbeat_s=args.wait_heartbeat,
                               set_mode=args.set_mode, arm=args.arm,
                               land_on_exit=args.land_on_exit,
                               max_speed_m_s=args.max_speed, signing_key=key,
                               message_rates_hz=message_rates(args.state_rate,
                                                              args.message_rate),
                               source_system=args.source_system,
                               source_component=args.source_component,
                               publish_state=not args.no_state)
    return MavlinkNode(Keys(args.robot), settings, bus)


if __name__ == "__main__":
    raise SystemExit(main())
