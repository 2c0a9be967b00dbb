"""Fit every requested variant of a session or of joined flights; score gains (no I/O).

* :func:`fit_session`: one session's variants.
* :func:`fit_flights`: one gain set from the edits of several flights
  (:mod:`lfh_casadi.fit.flights` joins them); per-flight metrics.
* :func:`score`: given gains on one flight against that flight's own edits
  (exact QPs), what ``lfh eval`` reports.
* :func:`cross_validate`: leave one flight out, fit on the others, score on it,
  and compare with the flight's own fit.
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass, field
from typing import Mapping

import numpy as np

from lfh_casadi.errors import ValidationError
from lfh_casadi.fit import bilevel as fit_mod
from lfh_casadi.fit.flights import Flight, Joined, flight_weights, join, joint_cache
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
    #: wall time of this variant's problem build and fit [s] (the nominal problem shared
    #: by all variants, the exact evaluation and the outputs excluded)
    fit_seconds: float
    learned_groups: list[str]
    info: dict = field(default_factory=dict)
    #: flight name -> :func:`score` of ``theta`` on that flight (joint fits)
    flights: dict[str, dict] = field(default_factory=dict)


@dataclass
class FitReport:
    """All variants of one session."""

    session: Session
    problem: Problem        # the nominal variant's problem (F0, F_wish, informative)
    variants: dict[str, VariantResult]
    #: the joined flights (:func:`fit_flights`), else None
    joined: Joined | None = None
    #: ``--flight-weight`` of a joint fit
    flight_weight: str | None = None
    #: :func:`cross_validate`'s result, if run
    cross_validation: dict | None = None

    def to_json(self) -> dict:
        """Return the ``metrics.json`` document.

        A joint fit adds ``flight_weight``, a top-level ``flights``
        (``{NAME: {source, n_samples, n_informative, t_offset_s}}``) and per
        variant ``flights`` (``{NAME: {n_samples, n_informative, mean_error, mse,
        mse_reduction_pct}}``, on that flight's own edits); a cross-validation adds
        ``cross_validation`` (see :func:`cross_validate`).
        """
        names = self.session.group_names
        doc = {
            "n_samples": self.session.n,
            "n_informative": int(self.problem.idx.size),
            "n_excluded_infeasible": int(self.problem.n_excluded),
            "n_saturated": self.problem.n_saturated,
            "f_max": self.session.f_max,
            "variants": {
                k: {"mean_error": v.mean_error, "mse": v.mse,
                    "mse_reduction_pct": v.mse_reduction_pct, "fit_seconds": v.fit_seconds,
                    "method": v.method, "learned_groups": v.learned_groups,
                    "gains": {g: [float(a), float(b)]
                              for g, (a, b) in zip(names, v.theta, strict=True)}}
                | ({"flights": v.flights} if v.flights else {})
                for k, v in self.variants.items()},
        }
        if self.joined is not None:
            doc["flight_weight"] = self.flight_weight
            doc["flights"] = {
                f.name: {"source": f.session.source, "n_samples": f.session.n,
                         "n_informative": next(iter(self.variants.values()))
                         .flights.get(f.name, {}).get("n_informative"),
                         "t_offset_s": float(off)}
                for f, off in zip(self.joined.flights, self.joined.offsets, strict=True)}
        if self.cross_validation is not None:
            doc["cross_validation"] = self.cross_validation
        return doc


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
                settings: FitSettings = FitSettings(), progress=None, cache=None,
                sample_weights: np.ndarray | None = None) -> FitReport:
    """Fit the requested variants with ``method`` and evaluate them exactly.

    Parameters
    ----------
    cache
        :func:`~lfh_casadi.fit.problem.nominal`'s result, if already known.
    sample_weights
        (N,) factors multiplied into every variant's sample weights, then
        normalized to mean 1 (the flight weights of a joint fit).
    """
    if method not in METHODS:
        raise ValidationError("method", f"unknown {method!r}; choose from {list(METHODS)}")
    cache = cache or nominal(session, settings)
    base = build_problem(session, "nominal", settings, cache=cache)
    nominal_mse = metrics(base, session.theta0)["mse"]
    results = {}
    for name in expand_variants(variants):
        if progress:
            progress(f"variant {name}")
        t_build = time.perf_counter()  # fit_seconds: this variant's problem build and its fit
        prob = base if name == "nominal" else build_problem(session, name, settings, cache=cache)
        if sample_weights is not None and prob.idx.size and name != "nominal":
            w = prob.weights * np.asarray(sample_weights, dtype=float)[prob.idx]
            prob = dataclasses.replace(prob, weights=w / w.mean())
        if name == "nominal":
            theta, secs, meth, info = session.theta0.copy(), 0.0, "nominal", {}
        else:
            runner = fit_mod.fit_bilevel if method == "bilevel" else fit_mod.fit_diffqp
            res = runner(prob, progress=progress)
            theta, meth, info = res.theta, res.method, res.info
            secs = time.perf_counter() - t_build
        met = metrics(base, theta)
        red = 100.0 * (1.0 - met["mse"] / nominal_mse) if nominal_mse > 0 else 0.0
        learned = [session.group_names[g] for g in np.flatnonzero(prob.pmap >= 0)]
        results[name] = VariantResult(name, meth, theta, met["mean_error"], met["mse"], red,
                                      secs, learned, info)
    return FitReport(session, base, results)


def theta_from_gains(session: Session, gains: Mapping[str, tuple[float, float]],
                     source: str | None = None) -> np.ndarray:
    """Per-group gains (G, 2) of ``session`` from a gains file's ``{group: (k1, k2)}``.

    Groups the file does not name keep the session's ``theta0`` (as the
    haptic loop's gain table does on a partial update).

    Raises
    ------
    ValidationError
        The file names a group the session does not have.
    """
    unknown = sorted(set(gains) - set(session.group_names))
    if unknown:
        where = f"the session {session.source}" if session.source else "the session"
        raise ValidationError("gains", f"unknown groups {unknown}; {where} has groups "
                              f"{list(session.group_names)}", source)
    theta = session.theta0.copy()
    for g, (k1, k2) in gains.items():
        theta[session.group_names.index(g)] = (k1, k2)
    return theta


def score(session: Session, theta: np.ndarray, settings: FitSettings = FitSettings(),
          cache=None) -> dict:
    """Exact metrics of the gains ``theta`` (G, 2) on ``session``'s own edits.

    Returns
    -------
    dict
        ``n_samples``, ``n_informative``, ``nominal_mse``, ``mse``, ``mean_error``
        and ``mse_reduction_pct = 100 (1 - mse / nominal_mse)`` over the
        session's informative samples (0 when the nominal MSE is 0).
    """
    base = build_problem(session, "nominal", settings, cache=cache or nominal(session, settings))
    nom = metrics(base, session.theta0)["mse"]
    met = metrics(base, np.asarray(theta, dtype=float))
    red = 100.0 * (1.0 - met["mse"] / nom) if nom > 0 else 0.0
    return {"n_samples": session.n, "n_informative": int(base.idx.size), "nominal_mse": nom,
            "mse": met["mse"], "mean_error": met["mean_error"], "mse_reduction_pct": red}


def fit_flights(flights: list[Flight], variants: list[str] | None = None,
                method: str = "bilevel", settings: FitSettings = FitSettings(),
                flight_weight: str = "equal", progress=None) -> FitReport:
    """Fit one gain set to the edits of every flight (see :mod:`lfh_casadi.fit.flights`).

    The flights are joined into one session, each flight keeping its own GP;
    top-K is chosen over all of them; ``flight_weight`` (``equal`` or
    ``samples``) sets the per-flight sample weights.  Every variant's result
    carries its :func:`score` on each flight.
    """
    joined = join(flights)
    cache = joint_cache(joined, settings)
    sw = flight_weights(joined, cache[4], flight_weight)
    report = fit_session(joined.session, variants, method, settings, progress, cache=cache,
                         sample_weights=sw if len(flights) > 1 else None)
    fcache = [nominal(f.session, settings) for f in joined.flights] if len(flights) > 1 else [cache]
    for v in report.variants.values():
        v.flights = {f.name: {k: sc[k] for k in ("n_samples", "n_informative", "mean_error",
                                                 "mse", "mse_reduction_pct")}
                     for f, c in zip(joined.flights, fcache, strict=True)
                     for sc in [score(f.session, v.theta, settings, cache=c)]}
    report.joined, report.flight_weight = joined, flight_weight
    return report


def folds(n_flights: int) -> list[tuple[list[int], int]]:
    """Leave-one-flight-out folds: ``(training flights, held-out flight)`` for each flight."""
    if n_flights < 2:
        raise ValidationError("--cross-validate", f"needs at least 2 flights, got {n_flights}")
    return [([j for j in range(n_flights) if j != i], i) for i in range(n_flights)]


def cross_validate(flights: list[Flight], variants: list[str] | None = None,
                   method: str = "bilevel", settings: FitSettings = FitSettings(),
                   flight_weight: str = "equal", progress=None) -> dict:
    """Leave-one-flight-out: fit on the others, score on the held-out flight.

    Returns
    -------
    dict
        ``{"folds": [{"held_out": NAME, "trained_on": [NAME, ...]}, ...],
        "flights": {NAME: {VARIANT: {own_mse_reduction_pct,
        heldout_mse_reduction_pct, kept_pct, nominal_mse, heldout_mse, own_mse,
        gains}}}}`` with ``kept_pct = 100 heldout / own`` (None when the own
        reduction is not positive); the learned variants only.
    """
    joined = join(flights)   # validates that the flights agree before any fit
    flights = joined.flights
    out_folds, per = [], {}
    for train, held in folds(len(flights)):
        name = flights[held].name
        if progress:
            progress(f"cross-validation: {name} held out")
        own = fit_flights([flights[held]], variants, method, settings, flight_weight)
        other = fit_flights([flights[j] for j in train], variants, method, settings,
                            flight_weight)
        out_folds.append({"held_out": name, "trained_on": [flights[j].name for j in train]})
        cache = nominal(flights[held].session, settings)
        per[name] = {}
        for v, res in other.variants.items():
            if v == "nominal":
                continue
            sc = score(flights[held].session, res.theta, settings, cache=cache)
            own_red = own.variants[v].mse_reduction_pct
            per[name][v] = {
                "nominal_mse": sc["nominal_mse"], "own_mse": own.variants[v].mse,
                "heldout_mse": sc["mse"], "own_mse_reduction_pct": own_red,
                "heldout_mse_reduction_pct": sc["mse_reduction_pct"],
                "kept_pct": 100.0 * sc["mse_reduction_pct"] / own_red if own_red > 0 else None,
                "gains": {g: [float(a), float(b)] for g, (a, b)
                          in zip(joined.session.group_names, res.theta, strict=True)}}
    return {"folds": out_folds, "flights": per}
