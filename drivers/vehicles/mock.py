"""A mock vehicle: integrates the commanded velocity, in-process, no hardware.

:class:`MockVehicle` is a first-class :class:`~drivers.vehicles.base.Vehicle`:
the tests drive the generic node with it, and a demo can fly a bus rig with
no drone. Its own thread plays the vehicle's radio: every ``1 / state_rate_hz``
it advances a first-order velocity loop towards the last command
(``dv/dt = (v_cmd - v) / tau_s``; ``tau_s = 0`` follows the command at once),
integrates the position, and reports the state.

What a test can do to it: :meth:`MockVehicle.go_silent` (stop reporting, as
a vehicle out of radio range), :meth:`MockVehicle.resume`,
``battery_pct = ...`` (reported with every state), ``fail_sends = True``
(every command raises ``OSError``). What it records: every command
(:attr:`MockVehicle.commands`), the holds, the lands.

Frames: the bus world frame throughout (x, y, z up); the attitude is level
with the heading integrated from the commanded yaw rate.

``lfh run mock`` (:func:`main`) serves one on the bus behind the generic
vehicle node (:mod:`drivers.vehicles.node`): ``status/mock``, ``state`` at
``--state-rate`` (50 Hz), ``cmd_vel`` obeyed with ``--cmd-timeout`` (0.25 s),
from ``--start X,Y,Z`` (the origin); a rig without a drone.
"""

from __future__ import annotations

import argparse
import logging
import math
import threading
import time
from collections.abc import Mapping, Sequence

import numpy as np

from drivers.vehicles.base import Vehicle, VehicleState, VehicleTexts
from lfh_casadi.checks import require_positive
from lfh_casadi.errors import ValidationError

log = logging.getLogger(__name__)


class MockVehicle(Vehicle):
    """A simulated drone behind the vehicle interface (see the module docstring).

    Parameters
    ----------
    state_rate_hz
        How often it reports its state [Hz].
    tau_s
        Time constant of its velocity loop [s] (0: exact).
    start_m
        (3,) start position in the world [m].
    state_timeout_s
        No state for this long is a lost link (:meth:`link_problem`) [s].
    takeoff
        Take off in :meth:`connect` (then :attr:`flying` until :meth:`land`).
    battery_pct
        Reported battery level [%] (``nan``: not reported).
    name
        The vehicle's name (the node's status is ``status/<name>``).
    """

    texts = VehicleTexts(hold_word="hold", hold_text="holding (zero velocity)",
                         command_rate="commands", send_fault="fault/send")

    def __init__(self, state_rate_hz: float = 50.0, tau_s: float = 0.0,
                 start_m: Sequence[float] = (0.0, 0.0, 0.0), state_timeout_s: float = 0.5,
                 takeoff: bool = False, battery_pct: float = math.nan,
                 name: str = "mock") -> None:
        super().__init__()
        self.name = name
        self.state_rate_hz, self.tau_s, self.state_timeout_s = state_rate_hz, tau_s, state_timeout_s
        require_positive(self, "state_rate_hz", "state_timeout_s")
        require_positive(self, "tau_s", allow_zero=True)
        self.period_s = 1.0 / float(state_rate_hz)
        self.takeoff = takeoff
        #: reported with every state [%]
        self.battery_pct = float(battery_pct)
        #: when True, every command raises OSError (a broken radio)
        self.fail_sends = False
        #: every command received: (t_monotonic, vel_world_m_s, yaw_rate_rad_s)
        self.commands: list[tuple[float, np.ndarray, float]] = []
        #: t_monotonic of every land
        self.lands: list[float] = []
        self._counts = {"commands": 0, "holds": 0, "states": 0}
        self._lock = threading.Lock()
        self._pos = np.asarray(start_m, dtype=float).reshape(3).copy()
        self._vel = np.zeros(3)
        self._yaw = 0.0
        self._cmd = (np.zeros(3), 0.0)
        self._flying = False
        self._silent = threading.Event()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    # ------------------------------------------------------------ lifecycle

    def connect(self) -> None:
        """Start reporting states; take off if asked."""
        if self._thread is None:
            self._stop.clear()
            self._thread = threading.Thread(target=self._run, name=f"{self.name}-radio",
                                            daemon=True)
            self._thread.start()
        if self.takeoff:
            self._flying = True

    def close(self) -> None:
        """Stop reporting (bounded wait)."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(1.0)
            self._thread = None

    # ------------------------------------------------------------ commands

    def send_velocity(self, vel_world_m_s: np.ndarray, yaw_rate_rad_s: float,
                      stamp_ns: int) -> None:
        """Follow this velocity [m/s] and yaw rate [rad/s] from now on."""
        self._command(np.asarray(vel_world_m_s, dtype=float).reshape(3), float(yaw_rate_rad_s))
        self._counts["commands"] += 1

    def hold(self) -> None:
        """Follow zero velocity."""
        self._command(np.zeros(3), 0.0)
        self._counts["holds"] += 1

    def _command(self, vel: np.ndarray, yaw_rate: float) -> None:
        if self.fail_sends:
            raise OSError("mock radio: send failed")
        if not (np.all(np.isfinite(vel)) and math.isfinite(yaw_rate)):
            raise ValidationError("vel_world_m_s", f"expected finite values, got {vel}, "
                                                   f"{yaw_rate}")
        with self._lock:
            self._cmd = (vel.copy(), yaw_rate)
            self.commands.append((time.monotonic(), vel.copy(), yaw_rate))

    def land(self) -> bool:
        """Stop and land where it is (instantly); always confirmed."""
        with self._lock:
            self._cmd = (np.zeros(3), 0.0)
            self._vel = np.zeros(3)
            self._flying = False
            self.lands.append(time.monotonic())
        return True

    @property
    def flying(self) -> bool:
        """Whether :meth:`connect` took off and no :meth:`land` came since."""
        return self._flying

    # ------------------------------------------------------------ state

    def go_silent(self) -> None:
        """Stop reporting states (the commands still arrive)."""
        self._silent.set()

    def resume(self) -> None:
        """Report states again."""
        self._silent.clear()

    def link_problem(self, now: float) -> str | None:
        """Return ``"no state from the mock vehicle for X s"`` once silent too long."""
        latest = self.read_state()
        age = math.inf if latest is None else now - latest.t_monotonic
        if age > self.state_timeout_s:
            since = "ever" if math.isinf(age) else f"{age:.1f} s"
            return f"no state from the mock vehicle for {since}"
        return None

    def counts(self) -> Mapping[str, int]:
        """Return the commands, holds and states counted so far."""
        return dict(self._counts)

    def _run(self) -> None:
        next_t = time.monotonic()
        last = next_t
        while not self._stop.is_set():
            now = time.monotonic()
            dt, last = now - last, now
            with self._lock:
                v_cmd, yaw_rate = self._cmd
                a = 1.0 if self.tau_s == 0 else min(1.0, dt / self.tau_s)
                self._vel = self._vel + a * (v_cmd - self._vel)
                self._pos = self._pos + self._vel * dt
                self._yaw = (self._yaw + yaw_rate * dt + math.pi) % (2 * math.pi) - math.pi
                state = VehicleState(self._pos.copy(), self._vel.copy(),
                                     np.array([0.0, 0.0, math.sin(self._yaw / 2),
                                               math.cos(self._yaw / 2)]),
                                     np.array([0.0, 0.0, yaw_rate]), now, self.battery_pct)
            if not self._silent.is_set():
                self._counts["states"] += 1
                try:
                    self._emit(state)
                except Exception:  # noqa: BLE001 - a listener must not end the radio thread
                    log.exception("%s: state listener failed", self.name)
            next_t += self.period_s
            self._stop.wait(max(0.0, next_t - time.monotonic()))


# ---------------------------------------------------------------- command line


def _xyz(text: str) -> tuple[float, float, float]:
    try:
        x, y, z = (float(v) for v in text.split(","))
    except ValueError as exc:
        raise argparse.ArgumentTypeError(f"expected X,Y,Z such as 0,0,1.2, got {text!r}") from exc
    return x, y, z


def build_parser() -> argparse.ArgumentParser:
    """Build the ``lfh run mock`` argument parser."""
    from drivers.node_cli import driver_parser, finish_parser

    p = driver_parser("lfh run mock", __doc__, "mock")
    p.add_argument("--state-rate", type=float, default=50.0, metavar="HZ",
                   help="state rate (default 50)")
    p.add_argument("--tau", type=float, default=0.0, metavar="S",
                   help="velocity time constant (default 0: follows the command at once)")
    p.add_argument("--start", type=_xyz, default=(0.0, 0.0, 0.0), metavar="X,Y,Z",
                   help="start position [m] (default 0,0,0)")
    p.add_argument("--cmd-timeout", type=float, default=0.25, metavar="S",
                   help="hold after this long without cmd_vel (default 0.25)")
    return finish_parser(p)


def main(argv: Sequence[str] | None = None) -> int:
    """Serve a mock vehicle on the bus until Ctrl-C / SIGTERM; 0 on a clean stop."""
    from bridge.keys import Keys
    from drivers.node_cli import run_driver, to_stderr
    from drivers.vehicles.node import VehicleNode, VehicleNodeSettings

    args = build_parser().parse_args(argv)
    vehicle = MockVehicle(args.state_rate, args.tau, args.start)
    settings = VehicleNodeSettings(cmd_timeout_s=args.cmd_timeout, command_rate_hz=50.0)
    return run_driver(args, lambda a, bus: VehicleNode(Keys(a.robot), vehicle, settings, bus),
                      (ValidationError,), to_stderr("lfh run mock"))


if __name__ == "__main__":
    raise SystemExit(main())
