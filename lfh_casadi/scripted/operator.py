r"""The scripted operator, the drone's velocity tracking and the recorded haptic loop.

Shared by the synthetic sessions (:mod:`lfh_casadi.scripted.synthetic`, analytic
obstacles) and the simulator (:mod:`drivers.sim`, MuJoCo), so both fly the
same operator through the same loop:

* :class:`ScriptedOperator`: a stylus model.  It aims the commanded velocity
  ``x_vd`` at the next waypoint at the cruise speed (slowing down within
  ``slow_radius``), adds a slowly varying wobble (a seeded first-order
  filtered noise: a hand is never still), and yields compliantly to the force
  it feels: ``x_vd += compliance * F``.
* :class:`VelocityTracking`: the drone's response to ``x_vd``, a double
  integrator with a first-order velocity loop and linear drag,

  .. math:: \dot x_v = (x_{vd} - x_v) / \tau_v - c_{drag}\, x_v .

* :func:`record_flight`: the haptic loop of one flight.  Every step the
  operator commands ``x_vd`` from the force of the previous step,
  ``u_ref = (x_vd - x_v) / dt_ref``, the plant reports its constraint rows
  (the ``m_max`` closest kept, :func:`lfh_casadi.loop.law.closest_rows`), the force solver of
  :func:`lfh_casadi.qp.binding.load` gives the force (no saturation:
  ``f_max = inf``), the sample is recorded, and the plant executes
  ``x_vd``.  The result is a :class:`~lfh_casadi.session.model.Session` whose forces
  :func:`lfh_casadi.qp.forces.solve` reproduces exactly.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from lfh_casadi.constraints.rows import ConstraintSet
from lfh_casadi.errors import ValidationError
from lfh_casadi.loop.law import closest_rows
from lfh_casadi.qp import binding
from lfh_casadi.session.model import DEFAULT_THETA_BOUNDS, Session


@dataclass(frozen=True)
class StylusSettings:
    """How the scripted operator moves the stylus."""

    #: cruise speed [m/s]
    speed: float = 1.5
    #: compliance to the felt force: ``x_vd += compliance * F`` [m/s per N]
    compliance: float = 0.25
    #: a waypoint counts as reached within this distance [m]
    reach_radius: float = 0.7
    #: the commanded speed ramps down linearly within this distance of the waypoint [m]
    slow_radius: float = 0.5
    #: wobble filter pole (per step), in [0, 1)
    wobble_decay: float = 0.98
    #: wobble filter input gain (per step)
    wobble_gain: float = 0.02
    #: standard deviation of the wobble filter's input noise [m/s]
    wobble_scale: float = 0.8

    def __post_init__(self) -> None:
        for name in ("speed", "reach_radius", "slow_radius"):
            if not getattr(self, name) > 0:
                raise ValidationError(name, f"must be > 0, got {getattr(self, name)!r}")
        if not (0 <= self.wobble_decay < 1):
            raise ValidationError("wobble_decay", f"must be in [0, 1), got {self.wobble_decay!r}")
        if self.compliance < 0 or self.wobble_gain < 0 or self.wobble_scale < 0:
            raise ValidationError("compliance", "compliance and wobble terms must be >= 0")


class ScriptedOperator:
    """Flies a loop of waypoints through a stylus that sets ``x_vd``.

    Parameters
    ----------
    waypoints
        (n, d) loop of waypoints [m], ``n >= 2``; the flight starts at
        ``waypoints[0]`` and heads for ``waypoints[1]``.
    settings
        Speed, compliance, wobble.
    seed
        Seed of the wobble noise.
    """

    def __init__(self, waypoints: np.ndarray, settings: StylusSettings = StylusSettings(),
                 seed: int = 0) -> None:
        wp = np.asarray(waypoints, dtype=float)
        if wp.ndim != 2 or wp.shape[0] < 2 or wp.shape[1] not in (2, 3):
            raise ValidationError("waypoints",
                                  f"expected shape (n >= 2, d in (2, 3)), got {wp.shape}")
        self.waypoints = wp
        self.settings = settings
        self._rng = np.random.default_rng(seed)
        self._wobble = np.zeros(wp.shape[1])
        #: index of the waypoint being flown to
        self.target = 1
        #: number of waypoints reached so far
        self.reached = 0

    def command(self, x_p: np.ndarray, force: np.ndarray) -> np.ndarray:
        """Return the commanded velocity ``x_vd`` [m/s] at ``x_p`` feeling ``force`` [N]."""
        s = self.settings
        goal = self.waypoints[self.target]
        delta = goal - x_p
        dist = np.linalg.norm(delta)
        if dist < s.reach_radius:
            self.target = (self.target + 1) % len(self.waypoints)
            self.reached += 1
        self._wobble = s.wobble_decay * self._wobble + s.wobble_gain * self._rng.normal(
            scale=s.wobble_scale, size=self._wobble.shape[0])
        x_vd = s.speed * delta / max(dist, 1e-9) * min(1.0, dist / s.slow_radius) + self._wobble
        return x_vd + s.compliance * force          # the operator yields to the force


@dataclass(frozen=True)
class VelocityTracking:
    """The drone's velocity loop: ``dx_v/dt = (x_vd - x_v) / tau_v - drag * x_v``."""

    #: velocity-tracking time constant [s]
    tau_v: float = 0.25
    #: linear drag [1/s]
    drag: float = 0.05

    def __post_init__(self) -> None:
        if not self.tau_v > 0 or self.drag < 0:
            raise ValidationError("tau_v", f"need tau_v > 0 and drag >= 0, got {self.tau_v!r}, "
                                           f"{self.drag!r}")

    def acceleration(self, x_v: np.ndarray, x_vd: np.ndarray) -> np.ndarray:
        """Acceleration [m/s^2] commanded by ``x_vd`` at velocity ``x_v``."""
        return (x_vd - x_v) / self.tau_v - self.drag * x_v

    def step(self, x_p: np.ndarray, x_v: np.ndarray, x_vd: np.ndarray,
             dt: float) -> tuple[np.ndarray, np.ndarray]:
        """Position and velocity after ``dt`` [s] (acceleration held over the step)."""
        acc = self.acceleration(x_v, x_vd)
        return x_p + dt * x_v + 0.5 * dt**2 * acc, x_v + dt * acc


class PlantState(Protocol):
    """What the loop reads of a plant's state."""

    x_p: np.ndarray
    x_v: np.ndarray


class Plant(Protocol):
    """A drone the haptic loop can fly (e.g. a :class:`drivers.sim.base.DroneSim`)."""

    def constraints(self) -> ConstraintSet:
        """Constraint rows at the current state."""
        ...

    def step(self, x_vd_m_s: np.ndarray) -> PlantState:
        """Execute the commanded velocity for one step; the new state."""
        ...


def record_flight(plant: Plant, state: PlantState, operator: ScriptedOperator,
                  theta: np.ndarray, n_samples: int, *, dt: float, dt_ref: float,
                  k_f: float, m_max: int, group_names: tuple[str, ...],
                  theta_bounds: tuple[float, float] = DEFAULT_THETA_BOUNDS,
                  on_step: Callable[[int, PlantState, np.ndarray], None] | None = None,
                  ) -> Session:
    """Fly ``n_samples`` steps of the haptic loop with gains ``theta`` and record them.

    Parameters
    ----------
    plant, state
        The drone and its state at the start (after a reset).
    operator
        The scripted operator.
    theta
        (G, 2) gains ``(k1, k2)`` per group; the session's ``theta0``.
    n_samples
        Number of steps recorded (sample ``j`` at ``t = j * dt``).
    dt, dt_ref
        Step length [s] and the time constant of ``u_ref`` [s].
    k_f, m_max
        Force gain and constraint slots per sample (the closest rows are kept).
    group_names, theta_bounds
        Stored in the session.
    on_step
        Called after each step's force with ``(j, state, force)`` (e.g. to grab
        camera frames).
    """
    theta = np.asarray(theta, dtype=float)
    d = operator.waypoints.shape[1]
    solver = binding.load(d, int(m_max))
    x_p = np.asarray(state.x_p, dtype=float)
    x_v = np.asarray(state.x_v, dtype=float)
    force = np.zeros(d)
    m = m_max
    rec = {k: np.zeros((n_samples, d)) for k in ("x_p", "x_v", "x_vd", "u_ref")}
    H = np.zeros((n_samples, m))
    G = np.zeros((n_samples, m, d))
    HS = np.zeros((n_samples, m, d, d))
    GR = -np.ones((n_samples, m), dtype=np.int64)
    for j in range(n_samples):
        x_vd = operator.command(x_p, force)
        u_ref = (x_vd - x_v) / dt_ref
        rows = closest_rows(plant.constraints(), m)
        k1, k2 = theta[rows.group, 0], theta[rows.group, 1]
        force = solver.solve(x_v, u_ref, rows.h, rows.grad, rows.hess, k1=k1, k2=k2,
                             k_f=k_f, f_max=np.inf).F
        rec["x_p"][j], rec["x_v"][j], rec["x_vd"][j], rec["u_ref"][j] = x_p, x_v, x_vd, u_ref
        r = rows.m
        H[j, :r], G[j, :r], HS[j, :r], GR[j, :r] = rows.h, rows.grad, rows.hess, rows.group
        if on_step is not None:
            on_step(j, state, force)
        # the drone executes the operator's command
        state = plant.step(x_vd)
        x_p = np.asarray(state.x_p, dtype=float)
        x_v = np.asarray(state.x_v, dtype=float)
    return Session(t=np.arange(n_samples) * dt, h=H, grad_h=G, hess_h=HS, group=GR,
                   group_names=tuple(group_names), theta0=theta, k_f=k_f,
                   theta_bounds=theta_bounds, dt_ref=dt_ref, **rec)
