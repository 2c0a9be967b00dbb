"""The Tello drone driver as a bus node (``lfh run tello``).

Wire format
-----------
Bus side: subscribes ``lfh/<robot>/cmd_vel`` (``VelocityCommand`` in the
world frame), publishes ``lfh/<robot>/state`` (``State``, at the Tello's
10 Hz) and ``lfh/<robot>/status/tello``. Vehicle side: the Tello SDK over
UDP (ASCII commands, ``rc a b c d`` at ``rc_rate_hz``, state packets), see
:mod:`drivers.vehicles.tello`.

Address form
------------
``--tello HOST:PORT`` (default ``192.168.10.1:8889``), ``--local HOST:PORT``
(our command socket, default ``0.0.0.0:0``), ``--state HOST:PORT`` (where the
state packets arrive, default ``0.0.0.0:8890``), plus the bus flags of
:func:`bridge.config.add_bus_arguments`.

Frames and units
----------------
World frame = the Tello's takeoff frame: x forward at yaw 0, y left, z up
(ENU-like, as on the rest of the bus). The command is rotated into the body
frame with the current heading and scaled so that ``full_scale_m_s`` is stick
100 (clamped to ±100), see :func:`drivers.vehicles.tello.world_to_rc`. The published
position is dead-reckoned in x and y from the Tello's velocity (it drifts;
the Tello has no position sensor) and is the height ``h`` in z.

Failsafes
---------
* **commands stop**: no ``cmd_vel`` for ``cmd_timeout_s`` (receive time,
  default 0.25 s) → ``rc 0 0 0 0`` (hover) at the rc rate, watchdog WARN.
* **exit** (Ctrl-C, SIGTERM, :meth:`TelloNode.stop`) → hover, then
  ``land`` (bounded wait), then the sockets close.
* **fault** → land and stop forwarding: battery below ``min_battery_pct``,
  or ``rc`` sends failing ``max_send_faults`` times in a row.
* **Tello silent**: no state packet for ``state_timeout_s`` → watchdog
  TRIPPED with the message ``"no state from the Tello for X s"``; hover
  commands keep going out (the driver never blocks on the link), and the
  land on exit is bounded by ``land_timeout_s``.
"""

from __future__ import annotations

import argparse
import logging
import math
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from bridge import messages as M
from bridge.config import BusSettings
from bridge.keys import Keys
from bridge.nodes.base import Node, RateMeter
from drivers.errors import CommandRejected, DriverTimeout
from drivers.node_cli import driver_parser, finish_parser, run_driver
from drivers.vehicles.tello import (
    COMMAND_PORT,
    STATE_PORT,
    TELLO_IP,
    TelloClient,
    TelloState,
    tello_to_world,
    world_to_rc,
)
from lfh_casadi.errors import ValidationError

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class TelloSettings:
    """Settings of the Tello driver (validated when built)."""

    #: the drone's command address (ip, port)
    remote: tuple[str, int] = (TELLO_IP, COMMAND_PORT)
    #: our command socket (ip, port); port 0 = any free one
    local: tuple[str, int] = ("0.0.0.0", 0)
    #: where state packets arrive (ip, port)
    state: tuple[str, int] = ("0.0.0.0", STATE_PORT)
    #: speed [m/s] that stick 100 gives (calibrate per drone and speed setting)
    full_scale_m_s: float = 1.0
    #: yaw rate [rad/s] that stick 100 gives
    full_scale_yaw_rad_s: float = math.radians(100.0)
    #: metres per second of one vgx/vgy/vgz unit (0.1 = dm/s)
    vel_unit_m_s: float = 0.1
    #: rate of rc commands [Hz]
    rc_rate_hz: float = 20.0
    #: no cmd_vel for this long -> hover [s]
    cmd_timeout_s: float = 0.25
    #: no state packet for this long -> watchdog tripped [s]
    state_timeout_s: float = 1.0
    #: wait for the reply to a plain command [s]
    reply_timeout_s: float = 1.0
    #: wait for the reply to takeoff / land [s]
    land_timeout_s: float = 8.0
    #: take off when the node starts
    takeoff: bool = False
    #: land on exit (also when the node did not take off itself)
    land_on_exit: bool = True
    #: land (fault) below this battery level [%]
    min_battery_pct: float = 10.0
    #: consecutive rc send failures that count as a fault
    max_send_faults: int = 5
    #: frame name of commands and state
    frame_id: str = "world"

    def __post_init__(self) -> None:
        for name in ("full_scale_m_s", "full_scale_yaw_rad_s", "vel_unit_m_s", "rc_rate_hz",
                     "cmd_timeout_s", "state_timeout_s", "reply_timeout_s", "land_timeout_s"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not (
                    math.isfinite(v) and v > 0):
                raise ValidationError(name, f"expected a positive finite number, got {v!r}")
        if not 0.0 <= self.min_battery_pct <= 100.0:
            raise ValidationError("min_battery_pct", f"expected 0..100, got {self.min_battery_pct}")
        if self.rc_rate_hz > 100:
            raise ValidationError("rc_rate_hz", f"expected <= 100 Hz (the Tello drops faster "
                                                f"rc), got {self.rc_rate_hz}")


class TelloNode(Node):
    """Bus node forwarding ``cmd_vel`` to a Tello (see the module docstring).

    Parameters
    ----------
    keys
        The robot's keys.
    settings
        Driver settings.
    bus
        Session settings.
    status_period_s
        Period of the status message [s].
    """

    def __init__(self, keys: Keys, settings: TelloSettings = TelloSettings(),
                 bus: BusSettings | None = None, status_period_s: float = 1.0) -> None:
        super().__init__("tello", keys, bus, period_s=1.0 / settings.rc_rate_hz,
                         status_period_s=status_period_s)
        self.settings = settings
        self.client = TelloClient(settings.remote, settings.local, settings.state,
                                  reply_timeout_s=settings.reply_timeout_s,
                                  motion_timeout_s=settings.land_timeout_s,
                                  on_state=self._on_tello_state)
        self._lock = threading.Lock()
        self._cmd: M.VelocityCommand | None = None
        self._cmd_rx = -math.inf
        self._pos_m = np.zeros(3)
        self._last_state_t: float | None = None
        self._yaw_rad = 0.0
        self._send_faults = 0
        self._faulted = ""
        self._taking_off = False
        self.hovering = True
        self.last_rc: tuple[int, int, int, int] = (0, 0, 0, 0)
        self.rates = {k: RateMeter() for k in ("cmd_vel", "rc", "state")}
        self._state_pub: Any = None

    # -------------------------------------------------------------- lifecycle

    def start(self) -> None:
        """Open the Tello link (``command``; ``takeoff`` if asked), then the bus node."""
        self.client.open()
        try:
            self.client.connect()
            if self.settings.takeoff:
                self._taking_off = True
                try:
                    self.client.takeoff()
                finally:
                    self._taking_off = False
                if self._faulted:        # a fault during the takeoff: land now
                    self.client.safe_land()
            super().start()
        except BaseException:
            if self.client.flying or self.settings.takeoff:   # a takeoff may be under way
                self.client.safe_land()
            self.client.close()
            raise

    def _declare(self, session: Any) -> None:
        self._state_pub = session.declare_publisher(self.keys.state.key)
        self.subscribe(self.keys.cmd_vel.key, self._on_cmd, "cmd_vel")

    def _finish(self) -> None:
        try:
            if self.settings.land_on_exit or self.client.flying:
                log.info("tello: landing on exit")
                self.client.safe_land()
        finally:
            self.client.close()

    # -------------------------------------------------------------- inputs

    def _on_cmd(self, sample: Any) -> None:
        msg = self.decode_in_frame(sample, self.settings.frame_id, "cmd_vel")
        if msg is None:
            return
        with self._lock:
            self._cmd = msg
            self._cmd_rx = time.monotonic()
            self.rates["cmd_vel"].tick()

    def _on_tello_state(self, state: TelloState, t: float) -> None:
        vel, yaw = tello_to_world(state, self.settings.vel_unit_m_s)
        with self._lock:
            if self._last_state_t is not None:
                dt = min(t - self._last_state_t, 0.5)  # a gap does not teleport the estimate
                self._pos_m[:2] += vel[:2] * dt
            self._last_state_t = t
            self._pos_m[2] = state.height_cm / 100.0
            self._yaw_rad = yaw
            pos = self._pos_m.copy()
            self.rates["state"].tick()
        r, p = math.radians(state.roll_deg), -math.radians(state.pitch_deg)
        msg = M.State(pos, vel, _quat_from_rpy(r, p, yaw), np.zeros(3), time.time_ns(),
                      self.settings.frame_id)
        if self._state_pub is not None:
            self._state_pub.put(M.encode(msg))
        if state.battery_pct < self.settings.min_battery_pct and not self._faulted:
            self._fault_land(f"battery {state.battery_pct:.0f} % below "
                             f"{self.settings.min_battery_pct:.0f} %")

    # -------------------------------------------------------------- rc loop

    def _periodic(self, now: float) -> None:
        if self._faulted:
            return
        with self._lock:
            cmd, age, yaw = self._cmd, now - self._cmd_rx, self._yaw_rad
        if cmd is None or age > self.settings.cmd_timeout_s:
            if not self.hovering:
                log.warning("tello: no cmd_vel for %.2f s: hovering", age)
                self.counters.add("watchdog/hover")
            self.hovering = True
            rc = (0, 0, 0, 0)
        else:
            self.hovering = False
            s = self.settings
            rc = world_to_rc(cmd.vel_m_s, float(cmd.ang_vel_rad_s[2]), yaw, s.full_scale_m_s,
                             s.full_scale_yaw_rad_s)
        try:
            self.client.rc(*rc)
            self._send_faults = 0
        except OSError as exc:
            self._send_faults += 1
            self.fault("fault/rc_send", str(exc))
            if self._send_faults >= self.settings.max_send_faults:
                self._fault_land(f"{self._send_faults} rc sends failed: {exc}")
            return
        self.last_rc = rc
        self.rates["rc"].tick()

    def _fault_land(self, why: str) -> None:
        self._faulted = why
        self.counters.add("fault/land")
        log.error("tello: fault (%s): landing", why)
        if self._taking_off:     # a land sent now would race the takeoff's reply
            return               # start() lands once the takeoff is answered
        threading.Thread(target=self.client.safe_land, name="tello-fault-land",
                         daemon=True).start()

    # -------------------------------------------------------------- health

    def health(self) -> tuple[dict[str, float], int, str]:
        """Rates, watchdog and a one-line state for the status message."""
        now = time.monotonic()
        rates = {f"{k}_hz": m.rate(now) for k, m in self.rates.items()}
        state_age = self.client.state_age_s(now)
        if self._faulted:
            return rates, M.WATCHDOG_TRIPPED, f"fault: {self._faulted}; landed"
        if state_age > self.settings.state_timeout_s:
            age = "ever" if math.isinf(state_age) else f"{state_age:.1f} s"
            return rates, M.WATCHDOG_TRIPPED, f"no state from the Tello for {age}"
        if self.hovering:
            return rates, M.WATCHDOG_WARN, "no cmd_vel: hovering (rc 0 0 0 0)"
        return rates, M.WATCHDOG_OK, f"forwarding cmd_vel, rc {self.last_rc}"

    def status(self) -> M.Status:
        """The status, with the Tello link's packet counters."""
        st = super().status()
        extra = {f"tello/{k}": v for k, v in self.client.counts.items()}
        return M.Status(st.node, st.rates_hz, {**st.counters, **extra}, st.watchdog, st.message,
                        st.stamp_ns)


def _quat_from_rpy(roll: float, pitch: float, yaw: float) -> np.ndarray:
    """Quaternion (x, y, z, w) of intrinsic z-y-x (yaw, pitch, roll) angles [rad]."""
    cr, sr = math.cos(roll / 2), math.sin(roll / 2)
    cp, sp = math.cos(pitch / 2), math.sin(pitch / 2)
    cy, sy = math.cos(yaw / 2), math.sin(yaw / 2)
    return np.array([sr * cp * cy - cr * sp * sy, cr * sp * cy + sr * cp * sy,
                     cr * cp * sy - sr * sp * cy, cr * cp * cy + sr * sp * sy])


# ---------------------------------------------------------------- command line


def host_port(text: str) -> tuple[str, int]:
    """``"HOST:PORT"`` → ``(host, port)`` (argparse type)."""
    host, sep, port = text.rpartition(":")
    if not sep or not host or not port.isdigit() or not 0 <= int(port) <= 65535:
        raise argparse.ArgumentTypeError(f"expected HOST:PORT such as 127.0.0.1:8889, "
                                         f"got {text!r}")
    return host, int(port)


def build_parser() -> argparse.ArgumentParser:
    """The ``lfh run tello`` argument parser."""
    d = TelloSettings()
    p = driver_parser("lfh run tello", __doc__, "tello")
    p.add_argument("--tello", type=host_port, default=d.remote, metavar="HOST:PORT",
                   help="the drone's command address (default 192.168.10.1:8889)")
    p.add_argument("--local", type=host_port, default=d.local, metavar="HOST:PORT",
                   help="our command socket (default 0.0.0.0:0, any free port)")
    p.add_argument("--state", type=host_port, default=d.state, metavar="HOST:PORT",
                   help="where state packets arrive (default 0.0.0.0:8890)")
    p.add_argument("--full-scale", type=float, default=d.full_scale_m_s, metavar="M_S",
                   help="speed [m/s] of stick 100 (default 1.0)")
    p.add_argument("--rc-rate", type=float, default=d.rc_rate_hz, metavar="HZ",
                   help="rc command rate (default 20)")
    p.add_argument("--cmd-timeout", type=float, default=d.cmd_timeout_s, metavar="S",
                   help="hover after this long without cmd_vel (default 0.25)")
    p.add_argument("--takeoff", action="store_true", help="take off when started")
    p.add_argument("--no-land", action="store_true",
                   help="do not send land on exit unless this node took off")
    return finish_parser(p)


def main(argv: Sequence[str] | None = None) -> int:
    """Run the Tello driver until Ctrl-C / SIGTERM; 0 on a clean stop."""
    args = build_parser().parse_args(argv)
    # a bad setting raises here, outside run_driver's startup-error handling
    settings = TelloSettings(remote=args.tello, local=args.local, state=args.state,
                             full_scale_m_s=args.full_scale, rc_rate_hz=args.rc_rate,
                             cmd_timeout_s=args.cmd_timeout, takeoff=args.takeoff,
                             land_on_exit=not args.no_land)
    return run_driver(args, lambda a, bus: TelloNode(Keys(a.robot), settings, bus),
                      (DriverTimeout, CommandRejected, ValidationError, OSError),
                      lambda exc: log.error("tello: %s", exc))


if __name__ == "__main__":
    raise SystemExit(main())
