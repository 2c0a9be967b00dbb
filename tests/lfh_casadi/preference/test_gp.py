"""The preference GP against a dense numpy implementation of the conditioning formulas."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from lfh_casadi.preference import gp
from lfh_casadi.session.model import Annotations


def dense_posterior(t_e, rho, r, noise, t):
    """Mean = 1 + K_*e (K_ee + s2 I)^-1 (rho - 1), var = 1 - diag(K_*e (K_ee + s2 I)^-1 K_e*)."""
    k = lambda a, b: np.exp(-((a[:, None] - b[None, :]) ** 2) / (2 * r * r))  # noqa: E731
    kee = k(t_e, t_e) + max(noise, 1e-10) * np.eye(len(t_e))
    kse = k(t, t_e)
    mean = 1.0 + kse @ np.linalg.solve(kee, rho - 1.0)
    var = 1.0 - np.einsum("ij,ji->i", kse, np.linalg.solve(kee, kse.T))
    return mean, var


@settings(max_examples=40)
@given(seed=st.integers(0, 2**31 - 1), m=st.integers(1, 12),
       r=st.floats(0.05, 3.0), noise=st.sampled_from([1e-4, 1e-2, 0.3]))
def test_posterior_matches_the_dense_formulas(seed, m, r, noise):
    rng = np.random.default_rng(seed)
    t_e = np.sort(rng.uniform(0, 10, m))
    rho = rng.uniform(0, 3, m)
    t = np.linspace(-2, 12, 97)
    mean, var = gp.posterior(Annotations(t_e, rho, r, noise), t)
    ref_mean, ref_var = dense_posterior(t_e, rho, r, noise, t)
    np.testing.assert_allclose(mean, ref_mean, rtol=0, atol=1e-7)
    np.testing.assert_allclose(var, np.clip(ref_var, 0, None), rtol=0, atol=1e-7)


def test_rbf_kernel_values():
    a, b = np.array([0.0, 1.0]), np.array([0.0, 2.0, -1.0])
    K = gp.rbf(a, b, 0.5)
    expected = np.exp(-np.subtract.outer(a, b) ** 2 / (2 * 0.25))
    np.testing.assert_allclose(K, expected, rtol=1e-15)
    assert K[0, 0] == 1.0


def test_mean_interpolates_the_edits_with_tiny_noise():
    t_e = np.array([0.5, 1.7, 3.0, 4.2])
    rho = np.array([1.8, 0.2, 1.0, 0.0])
    mean, var = gp.posterior(Annotations(t_e, rho, 0.4, 1e-9), t_e)
    np.testing.assert_allclose(mean, rho, rtol=0, atol=1e-6)
    assert np.all(var < 1e-6)


def test_mean_returns_to_one_and_variance_to_one_far_from_the_edits():
    ann = Annotations(np.array([1.0, 2.0]), np.array([2.5, 0.1]), 0.3, 1e-4)
    far = np.array([-50.0, 10.0, 200.0])
    mean, var = gp.posterior(ann, far)
    np.testing.assert_allclose(mean, 1.0, atol=1e-12)
    np.testing.assert_allclose(var, 1.0, atol=1e-12)


def test_variance_is_low_near_edits_and_grows_with_distance():
    ann = Annotations(np.array([5.0]), np.array([2.0]), 0.5, 1e-4)
    t = np.array([5.0, 5.1, 5.5, 6.0, 7.0, 9.0])
    mean, var = gp.posterior(ann, t)
    assert var[0] < 1e-3
    assert np.all(np.diff(var) > 0)
    assert np.all(np.diff(mean) < 0) and np.all(mean > 1.0)
    # one edit: closed form mean 1 + k(t)/(1 + s2) (rho - 1)
    k = np.exp(-((t - 5.0) ** 2) / (2 * 0.25))
    np.testing.assert_allclose(mean, 1 + k / (1 + 1e-4) * 1.0, rtol=1e-12)
    np.testing.assert_allclose(var, 1 - k**2 / (1 + 1e-4), rtol=0, atol=1e-12)


@pytest.mark.parametrize("ann", [None, Annotations(np.zeros(0), np.zeros(0))])
def test_no_edits_gives_the_prior(ann):
    t = np.linspace(0, 3, 7)
    mean, var = gp.posterior(ann, t)
    np.testing.assert_array_equal(mean, np.ones(7))
    np.testing.assert_array_equal(var, np.ones(7))


def test_repeated_edit_times_with_zero_noise_stay_finite():
    ann = Annotations(np.array([1.0, 1.0, 2.0]), np.array([2.0, 2.0, 0.5]), 0.5, 0.0)
    mean, var = gp.posterior(ann, np.array([1.0, 1.5, 2.0]))
    assert np.all(np.isfinite(mean)) and np.all(var >= 0)
    np.testing.assert_allclose(mean[[0, 2]], [2.0, 0.5], atol=1e-4)


def test_edits_are_sorted_by_time_with_their_scales():
    ann = Annotations(np.array([3.0, 1.0, 2.0]), np.array([0.3, 0.1, 0.2]))
    np.testing.assert_array_equal(ann.t, [1.0, 2.0, 3.0])
    np.testing.assert_array_equal(ann.rho, [0.1, 0.2, 0.3])
