"""Constraint rows and where they come from.

:class:`ConstraintSet` (:mod:`~lfh_casadi.constraints.rows`) is what every
source yields: ``h``, ``grad``, ``hess`` and ``group`` per row.  Sources:
:mod:`~lfh_casadi.constraints.fpv` (depth + semantic label images),
:mod:`~lfh_casadi.constraints.sdf` (signed distance grids of
:mod:`~lfh_casadi.constraints.primitives`, placed by
:mod:`~lfh_casadi.constraints.rigid` poses),
:mod:`~lfh_casadi.constraints.world` (a world file's labelled obstacles,
fixed or carried by mocap bodies, as an SDF scene).
"""

from lfh_casadi.constraints.rows import ConstraintSet

__all__ = ["ConstraintSet"]
