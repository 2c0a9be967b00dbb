r"""The force law's settings and its row cut; the law itself runs in C.

The one control law of a tick (stylus -> ``x_vd`` -> ``u_ref = (x_vd -
x_v) / dt_ref`` -> the rows propagated to the tick -> the ``m_max`` rows of
smallest ``h`` -> per-row gains from their groups -> the CBF-QP -> ``F =
k_f (u_cbf - u_ref)``, ``|F| <= f_max`` -> the stale-input ramp) is the C
servo (``lfh_servo.h``, :class:`lfh_casadi.loop.servo.Servo`), which the
device threads, the remote loop (``lfh run haptic``), the scripted stylus and
the simulators all tick. This module keeps what Python code around it needs:

* :class:`LawSettings`, the law's part of a rig's ``[haptic]`` table (the
  servo's settings extend it);
* :func:`closest_rows`, the row cut's rule (the ``m_max`` smallest ``h`` in
  their given order, ties to the earlier row), for Python callers that cut
  rows themselves (the scripted operator's solver; a rows set larger than
  the servo holds).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from lfh_casadi.checks import require_positive
from lfh_casadi.constraints.rows import ConstraintSet
from lfh_casadi.errors import ValidationError


@dataclass(frozen=True)
class LawSettings:
    """Settings of the force law (the law's part of the ``[haptic]`` table of a rig file)."""

    #: spatial dimension d (2 or 3)
    dim: int = 3
    #: constraint rows the QP takes (the closest ones are kept)
    m_max: int = 16
    #: force gain k_f [N/(m/s^2)]
    k_f: float = 1.0
    #: force limit |F| <= f_max [N]
    f_max: float = 10.0
    #: time constant of u_ref = (x_vd - x_v) / dt_ref [s]
    dt_ref: float = 0.5
    #: state / constraints older than this ramp the force to zero [s]
    stale_s: float = 0.1
    #: time for the force to ramp from full to zero (and back) [s]
    ramp_s: float = 0.1
    #: gains of rows whose group the loop has no gains for (k1, k2)
    default_gains: tuple[float, float] = (1.0, 2.0)

    #: the positive time and gain settings checked by :meth:`__post_init__`
    _positive = ("k_f", "f_max", "dt_ref", "stale_s", "ramp_s")

    def __post_init__(self) -> None:
        """Check every field.

        Raises
        ------
        ValidationError
            Naming the first field that is out of range.
        """
        if self.dim not in (2, 3):
            raise ValidationError("dim", f"expected 2 or 3, got {self.dim!r}")
        if not (isinstance(self.m_max, int) and 1 <= self.m_max <= 64):
            raise ValidationError("m_max", f"expected an int in [1, 64], got {self.m_max!r}")
        require_positive(self, *self._positive)
        k = tuple(self.default_gains)
        if len(k) != 2 or not all(isinstance(x, (int, float)) and x > 0 for x in k):
            raise ValidationError("default_gains", f"expected (k1, k2) > 0, got {k!r}")
        object.__setattr__(self, "default_gains", (float(k[0]), float(k[1])))


def closest_rows(rows: ConstraintSet, m_max: int) -> ConstraintSet:
    """Return the ``m_max`` rows of smallest ``h`` in their given order (``rows`` itself if fewer).

    Ties keep the earlier row.
    """
    if rows.m <= m_max:
        return rows
    keep = np.sort(np.argsort(rows.h, kind="stable")[:m_max])
    return ConstraintSet(rows.h[keep], rows.grad[keep], rows.hess[keep], rows.group[keep])
