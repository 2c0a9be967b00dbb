"""Any simulator of :mod:`drivers.sim.base` behind the vehicle interface.

:class:`SimVehicle` adapts a :class:`~drivers.sim.base.DroneSim` (the
analytic :class:`~drivers.sim.synthetic.SyntheticSim` or the MuJoCo
:class:`~drivers.sim.mujoco_sim.MujocoDroneSim`) to
:class:`drivers.vehicles.base.Vehicle`, so the generic vehicle node
(:class:`drivers.vehicles.node.VehicleNode`) flies a simulated drone exactly
as it flies a Tello: the same command timeout, failsafes and status.

It has no thread of its own: :meth:`SimVehicle.service` (on the node's
thread) runs as many steps of ``dt`` as the wall clock asks since the last
call (at most ``max_steps`` per call, so a stalled node does not run a burst)
with the last command, and reports the state after them. ``land`` stops the
drone where it is (a simulator has no ground contact). The constraint rows
and camera images of the simulator are not this adapter's business: the
simulator node (:mod:`drivers.sim.node`, ``lfh up``) publishes them on the
simulator's own clock.
"""

from __future__ import annotations

import time

import numpy as np

from drivers.frames import matrix_to_quat_xyzw
from drivers.sim.base import DroneSim, SimState
from drivers.vehicles.base import Vehicle, VehicleState, VehicleTexts
from lfh_casadi.errors import ValidationError


class SimVehicle(Vehicle):
    """A simulated drone behind the vehicle interface (see the module docstring).

    Parameters
    ----------
    sim
        The simulator (``dt``, ``reset``, ``step``).
    seed
        The reset seed of :meth:`connect`.
    max_steps
        Most simulator steps one :meth:`service` call runs.
    name
        The vehicle's name (the node's status is ``status/<name>``).
    """

    texts = VehicleTexts(hold_word="hover", hold_text="hovering (zero velocity)",
                         command_rate="commands", send_fault="fault/step")

    def __init__(self, sim: DroneSim, seed: int = 0, max_steps: int = 10,
                 name: str = "simvehicle") -> None:
        super().__init__()
        if isinstance(max_steps, bool) or not isinstance(max_steps, int) or max_steps < 1:
            raise ValidationError("max_steps", f"expected an int >= 1, got {max_steps!r}")
        self.sim = sim
        self.seed = seed
        self.max_steps = max_steps
        self.name = name
        self._cmd = np.zeros(3)
        self._clock: float | None = None
        self._flying = False

    def connect(self) -> None:
        """Reset the simulator (the drone at its start, at rest, airborne)."""
        self._report(self.sim.reset(self.seed), time.monotonic())
        self._clock = None
        self._flying = True

    def close(self) -> None:
        """Nothing to close (the simulator stays usable)."""

    def send_velocity(self, vel_world_m_s: np.ndarray, yaw_rate_rad_s: float,
                      stamp_ns: int) -> None:
        """Step with this world velocity [m/s] from now on (the simulator sets the yaw)."""
        self._cmd = np.asarray(vel_world_m_s, dtype=float).reshape(3).copy()

    def hold(self) -> None:
        """Step with zero velocity."""
        self._cmd = np.zeros(3)

    def land(self) -> bool:
        """Stop where the drone is (zero velocity from now on)."""
        self._cmd = np.zeros(3)
        self._flying = False
        return True

    @property
    def flying(self) -> bool:
        """Whether :meth:`connect` ran and no :meth:`land` came since."""
        return self._flying

    def service(self, now: float) -> bool:
        """Run the steps of ``dt`` due since the last call; report the state after them."""
        if self._clock is None:
            self._clock = now
        due = int((now - self._clock) / self.sim.dt)
        if due <= 0:
            return True
        steps = min(due, self.max_steps)
        self._clock = self._clock + due * self.sim.dt if steps == due else now
        st = None
        for _ in range(steps):
            st = self.sim.step(self._cmd)
        if st is not None:
            self._report(st, time.monotonic())
        return True

    def link_problem(self, now: float) -> str | None:
        """Return ``None``: an in-process simulator cannot go silent."""
        return None

    def _report(self, st: SimState, t: float) -> None:
        self._emit(VehicleState(np.asarray(st.x_p, float), np.asarray(st.x_v, float),
                                matrix_to_quat_xyzw(st.R_wb), np.zeros(3), t))
