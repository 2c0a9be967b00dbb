r"""World files: labelled obstacles, fixed or carried by motion-capture bodies, as an SDF scene.

A world file is TOML (``lfh_casadi/data/world-example.toml``)::

    format = "lfh-world"
    version = 1
    frame_id = "world"       # frame of the fixed poses, the bodies' poses and the rows
    spacing = 0.05           # default SDF grid spacing [m]

    [[obstacles]]            # fixed: its pose is in the world
    name = "wall"
    group = "building"       # a group of the rig's [gains] (selects the CBF gains)
    shape = "box"            # sphere | box | cylinder | occupancy
    half = [0.1, 2.0, 1.5]   # box half extents [m]
    position = [3.0, 0.0, 1.5]
    yaw_deg = 0.0            # or quat_xyzw = [x, y, z, w]

    [[obstacles]]            # carried by the mocap rigid body pose/person_1
    name = "person_1"
    group = "person"
    body = "person_1"
    shape = "cylinder"
    radius = 0.3
    half_height = 0.9
    center = [0.0, 0.0, -0.9]   # in the body frame (the markers sit on the head)

    [[obstacles]]            # an occupancy grid (True = occupied), cells [i][j][k] along x, y, z
    name = "shelf"
    group = "building"
    shape = "occupancy"
    cell = 0.1               # cell size [m]
    file = "shelf.npy"       # a boolean array next to the world file, or cells = [[[0, 1], ...]]
    origin = [0.0, 0.0, 0.0] # centre of cell (0, 0, 0) in the obstacle frame
    position = [1.0, -2.0, 0.0]

Shapes are those of :mod:`~lfh_casadi.constraints.primitives` in the
obstacle's own frame (``center`` default the origin); occupancy grids go
through :meth:`~lfh_casadi.constraints.sdf_grid.SdfGrid.from_occupancy`.
``position`` / ``yaw_deg`` / ``quat_xyzw`` place a fixed obstacle in the
world, or, for an obstacle with a ``body``, place it in the body's frame
(world pose = body pose ∘ this offset).

:func:`parse_world` checks a parsed document (no file is read here: an
occupancy ``file`` is loaded by the ``load_array`` the caller passes).
:meth:`World.build` computes each grid once; :class:`WorldScene` then
moves the body-bound obstacles with :meth:`WorldScene.set_body_pose`
(one body) or :meth:`WorldScene.set_body_poses` (every body of a mocap
update at once, vectorised), which only replace their poses (the grids
are shared, never recomputed).
An obstacle whose body has not been seen yet has no place and yields no
row (:attr:`WorldScene.unplaced` names them).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from lfh_casadi.constraints.primitives import Box, Cylinder, Sphere
from lfh_casadi.constraints.rigid import RigidPose
from lfh_casadi.constraints.rows import ConstraintSet
from lfh_casadi.constraints.sdf import SdfObstacle, SdfScene, SdfSceneSettings, _trusted_pose
from lfh_casadi.constraints.sdf_grid import SdfGrid
from lfh_casadi.errors import ValidationError

#: Shapes a world file can give.
SHAPES = ("sphere", "box", "cylinder", "occupancy")

_COMMON = {"name", "group", "body", "shape", "position", "yaw_deg", "quat_xyzw", "spacing"}
_KEYS = {
    "sphere": _COMMON | {"radius", "center"},
    "box": _COMMON | {"half", "center"},
    "cylinder": _COMMON | {"radius", "half_height", "center"},
    "occupancy": _COMMON | {"cell", "cells", "file", "origin", "smoothing_cells"},
}


@dataclass(frozen=True)
class WorldObstacle:
    """One obstacle of a world file, before its grid is built.

    Attributes
    ----------
    name
        Unique name (its rows carry it; the SDF scene's obstacle name).
    group
        Group index (the position of its group name in the rig's gains).
    group_name
        The group name as written.
    shape
        A primitive, or the boolean occupancy array.
    spacing
        Grid spacing [m] (the occupancy cell size for an occupancy grid).
    pose
        World pose (fixed) or the obstacle's pose in its body's frame.
    body
        Motion-capture rigid body that carries it (``pose/<body>``); ``None`` if fixed.
    origin
        Occupancy only: centre of cell ``(0, 0, 0)`` in the obstacle frame [m].
    smoothing_cells
        Occupancy only: see :meth:`SdfGrid.from_occupancy`.
    """

    name: str
    group: int
    group_name: str
    shape: Sphere | Box | Cylinder | np.ndarray
    spacing: float
    pose: RigidPose
    body: str | None = None
    origin: tuple[float, ...] = (0.0, 0.0, 0.0)
    smoothing_cells: float = 0.0

    def grid(self, activation_distance: float) -> SdfGrid:
        """Compute the obstacle's grid, covering ``activation_distance`` around it."""
        if isinstance(self.shape, np.ndarray):
            cells = int(math.ceil(activation_distance / self.spacing)) + 2
            occ = np.pad(self.shape, cells, constant_values=False)
            origin = np.asarray(self.origin) - cells * self.spacing
            return SdfGrid.from_occupancy(occ, self.spacing, origin, self.smoothing_cells)
        return SdfGrid.from_primitive(self.shape, self.spacing,
                                      activation_distance + 2 * self.spacing)


@dataclass(frozen=True)
class World:
    """A parsed world file (see the module docstring)."""

    #: the obstacles, in file (= row) order
    obstacles: tuple[WorldObstacle, ...]
    #: frame of the poses and of the rows
    frame_id: str = "world"
    #: file it was read from, if any
    source: str | None = None

    @property
    def bodies(self) -> tuple[str, ...]:
        """The motion-capture bodies the obstacles need, sorted."""
        return tuple(sorted({o.body for o in self.obstacles if o.body is not None}))

    def build(self, settings: SdfSceneSettings) -> WorldScene:
        """Compute every grid once and return the scene that moves them."""
        return WorldScene(self, settings)


def body_pose(quat_xyzw: np.ndarray, pos_m: np.ndarray) -> RigidPose:
    """Return the :class:`RigidPose` of a body's (unit) quaternion and position, built fast.

    The rotation of a normalised quaternion is orthonormal to rounding, so
    the SVD check of ``RigidPose`` (about 90 % of its cost, tens of
    microseconds per pose) is left out; the inputs must be finite (a bus
    ``Pose`` is checked when decoded). Same matrix as
    ``RigidPose.from_quaternion(quat_xyzw, pos_m, order="xyzw")`` up to rounding.
    """
    x, y, z, w = (float(v) for v in np.asarray(quat_xyzw, dtype=float).reshape(4))
    n2 = x * x + y * y + z * z + w * w
    if not (math.isfinite(n2) and n2 > 1e-18):
        raise ValidationError("quaternion", f"expected 4 finite numbers of norm > 0, got "
                                            f"{quat_xyzw!r}")
    s = 2.0 / n2   # the rotation of q / |q| (the formula of quaternion_to_matrix)
    r = np.array([[1 - s * (y * y + z * z), s * (x * y - w * z), s * (x * z + w * y)],
                  [s * (x * y + w * z), 1 - s * (x * x + z * z), s * (y * z - w * x)],
                  [s * (x * z - w * y), s * (y * z + w * x), 1 - s * (x * x + y * y)]])
    t = np.array(pos_m, dtype=float).reshape(3)
    if not np.isfinite(t).all():
        raise ValidationError("pos_m", f"expected 3 finite numbers, got {pos_m!r}")
    return _trusted_pose(r, t)


def body_rotations(quat_xyzw: np.ndarray) -> np.ndarray:
    """Return the (n, 3, 3) rotations of (n, 4) quaternions ``(x, y, z, w)``, vectorised.

    Each is the rotation of ``q / |q|``, by the formula and in the operation
    order of :func:`body_pose` (the same bits for the same quaternion). The
    quaternions must be finite with a norm near 1 (a bus ``Pose``'s are);
    that is not checked here.
    """
    q = np.asarray(quat_xyzw, dtype=float)
    x, y, z, w = q[:, 0], q[:, 1], q[:, 2], q[:, 3]
    s = 2.0 / (x * x + y * y + z * z + w * w)
    r = np.empty((q.shape[0], 3, 3))
    r[:, 0, 0] = 1 - s * (y * y + z * z)
    r[:, 0, 1] = s * (x * y - w * z)
    r[:, 0, 2] = s * (x * z + w * y)
    r[:, 1, 0] = s * (x * y + w * z)
    r[:, 1, 1] = 1 - s * (x * x + z * z)
    r[:, 1, 2] = s * (y * z - w * x)
    r[:, 2, 0] = s * (x * z - w * y)
    r[:, 2, 1] = s * (y * z + w * x)
    r[:, 2, 2] = 1 - s * (x * x + y * y)
    return r


def _vector(where: str, value: Any, n: int) -> np.ndarray:
    try:
        v = np.asarray(value, dtype=float).reshape(-1)
    except (TypeError, ValueError):
        v = np.zeros(0)
    if v.shape != (n,) or not np.isfinite(v).all():
        raise ValidationError(where, f"expected {n} finite numbers, got {value!r}")
    return v


def _number(where: str, value: Any, positive: bool = True) -> float:
    ok = not isinstance(value, bool) and isinstance(value, (int, float)) \
        and math.isfinite(value) and (value > 0 if positive else value >= 0)
    if not ok:
        raise ValidationError(where, f"expected a finite number {'> 0' if positive else '>= 0'}, "
                                     f"got {value!r}")
    return float(value)


def _pose(where: str, t: Mapping[str, Any]) -> RigidPose:
    pos = _vector(f"{where}.position", t.get("position", (0.0, 0.0, 0.0)), 3)
    if "yaw_deg" in t and "quat_xyzw" in t:
        raise ValidationError(f"{where}.yaw_deg", "give yaw_deg or quat_xyzw, not both")
    if "quat_xyzw" in t:
        q = _vector(f"{where}.quat_xyzw", t["quat_xyzw"], 4)
        if np.linalg.norm(q) < 0.5:
            raise ValidationError(f"{where}.quat_xyzw", f"expected a unit quaternion, got {q}")
        return RigidPose.from_quaternion(q, pos, order="xyzw")
    yaw = t.get("yaw_deg", 0.0)
    if isinstance(yaw, bool) or not isinstance(yaw, (int, float)) or not math.isfinite(yaw):
        raise ValidationError(f"{where}.yaw_deg", f"expected a finite angle [deg], got {yaw!r}")
    return RigidPose.from_yaw(math.radians(yaw), pos)


def _occupancy(where: str, t: Mapping[str, Any],
               load_array: Callable[[str], np.ndarray] | None) -> np.ndarray:
    if ("cells" in t) == ("file" in t):
        raise ValidationError(f"{where}.cells", "an occupancy obstacle needs cells = [[[...]]] "
                                                "or file = \"NAME.npy\" (one of them)")
    if "file" in t:
        if not isinstance(t["file"], str) or not t["file"]:
            raise ValidationError(f"{where}.file", f"expected a file name, got {t['file']!r}")
        if load_array is None:
            raise ValidationError(f"{where}.file", "no loader for occupancy files was given; "
                                                   "read the world with load_array=...")
        try:
            arr = np.asarray(load_array(t["file"]))
        except (OSError, ValueError) as exc:
            raise ValidationError(f"{where}.file", f"cannot read {t['file']!r} ({exc})") from None
    else:
        try:
            arr = np.asarray(t["cells"])
        except ValueError:
            arr = np.zeros(0)
    if arr.ndim != 3 or not (arr.dtype == bool or np.issubdtype(arr.dtype, np.integer)):
        raise ValidationError(f"{where}.cells", f"expected a 3-D array of booleans or 0/1, "
                                                f"got shape {arr.shape} of {arr.dtype}")
    occ = arr.astype(bool)
    if not occ.any():
        raise ValidationError(f"{where}.cells", "has no occupied cell")
    return occ


def _obstacle(i: int, t: Any, groups: Sequence[str], default_spacing: float,
              load_array: Callable[[str], np.ndarray] | None) -> WorldObstacle:
    where = f"obstacles[{i}]"
    if not isinstance(t, dict):
        raise ValidationError(where, f"expected a table [[obstacles]], got {t!r}")
    name = t.get("name")
    if not isinstance(name, str) or not name.replace("_", "").replace("-", "").isalnum():
        raise ValidationError(f"{where}.name", f"expected a name of letters, digits, '_' or '-', "
                                               f"got {name!r}")
    where = f"obstacles[{i}] ({name})"
    shape_name = t.get("shape")
    if shape_name not in SHAPES:
        raise ValidationError(f"{where}.shape", f"expected one of {list(SHAPES)}, "
                                                f"got {shape_name!r}")
    unknown = sorted(set(t) - _KEYS[shape_name])
    if unknown:
        raise ValidationError(f"{where}.{unknown[0]}", f"unknown key for a {shape_name}; "
                                                       f"expected {sorted(_KEYS[shape_name])}")
    group_name = t.get("group")
    if group_name not in groups:
        raise ValidationError(f"{where}.group", f"{group_name!r} is not a group of the rig's "
                                                f"gains {list(groups)}; use one of them or add "
                                                f"it to [gains]")
    body = t.get("body")
    if body is not None and (not isinstance(body, str)
                             or not body.replace("_", "").replace("-", "").isalnum()):
        raise ValidationError(f"{where}.body", f"expected a rigid-body name as in pose/<body>, "
                                               f"got {body!r}")
    spacing = _number(f"{where}.spacing", t.get("spacing", default_spacing))
    center = tuple(_vector(f"{where}.center", t.get("center", (0.0, 0.0, 0.0)), 3))
    origin: tuple[float, ...] = (0.0, 0.0, 0.0)
    smoothing = 0.0
    shape: Sphere | Box | Cylinder | np.ndarray
    if shape_name == "sphere":
        shape = Sphere(center, _number(f"{where}.radius", t.get("radius")))
    elif shape_name == "box":
        half = _vector(f"{where}.half", t.get("half"), 3)
        if (half <= 0).any():
            raise ValidationError(f"{where}.half", f"expected 3 half extents > 0 [m], got {half}")
        shape = Box(center, tuple(half))
    elif shape_name == "cylinder":
        shape = Cylinder(center, _number(f"{where}.radius", t.get("radius")),
                         _number(f"{where}.half_height", t.get("half_height")))
    else:
        shape = _occupancy(where, t, load_array)
        spacing = _number(f"{where}.cell", t.get("cell"))
        origin = tuple(_vector(f"{where}.origin", t.get("origin", (0.0, 0.0, 0.0)), 3))
        smoothing = _number(f"{where}.smoothing_cells", t.get("smoothing_cells", 0.0), False)
    return WorldObstacle(name, groups.index(group_name), group_name, shape, spacing,
                         _pose(where, t), body, origin, smoothing)


def parse_world(doc: Mapping[str, Any], groups: Sequence[str],
                load_array: Callable[[str], np.ndarray] | None = None,
                source: str | None = None) -> World:
    """Check a parsed world file and return its :class:`World`.

    Parameters
    ----------
    doc
        The TOML document as a dict.
    groups
        Group names in index order (the rig's ``[gains]`` table order).
    load_array
        Reads an occupancy ``file`` (a name as written, e.g. relative to the
        world file) into an array; without it only inline ``cells`` work.
    source
        File name for the error messages.

    Raises
    ------
    ValidationError
        Naming the field (``obstacles[2] (shelf).radius``) and the fix.
    """
    try:
        if doc.get("format", "lfh-world") != "lfh-world":
            raise ValidationError("format", f"expected 'lfh-world', got {doc.get('format')!r}")
        if doc.get("version", 1) != 1:
            raise ValidationError("version", f"this lfh reads version 1, got {doc['version']!r}")
        known = {"format", "version", "frame_id", "spacing", "obstacles"}
        unknown = sorted(set(doc) - known)
        if unknown:
            raise ValidationError(unknown[0], f"unknown key; expected one of {sorted(known)}")
        frame_id = doc.get("frame_id", "world")
        if not isinstance(frame_id, str) or not frame_id:
            raise ValidationError("frame_id", f"expected a frame name, got {frame_id!r}")
        spacing = _number("spacing", doc.get("spacing", 0.05))
        items = doc.get("obstacles", [])
        if not isinstance(items, list) or not items:
            raise ValidationError("obstacles", "expected at least one [[obstacles]] table")
        obstacles = tuple(_obstacle(i, t, list(groups), spacing, load_array)
                          for i, t in enumerate(items))
        names = [o.name for o in obstacles]
        dup = sorted({n for n in names if names.count(n) > 1})
        if dup:
            raise ValidationError("obstacles", f"names must be unique; {dup} repeat")
        return World(obstacles, frame_id, source)
    except ValidationError as exc:
        if exc.source or not source:
            raise
        raise ValidationError(exc.field, str(exc).split(": ", 1)[-1], source) from None


@dataclass
class WorldScene:
    """The obstacles of a :class:`World` with their grids, moved by body poses.

    Parameters
    ----------
    world
        The parsed world.
    settings
        Clearance and activation distance of the rows.
    """

    world: World
    settings: SdfSceneSettings
    _obstacles: dict[str, SdfObstacle] = field(init=False, repr=False)
    _placed: set[str] = field(init=False, repr=False)
    _scene: SdfScene | None = field(init=False, repr=False, default=None)
    _carried: dict[str, list[WorldObstacle]] = field(init=False, repr=False)
    _at_body: set[str] = field(init=False, repr=False)
    _body_slot: dict[str, int] = field(init=False, repr=False)
    _carry: tuple[np.ndarray, ...] | None = field(init=False, repr=False, default=None)
    #: per set of bodies (a mocap update's), the rows their poses move (see ``_plan``)
    _plans: dict[tuple[str, ...], tuple[Any, ...]] = field(init=False, repr=False)

    def __post_init__(self) -> None:
        self._obstacles = {}
        self._placed = set()
        self._carried = {}
        self._at_body = set()   # obstacles at the identity pose in their body's frame
        self._body_slot = {b: i for i, b in enumerate(self.world.bodies)}
        self._plans = {}
        eye = np.eye(3)
        for o in self.world.obstacles:
            if o.body is not None:
                self._carried.setdefault(o.body, []).append(o)
                if np.array_equal(o.pose.rotation, eye) and not o.pose.translation.any():
                    self._at_body.add(o.name)
            grid = o.grid(self.settings.activation_distance)
            self._obstacles[o.name] = SdfObstacle(o.name, grid, o.group, o.pose)
            if o.body is None:
                self._placed.add(o.name)

    @property
    def unplaced(self) -> tuple[str, ...]:
        """Obstacles whose body has sent no pose yet (they yield no rows)."""
        return tuple(o.name for o in self.world.obstacles if o.name not in self._placed)

    def obstacle(self, name: str) -> SdfObstacle:
        """Return the obstacle ``name`` as currently placed."""
        if self._scene is not None and name in self._placed:
            return self._scene.obstacle(name)
        return self._obstacles[name]

    def _drop_scene(self) -> None:
        """Forget the scene (rebuilt at the next rows) after taking its obstacles' poses."""
        if self._scene is not None:
            for name in self._scene.names:
                self._obstacles[name] = self._scene.obstacle(name)
        self._scene = None
        self._carry = None
        self._plans.clear()

    def set_body_pose(self, body: str, pose: RigidPose) -> int:
        """Move every obstacle carried by ``body`` to ``pose``; the number moved.

        Only the obstacles' poses change (``SdfObstacle.with_pose``): their
        grids are the same objects.
        """
        moved = 0
        for o in self._carried.get(body, ()):
            world_pose = pose if o.name in self._at_body else pose.compose(o.pose)
            if self._scene is not None and o.name in self._placed:
                self._scene.set_pose(o.name, world_pose)
            else:
                self._obstacles[o.name] = self._obstacles[o.name].with_pose(world_pose)
                if o.name not in self._placed:
                    self._drop_scene()
                    self._placed.add(o.name)
            moved += 1
        return moved

    def set_body_poses(self, bodies: Sequence[str], quat_xyzw: np.ndarray,
                       pos_m: np.ndarray) -> int:
        """Move the obstacles of several bodies at once; the number moved.

        Parameters
        ----------
        bodies
            Body names, no repeats (a body the world does not name moves nothing).
        quat_xyzw
            (n, 4) their orientations, unit quaternions ``(x, y, z, w)``, finite.
        pos_m
            (n, 3) their positions [m], finite.

        The same poses as :meth:`set_body_pose` per body (``body pose ∘
        offset``), computed for all obstacles in a few array operations
        (:func:`body_rotations`, one batched product) and written straight
        into the scene's stacked arrays (:meth:`SdfScene.set_pose_arrays`).
        A body whose obstacles are not placed yet goes through
        :meth:`set_body_pose` (the scene is rebuilt once for it).
        """
        rot = body_rotations(quat_xyzw)
        pos = np.asarray(pos_m, dtype=float).reshape(-1, 3)
        key = tuple(bodies)
        plan = self._plans.get(key) if self._scene is not None else None
        if plan is None:
            moved = 0
            fast = []
            for i, body in enumerate(bodies):
                carried = self._carried.get(body, ())
                if self._scene is not None and all(o.name in self._placed for o in carried):
                    fast.append(i)
                elif carried:
                    moved += self.set_body_pose(body, _trusted_pose(rot[i], pos[i].copy()))
            if self._scene is None:   # none yet, or dropped for a new body: no stacked arrays
                for i in fast:
                    moved += self.set_body_pose(bodies[i], _trusted_pose(rot[i], pos[i].copy()))
                return moved
            if len(fast) < len(bodies):   # some went the slow way: no plan for this set
                return moved + self._apply(self._plan([bodies[i] for i in fast]),
                                           rot[fast], pos[fast])
            if len(self._plans) >= 64:    # bodies that come and go: forget old sets
                self._plans.clear()
            plan = self._plans[key] = self._plan(list(bodies))
        return self._apply(plan, rot, pos)

    def _plan(self, bodies: list[str]) -> tuple[Any, ...]:
        """Which scene rows the poses of ``bodies`` (in that order) move, and their offsets."""
        if self._carry is None:
            assert self._scene is not None
            self._carry = self._carry_arrays(self._scene)
        index, body_of, off_rot, off_trans = self._carry
        slot = np.full(len(self._body_slot), -1)
        slot[[self._body_slot[b] for b in bodies]] = np.arange(len(bodies))
        k = slot[body_of]
        sel = np.flatnonzero(k >= 0)
        eye = bool(np.array_equal(off_rot[sel], np.broadcast_to(np.eye(3), off_rot[sel].shape))
                   and not off_trans[sel].any())
        return k[sel], index[sel], None if eye else off_rot[sel], None if eye else off_trans[sel]

    def _apply(self, plan: tuple[Any, ...], rot: np.ndarray, pos: np.ndarray) -> int:
        """Write the world poses of the planned rows: ``body pose ∘ offset``."""
        kk, rows, off_rot, off_trans = plan
        if not rows.size:
            return 0
        assert self._scene is not None
        rb, tb = rot[kk], pos[kk]
        if off_rot is None:        # every obstacle at its body's origin: the body's pose
            self._scene.set_pose_arrays(rows, rb, tb)
        else:
            self._scene.set_pose_arrays(rows, np.matmul(rb, off_rot),
                                        np.einsum("nij,nj->ni", rb, off_trans) + tb)
        return int(rows.size)

    def _carry_arrays(self, scene: SdfScene) -> tuple[np.ndarray, ...]:
        """Scene row, body slot and offset pose of every carried obstacle in ``scene``."""
        carried = [o for o in self.world.obstacles if o.body is not None and o.name in
                   self._placed]
        eye = np.eye(3)
        return (np.array([scene.index(o.name) for o in carried], dtype=np.int64),
                np.array([self._body_slot[o.body] for o in carried], dtype=np.int64),
                np.array([eye if o.name in self._at_body else o.pose.rotation
                          for o in carried]).reshape(-1, 3, 3),
                np.array([np.zeros(3) if o.name in self._at_body else o.pose.translation
                          for o in carried]).reshape(-1, 3))

    def rows(self, x_p: np.ndarray) -> tuple[ConstraintSet, tuple[str, ...]]:
        """Rows at the drone position ``x_p`` of the placed obstacles, and their names."""
        if self._scene is None:
            self._scene = SdfScene([self._obstacles[o.name] for o in self.world.obstacles
                                    if o.name in self._placed], self.settings)
        return self._scene.rows(x_p)
