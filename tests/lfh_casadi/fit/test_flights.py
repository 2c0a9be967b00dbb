"""Joint fits of several flights, against per-flight GPs and exact QPs computed here.

The flights are synthetic flights of one hidden preference ``THETA_STAR`` in
worlds made with different seeds; the metrics are recomputed from
:func:`lfh_casadi.qp.forces.solve` and :func:`lfh_casadi.preference.gp.posterior`
per flight, not through the pipeline.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from lfh_casadi.errors import ValidationError
from lfh_casadi.fit import pipeline
from lfh_casadi.fit.flights import Flight, flight_weights, join, joint_cache
from lfh_casadi.preference import gp
from lfh_casadi.qp import forces
from lfh_casadi.qp.status import Status
from lfh_casadi.scripted import synthetic
from lfh_casadi.session.model import Session

THETA0 = np.tile([[1.0, 2.0]], (4, 1))
#: the hidden preference: person weaker, car stronger, tree and building as nominal
THETA_STAR = np.array([[0.35, 0.7], [2.6, 5.2], [1.0, 2.0], [1.8, 3.6]])


def flights_of_one_preference(seeds=(1, 2, 3), n_samples: int = 300) -> list[Flight]:
    """Flights in seeded worlds, each annotated by the same hidden ``THETA_STAR``."""
    out = []
    for seed in seeds:
        world = synthetic.make_world(seed, n_obstacles=12)
        s = synthetic.fly(world, THETA0, n_samples, seed=seed)
        ann = synthetic.Annotator(THETA_STAR, n_edits=16, min_gap=0.25).annotate(s)
        out.append(Flight(f"seed{seed}", s.with_annotations(ann)))
    return out


def exact_eval(s: Session, theta: np.ndarray, f_tol: float = 1e-4) -> dict:
    """MSE of ``theta`` on ``s``'s informative samples, from forces.solve and the GP alone."""
    nom = forces.solve(s, s.theta0)
    rho, _ = gp.posterior(s.annotations, s.t)
    wish = np.clip(rho, 0, None)[:, None] * nom.force
    bad = Status.RELAXED | Status.DEGENERATE | Status.BAD_INPUT | Status.SOLVER_FAILED
    inf = ((nom.mu > 0).any(axis=1) & (np.linalg.norm(nom.force, axis=1) > f_tol)
           & ((nom.status & bad) == 0))
    f = forces.solve(s, theta).force
    e0 = np.sum((nom.force - wish)[inf] ** 2, axis=1)
    e = np.linalg.norm((f - wish)[inf], axis=1)
    return {"n_informative": int(inf.sum()), "nominal_mse": float(e0.mean()),
            "mse": float(np.mean(e**2)), "mean_error": float(e.mean()),
            "mse_reduction_pct": 100 * (1 - np.mean(e**2) / e0.mean())}


@pytest.fixture(scope="module")
def flights() -> list[Flight]:
    return flights_of_one_preference()


@pytest.fixture(scope="module")
def joint(flights):
    """The top-K and grouped fit on the first two flights."""
    return pipeline.fit_flights(flights[:2], ["grouped", "topk"])


def test_join_keeps_each_flights_gp(flights):
    j = join(flights)
    s = j.session
    assert s.n == sum(f.session.n for f in flights)
    assert np.all(np.diff(s.t) > 0)
    cache = joint_cache(j)
    joined_rho, _ = gp.posterior(s.annotations, s.t)
    for i, f in enumerate(flights):
        rho, var = gp.posterior(f.session.annotations, f.session.t)
        np.testing.assert_allclose(cache[1][j.sl(i)], rho, atol=1e-12)
        np.testing.assert_allclose(cache[2][j.sl(i)], var, atol=1e-12)
        # the gap keeps even the joined edits on their own flight
        np.testing.assert_allclose(joined_rho[j.sl(i)], rho, atol=1e-9)
        f0 = forces.solve(f.session, f.session.theta0).force
        np.testing.assert_allclose(cache[0].force[j.sl(i)], f0, atol=1e-12)
        np.testing.assert_allclose(cache[3][j.sl(i)], np.clip(rho, 0, None)[:, None] * f0,
                                   atol=1e-12)


@pytest.mark.parametrize("field,change", [
    ("theta0", lambda s: dataclasses.replace(s, theta0=s.theta0 * 1.5)),
    ("k_f", lambda s: dataclasses.replace(s, k_f=2.0)),
    ("theta_bounds", lambda s: dataclasses.replace(s, theta_bounds=(0.1, 10.0))),
    ("group_names", lambda s: dataclasses.replace(s, group_names=("a", "b", "c", "d"))),
])
def test_join_refuses_flights_that_disagree(flights, field, change):
    other = Flight("odd", change(flights[1].session))
    with pytest.raises(ValidationError) as err:
        join([flights[0], other])
    assert err.value.field == field
    assert field in str(err.value) and "'odd'" in str(err.value)


def test_join_refuses_a_flight_without_edits(flights):
    bare = Flight("bare", flights[1].session.with_annotations(None))
    with pytest.raises(ValidationError, match="'bare' has no edits"):
        join([flights[0], bare])


def test_join_maps_another_group_order(flights):
    s = flights[1].session
    perm = np.array([2, 0, 3, 1])         # old index -> new index
    names = tuple(np.array(s.group_names)[np.argsort(perm)])
    group = np.where(s.group >= 0, perm[np.maximum(s.group, 0)], -1)
    theta0 = np.empty_like(s.theta0)
    theta0[perm] = s.theta0
    shuffled = dataclasses.replace(s, group_names=names, group=group, theta0=theta0)
    j = join([flights[0], Flight("shuffled", shuffled)])
    np.testing.assert_array_equal(j.session.group[j.sl(1)], s.group)
    want = forces.solve(s, THETA_STAR).force
    np.testing.assert_allclose(forces.solve(j.session, THETA_STAR).force[j.sl(1)], want,
                               atol=1e-12)


def test_equal_flight_weights_give_each_flight_the_same_total(flights):
    j = join(flights)
    inf = joint_cache(j)[4]
    w = flight_weights(j, inf, "equal")
    totals = [w[j.sl(i)][inf[j.sl(i)]].sum() for i in range(len(flights))]
    np.testing.assert_allclose(totals, 1.0)
    assert np.all(flight_weights(j, inf, "samples") == 1.0)
    with pytest.raises(ValidationError, match="flight-weight"):
        flight_weights(j, inf, "long")


def test_joint_topk_finds_the_groups_the_flights_share(flights, joint):
    # independently: groups active in the informative samples of both flights
    # whose hidden gains differ from the nominal ones
    shared = set(range(4))
    for f in flights[:2]:
        s = f.session
        nom = forces.solve(s, s.theta0)
        inf = (nom.mu > 0).any(axis=1)
        active = np.unique(s.group[inf][(nom.mu[inf] > 0) & (s.group[inf] >= 0)])
        shared &= set(active.tolist())
    preferred = {g for g in shared if not np.allclose(THETA_STAR[g], THETA0[g])}
    assert len(preferred) == 2
    names = flights[0].session.group_names
    assert set(joint.variants["topk"].learned_groups) == {names[g] for g in preferred}


def test_joint_fit_reports_exact_per_flight_metrics(flights, joint):
    for v in ("nominal", "grouped", "topk"):
        res = joint.variants[v]
        for f in flights[:2]:
            want = exact_eval(f.session, res.theta)
            got = res.flights[f.name]
            for k in ("n_informative", "mse", "mean_error", "mse_reduction_pct"):
                assert got[k] == pytest.approx(want[k], rel=1e-9, abs=1e-12), (v, f.name, k)
    assert joint.variants["topk"].flights["seed1"]["mse_reduction_pct"] > 50
    doc = joint.to_json()
    assert set(doc["flights"]) == {"seed1", "seed2"}
    assert doc["flight_weight"] == "equal"
    assert set(doc["variants"]["topk"]["flights"]["seed2"]) == {
        "n_samples", "n_informative", "mean_error", "mse", "mse_reduction_pct"}


def test_gains_fitted_on_two_flights_reduce_the_mse_on_the_third(flights, joint):
    third = flights[2].session
    own = pipeline.fit_flights([flights[2]], ["grouped", "topk"])
    for v in ("grouped", "topk"):
        held = exact_eval(third, joint.variants[v].theta)
        assert held["mse"] < held["nominal_mse"], v
        kept = held["mse_reduction_pct"] / own.variants[v].mse_reduction_pct
        print(f"{v}: held-out reduction {held['mse_reduction_pct']:.1f} %, own "
              f"{own.variants[v].mse_reduction_pct:.1f} %, kept {100 * kept:.0f} %")


def test_gains_fitted_on_two_flights_of_a_reachable_preference_keep_the_thirds_reduction():
    # a preference edits can express (its own force scores > 60 % on each flight's
    # edits): the third flight keeps >= 80 % of its own fit's reduction (the
    # benchmark's target), scored here by exact QPs and the flight's GP alone
    theta_star = synthetic.REACHABLE_PREFERENCE
    sessions = synthetic.flights_of_one_preference(theta_star, (1, 2, 3), n_samples=300)
    fl = [Flight(f"seed{i}", s) for i, s in enumerate(sessions, start=1)]
    for f in fl:
        assert exact_eval(f.session, theta_star)["mse_reduction_pct"] > 60, f.name
    trained = pipeline.fit_flights(fl[:2], ["grouped"]).variants["grouped"]
    own = pipeline.fit_flights(fl[2:], ["grouped"]).variants["grouped"]
    held = exact_eval(fl[2].session, trained.theta)
    own_red = exact_eval(fl[2].session, own.theta)["mse_reduction_pct"]
    assert own_red > 50
    assert held["mse_reduction_pct"] >= 0.8 * own_red
    # and the learned gains moved towards the preference for the groups it changes
    names = fl[0].session.group_names
    for g in ("person", "car"):
        k = names.index(g)
        assert np.sign(np.log(trained.theta[k, 0])) == np.sign(np.log(theta_star[k, 0])), g


def test_folds_are_disjoint_and_cover_every_flight():
    for n in (2, 3, 5):
        fs = pipeline.folds(n)
        assert sorted(h for _, h in fs) == list(range(n))
        for train, held in fs:
            assert held not in train and sorted(train + [held]) == list(range(n))
    with pytest.raises(ValidationError, match="at least 2 flights"):
        pipeline.folds(1)


def test_theta_from_gains_refuses_unknown_groups(flights):
    s = flights[0].session
    theta = pipeline.theta_from_gains(s, {"car": (3.0, 4.0)})
    np.testing.assert_array_equal(theta[1], [3.0, 4.0])
    np.testing.assert_array_equal(theta[[0, 2, 3]], s.theta0[[0, 2, 3]])
    with pytest.raises(ValidationError, match="unknown groups"):
        pipeline.theta_from_gains(s, {"boat": (1.0, 1.0)})
