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
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from typing import cast

import numpy as np

from lfh_casadi.constraints.rigid import RigidPose
from lfh_casadi.constraints.rows import ConstraintSet
from lfh_casadi.constraints.sdf_grid import SdfGrid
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
        self._d: int | None = None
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
        self._obstacles[obstacle.name] = obstacle
        self._d = obstacle.grid.d

    def obstacle(self, name: str) -> SdfObstacle:
        """Return the obstacle called ``name``."""
        try:
            return self._obstacles[name]
        except KeyError:
            raise ValidationError(
                "name", f"no obstacle {name!r}; the scene has {list(self._obstacles)}") from None

    def set_pose(self, name: str, pose: RigidPose) -> None:
        """Move obstacle ``name`` (e.g. on a motion-capture update); no recomputation."""
        self._obstacles[name] = self.obstacle(name).with_pose(pose)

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
        hs, gs, Hs, groups, names = [], [], [], [], []
        for ob in self._obstacles.values():
            value, grad, hess = ob.evaluate(p[None, :])
            if not np.isfinite(value[0]) or value[0] > act:
                continue   # off the grid means farther than boundary_min >= act
            hs.append(value[0] - self._settings.d_safe)
            gs.append(grad[0])
            Hs.append(hess[0])
            groups.append(ob.group)
            names.append(ob.name)
        if not hs:
            return ConstraintSet.empty(d), ()
        return ConstraintSet(np.array(hs), np.array(gs), np.array(Hs),
                             np.array(groups, dtype=np.int64)), tuple(names)

    def constraints(self, x_p: np.ndarray) -> ConstraintSet:
        """Constraint rows at drone position ``x_p`` (see :meth:`rows`)."""
        return self.rows(x_p)[0]
