r"""FPV perception constraints: one row per semantic label seen in the depth image.

From one depth image, a semantic label image, the camera intrinsics and the
camera pose, every mapped label visible in a central region of interest (ROI)
gives one constraint row (paper, "FPV Perception-Based Constraints"):

* the valid pixels ``P_i`` of label ``i`` in the ROI (finite, ``> 0`` and in
  ``[min_depth, max_depth]``; a label with fewer than ``min_pixels`` of them
  is ignored, as are labels missing from ``label_groups``);
* ``d_i``: the ``percentile``-th percentile of the Euclidean ranges of
  ``P_i`` (a robust stand-in for the minimum, which is noisy);
* ``r_i``: the unit camera ray of the closest valid pixel of ``P_i``;
* ``g_i = n_i = -R_WC r_i`` (the clearance-increasing direction in the world),
  ``h_i = d_i - d_safe``, ``H_i = 0``.

Camera frame (the *optical* convention of OpenCV and ROS ``*_optical_frame``):
**z forward** along the optical axis, x right, y down in the image.  Pixel
``(row v, column u)`` has its centre at image coordinates ``(u, v)`` and its
ray is ``((u - cx) / fx, (v - cy) / fy, 1)``; a centred principal point is
``cx = (width - 1) / 2``.  ``R_WC`` maps optical-frame vectors to the world.
For a camera whose pose is reported in the FRD body convention (x forward,
y right, z down, as AirSim does), use ``R_WC = R_W_FRD @ R_FRD_FROM_OPTICAL``.

Depth conventions (:attr:`FpvSettings.depth_convention`):

* ``"planar"``: the pixel holds the z coordinate of the surface point (distance
  to the image plane, AirSim ``DepthPlanar``); range = depth * ``|ray|``;
* ``"perspective"``: the pixel holds the Euclidean distance from the camera
  centre along the ray (AirSim ``DepthPerspective``); range = depth.

Both give the same ranges for the same scene, so ``d_i`` does not depend on
the convention.  ``min_depth``/``max_depth`` apply to the raw pixel value (the
quantity the sensor clips).  The rows describe the clearance of the camera
centre; an offset between camera and vehicle centre belongs in ``d_safe``.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from types import MappingProxyType
from typing import Literal

import numpy as np

from lfh_casadi.constraints.rigid import RigidPose
from lfh_casadi.constraints.rows import ConstraintSet
from lfh_casadi.errors import ValidationError

#: Rotation from the optical camera frame (z fwd, x right, y down) to the FRD
#: camera body frame (x fwd, y right, z down): ``v_frd = R_FRD_FROM_OPTICAL @ v_opt``.
R_FRD_FROM_OPTICAL = np.array([[0.0, 0.0, 1.0],
                               [1.0, 0.0, 0.0],
                               [0.0, 1.0, 0.0]])

DepthConvention = Literal["planar", "perspective"]


def _positive(name: str, value: float) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float, np.floating, np.integer)) \
            or not math.isfinite(value) or value <= 0:
        raise ValidationError(name, f"must be a finite number > 0, got {value!r}")
    return float(value)


@dataclass(frozen=True)
class CameraIntrinsics:
    """Pinhole intrinsics of the depth / label camera (both images share them).

    Attributes
    ----------
    fx, fy
        Focal lengths [pixel], > 0.
    cx, cy
        Principal point [pixel]; pixel centres are at integer coordinates, so a
        centred principal point is ``((width - 1) / 2, (height - 1) / 2)``.
    width, height
        Image size [pixel].
    """

    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int

    def __post_init__(self) -> None:
        _positive("fx", self.fx)
        _positive("fy", self.fy)
        for name in ("cx", "cy"):
            v = getattr(self, name)
            if not isinstance(v, (int, float, np.floating, np.integer)) or not math.isfinite(v):
                raise ValidationError(name, f"must be a finite number [pixel], got {v!r}")
        for name in ("width", "height"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 1:
                raise ValidationError(name, f"must be an integer >= 1 [pixel], got {v!r}")

    @staticmethod
    def from_fov(width: int, height: int, hfov_deg: float) -> "CameraIntrinsics":
        """Square-pixel intrinsics from the horizontal field of view, principal point centred."""
        if not (isinstance(hfov_deg, (int, float)) and 0 < hfov_deg < 180):
            raise ValidationError("hfov_deg", f"must be in (0, 180) degrees, got {hfov_deg!r}")
        f = 0.5 * width / math.tan(math.radians(hfov_deg) / 2)
        return CameraIntrinsics(f, f, (width - 1) / 2, (height - 1) / 2, width, height)


@dataclass(frozen=True)
class FpvSettings:
    """How depth and label images become constraint rows.

    Attributes
    ----------
    label_groups
        Semantic label -> constraint group (``>= 0``); labels not in the map
        never produce a row.  Must not be empty.
    d_safe
        Required clearance [m], > 0: ``h_i = d_i - d_safe``.
    percentile
        Percentile of the valid ranges taken as ``d_i``, in ``[0, 100]``
        (``0`` = the minimum).
    roi_fraction
        ``(width_fraction, height_fraction)`` of the image covered by the
        central region of interest, each in ``(0, 1]``.
    min_depth, max_depth
        Valid raw depth values [m]: ``0 < min_depth <= value <= max_depth``;
        ``max_depth`` may be ``inf``.  Pixels outside, ``0``, NaN and inf are
        ignored.
    min_pixels
        A label needs at least this many valid ROI pixels to produce a row.
    depth_convention
        ``"planar"`` (z-depth) or ``"perspective"`` (range along the ray).
    """

    label_groups: Mapping[int, int]
    d_safe: float = 1.0
    percentile: float = 5.0
    roi_fraction: tuple[float, float] = (0.5, 0.5)
    min_depth: float = 0.05
    max_depth: float = 100.0
    min_pixels: int = 20
    depth_convention: DepthConvention = "planar"

    def __post_init__(self) -> None:
        if not isinstance(self.label_groups, Mapping) or not self.label_groups:
            raise ValidationError(
                "label_groups", f"expected a non-empty mapping label -> group, got "
                f"{self.label_groups!r}; map every label that should produce a constraint")
        groups: dict[int, int] = {}
        for label, group in self.label_groups.items():
            ok = all(isinstance(x, (int, np.integer)) and not isinstance(x, bool)
                     for x in (label, group))
            if not ok or group < 0:
                raise ValidationError(
                    "label_groups", f"entry {label!r}: {group!r} must map an integer label to "
                    "an integer group >= 0")
            groups[int(label)] = int(group)
        object.__setattr__(self, "label_groups", MappingProxyType(groups))
        _positive("d_safe", self.d_safe)
        if not (isinstance(self.percentile, (int, float)) and 0 <= self.percentile <= 100):
            raise ValidationError("percentile", f"must be in [0, 100], got {self.percentile!r}")
        fr = tuple(self.roi_fraction)
        if len(fr) != 2 or not all(isinstance(f, (int, float)) and 0 < f <= 1 for f in fr):
            raise ValidationError(
                "roi_fraction", f"expected (width_fraction, height_fraction) in (0, 1], got "
                f"{self.roi_fraction!r}")
        object.__setattr__(self, "roi_fraction", (float(fr[0]), float(fr[1])))
        _positive("min_depth", self.min_depth)
        if not (isinstance(self.max_depth, (int, float)) and self.max_depth > self.min_depth):
            raise ValidationError(
                "max_depth", f"must be > min_depth = {self.min_depth} m (inf allowed), got "
                f"{self.max_depth!r}")
        if isinstance(self.min_pixels, bool) or not isinstance(self.min_pixels, int) \
                or self.min_pixels < 1:
            raise ValidationError("min_pixels", f"must be an integer >= 1, got {self.min_pixels!r}")
        if self.depth_convention not in ("planar", "perspective"):
            raise ValidationError(
                "depth_convention", f"expected 'planar' or 'perspective', got "
                f"{self.depth_convention!r}")


@dataclass(frozen=True, eq=False)   # array fields: identity equality
class FpvDetections:
    """The rows of one frame and what produced them (row ``j`` = entry ``j``).

    Attributes
    ----------
    constraints
        ``h = d - d_safe``, ``grad = n``, ``hess = 0``, ``group`` (d = 3).
    label
        (m,) semantic label of each row.
    depth
        (m,) representative range ``d_i`` [m].
    pixel
        (m, 2) ``(row, column)`` of the closest valid pixel in the full image.
    ray_camera
        (m, 3) its unit ray ``r_i`` in the optical camera frame.
    point_world
        (m, 3) the closest valid surface point in the world [m].
    n_pixels
        (m,) number of valid ROI pixels of the label.
    """

    constraints: ConstraintSet
    label: np.ndarray
    depth: np.ndarray
    pixel: np.ndarray
    ray_camera: np.ndarray
    point_world: np.ndarray
    n_pixels: np.ndarray


@dataclass
class _RoiGeometry:
    rows: slice
    cols: slice
    unit_rays: np.ndarray     # (N, 3) unit rays of the ROI pixels, row-major
    ray_norm: np.ndarray      # (h_roi, w_roi) |((u-cx)/fx, (v-cy)/fy, 1)|


class FpvConstraintSource:
    """Turns (depth, labels, camera pose) frames into constraint rows.

    The ROI rays are computed once here, so one frame costs a few passes over
    the ROI pixels (a few ms for a 640x480 image).

    Parameters
    ----------
    intrinsics
        Camera intrinsics; every frame must be ``height x width``.
    settings
        ROI, percentile, clearance, valid range, label map, depth convention.
    """

    def __init__(self, intrinsics: CameraIntrinsics, settings: FpvSettings) -> None:
        if not isinstance(intrinsics, CameraIntrinsics):
            raise ValidationError(
                "intrinsics", f"expected CameraIntrinsics, got {type(intrinsics).__name__}")
        if not isinstance(settings, FpvSettings):
            raise ValidationError(
                "settings", f"expected FpvSettings, got {type(settings).__name__}")
        self._intrinsics = intrinsics
        self._settings = settings
        self._roi = self._roi_geometry()
        self._labels = np.array(sorted(settings.label_groups), dtype=np.int64)
        self._groups = np.array([settings.label_groups[int(k)] for k in self._labels],
                                dtype=np.int64)

    @property
    def intrinsics(self) -> CameraIntrinsics:
        """The camera intrinsics."""
        return self._intrinsics

    @property
    def settings(self) -> FpvSettings:
        """The settings."""
        return self._settings

    @property
    def roi(self) -> tuple[slice, slice]:
        """``(rows, columns)`` slices of the region of interest."""
        return self._roi.rows, self._roi.cols

    def _roi_geometry(self) -> _RoiGeometry:
        k = self._intrinsics
        fw, fh = self._settings.roi_fraction
        w = max(1, int(round(k.width * fw)))
        h = max(1, int(round(k.height * fh)))
        c0 = (k.width - w) // 2
        r0 = (k.height - h) // 2
        u = np.arange(c0, c0 + w, dtype=float)
        v = np.arange(r0, r0 + h, dtype=float)
        x = np.broadcast_to(((u - k.cx) / k.fx)[None, :], (h, w))
        y = np.broadcast_to(((v - k.cy) / k.fy)[:, None], (h, w))
        norm = np.sqrt(x * x + y * y + 1.0)
        rays = np.stack([x / norm, y / norm, 1.0 / norm], axis=-1).reshape(-1, 3)
        return _RoiGeometry(slice(r0, r0 + h), slice(c0, c0 + w), rays, norm)

    def _check_frame(self, depth: np.ndarray, labels: np.ndarray,
                     camera_pose: RigidPose) -> tuple[np.ndarray, np.ndarray]:
        k = self._intrinsics
        shape = (k.height, k.width)
        depth = np.asarray(depth)
        labels = np.asarray(labels)
        if depth.shape != shape:
            raise ValidationError(
                "depth", f"has shape {depth.shape}, expected (height, width) = {shape} from the "
                "intrinsics; pass a single-channel image of the calibrated size")
        if not np.issubdtype(depth.dtype, np.floating):
            raise ValidationError(
                "depth", f"has dtype {depth.dtype}, expected floating-point metres; convert "
                "e.g. uint16 millimetres with depth.astype(np.float32) / 1000")
        if labels.shape != shape:
            raise ValidationError(
                "labels", f"has shape {labels.shape}, expected {shape} (one label per depth pixel)")
        if not np.issubdtype(labels.dtype, np.integer):
            raise ValidationError(
                "labels", f"has dtype {labels.dtype}, expected integer labels; map segmentation "
                "colours to integer ids first")
        if not isinstance(camera_pose, RigidPose) or camera_pose.d != 3:
            raise ValidationError(
                "camera_pose", f"expected a 3-D RigidPose (rotation R_WC, camera position), got "
                f"{camera_pose!r}")
        return depth, labels

    def detect(self, depth: np.ndarray, labels: np.ndarray,
               camera_pose: RigidPose) -> FpvDetections:
        """Constraint rows of one frame, with the pixels and points behind them.

        Parameters
        ----------
        depth
            (height, width) float depth image [m] in ``settings.depth_convention``.
        labels
            (height, width) integer semantic labels, aligned with ``depth``.
        camera_pose
            Camera-to-world pose: ``rotation`` = ``R_WC`` (optical frame, see the
            module docstring), ``translation`` = camera position [m].

        Returns
        -------
        FpvDetections
            One row per mapped label with at least ``min_pixels`` valid ROI
            pixels, in increasing label order.
        """
        depth, labels = self._check_frame(depth, labels, camera_pose)
        s = self._settings
        roi = self._roi
        raw = depth[roi.rows, roi.cols]
        with np.errstate(invalid="ignore"):
            valid = (raw >= s.min_depth) & (raw <= s.max_depth)   # False for NaN
        valid &= np.isfinite(raw)
        flat_valid = np.flatnonzero(valid)
        rng_v = raw.reshape(-1)[flat_valid].astype(float)
        if s.depth_convention == "planar":
            rng_v *= roi.ray_norm.reshape(-1)[flat_valid]
        lab_v = labels[roi.rows, roi.cols].reshape(-1)[flat_valid]

        out_label, out_group, out_d, out_idx, out_range, out_n = [], [], [], [], [], []
        if lab_v.size:
            lo, hi = int(lab_v.min()), int(lab_v.max())
            for label, group in zip(self._labels.tolist(), self._groups.tolist(), strict=True):
                if label < lo or label > hi:
                    continue
                sel = np.flatnonzero(lab_v == label)
                if sel.size < s.min_pixels:
                    continue
                r = rng_v[sel]
                j = int(np.argmin(r))
                out_label.append(label)
                out_group.append(group)
                out_d.append(float(np.percentile(r, s.percentile)))
                out_idx.append(int(flat_valid[sel[j]]))
                out_range.append(float(r[j]))
                out_n.append(int(sel.size))

        m = len(out_label)
        idx = np.array(out_idx, dtype=np.int64)
        rays = roi.unit_rays[idx] if m else np.zeros((0, 3))
        w_roi = roi.cols.stop - roi.cols.start
        pixel = np.stack([idx // w_roi + roi.rows.start, idx % w_roi + roi.cols.start], axis=1) \
            if m else np.zeros((0, 2), dtype=np.int64)
        r_wc = camera_pose.rotation
        normals = -rays @ r_wc.T
        d_arr = np.array(out_d, dtype=float)
        rows = ConstraintSet(d_arr - s.d_safe, normals.reshape(m, 3), np.zeros((m, 3, 3)),
                             np.array(out_group, dtype=np.int64))
        points = camera_pose.translation + (np.array(out_range)[:, None] * rays) @ r_wc.T \
            if m else np.zeros((0, 3))
        return FpvDetections(rows, np.array(out_label, dtype=np.int64), d_arr, pixel,
                             rays, points, np.array(out_n, dtype=np.int64))

    def constraints(self, depth: np.ndarray, labels: np.ndarray,
                    camera_pose: RigidPose) -> ConstraintSet:
        """Constraint rows of one frame (see :meth:`detect`)."""
        return self.detect(depth, labels, camera_pose).constraints
