"""The fast simulator: an analytic world behind the DroneSim interface.

:class:`SyntheticSim` satisfies :class:`drivers.sim.base.DroneSim` (``dt``,
``reset(seed)``, ``step(x_vd) -> SimState``, ``constraints()``,
``render()``) with the drone model of the synthetic sessions
(:class:`lfh_casadi.scripted.operator.VelocityTracking`) and the analytic rows of
every obstacle of :func:`lfh_casadi.scripted.synthetic.make_world` closer than
``activation``. It renders no images (``render()`` returns ``{}``) and costs
microseconds per step: the bus tests and the bundled simulated rig use it;
the MuJoCo simulator (:mod:`drivers.sim.mujoco_sim`) plugs into the same node.
"""

from __future__ import annotations

import numpy as np

from drivers.sim.base import SimState
from lfh_casadi.constraints.rows import ConstraintSet
from lfh_casadi.scripted.operator import VelocityTracking
from lfh_casadi.scripted.synthetic import FlightConfig, World, make_world


class SyntheticSim:
    """A drone in a seeded analytic world (see the module docstring).

    Parameters
    ----------
    world
        Obstacles and waypoints; default
        :func:`lfh_casadi.scripted.synthetic.make_world` of ``seed``.
    cfg
        Drone model (``tau_v``, ``drag``), ``d_safe``, ``activation``; ``dt`` is the step.
    seed
        World seed when ``world`` is not given.
    """

    def __init__(self, world: World | None = None, cfg: FlightConfig = FlightConfig(),
                 seed: int = 0) -> None:
        self.world = make_world(seed) if world is None else world
        self.cfg = cfg
        self.dynamics = VelocityTracking(cfg.tau_v, cfg.drag)
        self.dt = float(cfg.dt)
        self.d = int(self.world.waypoints.shape[1])
        self.reset(seed)

    @property
    def group_names(self) -> tuple[str, ...]:
        """Names of the obstacle groups (row group ``g`` is ``group_names[g]``)."""
        return self.world.group_names

    @property
    def waypoints(self) -> np.ndarray:
        """The loop the operator flies."""
        return self.world.waypoints

    def reset(self, seed: int = 0) -> SimState:
        """Put the drone at rest at the first waypoint (the world is fixed; ``seed`` unused)."""
        self.t = 0.0
        self.x_p = self.world.waypoints[0].astype(float).copy()
        self.x_v = np.zeros(self.d)
        return self.state()

    def state(self) -> SimState:
        """Return the current state (3-vectors; a 2-D world has ``z = 0``)."""
        x_p = np.zeros(3)
        x_v = np.zeros(3)
        x_p[:self.d], x_v[:self.d] = self.x_p, self.x_v
        return SimState(self.t, x_p, x_v, np.eye(3))

    def step(self, x_vd_m_s: np.ndarray) -> SimState:
        """Advance ``dt`` tracking the commanded velocity [m/s] (3 or d entries)."""
        x_vd = np.asarray(x_vd_m_s, dtype=float)[:self.d]
        if not np.isfinite(x_vd).all():
            x_vd = np.zeros(self.d)
        self.x_p, self.x_v = self.dynamics.step(self.x_p, self.x_v, x_vd, self.dt)
        self.t += self.dt
        return self.state()

    def constraints(self) -> ConstraintSet:
        """Rows of every obstacle closer than ``activation`` at the current position."""
        return self.world.constraints(self.x_p, self.cfg.d_safe, self.cfg.activation)

    def render(self) -> dict[str, np.ndarray]:
        """No camera in the analytic world."""
        return {}
