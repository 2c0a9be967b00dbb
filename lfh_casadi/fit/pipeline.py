"""Fit every requested variant of a session and collect the results (no I/O)."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from lfh_casadi.fit import bilevel as fit_mod
from lfh_casadi.fit.problem import VARIANTS, FitSettings, Problem, build_problem, metrics, nominal
from lfh_casadi.session.model import Session

METHODS = ("bilevel", "diffqp")


@dataclass
class VariantResult:
    """One variant's fitted gains and exact metrics."""

    name: str
    method: str
    theta: np.ndarray
    mean_error: float
    mse: float
    mse_reduction_pct: float
    fit_seconds: float
    learned_groups: list[str]
    info: dict = field(default_factory=dict)


@dataclass
class FitReport:
    """All variants of one session."""

    session: Session
    problem: Problem        # the nominal variant's problem (F0, F_wish, informative)
    variants: dict[str, VariantResult]

    def to_json(self) -> dict:
        """Return the ``metrics.json`` document."""
        names = self.session.group_names
        return {
            "n_samples": self.session.n,
            "n_informative": int(self.problem.idx.size),
            "n_excluded_infeasible": int(self.problem.n_excluded),
            "variants": {
                k: {"mean_error": v.mean_error, "mse": v.mse,
                    "mse_reduction_pct": v.mse_reduction_pct, "fit_seconds": v.fit_seconds,
                    "method": v.method, "learned_groups": v.learned_groups,
                    "gains": {g: [float(a), float(b)]
                              for g, (a, b) in zip(names, v.theta, strict=True)}}
                for k, v in self.variants.items()},
        }


def expand_variants(requested: list[str] | None) -> list[str]:
    """Variant names in canonical order (``all`` or none -> every variant); nominal first."""
    if not requested or "all" in requested:
        return list(VARIANTS)
    out = ["nominal"] + [v for v in VARIANTS if v in requested and v != "nominal"]
    unknown = [v for v in requested if v not in VARIANTS]
    if unknown:
        from lfh_casadi.errors import ValidationError
        raise ValidationError("variant",
                              f"unknown {unknown}; choose from {list(VARIANTS)} or 'all'")
    return out


def fit_session(session: Session, variants: list[str] | None = None, method: str = "bilevel",
                settings: FitSettings = FitSettings(), progress=None) -> FitReport:
    """Fit the requested variants with ``method`` and evaluate them exactly."""
    if method not in METHODS:
        from lfh_casadi.errors import ValidationError
        raise ValidationError("method", f"unknown {method!r}; choose from {list(METHODS)}")
    cache = nominal(session, settings)
    base = build_problem(session, "nominal", settings, cache=cache)
    nominal_mse = metrics(base, session.theta0)["mse"]
    results = {}
    for name in expand_variants(variants):
        if progress:
            progress(f"variant {name}")
        prob = base if name == "nominal" else build_problem(session, name, settings, cache=cache)
        if name == "nominal":
            theta, secs, meth, info = session.theta0.copy(), 0.0, "nominal", {}
        else:
            runner = fit_mod.fit_bilevel if method == "bilevel" else fit_mod.fit_diffqp
            res = runner(prob, progress=progress)
            theta, secs, meth, info = res.theta, res.seconds, res.method, res.info
        met = metrics(base, theta)
        red = 100.0 * (1.0 - met["mse"] / nominal_mse) if nominal_mse > 0 else 0.0
        learned = [session.group_names[g] for g in np.flatnonzero(prob.pmap >= 0)]
        results[name] = VariantResult(name, meth, theta, met["mean_error"], met["mse"], red,
                                      secs, learned, info)
    return FitReport(session, base, results)
