"""The mocap constant-velocity Kalman filter against closed forms and a textbook KF."""

from __future__ import annotations

import numpy as np
import pytest

from lfh_casadi.errors import ValidationError
from lfh_casadi.estimation.mocap import MocapFilter, MocapFilterSettings, Update

NS = 1_000_000_000


def circle(t: float, speed: float = 1.0, radius: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """Position and velocity on a horizontal circle with a slow vertical wave."""
    w = speed / radius
    p = np.array([radius * np.cos(w * t), radius * np.sin(w * t), 1.0 + 0.2 * np.sin(0.7 * t)])
    v = np.array([-speed * np.sin(w * t), speed * np.cos(w * t), 0.14 * np.cos(0.7 * t)])
    return p, v


def test_the_velocity_on_a_noisy_circle_is_within_five_percent_of_the_speed() -> None:
    rng = np.random.default_rng(1)
    f = MocapFilter(MocapFilterSettings(pos_noise_m=0.0002))
    errs = []
    for k in range(1200):                                   # 10 s at 120 Hz
        t = k / 120
        p, v = circle(t)
        f.update(p + rng.normal(0, 0.0002, 3), int(t * NS))
        e = f.estimate(int(t * NS))
        if t > 1.0:
            errs.append(np.linalg.norm(e.vel_m_s - v))
    rms = float(np.sqrt(np.mean(np.square(errs))))
    assert rms <= 0.05                                      # 5 % of 1 m/s
    # an independent baseline: two-frame differences are much noisier
    assert rms < 0.5 * np.sqrt(2) * 0.0002 * 120 * np.sqrt(3)


def test_it_equals_a_textbook_six_state_kalman_filter() -> None:
    s = MocapFilterSettings(pos_noise_m=0.001, accel_psd_m2_s3=2.0, gate_sigma=1e6)
    f = MocapFilter(s)
    rng = np.random.default_rng(2)
    stamps = np.cumsum(rng.uniform(0.004, 0.012, 60))       # irregular sample times
    zs = rng.normal(0, 0.05, (60, 3)) + np.outer(stamps, [1.0, -0.5, 0.2])
    x = np.zeros(6)
    P = np.diag([s.pos_noise_m ** 2] * 3 + [1e4] * 3)
    x[:3] = zs[0]
    H = np.hstack([np.eye(3), np.zeros((3, 3))])
    f.update(zs[0], int(stamps[0] * NS))
    for k in range(1, 60):
        t0, t1 = int(stamps[k - 1] * NS), int(stamps[k] * NS)
        dt = (t1 - t0) * 1e-9
        F = np.eye(6)
        F[:3, 3:] = dt * np.eye(3)
        q = s.accel_psd_m2_s3
        Q = np.kron([[dt ** 3 / 3, dt ** 2 / 2], [dt ** 2 / 2, dt]], np.eye(3)) * q
        x, P = F @ x, F @ P @ F.T + Q
        K = P @ H.T @ np.linalg.inv(H @ P @ H.T + s.pos_noise_m ** 2 * np.eye(3))
        x = x + K @ (zs[k] - H @ x)
        P = (np.eye(6) - K @ H) @ P
        assert f.update(zs[k], t1) is Update.ACCEPTED
        e = f.estimate(t1)
        if k < s.warmup_poses - 1:
            assert e is None                                # still warming up
            continue
        np.testing.assert_allclose(e.pos_m, x[:3], atol=1e-9)
        np.testing.assert_allclose(e.vel_m_s, x[3:], atol=1e-7)
        assert f.vel_std_m_s == pytest.approx(np.sqrt(P[3, 3]), rel=1e-6)


def test_the_estimate_is_carried_to_the_publish_time_and_clamped() -> None:
    f = MocapFilter(MocapFilterSettings(max_predict_s=0.05))
    v = np.array([1.5, -0.5, 0.25])
    for k in range(20):
        f.update(v * k / 120, int(k / 120 * NS))
    t_last = int(19 / 120 * NS)
    e = f.estimate(t_last + 8_000_000)                      # 8 ms after the capture
    np.testing.assert_allclose(e.vel_m_s, v, atol=1e-6)
    np.testing.assert_allclose(e.pos_m, v * (19 / 120 + 0.008), atol=1e-7)
    assert e.predicted_s == pytest.approx(0.008) and e.stamp_ns == t_last + 8_000_000
    assert f.estimate(t_last + NS).predicted_s == 0.05      # not extrapolated far
    assert f.estimate(t_last - 5_000_000).predicted_s == 0.0  # nor backwards


def test_an_outlier_is_rejected_and_a_run_of_them_loses_the_track() -> None:
    s = MocapFilterSettings(max_rejects=3)
    f = MocapFilter(s)
    for k in range(30):
        f.update(np.array([k / 120, 0.0, 1.0]), int(k / 120 * NS))
    before = f.estimate(int(29 / 120 * NS))
    t = int(30 / 120 * NS)
    assert f.update(np.array([30 / 120, 0.08, 1.0]), t) is Update.OUTLIER   # 8 cm off
    assert f.update(np.array([31 / 120, 0.0, 1.0]), int(31 / 120 * NS)) is Update.ACCEPTED
    np.testing.assert_allclose(f.estimate(int(31 / 120 * NS)).vel_m_s, before.vel_m_s,
                               atol=1e-3)
    for k in (32, 33):
        assert f.update(np.array([0.0, 0.5, 1.0]), int(k / 120 * NS)) is Update.OUTLIER
    assert f.update(np.array([0.0, 0.5, 1.0]), int(34 / 120 * NS)) is Update.LOST
    assert f.estimate(int(34 / 120 * NS)) is None and not f.tracking


def test_a_gap_drops_the_track_and_a_new_one_is_published_only_after_warm_up() -> None:
    s = MocapFilterSettings(max_gap_s=0.05, warmup_poses=5)
    f = MocapFilter(s)
    v = np.array([0.8, 0.0, 0.0])
    for k in range(60):
        f.update(v * k / 120, int(k / 120 * NS))
    assert not f.check_gap(int(60 / 120 * NS))
    assert f.check_gap(int(59 / 120 * NS) + 60_000_000)     # 60 ms without a pose
    assert f.estimate(int(1.0 * NS)) is None
    # the drone reappears elsewhere, flying the other way: no state until warmed up,
    # then the new velocity, with nothing of the old track in it
    v2 = np.array([0.0, -0.6, 0.0])
    p0 = np.array([2.0, 1.0, 1.0])
    for k in range(5):
        t = 1.0 + k / 120
        assert f.estimate(int(t * NS)) is None
        assert f.update(p0 + v2 * (t - 1.0), int(t * NS)) in (Update.STARTED, Update.ACCEPTED)
    e = f.estimate(int((1.0 + 4 / 120) * NS))
    np.testing.assert_allclose(e.vel_m_s, v2, atol=1e-6)
    np.testing.assert_allclose(e.pos_m, p0 + v2 * 4 / 120, atol=1e-9)


def test_stale_and_repeated_stamps_are_dropped() -> None:
    f = MocapFilter()
    f.update(np.zeros(3), 10 * NS)
    f.update(np.zeros(3), 11 * NS)
    assert f.update(np.ones(3), 11 * NS) is Update.OUT_OF_ORDER
    assert f.update(np.ones(3), 10 * NS) is Update.OUT_OF_ORDER
    assert f.last_stamp_ns == 11 * NS


@pytest.mark.parametrize("field, value", [("pos_noise_m", 0.0), ("accel_psd_m2_s3", -1.0),
                                          ("max_rejects", 0), ("warmup_poses", 1.5),
                                          ("max_gap_s", float("nan"))])
def test_bad_settings_name_the_field(field: str, value: float) -> None:
    with pytest.raises(ValidationError, match=field):
        MocapFilterSettings(**{field: value})


def test_a_non_finite_position_is_refused() -> None:
    with pytest.raises(ValidationError, match="pos_m"):
        MocapFilter().update(np.array([0.0, np.nan, 0.0]), 0)
