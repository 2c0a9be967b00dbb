"""Seeded synthetic sessions: analytic obstacles, a scripted operator, a hidden preference.

Used by the fit benchmark, the tests and the bundled example session.  A
world is a set of labelled analytic obstacles (spheres, boxes, cylinders
from :mod:`lfh_casadi.constraints.primitives`); the scripted operator of
:mod:`lfh_casadi.scripted.operator` flies a loop of waypoints through it with a
stylus that sets ``x_vd`` and yields compliantly to the force it feels; the
drone tracks ``x_vd`` (first-order velocity response with drag).  The
MuJoCo simulator (:mod:`drivers.sim`) flies the same operator and annotator.
A scripted annotator holds a hidden preferred ``theta`` per group and edits
the nominal force at a few instants of large nominal force:
``rho_i = |F(theta*)| / |F(theta0)|`` there.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from lfh_casadi.constraints.primitives import Box, Cylinder, Primitive, Sphere
from lfh_casadi.constraints.rows import ConstraintSet
from lfh_casadi.qp.forces import solve
from lfh_casadi.scripted.operator import (
    ScriptedOperator,
    StylusSettings,
    VelocityTracking,
    record_flight,
)
from lfh_casadi.session.model import Annotations, Session


@dataclass(frozen=True)
class Obstacle:
    """An analytic obstacle with its semantic group."""

    name: str
    shape: Primitive
    group: int


@dataclass(frozen=True)
class World:
    """Labelled obstacles and the loop of waypoints the operator flies."""

    obstacles: tuple[Obstacle, ...]
    group_names: tuple[str, ...]
    waypoints: np.ndarray

    def constraints(self, x_p: np.ndarray, d_safe: float, activation: float) -> ConstraintSet:
        """Rows of every obstacle whose clearance is below ``activation`` [m]."""
        h, g, hs, grp = [], [], [], []
        for ob in self.obstacles:
            dist, grad, hess = ob.shape.distance(x_p[None, :])
            if dist[0] - d_safe < activation:
                h.append(dist[0] - d_safe)
                g.append(grad[0])
                hs.append(hess[0])
                grp.append(ob.group)
        d = x_p.shape[0]
        if not h:
            return ConstraintSet.empty(d)
        return ConstraintSet(np.array(h), np.array(g), np.array(hs), np.array(grp))


@dataclass(frozen=True)
class FlightConfig:
    """Settings of a scripted flight."""

    #: sample period [s]
    dt: float = 0.01
    #: time constant of u_ref = (x_vd - x_v) / dt_ref [s]
    dt_ref: float = 0.5
    #: operator cruise speed [m/s]
    speed: float = 1.5
    #: drone velocity-tracking time constant [s]
    tau_v: float = 0.25
    #: linear drag [1/s]
    drag: float = 0.05
    #: operator compliance: x_vd += compliance * F [m/s per N]
    compliance: float = 0.25
    #: safety margin d_safe [m]
    d_safe: float = 0.3
    #: rows are produced when h < activation [m]
    activation: float = 2.0
    #: force gain
    k_f: float = 1.0
    #: constraint slots per sample
    m_max: int = 8
    #: admissible gain range (Ω)
    theta_bounds: tuple[float, float] = (0.05, 20.0)


GROUPS = ("person", "car", "tree", "building")


def make_world(seed: int = 0, n_obstacles: int = 12, d: int = 3, groups=GROUPS,
               size: float = 12.0) -> World:
    """Make a seeded field of labelled obstacles around a loop of waypoints."""
    rng = np.random.default_rng(seed)
    angles = np.linspace(0, 2 * np.pi, 9)[:-1]
    radius = size / 2
    wp = np.stack([radius * np.cos(angles), radius * np.sin(angles)], axis=1)
    wp += rng.normal(scale=0.6, size=wp.shape)
    if d == 3:
        wp = np.concatenate([wp, 1.5 + 0.3 * rng.normal(size=(len(wp), 1))], axis=1)
    obstacles = []
    for k in range(n_obstacles):
        gi = k % len(groups)
        # place near the path, offset sideways so the operator passes close by
        seg = k % len(wp)
        a, b = wp[seg], wp[(seg + 1) % len(wp)]
        frac = rng.uniform(0.3, 0.7)
        p = a + frac * (b - a)
        side = np.array([-(b - a)[1], (b - a)[0]])
        side /= np.linalg.norm(side)
        p = p.copy()
        p[:2] += side * rng.choice([-1, 1]) * rng.uniform(0.8, 1.6)
        name = f"{groups[gi]}_{k}"
        if groups[gi] == "building":
            half = tuple(rng.uniform(0.4, 0.8, size=d))
            shape: Primitive = Box(tuple(p), half)
        elif groups[gi] == "tree" and d == 3:
            shape = Cylinder(tuple(p), float(rng.uniform(0.3, 0.5)), 3.0)
        else:
            shape = Sphere(tuple(p), float(rng.uniform(0.3, 0.6)))
        obstacles.append(Obstacle(name, shape, gi))
    return World(tuple(obstacles), tuple(groups), wp)


class _AnalyticDrone:
    """The analytic world as a :class:`~lfh_casadi.scripted.operator.Plant`.

    Velocity tracking, no camera.
    """

    def __init__(self, world: World, cfg: FlightConfig) -> None:
        self.world, self.cfg = world, cfg
        self.dynamics = VelocityTracking(cfg.tau_v, cfg.drag)
        self.x_p = world.waypoints[0].astype(float).copy()
        self.x_v = np.zeros(world.waypoints.shape[1])

    def constraints(self) -> ConstraintSet:
        return self.world.constraints(self.x_p, self.cfg.d_safe, self.cfg.activation)

    def step(self, x_vd_m_s: np.ndarray) -> "_AnalyticDrone":
        self.x_p, self.x_v = self.dynamics.step(self.x_p, self.x_v, x_vd_m_s, self.cfg.dt)
        return self


def fly(world: World, theta: np.ndarray, n_samples: int, cfg: FlightConfig = FlightConfig(),
        seed: int = 0) -> Session:
    """Fly the loop with gains ``theta`` (G, 2) and record ``n_samples`` samples."""
    drone = _AnalyticDrone(world, cfg)
    operator = ScriptedOperator(world.waypoints, StylusSettings(cfg.speed, cfg.compliance), seed)
    return record_flight(drone, drone, operator, theta, n_samples, dt=cfg.dt, dt_ref=cfg.dt_ref,
                         k_f=cfg.k_f, m_max=cfg.m_max, group_names=world.group_names,
                         theta_bounds=cfg.theta_bounds)


@dataclass(frozen=True)
class Annotator:
    """A scripted user with a hidden preferred ``theta`` per group."""

    theta_star: np.ndarray
    n_edits: int = 12
    length_scale: float = 0.3
    noise: float = 1e-4
    min_gap: float = field(default=1.0)

    def annotate(self, session: Session) -> Annotations:
        """Edits at instants of large nominal force, spaced ``min_gap`` [s] apart."""
        f0 = np.linalg.norm(solve(session, session.theta0).force, axis=1)
        fs = np.linalg.norm(solve(session, self.theta_star).force, axis=1)
        order = np.argsort(-f0)
        picked: list[int] = []
        floor = max(1e-6, 0.2 * f0.max(initial=0.0))
        for j in order:
            if f0[j] < floor or len(picked) >= self.n_edits:
                break
            if all(abs(session.t[j] - session.t[k]) >= self.min_gap for k in picked):
                picked.append(int(j))
        idx = np.array(sorted(picked), dtype=int)
        rho = np.clip(fs[idx] / f0[idx], 0.0, 5.0) if idx.size else np.zeros(0)
        return Annotations(session.t[idx], rho, self.length_scale, self.noise)


def make_session(n_samples: int = 400, seed: int = 0, n_groups: int = 4, d: int = 3,
                 n_edits: int | None = None) -> tuple[Session, np.ndarray]:
    """Make a seeded annotated session and the hidden ``theta*`` that produced its edits."""
    rng = np.random.default_rng(seed)
    cfg = FlightConfig()
    groups = (GROUPS[:n_groups] if n_groups <= len(GROUPS)
              else tuple(f"group{k}" for k in range(n_groups)))
    world = make_world(seed, n_obstacles=3 * n_groups, d=d, groups=groups)
    theta0 = np.tile([[1.0, 2.0]], (n_groups, 1))
    session = fly(world, theta0, n_samples, cfg, seed=seed)
    # hidden preference: some groups stronger/earlier, some weaker, one unchanged
    scale = rng.choice([0.35, 0.6, 1.0, 1.8, 2.6], size=(n_groups, 1))
    theta_star = np.clip(theta0 * scale * rng.uniform(0.8, 1.25, size=(n_groups, 2)),
                         *cfg.theta_bounds)
    edits = n_edits if n_edits is not None else max(6, min(400, n_samples // 60))
    gap = max(0.3, session.t[-1] / (3 * edits))
    ann = Annotator(theta_star, n_edits=edits, min_gap=gap).annotate(session)
    return session.with_annotations(ann), theta_star


#: a hidden preference that edits can express: on seeded flights the edits'
#: wish (a rescaled nominal force) is close to its force (``theta*`` alone
#: reduces the MSE by 68-93 % on seeds 1-8 at 600 samples). Person rows
#: earlier and stronger, car rows later, trees nominal, buildings a little later.
REACHABLE_PREFERENCE = np.array([[0.6, 1.2], [1.6, 3.2], [1.0, 2.0], [1.3, 2.6]])

#: a preference beyond what edits express: ``theta*`` gives forces up to 7.7
#: times the nominal and in another direction (another row active; cosine
#: 0.37 on seed 1 near t = 2.9 s), past the 5x an edit can ask for, so the
#: wish is not its force (``theta*`` alone scores -107 % on seed 1).
BEYOND_EDITS_PREFERENCE = np.array([[0.35, 0.7], [2.6, 5.2], [1.0, 2.0], [1.8, 3.6]])


def flights_of_one_preference(theta_star: np.ndarray, seeds=(1, 2, 3), n_samples: int = 600,
                              n_edits: int = 16, min_gap: float = 0.25) -> list[Session]:
    """Flights in worlds of the given seeds, each annotated by the same hidden ``theta_star``.

    Each flight flies its own seeded world (:func:`make_world`, 12 obstacles)
    with the nominal gains ``(1, 2)`` per group, and the :class:`Annotator`
    of ``theta_star`` edits it (``n_edits`` at most, ``min_gap`` [s] apart):
    the data of a lab's several flights of one operator.
    """
    theta0 = np.tile([[1.0, 2.0]], (len(GROUPS), 1))
    out = []
    for seed in seeds:
        s = fly(make_world(seed, n_obstacles=12), theta0, n_samples, seed=seed)
        ann = Annotator(np.asarray(theta_star, dtype=float), n_edits=n_edits,
                        min_gap=min_gap).annotate(s)
        out.append(s.with_annotations(ann))
    return out
