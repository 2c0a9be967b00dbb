"""CBF rows from any camera's depth and label images (``lfh run fpv``).

Wire format
-----------
Subscribes, for one camera,

* ``lfh/<robot>/image/<depth_image>``: depth, ``32FC1`` [m] (or ``16UC1``
  millimetres, the ROS depth convention, converted to metres), in
  ``depth_convention`` (``"planar"`` z-depth or ``"perspective"`` range);
* ``lfh/<robot>/image/<labels_image>``: integer labels (``mono8``, ``8UC1``,
  ``16UC1``, ``mono16``) aligned pixel for pixel with the depth;
* ``lfh/<robot>/pose/<camera>``: the camera pose (``Pose``), **the optical
  camera-to-world pose** (z forward, x right, y down; see
  :mod:`lfh_casadi.constraints.fpv`) in ``frame_id``, stamped with the
  exposure stamp of the images it belongs to. The simulator and the AirSim
  driver publish it with each frame; on a hardware rig a mocap-tracked
  camera body gives it (its rigid body defined with the optical axes).

and publishes ``lfh/<robot>/constraints`` (``ConstraintArray``, one row per
mapped label seen in the central region of interest, computed by
:class:`lfh_casadi.constraints.fpv.FpvConstraintSource` and nothing else,
stamped with the images' stamp) once per frame, i.e. at the image rate, and
``lfh/<robot>/status/fpv``. A frame is processed on the receiving thread of
the message that completes it (no polling), one frame at a time.

A frame is the depth and label images of one stamp plus the camera pose
nearest that stamp within ``pose_tolerance_s`` (equal stamps when the
simulator publishes them together). The intrinsics come from the image
size and ``hfov_deg`` (square pixels, centred principal point), rebuilt if
the size changes.

Failsafes
---------
* **stale images** (no complete frame for ``image_stale_s``): no rows are
  published, so the haptic loop's own watchdog ramps the force down;
  TRIPPED, naming what is missing (depth, labels or the camera pose).
* **garbage** (unknown encoding, depth and labels of different sizes, a
  non-float depth, a pose that is not a rotation): the frame is dropped and
  counted (``dropped/frame/garbage``), the status says why (WARN), the node
  keeps running.
* a frame stamped at or before the last one processed is dropped
  (``dropped/frame/old``); a newer complete frame supersedes an older one
  still waiting for its pose (``dropped/frame/no_pose``); a pose in another
  frame than ``frame_id`` is dropped (``dropped/pose/frame``).
"""

from __future__ import annotations

import math
import threading
import time
from collections import OrderedDict, deque
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, fields
from typing import Any

import numpy as np

from bridge import messages as M
from bridge.config import BusSettings
from bridge.keys import Keys, _check_name
from bridge.nodes.base import Node, RateMeter
from lfh_casadi.constraints.fpv import CameraIntrinsics, FpvConstraintSource, FpvSettings
from lfh_casadi.constraints.rigid import RigidPose, quaternion_to_matrix
from lfh_casadi.errors import ValidationError

#: label image encodings the node reads
LABEL_ENCODINGS = ("mono8", "8UC1", "16UC1", "mono16")


@dataclass(frozen=True)
class FpvNodeSettings:
    """Settings of the FPV constraint node (the ``[fpv]`` table of a rig file).

    ``label_groups`` maps an integer label to a constraint group: an integer
    index or a group name of the rig's ``[gains]``; in TOML a table with the
    labels as keys (``label_groups = { 1 = "tree", 2 = "person" }``).
    """

    #: the camera: its pose on ``pose/<camera>`` (optical camera-to-world)
    camera: str = "fpv"
    #: depth image name (``image/<depth_image>``)
    depth_image: str = "depth"
    #: label image name (``image/<labels_image>``)
    labels_image: str = "labels"
    #: horizontal field of view [deg]
    hfov_deg: float = 90.0
    #: label -> group index or group name (labels not listed give no row)
    label_groups: Mapping[int, int | str] = field(default_factory=lambda: {1: 0})
    #: clearance [m]: ``h = d - d_safe``
    d_safe: float = 1.0
    #: percentile of a label's ranges taken as its distance
    percentile: float = 5.0
    #: (width, height) fractions of the central region of interest
    roi_fraction: tuple[float, float] = (0.5, 0.5)
    #: valid raw depth values [m]
    min_depth: float = 0.05
    max_depth: float = 100.0
    #: fewest valid ROI pixels for a row
    min_pixels: int = 20
    #: "planar" (z-depth, AirSim DepthPlanar, MuJoCo) or "perspective" (range)
    depth_convention: str = "planar"
    #: largest |pose stamp - image stamp| accepted [s]
    pose_tolerance_s: float = 0.02
    #: no complete frame for this long: no rows, TRIPPED [s]
    image_stale_s: float = 0.5
    #: world frame of the camera pose and the rows
    frame_id: str = "world"

    def __post_init__(self) -> None:
        for name in ("camera", "depth_image", "labels_image"):
            _check_name(name, getattr(self, name))
        if not isinstance(self.label_groups, Mapping) or not self.label_groups:
            raise ValidationError("label_groups", f"expected a table label -> group, such as "
                                                  f"{{ 1 = \"tree\" }}, got {self.label_groups!r}")
        groups: dict[int, int | str] = {}
        for label, group in self.label_groups.items():
            try:
                key = int(label)
            except (TypeError, ValueError):
                raise ValidationError("label_groups", f"label {label!r} is not an integer") \
                    from None
            if isinstance(group, bool) or not isinstance(group, (int, str)):
                raise ValidationError("label_groups", f"label {label}: expected a group index "
                                                      f"or name, got {group!r}")
            groups[key] = group
        object.__setattr__(self, "label_groups", groups)
        object.__setattr__(self, "roi_fraction", tuple(self.roi_fraction))
        from lfh_casadi.checks import require_positive

        require_positive(self, "hfov_deg", "pose_tolerance_s", "image_stale_s")
        if not self.hfov_deg < 180.0:
            raise ValidationError("hfov_deg", f"must be in (0, 180) degrees, got {self.hfov_deg}")
        self.source_settings(None)  # the FPV settings are checked here, naming their field

    def source_settings(self, group_names: Sequence[str] | None) -> FpvSettings:
        """Return the :class:`FpvSettings` (group names resolved against ``group_names``).

        Raises
        ------
        ValidationError
            A group name that ``group_names`` lacks (``None``: names map to 0,
            only to check the other settings).
        """
        resolved = {}
        for label, group in self.label_groups.items():
            if isinstance(group, str):
                if group_names is None:
                    group = 0
                elif group in group_names:
                    group = list(group_names).index(group)
                else:
                    raise ValidationError("label_groups", f"label {label}: group {group!r} is "
                                                          f"not in the rig's [gains] "
                                                          f"{list(group_names)}")
            resolved[label] = group
        return FpvSettings(resolved, self.d_safe, self.percentile, self.roi_fraction,
                           self.min_depth, self.max_depth, self.min_pixels,
                           self.depth_convention)  # type: ignore[arg-type]

    @classmethod
    def from_mapping(cls, table: dict[str, Any]) -> FpvNodeSettings:
        """Read the settings from a TOML table; unknown keys raise naming them."""
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(table) - known)
        if unknown:
            raise ValidationError(f"fpv.{unknown[0]}", f"unknown setting; expected one of "
                                                       f"{sorted(known)}")
        try:
            return cls(**table)
        except ValidationError as exc:
            if exc.field.startswith("fpv."):
                raise
            raise ValidationError(f"fpv.{exc.field}", str(exc).split(": ", 1)[-1]) from None


def depth_array(img: M.Image) -> np.ndarray:
    """Depth [m] of a depth image (``32FC1`` metres or ``16UC1``/``mono16`` millimetres)."""
    if img.encoding == "32FC1":
        return img.to_array()
    if img.encoding in ("16UC1", "mono16"):
        mm = img.to_array().astype(np.float32)
        mm[mm == 0] = np.nan  # 0 = no return in the ROS convention
        return mm / 1000.0
    raise ValidationError("depth", f"encoding {img.encoding!r}: expected 32FC1 [m] or 16UC1 "
                                   f"[mm]")


def labels_array(img: M.Image) -> np.ndarray:
    """Integer labels of a label image (``mono8``, ``8UC1``, ``16UC1``, ``mono16``)."""
    if img.encoding not in LABEL_ENCODINGS:
        raise ValidationError("labels", f"encoding {img.encoding!r}: expected one of "
                                        f"{LABEL_ENCODINGS} (integer labels)")
    return img.to_array()


def camera_pose(msg: M.Pose) -> RigidPose:
    """Return the optical camera-to-world pose of a ``pose/<camera>`` message."""
    return RigidPose(quaternion_to_matrix(msg.quat_xyzw, "xyzw"),
                     np.asarray(msg.pos_m, dtype=float))


class FpvConstraintNode(Node):
    """Depth + labels + camera pose -> ``constraints`` (see the module docstring).

    Parameters
    ----------
    keys
        The robot's keys.
    settings
        Camera, images, FPV settings, timeouts.
    group_names
        The rig's group names (``[gains]`` order), to resolve named groups.
    bus
        Session settings.
    name
        Node name (``status/<name>``).
    """

    def __init__(self, keys: Keys, settings: FpvNodeSettings = FpvNodeSettings(),
                 group_names: Sequence[str] | None = None, bus: BusSettings | None = None,
                 name: str = "fpv") -> None:
        super().__init__(name, keys, bus, period_s=0.05)
        self.settings = settings
        self.fpv_settings = settings.source_settings(group_names)
        self._source: FpvConstraintSource | None = None
        self._lock = threading.Lock()
        self._busy = threading.Lock()  # one frame at a time, on whichever thread completed it
        self._depth: OrderedDict[int, M.Image] = OrderedDict()
        self._labels: OrderedDict[int, M.Image] = OrderedDict()
        self._poses: deque[M.Pose] = deque(maxlen=256)
        self._last_stamp = -1
        self._rx = {"depth": -math.inf, "labels": -math.inf, "pose": -math.inf}
        self._last_rows_t = -math.inf
        self._garbage: tuple[float, str] | None = None
        self.rates = {k: RateMeter() for k in ("constraints", "depth", "labels", "pose")}
        #: seconds per frame: decode, detect (last 4096)
        self.update_times_s: deque[float] = deque(maxlen=4096)
        self.published = 0
        self.last_rows: M.ConstraintArray | None = None

    def _declare(self, session: Any) -> None:
        s = self.settings
        self._pub = session.declare_publisher(self.keys.constraints.key)
        self.subscribe(self.keys.image(s.depth_image).key, self._on_depth, "depth")
        self.subscribe(self.keys.image(s.labels_image).key, self._on_labels, "labels")
        self.subscribe(self.keys.pose(s.camera).key, self._on_pose, "pose")

    # ------------------------------------------------------------ callbacks

    def _store(self, sample: Any, table: OrderedDict[int, M.Image], what: str) -> None:
        msg = self.decoder.decode(sample.key_expr, sample.payload)
        if msg is None:
            return
        with self._lock:
            table[msg.stamp_ns] = msg
            while len(table) > 4:
                table.popitem(last=False)
            self._rx[what] = time.monotonic()
            self.rates[what].tick()
        self._process()

    def _on_depth(self, sample: Any) -> None:
        self._store(sample, self._depth, "depth")

    def _on_labels(self, sample: Any) -> None:
        self._store(sample, self._labels, "labels")

    def _on_pose(self, sample: Any) -> None:
        msg = self.decode_in_frame(sample, self.settings.frame_id, "pose")
        if msg is not None:
            with self._lock:
                self._poses.append(msg)
                self._rx["pose"] = time.monotonic()
                self.rates["pose"].tick()
                pending = bool(self._depth) and bool(self._labels)
            if pending:
                self._process()

    # ------------------------------------------------------------ frames

    def _pose_near(self, stamp_ns: int) -> M.Pose | None:
        tol = self.settings.pose_tolerance_s * 1e9
        best = min(self._poses, key=lambda p: abs(p.stamp_ns - stamp_ns), default=None)
        return best if best is not None and abs(best.stamp_ns - stamp_ns) <= tol else None

    def _take_frame(self) -> tuple[int, M.Image, M.Image, M.Pose] | None:
        """Return the newest complete frame not processed yet (older ones are dropped)."""
        with self._lock:
            stamps = sorted(set(self._depth) & set(self._labels), reverse=True)
            for i, stamp in enumerate(stamps):
                if stamp <= self._last_stamp:
                    self.counters.add("dropped/frame/old")
                    self._depth.pop(stamp, None)
                    self._labels.pop(stamp, None)
                    continue
                pose = self._pose_near(stamp)
                if pose is None:
                    continue  # its pose may still come; a newer complete frame supersedes it
                for old in stamps[i + 1:]:
                    if old > self._last_stamp:
                        self.counters.add("dropped/frame/no_pose")
                    self._depth.pop(old, None)
                    self._labels.pop(old, None)
                self._last_stamp = stamp
                return stamp, self._depth.pop(stamp), self._labels.pop(stamp), pose
        return None

    def rows_of(self, depth_img: M.Image, labels_img: M.Image,
                pose: M.Pose) -> Any:
        """Rows of one frame (a :class:`~lfh_casadi.constraints.rows.ConstraintSet`).

        Raises
        ------
        ValidationError
            The images or the pose cannot make a frame (encoding, sizes, dtype).
        """
        depth = depth_array(depth_img)
        labels = labels_array(labels_img)
        if depth.shape != labels.shape:
            raise ValidationError("labels", f"image is {labels.shape[1]}x{labels.shape[0]}, "
                                            f"the depth {depth.shape[1]}x{depth.shape[0]}: "
                                            f"they must be aligned pixel for pixel")
        h, w = depth.shape
        src = self._source
        if src is None or (src.intrinsics.width, src.intrinsics.height) != (w, h):
            k = CameraIntrinsics.from_fov(w, h, self.settings.hfov_deg)
            src = self._source = FpvConstraintSource(k, self.fpv_settings)
        return src.constraints(depth, labels, camera_pose(pose))

    def _periodic(self, now: float) -> None:
        self._process()

    def _process(self) -> None:
        """Turn the newest complete frame into rows, on the thread whose message completed it."""
        if not self._busy.acquire(blocking=False):
            return  # another thread is on a frame; it takes the newest when done
        try:
            while (frame := self._take_frame()) is not None:
                self._publish(*frame)
        finally:
            self._busy.release()

    def _publish(self, stamp: int, depth_img: M.Image, labels_img: M.Image,
                 pose: M.Pose) -> None:
        t0 = time.perf_counter()
        try:
            rows = self.rows_of(depth_img, labels_img, pose)
        except (ValidationError, ValueError) as exc:
            with self._lock:
                self._garbage = (time.monotonic(), str(exc))
            self.fault("dropped/frame/garbage", str(exc))
            return
        self.update_times_s.append(time.perf_counter() - t0)
        msg = M.ConstraintArray(rows, stamp, self.settings.frame_id)
        self._pub.put(M.encode(msg))
        with self._lock:
            self._last_rows_t = time.monotonic()
            self.last_rows = msg
            self.published += 1
            self.rates["constraints"].tick()

    def health(self) -> tuple[dict[str, float], int, str]:
        """Rates; TRIPPED without fresh frames (naming what is missing), WARN on garbage."""
        s = self.settings
        now = time.monotonic()
        with self._lock:
            rates = {f"{k}_hz": r.rate(now) for k, r in self.rates.items()}
            rows_age = now - self._last_rows_t
            ages = {k: now - t for k, t in self._rx.items()}
            garbage = self._garbage
            m = self.last_rows.constraints.m if self.last_rows is not None else 0
        recent_garbage = garbage is not None and now - garbage[0] < max(2.0, s.image_stale_s)
        if rows_age > s.image_stale_s:
            keys = {"depth": f"image/{s.depth_image}", "labels": f"image/{s.labels_image}",
                    "pose": f"pose/{s.camera}"}
            missing = [keys[k] for k, a in ages.items() if a > s.image_stale_s]
            why = (f"nothing on {', '.join(missing)}" if missing else
                   f"frames dropped: {garbage[1]}" if recent_garbage and garbage else
                   "no camera pose within pose_tolerance_s of the images' stamps")
            return rates, M.WATCHDOG_TRIPPED, f"no fresh frame for {s.image_stale_s:g} s " \
                                              f"({why}): no rows published"
        if recent_garbage and garbage is not None:
            return rates, M.WATCHDOG_WARN, f"frame dropped: {garbage[1]}"
        return rates, M.WATCHDOG_OK, f"{m} rows from camera {s.camera}"
