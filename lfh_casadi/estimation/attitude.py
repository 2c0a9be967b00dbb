r"""Body angular velocity from a stream of motion-capture orientations.

How
---
Between two accepted orientations ``q_a`` (at ``t_a``) and ``q_b`` (at
``t_b``) the body turned by the relative rotation ``dq = q_a^-1 q_b``
(expressed in the body frame at ``t_a``).  Its rotation vector
``phi = 2 atan2(|dq_xyz|, dq_w) dq_xyz / |dq_xyz|`` (taken on the ``dq_w >=
0`` hemisphere, so a quaternion's sign flip between frames is no rotation)
divided by ``dt = t_b - t_a`` is the mean body rate over the interval; for a
rate constant in the body frame it is exact, whatever the angle.  The
interval rates are then smoothed by a first-order low-pass of time constant
``tau_s`` on the stream's own stamps (``alpha = 1 - exp(-dt / tau_s)``), so a
jittered or decimated stream needs no resampling:

    w_k = w_{k-1} + alpha_k (phi_k / dt_k - w_{k-1}),   w_1 = phi_1 / dt_1.

Why: differencing alone passes the orientation noise as ``sqrt(2) sigma /
dt`` (0.2 deg of noise gives 0.8 rad/s at 120 Hz); the low-pass divides
that by about ``sqrt(2 tau / dt)`` (3x at 120 Hz and 20 ms) at the price of
a lag of ``tau_s`` on a changing rate.  The rate is a by-product for
logging and for display (the CBF-QP does not use it), so a simple,
predictable filter is preferred to a Kalman filter on SO(3).

An interval longer than ``max_gap_s`` restarts the estimate (the rate over
a long gap is not the current one); an interval rate above
``max_rate_rad_s`` is rejected as a tracking glitch (a marker swap flips
the orientation) and the estimate is kept.  Times are integer nanoseconds;
the estimator reads no clock.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from lfh_casadi.checks import require_positive


@dataclass(frozen=True)
class AngularRateSettings:
    """Settings of :class:`AngularRateEstimator`."""

    #: low-pass time constant of the interval rates [s]
    tau_s: float = 0.02
    #: an interval longer than this restarts the estimate [s]
    max_gap_s: float = 0.1
    #: interval rates above this are rejected as glitches [rad/s]
    max_rate_rad_s: float = 35.0

    def __post_init__(self) -> None:
        require_positive(self, "tau_s", "max_gap_s", "max_rate_rad_s")


def _quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product of two ``(x, y, z, w)`` quaternions."""
    ax, ay, az, aw = a
    bx, by, bz, bw = b
    return np.array([aw * bx + ax * bw + ay * bz - az * by,
                     aw * by - ax * bz + ay * bw + az * bx,
                     aw * bz + ax * by - ay * bx + az * bw,
                     aw * bw - ax * bx - ay * by - az * bz])


def rotation_vector(q_from_xyzw: np.ndarray, q_to_xyzw: np.ndarray) -> np.ndarray:
    """Return the body-frame rotation vector [rad] taking orientation ``q_from`` to ``q_to``."""
    a = np.asarray(q_from_xyzw, dtype=float)
    b = np.asarray(q_to_xyzw, dtype=float)
    a = a / np.linalg.norm(a)
    b = b / np.linalg.norm(b)
    dq = _quat_mul(np.array([-a[0], -a[1], -a[2], a[3]]), b)
    if dq[3] < 0.0:
        dq = -dq
    s = float(np.linalg.norm(dq[:3]))
    if s < 1e-12:
        return 2.0 * dq[:3]          # first order (the exact limit at zero angle)
    return (2.0 * math.atan2(s, dq[3]) / s) * dq[:3]


class AngularRateEstimator:
    """Body angular velocity from timestamped orientations (see the module docstring).

    Parameters
    ----------
    settings
        Time constant, gap and glitch limits.
    """

    def __init__(self, settings: AngularRateSettings = AngularRateSettings()) -> None:
        self.settings = settings
        self.reset()

    def reset(self) -> None:
        """Forget the stream (a new track starts with an unknown rate)."""
        self._q: np.ndarray | None = None
        self._t_ns = 0
        self._w: np.ndarray | None = None
        #: interval rates rejected as glitches since construction
        self.rejected = 0

    @property
    def rate_rad_s(self) -> np.ndarray:
        """(3,) the current body rate estimate [rad/s] (zeros until two orientations)."""
        return np.zeros(3) if self._w is None else self._w.copy()

    def update(self, quat_xyzw: np.ndarray, stamp_ns: int) -> np.ndarray:
        """Take one orientation; return the body rate estimate [rad/s].

        A stamp at or before the previous one is ignored.
        """
        q = np.asarray(quat_xyzw, dtype=float)
        s = self.settings
        if self._q is None:
            self._q, self._t_ns = q, int(stamp_ns)
            return self.rate_rad_s
        dt = (int(stamp_ns) - self._t_ns) * 1e-9
        if dt <= 0.0:
            return self.rate_rad_s
        if dt > s.max_gap_s:
            self._q, self._t_ns, self._w = q, int(stamp_ns), None
            return self.rate_rad_s
        w_k = rotation_vector(self._q, q) / dt
        if float(np.linalg.norm(w_k)) > s.max_rate_rad_s:
            self.rejected += 1       # keep the previous orientation: the glitch is skipped
            return self.rate_rad_s
        self._q, self._t_ns = q, int(stamp_ns)
        if self._w is None:
            self._w = w_k
        else:
            self._w = self._w + (1.0 - math.exp(-dt / s.tau_s)) * (w_k - self._w)
        return self.rate_rad_s
