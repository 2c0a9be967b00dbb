"""Sessions with the loop's force limit: the offline forces and the fit see the clipped force.

The loop clips ``|F| <= f_max`` in the generated C solver; a session that
records ``f_max`` must give, offline, the force the operator felt. Checked
here against the C solver itself (its own clip), finite differences for the
clipped sensitivities, and an exact evaluation of the fitted gains.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from lfh_casadi.errors import ValidationError
from lfh_casadi.fit import pipeline
from lfh_casadi.fit.problem import build_problem
from lfh_casadi.preference import gp
from lfh_casadi.qp import binding, forces
from lfh_casadi.qp.status import Status
from lfh_casadi.scripted.synthetic import make_session
from lfh_casadi.session import model as session_mod


@pytest.fixture(scope="module")
def clipped():
    """A synthetic session whose loop clipped about a third of the active samples."""
    s, theta_star = make_session(300, seed=4)
    f0 = np.linalg.norm(forces.solve(s, s.theta0).force, axis=1)
    f_max = float(np.quantile(f0[f0 > 1e-3], 0.65))
    return dataclasses.replace(s, f_max=f_max), theta_star, f0


def test_offline_forces_equal_the_c_solvers_clipped_force(clipped):
    s, _, _ = clipped
    theta = s.theta0 * 0.8                   # a little stronger than the flight's own gains
    res = forces.solve(s, theta)
    sat = (res.status & Status.SATURATED) != 0
    assert 10 < sat.sum() < s.n
    solver = binding.load(s.d, s.m, backend="generated_c")
    k1, k2 = forces.row_gains(s, theta)
    for j in range(s.n):
        used = s.used[j]
        r = solver.solve(s.x_v[j], s.u_ref[j], s.h[j][used], s.grad_h[j][used],
                         s.hess_h[j][used], k1=k1[j][used], k2=k2[j][used], k_f=s.k_f,
                         f_max=s.f_max)
        np.testing.assert_allclose(res.force[j], r.F, atol=1e-9, err_msg=f"sample {j}")
        assert bool(r.status & Status.SATURATED) == sat[j], j
    assert np.all(np.linalg.norm(res.force, axis=1) <= s.f_max)
    unclipped = forces.solve(dataclasses.replace(s, f_max=None), theta)
    np.testing.assert_array_equal(res.u_cbf, unclipped.u_cbf)   # the QP is the same


def test_clipped_sensitivities_match_finite_differences(clipped):
    s, _, _ = clipped
    theta_star = s.theta0 * 0.8
    res = forces.solve(s, theta_star, sensitivities=True)
    sat = np.flatnonzero((res.status & Status.SATURATED) != 0)[:20]
    assert sat.size >= 10
    eps = 1e-6
    for g in range(s.n_groups):
        for p, dF in ((0, res.dF_dk1), (1, res.dF_dk2)):
            th = theta_star.copy()
            th[g, p] += eps
            up = forces.solve(s, th, idx=sat).force
            th[g, p] -= 2 * eps
            dn = forces.solve(s, th, idx=sat).force
            fd = (up - dn) / (2 * eps)
            an = np.sum(np.where((s.group[sat] == g)[:, None, :], dF[sat], 0.0), axis=2)
            np.testing.assert_allclose(an, fd, atol=1e-5, rtol=1e-4, err_msg=f"group {g} k{p + 1}")


def test_the_fit_learns_from_the_felt_force_and_counts_saturated_samples(clipped):
    s, _, f0 = clipped
    prob = build_problem(s, "grouped")
    # independently: informative samples whose unclipped nominal force exceeds f_max
    assert prob.n_saturated == int(np.sum(f0[prob.idx] > s.f_max)) > 0
    report = pipeline.fit_session(s, ["grouped"])
    v = report.variants["grouped"]
    # the reported MSE is that of the C solver's clipped forces against the GP wish
    solver = binding.load(s.d, s.m, backend="generated_c")
    rho, _ = gp.posterior(s.annotations, s.t)
    nominal = np.zeros((s.n, s.d))
    fitted = np.zeros((s.n, s.d))
    for theta, out in ((s.theta0, nominal), (v.theta, fitted)):
        k1, k2 = forces.row_gains(s, theta)
        for j in prob.idx:
            used = s.used[j]
            out[j] = solver.solve(s.x_v[j], s.u_ref[j], s.h[j][used], s.grad_h[j][used],
                                  s.hess_h[j][used], k1=k1[j][used], k2=k2[j][used],
                                  k_f=s.k_f, f_max=s.f_max).F
    wish = np.clip(rho, 0, None)[:, None] * nominal
    mse = np.mean(np.sum((fitted - wish)[prob.idx] ** 2, axis=1))
    mse0 = np.mean(np.sum((nominal - wish)[prob.idx] ** 2, axis=1))
    assert v.mse == pytest.approx(mse, rel=1e-6)
    assert mse < 0.5 * mse0                                   # the fit still helps
    doc = report.to_json()
    assert doc["n_saturated"] == prob.n_saturated and doc["f_max"] == s.f_max


def test_f_max_survives_both_file_formats_and_is_checked(clipped, tmp_path):
    s = clipped[0]
    for path, save, load in ((tmp_path / "a.lfhs", session_mod.save, session_mod.load),
                             (tmp_path / "a.npz", session_mod.save_npz, session_mod.load_npz)):
        save(s, path)
        assert load(path).f_max == s.f_max
    assert session_mod.load(session_mod.save(dataclasses.replace(s, f_max=None),
                                             tmp_path / "b.lfhs")).f_max is None
    for bad in (0.0, -1.0, float("nan"), float("inf")):
        with pytest.raises(ValidationError, match="f_max"):
            dataclasses.replace(s, f_max=bad)
