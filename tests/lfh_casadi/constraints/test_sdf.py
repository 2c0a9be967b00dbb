"""SDF grids, rigid placement and the scene, against the analytic primitives.

Error bounds checked here (``h`` = grid spacing, ``rho`` = distance to the
sphere centre, sphere of radius ``R = 1`` with ``h = 0.1``, points with
``rho`` in ``[R/2, 2R]``, i.e. away from the medial axis at the centre):

* value:    ``|e| <= d h^2 / (8 rho)``     (measured ``(d - 1) h^2 / (8 rho)``)
* gradient: ``|e| <= 1.0 h^2 / rho^2``     (measured 0.38 in 2-D, 0.58 in 3-D)
* Hessian:  ``||e||_2 <= 2.0 h^2 / rho^3`` (spectral norm; measured 0.69 / 1.48)

so near the surface (``rho ~ R``) ``|value error| <= 0.04 h`` at ``R/h = 10``.
"""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from lfh_casadi.constraints.primitives import Box, Cylinder, Sphere
from lfh_casadi.constraints.rigid import RigidPose, quaternion_to_matrix
from lfh_casadi.constraints.rows import ConstraintSet
from lfh_casadi.constraints.sdf import SdfGrid, SdfObstacle, SdfScene, SdfSceneSettings
from lfh_casadi.errors import ValidationError

H = 0.1
R = 1.0
PROPERTY = settings(max_examples=25, derandomize=True, deadline=None)


@pytest.fixture(scope="module")
def sphere_grid_3d() -> SdfGrid:
    return SdfGrid.from_primitive(Sphere((0.0, 0.0, 0.0), R), H, margin=1.6)


@pytest.fixture(scope="module")
def disc_grid_2d() -> SdfGrid:
    return SdfGrid.from_primitive(Sphere((0.0, 0.0), R), H, margin=1.6)


def shell_points(d: int, n: int, seed: int, lo: float, hi: float) -> np.ndarray:
    rng = np.random.default_rng(seed)
    dirs = rng.normal(size=(n, d))
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    return dirs * rng.uniform(lo, hi, n)[:, None]


def occupancy_of(shape_fn, d: int, half_width: float, h: float):
    """Voxelise a primitive: cell occupied where its centre is inside."""
    n = int(round(2 * half_width / h)) + 1
    origin = -half_width * np.ones(d)
    axes = [origin[k] + h * np.arange(n) for k in range(d)]
    pts = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, d)
    occ = (shape_fn(pts) < 0).reshape((n,) * d)
    return occ, origin


# --------------------------------------------------------------- accuracy
@pytest.mark.parametrize("d", [2, 3])
def test_sphere_value_gradient_hessian_errors_are_second_order_in_spacing(
        d: int, sphere_grid_3d: SdfGrid, disc_grid_2d: SdfGrid) -> None:
    grid = sphere_grid_3d if d == 3 else disc_grid_2d
    sphere = Sphere(tuple(np.zeros(d)), R)
    p = shell_points(d, 3000, seed=d, lo=0.5 * R, hi=2.0 * R)
    rho = np.linalg.norm(p, axis=1)
    value, grad, hess = grid.evaluate(p)
    v_ref, g_ref, h_ref = sphere.distance(p)
    assert np.all(np.abs(value - v_ref) <= d * H**2 / (8 * rho))
    assert np.all(np.linalg.norm(grad - g_ref, axis=1) <= 1.0 * H**2 / rho**2)
    assert np.all(np.linalg.norm(hess - h_ref, ord=2, axis=(1, 2)) <= 2.0 * H**2 / rho**3)
    near = np.abs(rho - R) < 0.2
    assert np.abs(value - v_ref)[near].max() <= 0.04 * H
    # symmetric Hessians, unit gradients
    np.testing.assert_allclose(hess, np.swapaxes(hess, 1, 2), atol=1e-12)
    assert np.all(np.abs(np.linalg.norm(grad, axis=1) - 1.0) <= H**2 / rho**2)


def test_halving_the_spacing_quarters_the_value_error() -> None:
    sphere = Sphere((0.0, 0.0, 0.0), R)
    p = shell_points(3, 500, seed=7, lo=0.9, hi=1.3)
    errs = []
    for h in (0.2, 0.1):
        grid = SdfGrid.from_primitive(sphere, h, margin=0.5)
        errs.append(np.abs(grid.evaluate(p)[0] - sphere.distance(p)[0]).max())
    assert 3.0 < errs[0] / errs[1] < 5.0


def test_box_value_error_stays_below_the_spacing_even_across_kinks() -> None:
    box = Box((0.0, 0.0, 0.0), (0.5, 0.3, 0.4))
    h = 0.05
    grid = SdfGrid.from_primitive(box, h, margin=0.6)
    rng = np.random.default_rng(3)
    p = rng.uniform(grid.origin, grid.upper, size=(5000, 3))
    value, grad, _ = grid.evaluate(p)
    v_ref, g_ref, _ = box.distance(p)
    assert np.abs(value - v_ref).max() <= 0.5 * h          # measured 0.33 h
    # outside, two cells away from every face plane, the gradient is accurate
    q = np.abs(p) - np.array(box.half)
    smooth = (np.abs(q) > 2 * h).all(axis=1) & (v_ref > 0)
    assert smooth.sum() > 100
    assert np.linalg.norm(grad - g_ref, axis=1)[smooth].max() <= 0.05


def test_cylinder_side_wall_matches_analytic() -> None:
    cyl = Cylinder((0.0, 0.0, 0.0), radius=0.5, half_height=1.0)
    grid = SdfGrid.from_primitive(cyl, 0.05, margin=0.6)
    rng = np.random.default_rng(4)
    ang = rng.uniform(0, 2 * np.pi, 500)
    rad = rng.uniform(0.7, 1.0, 500)
    p = np.stack([rad * np.cos(ang), rad * np.sin(ang), rng.uniform(-0.7, 0.7, 500)], axis=1)
    value, grad, hess = grid.evaluate(p)
    v_ref, g_ref, h_ref = cyl.distance(p)
    assert np.abs(value - v_ref).max() <= 0.05**2 / (4 * 0.7)
    assert np.linalg.norm(grad - g_ref, axis=1).max() <= 0.05**2 / 0.7**2
    assert np.abs(hess - h_ref).max() <= 0.05**2 / 0.7**3


def test_node_values_are_reproduced_exactly(sphere_grid_3d: SdfGrid) -> None:
    idx = np.array([[3, 5, 7], [20, 20, 20], [0, 0, 0], [40, 40, 40]])
    idx = np.minimum(idx, np.array(sphere_grid_3d.shape) - 1)
    p = sphere_grid_3d.origin + H * idx
    value = sphere_grid_3d.evaluate(p)[0]
    np.testing.assert_allclose(value, sphere_grid_3d.values[tuple(idx.T)], atol=1e-12)


def test_single_point_and_batch_queries_agree(sphere_grid_3d: SdfGrid) -> None:
    rng = np.random.default_rng(5)
    p = rng.uniform(sphere_grid_3d.origin - 0.3, sphere_grid_3d.upper + 0.3, size=(60, 3))
    batch = sphere_grid_3d.evaluate(p)
    for i in range(p.shape[0]):
        one = sphere_grid_3d.evaluate(p[i])
        for a, b in zip(batch, one, strict=True):
            np.testing.assert_allclose(a[i], b[0], atol=1e-12)


def test_points_off_the_grid_give_nan_and_are_farther_than_the_border_minimum(
        sphere_grid_3d: SdfGrid) -> None:
    p = np.array([[10.0, 0.0, 0.0], [np.nan, 0.0, 0.0], [0.0, 0.0, 2.0]])
    value, grad, hess = sphere_grid_3d.evaluate(p)
    assert np.isnan(value[:2]).all() and np.isnan(grad[:2]).all() and np.isnan(hess[:2]).all()
    assert np.isfinite(value[2])
    assert sphere_grid_3d.contains(p).tolist() == [False, False, True]
    assert sphere_grid_3d.boundary_min == pytest.approx(1.6, abs=1e-9)


# ------------------------------------------------------------- occupancy
@pytest.mark.parametrize("d", [2, 3])
def test_occupancy_built_sphere_matches_primitive_within_half_a_cell(d: int) -> None:
    h = 0.05
    sphere = Sphere(tuple(np.zeros(d)), 0.8)
    occ, origin = occupancy_of(lambda p: sphere.distance(p)[0], d, 1.4, h)
    grid = SdfGrid.from_occupancy(occ, h, origin)
    ref = SdfGrid.from_function(lambda p: sphere.distance(p)[0], origin, grid.upper, h)
    assert ref.shape == grid.shape
    # the half-cell correction centres the error: |e| <= h/2 at the nodes
    assert np.abs(grid.values - ref.values).max() <= 0.5 * h + 1e-12
    rng = np.random.default_rng(d)
    p = rng.uniform(grid.origin, grid.upper, size=(4000, d))
    value, grad, _ = grid.evaluate(p)
    v_ref, g_ref, _ = sphere.distance(p)
    assert np.abs(value - v_ref).max() <= 0.75 * h               # measured 0.6 h
    far = v_ref > 3 * h
    cos = np.sum(grad[far] * g_ref[far], axis=1) / np.linalg.norm(grad[far], axis=1)
    assert np.degrees(np.arccos(np.clip(cos, -1, 1))).max() <= 30.0  # measured 21 deg


def test_smoothing_an_occupancy_grid_straightens_its_gradient() -> None:
    h = 0.05
    sphere = Sphere((0.0, 0.0), 0.8)
    occ, origin = occupancy_of(lambda p: sphere.distance(p)[0], 2, 1.4, h)
    p = shell_points(2, 2000, seed=11, lo=0.8 + 3 * h, hi=1.2)
    g_ref = sphere.distance(p)[1]
    worst = []
    for sigma in (0.0, 1.5):
        grid = SdfGrid.from_occupancy(occ, h, origin, smoothing_cells=sigma)
        grad = grid.evaluate(p)[1]
        cos = np.sum(grad * g_ref, axis=1) / np.linalg.norm(grad, axis=1)
        worst.append(np.degrees(np.arccos(np.clip(cos, -1, 1))).max())
        value_err = np.abs(grid.evaluate(p)[0] - sphere.distance(p)[0]).max()
        assert value_err <= 0.75 * h
    assert worst[1] < 0.6 * worst[0] and worst[1] <= 10.0


def test_half_cell_correction_is_exact_for_a_cell_aligned_box() -> None:
    h = 0.1
    occ = np.zeros((30, 20), dtype=bool)
    occ[10:20, 5:15] = True             # cells 10..19 x 5..14: faces at 9.5 h and 19.5 h
    grid = SdfGrid.from_occupancy(occ, h, origin=(0.0, 0.0))
    box = Box((14.5 * h, 9.5 * h), (5 * h, 5 * h))
    # along the axes (face regions) the transform is exact
    for ij in [(5, 9), (25, 10), (14, 2), (15, 18), (12, 10), (10, 7)]:
        p = np.array(ij, dtype=float) * h
        assert grid.values[ij] == pytest.approx(box.distance(p)[0][0], abs=1e-12)


def test_occupancy_input_is_validated() -> None:
    with pytest.raises(ValidationError, match="bool"):
        SdfGrid.from_occupancy(np.zeros((8, 8)), 0.1)
    with pytest.raises(ValidationError, match="occupied and one free"):
        SdfGrid.from_occupancy(np.zeros((8, 8), dtype=bool), 0.1)
    with pytest.raises(ValidationError, match="spacing"):
        SdfGrid.from_occupancy(np.eye(8, dtype=bool), -0.1)


# ------------------------------------------------------------------ poses
def _rotation(d: int, angles: tuple[float, float, float]) -> np.ndarray:
    if d == 2:
        return RigidPose.from_yaw(angles[0], np.zeros(2)).rotation
    half = np.asarray(angles) / 2
    q = np.array([np.cos(half[0]), np.sin(half[0]) * np.cos(half[1]),
                  np.sin(half[0]) * np.sin(half[1]) * np.cos(half[2]),
                  np.sin(half[0]) * np.sin(half[1]) * np.sin(half[2])])
    return quaternion_to_matrix(q)


@PROPERTY
@given(d=st.sampled_from([2, 3]),
       angles=st.tuples(st.floats(-np.pi, np.pi), st.floats(0, np.pi), st.floats(-np.pi, np.pi)),
       shift=st.lists(st.floats(-5, 5), min_size=3, max_size=3),
       local=st.lists(st.floats(-0.9, 0.9), min_size=3, max_size=3))
def test_a_moved_obstacle_gives_the_rotated_result(d, angles, shift, local) -> None:
    box = Box(tuple(np.zeros(d)), tuple([0.4, 0.25, 0.3][:d]))
    grid = _POSE_GRIDS[d]
    pose = RigidPose(_rotation(d, angles), np.asarray(shift[:d]))
    ob = SdfObstacle("box", grid, group=1, pose=pose)
    q = np.asarray(local[:d])
    value, grad, hess = ob.evaluate(pose.to_world(q)[None])
    v_loc, g_loc, h_loc = grid.evaluate(q[None])
    r = pose.rotation
    np.testing.assert_allclose(value, v_loc, atol=1e-9)
    np.testing.assert_allclose(grad[0], r @ g_loc[0], atol=1e-9)
    np.testing.assert_allclose(hess[0], r @ h_loc[0] @ r.T, atol=1e-9)
    # and it is the analytic distance of the moved box, to grid accuracy
    assert abs(value[0] - box.distance(q)[0][0]) <= 0.5 * grid.spacing


_POSE_GRIDS = {d: SdfGrid.from_primitive(Box(tuple(np.zeros(d)), tuple([0.4, 0.25, 0.3][:d])),
                                         0.1, margin=0.7) for d in (2, 3)}


def test_rotating_a_sphere_grid_about_its_centre_changes_nothing(sphere_grid_3d) -> None:
    pose = RigidPose.from_quaternion([0.9, 0.1, -0.3, 0.2], [1.0, -2.0, 0.5])
    ob = SdfObstacle("ball", sphere_grid_3d, 0, pose)
    p = pose.translation + shell_points(3, 200, seed=9, lo=0.8, hi=1.8)
    value, grad, hess = ob.evaluate(p)
    v_ref, g_ref, h_ref = Sphere(tuple(pose.translation), R).distance(p)
    rho = np.linalg.norm(p - pose.translation, axis=1)
    assert np.all(np.abs(value - v_ref) <= 3 * H**2 / (8 * rho))
    assert np.all(np.linalg.norm(grad - g_ref, axis=1) <= H**2 / rho**2)
    assert np.all(np.linalg.norm(hess - h_ref, ord=2, axis=(1, 2)) <= 2.0 * H**2 / rho**3)


def test_rigid_pose_round_trips_and_validates() -> None:
    pose = RigidPose.from_quaternion([0.2, 0.4, 0.1, 0.9], [1, 2, 3], order="xyzw")
    p = np.array([[0.3, -0.2, 1.0], [2.0, 0.0, -1.0]])
    np.testing.assert_allclose(pose.to_local(pose.to_world(p)), p, atol=1e-12)
    np.testing.assert_allclose(pose.inverse().compose(pose).rotation, np.eye(3), atol=1e-12)
    np.testing.assert_allclose(
        RigidPose.from_quaternion([np.cos(0.35), 0, 0, np.sin(0.35)], [0, 0, 0]).rotation,
        RigidPose.from_yaw(0.7, [0, 0, 0]).rotation, atol=1e-12)
    with pytest.raises(ValidationError, match="orthonormal"):
        RigidPose(np.array([[1.0, 0.1], [0.0, 1.0]]), np.zeros(2))
    with pytest.raises(ValidationError, match="reflection"):
        RigidPose(np.diag([1.0, -1.0]), np.zeros(2))
    with pytest.raises(ValidationError, match="translation"):
        RigidPose(np.eye(3), np.zeros(2))
    with pytest.raises(ValidationError, match="norm"):
        RigidPose.from_quaternion([0, 0, 0, 0], [0, 0, 0])


# ------------------------------------------------------------------ scene
def _scene() -> SdfScene:
    ball = SdfGrid.from_primitive(Sphere((0.0, 0.0, 0.0), 0.5), 0.1, margin=1.2)
    box = SdfGrid.from_primitive(Box((0.0, 0.0, 0.0), (0.3, 0.3, 1.0)), 0.1, margin=1.2)
    return SdfScene(
        [SdfObstacle("ball", ball, group=0, pose=RigidPose.from_yaw(0.0, [0.0, 0.0, 1.0])),
         SdfObstacle("pillar", box, group=2, pose=RigidPose.from_yaw(0.5, [3.0, 0.0, 1.0]))],
        SdfSceneSettings(d_safe=0.3, activation_distance=1.2))


def test_scene_returns_rows_of_obstacles_within_the_activation_distance() -> None:
    scene = _scene()
    rows, names = scene.rows(np.array([1.2, 0.0, 1.0]))       # 0.7 m from the ball
    assert isinstance(rows, ConstraintSet)
    assert names == ("ball",) and rows.group.tolist() == [0]
    assert rows.h[0] == pytest.approx(0.7 - 0.3, abs=H**2)
    np.testing.assert_allclose(rows.grad[0], [1.0, 0.0, 0.0], atol=H**2)
    np.testing.assert_allclose(rows.hess[0], np.diag([0.0, 1 / 1.2, 1 / 1.2]), atol=H**2)
    rows, names = scene.rows(np.array([1.9, 0.0, 1.0]))       # 1.4 m / ~0.8 m
    assert names == ("pillar",) and rows.group.tolist() == [2]
    rows, names = scene.rows(np.array([1.5, 0.0, 1.0]))       # 1.0 m and ~1.1 m
    assert names == ("ball", "pillar") and rows.m == 2
    assert scene.constraints(np.array([20.0, 0.0, 0.0])).m == 0


def test_moving_an_obstacle_moves_its_rows_without_rebuilding_the_grid() -> None:
    scene = _scene()
    grid = scene.obstacle("ball").grid
    x = np.array([5.0, 5.0, 1.0])
    assert scene.constraints(x).m == 0
    scene.set_poses({"ball": RigidPose.from_yaw(1.0, [5.0, 4.2, 1.0])})
    rows, names = scene.rows(x)
    assert names == ("ball",) and scene.obstacle("ball").grid is grid
    assert rows.h[0] == pytest.approx(0.8 - 0.5 - 0.3, abs=H**2)
    np.testing.assert_allclose(rows.grad[0], [0.0, 1.0, 0.0], atol=H**2)


def test_scene_rejects_bad_input() -> None:
    scene = _scene()
    with pytest.raises(ValidationError, match="no obstacle 'tree'"):
        scene.set_pose("tree", RigidPose.identity(3))
    with pytest.raises(ValidationError, match="x_p"):
        scene.rows(np.zeros(2))
    with pytest.raises(ValidationError, match="already"):
        scene.add(scene.obstacle("ball"))
    small = SdfGrid.from_primitive(Sphere((0.0, 0.0, 0.0), 0.5), 0.1, margin=0.5)
    with pytest.raises(ValidationError, match="activation_distance"):
        scene.add(SdfObstacle("small", small, group=0))
    flat = SdfGrid.from_primitive(Sphere((0.0, 0.0), 0.5), 0.1, margin=1.2)
    with pytest.raises(ValidationError, match="2-D"):
        scene.add(SdfObstacle("flat", flat, group=0))
    with pytest.raises(ValidationError, match="pose"):
        SdfObstacle("flat", flat, group=0, pose=RigidPose.identity(3))
    with pytest.raises(ValidationError, match="group"):
        SdfObstacle("x", flat, group=-1)
    with pytest.raises(ValidationError, match="activation_distance"):
        SdfSceneSettings(d_safe=0.5, activation_distance=0.4)


def test_grid_input_is_validated() -> None:
    with pytest.raises(ValidationError, match="at least 4 nodes"):
        SdfGrid(np.zeros((3, 10)), np.zeros(2), 0.1)
    with pytest.raises(ValidationError, match="NaN"):
        SdfGrid(np.full((5, 5), np.nan), np.zeros(2), 0.1)
    with pytest.raises(ValidationError, match="spacing"):
        SdfGrid(np.zeros((5, 5)), np.zeros(2), 0.0)
    with pytest.raises(ValidationError, match="infinite height"):
        SdfGrid.from_primitive(Cylinder((0.0, 0.0, 0.0), 0.5), 0.1, margin=1.0)
    with pytest.raises(ValidationError, match="MAX_NODES"):
        SdfGrid.from_primitive(Sphere((0.0, 0.0, 0.0), 10.0), 0.01, margin=1.0)
    with pytest.raises(ValidationError, match=r"\(n, 3\)"):
        SdfGrid.from_primitive(Sphere((0.0, 0.0, 0.0), 1.0), 0.2, 0.5).evaluate(np.zeros((4, 2)))


@pytest.mark.parametrize("prim", [Sphere((0.1, 0.2, 0.3), 0.5),
                                  Box((0.1, -0.2, 0.3), (0.4, 0.3, 0.2)),
                                  Cylinder((0.0, 0.0, 0.0), 0.5, 0.4),
                                  Box((0.0, 0.0), (0.4, 0.3))],
                         ids=["sphere", "box", "cylinder", "rectangle"])
def test_reference_primitives_hessians_are_derivatives_of_their_gradients(prim) -> None:
    # the analytic references must be right, inside included (regression: the
    # Cylinder's Hessian was zero inside near the side wall)
    d = len(prim.center)
    p = np.random.default_rng(12).uniform(-1.2, 1.2, size=(3000, d))
    eps = 1e-6
    _, grad, hess = prim.distance(p)
    fd = np.stack([(prim.distance(p + eps * e)[1] - prim.distance(p - eps * e)[1]) / (2 * eps)
                   for e in np.eye(d)], axis=2)
    err = np.abs(hess - fd).max(axis=(1, 2))
    assert np.quantile(err, 0.995) < 1e-4      # the rest straddle a kink within eps


def test_a_2d_scene_from_an_occupancy_grid_moves_with_its_pose() -> None:
    h = 0.05
    occ = np.zeros((60, 60), dtype=bool)
    occ[20:40, 25:35] = True                           # a 1.0 m x 0.5 m rectangle
    grid = SdfGrid.from_occupancy(occ, h, origin=(-29.5 * h, -29.5 * h))   # centred at 0
    scene = SdfScene([SdfObstacle("crate", grid, group=5)],
                     SdfSceneSettings(d_safe=0.2, activation_distance=0.9))
    rows, names = scene.rows(np.array([0.0, 0.75]))    # 0.5 m above the long face
    assert names == ("crate",) and rows.d == 2 and rows.group.tolist() == [5]
    assert rows.h[0] == pytest.approx(0.5 - 0.2, abs=0.5 * h)
    np.testing.assert_allclose(rows.grad[0], [0.0, 1.0], atol=0.05)
    scene.set_pose("crate", RigidPose.from_yaw(np.pi / 2, [2.0, 0.0]))
    rows = scene.constraints(np.array([2.0 + 1.0, 0.0]))  # the long face now faces +x
    assert rows.m == 1 and rows.h[0] == pytest.approx(0.75 - 0.2, abs=0.5 * h)
    np.testing.assert_allclose(rows.grad[0], [1.0, 0.0], atol=0.05)


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 10_000), d=st.sampled_from([2, 3]))
def test_the_scenes_batched_rows_equal_each_obstacles_own_evaluation(seed, d) -> None:
    # the scene evaluates all obstacles in one pass; each obstacle's own (single-point,
    # scalar-index) evaluation is the reference, for random grids, poses and drone positions
    rng = np.random.default_rng(seed)
    settings_ = SdfSceneSettings(d_safe=0.2, activation_distance=1.0)
    obstacles = []
    for k in range(int(rng.integers(1, 8))):
        c = rng.uniform(-1, 1, d)
        prim = (Sphere(tuple(c), float(rng.uniform(0.2, 0.5))) if k % 2 or d == 2
                else Box(tuple(c), tuple(rng.uniform(0.2, 0.4, d))))
        grid = SdfGrid.from_primitive(prim, spacing=float(rng.uniform(0.08, 0.15)), margin=1.2)
        if d == 3:
            q = rng.normal(size=4)
            rot = quaternion_to_matrix(q / np.linalg.norm(q))
        else:
            a = rng.uniform(-np.pi, np.pi)
            rot = np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
        obstacles.append(SdfObstacle(f"o{k}", grid, k % 3, RigidPose(rot, rng.uniform(-1, 1, d))))
    scene = SdfScene(obstacles, settings_)
    for _ in range(5):
        x = rng.uniform(-2.5, 2.5, d)
        rows, names = scene.rows(x)
        want = []
        for ob in obstacles:
            v, g, h = ob.evaluate(x[None])
            if np.isfinite(v[0]) and v[0] <= settings_.activation_distance:
                want.append((ob.name, v[0] - settings_.d_safe, g[0], h[0], ob.group))
        assert names == tuple(w[0] for w in want)
        if want:
            np.testing.assert_allclose(rows.h, [w[1] for w in want], atol=1e-12)
            np.testing.assert_allclose(rows.grad, [w[2] for w in want], atol=1e-10)
            np.testing.assert_allclose(rows.hess, [w[3] for w in want], atol=1e-8)
            assert rows.group.tolist() == [w[4] for w in want]
        # moving one obstacle updates the batch
        ob = obstacles[0]
        moved = RigidPose(ob.pose.rotation, ob.pose.translation + 0.1)
        scene.set_pose(ob.name, moved)
        obstacles[0] = ob.with_pose(moved)
