"""The simulator's world description: labelled obstacles, a waypoint loop, a camera.

One :class:`WorldSpec` drives both safety representations: the MuJoCo scene
that the FPV camera renders (:meth:`WorldSpec.to_mjcf`) and the SDF grids of
the SDF scenario (:meth:`WorldSpec.sdf_scene`) come from the same primitives
and poses.  This module does not import MuJoCo (the XML is a string).

Obstacle geometry: an :class:`ObstacleSpec` holds a
:mod:`lfh_casadi.constraints.primitives` shape in the obstacle's own frame (``Sphere``,
``Box`` or a finite vertical ``Cylinder``) and an obstacle-to-world
:class:`~lfh_casadi.constraints.rigid.RigidPose`; MuJoCo gets the same shape as a geom
(cylinders and spheres are tessellated by the renderer: the rendered surface
lies inside the true one by at most ``r (1 - cos(pi / numslices))``, 0.3 %
of the radius with the 64 slices used here).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from xml.sax.saxutils import quoteattr

import numpy as np

from drivers.frames import matrix_to_quat_xyzw, xyzw_to_wxyz
from lfh_casadi.constraints.primitives import Box, Cylinder, Sphere
from lfh_casadi.constraints.rigid import RigidPose
from lfh_casadi.constraints.sdf import SdfGrid, SdfObstacle, SdfScene, SdfSceneSettings
from lfh_casadi.errors import ValidationError
from lfh_casadi.scripted.operator import VelocityTracking

Shape = Sphere | Box | Cylinder

#: Display colour (RGBA) of each known group.
GROUP_RGBA: dict[str, tuple[float, float, float, float]] = {
    "person": (0.93, 0.55, 0.15, 1.0),
    "car": (0.20, 0.40, 0.85, 1.0),
    "tree": (0.20, 0.60, 0.25, 1.0),
    "building": (0.60, 0.55, 0.50, 1.0),
}

#: Geom group of the drone's own body, hidden from the FPV camera.
DRONE_GEOM_GROUP = 5

#: Largest number of SDF nodes per obstacle grid (the spacing grows to stay below).
SDF_MAX_NODES = 150_000


@dataclass(frozen=True)
class ObstacleSpec:
    """One labelled obstacle.

    Attributes
    ----------
    name
        Unique name (also the MuJoCo geom name).
    group
        Semantic group name (must be one of the world's ``group_names``).
    shape
        Primitive in the obstacle's own frame; a ``Cylinder`` needs a finite
        ``half_height``.
    pose
        Obstacle-to-world pose.
    """

    name: str
    group: str
    shape: Shape
    pose: RigidPose = field(default_factory=RigidPose.identity)

    def __post_init__(self) -> None:
        if not isinstance(self.name, str) or not self.name or not self.name.isidentifier():
            raise ValidationError("name", f"expected an identifier-like string, got {self.name!r}")
        if not isinstance(self.shape, (Sphere, Box, Cylinder)) or len(self.shape.center) != 3:
            raise ValidationError(
                "shape", f"obstacle {self.name!r}: expected a 3-D Sphere, Box or Cylinder, got "
                f"{self.shape!r}")
        if isinstance(self.shape, Cylinder) and not math.isfinite(self.shape.half_height):
            raise ValidationError(
                "shape", f"obstacle {self.name!r}: a Cylinder needs a finite half_height")
        if not isinstance(self.pose, RigidPose) or self.pose.d != 3:
            raise ValidationError("pose", f"obstacle {self.name!r}: expected a 3-D RigidPose")

    def distance(self, p_world: np.ndarray) -> np.ndarray:
        """(n,) exact signed distance [m] of world points (n, 3) to the obstacle."""
        return self.shape.distance(self.pose.to_local(np.atleast_2d(p_world)))[0]

    def footprint(self) -> dict:
        """Top-view outline: ``{"kind": "circle", "xy", "r"}`` or ``{"kind": "polygon", "xy"}``."""
        c = self.pose.to_world(np.asarray(self.shape.center, dtype=float))
        if isinstance(self.shape, Box):
            hx, hy, _ = self.shape.half
            corners = np.array([[-hx, -hy, 0], [hx, -hy, 0], [hx, hy, 0], [-hx, hy, 0]])
            local = corners + np.asarray(self.shape.center, dtype=float)
            return {"kind": "polygon", "xy": self.pose.to_world(local)[:, :2]}
        return {"kind": "circle", "xy": c[:2], "r": float(self.shape.radius)}


@dataclass(frozen=True)
class CameraSpec:
    """The FPV camera, rigidly mounted at the drone's centre looking along body x."""

    #: image width [pixel]
    width: int = 96
    #: image height [pixel]
    height: int = 72
    #: horizontal field of view [deg]
    hfov_deg: float = 90.0

    def __post_init__(self) -> None:
        if self.width < 8 or self.height < 8:
            raise ValidationError("width", f"images of at least 8x8 pixels, got "
                                           f"{self.width}x{self.height}")
        if not 10 <= self.hfov_deg <= 150:
            raise ValidationError("hfov_deg",
                                  f"must be in [10, 150] degrees, got {self.hfov_deg!r}")

    @property
    def fovy_deg(self) -> float:
        """Vertical field of view [deg] (square pixels)."""
        return math.degrees(2 * math.atan(self.height / self.width
                                          * math.tan(math.radians(self.hfov_deg) / 2)))


def _fmt(v) -> str:
    return " ".join(f"{float(x):.9g}" for x in np.atleast_1d(v))


def _quat_wxyz(r: np.ndarray) -> np.ndarray:
    """Return the unit quaternion (w, x, y, z) of a rotation matrix (MJCF's order)."""
    return xyzw_to_wxyz(matrix_to_quat_xyzw(r))


@dataclass(frozen=True, eq=False)   # array field: identity equality
class WorldSpec:
    """Labelled obstacles, their groups and the operator's waypoint loop.

    Attributes
    ----------
    obstacles
        The obstacles (unique names).
    group_names
        Constraint groups, in gain order; every obstacle's ``group`` is one.
    waypoints
        (n, 3) waypoint loop [m]; the flight starts at ``waypoints[0]``.
    extent
        Size of the world [m] (sets the renderer's clipping planes).
    """

    obstacles: tuple[ObstacleSpec, ...]
    group_names: tuple[str, ...]
    waypoints: np.ndarray
    extent: float = 30.0

    def __post_init__(self) -> None:
        names = [o.name for o in self.obstacles]
        if len(set(names)) != len(names):
            raise ValidationError("obstacles", f"names must be unique, got {names}")
        if "drone" in names or "ground" in names:
            raise ValidationError("obstacles", "the names 'drone' and 'ground' are reserved")
        for o in self.obstacles:
            if o.group not in self.group_names:
                raise ValidationError(
                    "group", f"obstacle {o.name!r} has group {o.group!r}, not one of "
                    f"{list(self.group_names)}")
        wp = np.asarray(self.waypoints, dtype=float)
        if wp.ndim != 2 or wp.shape[1] != 3 or wp.shape[0] < 2:
            raise ValidationError("waypoints", f"expected shape (n >= 2, 3), got {wp.shape}")
        object.__setattr__(self, "waypoints", wp)

    def group_of(self, obstacle: ObstacleSpec) -> int:
        """Group index of an obstacle."""
        return self.group_names.index(obstacle.group)

    @property
    def obstacle_groups(self) -> np.ndarray:
        """(n_obstacles,) group index of each obstacle."""
        return np.array([self.group_of(o) for o in self.obstacles], dtype=np.int64)

    def clearance(self, p_world: np.ndarray) -> np.ndarray:
        """(n, n_obstacles) exact signed distances of world points to every obstacle [m]."""
        p = np.atleast_2d(np.asarray(p_world, dtype=float))
        return np.stack([o.distance(p) for o in self.obstacles], axis=1)

    # ------------------------------------------------------------------ MuJoCo
    def to_mjcf(self, camera: CameraSpec = CameraSpec(),
                dynamics: VelocityTracking = VelocityTracking(), timestep: float = 0.002,
                yaw_time_constant: float = 0.1) -> str:
        """Return the MuJoCo model (MJCF XML string) of the world, the drone and its camera.

        The drone is a unit point mass on three slide joints and a yaw hinge,
        gravity off (thrust is assumed to carry the weight).  A velocity
        actuator per translational joint (``kv = 1 / tau_v``) and joint
        damping ``drag`` give exactly :class:`~lfh_casadi.scripted.operator.VelocityTracking`:
        ``a = (x_vd - x_v) / tau_v - drag * x_v``.  The yaw hinge has a
        velocity actuator with time constant ``yaw_time_constant``.  The
        drone does not collide (contype 0): the force only advises, the
        clearance is measured, not enforced.
        """
        ext = float(self.extent)
        lines = [
            '<mujoco model="lfh_world">',
            f'  <option timestep="{timestep:.9g}" gravity="0 0 0" integrator="implicitfast"/>',
            f'  <statistic extent="{ext:.9g}" center="0 0 1"/>',
            "  <visual>",
            f'    <global offwidth="{max(640, camera.width)}" '
            f'offheight="{max(480, camera.height)}"/>',
            '    <quality shadowsize="0" offsamples="0" numslices="64" numstacks="32"/>',
            # clipping planes relative to the extent: near 5 cm, far 4 x extent
            f'    <map znear="{0.05 / ext:.9g}" zfar="4"/>',
            '    <headlight ambient="0.4 0.4 0.4" diffuse="0.6 0.6 0.6"/>',
            "  </visual>",
            "  <asset>",
            '    <texture name="grid" type="2d" builtin="checker" rgb1=".62 .64 .6" '
            'rgb2=".55 .57 .53" width="256" height="256"/>',
            '    <material name="ground" texture="grid" texrepeat="20 20"/>',
            '    <texture name="sky" type="skybox" builtin="gradient" rgb1=".55 .7 .9" '
            'rgb2=".95 .95 1" width="64" height="64"/>',
            "  </asset>",
            "  <worldbody>",
            '    <light pos="0 0 20" dir="0 0 -1" castshadow="false" diffuse=".5 .5 .5"/>',
            f'    <geom name="ground" type="plane" size="{ext:.9g} {ext:.9g} 0.1" '
            'material="ground" '
            'contype="0" conaffinity="0"/>',
        ]
        for o in self.obstacles:
            s = o.shape
            pos = o.pose.to_world(np.asarray(s.center, dtype=float))
            quat = _quat_wxyz(o.pose.rotation)
            if isinstance(s, Sphere):
                kind, size = "sphere", [s.radius]
            elif isinstance(s, Box):
                kind, size = "box", list(s.half)
            else:
                kind, size = "cylinder", [s.radius, s.half_height]
            rgba = GROUP_RGBA.get(o.group, (0.7, 0.3, 0.7, 1.0))
            lines.append(
                f'    <geom name={quoteattr(o.name)} type="{kind}" size="{_fmt(size)}" '
                f'pos="{_fmt(pos)}" quat="{_fmt(quat)}" rgba="{_fmt(rgba)}" '
                'contype="0" conaffinity="0"/>')
        kv = 1.0 / dynamics.tau_v
        drag = dynamics.drag
        izz = 0.01
        lines += [
            '    <body name="drone" pos="0 0 0">',
            f'      <joint name="x" type="slide" axis="1 0 0" damping="{drag:.9g}"/>',
            f'      <joint name="y" type="slide" axis="0 1 0" damping="{drag:.9g}"/>',
            f'      <joint name="z" type="slide" axis="0 0 1" damping="{drag:.9g}"/>',
            '      <joint name="yaw" type="hinge" axis="0 0 1"/>',
            f'      <inertial pos="0 0 0" mass="1" diaginertia="{izz} {izz} {izz}"/>',
            f'      <geom name="drone" type="box" size=".12 .12 .03" group="{DRONE_GEOM_GROUP}" '
            'rgba=".1 .1 .1 1" contype="0" conaffinity="0" mass="0"/>',
            # MuJoCo cameras look along -z with y up: xyaxes = (camera x, camera y) in the body
            '      <camera name="fpv" pos="0 0 0" xyaxes="0 -1 0 0 0 1" '
            f'fovy="{camera.fovy_deg:.9g}"/>',
            "    </body>",
            "  </worldbody>",
            "  <actuator>",
            f'    <velocity name="vx" joint="x" kv="{kv:.9g}"/>',
            f'    <velocity name="vy" joint="y" kv="{kv:.9g}"/>',
            f'    <velocity name="vz" joint="z" kv="{kv:.9g}"/>',
            f'    <velocity name="wz" joint="yaw" kv="{izz / yaw_time_constant:.9g}"/>',
            "  </actuator>",
            "</mujoco>",
        ]
        return "\n".join(lines)

    # --------------------------------------------------------------------- SDF
    def sdf_scene(self, settings: SdfSceneSettings, spacing: float = 0.05) -> SdfScene:
        """Build an :class:`~lfh_casadi.constraints.sdf.SdfScene` of these obstacles, one grid each.

        Each grid covers its primitive plus ``activation_distance + 2 spacing``
        at ``spacing`` [m], coarsened where needed to stay under
        :data:`SDF_MAX_NODES` nodes.
        """
        obstacles = []
        margin_extra = 2.0
        for o in self.obstacles:
            lo, hi = _bounds(o.shape)
            h = spacing
            for _ in range(20):
                margin = settings.activation_distance + margin_extra * h
                n = np.prod(np.ceil((hi - lo + 2 * margin) / h) + 1)
                if n <= SDF_MAX_NODES:
                    break
                h *= 1.25
            grid = SdfGrid.from_primitive(o.shape, h, margin)
            obstacles.append(SdfObstacle(o.name, grid, self.group_of(o), o.pose))
        return SdfScene(obstacles, settings)


def _bounds(shape: Shape) -> tuple[np.ndarray, np.ndarray]:
    c = np.asarray(shape.center, dtype=float)
    if isinstance(shape, Sphere):
        e = np.full(3, shape.radius)
    elif isinstance(shape, Box):
        e = np.asarray(shape.half, dtype=float)
    else:
        e = np.array([shape.radius, shape.radius, shape.half_height])
    return c - e, c + e


def _standing(name: str, group: str, shape: Shape, x: float, y: float,
              yaw_deg: float = 0.0) -> ObstacleSpec:
    return ObstacleSpec(name, group, shape, RigidPose.from_yaw(math.radians(yaw_deg), [x, y, 0.0]))


def default_world() -> WorldSpec:
    """Return the demo world: a 16 m x 11 m loop at 1.2 m past two obstacles of each group.

    People are cylinders (r 0.3 m, 1.8 m tall), cars boxes (4.2 x 1.8 x
    1.5 m), trees cylinders (r 0.35 m, 5 m), buildings boxes (3 x 3 x 6 m).
    Every obstacle stands beside a leg of the loop, about 1 m to 1.5 m
    from the straight line between two waypoints, so the operator passes
    each of them once per lap.
    """
    z = 1.2
    waypoints = np.array([
        [-8.0, -5.0, z], [0.0, -5.5, z], [8.0, -5.0, z], [8.5, 0.0, z],
        [8.0, 5.0, z], [0.0, 5.5, z], [-8.0, 5.0, z], [-8.5, 0.0, z],
    ])
    person = Cylinder((0.0, 0.0, 0.9), 0.3, 0.9)
    car = Box((0.0, 0.0, 0.75), (2.1, 0.9, 0.75))
    tree = Cylinder((0.0, 0.0, 2.5), 0.35, 2.5)
    building = Box((0.0, 0.0, 3.0), (1.5, 1.5, 3.0))
    obstacles = (
        _standing("person_1", "person", person, -4.0, -4.2),
        _standing("car_1", "car", car, 4.0, -7.1, 3.0),
        _standing("tree_1", "tree", tree, 9.3, -2.5),
        _standing("building_1", "building", building, 6.2, 2.3, 10.0),
        _standing("person_2", "person", person, 4.0, 6.4),
        _standing("car_2", "car", car, -4.0, 3.6, -4.0),
        _standing("tree_2", "tree", tree, -9.4, 2.5),
        _standing("building_2", "building", building, -5.9, -2.2, -8.0),
    )
    return WorldSpec(obstacles, ("person", "car", "tree", "building"), waypoints, extent=30.0)
