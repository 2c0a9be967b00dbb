r"""Drone position and velocity from motion-capture positions: a constant-velocity Kalman filter.

Why this filter
---------------
Motion capture gives positions at 120-240 Hz with sub-millimetre noise
(OptiTrack: about 0.1-0.5 mm) and no velocity.  Differencing two frames
gives a velocity noise of ``sqrt(2) sigma / dt``: 34 mm/s at 120 Hz for
``sigma = 0.2 mm``, and it doubles at 240 Hz.  The filter here models each
axis as a double integrator driven by white acceleration of spectral density
``q`` (the *constant-velocity* model, Bar-Shalom's "continuous white noise
acceleration")::

    x = (p, v),  F = [[1, dt], [0, 1]],
    Q = q [[dt^3/3, dt^2/2], [dt^2/2, dt]],  R = sigma^2,

the optimal linear estimator for that model.  Compared with the
alternatives (Savitzky-Golay / fixed-window differentiators, a low-pass
filter after differencing) it

* takes the stream's own sample times, so a jittered, decimated or gappy
  stream needs no resampling (``dt`` comes from the stamps, not arrivals);
* has a covariance, so an outlier can be *gated* (an innovation far outside
  its predicted spread is rejected) and a new track starts from an honest
  "velocity unknown" instead of a guess;
* predicts, which is the latency compensation: the estimate is carried from
  the capture time of the last pose to the instant it is published.

Its cost is a lag under acceleration (the model expects none): at steady
state the velocity error under a constant acceleration ``a`` is about
``a / omega`` with ``omega = (q / sigma^2)^(1/4)`` the filter's bandwidth
[rad/s].  The default ``q = 0.1 m^2/s^3`` with ``sigma = 0.2 mm``
(:class:`MocapFilterSettings`; ``omega`` about 40 rad/s) was chosen on
simulated flights of a hand-flown drone (circles at 0.3-2 m/s, 3 m/s^2
stop-and-go): RMS velocity error about 3 % of 1 m/s and under 0.06 m/s at
the jerks of the stop-and-go, at 120 and at 240 Hz; a larger ``q``
lets more noise through (q = 1: 5.4 % at 1 m/s) without a smaller peak
error there.  The measured errors are in ``docs/rig.md``
(``scripts/bench_rig.py``).

The three axes share one 2x2 covariance (same noise and same ``dt`` on
every axis), so an update costs a few dozen flops.

Outliers, dropouts, tracking loss
---------------------------------
* A pose whose innovation exceeds both ``gate_min_m`` and ``gate_sigma``
  standard deviations of its prediction is rejected (:attr:`Update.OUTLIER`).
* ``max_rejects`` rejections in a row, or no accepted pose for
  ``max_gap_s`` (checked by :meth:`MocapFilter.check_gap`), mean the
  track is lost (:attr:`Update.LOST`): the filter forgets its state and
  :meth:`MocapFilter.estimate` returns ``None`` until a new track has
  taken ``warmup_poses`` poses (its covariance has converged by then).
  A new track starts at the new position with an unknown velocity, so it
  never carries the old state's prediction into the new one (no jump).
* A pose whose stamp is not after the last one is dropped
  (:attr:`Update.OUT_OF_ORDER`).

Times are integer nanoseconds of one clock (the bus stamps:
``time.time_ns()``); the filter itself reads no clock.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass

import numpy as np

from lfh_casadi.checks import require_positive
from lfh_casadi.errors import ValidationError


class Update(enum.Enum):
    """What :meth:`MocapFilter.update` did with a pose."""

    #: the pose updated the track
    ACCEPTED = "accepted"
    #: the first pose of a new track (after a start or a loss)
    STARTED = "started"
    #: rejected by the innovation gate; the track goes on
    OUTLIER = "outlier"
    #: rejected, and the ``max_rejects``-th in a row: the track is lost
    LOST = "lost"
    #: its stamp is not after the last pose's: dropped
    OUT_OF_ORDER = "out_of_order"


@dataclass(frozen=True)
class MocapFilterSettings:
    """Settings of :class:`MocapFilter` (the ``[mocap-state]`` table of a rig file)."""

    #: standard deviation of the pose's position noise [m] (OptiTrack: 0.1-0.5 mm)
    pos_noise_m: float = 0.0002
    #: spectral density ``q`` of the white acceleration of the model [m^2/s^3]; larger
    #: follows accelerations faster and lets more noise through
    accel_psd_m2_s3: float = 0.1
    #: a pose farther than this many predicted standard deviations from its prediction ...
    gate_sigma: float = 8.0
    #: ... and farther than this [m] is an outlier
    gate_min_m: float = 0.02
    #: this many outliers in a row: the track is lost
    max_rejects: int = 6
    #: no accepted pose for this long: the track is lost [s]
    max_gap_s: float = 0.05
    #: estimates are carried forward at most this far past the last pose [s]
    max_predict_s: float = 0.05
    #: a new track is published after this many accepted poses (its covariance has
    #: converged within 3 at 120-240 Hz with the defaults)
    warmup_poses: int = 5

    def __post_init__(self) -> None:
        require_positive(self, "pos_noise_m", "accel_psd_m2_s3", "gate_sigma", "max_gap_s",
                         "max_predict_s")
        require_positive(self, "gate_min_m", allow_zero=True)
        for name in ("max_rejects", "warmup_poses"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ValidationError(name, f"expected an integer >= 1, got {v!r}")


@dataclass(frozen=True)
class Estimate:
    """Position and velocity at one instant.

    Attributes
    ----------
    pos_m
        (3,) position [m].
    vel_m_s
        (3,) velocity [m/s].
    stamp_ns
        Time the estimate holds for [ns].
    predicted_s
        How far it was carried past the last accepted pose [s] (the latency
        compensated), after clamping to ``max_predict_s``.
    """

    pos_m: np.ndarray
    vel_m_s: np.ndarray
    stamp_ns: int
    predicted_s: float


class MocapFilter:
    """Constant-velocity Kalman filter of mocap positions (see the module docstring).

    Parameters
    ----------
    settings
        Noise model, gate, loss and warm-up thresholds.
    """

    def __init__(self, settings: MocapFilterSettings = MocapFilterSettings()) -> None:
        if not isinstance(settings, MocapFilterSettings):
            raise ValidationError("settings", f"expected MocapFilterSettings, got "
                                              f"{type(settings).__name__}")
        self.settings = settings
        self._r = settings.pos_noise_m ** 2
        self.reset()

    def reset(self) -> None:
        """Forget the track (the next pose starts a new one)."""
        self._p = np.zeros(3)
        self._v = np.zeros(3)
        self._cov = np.zeros((2, 2))
        self._t_ns: int | None = None
        self._rejects = 0
        self._accepted = 0

    @property
    def tracking(self) -> bool:
        """Whether a track exists (it may still be warming up)."""
        return self._t_ns is not None

    @property
    def ready(self) -> bool:
        """Whether the track has converged (:meth:`estimate` returns a value)."""
        return self._t_ns is not None and self._accepted >= self.settings.warmup_poses

    @property
    def last_stamp_ns(self) -> int | None:
        """Stamp of the last accepted pose, ``None`` without a track."""
        return self._t_ns

    @property
    def vel_std_m_s(self) -> float:
        """Standard deviation of each velocity component [m/s] (inf without a track)."""
        return math.sqrt(self._cov[1, 1]) if self._t_ns is not None else math.inf

    def _predicted_cov(self, dt: float) -> np.ndarray:
        q = self.settings.accel_psd_m2_s3
        c = self._cov
        p00 = c[0, 0] + 2 * dt * c[0, 1] + dt * dt * c[1, 1] + q * dt ** 3 / 3
        p01 = c[0, 1] + dt * c[1, 1] + q * dt * dt / 2
        p11 = c[1, 1] + q * dt
        return np.array([[p00, p01], [p01, p11]])

    def update(self, pos_m: np.ndarray, stamp_ns: int) -> Update:
        """Take one pose's position [m] captured at ``stamp_ns``.

        Raises
        ------
        ValidationError
            If ``pos_m`` is not 3 finite numbers.
        """
        z = np.asarray(pos_m, dtype=float).reshape(-1)
        if z.shape != (3,) or not np.isfinite(z).all():
            raise ValidationError("pos_m", f"expected 3 finite numbers [m], got {pos_m!r}")
        s = self.settings
        if self._t_ns is None:
            self._p, self._v = z.copy(), np.zeros(3)
            # unknown velocity: a prior far wider than any flight (100 m/s)
            self._cov = np.array([[self._r, 0.0], [0.0, 1e4]])
            self._t_ns, self._rejects, self._accepted = int(stamp_ns), 0, 1
            return Update.STARTED
        if stamp_ns <= self._t_ns:
            return Update.OUT_OF_ORDER
        dt = (stamp_ns - self._t_ns) * 1e-9
        cov = self._predicted_cov(dt)
        p_pred = self._p + dt * self._v
        innov = z - p_pred
        spread = cov[0, 0] + self._r
        dist = float(np.sqrt(innov @ innov))
        if dist > s.gate_min_m and dist * dist > s.gate_sigma ** 2 * spread:
            self._rejects += 1
            if self._rejects >= s.max_rejects:
                self.reset()
                return Update.LOST
            return Update.OUTLIER
        k0, k1 = cov[0, 0] / spread, cov[0, 1] / spread
        self._p = p_pred + k0 * innov
        self._v = self._v + k1 * innov
        self._cov = np.array([[(1 - k0) * cov[0, 0], (1 - k0) * cov[0, 1]],
                              [(1 - k0) * cov[0, 1], cov[1, 1] - k1 * cov[0, 1]]])
        self._t_ns, self._rejects = int(stamp_ns), 0
        self._accepted += 1
        return Update.ACCEPTED

    def check_gap(self, now_ns: int) -> bool:
        """Drop the track if its last accepted pose is older than ``max_gap_s``; whether it did."""
        if self._t_ns is not None and (now_ns - self._t_ns) * 1e-9 > self.settings.max_gap_s:
            self.reset()
            return True
        return False

    def estimate(self, at_ns: int) -> Estimate | None:
        """Position and velocity carried to ``at_ns`` (the latency compensation).

        Returns ``None`` without a converged track (see :attr:`ready`). The
        prediction horizon is clamped to ``[0, max_predict_s]``: a stamp from
        the future (clock offset) is not extrapolated backwards, and a stale
        pose is not extrapolated far.
        """
        if not self.ready:
            return None
        assert self._t_ns is not None
        ahead = min(max((at_ns - self._t_ns) * 1e-9, 0.0), self.settings.max_predict_s)
        return Estimate(self._p + ahead * self._v, self._v.copy(), int(at_ns), ahead)
