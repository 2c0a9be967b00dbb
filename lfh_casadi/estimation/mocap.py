r"""Drone position and velocity from motion-capture positions: a Kalman filter.

Why this filter
---------------
Motion capture gives positions at 120-240 Hz with sub-millimetre noise
(OptiTrack: about 0.1-0.5 mm) and no velocity.  Differencing two frames
gives a velocity noise of ``sqrt(2) sigma / dt``: 34 mm/s at 120 Hz for
``sigma = 0.2 mm``, and it doubles at 240 Hz.  The filter here models each
axis as a triple integrator driven by white jerk of spectral density
``q_j`` (the *constant-acceleration* model, Bar-Shalom's "continuous Wiener
process acceleration")::

    x = (p, v, a),  F = [[1, dt, dt^2/2], [0, 1, dt], [0, 0, 1]],
    Q = q_j [[dt^5/20, dt^4/8, dt^3/6], [dt^4/8, dt^3/3, dt^2/2], [dt^3/6, dt^2/2, dt]],
    R = sigma^2,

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

Why constant acceleration, and ``q_j``
--------------------------------------
A filter's bandwidth ``omega`` trades noise for lag.  Its velocity noise
grows with the bandwidth (about ``sigma omega^(3/2) sqrt(dt)``) and is the
same at every speed, so it is the whole error of a slow flight; its lag is
the error a manoeuvre leaves.  The constant-velocity model (white
acceleration ``q``, :attr:`MocapFilterSettings.model` ``"constant-velocity"``,
``omega = (q / (sigma^2 dt))^(1/4)``) lags by about ``sqrt(2) a / omega``
under any sustained acceleration ``a``, so it needs a wide band (``q = 0.1
m^2/s^3``: ``omega`` about 130 rad/s at 120 Hz) and lets 27 mm/s of noise
through at 120 Hz and 0.2 mm: 9 % of a 0.3 m/s flight.  The
constant-acceleration model has no lag under a constant acceleration; it
lags only while the acceleration changes, by about ``2 j / omega^2`` under
a sustained jerk ``j`` (``omega = (q_j / (sigma^2 dt))^(1/6)``).  A drone's
jerk is bounded by its attitude dynamics: its acceleration (at most about
10 m/s^2 for a small quadrotor) changes no faster than it tilts, in about
0.1 s, so ``j <= 100 m/s^3``.  ``q_j = 5 m^2/s^5`` (``omega`` about 50
rad/s at 120 Hz and 0.2 mm) was chosen so that

* the noise stays under 5 % of 0.3 m/s: RMS velocity error 4.1 / 1.2 /
  0.7 % of 0.3 / 1 / 2 m/s on a 1 m circle at 120 Hz (3.6 / 1.1 / 0.6 % at
  240 Hz), against 8.9 / 2.8 / 2.0 % for the constant-velocity model;
* no manoeuvre whose jerk is within that bound lags more than with the
  constant-velocity model: peak velocity error (no noise) of a start to
  1 m/s at 1 / 3 / 10 m/s^2 with the acceleration built up in 0.1 s:
  7 / 22 / 82 mm/s at 120 Hz and 6 / 19 / 70 mm/s at 240 Hz, against
  8 / 23 / 74 and 7 / 22 / 71 mm/s (at 10 m/s^2 and 120 Hz, 11 % more: the
  jerk is at the bound);
* only an acceleration that jumps within one frame (a collision, a jerk of
  thousands of m/s^3) overshoots more: 0.16 m/s against 0.08 m/s at
  10 m/s^2; a velocity step (0 to 1 m/s in one frame) is within 0.1 m/s
  after 0.1 s.

A larger ``q_j`` lags less and lets more noise through (``q_j = 10``: 4.9 %
at 0.3 m/s, 120 Hz).  These numbers are checked by
``tests/lfh_casadi/estimation/test_mocap_filter.py`` and printed by
``scripts/bench_rig.py`` (the measured errors are in ``docs/rig.md``).

A new track knows its velocity after a few poses and its acceleration after
more (its prior: zero, standard deviation :data:`ACCEL_PRIOR_M_S2`): the
estimate is published after ``warmup_poses`` poses spanning at least
``warmup_s`` (0.05 s: 7 poses at 120 Hz, 13 at 240 Hz), when its velocity
error (about 28 mm/s RMS at 0.2 mm) is no larger than the
constant-velocity model's after its 5 poses.

The three axes share one 3x3 covariance (same noise and same ``dt`` on
every axis), so an update costs a few dozen flops.

Outliers, dropouts, tracking loss
---------------------------------
* A pose whose innovation exceeds both ``gate_min_m`` and ``gate_sigma``
  standard deviations of its prediction is rejected (:attr:`Update.OUTLIER`).
* ``max_rejects`` rejections in a row, or no accepted pose for
  ``max_gap_s`` (checked by :meth:`MocapFilter.check_gap` against a clock,
  and by :meth:`MocapFilter.update` against the next pose's stamp:
  :attr:`Update.RESTARTED`), mean the
  track is lost (:attr:`Update.LOST`): the filter forgets its state and
  :meth:`MocapFilter.estimate` returns ``None`` until a new track has
  taken ``warmup_poses`` poses over ``warmup_s`` (its covariance has
  converged by then).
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
    #: its stamp is more than ``max_gap_s`` after the last accepted pose's (a gap in the
    #: capture): the old track is dropped and this pose starts a new one
    RESTARTED = "restarted"


#: the models :attr:`MocapFilterSettings.model` names
MODELS = ("constant-acceleration", "constant-velocity")

#: standard deviation of a new track's acceleration prior (mean zero) [m/s^2]
ACCEL_PRIOR_M_S2 = 5.0


@dataclass(frozen=True)
class MocapFilterSettings:
    """Settings of :class:`MocapFilter` (the ``[mocap-state]`` table of a rig file)."""

    #: standard deviation of the pose's position noise [m] (OptiTrack: 0.1-0.5 mm)
    pos_noise_m: float = 0.0002
    #: the motion model: ``"constant-acceleration"`` (white jerk ``jerk_psd_m2_s5``)
    #: or ``"constant-velocity"`` (white acceleration ``accel_psd_m2_s3``)
    model: str = "constant-acceleration"
    #: spectral density ``q_j`` of the white jerk of the constant-acceleration model
    #: [m^2/s^5]; larger follows changes of acceleration faster and lets more noise through
    jerk_psd_m2_s5: float = 5.0
    #: spectral density ``q`` of the white acceleration of the constant-velocity model
    #: [m^2/s^3]; larger follows accelerations faster and lets more noise through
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
    #: a new track is published after this many accepted poses ...
    warmup_poses: int = 5
    #: ... spanning at least this long [s] (with the defaults the velocity error is then
    #: within twice its steady state at 120-240 Hz)
    warmup_s: float = 0.05

    def __post_init__(self) -> None:
        require_positive(self, "pos_noise_m", "jerk_psd_m2_s5", "accel_psd_m2_s3",
                         "gate_sigma", "max_gap_s", "max_predict_s")
        require_positive(self, "gate_min_m", "warmup_s", allow_zero=True)
        if self.model not in MODELS:
            raise ValidationError("model", f"expected one of {list(MODELS)}, got "
                                           f"{self.model!r}")
        for name in ("max_rejects", "warmup_poses"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ValidationError(name, f"expected an integer >= 1, got {v!r}")

    @property
    def order(self) -> int:
        """Number of states per axis: 3 (position, velocity, acceleration) or 2."""
        return 3 if self.model == "constant-acceleration" else 2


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
    """Kalman filter of mocap positions (see the module docstring).

    Parameters
    ----------
    settings
        Model, noise, gate, loss and warm-up thresholds.
    """

    def __init__(self, settings: MocapFilterSettings = MocapFilterSettings()) -> None:
        if not isinstance(settings, MocapFilterSettings):
            raise ValidationError("settings", f"expected MocapFilterSettings, got "
                                              f"{type(settings).__name__}")
        self.settings = settings
        self._r = settings.pos_noise_m ** 2
        self._n = settings.order
        self._q = (settings.jerk_psd_m2_s5 if self._n == 3 else settings.accel_psd_m2_s3)
        # new track: position measured, velocity unknown (100 m/s, wider than any
        # flight), acceleration near zero (a drone starts a track flying or hovering)
        self._cov0 = np.diag([self._r, 1e4, ACCEL_PRIOR_M_S2 ** 2][:self._n])
        self.reset()

    def reset(self) -> None:
        """Forget the track (the next pose starts a new one)."""
        self._x = np.zeros((self._n, 3))       # rows: position, velocity[, acceleration]
        self._cov = np.zeros((self._n, self._n))
        self._t_ns: int | None = None
        self._t0_ns = 0
        self._rejects = 0
        self._accepted = 0

    @property
    def tracking(self) -> bool:
        """Whether a track exists (it may still be warming up)."""
        return self._t_ns is not None

    @property
    def ready(self) -> bool:
        """Whether the track has converged (:meth:`estimate` returns a value)."""
        s = self.settings
        return (self._t_ns is not None and self._accepted >= s.warmup_poses
                and (self._t_ns - self._t0_ns) * 1e-9 >= s.warmup_s - 1e-9)

    @property
    def last_stamp_ns(self) -> int | None:
        """Stamp of the last accepted pose, ``None`` without a track."""
        return self._t_ns

    @property
    def vel_std_m_s(self) -> float:
        """Standard deviation of each velocity component [m/s] (inf without a track)."""
        return math.sqrt(self._cov[1, 1]) if self._t_ns is not None else math.inf

    def _transition(self, dt: float) -> np.ndarray:
        if self._n == 2:
            return np.array([[1.0, dt], [0.0, 1.0]])
        return np.array([[1.0, dt, 0.5 * dt * dt], [0.0, 1.0, dt], [0.0, 0.0, 1.0]])

    def _process_noise(self, dt: float) -> np.ndarray:
        q = self._q
        if self._n == 2:
            return q * np.array([[dt ** 3 / 3, dt ** 2 / 2], [dt ** 2 / 2, dt]])
        return q * np.array([[dt ** 5 / 20, dt ** 4 / 8, dt ** 3 / 6],
                             [dt ** 4 / 8, dt ** 3 / 3, dt ** 2 / 2],
                             [dt ** 3 / 6, dt ** 2 / 2, dt]])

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
            self._x = np.zeros((self._n, 3))
            self._x[0] = z
            self._cov = self._cov0.copy()
            self._t_ns, self._rejects, self._accepted = int(stamp_ns), 0, 1
            self._t0_ns = int(stamp_ns)
            return Update.STARTED
        if stamp_ns <= self._t_ns:
            return Update.OUT_OF_ORDER
        dt = (stamp_ns - self._t_ns) * 1e-9
        if dt > s.max_gap_s:
            self.reset()
            self.update(z, stamp_ns)
            return Update.RESTARTED
        f = self._transition(dt)
        cov = f @ self._cov @ f.T + self._process_noise(dt)
        x_pred = f @ self._x
        innov = z - x_pred[0]
        spread = cov[0, 0] + self._r
        dist = float(np.sqrt(innov @ innov))
        if dist > s.gate_min_m and dist * dist > s.gate_sigma ** 2 * spread:
            self._rejects += 1
            if self._rejects >= s.max_rejects:
                self.reset()
                return Update.LOST
            return Update.OUTLIER
        gain = cov[:, 0] / spread
        self._x = x_pred + np.outer(gain, innov)
        cov = cov - np.outer(gain, cov[0])
        self._cov = 0.5 * (cov + cov.T)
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
        pose is not extrapolated far. The prediction is the model's (with
        the constant-acceleration model: ``p + v tau + a tau^2 / 2``,
        ``v + a tau``).
        """
        if not self.ready:
            return None
        assert self._t_ns is not None
        ahead = min(max((at_ns - self._t_ns) * 1e-9, 0.0), self.settings.max_predict_s)
        x = self._transition(ahead)[:2] @ self._x
        return Estimate(x[0], x[1], int(at_ns), ahead)
