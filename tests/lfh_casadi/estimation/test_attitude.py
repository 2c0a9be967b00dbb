"""Body angular velocity from orientations, against closed-form rotations."""

from __future__ import annotations

import math

import numpy as np
import pytest

from lfh_casadi.errors import ValidationError
from lfh_casadi.estimation.attitude import (
    AngularRateEstimator,
    AngularRateSettings,
    rotation_vector,
)

NS = 1_000_000_000


def quat_exp(phi: np.ndarray) -> np.ndarray:
    """(x, y, z, w) of the rotation vector ``phi`` (closed form)."""
    a = float(np.linalg.norm(phi))
    if a == 0.0:
        return np.array([0.0, 0.0, 0.0, 1.0])
    return np.concatenate([math.sin(a / 2) * phi / a, [math.cos(a / 2)]])


def quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product via rotation matrices' composition (independent of the module's)."""
    from scipy.spatial.transform import Rotation

    return (Rotation.from_quat(a) * Rotation.from_quat(b)).as_quat()


def test_a_constant_body_rate_is_recovered_exactly_on_a_jittered_stream() -> None:
    rng = np.random.default_rng(3)
    w_body = np.array([0.4, -1.1, 2.3])                   # rad/s, constant in the body
    q0 = quat_exp(np.array([0.3, 0.2, -1.0]))
    est = AngularRateEstimator()
    t = 0.0
    for k in range(240):
        t += (1 / 120) * (1 + 0.2 * rng.uniform(-1, 1))   # jittered stamps
        q = quat_mul(q0, quat_exp(w_body * t))            # q(t) = q0 exp(w t): body rate w
        if k % 7 == 3:
            q = -q                                        # the same orientation, other sign
        w = est.update(q, int(round(t * NS)))
    # the stamps are rounded to ns: the rate is exact to that
    np.testing.assert_allclose(w, w_body, atol=1e-6)


def test_noisy_orientations_are_smoothed_below_plain_differencing() -> None:
    rng = np.random.default_rng(4)
    w_body = np.array([0.0, 0.0, 1.5])
    sigma = math.radians(0.1)
    est = AngularRateEstimator(AngularRateSettings(tau_s=0.02))
    errs, raw = [], []
    prev = None
    for k in range(1, 1200):
        t = k / 120
        q = quat_mul(quat_exp(w_body * t), quat_exp(rng.normal(0, sigma, 3)))
        w = est.update(q, int(t * NS))
        if prev is not None and k > 60:
            errs.append(np.linalg.norm(w - w_body))
            raw.append(np.linalg.norm(rotation_vector(prev, q) * 120 - w_body))
        prev = q
    rms, rms_raw = (float(np.sqrt(np.mean(np.square(e)))) for e in (errs, raw))
    assert rms < 0.5 * rms_raw, (rms, rms_raw)
    assert rms < 0.15                                     # rad/s at 0.1 deg of noise


def test_the_rate_follows_a_changing_rotation_with_the_lag_of_its_time_constant() -> None:
    # rotation about a fixed axis by angle a(t) = A sin(f t): body rate a'(t) n
    n = np.array([1.0, 2.0, -2.0]) / 3.0
    amp, f, tau = 0.8, 2.0, 0.02
    est = AngularRateEstimator(AngularRateSettings(tau_s=tau))
    worst = 0.0
    for k in range(1, 480):
        t = k / 240
        w = est.update(quat_exp(amp * math.sin(f * t) * n), int(t * NS))
        if t > 0.2:
            truth = amp * f * math.cos(f * (t - tau - 0.5 / 240)) * n   # lagged by tau + dt/2
            worst = max(worst, float(np.linalg.norm(w - truth)))
    assert worst < 0.02 * amp * f                          # 2 % of the peak rate


def test_gaps_restart_and_glitches_are_rejected() -> None:
    est = AngularRateEstimator(AngularRateSettings(max_gap_s=0.05, max_rate_rad_s=20.0))
    w_body = np.array([0.0, 1.0, 0.0])
    for k in range(10):
        est.update(quat_exp(w_body * k / 100), k * NS // 100)
    np.testing.assert_allclose(est.rate_rad_s, w_body, atol=1e-9)
    # a marker swap: the orientation flips by 180 deg for one frame -> rejected
    est.update(quat_mul(quat_exp(w_body * 0.10), quat_exp(np.array([math.pi, 0, 0]))),
               10 * NS // 100)
    assert est.rejected == 1
    np.testing.assert_allclose(est.update(quat_exp(w_body * 0.11), 11 * NS // 100), w_body,
                               atol=1e-9)
    # a gap longer than max_gap_s: the estimate restarts from zero (unknown)
    np.testing.assert_array_equal(est.update(quat_exp(w_body * 0.5), NS // 2), np.zeros(3))
    with pytest.raises(ValidationError):
        AngularRateSettings(tau_s=0.0)
