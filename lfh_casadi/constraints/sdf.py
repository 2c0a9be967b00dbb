r"""Signed-distance-field constraints: one grid per obstacle, placed by a rigid pose.

Each obstacle owns an :class:`~lfh_casadi.constraints.sdf_grid.SdfGrid` (built from a
primitive, a distance function or an occupancy grid; its accuracy is stated there).

An :class:`SdfObstacle` places its grid in the world with a
:class:`~lfh_casadi.constraints.rigid.RigidPose` (e.g. from motion capture): the query
point is mapped into the obstacle frame, ``q = R^T (p - t)``, and the results
are rotated back, ``g_W = R g``, ``H_W = R H R^T``, so a moving obstacle never
recomputes its grid.  An :class:`SdfScene` holds named obstacles with groups
and returns the constraint rows ``h = sdf - d_safe`` of every obstacle whose
signed distance is below the activation distance.

The scene evaluates all its obstacles at once (:class:`_Batch`: the poses,
origins and strides stacked, one gather of the 2^d cell corners per grid,
the grids' own field arrays uncopied), the same trilinear interpolation as
:meth:`SdfGrid.evaluate`, so a scene of 50 obstacles costs about one numpy
pass, not 50.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from typing import cast

import numpy as np

from lfh_casadi.constraints.rigid import RigidPose
from lfh_casadi.constraints.rows import ConstraintSet
from lfh_casadi.constraints.sdf_grid import _EDGE_TOL, SdfGrid
from lfh_casadi.errors import ValidationError

__all__ = ["SdfGrid", "SdfObstacle", "SdfScene", "SdfSceneSettings"]


@dataclass(frozen=True)
class SdfObstacle:
    """A named obstacle: an SDF grid placed in the world by a rigid pose.

    Attributes
    ----------
    name
        Unique name in its scene (e.g. the motion-capture rigid body name).
    grid
        Signed distances in the obstacle's own frame.
    group
        Constraint group index (selects the CBF gains), ``>= 0``.
    pose
        Obstacle-to-world pose; identity by default.
    """

    name: str
    grid: SdfGrid
    group: int
    pose: RigidPose | None = None

    def __post_init__(self) -> None:
        if not isinstance(self.name, str) or not self.name:
            raise ValidationError("name", f"expected a non-empty string, got {self.name!r}")
        if not isinstance(self.grid, SdfGrid):
            raise ValidationError("grid", f"expected an SdfGrid, got {type(self.grid).__name__}")
        if isinstance(self.group, bool) or not isinstance(self.group, (int, np.integer)) \
                or self.group < 0:
            raise ValidationError("group", f"expected an integer >= 0, got {self.group!r}")
        pose = RigidPose.identity(self.grid.d) if self.pose is None else self.pose
        if not isinstance(pose, RigidPose) or pose.d != self.grid.d:
            raise ValidationError(
                "pose", f"expected a {self.grid.d}-D RigidPose for obstacle {self.name!r}, "
                f"got {pose!r}")
        object.__setattr__(self, "group", int(self.group))
        object.__setattr__(self, "pose", pose)

    def with_pose(self, pose: RigidPose) -> "SdfObstacle":
        """Return the same obstacle (sharing its grid) at another pose."""
        return SdfObstacle(self.name, self.grid, self.group, pose)

    def evaluate(self, p_world: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Signed distance, gradient and Hessian at world points (n, d); NaN off the grid."""
        pose = cast(RigidPose, self.pose)   # never None after __post_init__
        value, grad, hess = self.grid.evaluate(pose.to_local(p_world))
        r = pose.rotation
        return value, grad @ r.T, r @ hess @ r.T


@dataclass(frozen=True)
class SdfSceneSettings:
    """How an :class:`SdfScene` turns distances into constraint rows.

    Attributes
    ----------
    d_safe
        Required clearance [m], > 0: each row is ``h = sdf - d_safe``.
    activation_distance
        An obstacle yields a row only while its signed distance at the drone
        position is ``<= activation_distance`` [m]; must exceed ``d_safe``,
        and every obstacle's grid must cover it (``grid.boundary_min >=
        activation_distance``).
    """

    d_safe: float = 0.3
    activation_distance: float = 1.5

    def __post_init__(self) -> None:
        if not (math.isfinite(self.d_safe) and self.d_safe > 0):
            raise ValidationError("d_safe", f"must be a finite number > 0 [m], got {self.d_safe!r}")
        if not (math.isfinite(self.activation_distance)
                and self.activation_distance > self.d_safe):
            raise ValidationError(
                "activation_distance", f"must be finite and > d_safe = {self.d_safe} m, got "
                f"{self.activation_distance!r}; rows inside the safety margin would be dropped")


def _trusted_pose(rotation: np.ndarray, translation: np.ndarray) -> RigidPose:
    """Return the ``RigidPose`` of a rotation known to be proper (no SVD check, no copy)."""
    rotation.setflags(write=False)
    translation.setflags(write=False)
    pose = object.__new__(RigidPose)
    object.__setattr__(pose, "rotation", rotation)
    object.__setattr__(pose, "translation", translation)
    return pose


class _Batch:
    """Every obstacle of a scene stacked for one vectorized evaluation (see the module docstring).

    Built when the scene is first queried after an obstacle was added; the
    grids' field arrays are referenced, not copied (they are megabytes each).
    A pose change only updates that obstacle's rotation and translation.
    """

    def __init__(self, obstacles: list[SdfObstacle]) -> None:
        grids = [ob.grid for ob in obstacles]
        d = grids[0].d
        self.d = d
        self.fields = [g._fields for g in grids]
        ix = [g._index for g in grids]
        self.origin = np.array([g.origin for g in grids])                 # (n, d)
        self.inv = np.array([1.0 / g.spacing for g in grids])             # (n,)
        self.top = np.array([i.top for i in ix])                          # (n, d)
        self.strides = np.array([i.strides for i in ix])                  # (n, d)
        self.corner_bits = ix[0].corner_bits                              # (2^d, d)
        self.bits = [ix[0].corner_bits[:, k].astype(np.int64) for k in range(d)]
        self.corner_flat = np.array([i.corner_flat for i in ix])          # (n, 2^d)
        self.iu, self.ju = ix[0].iu, ix[0].ju
        self.rot = np.array([ob.pose.rotation for ob in obstacles])       # (n, d, d)
        self.trans = np.array([ob.pose.translation for ob in obstacles])  # (n, d)
        self.group = np.array([ob.group for ob in obstacles], dtype=np.int64)
        self.names = tuple(ob.name for ob in obstacles)

    def set_pose(self, k: int, pose: RigidPose) -> None:
        self.rot[k] = pose.rotation
        self.trans[k] = pose.translation

    def evaluate(self, p: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Return each obstacle's signed distance (n,), world gradient (n, d), Hessian (n, d, d)."""
        d = self.d
        q = np.einsum("nji,nj->ni", self.rot, p[None, :] - self.trans)   # R^T (p - t)
        s = (q - self.origin) * self.inv[:, None]
        inside = ((s >= -_EDGE_TOL) & (s <= self.top + _EDGE_TOL)).all(axis=1)
        s[~np.isfinite(s)] = 0.0
        i0 = np.minimum(np.maximum(np.floor(s).astype(np.int64), 0), self.top - 1)
        t = np.minimum(np.maximum(s - i0, 0.0), 1.0)
        flat = np.sum(i0 * self.strides, axis=1)[:, None] + self.corner_flat
        # corner weights: the product over the axes of t or 1 - t (axis 0 first)
        tw = np.stack([1.0 - t, t], axis=2)                               # (n, d, 2)
        w = tw[:, 0, self.bits[0]]
        for k in range(1, d):
            w = w * tw[:, k, self.bits[k]]
        # one take per grid (ndarray.take: a third of the cost of fancy indexing)
        corners = np.concatenate([f.take(c, 0) for f, c in zip(self.fields, flat, strict=True)]
                                 ).reshape(flat.shape[0], flat.shape[1], -1)
        out = np.einsum("nc,ncf->nf", w, corners)
        out[~inside] = np.nan
        value = out[:, 0]
        grad = np.einsum("nij,nj->ni", self.rot, out[:, 1:1 + d])        # R g
        hess = np.empty((out.shape[0], d, d))
        hess[:, self.iu, self.ju] = out[:, 1 + d:]
        hess[:, self.ju, self.iu] = out[:, 1 + d:]
        hess = self.rot @ hess @ np.swapaxes(self.rot, 1, 2)              # R H R^T
        return value, grad, hess


class SdfScene:
    """Named SDF obstacles; the constraint rows of those near the drone.

    Parameters
    ----------
    obstacles
        Obstacles with unique names, all of the same dimension.
    settings
        Clearance and activation distance.
    """

    def __init__(self, obstacles: Iterable[SdfObstacle], settings: SdfSceneSettings) -> None:
        if not isinstance(settings, SdfSceneSettings):
            raise ValidationError(
                "settings", f"expected SdfSceneSettings, got {type(settings).__name__}")
        self._settings = settings
        self._obstacles: dict[str, SdfObstacle] = {}
        #: row order of each obstacle
        self._index: dict[str, int] = {}
        self._d: int | None = None
        #: the stacked obstacles (None: to be rebuilt after an add)
        self._batch: _Batch | None = None
        #: obstacles moved by :meth:`set_pose_arrays` whose ``SdfObstacle`` is not rebuilt yet
        self._moved: set[int] = set()
        for ob in obstacles:
            self.add(ob)

    @property
    def settings(self) -> SdfSceneSettings:
        """The scene's settings."""
        return self._settings

    @property
    def names(self) -> tuple[str, ...]:
        """Obstacle names, in insertion (= row) order."""
        return tuple(self._obstacles)

    @property
    def d(self) -> int | None:
        """Spatial dimension, or None while the scene is empty."""
        return self._d

    def add(self, obstacle: SdfObstacle) -> None:
        """Add an obstacle (its name must be new)."""
        if not isinstance(obstacle, SdfObstacle):
            raise ValidationError(
                "obstacle", f"expected an SdfObstacle, got {type(obstacle).__name__}")
        if obstacle.name in self._obstacles:
            raise ValidationError(
                "name", f"obstacle {obstacle.name!r} is already in the scene; names must be unique")
        if self._d is not None and obstacle.grid.d != self._d:
            raise ValidationError(
                "grid", f"obstacle {obstacle.name!r} is {obstacle.grid.d}-D, the scene is "
                f"{self._d}-D; build every grid of a scene in the same dimension")
        act = self._settings.activation_distance
        if obstacle.grid.boundary_min < act:
            raise ValidationError(
                "grid", f"of obstacle {obstacle.name!r} reaches only "
                f"{obstacle.grid.boundary_min:.3g} m from the obstacle at its border, less than "
                f"activation_distance = {act} m, "
                "so an active row could fall off the grid; rebuild it with a margin of at least "
                "the activation distance")
        self._sync()
        self._index[obstacle.name] = len(self._obstacles)
        self._obstacles[obstacle.name] = obstacle
        self._d = obstacle.grid.d
        self._batch = None

    def obstacle(self, name: str) -> SdfObstacle:
        """Return the obstacle called ``name`` (at its current pose)."""
        try:
            k = self._index[name]
        except KeyError:
            raise ValidationError(
                "name", f"no obstacle {name!r}; the scene has {list(self._obstacles)}") from None
        if k in self._moved:
            self._sync()
        return self._obstacles[name]

    def _sync(self) -> None:
        """Rebuild the ``SdfObstacle`` of the obstacles moved by :meth:`set_pose_arrays`."""
        if not self._moved or self._batch is None:
            return
        b = self._batch
        for k in self._moved:
            name = b.names[k]
            self._obstacles[name] = self._obstacles[name].with_pose(
                _trusted_pose(b.rot[k].copy(), b.trans[k].copy()))
        self._moved.clear()

    def index(self, name: str) -> int:
        """Row order of obstacle ``name`` (its place in :attr:`names`)."""
        self.obstacle(name)   # raises naming the scene's obstacles
        return self._index[name]

    def set_pose(self, name: str, pose: RigidPose) -> None:
        """Move obstacle ``name`` (e.g. on a motion-capture update); no recomputation."""
        k = self.index(name)
        self._moved.discard(k)
        self._obstacles[name] = self._obstacles[name].with_pose(pose)
        if self._batch is not None:
            self._batch.set_pose(k, self._obstacles[name].pose)

    def set_pose_arrays(self, index: np.ndarray, rotation: np.ndarray,
                        translation: np.ndarray) -> None:
        """Move several obstacles at once from stacked poses (the mocap update's fast path).

        Parameters
        ----------
        index
            (k,) row order of the obstacles (:meth:`index`), no repeats.
        rotation
            (k, d, d) obstacle-to-world rotations; proper rotations, **not
            validated** (build them from unit quaternions, as
            :func:`~lfh_casadi.constraints.world.body_rotations` does).
        translation
            (k, d) obstacle origins in the world [m], finite.

        The same result as :meth:`set_pose` per obstacle, without a
        ``RigidPose`` each: the poses go straight into the stacked arrays
        the rows are computed from (:meth:`obstacle` still returns the
        moved obstacle).
        """
        if self._batch is None:
            self._batch = _Batch(list(self._obstacles.values()))
        self._batch.rot[index] = rotation
        self._batch.trans[index] = translation
        self._moved.update(np.asarray(index).tolist())

    def set_poses(self, poses: Mapping[str, RigidPose]) -> None:
        """Move several obstacles at once."""
        for name, pose in poses.items():
            self.set_pose(name, pose)

    def rows(self, x_p: np.ndarray) -> tuple[ConstraintSet, tuple[str, ...]]:
        """Constraint rows at drone position ``x_p`` and the obstacle name of each row.

        Parameters
        ----------
        x_p
            (d,) drone position in the world [m].

        Returns
        -------
        rows, names
            ``h = sdf - d_safe``, ``grad``, ``hess`` and group of every obstacle
            with ``sdf(x_p) <= activation_distance``, in scene order.
        """
        d = self._d if self._d is not None else 3
        p = np.asarray(x_p, dtype=float).reshape(-1)
        if p.shape != (d,) or not np.all(np.isfinite(p)):
            raise ValidationError(
                "x_p", f"expected {d} finite coordinates for this {d}-D scene, got {x_p!r}")
        act = self._settings.activation_distance
        if not self._obstacles:
            return ConstraintSet.empty(d), ()
        if self._batch is None:
            self._batch = _Batch(list(self._obstacles.values()))
        b = self._batch
        value, grad, hess = b.evaluate(p)
        # off the grid (NaN) means farther than boundary_min >= act
        keep = np.flatnonzero(np.isfinite(value) & (value <= act))
        if not keep.size:
            return ConstraintSet.empty(d), ()
        names = b.names if keep.size == len(b.names) else tuple(b.names[k] for k in keep)
        return (ConstraintSet(value[keep] - self._settings.d_safe, grad[keep], hess[keep],
                              b.group[keep]), names)

    def constraints(self, x_p: np.ndarray) -> ConstraintSet:
        """Constraint rows at drone position ``x_p`` (see :meth:`rows`)."""
        return self.rows(x_p)[0]
