"""The generic vehicle node: ``cmd_vel`` in, ``state`` out, the failsafes, for any :class:`Vehicle`.

Every drone driver (``lfh run tello|mavlink|airsim``) is this node around one
backend of :mod:`drivers.vehicles.base`; the driver modules add only their
settings, their backend and their flags (and AirSim its camera).

Wire format
-----------
Subscribes ``lfh/<robot>/cmd_vel`` (``VelocityCommand``; dropped and counted
as ``dropped/cmd_vel/frame`` unless in ``frame_id``); publishes
``lfh/<robot>/state`` (``State``, one per state the vehicle reports; not
with ``publish_state = False``, where another node, e.g. ``lfh run
mocap-state``, is the rig's state source: the vehicle's own state then only
feeds the status's ``state_hz`` and the link watchdog) and
``lfh/<robot>/status/<vehicle name>``.

Failsafes
---------
* **commands stop**: no ``cmd_vel`` for ``cmd_timeout_s`` (receive time) →
  :meth:`Vehicle.hold` at ``command_rate_hz``, counter
  ``watchdog/<hold_word>`` once per hold, watchdog WARN
  ``"no cmd_vel: <hold_text>"``.
* **too fast**: with ``max_speed_m_s`` set, faster commands are scaled down
  to it (counter ``cmd_vel/clamped``).
* **exit** (Ctrl-C, SIGTERM, :meth:`VehicleNode.stop`) → hold, then
  :meth:`Vehicle.land` (bounded) when ``land_on_exit`` or the vehicle took
  off through this node, then :meth:`Vehicle.close`.
* **link silent**: :meth:`Vehicle.link_problem` says why → watchdog TRIPPED
  with that message, counter ``link/lost`` (once per loss, after the link
  was up); commands keep going out (a backend never blocks the node).
* **fault** → land once (on a thread; deferred to the end of
  :meth:`Vehicle.connect` if one happens during it, e.g. during a takeoff),
  counter ``fault/land``, watchdog TRIPPED ``"fault: <why>; landed"``, and no
  more commands: battery below ``min_battery_pct``, or ``max_send_faults``
  sends failing in a row (each failure counted as ``texts.send_fault``).

Rates on the status: ``cmd_vel_hz``, ``<command_rate>_hz`` (commands sent)
and ``state_hz``; counters of the link as ``<vehicle name>/<key>``.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from bridge import messages as M
from bridge.config import BusSettings
from bridge.keys import Keys
from bridge.nodes.base import Node, RateMeter
from drivers.errors import DriverError
from drivers.vehicles.base import Vehicle, VehicleState
from lfh_casadi.checks import require_positive
from lfh_casadi.errors import ValidationError

log = logging.getLogger(__name__)

SEND_ERRORS: tuple[type[Exception], ...] = (DriverError, OSError)
"""What a failed :meth:`Vehicle.send_velocity` / :meth:`Vehicle.hold` raises."""


@dataclass(frozen=True)
class VehicleNodeSettings:
    """What every vehicle node does the same way (validated when built)."""

    #: no cmd_vel for this long -> hold [s]
    cmd_timeout_s: float = 0.25
    #: rate of the commands (or holds) sent to the vehicle [Hz]
    command_rate_hz: float = 20.0
    #: period of the node's thread [s]; None: one command period
    period_s: float | None = None
    #: faster commands are scaled down to this speed [m/s]; None: no limit
    max_speed_m_s: float | None = None
    #: land on exit (also when the vehicle did not take off through this node)
    land_on_exit: bool = False
    #: land (fault) below this battery level [%]; None: no check
    min_battery_pct: float | None = None
    #: this many failed sends in a row are a fault (land); None: never
    max_send_faults: int | None = None
    #: frame name of commands and state
    frame_id: str = "world"
    #: publish the vehicle's own state on ``state`` (False: another node is the state source)
    publish_state: bool = True

    def __post_init__(self) -> None:
        if not isinstance(self.publish_state, bool):
            raise ValidationError("publish_state", f"expected true or false, got "
                                                   f"{self.publish_state!r}")
        for name in ("cmd_timeout_s", "command_rate_hz"):     # required; the others optional
            if getattr(self, name) is None:
                raise ValidationError(name, "expected a finite number > 0, got None")
        require_positive(self, "cmd_timeout_s", "command_rate_hz", "period_s", "max_speed_m_s")
        if self.min_battery_pct is not None and not 0.0 <= self.min_battery_pct <= 100.0:
            raise ValidationError("min_battery_pct", f"expected 0..100, got {self.min_battery_pct}")
        if self.max_send_faults is not None and (
                isinstance(self.max_send_faults, bool) or not isinstance(self.max_send_faults, int)
                or self.max_send_faults < 1):
            raise ValidationError("max_send_faults",
                                  f"expected an int >= 1 or None, got {self.max_send_faults!r}")

    @property
    def node_period_s(self) -> float:
        """The period of the node's thread [s]."""
        return self.period_s if self.period_s is not None else 1.0 / self.command_rate_hz


class VehicleNode(Node):
    """Bus node forwarding ``cmd_vel`` to one :class:`Vehicle` (see the module docstring).

    Parameters
    ----------
    keys
        The robot's keys.
    vehicle
        The backend, not connected yet (the node connects it in :meth:`start`).
    settings
        Timeouts, rates and failsafes.
    bus
        Session settings.
    status_period_s
        Period of the status message [s].
    name
        Node name (``status/<name>``); default ``vehicle.name``.
    """

    def __init__(self, keys: Keys, vehicle: Vehicle,
                 settings: VehicleNodeSettings = VehicleNodeSettings(),
                 bus: BusSettings | None = None, status_period_s: float = 1.0,
                 name: str | None = None) -> None:
        super().__init__(name or vehicle.name, keys, bus, period_s=settings.node_period_s,
                         status_period_s=status_period_s)
        self.vehicle = vehicle
        self.node_settings = settings
        self._lock = threading.Lock()
        self._cmd: M.VelocityCommand | None = None
        self._cmd_rx = -math.inf
        self._next_cmd = 0.0
        self._send_faults = 0
        self._faulted = ""
        self._connecting = False
        self._link_up: bool | None = None
        #: whether the node holds for lack of fresh commands
        self.holding = True
        self.rates = {k: RateMeter() for k in ("cmd_vel", vehicle.texts.command_rate, "state")}
        self._state_pub: Any = None
        vehicle.listen(self._on_state)

    # -------------------------------------------------------------- lifecycle

    def start(self) -> None:
        """Connect the vehicle (take off / arm if its settings say so), then the bus node."""
        self._connecting = True
        try:
            self.vehicle.connect()
        except BaseException:
            with self._lock:
                self._connecting = False
            self._abort()
            raise
        with self._lock:               # a fault during the connect (a takeoff): land now
            self._connecting = False
            deferred = bool(self._faulted)
        if deferred:
            self.vehicle.land()
        try:
            super().start()
        except BaseException:
            self._abort()
            raise

    def _abort(self) -> None:
        try:
            if self.vehicle.flying:
                self.vehicle.land()
        finally:
            self.vehicle.close()

    def _declare(self, session: Any) -> None:
        if self.node_settings.publish_state:
            self._state_pub = session.declare_publisher(self.keys.state.key)
        self.subscribe(self.keys.cmd_vel.key, self._on_cmd, "cmd_vel")

    def _finish(self) -> None:
        try:
            try:
                self.vehicle.hold()
            except SEND_ERRORS as exc:
                log.debug("%s: hold on exit failed: %s", self.name, exc)
            if self.node_settings.land_on_exit or self.vehicle.flying:
                log.info("%s: landing on exit", self.name)
                self.vehicle.land()
        finally:
            self.vehicle.close()

    # -------------------------------------------------------------- inputs

    def _on_cmd(self, sample: Any) -> None:
        msg = self.decode_in_frame(sample, self.node_settings.frame_id, "cmd_vel")
        if msg is None:
            return
        limit = self.node_settings.max_speed_m_s
        if limit is not None:
            speed = float(np.linalg.norm(msg.vel_m_s))
            if speed > limit:
                msg = M.VelocityCommand(msg.vel_m_s * (limit / speed), msg.ang_vel_rad_s,
                                        msg.stamp_ns, msg.frame_id)
                self.counters.add("cmd_vel/clamped")
        with self._lock:
            self._cmd = msg
            self._cmd_rx = time.monotonic()
            self.rates["cmd_vel"].tick()

    def _on_state(self, st: VehicleState) -> None:
        with self._lock:
            self.rates["state"].tick()
        pub = self._state_pub
        if pub is not None:
            msg = M.State(st.pos_m, st.vel_m_s, st.quat_xyzw, st.ang_vel_rad_s, time.time_ns(),
                          self.node_settings.frame_id)
            try:
                pub.put(M.encode(msg))
            except Exception as exc:  # noqa: BLE001 - a closing session while stopping
                self.fault("fault/publish/state", str(exc))
        low = self.node_settings.min_battery_pct
        if low is not None and st.battery_pct < low and not self._faulted:
            self._fault_land(f"battery {st.battery_pct:.0f} % below {low:.0f} %")

    # -------------------------------------------------------------- command loop

    def _periodic(self, now: float) -> None:
        self._watch_link(now)
        if self._faulted:
            return
        try:
            ready = self.vehicle.service(now)
        except SEND_ERRORS as exc:
            self.fault(self.vehicle.texts.send_fault, str(exc))
            return
        if not ready or now < self._next_cmd:
            return
        self._next_cmd = max(self._next_cmd + 1.0 / self.node_settings.command_rate_hz, now)
        with self._lock:
            cmd, age = self._cmd, now - self._cmd_rx
        texts = self.vehicle.texts
        if cmd is None or age > self.node_settings.cmd_timeout_s:
            if not self.holding:
                log.warning("%s: no cmd_vel for %.2f s: %sing", self.name, age, texts.hold_word)
                self.counters.add(f"watchdog/{texts.hold_word}")
            self.holding = True
            self._send(self.vehicle.hold)
        else:
            self.holding = False
            self._send(lambda: self.vehicle.send_velocity(
                cmd.vel_m_s, float(cmd.ang_vel_rad_s[2]), cmd.stamp_ns))

    def _send(self, send: Callable[[], None]) -> None:
        try:
            send()
        except SEND_ERRORS as exc:
            self._send_faults += 1
            self.fault(self.vehicle.texts.send_fault, str(exc))
            limit = self.node_settings.max_send_faults
            if limit is not None and self._send_faults >= limit:
                self._fault_land(f"{self._send_faults} sends failed: {exc}")
            return
        self._send_faults = 0
        with self._lock:
            self.rates[self.vehicle.texts.command_rate].tick()

    def _watch_link(self, now: float) -> None:
        problem = self.vehicle.link_problem(now)
        up = problem is None
        if up == self._link_up:
            return
        if up and self._link_up is False:
            log.info("%s: link back", self.name)
        elif not up and self._link_up:
            log.error("%s: %s", self.name, problem)
            self.counters.add("link/lost")
        self._link_up = up

    def _fault_land(self, why: str) -> None:
        with self._lock:
            if self._faulted:
                return
            self._faulted = why
            deferred = self._connecting   # a land now would race the takeoff's reply:
        self.counters.add("fault/land")  # start() lands once connect() returns
        log.error("%s: fault (%s): landing", self.name, why)
        if deferred:
            return
        threading.Thread(target=self.vehicle.land, name=f"{self.name}-fault-land",
                         daemon=True).start()

    @property
    def faulted(self) -> str:
        """Why the node landed on a fault (``""``: no fault)."""
        return self._faulted

    # -------------------------------------------------------------- health

    def _warning(self) -> str | None:
        """Return a WARN message of a subclass (checked after the link), or ``None``."""
        return None

    def _detail(self) -> str:
        """Return the tail of the OK / holding status message (default: the vehicle's)."""
        return self.vehicle.describe()

    def health(self) -> tuple[dict[str, float], int, str]:
        """Rates, watchdog and a one-line state for the status message."""
        now = time.monotonic()
        with self._lock:
            rates = {f"{k}_hz": m.rate(now) for k, m in self.rates.items()}
        if self._faulted:
            return rates, M.WATCHDOG_TRIPPED, f"fault: {self._faulted}; landed"
        problem = self.vehicle.link_problem(now)
        if problem is not None:
            return rates, M.WATCHDOG_TRIPPED, problem
        warning = self._warning()
        if warning is not None:
            return rates, M.WATCHDOG_WARN, warning
        detail = self._detail()
        tail = f"; {detail}" if detail else ""
        if self.holding:
            return rates, M.WATCHDOG_WARN, f"no cmd_vel: {self.vehicle.texts.hold_text}{tail}"
        return rates, M.WATCHDOG_OK, f"forwarding cmd_vel{tail}"

    def status(self) -> M.Status:
        """Return the status, with the link's own counters as ``<vehicle name>/<key>``."""
        st = super().status()
        extra = {f"{self.vehicle.name}/{k}": v for k, v in self.vehicle.counts().items()}
        return M.Status(st.node, st.rates_hz, {**st.counters, **extra}, st.watchdog, st.message,
                        st.stamp_ns)
