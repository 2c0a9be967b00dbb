r"""Refit one variant of a session for new edits, fast enough to run while the user edits.

:class:`SessionRefit` is what ``lfh annotate --refit VARIANT`` runs in the
background after each edit.  Everything that does not depend on the edits
is computed once, when it is built: the nominal QPs at ``theta0``, the
informative samples and the multiplier shares (:func:`~lfh_casadi.fit.problem.nominal`).
Each call then

1. takes the GP mean ``rho_hat`` at every sample (the editor's own, which it
   keeps incrementally, or :func:`lfh_casadi.preference.gp.posterior` of the
   edits; the variance is computed only for the ``gp`` weighting),
2. builds the variant's problem on that cache
   (:func:`~lfh_casadi.fit.problem.build_problem`: the same desired forces,
   informative samples, top-K choice and weights as ``lfh fit``),
3. fits it on at most ``max_samples`` informative samples (the bilevel
   fit's own subset: evenly spaced in time plus samples of every learned
   pair): with :func:`~lfh_casadi.fit.bilevel.fit_bilevel` (screened
   starts, the KKT NLP, the exact polish: ``lfh fit``'s result when all
   samples are used) at the first call, when the learned groups change and
   every :data:`FULL_EVERY` calls; otherwise (``warm``) by the exact polish
   alone (:func:`~lfh_casadi.fit.bilevel.polish`) from the previous call's
   gains, which follows the optimum as the edits change,
4. solves the exact QPs at the fitted gains on **every** sample: the force
   ``F(Θ̂)`` the editor draws, and the MSE on all informative samples.

The bilevel fit's KKT NLP takes the desired forces as parameters and is
cached by structure, so from the second call on a refit reuses its Ipopt
instances.  On a 10⁴-sample flight (3950 informative samples) a full
refit of ``topk`` costs about 0.2 s this way; a warm one's fit 7–80 ms
(plus about 50 ms for the problem and the exact QPs on every sample), for
the same gains as the full refit to 3 decimals over ten successive edits; fitting all informative
samples costs 0.5 to 0.8 s for the same MSE reduction to 0.1 point
(``scripts/bench_annotate.py`` prints both).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from lfh_casadi.errors import ValidationError
from lfh_casadi.fit import bilevel
from lfh_casadi.fit.problem import VARIANTS, FitSettings, build_problem, nominal
from lfh_casadi.preference import gp
from lfh_casadi.qp import forces as forces_mod
from lfh_casadi.session.model import Annotations, Session

#: informative samples a live refit fits on at most (0: all)
DEFAULT_MAX_SAMPLES = 200
#: a warm refit runs the full bilevel fit at least every this many calls
FULL_EVERY = 8


@dataclass
class LiveFit:
    """One refit's gains and the exact force they give."""

    variant: str
    #: (G, 2) per-group gains ``(k1, k2)``
    theta: np.ndarray
    #: (N, d) exact force [N] at ``theta`` at every sample
    force_n: np.ndarray
    #: names of the groups with their own fitted gains (the rest keep ``theta0``)
    learned_groups: list[str]
    #: MSE [N²] of ``theta`` and of ``theta0`` on all informative samples
    mse: float
    nominal_mse: float
    #: informative samples, and how many of them the fit used
    n_informative: int
    n_fitted: int
    #: wall time of the call [s]
    seconds: float
    info: dict = field(default_factory=dict)

    @property
    def mse_reduction_pct(self) -> float:
        """``100 (1 - mse / nominal_mse)`` (0 when the nominal MSE is 0)."""
        return 100.0 * (1.0 - self.mse / self.nominal_mse) if self.nominal_mse > 0 else 0.0


class SessionRefit:
    """Refit ``variant`` of ``session`` for any edits (see the module docstring).

    Parameters
    ----------
    session
        The flight (its own edits are not used: each call brings its edits).
    variant
        A name of :data:`lfh_casadi.fit.problem.VARIANTS`.
    settings
        Fit settings (as ``lfh fit``'s).
    max_samples
        Informative samples the fit uses at most (0: all).
    warm
        Start from the previous call's gains (see the module docstring);
        False: every call is the full bilevel fit.
    """

    def __init__(self, session: Session, variant: str = "topk",
                 settings: FitSettings = FitSettings(),
                 max_samples: int = DEFAULT_MAX_SAMPLES, warm: bool = True) -> None:
        if variant not in VARIANTS:
            raise ValidationError("variant", f"unknown variant {variant!r}; choose from "
                                  f"{list(VARIANTS)}")
        if int(max_samples) != max_samples or max_samples < 0:
            raise ValidationError("max_samples", f"expected an integer >= 0, got {max_samples!r}")
        self.session = session
        self.variant = variant
        self.settings = settings
        self.max_samples = int(max_samples)
        self.warm = bool(warm)
        self._last: tuple[bytes, np.ndarray] | None = None   # (learned pairs, x) of the last fit
        self._since_full = 0
        # the parts of nominal() that do not depend on the edits (one placeholder edit
        # at rho = 1 satisfies its check; its GP results are replaced on every call)
        probe = Annotations(np.array([session.t[0]]), np.ones(1))
        res, _, _, _, informative, n_excluded, share = nominal(
            session.with_annotations(probe), settings)
        self._res, self._informative, self._n_excluded, self._share = (
            res, informative, n_excluded, share)
        self._norm0 = np.linalg.norm(res.force, axis=1)

    @property
    def n_informative(self) -> int:
        """Informative samples of the session (they do not depend on the edits)."""
        return int(self._informative.sum())

    def cache(self, annotations: Annotations,
              rho_hat: np.ndarray | None = None) -> tuple:
        """Return :func:`~lfh_casadi.fit.problem.nominal`'s result for ``annotations``.

        With ``rho_hat`` (the GP mean at every sample) the GP is not evaluated,
        unless the variant's weighting needs its variance; otherwise the
        variance is NaN (no other weighting reads it).
        """
        s = self.session
        weighting = VARIANTS[self.variant][1]
        if rho_hat is None or weighting == "gp":
            rho_hat, sigma2 = gp.posterior(annotations, s.t)
        else:
            rho_hat = np.asarray(rho_hat, dtype=float).reshape(-1)
            if rho_hat.shape != (s.n,) or not np.all(np.isfinite(rho_hat)):
                raise ValidationError("rho_hat", f"expected {s.n} finite values, got shape "
                                      f"{rho_hat.shape}")
            sigma2 = np.full(s.n, np.nan)
        f_wish = np.clip(rho_hat, 0.0, None)[:, None] * self._res.force
        return (self._res, rho_hat, sigma2, f_wish, self._informative, self._n_excluded,
                self._share)

    def __call__(self, annotations: Annotations, rho_hat: np.ndarray | None = None) -> LiveFit:
        """Fit the variant to ``annotations`` and solve the exact force at the fitted gains.

        Parameters
        ----------
        annotations
            The edits and the GP's length scale and noise.
        rho_hat
            (N,) GP mean of ``annotations`` at every sample, if already known.
        """
        t0 = time.perf_counter()
        s = self.session.with_annotations(annotations)
        cache = self.cache(annotations, rho_hat)
        f_wish, idx = cache[3], np.flatnonzero(self._informative)
        err0 = np.linalg.norm(self._res.force[idx] - f_wish[idx], axis=1)
        nominal_mse = float(np.mean(err0**2)) if idx.size else 0.0
        info: dict = {}
        if annotations.m == 0 or self.variant == "nominal":
            theta, n_fit = s.theta0.copy(), 0
            learned: list[str] = []
            info["note"] = "no edits" if annotations.m == 0 else "nominal: theta0"
        else:
            prob = build_problem(s, self.variant, self.settings, cache=cache)
            sub = prob if self.max_samples == 0 else bilevel._kkt_subset(prob, self.max_samples)
            key = prob.pmap.tobytes()
            t_fit = time.perf_counter()
            if (self.warm and self._last is not None and self._last[0] == key
                    and self._since_full < FULL_EVERY - 1 and sub.idx.size and prob.n_pairs):
                x, _ = bilevel.polish(sub, self._last[1])
                self._since_full += 1
                info = {"fit": "warm"}
            else:
                res = bilevel.fit_bilevel(sub)
                x, self._since_full = res.x, 0
                info = {"fit": "full", "nlp_cached": res.info.get("nlp_cached")}
                if "note" in res.info:
                    info["note"] = res.info["note"]
            info["fit_seconds"] = time.perf_counter() - t_fit
            self._last = (key, np.asarray(x, dtype=float).copy())
            theta, n_fit = prob.theta_full(x), int(sub.idx.size)
            learned = [s.group_names[g] for g in np.flatnonzero(prob.pmap >= 0)]
        force = forces_mod.solve(s, theta).force
        err = np.linalg.norm(force[idx] - f_wish[idx], axis=1)
        mse = float(np.mean(err**2)) if idx.size else 0.0
        return LiveFit(self.variant, theta, force, learned, mse, nominal_mse, int(idx.size), n_fit,
                       time.perf_counter() - t0, info)
