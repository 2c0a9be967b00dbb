"""The method end to end in the MuJoCo simulator, for both safety representations (no argparse).

Per scenario (``"fpv"``: semantic constraints from the rendered depth and
labels; ``"sdf"``: signed distance grids of the same obstacles):

1. the scripted operator (:class:`~lfh_casadi.scripted.operator.ScriptedOperator`)
   flies the loop of the demo world with the nominal gains ``theta0``; every
   step is recorded (:func:`~lfh_casadi.scripted.operator.record_flight`);
2. the scripted annotator (:class:`~lfh_casadi.scripted.synthetic.Annotator`), who
   holds a hidden preferred ``theta*`` per group (:data:`PREFERENCE`: stronger
   near people, unchanged near cars, weaker near trees, none near
   buildings), edits the force at a few instants of large nominal force;
3. every variant is fitted (:func:`~lfh_casadi.fit.pipeline.fit_session`) and
   the ``lfh fit`` outputs are written (:func:`~lfh_casadi.fit.report.write_outputs`);
4. a second flight with the best variant's gains is recorded;
5. the before/after figure (:func:`drivers.sim.plot.before_after`).

:func:`run_demo` writes ``report.md``, ``metrics.json`` (``{"scenarios":
{name: M}}`` with ``M`` the ``lfh fit`` metrics document plus a ``"flights"``
summary) and the figures into the output folder, and one sub-folder per
scenario with its ``lfh fit`` outputs and the two recorded sessions.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from lfh_casadi.errors import ValidationError
from lfh_casadi.fit.pipeline import FitReport, fit_session
from lfh_casadi.fit.problem import FitSettings
from lfh_casadi.fit.report import best_variant, table, write_outputs
from lfh_casadi.qp import forces as forces_mod
from lfh_casadi.scripted.operator import ScriptedOperator, StylusSettings, record_flight
from lfh_casadi.scripted.synthetic import Annotator
from lfh_casadi.session import model as session_mod
from lfh_casadi.session.model import Session

SCENARIOS = ("fpv", "sdf")

#: The scripted annotator's hidden preferred gains ``(k1, k2)`` per group and what they mean.
#: (``h'' + k2 h' + k1 h >= 0``: a small k1 and a large k2 act earlier and harder.  On the
#: demo flights the person gains give about 2.5 times the nominal force, the tree gains about
#: half, the building gains none.)
PREFERENCE: dict[str, tuple[tuple[float, float], str]] = {
    "person": ((0.85, 2.4), "stronger"),
    "car": ((1.0, 2.0), "unchanged"),
    "tree": ((1.1, 1.9), "weaker"),
    "building": ((20.0, 0.05), "none"),
}


@dataclass(frozen=True)
class DemoSettings:
    """Settings of the demo."""

    #: length of each recorded flight [s] (about one lap of the loop at 40 s)
    seconds: float = 40.0
    #: haptic-loop (control and recording) step [s]
    dt: float = 0.02
    #: camera frame rate of the FPV scenario [Hz] (a multiple of the step)
    camera_rate_hz: float = 25.0
    #: seed of the start offset and of the operator's wobble
    seed: int = 0
    #: nominal gains (k1, k2) of every group
    theta0: tuple[float, float] = (1.0, 2.0)
    #: admissible gain range Ω
    theta_bounds: tuple[float, float] = (0.05, 20.0)
    #: time constant of u_ref [s]
    dt_ref: float = 0.5
    #: force gain
    k_f: float = 1.0
    #: constraint slots per sample
    m_max: int = 8
    #: number of edits the annotator makes (None: one per 2.5 s of flight, at least 6)
    n_edits: int | None = None
    #: GP length scale of the edits [s]
    length_scale: float = 0.8
    #: fit method: "bilevel" or "diffqp"
    method: str = "bilevel"
    #: fit settings (K of top-K, λ, ...)
    fit: FitSettings = field(default_factory=FitSettings)
    #: the operator's stylus
    stylus: StylusSettings = field(default_factory=StylusSettings)

    def __post_init__(self) -> None:
        if not self.seconds > 0:
            raise ValidationError("seconds", f"must be > 0, got {self.seconds!r}")


@dataclass
class ScenarioResult:
    """Everything one scenario produced."""

    name: str
    nominal: Session          # the annotated nominal flight
    learned: Session          # the flight with the learned gains
    report: FitReport
    variant: str              # the variant whose gains flew the second flight
    theta_star: np.ndarray
    timings: dict[str, float]
    sim_stats: dict[str, float]

    def to_json(self) -> dict:
        """Return the scenario's ``metrics.json``: ``lfh fit``'s plus a flight summary."""
        doc = self.report.to_json()
        doc["flights"] = {
            "deployed_variant": self.variant,
            "hidden_theta_star": {
                g: [float(a), float(b)]
                for g, (a, b) in zip(self.nominal.group_names, self.theta_star, strict=True)},
            "n_edits": int(self.nominal.annotations.m) if self.nominal.annotations else 0,
            "group_impulse_nominal_Ns": group_impulse(self.nominal, self.nominal.theta0),
            "group_impulse_learned_Ns": group_impulse(self.learned, self.learned.theta0),
            "timings_s": self.timings,
            **self.sim_stats,
        }
        return doc


def preference_theta(group_names: tuple[str, ...], theta0: np.ndarray) -> np.ndarray:
    """Return the annotator's hidden ``theta*`` (G, 2).

    :data:`PREFERENCE` for the groups it names, ``theta0`` for the others.
    """
    out = np.array(theta0, dtype=float, copy=True)
    for g, name in enumerate(group_names):
        if name in PREFERENCE:
            out[g] = PREFERENCE[name][0]
    return out


def group_shares(session: Session, theta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Return forces (N, d) at ``theta`` and each group's share (N, G) of the multiplier mass."""
    res = forces_mod.solve(session, theta)
    share = np.zeros((session.n, session.n_groups))
    for g in range(session.n_groups):
        share[:, g] = np.where(session.group == g, res.mu, 0.0).sum(axis=1)
    tot = share.sum(axis=1, keepdims=True)
    return res.force, np.divide(share, tot, out=np.zeros_like(share), where=tot > 0)


def group_impulse(session: Session, theta: np.ndarray) -> dict[str, float]:
    """Per group: time integral of |F| attributed to it by multiplier share [N s]."""
    force, share = group_shares(session, theta)
    dt = float(np.median(np.diff(session.t))) if session.n > 1 else 0.0
    per = (np.linalg.norm(force, axis=1)[:, None] * share).sum(axis=0) * dt
    return {g: float(v) for g, v in zip(session.group_names, per, strict=True)}


def group_bars(res: ScenarioResult) -> dict[str, dict[str, float]]:
    """Per-group force impulse [N s]: nominal flight, desired, learned replay, second flight."""
    s, p = res.nominal, res.report.problem
    _, share0 = group_shares(s, s.theta0)
    dt = float(np.median(np.diff(s.t))) if s.n > 1 else 0.0
    wish = (np.linalg.norm(p.f_wish, axis=1)[:, None] * share0).sum(axis=0) * dt
    names = s.group_names
    return {
        "nominal flight": group_impulse(s, s.theta0),
        "desired (edits, GP)": {g: float(v) for g, v in zip(names, wish, strict=True)},
        "learned gains, same flight": group_impulse(s, res.learned.theta0),
        "learned gains, 2nd flight": group_impulse(res.learned, res.learned.theta0),
    }


def run_scenario(source: str, settings: DemoSettings = DemoSettings(),
                 progress: Callable[[str], None] | None = None) -> ScenarioResult:
    """Fly, annotate, fit, fly again: one scenario of the demo."""
    from drivers.sim.mujoco_sim import MujocoDroneSim, SimSettings
    from drivers.sim.world import default_world

    if source not in SCENARIOS:
        raise ValidationError("scenario", f"unknown {source!r}; choose from {list(SCENARIOS)}")
    say = progress or (lambda _m: None)
    world = default_world()
    names = world.group_names
    theta0 = np.tile(np.asarray(settings.theta0, dtype=float), (len(names), 1))
    theta_star = preference_theta(names, theta0)
    timings: dict[str, float] = {}
    t0 = time.perf_counter()
    sim_settings = SimSettings(dt=settings.dt,
                               physics_substeps=max(1, round(settings.dt / 0.002)),
                               camera_every=max(1, round(1.0 / (settings.dt
                                                                * settings.camera_rate_hz))))
    with MujocoDroneSim(world, source, sim_settings) as sim:
        timings["sim_build"] = time.perf_counter() - t0
        n = max(2, int(round(settings.seconds / sim.dt)))
        stats: dict[str, float] = {"dt_s": sim.dt, "camera_rate_hz": sim.settings.camera_rate_hz
                                   if source == "fpv" else 0.0}

        def fly(theta: np.ndarray, label: str) -> Session:
            t1 = time.perf_counter()
            frames0 = sim.frames_rendered
            state = sim.reset(settings.seed)
            op = ScriptedOperator(world.waypoints, settings.stylus, settings.seed)
            s = record_flight(sim, state, op, theta, n, dt=sim.dt, dt_ref=settings.dt_ref,
                              k_f=settings.k_f, m_max=settings.m_max, group_names=names,
                              theta_bounds=settings.theta_bounds)
            wall = time.perf_counter() - t1
            timings[f"flight_{label}"] = wall
            stats[f"{label}_realtime_factor"] = n * sim.dt / wall
            stats[f"{label}_frames"] = sim.frames_rendered - frames0
            stats[f"{label}_waypoints_reached"] = op.reached
            stats[f"{label}_min_clearance_m"] = float(world.clearance(s.x_p).min())
            say(f"{source}: {label} flight, {n} steps ({n * sim.dt:.0f} s simulated) in "
                f"{wall:.1f} s ({n * sim.dt / wall:.1f}x real time), {op.reached} waypoints")
            return s

        nominal = fly(theta0, "nominal")
        edits = (settings.n_edits if settings.n_edits is not None
                 else max(6, int(settings.seconds / 2.5)))
        gap = max(0.3, nominal.t[-1] / (3 * edits))
        ann = Annotator(theta_star, n_edits=edits, length_scale=settings.length_scale,
                        min_gap=gap).annotate(nominal)
        if ann.m == 0:
            raise ValidationError(
                "seconds", f"the {source} nominal flight of {settings.seconds:g} s felt no force "
                "(no obstacle came within reach), so the annotator had nothing to edit; fly "
                "longer, e.g. --seconds 2 or more")
        nominal = nominal.with_annotations(ann)
        nominal = _with_source(nominal, f"demo:{source}:nominal")
        say(f"{source}: {ann.m} edits, rho in [{ann.rho.min(initial=1):.2f}, "
            f"{ann.rho.max(initial=1):.2f}]")
        t1 = time.perf_counter()
        report = fit_session(nominal, None, settings.method, settings.fit, progress)
        timings["fit"] = time.perf_counter() - t1
        variant = best_variant(report)
        learned = fly(report.variants[variant].theta, "learned")
        learned = _with_source(learned, f"demo:{source}:learned:{variant}")
    return ScenarioResult(source, nominal, learned, report, variant, theta_star, timings, stats)


def _with_source(s: Session, source: str) -> Session:
    from dataclasses import replace
    return replace(s, source=source)


def write_demo(results: dict[str, ScenarioResult], out: Path) -> dict[str, Path]:
    """Write report.md, metrics.json, the figures and the per-scenario folders into ``out``."""
    from drivers.sim.plot import before_after
    from drivers.sim.world import default_world

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    files: dict[str, Path] = {}
    world = default_world()
    titles = {"fpv": "FPV semantic constraints (rendered depth + labels)",
              "sdf": "SDF obstacles (grids of the same primitives)"}
    md = ["# lfh demo: learning from haptics in the MuJoCo simulator", "",
          "A scripted operator flies one lap of the demo world (two people, cars, trees and "
          "buildings) with nominal gains; a scripted annotator who wants the force "
          + ", ".join(f"**{how}** near {g}s" for g, (_, how) in PREFERENCE.items())
          + " edits it at a few instants; every variant is fitted; the best one flies again.", ""]
    for name, res in results.items():
        sub = out / name
        write_outputs(res.report, sub)
        session_mod.save(res.nominal, sub / "nominal.lfhs")
        session_mod.save(res.learned, sub / "learned.lfhs")
        files[f"forces-{name}"] = sub / "forces.png"
        files[f"before-after-{name}"] = before_after(
            world, res.nominal, res.learned, out / f"before-after-{name}.png",
            group_bars=group_bars(res),
            title=f"{name.upper()}: {titles[name]}; second flight with the {res.variant} gains",
            preference={g: how for g, (_, how) in PREFERENCE.items()})
        p = res.report.problem
        md += [f"## {name.upper()}: {titles[name]}", "",
               f"{res.nominal.n} samples ({res.nominal.t[-1] + res.nominal.t[1]:.0f} s), "
               f"{p.idx.size} informative, {res.nominal.annotations.m} edits; second flight "
               f"with the **{res.variant}** gains.", "",
               table(res.report), "",
               f"![before and after](before-after-{name}.png)", "",
               f"![forces]({name}/forces.png)", ""]
    files["report"] = out / "report.md"
    files["report"].write_text("\n".join(md))
    files["metrics"] = out / "metrics.json"
    files["metrics"].write_text(json.dumps(
        {"scenarios": {k: r.to_json() for k, r in results.items()}}, indent=2))
    return files


def run_demo(scenarios: tuple[str, ...] = SCENARIOS, out: Path = Path("lfh-demo"),
             settings: DemoSettings = DemoSettings(),
             progress: Callable[[str], None] | None = None) -> dict[str, ScenarioResult]:
    """Run every scenario and write the outputs into ``out``."""
    results = {name: run_scenario(name, settings, progress) for name in scenarios}
    write_demo(results, out)
    return results
