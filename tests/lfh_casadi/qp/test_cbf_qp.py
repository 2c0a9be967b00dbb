"""The CasADi CBF-QP force function against independent methods.

References: OSQP at tight tolerance (hard and slack-relaxed QP), the closed
form of a projection onto one half space, the KKT conditions of the output,
and central finite differences for the sensitivities.  The compiled, batched
path (:func:`lfh_casadi.qp.forces.solve`) and the step solvers of
:func:`lfh_casadi.qp.binding.load` as the scripted loop uses them are checked
against the interpreted Function.
"""

from __future__ import annotations

import shutil

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from lfh_casadi.constraints.rows import ConstraintSet
from lfh_casadi.loop.law import closest_rows
from lfh_casadi.qp import binding, cbf_qp, forces
from lfh_casadi.qp.cbf_qp import RELAX_WEIGHT, force_function, sensitivity_function
from lfh_casadi.qp.status import Status
from lfh_casadi.session.model import Session
from tests.support.problems import Geometry, call_force, make_geometry, osqp_hard, osqp_relaxed

PROPERTY = settings(max_examples=40)
seeds = st.integers(0, 2**31 - 1)
dims = st.sampled_from([2, 3])


def tol(*arrays) -> float:
    """Absolute tolerance 1e-6 relative to the scale of the compared values."""
    return 1e-6 * (1.0 + max(float(np.max(np.abs(a), initial=0.0)) for a in arrays))


def fn_for(geo: Geometry, sens: bool = False):
    return (sensitivity_function if sens else force_function)(geo.d, geo.m)


def set_constant(geo: Geometry, i: int, c: float) -> Geometry:
    """Geometry whose row ``i`` reads ``g_i'u + c >= 0`` (through h_i)."""
    quad = geo.x_v @ geo.H[i] @ geo.x_v
    h = geo.h.copy()
    h[i] = (c - quad - geo.k2[i] * geo.g[i] @ geo.x_v) / geo.k1[i]
    return geo.with_(h=h)


def with_rows(geo: Geometry, g_new: np.ndarray, c_new: np.ndarray, seed: int = 0) -> Geometry:
    """Append used rows ``g_new (k, d)`` with constants ``c_new (k,)`` (zero Hessian)."""
    rng = np.random.default_rng(seed)
    k, d = len(c_new), geo.d
    base = Geometry(
        geo.x_v, geo.u_ref, np.concatenate([geo.h, np.zeros(k)]),
        np.concatenate([geo.g, g_new]), np.concatenate([geo.H, np.zeros((k, d, d))]),
        np.concatenate([geo.k1, rng.uniform(0.5, 3, k)]),
        np.concatenate([geo.k2, rng.uniform(0.5, 3, k)]),
        np.concatenate([geo.mask, np.ones(k)]), geo.k_f)
    for j in range(k):
        base = set_constant(base, geo.m + j, c_new[j])
    return base


def infeasible_geometry(seed: int, d: int, m_extra: int) -> Geometry:
    """Random feasible rows plus two opposing rows that both demand acceleration."""
    rng = np.random.default_rng(seed + 17)
    geo = make_geometry(seed, d, m_extra, n_used=m_extra, garbage=False)
    n = rng.normal(size=d)
    n /= np.linalg.norm(n)
    s1, s2 = rng.uniform(0.5, 2.0, 2)
    a, b = rng.uniform(0.2, 1.5, 2)        # n'u >= a and n'u <= -b: infeasible
    return with_rows(geo, np.stack([s1 * n, -s2 * n]), np.array([-a * s1, -b * s2]), seed)


def kkt_residuals(geo: Geometry, u: np.ndarray, mu: np.ndarray) -> dict[str, float]:
    used = geo.used
    c = np.where(used, geo.constants(), 0.0)
    slack = np.where(used, geo.g @ u + c, 0.0)
    mu_u = np.where(used, mu, 0.0)
    return {
        "stationarity": float(np.linalg.norm(u - geo.u_ref - geo.g[used].T @ mu[used])),
        "primal": float(max(0.0, -slack.min(initial=0.0))),
        "dual": float(max(0.0, -mu_u.min(initial=0.0))),
        "complementarity": float(np.max(np.abs(mu_u * slack), initial=0.0)),
        "masked_mu": float(np.max(np.abs(mu[~used]), initial=0.0)),
    }


# --------------------------------------------------------------- vs OSQP


@PROPERTY
@given(seed=seeds, d=dims, m=st.integers(1, 8), data=st.data())
def test_force_matches_osqp_on_random_feasible_geometry(seed, d, m, data):
    n_used = data.draw(st.integers(1, m), label="n_used")
    geo = make_geometry(seed, d, m, n_used=n_used)
    out = call_force(fn_for(geo), geo)
    u_ref, mu_ref = osqp_hard(geo)
    assert out["status"] == Status.OK
    np.testing.assert_allclose(out["u_cbf"], u_ref, rtol=0, atol=tol(u_ref))
    np.testing.assert_allclose(out["F"], geo.k_f * (u_ref - geo.u_ref), rtol=0,
                               atol=geo.k_f * tol(u_ref))
    # the multipliers are unique when the active normals are independent
    act = mu_ref > 1e-7
    if np.linalg.matrix_rank(geo.g[act]) == act.sum():
        np.testing.assert_allclose(out["mu"], mu_ref, rtol=0, atol=tol(mu_ref))


@pytest.mark.parametrize("d", [2, 3])
def test_one_constraint_force_is_the_projection_onto_the_half_space(d):
    rng = np.random.default_rng(11 + d)
    for trial in range(20):
        geo = make_geometry(100 * d + trial, d, 1, garbage=False)
        # alternate violated and satisfied at u_ref
        c = (-1.0 if trial % 2 == 0 else 1.0) * rng.uniform(0.1, 3.0) - geo.g[0] @ geo.u_ref
        geo = set_constant(geo, 0, c)
        g = geo.g[0]
        viol = max(0.0, -(g @ geo.u_ref + c))
        u_star = geo.u_ref + viol / (g @ g) * g
        out = call_force(fn_for(geo), geo)
        assert out["status"] == Status.OK
        np.testing.assert_allclose(out["u_cbf"], u_star, rtol=0,
                                   atol=1e-10 * (1 + abs(u_star).max()))
        np.testing.assert_allclose(out["mu"], [viol / (g @ g)], rtol=1e-9, atol=1e-12)
        if trial % 2:
            np.testing.assert_array_equal(out["F"], np.zeros(d))


@PROPERTY
@given(seed=seeds, d=dims, m=st.integers(1, 8))
def test_output_satisfies_the_kkt_conditions(seed, d, m):
    geo = make_geometry(seed, d, m, n_used=max(1, m - 2))
    out = call_force(fn_for(geo), geo)
    res = kkt_residuals(geo, out["u_cbf"], out["mu"])
    scale = 1 + np.abs(geo.u_ref).max() + np.abs(geo.constants()[geo.used]).max()
    assert res["stationarity"] <= 1e-9 * scale
    assert res["primal"] <= 1e-9 * scale
    assert res["dual"] == 0.0
    assert res["complementarity"] <= 1e-8 * scale**2
    assert res["masked_mu"] == 0.0


@PROPERTY
@given(seed=seeds, d=dims, k_f=st.floats(0.0, 50.0))
def test_force_is_k_f_times_the_correction(seed, d, k_f):
    geo = make_geometry(seed, d, 5, k_f=k_f)
    out = call_force(fn_for(geo), geo)
    np.testing.assert_allclose(out["F"], k_f * (out["u_cbf"] - geo.u_ref), rtol=1e-12, atol=1e-12)


def test_no_used_row_gives_zero_force_and_u_ref():
    geo = make_geometry(5, 3, 4, n_used=4)
    geo = geo.with_(mask=np.zeros(4))
    out = call_force(fn_for(geo), geo)
    assert out["status"] == Status.OK
    np.testing.assert_array_equal(out["F"], np.zeros(3))
    np.testing.assert_array_equal(out["u_cbf"], geo.u_ref)
    np.testing.assert_array_equal(out["mu"], np.zeros(4))


def test_garbage_in_masked_slots_has_no_effect():
    geo = make_geometry(21, 3, 6, n_used=3, garbage=True)
    other = make_geometry(21, 3, 6, n_used=3, garbage=False)
    assert np.array_equal(geo.mask, other.mask)
    clean = geo.with_(h=np.where(geo.used, geo.h, 0.0), g=np.where(geo.used[:, None], geo.g, 0.0),
                      k1=np.where(geo.used, geo.k1, 1.0))
    a, b = call_force(fn_for(geo), geo), call_force(fn_for(clean), clean)
    assert a["status"] == b["status"] == Status.OK
    for k in ("u_cbf", "F", "mu"):
        np.testing.assert_array_equal(a[k], b[k])


# --------------------------------------------------------------- status rules


BAD = [
    ("x_v", 0, np.nan), ("x_v", 1, np.inf), ("x_v", 0, -np.inf), ("x_v", 1, 1e9),
    ("u_ref", 0, np.nan), ("u_ref", 1, np.inf), ("u_ref", 0, -2e8),
    ("k_f", None, np.nan), ("k_f", None, np.inf), ("k_f", None, -1.0),
]


@pytest.mark.parametrize("d", [2, 3])
@pytest.mark.parametrize("name,index,value", BAD)
def test_unusable_x_v_u_ref_or_k_f_gives_zero_force_and_bad_input(d, name, index, value):
    geo = make_geometry(7 + d, d, 4)
    if name == "k_f":
        geo = geo.with_(k_f=value)
    else:
        arr = getattr(geo, name).copy()
        arr[index] = value
        geo = geo.with_(**{name: arr})
    out = call_force(fn_for(geo), geo)
    assert out["status"] & Status.BAD_INPUT
    assert not out["status"] & Status.RELAXED
    np.testing.assert_array_equal(out["F"], np.zeros(d))
    np.testing.assert_array_equal(out["mu"], np.zeros(4))
    expect_u = np.zeros(d) if name == "u_ref" else geo.u_ref
    np.testing.assert_array_equal(out["u_cbf"], expect_u)


def degenerate_variants(geo: Geometry, i: int):
    """Ways of making used row ``i`` degenerate."""
    d = geo.d
    yield "zero gradient", dict(g=np.zeros(d))
    yield "tiny gradient", dict(g=np.full(d, 1e-11))
    yield "NaN h", dict(h=np.nan)
    yield "NaN gradient", dict(g=np.full(d, np.nan))
    yield "NaN Hessian", dict(H=np.full((d, d), np.nan))
    yield "inf k2", dict(k2=np.inf)
    yield "absurd h", dict(h=1e9)
    yield "negative k1", dict(k1=-0.5)
    yield "negative k2", dict(k2=-0.5)


@pytest.mark.parametrize("d", [2, 3])
def test_degenerate_rows_are_ignored_with_degenerate_status(d):
    for trial in range(4):
        geo = make_geometry(300 + 10 * d + trial, d, 5, n_used=5, garbage=False)
        # make row 0 strongly violated so ignoring it matters
        geo = set_constant(geo, 0, -5.0 - geo.g[0] @ geo.u_ref)
        without = geo.only(np.arange(1, 5))
        ref = call_force(fn_for(without), without)
        u_osqp, _ = osqp_hard(without)
        np.testing.assert_allclose(ref["u_cbf"], u_osqp, rtol=0, atol=tol(u_osqp))
        for label, change in degenerate_variants(geo, 0):
            arrs = {k: getattr(geo, k).copy() for k in change}
            for k, v in change.items():
                arrs[k][0] = v
            bad = geo.with_(**arrs)
            out = call_force(fn_for(bad), bad)
            assert out["status"] == Status.DEGENERATE, label
            assert out["mu"][0] == 0.0, label
            np.testing.assert_allclose(out["u_cbf"], ref["u_cbf"], rtol=0, atol=1e-12,
                                       err_msg=label)
            np.testing.assert_allclose(out["mu"][1:], ref["mu"], rtol=0, atol=1e-12, err_msg=label)


@PROPERTY
@given(seed=seeds, d=dims, m=st.integers(1, 6), scale=st.sampled_from([1.0, 2.5, 1e-3]))
def test_duplicated_rows_give_the_same_answer_as_without_the_duplicate(seed, d, m, scale):
    geo = make_geometry(seed, d, m, n_used=m, garbage=False)
    a = call_force(fn_for(geo), geo)
    assert a["status"] == Status.OK
    i = int(np.argmax(a["mu"]))                 # the most active row (any row if none is)
    # duplicate row i, optionally scaled (a scaled barrier is the same constraint)
    g_dup, c_dup = scale * geo.g[i:i + 1], scale * geo.constants()[i:i + 1]
    dup = with_rows(geo, g_dup, c_dup, seed)
    b = call_force(fn_for(dup), dup)
    assert b["status"] == Status.OK
    np.testing.assert_allclose(b["u_cbf"], a["u_cbf"], rtol=0, atol=tol(a["u_cbf"]))
    np.testing.assert_allclose(b["F"], a["F"], rtol=0, atol=geo.k_f * tol(a["u_cbf"]))
    # the multiplier mass of the pair along the shared normal is row i's
    gn = np.linalg.norm(geo.g[i])
    pair = b["mu"][i] * gn + b["mu"][-1] * gn * scale
    np.testing.assert_allclose(pair, a["mu"][i] * gn, rtol=1e-6, atol=1e-9)
    assert b["mu"][i] >= 0 and b["mu"][-1] >= 0


def test_near_parallel_rows_are_solved_not_flagged():
    geo = make_geometry(42, 3, 2, n_used=2, garbage=False)
    g0 = geo.g[0]
    tilt = g0 + 1e-7 * np.linalg.norm(g0) * np.array([0.3, -0.2, 0.5])
    near = with_rows(geo, tilt[None, :], geo.constants()[:1] - 1e-9)
    near = set_constant(near, 0, -1.0 - g0 @ geo.u_ref)
    near = set_constant(near, 2, -1.0 - tilt @ geo.u_ref)
    out = call_force(fn_for(near), near)
    u_osqp, _ = osqp_hard(near)
    assert out["status"] == Status.OK
    np.testing.assert_allclose(out["u_cbf"], u_osqp, rtol=0, atol=1e-5 * (1 + abs(u_osqp).max()))


# --------------------------------------------------------------- infeasible


@PROPERTY
@given(seed=seeds, d=dims, m_extra=st.integers(0, 5))
def test_infeasible_set_gives_the_relaxed_qp_answer(seed, d, m_extra):
    geo = infeasible_geometry(seed, d, m_extra)
    out = call_force(fn_for(geo), geo)
    assert out["status"] == Status.RELAXED
    for k in ("u_cbf", "F", "mu"):
        assert np.all(np.isfinite(out[k]))
    u_ref, s_ref = osqp_relaxed(geo, RELAX_WEIGHT)
    np.testing.assert_allclose(out["u_cbf"], u_ref, rtol=0, atol=tol(u_ref))
    np.testing.assert_allclose(out["F"], geo.k_f * (u_ref - geo.u_ref), rtol=0,
                               atol=geo.k_f * tol(u_ref))
    # relaxed multipliers: u = u_ref + sum mu_i g_i, and mu_i |g_i| = W s_i on unit rows
    used = geo.used
    np.testing.assert_allclose(out["u_cbf"], geo.u_ref + geo.g[used].T @ out["mu"][used],
                               rtol=0, atol=1e-8 * (1 + abs(out["mu"]).max()))
    gn = np.linalg.norm(geo.g[used], axis=1)
    np.testing.assert_allclose(out["mu"][used] * gn, RELAX_WEIGHT * s_ref, rtol=1e-5,
                               atol=1e-6 * RELAX_WEIGHT * (1 + abs(s_ref).max()))


def test_two_opposing_rows_demanding_acceleration_balance_near_zero():
    # n'u >= 1 and -n'u >= 1: the relaxed answer is u = u_ref / (1 + 2W) along n
    d = 2
    geo = Geometry(x_v=np.zeros(d), u_ref=np.array([1.0, 0.0]), h=np.array([-1.0, -1.0]),
                   g=np.array([[1.0, 0.0], [-1.0, 0.0]]), H=np.zeros((2, d, d)),
                   k1=np.ones(2), k2=np.ones(2), mask=np.ones(2), k_f=2.0)
    out = call_force(fn_for(geo), geo)
    assert out["status"] == Status.RELAXED
    u_x = 1.0 / (1.0 + 2.0 * RELAX_WEIGHT)
    np.testing.assert_allclose(out["u_cbf"], [u_x, 0.0], rtol=0, atol=1e-10)
    np.testing.assert_allclose(out["F"], 2.0 * (np.array([u_x, 0.0]) - geo.u_ref), rtol=1e-9)


def test_relaxed_answer_does_not_depend_on_the_scale_of_a_barrier():
    # scaling h_i (and so g_i, H_i) by c > 0 describes the same constraint
    geo = infeasible_geometry(5, 3, 3)
    i = geo.m - 1
    scaled = geo.with_(h=geo.h * np.where(np.arange(geo.m) == i, 7.0, 1.0),
                       g=geo.g * np.where(np.arange(geo.m) == i, 7.0, 1.0)[:, None],
                       H=geo.H * np.where(np.arange(geo.m) == i, 7.0, 1.0)[:, None, None])
    a, b = call_force(fn_for(geo), geo), call_force(fn_for(scaled), scaled)
    assert a["status"] == b["status"] == Status.RELAXED
    np.testing.assert_allclose(b["u_cbf"], a["u_cbf"], rtol=0, atol=1e-9)


def test_degenerate_and_relaxed_bits_combine():
    geo = infeasible_geometry(9, 3, 2)
    h = geo.h.copy()
    h[0] = np.nan
    out = call_force(fn_for(geo), geo.with_(h=h))
    assert out["status"] == Status.RELAXED | Status.DEGENERATE
    assert np.all(np.isfinite(out["F"]))


# --------------------------------------------------------------- sensitivities


def fd_check(geo: Geometry, eps_rel: float = 1e-6, rtol: float = 1e-5) -> bool:
    """Compare dF_dk1/dF_dk2 with central differences; False if the point is not generic."""
    sens = fn_for(geo, sens=True)
    base = call_force(sens, geo)
    if base["status"] not in (Status.OK, Status.RELAXED):
        return False
    act0 = base["mu"] > 1e-8
    checked = 0
    for gain in ("k1", "k2"):
        for i in np.flatnonzero(geo.used):
            k = getattr(geo, gain)
            eps = eps_rel * max(1.0, abs(k[i]))
            outs = []
            for sgn in (1, -1):
                kk = k.copy()
                kk[i] += sgn * eps
                outs.append(call_force(sens, geo.with_(**{gain: kk})))
            same = all(o["status"] == base["status"] and np.array_equal(o["mu"] > 1e-8, act0)
                       for o in outs)
            if not same:
                return False
            fd = (outs[0]["F"] - outs[1]["F"]) / (2 * eps)
            an = base[f"dF_d{gain}"][:, i]
            np.testing.assert_allclose(an, fd, rtol=rtol,
                                       atol=rtol * (1 + np.abs(fd).max()) * geo.k_f,
                                       err_msg=f"dF_d{gain}[:, {i}]")
            checked += 1
    np.testing.assert_array_equal(base["dF_dk1"][:, ~geo.used], 0.0)
    np.testing.assert_array_equal(base["dF_dk2"][:, ~geo.used], 0.0)
    return checked > 0


@PROPERTY
@given(seed=seeds, d=dims, m=st.integers(1, 8))
def test_sensitivities_match_central_differences_at_generic_points(seed, d, m):
    geo = make_geometry(seed, d, m, n_used=max(1, m - 1))
    out = call_force(fn_for(geo), geo)
    # generic: active multipliers and inactive slacks clearly away from zero
    slack = geo.g @ out["u_cbf"] + np.where(geo.used, geo.constants(), 0.0)
    act = out["mu"] > 1e-8
    assume(act.any())
    assume(np.all(out["mu"][act] > 1e-4))
    assume(np.all(slack[geo.used & ~act] > 1e-4))
    assume(fd_check(geo))


@settings(max_examples=15)
@given(seed=seeds, d=dims, m_extra=st.integers(0, 3))
def test_relaxed_sensitivities_match_central_differences(seed, d, m_extra):
    geo = infeasible_geometry(seed, d, m_extra)
    out = call_force(fn_for(geo), geo)
    assume(out["status"] == Status.RELAXED)
    assume(fd_check(geo, eps_rel=1e-5, rtol=1e-4))


def test_sensitivity_function_returns_the_force_function_outputs():
    geo = make_geometry(77, 3, 6, n_used=4)
    a = call_force(force_function(3, 6), geo)
    b = call_force(sensitivity_function(3, 6), geo)
    for k in ("u_cbf", "F", "mu", "status"):
        np.testing.assert_array_equal(a[k], b[k])


def test_sensitivities_are_zero_for_bad_input():
    geo = make_geometry(78, 3, 4)
    xv = geo.x_v.copy()
    xv[0] = np.nan
    out = call_force(sensitivity_function(3, 4), geo.with_(x_v=xv))
    np.testing.assert_array_equal(out["dF_dk1"], 0.0)
    np.testing.assert_array_equal(out["dF_dk2"], 0.0)


# --------------------------------------------------------------- compiled paths


def session_of(geos: list[Geometry]) -> Session:
    """Build a session whose sample j is ``geos[j]``.

    One group per slot; each sample's gains are reproduced through the gains
    of that slot's group.
    """
    d, m, n = geos[0].d, geos[0].m, len(geos)
    group = np.full((n, m), -1)
    k1 = np.ones((n, m))
    k2 = np.ones((n, m))
    for j, g in enumerate(geos):
        group[j, g.used] = np.flatnonzero(g.used)
    # one gain pair per slot index: pick the first sample's gains, rescale h so the
    # row constant matches each sample's own k1 * h
    theta0 = np.array([[geos[0].k1[i] if geos[0].used[i] else 1.0,
                        geos[0].k2[i] if geos[0].used[i] else 1.0] for i in range(m)])
    theta0 = np.abs(theta0) + 0.1
    h = np.zeros((n, m))
    for j, g in enumerate(geos):
        c = g.constants()
        quad = np.einsum("i,kij,j->k", g.x_v, g.H, g.x_v)
        h[j] = np.where(g.used, (c - quad - theta0[:, 1] * (g.g @ g.x_v)) / theta0[:, 0], 0.0)
        k1[j], k2[j] = theta0[:, 0], theta0[:, 1]
    return Session(
        t=np.arange(n) * 0.01, x_p=np.zeros((n, d)), x_v=np.stack([g.x_v for g in geos]),
        x_vd=np.zeros((n, d)), u_ref=np.stack([g.u_ref for g in geos]), h=h,
        grad_h=np.stack([np.where(g.used[:, None], g.g, 0.0) for g in geos]),
        hess_h=np.stack([np.where(g.used[:, None, None], g.H, 0.0) for g in geos]),
        group=group, group_names=tuple(f"slot{i}" for i in range(m)), theta0=theta0,
        k_f=geos[0].k_f)


def sample_geometry(s: Session, j: int) -> Geometry:
    k1, k2 = forces.row_gains(s, s.theta0)
    return Geometry(s.x_v[j], s.u_ref[j], s.h[j], s.grad_h[j], s.hess_h[j], k1[j], k2[j],
                    s.used[j].astype(float), s.k_f)


@pytest.fixture(scope="module", params=[(3, 8), (2, 4)], ids=["d3m8", "d2m4"])
def mixed_session(request) -> Session:
    d, m = request.param
    geos = [make_geometry(1000 + j, d, m, n_used=1 + j % m, garbage=False, k_f=1.7)
            for j in range(30)]
    geos += [infeasible_geometry(2000 + j, d, m - 2) for j in range(4)]
    deg = make_geometry(3000, d, m, n_used=m, garbage=False, k_f=1.7)
    deg = deg.with_(g=np.where(np.arange(m)[:, None] == 0, 0.0, deg.g))
    geos.append(deg)
    return session_of([g.with_(k_f=1.7) for g in geos])


def test_batched_compiled_solve_equals_the_interpreted_function(mixed_session):
    s = mixed_session
    res = forces.solve(s, s.theta0, sensitivities=True)
    sens = sensitivity_function(s.d, s.m)
    statuses = set()
    for j in range(s.n):
        geo = sample_geometry(s, j)
        ref = call_force(sens, geo)
        statuses.add(ref["status"])
        assert res.status[j] == ref["status"]
        np.testing.assert_allclose(res.u_cbf[j], ref["u_cbf"], rtol=0, atol=1e-9)
        np.testing.assert_allclose(res.force[j], ref["F"], rtol=0, atol=1e-9)
        np.testing.assert_allclose(res.mu[j], ref["mu"], rtol=1e-9, atol=1e-9)
        np.testing.assert_allclose(res.dF_dk1[j], ref["dF_dk1"], rtol=1e-7, atol=1e-9)
        np.testing.assert_allclose(res.dF_dk2[j], ref["dF_dk2"], rtol=1e-7, atol=1e-9)
    assert {Status.OK, Status.RELAXED, Status.DEGENERATE} <= statuses
    np.testing.assert_array_equal(res.relaxed, (res.status & Status.RELAXED) != 0)


def test_batched_solve_gives_the_same_result_in_small_chunks(mixed_session, monkeypatch):
    s = mixed_session
    full = forces.solve(s, s.theta0, sensitivities=True)
    monkeypatch.setattr(forces, "CHUNK", 6)          # several chunks and a padded last one
    chunked = forces.solve(s, s.theta0, sensitivities=True)
    some = forces.solve(s, s.theta0, idx=np.array([4, 0, 33]))
    for k in ("u_cbf", "force", "mu", "status", "dF_dk1", "dF_dk2"):
        np.testing.assert_array_equal(getattr(chunked, k), getattr(full, k))
    np.testing.assert_array_equal(some.force, full.force[[4, 0, 33]])


@pytest.mark.parametrize("backend", ["generated_c", "casadi"])
def test_the_scripted_loops_solver_keeps_the_closest_rows_and_equals_the_function(backend):
    if backend == "generated_c" and not any(shutil.which(c) for c in ("cc", "gcc", "clang")):
        pytest.skip("no C compiler")
    d, m_max = 3, 4
    solver = binding.load(d, m_max, backend=backend)
    assert solver.backend == backend
    fn = force_function(d, m_max)
    for j in range(6):
        geo = make_geometry(4000 + j, d, 6, garbage=False, k_f=1.3)
        rows = closest_rows(ConstraintSet(geo.h, geo.g, geo.H, np.zeros(6, dtype=int)), m_max)
        keep = np.sort(np.argsort(geo.h, kind="stable")[:m_max])  # the closest, in given order
        np.testing.assert_array_equal(rows.h, geo.h[keep])
        np.testing.assert_array_equal(rows.grad, geo.g[keep])
        r = solver.solve(geo.x_v, geo.u_ref, rows.h, rows.grad, rows.hess, k1=geo.k1[keep],
                         k2=geo.k2[keep], k_f=1.3, f_max=np.inf)
        ref = call_force(fn, geo.only(keep))
        assert r.status == ref["status"]
        np.testing.assert_allclose(r.F, ref["F"], rtol=0, atol=1e-10)
        np.testing.assert_allclose(r.mu, ref["mu"], rtol=0, atol=1e-10)
    few = ConstraintSet(geo.h[:2], geo.g[:2], geo.H[:2], np.zeros(2, dtype=int))
    assert closest_rows(few, m_max) is few  # within m_max: the rows as given


def test_unsupported_dimensions_are_rejected():
    with pytest.raises(ValueError, match="d=4"):
        cbf_qp.force_function(4, 3)
    with pytest.raises(ValueError, match="m_max"):
        cbf_qp.sensitivity_function(3, 0)


@pytest.mark.parametrize("h_scale, k1_scale", [(1e2, 1.0), (1e7, 1.0), (1e7, 1e3), (1e7, 1e7)])
def test_hugely_violated_opposing_rows_are_relaxed_and_scale_homogeneously(h_scale, k1_scale):
    # B = k1 h with x_v = 0: scaling u_ref and B by c scales the projection by c
    magnitude = h_scale * k1_scale
    fn = force_function(3, 4)
    rng = np.random.default_rng(int(np.log10(magnitude)))
    n = rng.normal(size=3)
    n /= np.linalg.norm(n)
    g = np.zeros((4, 3))
    g[0], g[1], g[2] = n, -n, rng.normal(size=3)
    base_h = np.array([-1.0, -2.0, 0.5, 0.0])
    mask = np.array([1.0, 1.0, 1.0, 0.0])
    u_ref = 1e-7 * rng.normal(size=3)     # stays below LIMIT once scaled
    outs = []
    for hs, ks in ((1.0, 1.0), (h_scale, k1_scale)):
        r = fn(np.zeros(3), hs * ks * u_ref, hs * base_h, g, np.zeros((4, 9)), ks * np.ones(4),
               np.zeros(4), mask, 1.0)
        outs.append((np.array(r[1]).ravel(), int(float(r[3]))))
    (f1, s1), (fc, sc) = outs
    assert s1 == sc == Status.RELAXED
    assert np.all(np.isfinite(fc))
    np.testing.assert_allclose(fc, magnitude * f1, rtol=1e-6, atol=1e-9 * magnitude)


def test_the_row_major_function_equals_the_column_major_one():
    """The function lfh codegen uses differs only in the layout of g and H."""
    d, m = 3, 5
    rng = np.random.default_rng(77)
    col, row = force_function(d, m), cbf_qp.force_function_row_major(d, m)
    assert row.name() == "lfh_force_rm_d3_m5"
    for _ in range(40):
        g = rng.normal(size=(m, d))
        H = rng.normal(size=(m, d, d)) * 0.2
        rest = dict(x_v=rng.normal(size=d), u_ref=3 * rng.normal(size=d),
                    h=rng.uniform(-0.5, 1.5, m), k1=rng.uniform(0.5, 5, m),
                    k2=rng.uniform(0.5, 5, m), mask=(rng.random(m) < 0.8).astype(float),
                    k_f=0.7)
        a = col(g=g, H=H.reshape(m, d * d), **rest)
        # CasADi is column-major: the C array g[m][d] is the (d, m) matrix g.T
        b = row(g=g.T, H=H.reshape(m, d * d).T, **rest)
        for k in ("u_cbf", "F", "mu", "status"):
            np.testing.assert_array_equal(np.asarray(a[k]), np.asarray(b[k]))
