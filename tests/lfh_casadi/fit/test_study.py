"""A study across participants: per participant, the joint fit and leave-one-flight-out.

Two synthetic participants with opposite hidden preferences for the person
group fly two or three flights each (seeded worlds, the scripted operator and
annotator of :mod:`lfh_casadi.scripted.synthetic`; :func:`make_session` draws
its hidden preference from its seed, so one participant's flights are made
from its parts with one ``theta*``). The numbers of the study document are
checked against :func:`tests.lfh_casadi.fit.test_flights.exact_eval`
(forces.solve and the GP per flight), not through the pipeline.
"""

from __future__ import annotations

import numpy as np
import pytest

from lfh_casadi.fit.flights import Flight
from lfh_casadi.fit.problem import FitSettings
from lfh_casadi.fit.study import ONE_FLIGHT, fit_participant, participant_doc, study_doc, table
from lfh_casadi.qp import forces
from lfh_casadi.scripted import synthetic
from lfh_casadi.session.model import Annotations
from tests.lfh_casadi.fit.test_flights import THETA0, exact_eval

#: hidden preferences: "ana" wants the person force weaker (and the car's stronger),
#: "ben" the person force stronger (and the car's weaker); both leave tree as nominal
PREFERENCES = {"ana": np.array([[0.35, 0.7], [2.6, 5.2], [1.0, 2.0], [1.8, 3.6]]),
               "ben": np.array([[2.6, 5.2], [0.35, 0.7], [1.0, 2.0], [0.6, 1.2]])}
#: each participant's flights, one world seed each
SEEDS = {"ana": (1, 2, 3), "ben": (4, 5)}


def participant_flights(theta_star: np.ndarray, seeds, n_samples: int = 200) -> list[Flight]:
    """Flights in seeded worlds flown with ``THETA0``, annotated by one hidden ``theta_star``."""
    out = []
    for k, seed in enumerate(seeds):
        world = synthetic.make_world(seed, n_obstacles=12)
        s = synthetic.fly(world, THETA0, n_samples, seed=seed)
        ann = synthetic.Annotator(theta_star, n_edits=16, min_gap=0.25).annotate(s)
        out.append(Flight(f"flight{k + 1}", s.with_annotations(ann)))
    return out


@pytest.fixture(scope="module")
def study():
    """The study document of ana (3 flights), ben (2) and cem (1 flight, ana's preference)."""
    flights = {p: participant_flights(PREFERENCES[p], SEEDS[p]) for p in SEEDS}
    flights["cem"] = participant_flights(PREFERENCES["ana"], (6,))
    results = {p: fit_participant(p, fl, ["topk"]) for p, fl in flights.items()}
    doc = study_doc({p: participant_doc(r) for p, r in results.items()}, ["topk"], "bilevel",
                    FitSettings(), "equal")
    return doc, flights


def test_the_learned_gains_move_in_the_direction_of_each_participants_preference(study):
    doc, _ = study
    person = {p: np.array(doc["participants"][p]["variants"]["topk"]["gains"]["person"])
              for p in doc["participants"]}
    for p in ("ana", "ben"):
        assert "person" in doc["participants"][p]["variants"]["topk"]["learned_groups"]
        # the sign of log(learned / theta0) is the sign of log(theta* / theta0), both gains
        np.testing.assert_array_equal(np.sign(np.log(person[p] / THETA0[0])),
                                      np.sign(np.log(PREFERENCES[p][0] / THETA0[0])))
    assert np.all(person["ana"] < person["ben"])


def test_every_reduction_equals_an_exact_evaluation_of_its_gains(study):
    doc, flights = study
    for p, fl in flights.items():
        pd = doc["participants"][p]
        r = pd["variants"]["topk"]
        gains = np.array([r["gains"][g] for g in pd["group_names"]])
        for f in fl:
            got = r["flights"][f.name]
            want = exact_eval(f.session, gains)
            assert pd["flights"][f.name]["n_informative"] == want["n_informative"]
            assert pd["flights"][f.name]["nominal_mse"] == pytest.approx(want["nominal_mse"],
                                                                         rel=1e-9)
            assert got["in_sample_mse"] == pytest.approx(want["mse"], rel=1e-9)
            assert got["in_sample_mse_reduction_pct"] == pytest.approx(
                want["mse_reduction_pct"], rel=1e-9)
            if len(fl) == 1:
                continue
            held = np.array([got["heldout_gains"][g] for g in pd["group_names"]])
            want = exact_eval(f.session, held)
            assert got["heldout_mse"] == pytest.approx(want["mse"], rel=1e-9)
            assert got["heldout_mse_reduction_pct"] == pytest.approx(
                want["mse_reduction_pct"], rel=1e-9)
            assert got["kept_pct"] == pytest.approx(
                100 * got["heldout_mse_reduction_pct"] / got["own_mse_reduction_pct"])


def test_the_summary_is_the_mean_over_flights_and_kept_a_ratio_of_means(study):
    doc, _ = study
    for p in ("ana", "ben"):
        r = doc["participants"][p]["variants"]["topk"]
        per = r["flights"].values()
        for k in ("in_sample_mse_reduction_pct", "own_mse_reduction_pct",
                  "heldout_mse_reduction_pct"):
            assert r[k] == pytest.approx(np.mean([f[k] for f in per]), rel=1e-12)
        assert r["kept_pct"] == pytest.approx(100 * r["heldout_mse_reduction_pct"]
                                              / r["own_mse_reduction_pct"])
        # held-out gains of a participant with several flights still reduce the MSE
        assert r["heldout_mse_reduction_pct"] > 0


def test_held_out_gains_are_fitted_on_the_other_flights_only(study):
    doc, flights = study
    for p in ("ana", "ben"):
        names = [f.name for f in flights[p]]
        for n, f in doc["participants"][p]["variants"]["topk"]["flights"].items():
            assert f["trained_on"] == [m for m in names if m != n]


def test_a_participant_with_one_flight_has_no_held_out_numbers_and_the_table_says_why(study):
    doc, _ = study
    pd = doc["participants"]["cem"]
    r = pd["variants"]["topk"]
    assert pd["heldout_note"] == ONE_FLIGHT
    assert r["heldout_mse_reduction_pct"] is None and r["kept_pct"] is None
    assert r["flights"]["flight1"]["heldout_gains"] is None
    assert r["in_sample_mse_reduction_pct"] > 0
    rows = [line for line in table(doc).splitlines() if line.startswith("| cem ")]
    assert len(rows) == 1 and "n/a (one flight)" in rows[0]


def test_the_table_has_a_row_per_participant_and_group_and_marks_groups_kept_at_theta0(study):
    doc, _ = study
    lines = table(doc).splitlines()[2:]
    assert len(lines) == 3 * 4
    for p in ("ana", "ben", "cem"):
        r = doc["participants"][p]["variants"]["topk"]
        head = next(i for i, line in enumerate(lines) if line.startswith(f"| {p} |"))
        for line, g in zip(lines[head:head + 4], doc["participants"][p]["group_names"],
                           strict=True):
            cells = [c.strip() for c in line.split("|")[1:-1]]
            assert cells[3] == g + ("" if g in r["learned_groups"] else " (θ0)")
            assert float(cells[4]) == pytest.approx(r["gains"][g][0], abs=5e-3)
            assert float(cells[5]) == pytest.approx(r["gains"][g][1], abs=5e-3)


def test_a_flight_without_informative_samples_is_left_out_of_the_means():
    good = participant_flights(PREFERENCES["ana"], (1,))[0]
    s = good.session
    quiet = np.flatnonzero(np.linalg.norm(forces.solve(s, s.theta0).force, axis=1) <= 1e-4)
    assert quiet.size > 10
    empty = s.subset(quiet).with_annotations(Annotations(s.t[quiet[3:4]], np.array([2.0]), 0.3))
    pd = participant_doc(fit_participant("x", [good, Flight("empty", empty)], ["topk"]))
    r = pd["variants"]["topk"]
    assert pd["flights"]["empty"]["n_informative"] == 0
    mean = r["in_sample_mse_reduction_pct"]
    assert mean == r["flights"]["flight1"]["in_sample_mse_reduction_pct"]
    # fitted on a flight with nothing to match, the held-out gains are the nominal ones
    assert r["flights"]["flight1"]["heldout_gains"] == pd["theta0"]
    assert r["heldout_mse_reduction_pct"] == pytest.approx(0.0, abs=1e-9)
