"""FPV perception constraints on analytically rendered depth and label images.

Scenes (spheres, planes) are ray-cast per pixel in the optical camera frame
(z forward, x right, y down) and written in both depth conventions; the
expected ``h`` and ``n`` follow from the geometry, not from the code under
test.  Tolerances are set by the pixel quantisation: with focal length ``f``
the closest pixel's ray is within about ``1/f`` rad of the true direction.
"""

from __future__ import annotations

import time

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from lfh_casadi.constraints.fpv import (
    R_FRD_FROM_OPTICAL,
    CameraIntrinsics,
    FpvConstraintSource,
    FpvSettings,
)
from lfh_casadi.constraints.rigid import RigidPose, quaternion_to_matrix
from lfh_casadi.errors import ValidationError

PROPERTY = settings(max_examples=25, derandomize=True, deadline=None)
SMALL = CameraIntrinsics.from_fov(160, 120, 90.0)      # f = 80 px
BG = 0                                                 # background label (not mapped)


def unit_rays(k: CameraIntrinsics) -> np.ndarray:
    """(height, width, 3) unit rays of every pixel, computed from first principles."""
    v, u = np.mgrid[0:k.height, 0:k.width].astype(float)
    rays = np.stack([(u - k.cx) / k.fx, (v - k.cy) / k.fy, np.ones_like(u)], axis=-1)
    return rays / np.linalg.norm(rays, axis=-1, keepdims=True)


def hit_sphere(rays: np.ndarray, center, radius: float) -> np.ndarray:
    """Range to a sphere along each unit ray (inf where missed)."""
    c = np.asarray(center, dtype=float)
    b = rays @ c
    disc = b * b - c @ c + radius**2
    t = b - np.sqrt(np.where(disc >= 0, disc, 0.0))
    return np.where((disc >= 0) & (t > 0), t, np.inf)


def hit_plane(rays: np.ndarray, normal, dist: float) -> np.ndarray:
    """Range to the plane ``normal . X = dist`` (normal points away from the camera)."""
    nrm = np.asarray(normal, dtype=float) / np.linalg.norm(normal)
    cos = rays @ nrm
    return np.where(cos > 1e-9, dist / np.where(cos > 1e-9, cos, 1.0), np.inf)


def render(k: CameraIntrinsics, objects: list[tuple[np.ndarray, int]], convention: str,
           background: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """Depth and label images of ``(range image, label)`` objects, nearest wins."""
    rays = unit_rays(k)
    ranges = np.stack([r for r, _ in objects])
    nearest = np.argmin(ranges, axis=0)
    rng = np.take_along_axis(ranges, nearest[None], axis=0)[0]
    labels = np.array([lab for _, lab in objects])[nearest]
    miss = ~np.isfinite(rng)
    labels[miss] = BG
    depth = rng * rays[..., 2] if convention == "planar" else rng.copy()
    depth[miss] = background
    return depth.astype(np.float32), labels.astype(np.int32)


def source(convention: str, k: CameraIntrinsics = SMALL, **kw) -> FpvConstraintSource:
    base = dict(label_groups={1: 0, 2: 3}, d_safe=0.5, percentile=0.0, roi_fraction=(0.5, 0.5),
                min_depth=0.05, max_depth=50.0, min_pixels=5, depth_convention=convention)
    base.update(kw)
    return FpvConstraintSource(k, FpvSettings(**base))


def random_rotation(q: list[float]) -> np.ndarray:
    q = np.asarray(q)
    if np.linalg.norm(q) < 1e-3:
        return np.eye(3)
    return quaternion_to_matrix(q)


quats = st.lists(st.floats(-1, 1), min_size=4, max_size=4)


# ---------------------------------------------------------------- geometry
@pytest.mark.parametrize("convention", ["planar", "perspective"])
def test_a_wall_facing_the_camera_gives_its_distance_and_the_backward_normal(
        convention: str) -> None:
    rays = unit_rays(SMALL)
    depth, labels = render(SMALL, [(hit_plane(rays, [0, 0, 1], 3.0), 1)], convention)
    r_w_frd = RigidPose.from_yaw(0.4, [0, 0, 0]).rotation      # body yawed 0.4 rad
    pose = RigidPose(r_w_frd @ R_FRD_FROM_OPTICAL, [1.0, 2.0, -1.5])
    det = source(convention).detect(depth, labels, pose)
    rows = det.constraints
    assert rows.m == 1 and det.label.tolist() == [1] and rows.group.tolist() == [0]
    assert rows.h[0] == pytest.approx(3.0 - 0.5, abs=1e-3)
    np.testing.assert_allclose(rows.grad[0], -pose.rotation @ [0, 0, 1], atol=1.5 / SMALL.fx)
    # = minus the body's forward axis
    np.testing.assert_allclose(rows.grad[0], -r_w_frd @ [1, 0, 0], atol=1.5 / SMALL.fx)
    np.testing.assert_allclose(rows.hess, 0.0)
    np.testing.assert_allclose(np.linalg.norm(rows.grad, axis=1), 1.0, atol=1e-12)
    # the closest point is the foot of the perpendicular, in the world
    foot = pose.translation + 3.0 * pose.rotation @ [0, 0, 1]
    np.testing.assert_allclose(det.point_world[0], foot, atol=0.05)


@PROPERTY
@given(x=st.floats(-0.4, 0.4), y=st.floats(-0.3, 0.3), z=st.floats(2.0, 8.0),
       radius=st.floats(0.2, 1.0), quat=quats,
       pos=st.lists(st.floats(-10, 10), min_size=3, max_size=3))
def test_a_sphere_gives_its_clearance_and_the_direction_to_its_centre(
        x, y, z, radius, quat, pos) -> None:
    center = np.array([x * z, y * z, z])                # centre direction inside the ROI
    rays = unit_rays(SMALL)
    pose = RigidPose(random_rotation(quat), np.asarray(pos))
    results = []
    for convention in ("planar", "perspective"):
        depth, labels = render(SMALL, [(hit_sphere(rays, center, radius), 2)], convention)
        det = source(convention).detect(depth, labels, pose)
        results.append(det)
        assert det.constraints.m == 1 and det.constraints.group.tolist() == [3]
        dist = np.linalg.norm(center)
        c_hat = center / dist
        # pixel quantisation: the closest pixel ray is within ~0.71/f of c_hat, and
        # the range grows as dist (dist - radius) / (2 radius) * angle^2 off c_hat
        ang = 1.0 / SMALL.fx
        tol = dist * (dist - radius) / (2 * radius) * (0.75 * ang) ** 2 + 1e-5
        assert det.constraints.h[0] == pytest.approx(dist - radius - 0.5, abs=tol)
        n_err = np.linalg.norm(det.constraints.grad[0] + pose.rotation @ c_hat)
        assert n_err <= ang
        closest = pose.to_world(center - radius * c_hat)
        assert np.linalg.norm(det.point_world[0] - closest) <= 2 * dist * ang
    a, b = results
    # both conventions pick the same closest pixel and agree there, unless two pixels tie
    # (a centre on a pixel boundary, e.g. y = 6e-8: rounding picks either; each was held
    # against the analytic sphere above)
    if a.pixel.tolist() == b.pixel.tolist():
        np.testing.assert_allclose(a.constraints.h, b.constraints.h, atol=1e-5)
        np.testing.assert_allclose(a.constraints.grad, b.constraints.grad, atol=1e-5)
    else:
        assert np.max(np.abs(a.pixel - b.pixel)) == 1, (a.pixel, b.pixel)


@pytest.mark.parametrize("convention", ["planar", "perspective"])
def test_the_percentile_is_taken_over_euclidean_ranges_of_the_roi(convention: str) -> None:
    rays = unit_rays(SMALL)
    rng_img = hit_plane(rays, [0.3, -0.2, 1.0], 4.0)
    depth, labels = render(SMALL, [(rng_img, 1)], convention)
    src = source(convention, percentile=10.0)
    rows_, cols_ = src.roi
    expected = np.percentile(rng_img[rows_, cols_], 10.0)
    det = src.detect(depth, labels, RigidPose.identity(3))
    assert det.depth[0] == pytest.approx(expected, rel=1e-5)      # float32 images
    d = [source(convention, percentile=p).detect(depth, labels, RigidPose.identity(3)).depth[0]
         for p in (0.0, 5.0, 50.0, 100.0)]
    assert d == sorted(d)
    assert d[0] == pytest.approx(rng_img[rows_, cols_].min(), rel=1e-5)
    # the closest point of a tilted wall is the foot of the perpendicular
    nrm = np.array([0.3, -0.2, 1.0]) / np.linalg.norm([0.3, -0.2, 1.0])
    np.testing.assert_allclose(det.constraints.grad[0], -nrm, atol=1.0 / SMALL.fx)
    assert d[0] == pytest.approx(4.0, rel=1e-4)        # hit_plane normalises the normal


def test_a_low_percentile_ignores_a_few_spurious_close_pixels() -> None:
    rays = unit_rays(SMALL)
    depth, labels = render(SMALL, [(hit_plane(rays, [0, 0, 1], 3.0), 1)], "planar")
    clean = source("planar", percentile=5.0).detect(depth, labels, RigidPose.identity(3))
    noisy = depth.copy()
    rng = np.random.default_rng(0)
    rr = rng.integers(35, 85, 8)
    cc = rng.integers(45, 115, 8)
    noisy[rr, cc] = 0.2                                  # 8 of 4800 ROI pixels
    robust = source("planar", percentile=5.0).detect(noisy, labels, RigidPose.identity(3))
    minimum = source("planar", percentile=0.0).detect(noisy, labels, RigidPose.identity(3))
    assert abs(robust.depth[0] - clean.depth[0]) < 0.01
    assert minimum.depth[0] == pytest.approx(0.2 * np.linalg.norm(
        [(minimum.pixel[0, 1] - SMALL.cx) / SMALL.fx, (minimum.pixel[0, 0] - SMALL.cy) / SMALL.fy,
         1.0]), rel=1e-5)


# ---------------------------------------------------------- invalid pixels
@pytest.mark.parametrize("convention", ["planar", "perspective"])
def test_invalid_pixels_are_ignored_as_if_they_were_absent(convention: str) -> None:
    rays = unit_rays(SMALL)
    depth, labels = render(SMALL, [(hit_sphere(rays, [0.2, 0.1, 3.0], 0.8), 1),
                                   (hit_plane(rays, [0, 0, 1], 6.0), 2)], convention)
    rng = np.random.default_rng(1)
    bad = rng.random(depth.shape) < 0.3
    bad_values = np.array([0.0, np.nan, np.inf, -np.inf, -1.0, 0.01, 75.0], dtype=np.float32)
    corrupt = depth.copy()
    corrupt[bad] = bad_values[rng.integers(0, bad_values.size, int(bad.sum()))]
    removed = labels.copy()
    removed[bad] = 99                                    # an unmapped label
    src = source(convention, percentile=20.0)
    pose = RigidPose.from_quaternion([0.9, 0.2, 0.1, -0.3], [0.0, 1.0, 2.0])
    a = src.detect(corrupt, labels, pose)
    b = src.detect(depth, removed, pose)
    assert a.label.tolist() == b.label.tolist() == [1, 2]
    np.testing.assert_array_equal(a.constraints.h, b.constraints.h)
    np.testing.assert_array_equal(a.constraints.grad, b.constraints.grad)
    np.testing.assert_array_equal(a.n_pixels, b.n_pixels)
    assert np.isfinite(a.constraints.h).all()


def test_depth_outside_the_valid_range_is_ignored() -> None:
    rays = unit_rays(SMALL)
    depth, labels = render(SMALL, [(hit_plane(rays, [0, 0, 1], 3.0), 1)], "perspective")
    assert source("perspective", max_depth=2.9).constraints(
        depth, labels, RigidPose.identity(3)).m == 0
    assert source("perspective", min_depth=5.0).constraints(
        depth, labels, RigidPose.identity(3)).m == 0
    # the planar limits apply to the raw value: every z-depth is 3.0 here
    depth_p, _ = render(SMALL, [(hit_plane(rays, [0, 0, 1], 3.0), 1)], "planar")
    det = source("planar", max_depth=3.001, percentile=100.0).detect(
        depth_p, labels, RigidPose.identity(3))
    assert det.n_pixels[0] == 80 * 60 and det.depth[0] > 3.001


def test_a_label_with_too_few_valid_pixels_is_ignored() -> None:
    rays = unit_rays(SMALL)
    far_ball = hit_sphere(rays, [0.0, 0.0, 10.0], 0.2)     # a few pixels across
    wall = hit_plane(rays, [0, 0, 1], 45.0)
    depth, labels = render(SMALL, [(far_ball, 1), (wall, 2)], "planar")
    n = int((labels == 1).sum())
    assert 0 < n < 20
    few = source("planar", min_pixels=n + 1).detect(depth, labels, RigidPose.identity(3))
    assert few.label.tolist() == [2]
    enough = source("planar", min_pixels=n).detect(depth, labels, RigidPose.identity(3))
    assert enough.label.tolist() == [1, 2] and enough.n_pixels[0] == n
    # invalid pixels do not count towards min_pixels
    depth2 = depth.copy()
    depth2[np.nonzero(labels == 1)[0][0], np.nonzero(labels == 1)[1][0]] = np.nan
    again = source("planar", min_pixels=n).detect(depth2, labels, RigidPose.identity(3))
    assert again.label.tolist() == [2]


def test_unmapped_labels_and_objects_outside_the_roi_give_no_row() -> None:
    rays = unit_rays(SMALL)
    side = hit_sphere(rays, [2.5, 0.0, 3.0], 0.5)          # at the image edge, outside the ROI
    depth, labels = render(SMALL, [(side, 1), (hit_plane(rays, [0, 0, 1], 5.0), 7)], "planar")
    pose = RigidPose.identity(3)
    assert source("planar").constraints(depth, labels, pose).m == 0
    det = source("planar", roi_fraction=(1.0, 1.0)).detect(depth, labels, pose)
    assert det.label.tolist() == [1]
    col = det.pixel[0, 1]
    assert col > 0.8 * SMALL.width
    grouped = source("planar", label_groups={7: 4}).detect(depth, labels, pose)
    assert grouped.label.tolist() == [7] and grouped.constraints.group.tolist() == [4]
    assert source("planar").constraints(np.zeros((120, 160), np.float32), labels, pose).m == 0


# -------------------------------------------------------------- interface
def test_frd_from_optical_maps_the_optical_axis_forward() -> None:
    np.testing.assert_allclose(R_FRD_FROM_OPTICAL @ [0, 0, 1], [1, 0, 0])   # forward
    np.testing.assert_allclose(R_FRD_FROM_OPTICAL @ [1, 0, 0], [0, 1, 0])   # right
    np.testing.assert_allclose(R_FRD_FROM_OPTICAL @ [0, 1, 0], [0, 0, 1])   # down
    RigidPose(R_FRD_FROM_OPTICAL, np.zeros(3))                              # a rotation


def test_frames_and_settings_are_validated() -> None:
    src = source("planar")
    depth = np.ones((120, 160), np.float32)
    labels = np.ones((120, 160), np.int32)
    pose = RigidPose.identity(3)
    with pytest.raises(ValidationError, match="expected \\(height, width\\)"):
        src.detect(depth[:, :100], labels, pose)
    with pytest.raises(ValidationError, match="millimetres"):
        src.detect(depth.astype(np.uint16), labels, pose)
    with pytest.raises(ValidationError, match="integer labels"):
        src.detect(depth, labels.astype(float), pose)
    with pytest.raises(ValidationError, match="camera_pose"):
        src.detect(depth, labels, RigidPose.identity(2))
    for bad in (dict(percentile=101.0), dict(roi_fraction=(0.0, 0.5)), dict(min_depth=0.0),
                dict(max_depth=0.01), dict(min_pixels=0), dict(label_groups={}),
                dict(label_groups={1: -1}), dict(depth_convention="ray"), dict(d_safe=-1.0)):
        with pytest.raises(ValidationError):
            source("planar", **bad)
    with pytest.raises(ValidationError, match="fx"):
        CameraIntrinsics(0.0, 1.0, 0.0, 0.0, 10, 10)


def test_a_vga_frame_takes_a_few_milliseconds() -> None:
    k = CameraIntrinsics.from_fov(640, 480, 90.0)
    rays = unit_rays(k)
    depth, labels = render(k, [(hit_sphere(rays, [0.3, 0.0, 4.0], 1.0), 1),
                               (hit_sphere(rays, [-1.0, 0.2, 5.0], 1.0), 2),
                               (hit_plane(rays, [0, -0.1, 1], 8.0), 3)], "planar")
    src = source("planar", k=k, label_groups={1: 0, 2: 1, 3: 2, 4: 2, 5: 1},
                 roi_fraction=(0.6, 0.6), percentile=5.0)
    pose = RigidPose.identity(3)
    src.detect(depth, labels, pose)
    times = []
    for _ in range(10):
        t0 = time.perf_counter()
        det = src.detect(depth, labels, pose)
        times.append(time.perf_counter() - t0)
    assert det.label.tolist() == [1, 2, 3]
    assert np.median(times) < 0.03          # typically 3 ms on a 2-core machine
