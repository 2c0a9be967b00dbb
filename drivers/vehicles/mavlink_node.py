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
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from bridge.config import BusSettings
from bridge.keys import Keys
from drivers.errors import CommandRejected, DriverTimeout, MissingExtra
from drivers.node_cli import driver_parser, finish_parser, run_driver
from drivers.vehicles.base import Vehicle, VehicleState, VehicleTexts
from drivers.vehicles.mavlink import MavlinkClient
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

    def __post_init__(self) -> None:
        require_positive(self, "cmd_timeout_s", "heartbeat_timeout_s", "wait_heartbeat_s",
                         "max_speed_m_s")
        if not (isinstance(self.hold_on_exit_s, (int, float)) and 0 <= self.hold_on_exit_s < 10):
            raise ValidationError("hold_on_exit_s",
                                  f"expected 0..10 s, got {self.hold_on_exit_s!r}")


    def node_settings(self) -> VehicleNodeSettings:
        """Return the generic node's part of these settings."""
        return VehicleNodeSettings(cmd_timeout_s=self.cmd_timeout_s,
                                   command_rate_hz=self.setpoint_rate_hz,
                                   max_speed_m_s=self.max_speed_m_s,
                                   land_on_exit=self.land_on_exit, frame_id=self.frame_id)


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
                                    signing_key=settings.signing_key,
                                    on_state=self._on_mavlink_state)

    def connect(self) -> None:
        """Open the link, wait for the vehicle's heartbeat, set the mode and arm if asked."""
        s = self.settings
        self.client.open()
        hb = self.client.wait_heartbeat(s.wait_heartbeat_s)
        log.info("mavlink: vehicle %d (autopilot %d, type %d) in %s, %s", hb.system,
                 hb.autopilot, hb.vehicle_type, hb.mode, "armed" if hb.armed else "disarmed")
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

    def _on_mavlink_state(self, st: MavlinkState) -> None:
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

    def __init__(self, keys: Keys, settings: MavlinkSettings = MavlinkSettings(),
                 bus: BusSettings | None = None, status_period_s: float = 1.0) -> None:
        vehicle = MavlinkVehicle(settings)
        self.settings, self.client = settings, vehicle.client
        super().__init__(keys, vehicle, settings.node_settings(), bus, status_period_s)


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
    return finish_parser(p)


def main(argv: Sequence[str] | None = None) -> int:
    """Run the MAVLink driver until Ctrl-C / SIGTERM; 0 on a clean stop, 2 on an error."""
    args = build_parser().parse_args(argv)
    return run_driver(args, _build_node,
                      (DriverTimeout, CommandRejected, ValidationError, MissingExtra, OSError),
                      lambda exc: log.error("mavlink: %s", exc))


def _build_node(args: argparse.Namespace, bus: BusSettings) -> MavlinkNode:
    key = load_signing_key(args.signing_key) if args.signing_key else None
    settings = MavlinkSettings(address=args.address, setpoint_rate_hz=args.setpoint_rate,
                               cmd_timeout_s=args.cmd_timeout,
                               wait_heartbeat_s=args.wait_heartbeat,
                               set_mode=args.set_mode, arm=args.arm,
                               land_on_exit=args.land_on_exit,
                               max_speed_m_s=args.max_speed, signing_key=key)
    return MavlinkNode(Keys(args.robot), settings, bus)


if __name__ == "__main__":
    raise SystemExit(main())
