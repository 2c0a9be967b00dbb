r"""State and logic of the preference editor ``lfh annotate`` (no plotting).

:class:`AnnotationModel` holds everything the editor knows: the sample times
and nominal forces ``F0`` of a recorded flight, the cursor (current sample),
the user's sparse edits ``(t_i, rho_i)``, the GP length scale ``r``, the
pending ``rho`` of the slider, the undo stack of deleted edits, and where the
edits are saved.  The view (:mod:`lfh_casadi.editor.view`) only translates
keys, clicks and sliders into calls on this class and draws what it reports.

The GP posterior (the same model as :func:`lfh_casadi.preference.gp.posterior`: prior
mean 1, RBF kernel, noise floored at 1e-10) is kept **incrementally**: one
kernel row ``k(t_i, t)`` over all samples is cached per edit, so

* changing an edit's ``rho`` costs one (N, M) mat-vec (the variance does not
  depend on ``rho`` and is reused);
* adding or deleting an edit computes or drops one row and refreshes the
  variance with one triangular solve;
* only a new length scale recomputes every row (and refactors ``K``).

A kernel row is evaluated only within :data:`KERNEL_CUTOFF` length scales of
its edit (beyond, ``k < 3e-18``: zero to double precision next to 1).  The
view's ±2σ band needs the variance on at most :data:`BAND_POINTS` evenly
strided samples only (:meth:`AnnotationModel.band`), which keeps an edit on a
10^4-sample flight with 100 edits at a few milliseconds;
:meth:`AnnotationModel.posterior` gives the variance at every sample.

Saving writes the edits with :func:`lfh_casadi.session.files.save_annotations` (the
TOML file ``lfh fit --annotations`` reads, written by atomic rename).  With
``autosave`` every change is written at once, so quitting never loses work.
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Callable, Sequence, Union

import numpy as np
import scipy.linalg

from lfh_casadi.errors import ValidationError
from lfh_casadi.preference import gp
from lfh_casadi.session.files import save_annotations
from lfh_casadi.session.model import (
    DEFAULT_GP_LENGTH_SCALE,
    DEFAULT_GP_NOISE,
    Annotations,
    Session,
)

log = logging.getLogger(__name__)

#: largest force scale the editor lets the user set
RHO_MAX = 5.0
#: step of up/down keys
RHO_STEP = 0.1
#: factor of the [ and ] keys on the length scale
LENGTH_SCALE_FACTOR = 1.25
#: an edit closer to the cursor than this fraction of the length scale is "at the cursor"
#: (at 1 kHz a few arrow steps from an edit change it instead of adding a conflicting one)
SNAP_FRACTION = 0.1
#: kernel rows are evaluated within this many length scales of their edit
KERNEL_CUTOFF = 9.0
#: most samples the variance band is evaluated at
BAND_POINTS = 1000

#: a camera frame source: ``t -> image`` (or ``None``), or ``(t, image)`` pairs
FrameSource = Union[Callable[[float], "np.ndarray | None"], Sequence[tuple[float, np.ndarray]]]


def _check_image(img, where: str) -> np.ndarray:
    a = np.asarray(img)
    if not (a.ndim == 2 or (a.ndim == 3 and a.shape[2] in (3, 4))) or a.size == 0:
        raise ValidationError("frames", f"{where}: expected an (H, W), (H, W, 3) or (H, W, 4) "
                                        f"image, got shape {a.shape}")
    return a


def frame_lookup(source: FrameSource | None,
                 t0: float = 0.0) -> Callable[[float], np.ndarray | None] | None:
    """Turn a frame source into a function ``t -> image or None``.

    Parameters
    ----------
    source
        ``None`` (no camera), a callable ``t -> RGB array or None`` (evaluated
        once at ``t0`` here to check what it returns), or a sequence of
        ``(t, image)`` pairs; a pair is shown from its time until the next
        one's (the first one also before its time).
    t0
        Time at which a callable is test-evaluated.
    """
    if source is None:
        return None
    if callable(source):
        first = source(float(t0))
        if first is not None:
            _check_image(first, f"frame source at t={t0}")
        return source
    pairs = sorted(((float(t), img) for t, img in source), key=lambda p: p[0])
    if not pairs:
        return None
    times = np.array([p[0] for p in pairs])
    if not np.all(np.isfinite(times)):
        raise ValidationError("frames", "frame times must be finite")
    images = [_check_image(img, f"frame at t={t}") for t, img in pairs]

    def lookup(t: float) -> np.ndarray:
        k = int(np.searchsorted(times, t, side="right")) - 1
        return images[max(k, 0)]

    return lookup


class AnnotationModel:
    """The preference editor's state (see the module docstring).

    Parameters
    ----------
    t
        (N,) sample times [s], strictly increasing.
    force0_n
        (N, d) nominal haptic force [N] at the session's gains ``theta0``.
    annotations
        Edits to start from (their length scale and noise are taken too).
    out
        File the edits are saved to (``save()`` without a path, autosave).
    autosave
        Save to ``out`` after every change.
    length_scale
        GP length scale [s] when ``annotations`` is ``None``.
    """

    def __init__(self, t: np.ndarray, force0_n: np.ndarray, annotations: Annotations | None = None,
                 out: str | Path | None = None, autosave: bool = True,
                 length_scale: float = DEFAULT_GP_LENGTH_SCALE) -> None:
        t = np.asarray(t, dtype=float).reshape(-1)
        f0 = np.asarray(force0_n, dtype=float)
        if t.size < 1 or not np.all(np.isfinite(t)) or np.any(np.diff(t) <= 0):
            raise ValidationError("t", "expected finite, strictly increasing sample times (N >= 1)")
        if f0.ndim != 2 or f0.shape[0] != t.size or not np.all(np.isfinite(f0)):
            raise ValidationError("force0_n",
                                  f"expected a finite ({t.size}, d) array, got {f0.shape}")
        self.t = t
        self.force0_n = f0
        self.norm0_n = np.linalg.norm(f0, axis=1)
        self.duration = float(t[-1] - t[0])
        dt = float(np.median(np.diff(t))) if t.size > 1 else 1.0
        #: half a sample period [s]: the least distance of "at the cursor" (see :attr:`snap`)
        self.tolerance = 0.5 * dt
        #: admissible length scales [s]
        self.length_scale_range = (max(dt, 1e-6), max(10.0 * dt, self.duration, 1e-3))
        self.out = None if out is None else Path(out)
        self.autosave = autosave
        self.index = 0
        self.rho_pending = 1.0
        self.version = 0          # bumped on every change of the edits or r
        self.dirty = False        # changed since the last save
        self.last_saved: Path | None = None
        self._undo: list[tuple[float, float]] = []
        self.noise = DEFAULT_GP_NOISE
        r = length_scale
        self._et: list[float] = []
        self._erho: list[float] = []
        if annotations is not None:
            self.noise = annotations.noise
            r = annotations.length_scale
            self._et = [float(x) for x in annotations.t]
            self._erho = [float(x) for x in annotations.rho]
        if not (np.isfinite(r) and r > 0):
            raise ValidationError("length_scale", f"must be > 0 [s], got {r!r}")
        self.length_scale = float(np.clip(r, *self.length_scale_range))
        self._buf = np.zeros((0, t.size))      # kernel row per edit (self._et order) + spare
        self._kinv = np.zeros((0, 0))          # (K + noise I)^-1, kept up to date
        self._mean: np.ndarray | None = None   # rho_hat at every sample
        self._var: np.ndarray | None = None    # sigma2 at every sample (on demand)
        self._band: tuple[np.ndarray, np.ndarray] | None = None
        self._rebuild_rows()

    # ------------------------------------------------------------- cursor

    @classmethod
    def from_session(cls, session: Session, annotations: Annotations | None = None,
                     **kwargs) -> "AnnotationModel":
        """Build a model on a session: ``F0`` is solved at ``session.theta0``.

        ``annotations`` defaults to the session's own edits.
        """
        from lfh_casadi.qp.forces import solve

        f0 = solve(session, session.theta0).force
        ann = annotations if annotations is not None else session.annotations
        return cls(session.t, f0, ann, **kwargs)

    @property
    def n(self) -> int:
        """Number of samples."""
        return int(self.t.size)

    @property
    def t_now(self) -> float:
        """Time at the cursor [s]."""
        return float(self.t[self.index])

    def set_index(self, index: int) -> bool:
        """Move the cursor to sample ``index`` (clipped); True if it moved."""
        i = int(np.clip(index, 0, self.n - 1))
        moved = i != self.index
        self.index = i
        at = self.edit_at_cursor()
        if moved and at is not None:
            self.rho_pending = self._erho[at]
        return moved

    def step(self, k: int) -> bool:
        """Move the cursor by ``k`` samples."""
        return self.set_index(self.index + k)

    def nearest_index(self, t: float) -> int:
        """Index of the sample closest to time ``t``."""
        k = int(np.searchsorted(self.t, t))
        if k <= 0:
            return 0
        if k >= self.n:
            return self.n - 1
        return k if self.t[k] - t < t - self.t[k - 1] else k - 1

    def seek(self, t: float) -> bool:
        """Move the cursor to the sample closest to time ``t``."""
        return self.set_index(self.nearest_index(t))

    # -------------------------------------------------------------- edits

    @property
    def m(self) -> int:
        """Number of edits."""
        return len(self._et)

    @property
    def edits(self) -> list[tuple[float, float]]:
        """The edits ``(t, rho)`` sorted by time."""
        return sorted(zip(self._et, self._erho, strict=True))

    @property
    def snap(self) -> float:
        """Edits within this of the cursor are at the cursor [s].

        ``max(half a sample, SNAP_FRACTION * r)``: two edits closer than a
        tenth of the length scale are one point to the GP (kernel 0.995), and
        if they disagree its mean overshoots wildly; so ↑/↓ near an edit
        change that edit (at its own time) instead of adding another.
        """
        return max(self.tolerance, SNAP_FRACTION * self.length_scale)

    def edit_at_cursor(self) -> int | None:
        """Return the internal slot of the edit at the cursor (within :attr:`snap`), if any."""
        return self._slot_near(self.t_now, self.snap)

    def edit_time_at_cursor(self) -> float | None:
        """Return the time [s] of the edit at the cursor, if any."""
        at = self.edit_at_cursor()
        return None if at is None else self._et[at]

    def _slot_near(self, t: float, within: float = np.inf) -> int | None:
        if not self._et:
            return None
        d = np.abs(np.asarray(self._et) - t)
        k = int(np.argmin(d))
        return k if d[k] <= within else None

    def rho_at_cursor(self) -> float:
        """Return the edit's ``rho`` at the cursor, or the GP's ``rho_hat`` there."""
        at = self.edit_at_cursor()
        return self._erho[at] if at is not None else float(self.rho_hat()[self.index])

    def set_rho(self, rho: float) -> bool:
        """Set ``rho`` at the cursor: update the edit there or create one."""
        rho = float(np.clip(rho, 0.0, RHO_MAX))
        if not np.isfinite(rho):
            raise ValidationError("rho", "force scale must be finite")
        self.rho_pending = rho
        at = self.edit_at_cursor()
        if at is not None:
            if self._erho[at] == rho:
                return False
            self._erho[at] = rho
            self._mean = None   # K and the variance do not depend on rho
        else:
            self._append(self.t_now, rho)
        self._changed()
        return True

    def nudge_rho(self, delta: float) -> bool:
        """``rho`` at the cursor plus ``delta`` (from the edit there or from ``rho_hat``)."""
        return self.set_rho(round(self.rho_at_cursor() + delta, 3))

    def add_edit(self) -> bool:
        """Put an edit at the cursor with the pending (slider) ``rho``."""
        return self.set_rho(self.rho_pending)

    def delete_nearest(self, t: float | None = None) -> tuple[float, float] | None:
        """Delete the edit closest to ``t`` (default: the cursor); it can be undone."""
        k = self._slot_near(self.t_now if t is None else float(t))
        if k is None:
            return None
        removed = (self._et[k], self._erho[k])
        self._remove(k)
        self._undo.append(removed)
        self._changed()
        return removed

    def undo_delete(self) -> tuple[float, float] | None:
        """Restore the most recently deleted edit."""
        if not self._undo:
            return None
        t, rho = self._undo.pop()
        self._append(t, rho)
        self._changed()
        return t, rho

    @property
    def can_undo(self) -> bool:
        """A deleted edit can be restored."""
        return bool(self._undo)

    # ------------------------------------------------------- length scale

    def set_length_scale(self, r: float) -> bool:
        """Set the GP length scale [s] (clipped to :attr:`length_scale_range`)."""
        if not np.isfinite(r) or r <= 0:
            raise ValidationError("length_scale", f"must be > 0 [s], got {r!r}")
        r = float(np.clip(r, *self.length_scale_range))
        if r == self.length_scale:
            return False
        self.length_scale = r
        self._rebuild_rows()
        self._changed()
        return True

    def scale_length_scale(self, factor: float) -> bool:
        """Multiply the length scale by ``factor``."""
        return self.set_length_scale(self.length_scale * factor)

    # ----------------------------------------------------------------- GP

    @property
    def _rows(self) -> np.ndarray:
        return self._buf[: self.m]

    def _fill_row(self, k: int, te: float) -> None:
        row = self._buf[k]
        row[:] = 0.0
        w = KERNEL_CUTOFF * self.length_scale
        a, b = np.searchsorted(self.t, [te - w, te + w])
        row[a:b] = gp.rbf([te], self.t[a:b], self.length_scale)[0]

    def _append(self, t: float, rho: float) -> None:
        k = self.m
        if k >= self._buf.shape[0]:
            grown = np.zeros((max(8, 2 * self._buf.shape[0]), self.n))
            grown[:k] = self._buf[:k]
            self._buf = grown
        self._fill_row(k, t)
        # bordered inverse: K' = [[K, c], [c^T, d]] -> O(M^2), no factorization
        c = gp.rbf(self._et, [t], self.length_scale)[:, 0]
        d = 1.0 + max(self.noise, gp.NOISE_FLOOR)
        v = np.einsum("ab,b->a", self._kinv, c)
        schur = d - float(c @ v)
        kinv = np.empty((k + 1, k + 1))
        kinv[:k, :k] = self._kinv + np.multiply.outer(v, v) / schur
        kinv[:k, k] = kinv[k, :k] = -v / schur
        kinv[k, k] = 1.0 / schur
        self._kinv = kinv
        self._et.append(float(t))
        self._erho.append(float(rho))
        self._invalidate(variance=True)

    def _remove(self, k: int) -> None:
        # move the last edit into slot k (the internal order is free), and
        # downdate the inverse: drop row/column k of K^-1 via its Schur complement
        last = self.m - 1
        order = list(range(last + 1))
        order[k] = last
        order = order[:last]
        b = self._kinv[order, k]
        self._kinv = self._kinv[np.ix_(order, order)] - np.multiply.outer(b, b) / self._kinv[k, k]
        self._buf[k] = self._buf[last]
        self._et[k], self._erho[k] = self._et[last], self._erho[last]
        del self._et[last], self._erho[last]
        self._invalidate(variance=True)

    def _rebuild_rows(self) -> None:
        if self._buf.shape[0] < self.m:
            self._buf = np.zeros((max(8, 2 * self.m), self.n))
        for k, te in enumerate(self._et):
            self._fill_row(k, te)
        if self._et:  # a fresh factorization (also resets any drift of the updates)
            kxx = gp.gram(self._et, self.length_scale, self.noise)
            chol = scipy.linalg.cho_factor(kxx, lower=True, check_finite=False)
            self._kinv = scipy.linalg.cho_solve(chol, np.eye(self.m), check_finite=False)
        else:
            self._kinv = np.zeros((0, 0))
        self._invalidate(variance=True)

    def _invalidate(self, variance: bool) -> None:
        self._mean = None
        if variance:
            self._var = None
            self._band = None

    def rho_hat(self) -> np.ndarray:
        """(N,) GP posterior mean of ``rho`` at every sample."""
        if self._mean is None:
            if not self._et:
                self._mean = np.ones(self.n)
            else:
                alpha = np.einsum("ab,b->a", self._kinv, np.asarray(self._erho) - 1.0)
                # einsum, not BLAS: memory-bound either way, and no thread start-up
                self._mean = 1.0 + np.einsum("i,ij->j", alpha, self._rows)
        return self._mean

    def _variance(self, idx: np.ndarray) -> np.ndarray:
        # sigma2_j = 1 - k_j^T K^-1 k_j, summed edit by edit over each edit's
        # window only (k_aj = 0 outside it): O(M^2 W) elementwise work, no
        # BLAS call that would start threads for a few microseconds of work
        if not self._et:
            return np.ones(idx.size)
        kinv = self._kinv
        rows = self._rows[:, idx]
        tb = self.t[idx]
        te = np.asarray(self._et)
        w = KERNEL_CUTOFF * self.length_scale
        lo = np.searchsorted(tb, te - w)
        hi = np.searchsorted(tb, te + w)
        quad = np.zeros(idx.size)
        for a in range(self.m):
            win = slice(lo[a], hi[a])
            near = np.flatnonzero(np.abs(te - te[a]) < 2.0 * w)  # edits whose windows overlap
            quad[win] += rows[a, win] * np.einsum("b,bj->j", kinv[a, near], rows[near, win])
        return np.clip(1.0 - quad, 0.0, None)

    def posterior(self) -> tuple[np.ndarray, np.ndarray]:
        """GP posterior mean ``rho_hat`` and variance ``sigma2`` at every sample.

        Equal to :func:`lfh_casadi.preference.gp.posterior` of :meth:`annotations`.
        """
        if self._var is None:
            self._var = self._variance(np.arange(self.n))
        return self.rho_hat(), self._var

    def sigma2_at(self, index: int) -> float:
        """Posterior variance at one sample (O(M^2))."""
        if not self._et:
            return 1.0
        k = self._rows[:, index]
        return float(max(0.0, 1.0 - k @ np.einsum("ab,b->a", self._kinv, k)))

    @property
    def band_index(self) -> np.ndarray:
        """Samples the ±2σ band is evaluated at (every sample up to :data:`BAND_POINTS`)."""
        stride = max(1, -(-self.n // BAND_POINTS))
        idx = np.arange(0, self.n, stride)
        return idx if idx[-1] == self.n - 1 else np.append(idx, self.n - 1)

    def band(self) -> tuple[np.ndarray, np.ndarray]:
        """``(index, sigma2)``: the posterior variance at :attr:`band_index`."""
        if self._band is None:
            idx = self.band_index
            var = self._var[idx] if self._var is not None else self._variance(idx)
            self._band = (idx, var)
        return self._band

    @property
    def edited_norm_n(self) -> np.ndarray:
        """(N,) edited force magnitude ``rho_hat * |F0|`` [N]."""
        return self.rho_hat() * self.norm0_n

    def edited_force_n(self, index: int | None = None) -> np.ndarray:
        """Edited force ``rho_hat * F0`` [N] at a sample (default: the cursor)."""
        i = self.index if index is None else index
        return self.rho_hat()[i] * self.force0_n[i]

    # ---------------------------------------------------------------- I/O

    def annotations(self) -> Annotations:
        """Return the edits and GP settings as :class:`~lfh_casadi.session.model.Annotations`."""
        return Annotations(np.asarray(self._et, dtype=float), np.asarray(self._erho, dtype=float),
                           self.length_scale, self.noise)

    def save(self, path: str | Path | None = None) -> Path:
        """Write the edits to ``path`` (default: ``out``) as annotations TOML."""
        target = Path(path) if path is not None else self.out
        if target is None:
            raise ValidationError("out", "no file to save to; pass --out ANNOTATIONS")
        save_annotations(self.annotations(), target)
        self.last_saved = target
        if target == self.out:
            self.dirty = False
        log.debug("saved %d edits to %s", self.m, target)
        return target

    def _changed(self) -> None:
        self.version += 1
        self.dirty = True
        if self.autosave and self.out is not None:
            self.save()
