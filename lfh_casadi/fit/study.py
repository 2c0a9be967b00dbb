"""A study across participants: one joint fit and leave-one-flight-out per participant (no I/O).

:func:`fit_participant` fits a participant's annotated flights jointly
(:func:`~lfh_casadi.fit.pipeline.fit_flights`) and, with two or more
flights, leave-one-flight-out
(:func:`~lfh_casadi.fit.pipeline.cross_validate`); :func:`participant_doc`
and :func:`study_doc` turn the results into the ``study.json`` document;
:func:`table` and :func:`flights_table` render it as Markdown.

Per variant and flight ``f`` of a participant (every number is an MSE
reduction against the nominal gains on ``f``'s informative samples and
``f``'s own edits, exact QPs, as ``lfh eval`` computes it):

* **in-sample**: the gains fitted on all the participant's flights, on ``f``;
* **own**: the gains fitted on ``f`` alone, on ``f``;
* **held-out**: the gains fitted on the participant's other flights, on ``f``;
* **kept** ``= 100 held-out / own`` (None when own is not positive).

A participant's summary averages over its flights with informative samples
(each flight counts the same, as ``--flight-weight equal`` does in the
fit), and its ``kept_pct`` is ``100 mean(held-out) / mean(own)`` (a ratio
of means: a flight whose own reduction is tiny cannot blow it up).  With one
flight there is no held-out flight: the held-out numbers are None and
``heldout_note`` says why.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Mapping

import numpy as np

from lfh_casadi.fit.flights import Flight
from lfh_casadi.fit.pipeline import FitReport, cross_validate, fit_flights
from lfh_casadi.fit.problem import FitSettings

#: ``study.json``'s format name and version
FORMAT, VERSION = "lfh-study", 1

#: the held-out note of a participant with one annotated flight
ONE_FLIGHT = "one flight: no held-out flight (fly and annotate a second one)"


@dataclass
class ParticipantResult:
    """One participant's joint fit (with its cross-validation when it has >= 2 flights)."""

    name: str
    flights: list[Flight]
    #: :func:`~lfh_casadi.fit.pipeline.fit_flights` of every flight, ``cross_validation``
    #: set when there are two or more flights
    report: FitReport


def fit_participant(name: str, flights: list[Flight], variants: list[str] | None = None,
                    method: str = "bilevel", settings: FitSettings = FitSettings(),
                    flight_weight: str = "equal", progress=None) -> ParticipantResult:
    """Fit a participant's flights jointly and, with two or more, leave-one-flight-out.

    Raises
    ------
    ValidationError
        No flight, a flight without edits, or flights that disagree on what
        defines the problem (see :func:`~lfh_casadi.fit.flights.join`).
    """
    report = fit_flights(flights, variants, method, settings, flight_weight, progress)
    if len(flights) >= 2:
        report.cross_validation = cross_validate(flights, variants, method, settings,
                                                 flight_weight, progress)
    return ParticipantResult(name, list(report.joined.flights), report)


def _mean(values: list[float | None]) -> float | None:
    vals = [v for v in values if v is not None]
    return float(np.mean(vals)) if vals else None


def _gains(names, theta: np.ndarray) -> dict[str, list[float]]:
    return {g: [float(a), float(b)] for g, (a, b) in zip(names, theta, strict=True)}


def participant_doc(result: ParticipantResult,
                    flight_info: Mapping[str, Mapping] | None = None) -> dict:
    """Return a participant's entry of ``study.json`` (see the module docstring).

    ``{"group_names", "theta0": {GROUP: [k1, k2]}, "heldout_note": str | None,
    "flights": {FLIGHT: {"n_samples", "n_informative", "nominal_mse", **flight_info}},
    "variants": {VARIANT: {"gains": {GROUP: [k1, k2]}, "learned_groups",
    "in_sample_mse_reduction_pct", "own_mse_reduction_pct",
    "heldout_mse_reduction_pct", "kept_pct", "flights": {FLIGHT:
    {"in_sample_mse", "in_sample_mse_reduction_pct", "own_mse",
    "own_mse_reduction_pct", "heldout_mse", "heldout_mse_reduction_pct",
    "kept_pct", "heldout_gains", "trained_on"}}}}}``; the held-out fields are
    None with one flight. ``flight_info`` adds fields per flight (e.g. its files).
    """
    rep = result.report
    names = list(rep.session.group_names)
    nominal = rep.variants["nominal"].flights
    cv = rep.cross_validation
    trained = {f["held_out"]: f["trained_on"] for f in cv["folds"]} if cv else {}
    flights = {f.name: {"n_samples": nominal[f.name]["n_samples"],
                        "n_informative": nominal[f.name]["n_informative"],
                        "nominal_mse": nominal[f.name]["mse"],
                        **dict((flight_info or {}).get(f.name, {}))}
               for f in result.flights}
    counted = [n for n, f in flights.items() if f["n_informative"] > 0]
    variants = {}
    for v, res in rep.variants.items():
        if v == "nominal":
            continue
        per = {}
        for n in flights:
            ins = res.flights[n]
            c = cv["flights"][n][v] if cv else None
            per[n] = {"in_sample_mse": ins["mse"],
                      "in_sample_mse_reduction_pct": ins["mse_reduction_pct"],
                      "own_mse": c["own_mse"] if c else None,
                      "own_mse_reduction_pct": c["own_mse_reduction_pct"] if c else None,
                      "heldout_mse": c["heldout_mse"] if c else None,
                      "heldout_mse_reduction_pct": c["heldout_mse_reduction_pct"] if c else None,
                      "kept_pct": c["kept_pct"] if c else None,
                      "heldout_gains": c["gains"] if c else None,
                      "trained_on": trained.get(n)}
        own = _mean([per[n]["own_mse_reduction_pct"] for n in counted])
        held = _mean([per[n]["heldout_mse_reduction_pct"] for n in counted])
        variants[v] = {
            "gains": _gains(names, res.theta), "learned_groups": list(res.learned_groups),
            "in_sample_mse_reduction_pct": _mean([per[n]["in_sample_mse_reduction_pct"]
                                                  for n in counted]),
            "own_mse_reduction_pct": own, "heldout_mse_reduction_pct": held,
            "kept_pct": (100.0 * held / own if held is not None and own is not None
                         and own > 0 else None),
            "flights": per}
    return {"group_names": names, "theta0": _gains(names, rep.session.theta0),
            "heldout_note": None if cv else ONE_FLIGHT, "flights": flights,
            "variants": variants}


def study_doc(participants: Mapping[str, dict], variants: list[str], method: str,
              settings: FitSettings, flight_weight: str, **extra) -> dict:
    """Return the ``study.json`` document.

    ``{"format": "lfh-study", "version": 1, "variants", "method", "k", "lam",
    "flight_weight", **extra, "participants": {NAME: participant_doc | {"note": str}}}``.
    """
    return {"format": FORMAT, "version": VERSION, "variants": list(variants), "method": method,
            "k": settings.k, "lam": settings.lam, "flight_weight": flight_weight, **extra,
            "participants": dict(participants)}


def _pct(x: float | None) -> str:
    return "n/a" if x is None else f"{x:.1f} %"


def table(doc: dict) -> str:
    """Return the study table (Markdown): a row per participant, variant and group.

    The participant's flights and reductions are on its first row of each
    variant; a group the variant did not learn is marked ``(θ0)`` and keeps
    the nominal gains.
    """
    lines = ["| Participant | Flights | Variant | Group | k1 | k2 | in-sample | held-out | kept |",
             "|---|---:|---|---|---:|---:|---:|---:|---:|"]
    for p, pd in doc["participants"].items():
        if "variants" not in pd:
            lines.append(f"| {p} | 0 | | | | | {pd.get('note', 'n/a')} | | |")
            continue
        nf = len(pd["flights"])
        for v, r in pd["variants"].items():
            for i, g in enumerate(pd["group_names"]):
                k1, k2 = r["gains"][g]
                mark = "" if g in r["learned_groups"] else " (θ0)"
                if i == 0:
                    held = (_pct(r["heldout_mse_reduction_pct"]) if pd["heldout_note"] is None
                            else "n/a (one flight)")
                    head = (f"| {p} | {nf} | {v} | {g}{mark} | {k1:.2f} | {k2:.2f} | "
                            f"{_pct(r['in_sample_mse_reduction_pct'])} | {held} | "
                            f"{_pct(r['kept_pct'])} |")
                    lines.append(head)
                else:
                    lines.append(f"| | | | {g}{mark} | {k1:.2f} | {k2:.2f} | | | |")
    return "\n".join(lines)


def flights_table(doc: dict) -> str:
    """Return the per-flight reductions (Markdown): a row per participant, flight and variant."""
    lines = ["| Participant | Flight | Variant | informative | in-sample | own fit | held-out "
             "| kept | held-out gains fitted on |", "|---|---|---|---:|---:|---:|---:|---:|---|"]
    for p, pd in doc["participants"].items():
        for v, r in pd.get("variants", {}).items():
            for n, f in r["flights"].items():
                trained = ", ".join(f["trained_on"]) if f["trained_on"] else "-"
                lines.append(f"| {p} | {n} | {v} | {pd['flights'][n]['n_informative']} | "
                             f"{_pct(f['in_sample_mse_reduction_pct'])} | "
                             f"{_pct(f['own_mse_reduction_pct'])} | "
                             f"{_pct(f['heldout_mse_reduction_pct'])} | {_pct(f['kept_pct'])} | "
                             f"{trained} |")
    return "\n".join(lines)
