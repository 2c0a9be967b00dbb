"""Constraint rows: what every safety representation hands to the CBF-QP.

Each active constraint ``i`` supplies the barrier value ``h_i``, its gradient
``g_i = dh_i/dx_p`` and Hessian ``H_i = d2h_i/dx_p2`` at the current position,
and the index of its group (which selects the gains ``(k1, k2)``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from lfh_casadi.errors import ValidationError


@dataclass(frozen=True)
class ConstraintSet:
    """Constraint rows at one instant.

    Attributes
    ----------
    h
        (m,) barrier values [m]; ``h >= 0`` is safe.
    grad
        (m, d) gradients ``dh/dx_p`` [1].
    hess
        (m, d, d) Hessians ``d2h/dx_p2`` [1/m].
    group
        (m,) int group index of each row (``>= 0``).
    """

    h: np.ndarray
    grad: np.ndarray
    hess: np.ndarray
    group: np.ndarray

    def __post_init__(self) -> None:
        h = np.asarray(self.h, dtype=float).reshape(-1)
        grad = np.asarray(self.grad, dtype=float)
        m = h.shape[0]
        if grad.ndim != 2 or grad.shape[0] != m or grad.shape[1] not in (2, 3):
            raise ValidationError("grad",
                                  f"expected shape ({m}, d) with d in (2, 3), got {grad.shape}")
        d = grad.shape[1]
        hess = np.asarray(self.hess, dtype=float)
        if hess.shape != (m, d, d):
            raise ValidationError("hess", f"expected shape ({m}, {d}, {d}), got {hess.shape}")
        group = np.asarray(self.group).reshape(-1)
        if group.shape != (m,) or (m and not np.issubdtype(group.dtype, np.integer)):
            raise ValidationError("group",
                                  f"expected {m} integers, got {group.dtype} {group.shape}")
        if m and group.min() < 0:
            raise ValidationError("group", "group indices must be >= 0")
        object.__setattr__(self, "h", h)
        object.__setattr__(self, "grad", grad)
        object.__setattr__(self, "hess", hess)
        object.__setattr__(self, "group", group.astype(np.int64))

    @property
    def m(self) -> int:
        """Number of rows."""
        return int(self.h.shape[0])

    @property
    def d(self) -> int:
        """Spatial dimension."""
        return int(self.grad.shape[1])

    @staticmethod
    def empty(d: int = 3) -> "ConstraintSet":
        """Return a set with no rows."""
        return ConstraintSet(np.zeros(0), np.zeros((0, d)), np.zeros((0, d, d)),
                             np.zeros(0, dtype=np.int64))

    @staticmethod
    def concat(sets: "list[ConstraintSet]", d: int = 3) -> "ConstraintSet":
        """All rows of several sets, in order."""
        sets = [s for s in sets if s.m]
        if not sets:
            return ConstraintSet.empty(d)
        return ConstraintSet(np.concatenate([s.h for s in sets]),
                             np.concatenate([s.grad for s in sets]),
                             np.concatenate([s.hess for s in sets]),
                             np.concatenate([s.group for s in sets]))
