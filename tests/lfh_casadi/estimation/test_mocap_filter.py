"""The mocap Kalman filter against closed forms, textbook KFs and its former model."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from lfh_casadi.errors import ValidationError
from lfh_casadi.estimation.mocap import (
    ACCEL_PRIOR_M_S2,
    MODELS,
    MocapFilter,
    MocapFilterSettings,
    Update,
)

NS = 1_000_000_000


def circle(t: float, speed: float = 1.0, radius: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """Position and velocity on a horizontal circle with a slow vertical wave."""
    w = speed / radius
    p = np.array([radius * np.cos(w * t), radius * np.sin(w * t), 1.0 + 0.2 * np.sin(0.7 * t)])
    v = np.array([-speed * np.sin(w * t), speed * np.cos(w * t), 0.14 * np.cos(0.7 * t)])
    return p, v


CV = MocapFilterSettings(model="constant-velocity")      # the former default (q = 0.1)


def noisy_circle_rms(settings: MocapFilterSettings, rate_hz: float, speed: float,
                     seconds: float = 10.0, seed: int = 1) -> float:
    """RMS velocity error [m/s] on a noisy circle against its closed-form velocity."""
    rng = np.random.default_rng(seed)
    f = MocapFilter(settings)
    errs = []
    for k in range(int(seconds * rate_hz)):
        t = k / rate_hz
        p, v = circle(t, speed)
        f.update(p + rng.normal(0, settings.pos_noise_m, 3), int(t * NS))
        e = f.estimate(int(t * NS))
        if t > 1.0:
            errs.append(np.linalg.norm(e.vel_m_s - v))
    return float(np.sqrt(np.mean(np.square(errs))))


def test_the_velocity_on_a_noisy_circle_is_within_five_percent_of_the_speed() -> None:
    rms = noisy_circle_rms(MocapFilterSettings(pos_noise_m=0.0002), 120.0, 1.0)
    assert rms <= 0.05                                      # 5 % of 1 m/s
    # an independent baseline: two-frame differences are much noisier
    assert rms < 0.5 * np.sqrt(2) * 0.0002 * 120 * np.sqrt(3)


@pytest.mark.parametrize("rate_hz", [120.0, 240.0])
@pytest.mark.parametrize("speed", [0.3, 2.0])
def test_the_velocity_error_is_within_five_percent_at_slow_and_fast_speeds(
        rate_hz: float, speed: float) -> None:
    s = MocapFilterSettings(pos_noise_m=0.0002)
    rms = noisy_circle_rms(s, rate_hz, speed)
    assert rms <= 0.05 * speed, rms / speed
    # the constant-velocity model misses 5 % at 0.3 m/s (its noise, 27 mm/s at 120 Hz),
    # which is what the constant-acceleration default is for
    if speed == 0.3:
        assert noisy_circle_rms(dataclasses.replace(s, model="constant-velocity"),
                                rate_hz, speed) > 0.07 * speed


def test_the_slow_flights_error_is_the_measurement_noise_through_the_steady_filter() -> None:
    # at 0.3 m/s the circle's jerk (0.03 m/s^3) barely shows: the error is the pose noise
    # through the filter's steady-state gain K, whose covariance solves the Lyapunov
    # equation S = A S A^T + K r K^T with A = (I - K H) F (three axes: sqrt(3 S_vv))
    s = MocapFilterSettings(pos_noise_m=0.0002)
    dt, r, q = 1 / 120, s.pos_noise_m ** 2, s.jerk_psd_m2_s5
    F = np.array([[1, dt, dt * dt / 2], [0, 1, dt], [0, 0, 1]])
    Q = q * np.array([[dt ** 5 / 20, dt ** 4 / 8, dt ** 3 / 6], [dt ** 4 / 8, dt ** 3 / 3,
                      dt ** 2 / 2], [dt ** 3 / 6, dt ** 2 / 2, dt]])
    P = np.eye(3)
    for _ in range(3000):                                   # Riccati to steady state
        M = F @ P @ F.T + Q
        K = M[:, 0] / (M[0, 0] + r)
        P = M - np.outer(K, M[0])
    A = (np.eye(3) - np.outer(K, [1, 0, 0])) @ F
    S = np.zeros((3, 3))
    for _ in range(3000):
        S = A @ S @ A.T + r * np.outer(K, K)
    rms = noisy_circle_rms(s, 120.0, 0.3, seconds=20.0)
    assert rms == pytest.approx(np.sqrt(3 * S[1, 1]), rel=0.1)


def start_to_1_m_s(rate_hz: float, accel: float, rise_s: float) -> tuple[np.ndarray, ...]:
    """Sample times, positions and velocities of a start along x to 1 m/s (no noise).

    Hover, then the acceleration built up linearly in ``rise_s`` to ``accel``, held,
    and taken back in ``rise_s`` so that the speed ends at 1 m/s (integrated finely).
    """
    fine = np.arange(0.0, 3.0, 1e-5)
    hold = 1.0 / accel - rise_s                             # area of the trapezoid: 1 m/s
    acc = np.interp(fine, [0.0, 1.0, 1.0 + rise_s, 1.0 + rise_s + max(hold, 0.0),
                           1.0 + 2 * rise_s + max(hold, 0.0), 3.0],
                    [0.0, 0.0, accel, accel, 0.0, 0.0])
    v = np.cumsum(acc) * 1e-5
    p = np.cumsum(v) * 1e-5
    t = np.arange(int(3.0 * rate_hz)) / rate_hz
    return t, np.interp(t, fine, p), np.interp(t, fine, v)


def peak_velocity_error(settings: MocapFilterSettings, t: np.ndarray, p: np.ndarray,
                        v: np.ndarray) -> float:
    f = MocapFilter(settings)
    err = []
    for tk, pk, vk in zip(t, p, v, strict=True):
        f.update(np.array([pk, 0.0, 1.0]), int(round(tk * NS)))
        e = f.estimate(int(round(tk * NS)))
        if tk > 0.5:
            err.append(abs(e.vel_m_s[0] - vk))
    return max(err)


@pytest.mark.parametrize("rate_hz", [120.0, 240.0])
@pytest.mark.parametrize("accel", [1.0, 3.0, 10.0])
def test_a_manoeuvre_of_bounded_jerk_lags_no_more_than_the_constant_velocity_model(
        rate_hz: float, accel: float) -> None:
    # a drone builds up its acceleration as fast as it tilts (0.1 s here; jerk up to
    # 100 m/s^3): the new default lags at most as much as the constant-velocity one
    t, p, v = start_to_1_m_s(rate_hz, accel, 0.1)
    ca = peak_velocity_error(MocapFilterSettings(), t, p, v)
    cv = peak_velocity_error(CV, t, p, v)
    assert ca <= 1.12 * cv, (ca, cv)
    assert ca <= 0.012 * accel + 0.002                      # e.g. 22 mm/s at 3 m/s^2


def test_a_constant_acceleration_leaves_no_lag_where_the_velocity_model_lags_sqrt2_a_over_w(
        ) -> None:
    # long ramp at 1 m/s^2: after it settles, the constant-acceleration model tracks
    # exactly; the constant-velocity one lags by its closed form sqrt(2) a / omega
    rate = 240.0
    t = np.arange(int(3.0 * rate)) / rate
    p, v = 0.5 * t ** 2, t
    f_ca, f_cv = MocapFilter(MocapFilterSettings()), MocapFilter(CV)
    for tk, pk in zip(t, p, strict=True):
        for f in (f_ca, f_cv):
            f.update(np.array([pk, 0.0, 1.0]), int(round(tk * NS)))
    stamp = int(round(t[-1] * NS))
    assert abs(f_ca.estimate(stamp).vel_m_s[0] - v[-1]) < 1e-4
    # omega of the continuous-time filter: measurement noise density sigma^2 dt
    omega = (CV.accel_psd_m2_s3 / (CV.pos_noise_m ** 2 / rate)) ** 0.25
    lag = v[-1] - f_cv.estimate(stamp).vel_m_s[0]
    assert lag == pytest.approx(np.sqrt(2) * 1.0 / omega, rel=0.25)   # 7.3 against 9.0 mm/s


@pytest.mark.parametrize("rate_hz", [120.0, 240.0])
def test_a_step_of_the_velocity_is_tracked_within_0_1_s(rate_hz: float) -> None:
    # 0 -> 1 m/s within one frame (a jump no drone makes): within 10 % after 0.1 s
    t = np.arange(int(2.0 * rate_hz)) / rate_hz
    v = (t > 1.0).astype(float)
    p = np.maximum(t - 1.0, 0.0)
    f = MocapFilter()
    late = []
    for tk, pk, vk in zip(t, p, v, strict=True):
        f.update(np.array([pk, 0.0, 1.0]), int(round(tk * NS)))
        if tk >= 1.1:
            late.append(abs(f.estimate(int(round(tk * NS))).vel_m_s[0] - vk))
    assert max(late) < 0.1


def textbook_kalman(s: MocapFilterSettings, zs: np.ndarray, stamps: np.ndarray
                    ) -> list[tuple[np.ndarray, np.ndarray]]:
    """The 3n-state Kalman filter of the model (position, velocity[, acceleration] per axis)."""
    n = s.order
    I3 = np.eye(3)
    x = np.zeros(3 * n)
    x[:3] = zs[0]
    P = np.diag(np.repeat([s.pos_noise_m ** 2, 1e4, ACCEL_PRIOR_M_S2 ** 2][:n], 3))
    H = np.hstack([I3] + [np.zeros((3, 3))] * (n - 1))
    out = []
    for k in range(1, len(zs)):
        dt = stamps[k] - stamps[k - 1]
        if n == 2:
            F1 = np.array([[1, dt], [0, 1]])
            Q1 = s.accel_psd_m2_s3 * np.array([[dt ** 3 / 3, dt ** 2 / 2], [dt ** 2 / 2, dt]])
        else:
            F1 = np.array([[1, dt, dt * dt / 2], [0, 1, dt], [0, 0, 1]])
            Q1 = s.jerk_psd_m2_s5 * np.array([[dt ** 5 / 20, dt ** 4 / 8, dt ** 3 / 6],
                                              [dt ** 4 / 8, dt ** 3 / 3, dt ** 2 / 2],
                                              [dt ** 3 / 6, dt ** 2 / 2, dt]])
        F, Q = np.kron(F1, I3), np.kron(Q1, I3)
        x, P = F @ x, F @ P @ F.T + Q
        K = P @ H.T @ np.linalg.inv(H @ P @ H.T + s.pos_noise_m ** 2 * I3)
        x = x + K @ (zs[k] - H @ x)
        P = (np.eye(3 * n) - K @ H) @ P
        out.append((x.copy(), P.copy()))
    return out


@pytest.mark.parametrize("model", MODELS)
def test_it_equals_a_textbook_kalman_filter(model: str) -> None:
    s = MocapFilterSettings(pos_noise_m=0.001, model=model, accel_psd_m2_s3=2.0,
                            jerk_psd_m2_s5=50.0, gate_sigma=1e6, warmup_s=0.0)
    f = MocapFilter(s)
    rng = np.random.default_rng(2)
    stamps = np.cumsum(rng.uniform(0.004, 0.012, 60))       # irregular sample times
    stamps = np.round(stamps * NS) / NS
    zs = rng.normal(0, 0.05, (60, 3)) + np.outer(stamps, [1.0, -0.5, 0.2])
    f.update(zs[0], int(round(stamps[0] * NS)))
    for k, (x, P) in enumerate(textbook_kalman(s, zs, stamps), start=1):
        t1 = int(round(stamps[k] * NS))
        assert f.update(zs[k], t1) is Update.ACCEPTED
        e = f.estimate(t1)
        if k < s.warmup_poses - 1:
            assert e is None                                # still warming up
            continue
        np.testing.assert_allclose(e.pos_m, x[:3], atol=1e-9)
        np.testing.assert_allclose(e.vel_m_s, x[3:6], atol=1e-7)
        assert f.vel_std_m_s == pytest.approx(np.sqrt(P[3, 3]), rel=1e-6)


def test_a_new_track_is_published_after_warmup_poses_spanning_warmup_s() -> None:
    for rate, first in ((120.0, 7), (240.0, 13), (30.0, 5)):  # 0.05 s; at least 5 poses
        f = MocapFilter(MocapFilterSettings(warmup_poses=5, warmup_s=0.05))
        published = [f.update(np.zeros(3), int(round(k / rate * NS))) is not None
                     and f.estimate(int(round(k / rate * NS))) is not None for k in range(20)]
        assert published.index(True) == first - 1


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
    s = MocapFilterSettings(max_gap_s=0.05, warmup_poses=5, warmup_s=0.05)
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
    for k in range(7):                                      # 7 poses span 0.05 s
        t = 1.0 + k / 120
        assert f.estimate(int(t * NS)) is None
        assert f.update(p0 + v2 * (t - 1.0), int(t * NS)) in (Update.STARTED, Update.ACCEPTED)
    e = f.estimate(int((1.0 + 6 / 120) * NS))
    np.testing.assert_allclose(e.vel_m_s, v2, atol=1e-6)
    np.testing.assert_allclose(e.pos_m, p0 + v2 * 6 / 120, atol=1e-9)


def test_a_gap_in_the_stamps_restarts_the_track_however_late_the_pose_arrives() -> None:
    s = MocapFilterSettings(max_gap_s=0.05, warmup_s=0.05)
    f = MocapFilter(s)
    v = np.array([0.8, 0.0, 0.0])
    for k in range(60):
        assert f.update(v * k / 120, int(k / 120 * NS)) in (Update.STARTED, Update.ACCEPTED)
    # the next pose 49 ms of capture time later continues the track (no clock is read:
    # when it arrives does not matter) ...
    t = 59 / 120 + 0.049
    assert f.update(v * t, int(t * NS)) is Update.ACCEPTED
    np.testing.assert_allclose(f.estimate(int(t * NS)).vel_m_s, v, atol=1e-6)
    # ... one captured 51 ms after it starts a new track, published after its warm-up
    t2 = t + 0.051
    assert f.update(v * t2, int(t2 * NS)) is Update.RESTARTED
    assert f.tracking and f.estimate(int(t2 * NS)) is None and f.vel_std_m_s == 100.0


def test_stale_and_repeated_stamps_are_dropped() -> None:
    f = MocapFilter()
    f.update(np.zeros(3), 10 * NS)
    f.update(np.zeros(3), 11 * NS)
    assert f.update(np.ones(3), 11 * NS) is Update.OUT_OF_ORDER
    assert f.update(np.ones(3), 10 * NS) is Update.OUT_OF_ORDER
    assert f.last_stamp_ns == 11 * NS


@pytest.mark.parametrize("field, value", [("pos_noise_m", 0.0), ("accel_psd_m2_s3", -1.0),
                                          ("jerk_psd_m2_s5", 0.0), ("model", "singer"),
                                          ("warmup_s", -0.1),
                                          ("max_rejects", 0), ("warmup_poses", 1.5),
                                          ("max_gap_s", float("nan"))])
def test_bad_settings_name_the_field(field: str, value: float) -> None:
    with pytest.raises(ValidationError, match=field):
        MocapFilterSettings(**{field: value})


def test_a_non_finite_position_is_refused() -> None:
    with pytest.raises(ValidationError, match="pos_m"):
        MocapFilter().update(np.array([0.0, np.nan, 0.0]), 0)
