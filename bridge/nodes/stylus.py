"""The scripted stylus as a device node (``lfh run stylus``).

Two loops (``loop`` of the ``[stylus]`` table, ``lfh run stylus --loop``):

* ``"servo"`` (the default): the haptic loop runs in this process. A C
  servo (:class:`lfh_casadi.loop.servo.Servo`, configured from the rig's
  ``[haptic]`` table by :func:`bridge.nodes.servo_loop.servo_settings`)
  ticks at ``rate_hz`` on a runner thread (``lfh run stylus``: the C timer
  thread :class:`drivers.devices.servo_device.TimedServo`; without a runner
  this node's own thread calls ``Servo.tick``). The operator's ``x_vd`` is
  the servo's stylus input through a direct map (world = device axes,
  1 mm = 1 m/s, no dead band), and the compliance term uses the force of
  the servo's last tick. :class:`bridge.nodes.servo_loop.ServoLoop` feeds the
  servo from the bus and publishes ``cmd_vel``, ``force``, ``sample`` and
  ``status/haptic`` (its module docstring has the wire format); no
  ``lfh run haptic`` is needed.
* ``"remote"``: the fallback for split hosts (the loop elsewhere).

Wire format
-----------
Remote loop: publishes ``cmd_vel`` at ``rate_hz`` (1 kHz), stamped with
``time.time_ns()`` at the moment of sending; subscribes ``force`` (what the
operator feels). Both loops: subscribes ``state`` (where the drone is, as
the operator sees it) and publishes ``status/stylus``.

The operator is :class:`lfh_casadi.scripted.operator.ScriptedOperator` (the one of
the synthetic sessions): it flies the simulator's loop of waypoints with a
slow wobble and yields to the force it feels (``x_vd += compliance * F``).
It aims and draws its wobble at its own rate (``operator_dt``, 100 Hz, the
rate the wobble filter is tuned for); the compliance term uses the latest
force at every device tick.
"""

from __future__ import annotations

import math
import threading
import time
from dataclasses import dataclass
from typing import Any

import numpy as np

from bridge import messages as M
from bridge.config import BusSettings
from bridge.keys import Keys
from bridge.nodes.base import Node, RateMeter
from lfh_casadi.errors import ValidationError
from lfh_casadi.loop.stylus import direct_mapping
from lfh_casadi.scripted.operator import ScriptedOperator
from lfh_casadi.scripted.operator import StylusSettings as OperatorSettings


@dataclass(frozen=True)
class StylusSettings:
    """Settings of the scripted stylus (the ``[stylus]`` table of a rig file)."""

    #: device rate [Hz]
    rate_hz: float = 1000.0
    #: world seed (the simulator's) and operator seed
    seed: int = 0
    #: stop after this many seconds (0: run until stopped)
    duration_s: float = 0.0
    #: period of the operator's aim and wobble [s]
    operator_dt: float = 0.01
    #: frame of the command
    frame_id: str = "world"
    #: where the haptic loop runs: "servo" (in this process, the C servo) or "remote"
    #: (lfh run haptic elsewhere computes the force; the fallback for split hosts)
    loop: str = "servo"

    def __post_init__(self) -> None:
        if self.loop not in ("servo", "remote"):
            raise ValidationError("loop", f"expected 'servo' or 'remote', got {self.loop!r}")
        if not (isinstance(self.rate_hz, (int, float)) and 1 <= self.rate_hz <= 20_000):
            raise ValidationError("rate_hz", f"expected a rate in [1, 20000] Hz, "
                                             f"got {self.rate_hz!r}")
        if not (isinstance(self.duration_s, (int, float)) and self.duration_s >= 0):
            raise ValidationError("duration_s", f"expected >= 0 s, got {self.duration_s!r}")

    @classmethod
    def from_mapping(cls, table: dict[str, Any]) -> StylusSettings:
        """Read the settings from a TOML table; unknown keys raise naming them."""
        from bridge.nodes.haptic import _from_mapping

        return _from_mapping(cls, table, "stylus")


class StylusNode(Node):
    """The scripted-stylus device node (see the module docstring).

    Parameters
    ----------
    keys, waypoints, settings, bus, operator, status_period_s
        The robot, the operator's loop of waypoints and the node's settings.
    haptic, gains
        The ``[haptic]`` settings and the nominal gains of the servo loop
        (``settings.loop == "servo"``; default: the defaults and no groups).
    runner
        ``runner(servo, rate_hz)`` returns a started-on-demand runner that
        ticks the servo (``start``, ``stop``, ``set_stylus``, ``output``,
        ``stats``: :class:`drivers.devices.servo_device.TimedServo`); None:
        this node's thread ticks the servo itself (``Servo.tick``).
    library
        The servo's library (default: the cached build).
    """

    def __init__(self, keys: Keys, waypoints: np.ndarray,
                 settings: StylusSettings = StylusSettings(), bus: BusSettings | None = None,
                 operator: OperatorSettings = OperatorSettings(),
                 status_period_s: float = 1.0, *, haptic: Any = None, gains: M.Gains | None = None,
                 runner: Any = None, library: Any = None) -> None:
        super().__init__("stylus", keys, bus, period_s=1.0 / settings.rate_hz,
                         status_period_s=status_period_s)
        self.settings = settings
        self.operator = ScriptedOperator(waypoints, operator, settings.seed)
        self.d = int(self.operator.waypoints.shape[1])
        #: the servo loop (settings.loop == "servo"), its servo and runner
        self.loop: Any = None
        self.servo: Any = None
        self.runner: Any = None
        if settings.loop == "servo":
            self._make_servo_loop(haptic, gains, runner, library, status_period_s)
        self._intent = np.zeros(self.d)
        self._lock = threading.Lock()
        self._force = np.zeros(3)
        self._x_p: np.ndarray | None = None
        self._next_tick = 0.0
        self._next_op = 0.0
        self._t_end = math.inf
        self.sent = 0
        self.forces = 0
        self.rates = {"cmd_vel": RateMeter(), "force": RateMeter()}
        self.paused = threading.Event()
        self._last_tick = 0
        self._force_now = np.zeros(3)

    def _make_servo_loop(self, haptic: Any, gains: M.Gains | None, runner: Any, library: Any,
                         status_period_s: float) -> None:
        from bridge.nodes.haptic import HapticSettings
        from bridge.nodes.servo_loop import ServoLoop, servo_settings
        from lfh_casadi.loop.servo import Servo

        haptic = HapticSettings() if haptic is None else haptic
        if haptic.frame_id != self.settings.frame_id:
            raise ValidationError("stylus.frame_id", f"{self.settings.frame_id!r} differs from "
                                  f"haptic.frame_id {haptic.frame_id!r}")
        gains = M.Gains((), [], [], "nominal") if gains is None else gains
        self.servo = Servo(servo_settings(haptic, ring_capacity=1 << 14),
                           direct_mapping(haptic.dim), library=library)
        self.runner = None if runner is None else runner(self.servo, self.settings.rate_hz)
        stats = None if self.runner is None else self.runner.stats
        self.loop = ServoLoop(self.keys, gains, haptic, self.servo, runner_stats=stats,
                              status_period_s=status_period_s)

    def _declare(self, session: Any) -> None:
        k = self.keys
        if self.loop is None:
            self._pub = session.declare_publisher(k.cmd_vel.key, express=True)
            self.subscribe(k.force.key, self._on_force, "force")
        self.subscribe(k.state.key, self._on_state, "state")
        if self.loop is not None:
            self.loop.attach(self, session)
            if self.runner is not None:
                self.runner.start()
            self.loop.start()
        if self.settings.duration_s:
            self._t_end = time.monotonic() + self.settings.duration_s

    def _finish(self) -> None:
        if self.loop is None:
            return
        try:
            if self.runner is not None:
                self.runner.stop()
        finally:
            self.loop.close()
            self.servo.close()

    def _on_force(self, sample: Any) -> None:
        msg = self.decoder.decode(sample.key_expr, sample.payload)
        if msg is not None:
            with self._lock:
                self._force = msg.force_n
                self.forces += 1
                self.rates["force"].tick()

    def _on_state(self, sample: Any) -> None:
        msg = self.decoder.decode(sample.key_expr, sample.payload)
        if msg is not None:
            with self._lock:
                self._x_p = msg.pos_m

    def _next_delay(self, now: float) -> float:
        return self._next_tick - now

    def _periodic(self, now: float) -> None:
        if now >= self._t_end:
            self.request_stop()
            return
        if self._next_tick == 0.0:
            self._next_tick = self._next_op = now
        if now < self._next_tick:
            return
        self._next_tick += self.period_s
        if self._next_tick < now - 0.1:
            self._next_tick = now + self.period_s
            self.counters.add("overrun")
        if self.paused.is_set():  # a device that went silent (tests, watchdogs)
            return
        with self._lock:
            x_p, force = self._x_p, self._force
        if self.loop is not None:
            force = self._servo_force()
        dt_op = self.settings.operator_dt
        if x_p is not None and now >= self._next_op:
            self._next_op += dt_op
            if self._next_op < now:
                self._next_op = now + dt_op
            self._intent = self.operator.command(x_p[:self.d], np.zeros(self.d))
        vel = np.zeros(3)
        vel[:self.d] = self._intent + self.operator.settings.compliance * force[:self.d]
        if self.loop is None:
            self._pub.put(M.encode(M.VelocityCommand(vel, stamp_ns=time.time_ns(),
                                                     frame_id=self.settings.frame_id)))
        elif self.runner is not None:
            self.runner.set_stylus(vel)   # direct map: stylus [mm] = x_vd [m/s]
        else:
            self._force_now = self.servo.tick(now, vel)[0]
        self.sent += 1
        self.rates["cmd_vel"].tick()

    def _servo_force(self) -> np.ndarray:
        """Return the force of the servo's last tick (world = device frame: the direct map)."""
        if self.runner is not None:
            out = self.runner.output()
            if out.tick > self._last_tick:
                self._last_tick = out.tick
                self.forces += 1
                self.rates["force"].tick()
            return out.force_n
        return self._force_now

    def health(self) -> tuple[dict[str, float], int, str]:
        """Command and force rates."""
        rates = {k: r.rate() for k, r in self.rates.items()}
        if self.paused.is_set():
            return rates, M.WATCHDOG_WARN, "paused"
        return rates, M.WATCHDOG_OK, f"waypoint {self.operator.target}"
