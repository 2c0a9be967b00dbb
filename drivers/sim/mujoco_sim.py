"""The MuJoCo drone simulator: one world, one drone, an FPV camera and a safety source.

:class:`MujocoDroneSim` implements :class:`drivers.sim.base.DroneSim`.  The
drone is MuJoCo physics (see :meth:`drivers.sim.world.WorldSpec.to_mjcf`:
velocity actuators plus joint damping give ``a = (x_vd - x_v) / tau_v -
drag * x_v``), integrated with ``physics_substeps`` MuJoCo steps per control
step of ``dt``.  Its nose follows the direction of flight (yaw rate
proportional to the heading error of the horizontal velocity), so the FPV
camera looks where the drone goes.

Safety sources (``source``):

* ``"fpv"``: every ``camera_every`` steps the camera renders depth and
  instance labels in one pass and :class:`lfh_casadi.constraints.fpv.FpvConstraintSource`
  turns them into one row per visible obstacle (``H = 0``, group = the
  obstacle's group).  Between frames the rows are held with the first-order
  motion correction the FPV model assumes (``n`` locally constant):
  ``h = h_frame + n . (x_p - x_p_frame)``.
* ``"sdf"``: :class:`lfh_casadi.constraints.sdf.SdfScene` grids built from the same
  primitives give one row per obstacle within the activation distance, at
  every step.

With ``detect=False`` (what the simulator node runs: ``lfh run sim`` with
``mujoco-fpv``) the simulator computes no rows at all: it renders when
:meth:`~MujocoDroneSim.render` is called and reports the optical camera pose
(:meth:`~MujocoDroneSim.camera_pose`, camera :attr:`~MujocoDroneSim.camera_name`),
and the FPV node (``lfh run fpv``, :mod:`bridge.nodes.fpv_constraints`) turns
the published images and pose into rows; :meth:`~MujocoDroneSim.fpv_node_table`
gives that node's settings for this world. The in-process
scenarios (``lfh demo``) keep ``detect=True``.

A failing camera does not stop the drone: :meth:`MujocoDroneSim.step` always
advances the physics; a frame it cannot render is counted
(``camera_failures``) and, until a frame renders again, :meth:`constraints`
of the ``"fpv"`` source raises the :class:`~drivers.errors.RenderError`
(rows of an older frame would pass for current ones).  The renderer works
from any thread (see :mod:`drivers.sim.render`), so the simulator may be
built and reset in one thread and stepped in another (one at a time).

Speed (96x72, 2 shared CPU cores under load, Mesa swrast; ``scripts/bench_sim.py``
measures it): a depth+label frame takes about 10 ms (about 100 frames/s, 4x a
25 Hz camera); the whole FPV haptic loop (operator, rows, QP, physics, a
frame every other 50 Hz step) runs about 3x faster than real time, the SDF
loop about 15x.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Literal

import numpy as np

from drivers.errors import RenderError
from drivers.sim.base import SimState
from drivers.sim.render import CameraRenderer, import_mujoco
from drivers.sim.world import DRONE_GEOM_GROUP, CameraSpec, WorldSpec
from lfh_casadi.constraints.fpv import (
    CameraIntrinsics,
    FpvConstraintSource,
    FpvDetections,
    FpvSettings,
)
from lfh_casadi.constraints.rigid import RigidPose
from lfh_casadi.constraints.rows import ConstraintSet
from lfh_casadi.constraints.sdf import SdfSceneSettings
from lfh_casadi.errors import ValidationError
from lfh_casadi.scripted.operator import VelocityTracking

Source = Literal["fpv", "sdf"]

#: optical camera frame (x right, y down, z forward) in MuJoCo's camera frame
#: (x right, y up, -z forward)
_R_MJCAM_OPTICAL = np.diag([1.0, -1.0, -1.0])


@dataclass(frozen=True)
class SafetySettings:
    """How both safety sources produce rows (shared so the scenarios compare)."""

    #: required clearance [m]: ``h = distance - d_safe``
    d_safe: float = 0.4
    #: SDF rows while ``sdf <= activation_distance``; FPV rows for pixels with
    #: depth ``<= d_safe + activation_distance`` [m]
    activation_distance: float = 2.5
    #: FPV: percentile of a label's ranges taken as its distance
    fpv_percentile: float = 5.0
    #: FPV: (width, height) fractions of the central region of interest
    fpv_roi: tuple[float, float] = (0.7, 0.7)
    #: FPV: fewest valid ROI pixels for a row
    fpv_min_pixels: int = 8
    #: SDF: grid spacing [m] (coarsened for large obstacles)
    sdf_spacing: float = 0.05


@dataclass(frozen=True)
class SimSettings:
    """Time steps, camera and dynamics of the simulator."""

    #: control step [s]
    dt: float = 0.01
    #: MuJoCo steps per control step
    physics_substeps: int = 5
    #: the camera renders a frame every this many steps (25 Hz at dt = 0.01)
    camera_every: int = 4
    #: the FPV camera
    camera: CameraSpec = field(default_factory=CameraSpec)
    #: the drone's velocity loop
    dynamics: VelocityTracking = field(default_factory=VelocityTracking)
    #: yaw rate per heading error [1/s]
    yaw_gain: float = 4.0
    #: largest yaw rate [rad/s]
    max_yaw_rate: float = 2.5
    #: below this horizontal speed the heading is held [m/s]
    heading_min_speed: float = 0.3
    #: standard deviation of the seeded start offset [m]
    start_jitter: float = 0.05

    def __post_init__(self) -> None:
        if not self.dt > 0 or self.physics_substeps < 1 or self.camera_every < 1:
            raise ValidationError("dt", "need dt > 0, physics_substeps >= 1, camera_every >= 1")

    @property
    def camera_rate_hz(self) -> float:
        """Frames per simulated second."""
        return 1.0 / (self.dt * self.camera_every)


def _wrap(a: float) -> float:
    return (a + math.pi) % (2 * math.pi) - math.pi


class MujocoDroneSim:
    """A :class:`~drivers.sim.base.DroneSim` in MuJoCo (see the module docstring).

    Parameters
    ----------
    world
        Obstacles, groups and the waypoint loop (the start is ``waypoints[0]``).
    source
        ``"fpv"`` or ``"sdf"``: which safety representation :meth:`constraints` reports.
    settings, safety
        Simulation and safety settings.
    detect
        ``"fpv"`` source: detect rows from every ``camera_every``-th frame here
        (``True``), or leave them to the FPV node (``False``: :meth:`constraints`
        refuses, :attr:`computes_rows` is ``False``).
    """

    #: the camera :meth:`camera_pose` describes (``pose/<camera_name>`` on the bus)
    camera_name = "fpv"

    def __init__(self, world: WorldSpec, source: Source = "fpv",
                 settings: SimSettings = SimSettings(),
                 safety: SafetySettings = SafetySettings(), detect: bool = True) -> None:
        if source not in ("fpv", "sdf"):
            raise ValidationError("source", f"expected 'fpv' or 'sdf', got {source!r}")
        self._mj = mj = import_mujoco()
        self.world, self.source, self.settings, self.safety = world, source, settings, safety
        #: whether :meth:`constraints` gives rows (``False``: the FPV node computes them)
        self.computes_rows = source == "sdf" or bool(detect)
        self.dt = float(settings.dt)
        xml = world.to_mjcf(settings.camera, settings.dynamics,
                            settings.dt / settings.physics_substeps)
        self.model = mj.MjModel.from_xml_string(xml)
        self.data = mj.MjData(self.model)
        cam = settings.camera
        self._renderer: CameraRenderer | None = None
        self.intrinsics = CameraIntrinsics.from_fov(cam.width, cam.height, cam.hfov_deg)
        # geom id -> obstacle index (-1: ground, drone) and obstacle index -> group
        self.geom_obstacle = np.full(self.model.ngeom, -1, dtype=np.int32)
        for k, ob in enumerate(world.obstacles):
            self.geom_obstacle[mj.mj_name2id(self.model, mj.mjtObj.mjOBJ_GEOM, ob.name)] = k
        self.obstacle_group = world.obstacle_groups.astype(np.int32)
        self._fpv = FpvConstraintSource(self.intrinsics, self.fpv_settings())
        self._sdf = world.sdf_scene(SdfSceneSettings(safety.d_safe, safety.activation_distance),
                                    safety.sdf_spacing) if source == "sdf" else None
        self._cam_id = mj.mj_name2id(self.model, mj.mjtObj.mjOBJ_CAMERA, "fpv")
        self._steps = 0
        self._frame: dict[str, np.ndarray] | None = None
        self._detections: FpvDetections | None = None
        self._frame_x_p = np.zeros(3)
        #: number of depth+label frames rendered since construction
        self.frames_rendered = 0
        #: number of frames that failed to render (``step``/``reset``) since construction
        self.camera_failures = 0
        #: why the latest frame failed to render (``None`` once one renders again)
        self.camera_error: RenderError | None = None

    # ------------------------------------------------------------------ state
    @property
    def renderer(self) -> CameraRenderer:
        """The FPV camera renderer (created on first use)."""
        if self._renderer is None:
            cam = self.settings.camera
            self._renderer = CameraRenderer(self.model, "fpv", cam.width, cam.height,
                                            hidden_geom_groups=(DRONE_GEOM_GROUP,))
        return self._renderer

    def state(self) -> SimState:
        """Return the current state."""
        q, v = self.data.qpos, self.data.qvel
        yaw = float(q[3])
        c, s = math.cos(yaw), math.sin(yaw)
        r = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
        return SimState(self._steps * self.dt, q[:3].copy(), v[:3].copy(), r)

    def camera_pose(self) -> RigidPose:
        """Optical camera-to-world pose (``R_WC`` for :mod:`lfh_casadi.constraints.fpv`)."""
        r = self.data.cam_xmat[self._cam_id].reshape(3, 3) @ _R_MJCAM_OPTICAL
        return RigidPose(r, self.data.cam_xpos[self._cam_id].copy())

    def fpv_settings(self) -> FpvSettings:
        """Return the FPV settings of this world's ``instances`` images (label = obstacle index)."""
        safety = self.safety
        return FpvSettings(
            label_groups={k: int(g) for k, g in enumerate(self.obstacle_group)},
            d_safe=safety.d_safe, percentile=safety.fpv_percentile, roi_fraction=safety.fpv_roi,
            min_pixels=safety.fpv_min_pixels, max_depth=safety.d_safe + safety.activation_distance,
            depth_convention="planar")

    def fpv_node_table(self) -> dict[str, object]:
        """Return the ``[fpv]`` table of a rig whose FPV node reads this simulator's images.

        Its rows equal those :meth:`constraints` detects in-process (same
        images, same settings): labels are the ``instances`` image, each
        obstacle index mapped to its group.
        """
        f = self.fpv_settings()
        return {"camera": self.camera_name, "depth_image": "depth", "labels_image": "instances",
                "hfov_deg": float(self.settings.camera.hfov_deg),
                "label_groups": {str(k): self.world.group_names[g]
                                 for k, g in f.label_groups.items()},
                "d_safe": f.d_safe, "percentile": f.percentile,
                "roi_fraction": list(f.roi_fraction), "min_pixels": f.min_pixels,
                "max_depth": f.max_depth, "depth_convention": f.depth_convention}

    def reset(self, seed: int = 0) -> SimState:
        """Drone at ``waypoints[0]`` (plus a seeded offset), at rest, facing ``waypoints[1]``."""
        mj = self._mj
        mj.mj_resetData(self.model, self.data)
        rng = np.random.default_rng(seed)
        wp = self.world.waypoints
        p0 = wp[0] + rng.normal(scale=self.settings.start_jitter, size=3)
        head = wp[1] - wp[0]
        self.data.qpos[:3] = p0
        self.data.qpos[3] = math.atan2(head[1], head[0])
        self.data.qvel[:] = 0.0
        self.data.ctrl[:] = 0.0
        self._steps = 0
        mj.mj_forward(self.model, self.data)
        self._frame = None
        self._detections = None
        self.camera_error = None
        if self.source == "fpv" and self.computes_rows:
            self._capture()
        return self.state()

    def step(self, x_vd_m_s: np.ndarray) -> SimState:
        """Execute the commanded velocity (3,) [m/s] for ``dt`` seconds."""
        cmd = np.asarray(x_vd_m_s, dtype=float).reshape(-1)
        if cmd.shape != (3,) or not np.all(np.isfinite(cmd)):
            raise ValidationError("x_vd_m_s",
                                  f"expected 3 finite velocities [m/s], got {x_vd_m_s!r}")
        s = self.settings
        d = self.data
        d.ctrl[:3] = cmd
        v = d.qvel[:2]
        if math.hypot(v[0], v[1]) > s.heading_min_speed:
            err = _wrap(math.atan2(v[1], v[0]) - float(d.qpos[3]))
            d.ctrl[3] = max(-s.max_yaw_rate, min(s.max_yaw_rate, s.yaw_gain * err))
        else:
            d.ctrl[3] = 0.0
        for _ in range(s.physics_substeps):
            self._mj.mj_step(self.model, d)
        self._steps += 1
        self._frame = None
        if self.source == "fpv" and self.computes_rows and self._steps % s.camera_every == 0:
            self._capture()
        return self.state()

    # -------------------------------------------------------------- sensing
    def _capture(self) -> None:
        """Render a depth+label frame and detect its rows; a failure is counted, not raised."""
        try:
            depth, geoms = self.renderer.depth_and_geoms(self.data)
        except RenderError as exc:
            self.camera_failures += 1
            self.camera_error = exc
            return
        self.camera_error = None
        self.frames_rendered += 1
        instances = np.where(geoms >= 0, self.geom_obstacle[np.maximum(geoms, 0)], -1)
        self._detections = self._fpv.detect(depth, instances, self.camera_pose())
        self._frame_x_p = self.data.qpos[:3].copy()
        self._frame = {"depth": depth, "instances": instances}

    @property
    def detections(self) -> FpvDetections | None:
        """The FPV detections of the latest frame (``"fpv"`` source), with their pixels."""
        return self._detections

    def constraints(self) -> ConstraintSet:
        """Rows of the safety source at the current state (see the module docstring).

        Raises
        ------
        RenderError
            ``"fpv"`` source: the latest frame failed to render.
        ValidationError
            ``detect=False``: the FPV node computes the rows.
        """
        x_p = self.data.qpos[:3]
        if not self.computes_rows:
            raise ValidationError("detect", "this simulator computes no rows (detect=False): "
                                            "run the FPV node (lfh run fpv) on its images")
        if self.source == "sdf":
            assert self._sdf is not None
            return self._sdf.constraints(x_p.copy())
        if self.camera_error is not None:
            raise RenderError(f"no FPV rows: the latest frame failed to render "
                              f"({self.camera_error})", self.camera_error.thread) \
                from self.camera_error
        det = self._detections
        if det is None or det.constraints.m == 0:
            return ConstraintSet.empty(3)
        rows = det.constraints
        h = rows.h + rows.grad @ (x_p - self._frame_x_p)
        return ConstraintSet(h, rows.grad, rows.hess, rows.group)

    def render(self) -> dict[str, np.ndarray]:
        """Camera images now: ``rgb``, ``depth`` [m], ``labels`` (groups), ``instances``.

        ``instances`` are obstacle indices (``-1``: none).

        Raises
        ------
        RenderError
            If the camera cannot render (the state and the physics are unaffected).
        """
        renderer = self.renderer
        with renderer.current():              # one bind for both passes
            if self._frame is None:
                depth, geoms = renderer.depth_and_geoms(self.data)
                instances = np.where(geoms >= 0, self.geom_obstacle[np.maximum(geoms, 0)], -1)
                self._frame = {"depth": depth, "instances": instances}
            rgb = renderer.rgb(self.data)
        inst = self._frame["instances"]
        labels = np.where(inst >= 0, self.obstacle_group[np.maximum(inst, 0)], -1).astype(np.int32)
        return {"rgb": rgb, "depth": self._frame["depth"],
                "labels": labels, "instances": inst.astype(np.int32)}

    def close(self) -> None:
        """Free the renderer."""
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None

    def __enter__(self) -> "MujocoDroneSim":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
