"""The stylus mapping: dead band, axis map, scale, speed limit, and the force's way back."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from lfh_casadi.errors import ValidationError
from lfh_casadi.loop.stylus import (
    StylusMapping,
    axis_matrix,
    force_to_device,
    stylus_to_velocity,
)

coord = st.floats(-300.0, 300.0, allow_nan=False)
point = st.tuples(coord, coord, coord)
mappings = st.builds(
    StylusMapping, neutral_mm=point, scale_m_s_per_mm=st.floats(1e-4, 1.0),
    dead_band_mm=st.floats(0.0, 50.0), max_speed_m_s=st.floats(0.05, 10.0),
    axis_map=st.sampled_from([("-z", "-x", "y"), ("x", "y", "z"), ("y", "-z", "-x")]),
    dim=st.sampled_from([2, 3]))


def test_inside_the_dead_band_the_command_is_zero() -> None:
    m = StylusMapping(dead_band_mm=5.0)
    assert np.array_equal(stylus_to_velocity([3.0, 2.0, -2.0], m), np.zeros(3))
    assert np.array_equal(stylus_to_velocity([0.0, 0.0, 0.0], m), np.zeros(3))


def test_the_command_is_continuous_at_the_dead_band_edge_and_scales_past_it() -> None:
    m = StylusMapping(scale_m_s_per_mm=0.02, dead_band_mm=5.0, max_speed_m_s=10.0)
    just_out = stylus_to_velocity([0.0, 0.0, -5.0001], m)
    assert np.linalg.norm(just_out) < 1e-5
    v = stylus_to_velocity([0.0, 0.0, -25.0], m)        # 20 mm past the band, pushed away
    np.testing.assert_allclose(v, [0.4, 0.0, 0.0], atol=1e-12)


def test_the_default_axis_map_flies_forward_left_and_up() -> None:
    m = StylusMapping(dead_band_mm=0.0, scale_m_s_per_mm=0.01, max_speed_m_s=10.0)
    np.testing.assert_allclose(stylus_to_velocity([0, 0, -10], m), [0.1, 0, 0])   # away: fwd
    np.testing.assert_allclose(stylus_to_velocity([-10, 0, 0], m), [0, 0.1, 0])   # left
    np.testing.assert_allclose(stylus_to_velocity([0, 10, 0], m), [0, 0, 0.1])    # up


def test_the_neutral_point_speed_limit_and_planar_mode_apply() -> None:
    m = StylusMapping(neutral_mm=(0, 0, 50), dead_band_mm=0.0, scale_m_s_per_mm=1.0,
                      max_speed_m_s=2.0, dim=2)
    assert np.array_equal(stylus_to_velocity([0, 0, 50], m), np.zeros(3))
    v = stylus_to_velocity([0, 30, 20], m)     # 30 mm up (dropped: 2-D) and 30 mm away
    assert v[2] == 0.0
    np.testing.assert_allclose(v, [2.0, 0.0, 0.0])


def test_a_custom_axis_map_is_a_signed_permutation_and_bad_ones_are_rejected() -> None:
    np.testing.assert_array_equal(axis_matrix("x,y,z"), np.eye(3))
    np.testing.assert_array_equal(axis_matrix(["-y", "z", "x"]),
                                  [[0, -1, 0], [0, 0, 1], [1, 0, 0]])
    for bad in ("x,x,z", "x,y", "x,y,w", "--x,y,z"):
        with pytest.raises(ValidationError, match="axis_map"):
            axis_matrix(bad)
    with pytest.raises(ValidationError, match="dead_band_mm"):
        StylusMapping(dead_band_mm=-1.0)


def test_a_non_finite_position_gives_zero_and_the_force_goes_back_through_the_transpose() -> None:
    m = StylusMapping()
    assert np.array_equal(stylus_to_velocity([np.nan, 0, 0], m), np.zeros(3))
    # world force forward (+x) pushes the stylus away from the operator (-z device)
    np.testing.assert_allclose(force_to_device([1.0, 0.0, 0.0], m), [0.0, 0.0, -1.0])
    np.testing.assert_allclose(force_to_device([0.0, 2.0], m, 0.5), [-1.0, 0.0, 0.0])
    assert np.array_equal(force_to_device([np.inf, 0.0, 0.0], m), np.zeros(3))


@settings(max_examples=200, deadline=None)
@given(mappings, point)
def test_any_position_within_the_dead_band_commands_zero(m: StylusMapping, p) -> None:
    d = np.asarray(p) - np.asarray(m.neutral_mm)
    r = np.linalg.norm(d)
    inside = np.asarray(m.neutral_mm) + (d / r * m.dead_band_mm * 0.999 if r > 0 else d)
    assert np.array_equal(stylus_to_velocity(inside, m), np.zeros(3))


@settings(max_examples=200, deadline=None)
@given(mappings, point, st.floats(0.0, 1.0), st.floats(0.0, 1.0))
def test_along_a_ray_the_speed_never_drops_and_never_passes_the_limit(m, p, a, b) -> None:
    d = np.asarray(p) - np.asarray(m.neutral_mm)
    if not np.linalg.norm(d) > 0:
        return
    lo, hi = sorted((a, b))
    base = np.asarray(m.neutral_mm)
    v_lo = stylus_to_velocity(base + lo * 3 * d, m)
    v_hi = stylus_to_velocity(base + hi * 3 * d, m)
    s_lo, s_hi = np.linalg.norm(v_lo), np.linalg.norm(v_hi)
    assert s_lo <= s_hi + 1e-12                          # monotone in the displacement
    assert s_hi <= m.max_speed_m_s * (1 + 1e-12)          # the speed limit
    if m.dim == 2:
        assert v_lo[2] == 0.0 and v_hi[2] == 0.0
    if s_lo > 1e-9 and s_hi > 1e-9:                       # one ray, one direction
        np.testing.assert_allclose(v_lo / s_lo, v_hi / s_hi, atol=1e-9)


@settings(max_examples=200, deadline=None)
@given(mappings, point)
def test_below_the_limit_the_speed_is_the_scale_times_the_distance_past_the_band(m, p) -> None:
    d = np.asarray(p) - np.asarray(m.neutral_mm)
    v = stylus_to_velocity(p, m)
    world = m.matrix @ d
    if m.dim == 2:
        world[2] = 0.0
    r = np.linalg.norm(d)
    past = max(0.0, r - m.dead_band_mm)
    want = m.scale_m_s_per_mm * past * (np.linalg.norm(world) / r if r > 0 else 0.0)
    assert np.linalg.norm(v) == pytest.approx(min(want, m.max_speed_m_s), rel=1e-9, abs=1e-12)
