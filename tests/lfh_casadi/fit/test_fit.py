"""The learning problem and the fits, against direct formulas and a derivative-free search.

The bilevel fit's reported loss is the exact one; it must not be worse than
the nominal gains or than the DiffQP baseline, it must be within 1 % of an
independent Nelder-Mead search on the exact loss for every learned variant,
and for the two-parameter ``global`` variant within 1 % of a dense grid plus
Nelder-Mead search.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import scipy.optimize

from lfh_casadi.fit import bilevel
from lfh_casadi.fit import problem as objective
from lfh_casadi.fit.bilevel import fit_bilevel, fit_diffqp
from lfh_casadi.fit.problem import VARIANTS, FitSettings, build_problem
from lfh_casadi.preference import gp
from lfh_casadi.qp import forces
from lfh_casadi.qp.status import Status
from lfh_casadi.scripted import synthetic
from lfh_casadi.session.model import Annotations, Session

LEARNED = ("global", "grouped", "topk")


@pytest.fixture(scope="module")
def session600() -> Session:
    s, _ = synthetic.make_session(600, seed=1)
    return s


@pytest.fixture(scope="module")
def cache(session600):
    return objective.nominal(session600)


@pytest.fixture(scope="module")
def fits(session600, cache):
    """Map each learned variant to (problem, bilevel result, diffqp result)."""
    out = {}
    for v in LEARNED:
        p = build_problem(session600, v, cache=cache)
        out[v] = (p, fit_bilevel(p), fit_diffqp(p))
    return out


def direct_loss(p: objective.Problem, x: np.ndarray) -> float:
    """(1/n) sum_j w_j |F_j - F_wish_j|^2 + lam |x - x0|^2 from the force solve alone."""
    s = p.session
    f = forces.solve(s, p.theta_full(x)).force[p.idx]
    rho_hat, _ = gp.posterior(s.annotations, s.t)
    f0 = forces.solve(s, s.theta0).force
    f_wish = (np.clip(rho_hat, 0, None)[:, None] * f0)[p.idx]
    err = np.sum((f - f_wish) ** 2, axis=1)
    return float(np.sum(p.weights * err) / len(p.idx) + p.lam * np.sum((x - p.x0()) ** 2))


# ------------------------------------------------------------ the problem


@pytest.mark.parametrize("variant", list(VARIANTS))
def test_problem_loss_equals_the_direct_formula(session600, cache, variant):
    p = build_problem(session600, variant, cache=cache)
    rng = np.random.default_rng(5)
    x = p.x0() * rng.uniform(0.5, 2.0, size=p.x0().shape)
    assert p.loss(x) == pytest.approx(direct_loss(p, x), rel=1e-12, abs=1e-15)


@pytest.mark.parametrize("variant", list(VARIANTS))
def test_weights_have_mean_one(session600, cache, variant):
    p = build_problem(session600, variant, FitSettings(beta=2.0), cache=cache)
    assert len(p.weights) == len(p.idx) > 0
    assert np.mean(p.weights) == pytest.approx(1.0, rel=1e-12)
    assert np.all(p.weights > 0)


def test_gp_weights_are_inverse_posterior_variance(session600, cache):
    st = FitSettings(gp_eps=0.05)
    p = build_problem(session600, "topk-gp", st, cache=cache)
    w = 1.0 / (p.sigma2[p.idx] + 0.05)
    np.testing.assert_allclose(p.weights, w / w.mean(), rtol=1e-12)


def test_semantic_weights_follow_the_learned_groups_share(session600, cache):
    p = build_problem(session600, "topk-semantic", FitSettings(beta=1.5), cache=cache)
    w = 1.0 + 1.5 * p.share[p.idx][:, p.pmap >= 0].sum(axis=1)
    np.testing.assert_allclose(p.weights, w / w.mean(), rtol=1e-12)


@pytest.mark.parametrize("k", [1, 2, 3])
def test_topk_learns_exactly_k_groups_the_most_informative(session600, cache, k):
    p = build_problem(session600, "topk", FitSettings(k=k), cache=cache)
    learned = np.flatnonzero(p.pmap >= 0)
    assert len(learned) == k == p.n_pairs
    ranked = np.argsort(-p.informativeness, kind="stable")[:k]
    assert set(learned) == set(ranked)
    # informativeness I_s = sum_j |rho_hat - 1| |F0_j| share_sj over informative samples
    f0n = np.linalg.norm(p.f0, axis=1)
    info = np.sum((np.abs(p.rho_hat - 1) * f0n)[p.idx, None] * p.share[p.idx], axis=0)
    np.testing.assert_allclose(p.informativeness, info, rtol=1e-12)


def test_shares_are_fractions_of_the_nominal_multiplier_mass(session600, cache):
    p = build_problem(session600, "grouped", cache=cache)
    res = forces.solve(session600, session600.theta0)
    j = p.idx[:20]
    tot = res.mu[j].sum(axis=1)
    for gi in range(session600.n_groups):
        mass = np.where(session600.group[j] == gi, res.mu[j], 0).sum(axis=1)
        np.testing.assert_allclose(p.share[j, gi], mass / tot, rtol=1e-12)
    np.testing.assert_allclose(p.share[p.idx].sum(axis=1), 1.0, rtol=1e-12)


def test_gradient_matches_central_differences_of_the_loss(session600, cache):
    p = build_problem(session600, "grouped", FitSettings(lam=1e-3), cache=cache)
    rng = np.random.default_rng(7)
    checked = 0
    for _ in range(6):
        x = p.x0() * rng.uniform(0.4, 2.5, size=p.x0().shape)
        r, J, res = p.residuals(x, jac=True)
        grad = 2 * J.T @ r
        fd = np.zeros_like(x)
        generic = True
        for i in range(len(x)):
            e = np.zeros_like(x)
            e[i] = 1e-6 * x[i]
            plus, minus = p.residuals(x + e), p.residuals(x - e)
            # skip points where an active set or a status changes within the step
            for _, rr in (plus, minus):
                if not (np.array_equal(rr.status, res.status)
                        and np.array_equal(rr.mu > 1e-10, res.mu > 1e-10)):
                    generic = False
            fd[i] = (plus[0] @ plus[0] - minus[0] @ minus[0]) / (2 * e[i])
        if not generic:
            continue
        np.testing.assert_allclose(grad, fd, rtol=1e-5, atol=1e-7 * np.abs(fd).max())
        checked += 1
    assert checked >= 3


def infeasible_sample_session() -> Session:
    """2-D session: samples 0..9 one active row, 10 infeasible pair, 11 degenerate, 12 idle."""
    n, m, d = 13, 2, 2
    h = np.zeros((n, m))
    g = np.zeros((n, m, d))
    group = -np.ones((n, m), dtype=int)
    u_ref = np.tile([1.0, 0.0], (n, 1))
    for j in range(10):
        h[j, 0], g[j, 0], group[j, 0] = -0.2 - 0.05 * j, [-1.0, 0.3], j % 2
    # n'u >= 1 and -n'u >= 1 at x_v = 0 with k1 = 1: no u satisfies both
    h[10], g[10], group[10] = [-1.0, -1.0], [[1.0, 0.0], [-1.0, 0.0]], [0, 1]
    h[11], g[11], group[11] = [-0.5, -0.5], [[-1.0, 0.0], [0.0, 0.0]], [0, 1]
    h[12, 0], g[12, 0], group[12, 0] = 5.0, [-1.0, 0.0], 0
    return Session(t=np.arange(n) * 0.1, x_p=np.zeros((n, d)), x_v=np.zeros((n, d)),
                   x_vd=u_ref * 0.5, u_ref=u_ref, h=h, grad_h=g, hess_h=np.zeros((n, m, d, d)),
                   group=group, group_names=("a", "b"), theta0=np.array([[1.0, 1.0], [2.0, 1.0]]),
                   k_f=1.0, theta_bounds=(0.05, 20.0),
                   annotations=Annotations(np.array([0.3, 1.0]), np.array([1.6, 1.6]), 0.5))


def test_informative_samples_exclude_infeasible_and_degenerate_ones():
    s = infeasible_sample_session()
    res = forces.solve(s, s.theta0)
    assert res.status[10] == Status.RELAXED
    assert res.status[11] == Status.DEGENERATE
    assert np.linalg.norm(res.force[10]) > 0.1 and np.linalg.norm(res.force[11]) > 0.1
    assert np.all(res.status[:10] == Status.OK) and np.all(res.mu[:10, 0] > 0)
    p = build_problem(s, "grouped")
    np.testing.assert_array_equal(p.idx, np.arange(10))
    assert p.n_excluded == 2
    assert np.all(p.weights == 1.0)
    fit = fit_bilevel(p)
    assert np.isfinite(fit.loss) and fit.loss <= p.loss(p.x0()) * (1 + 1e-9)
    met = objective.metrics(p, fit.theta)
    f = forces.solve(s, fit.theta).force
    err = np.linalg.norm(f[:10] - p.f_wish[:10], axis=1)
    assert met["mse"] == pytest.approx(np.mean(err**2), rel=1e-12)


def test_session_without_edits_is_rejected():
    s = infeasible_sample_session().with_annotations(None)
    with pytest.raises(objective.ValidationError) as exc:
        objective.nominal(s)
    assert exc.value.field == "annotations"


# ------------------------------------------------------------ the fits


@pytest.fixture(scope="module")
def independent(fits, session600):
    """Map each learned variant to a derivative-free optimum of the exact loss (loss, x).

    Nelder-Mead (adaptive simplex) from Θ0 in log coordinates clipped to Ω, on
    ``Problem.loss`` (exact QP solves at every Θ).  It shares neither the KKT NLP,
    nor the relaxation, nor the screened starts of :func:`fit_bilevel`.
    """
    lo, hi = session600.theta_bounds
    out = {}
    for v in LEARNED:
        p = fits[v][0]

        def f(z, p=p):
            return p.loss(np.clip(np.exp(z), lo, hi))

        nm = scipy.optimize.minimize(f, np.log(p.x0()), method="Nelder-Mead",
                                     options={"xatol": 1e-3, "fatol": 1e-9, "adaptive": True,
                                              "maxiter": 300 * p.x0().size})
        out[v] = (float(nm.fun), np.clip(np.exp(nm.x), lo, hi))
    return out


@pytest.mark.parametrize("variant", LEARNED)
def test_bilevel_loss_is_exact_and_not_worse_than_nominal_or_diffqp(fits, variant):
    p, bl, dq = fits[variant]
    nominal = p.loss(p.x0())
    assert bl.loss == pytest.approx(p.loss(bl.x), rel=1e-12)
    assert bl.loss == pytest.approx(direct_loss(p, bl.x), rel=1e-10)
    assert dq.loss == pytest.approx(p.loss(dq.x), rel=1e-12)
    assert bl.loss <= nominal * (1 + 1e-9)
    assert bl.loss <= dq.loss * (1 + 1e-9)
    assert bl.loss < 0.9 * nominal          # the edits are learnable: a real improvement


@pytest.mark.parametrize("variant", LEARNED)
def test_bilevel_is_as_good_as_an_independent_derivative_free_search(fits, independent,
                                                                      variant):
    """Θ0 is one of the fit's screened starts, so "not worse than nominal" alone proves little.

    The yardstick here is an independent search on the exact loss (the fixture
    ``independent``): the bilevel result must be within 1 % of its optimum, and that
    optimum itself must be a real improvement on the nominal gains (the edits are
    learnable by a method that knows nothing of the fit).
    """
    p, bl, _ = fits[variant]
    nominal = p.loss(p.x0())
    nm_loss, nm_x = independent[variant]
    assert nm_loss == pytest.approx(p.loss(nm_x), rel=1e-12)
    assert nm_loss < 0.9 * nominal, (nm_loss, nominal)
    assert bl.loss <= nominal * (1 + 1e-9)
    assert bl.loss <= 1.01 * nm_loss, (bl.loss, nm_loss, bl.x, nm_x)


@pytest.mark.parametrize("variant", LEARNED)
def test_fitted_gains_lie_in_omega_and_unlearned_groups_keep_theta0(fits, session600, variant):
    p, bl, dq = fits[variant]
    lo, hi = session600.theta_bounds
    for res in (bl, dq):
        assert res.theta.shape == (session600.n_groups, 2)
        assert np.all(res.theta >= lo) and np.all(res.theta <= hi)
        keep = p.pmap < 0
        np.testing.assert_array_equal(res.theta[keep], session600.theta0[keep])
        np.testing.assert_array_equal(res.theta, p.theta_full(res.x))
    if variant == "global":
        assert np.all(bl.theta == bl.theta[0])


def test_global_bilevel_is_within_one_percent_of_a_dense_search(fits, session600):
    p, bl, _ = fits["global"]
    lo, hi = session600.theta_bounds
    grid = np.exp(np.linspace(np.log(lo), np.log(hi), 24))
    losses = np.array([[p.loss(np.array([a, b])) for b in grid] for a in grid])
    i, j = np.unravel_index(np.argmin(losses), losses.shape)

    def f(z):  # log coordinates, clipped to Ω
        return p.loss(np.clip(np.exp(z), lo, hi))

    nm = scipy.optimize.minimize(f, np.log([grid[i], grid[j]]), method="Nelder-Mead",
                                 options={"xatol": 1e-6, "fatol": 1e-12, "maxiter": 400})
    best = min(nm.fun, losses[i, j])
    assert bl.loss <= 1.01 * best


def test_nominal_variant_has_nothing_to_learn(session600, cache):
    p = build_problem(session600, "nominal", cache=cache)
    assert p.n_pairs == 0
    for res in (fit_bilevel(p), fit_diffqp(p)):
        np.testing.assert_array_equal(res.theta, session600.theta0)
        assert res.loss == pytest.approx(p.loss(p.x0()))


def test_kkt_subset_keeps_samples_of_every_learned_pair(session600, cache):
    """The KKT NLP's samples: evenly spaced, plus enough of each learned pair's own samples."""
    p = build_problem(session600, "grouped", cache=cache)
    for m in (6, 20, 60):
        sub = bilevel._kkt_subset(p, m)
        assert set(sub.idx) <= set(p.idx)
        assert np.all(np.diff(sub.idx) > 0)
        assert np.mean(sub.weights) == pytest.approx(1.0, rel=1e-12)
        assert set(p.restricted(m).idx) <= set(sub.idx)
        for pair in range(p.n_pairs):
            def mass(q, pair=pair):
                return int((q.share[q.idx][:, q.pmap == pair].sum(axis=1) > 0).sum())
            assert mass(sub) >= min(10, mass(p)), (m, pair)
    assert bilevel._kkt_subset(p, p.idx.size) is p


def test_cached_nlp_gives_the_fresh_nlps_result_for_new_wishes(session600, cache):
    """A refit after an edit reuses the KKT NLP (wishes and weights are its parameters).

    Its result must be that of an NLP built afresh for the new wishes, and differ
    from the first fit's (the wishes really reached the NLP).
    """
    p = build_problem(session600, "topk", cache=cache)
    edited = dataclasses.replace(p, f_wish=0.8 * p.f_wish)
    st = bilevel.BilevelSettings(polish=False)
    bilevel._NLP_CACHE.clear()
    first = fit_bilevel(p, st)
    again = fit_bilevel(edited, st)
    assert again.info["nlp_cached"] and not first.info["nlp_cached"]
    bilevel._NLP_CACHE.clear()
    fresh = fit_bilevel(edited, st)
    assert not fresh.info["nlp_cached"]
    np.testing.assert_allclose(again.x, fresh.x, rtol=1e-9, atol=1e-12)
    assert again.loss == pytest.approx(edited.loss(again.x), rel=1e-12)
    assert np.max(np.abs(again.x - first.x)) > 1e-3
