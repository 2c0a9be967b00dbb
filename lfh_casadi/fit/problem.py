r"""The learning problem: desired forces, informative samples, weights, parameterizations.

Given an annotated :class:`~lfh_casadi.session.model.Session`, :func:`build_problem`
computes the nominal forces ``F0`` (exact QPs at ``theta0``), the GP
posterior of the force scale, the desired forces
``F_wish_j = max(rho_hat(t_j), 0) F0_j``, the informative samples and the
weights, and fixes which groups get their own gains.  The problem then
evaluates the exact loss

.. math::

    L(\Theta) = \frac1n \sum_j w_j \|F_j(\Theta) - F_{wish,j}\|^2
              + \lambda \|\Theta - \Theta_0\|^2

with its exact gradient (from the QP sensitivities), over the ``n``
informative samples.

Rules that are not in the paper:

* ``rho_hat`` is clipped at 0 (a negative scale would flip the force).
* A sample is informative when its nominal QP has an active row
  (``mu > 0``), ``|F0| > f_tol`` and it was solved exactly: samples whose
  nominal constraint set was infeasible (status ``RELAXED``) or degenerate
  are left out of the fit and of the metrics and counted in ``n_excluded``.
  When another ``Theta`` makes an informative sample infeasible, its force is
  the runtime's relaxed answer (what the operator would feel).
* Saturation: when the session records the loop's ``f_max``, every force
  here (``F0``, the wish built on it, ``F(Θ)`` in the loss and its
  sensitivities) is the clipped force the operator felt
  (:func:`lfh_casadi.qp.forces.solve`). Samples whose nominal force was
  clipped stay in the loss and the metrics (an edit there asks for a
  force relative to the ``f_max`` felt, which gains can give when it is
  smaller) and are counted in ``n_saturated``; the KKT NLP, which has no
  clip, leaves them out of its start-point search
  (:mod:`lfh_casadi.fit.bilevel`).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from lfh_casadi.errors import ValidationError
from lfh_casadi.preference import gp
from lfh_casadi.qp import forces as forces_mod
from lfh_casadi.qp.status import Status
from lfh_casadi.session.model import Session

PARAMETERIZATIONS = ("nominal", "global", "grouped", "topk")
WEIGHTINGS = ("uniform", "semantic", "gp")

#: name -> (parameterization, weighting)
VARIANTS: dict[str, tuple[str, str]] = {
    "nominal": ("nominal", "uniform"),
    "global": ("global", "uniform"),
    "grouped": ("grouped", "uniform"),
    "topk": ("topk", "uniform"),
    "topk-semantic": ("topk", "semantic"),
    "topk-gp": ("topk", "gp"),
}


@dataclass(frozen=True)
class FitSettings:
    """Settings of the fit."""

    #: regularization weight λ on ‖Θ − Θ0‖²
    lam: float = 1e-4
    #: K of the top-K parameterization
    k: int = 2
    #: β of the semantic weights 1 + β Σ share
    beta: float = 1.0
    #: ε of the GP weights 1 / (σ² + ε)
    gp_eps: float = 1e-2
    #: force magnitude [N] below which a sample is not informative
    f_tol: float = 1e-4

    def __post_init__(self) -> None:
        if not (np.isfinite(self.lam) and self.lam >= 0):
            raise ValidationError("lam", f"must be >= 0, got {self.lam!r}")
        if int(self.k) != self.k or self.k < 1:
            raise ValidationError("k", f"top-K needs an integer K >= 1, got {self.k!r}")
        if not self.beta >= 0 or not self.gp_eps > 0 or not self.f_tol >= 0:
            raise ValidationError("beta", "need beta >= 0, gp_eps > 0, f_tol >= 0")


@dataclass
class Problem:
    """One variant's learning problem over the informative samples."""

    session: Session
    idx: np.ndarray            # informative sample indices (n,)
    f0: np.ndarray             # (N, d) nominal force, every sample
    f_wish: np.ndarray         # (N, d) desired force, every sample
    rho_hat: np.ndarray        # (N,)
    sigma2: np.ndarray         # (N,)
    weights: np.ndarray        # (n,) mean 1
    pmap: np.ndarray           # (G,) pair index of each group, -1 = kept at theta0
    theta0_pairs: np.ndarray   # (P, 2) regularization centre of each pair
    lam: float
    n_excluded: int
    share: np.ndarray          # (N, G) nominal multiplier share per group
    informativeness: np.ndarray  # (G,)
    #: (N,) the nominal force was clipped at the session's f_max (None: all False)
    saturated: np.ndarray | None = None

    @property
    def n_saturated(self) -> int:
        """Informative samples whose nominal force was clipped at ``f_max``."""
        return 0 if self.saturated is None else int(self.saturated[self.idx].sum())

    @property
    def n_pairs(self) -> int:
        """Number of learned (k1, k2) pairs."""
        return int(self.theta0_pairs.shape[0])

    @property
    def bounds(self) -> tuple[float, float]:
        """Ω = (k_min, k_max)."""
        return self.session.theta_bounds

    def theta_full(self, x: np.ndarray) -> np.ndarray:
        """Per-group gains (G, 2) from the learned vector ``x`` (2P,)."""
        theta = self.session.theta0.copy()
        x = np.asarray(x, dtype=float).reshape(-1, 2)
        mask = self.pmap >= 0
        theta[mask] = x[self.pmap[mask]]
        return theta

    def x0(self) -> np.ndarray:
        """Return the nominal learned vector (2P,)."""
        return self.theta0_pairs.reshape(-1).copy()

    def residuals(self, x: np.ndarray, jac: bool = False):
        """Weighted residuals whose squared norm is the exact loss (and their Jacobian)."""
        s = self.session
        res = forces_mod.solve(s, self.theta_full(x), sensitivities=jac, idx=self.idx)
        n = max(len(self.idx), 1)
        sw = np.sqrt(self.weights / n)[:, None]
        r_f = (sw * (res.force - self.f_wish[self.idx])).reshape(-1)
        x = np.asarray(x, dtype=float)
        r_reg = np.sqrt(self.lam) * (x - self.x0())
        r = np.concatenate([r_f, r_reg])
        if not jac:
            return r, res
        grp = s.group[self.idx]                       # (n, m)
        pair = np.where(grp >= 0, self.pmap[np.maximum(grp, 0)], -1)
        J = np.zeros((len(self.idx), s.d, 2 * self.n_pairs))
        for p in range(self.n_pairs):
            sel = (pair == p)[:, None, :]
            J[:, :, 2 * p] = np.sum(np.where(sel, res.dF_dk1, 0.0), axis=2)
            J[:, :, 2 * p + 1] = np.sum(np.where(sel, res.dF_dk2, 0.0), axis=2)
        J = (sw[:, :, None] * J).reshape(-1, 2 * self.n_pairs)
        J = np.concatenate([J, np.sqrt(self.lam) * np.eye(2 * self.n_pairs)])
        return r, J, res

    def restricted(self, max_samples: int) -> "Problem":
        """Return the problem on at most ``max_samples`` informative samples, evenly spaced in time.

        Returns ``self`` when it is no larger; the weights are renormalized to mean 1.
        """
        n = self.idx.size
        if n <= max_samples:
            return self
        keep = np.unique(np.linspace(0, n - 1, max_samples).round().astype(int))
        w = self.weights[keep]
        return dataclasses.replace(self, idx=self.idx[keep], weights=w / w.mean())

    def loss(self, x: np.ndarray) -> float:
        """Exact loss L(Θ) + R(Θ) at the learned vector ``x``."""
        r, _ = self.residuals(x)
        return float(r @ r)


def nominal(session: Session, settings: FitSettings = FitSettings()):
    """Nominal forces, GP posterior, desired forces and informative samples."""
    if session.annotations is None or session.annotations.m == 0:
        raise ValidationError("annotations", "the session has no edits; add them with "
                              "lfh annotate or pass --annotations FILE", session.source)
    res = forces_mod.solve(session, session.theta0)
    rho_hat, sigma2 = gp.posterior(session.annotations, session.t)
    f_wish = np.clip(rho_hat, 0.0, None)[:, None] * res.force
    clean = (res.status & (Status.RELAXED | Status.DEGENERATE | Status.BAD_INPUT
                           | Status.SOLVER_FAILED)) == 0
    active = (res.mu > 0).any(axis=1) if session.m else np.zeros(session.n, bool)
    strong = np.linalg.norm(res.force, axis=1) > settings.f_tol
    informative = active & strong & clean
    n_excluded = int(np.sum(active & strong & ~clean))
    # share of each group in the nominal multiplier mass of each sample
    mass = np.zeros((session.n, session.n_groups))
    for gidx in range(session.n_groups):
        mass[:, gidx] = np.sum(np.where(session.group == gidx, res.mu, 0.0), axis=1)
    total = mass.sum(axis=1, keepdims=True)
    share = np.divide(mass, total, out=np.zeros_like(mass), where=total > 0)
    return res, rho_hat, sigma2, f_wish, informative, n_excluded, share


def build_problem(session: Session, variant: str, settings: FitSettings = FitSettings(),
                  cache=None) -> Problem:
    """Return the learning problem of one named variant (see :data:`VARIANTS`)."""
    if variant not in VARIANTS:
        raise ValidationError("variant",
                              f"unknown variant {variant!r}; choose from {list(VARIANTS)} or 'all'")
    param, weighting = VARIANTS[variant]
    res, rho_hat, sigma2, f_wish, informative, n_excl, share = cache or nominal(session, settings)
    idx = np.flatnonzero(informative)
    f0n = np.linalg.norm(res.force, axis=1)
    info = np.sum((np.abs(rho_hat - 1.0) * f0n)[informative, None] * share[informative], axis=0)
    G = session.n_groups
    present = np.zeros(G, bool)
    if idx.size:
        grp = session.group[idx]
        present[np.unique(grp[grp >= 0])] = True
    pmap = -np.ones(G, dtype=np.int64)
    if param == "global":
        pmap[:] = 0
    elif param == "grouped":
        learn = np.flatnonzero(present)
        pmap[learn] = np.arange(len(learn))
    elif param == "topk":
        order = [g for g in np.argsort(-info, kind="stable") if present[g] and info[g] > 0]
        learn = np.array(sorted(order[: settings.k]), dtype=int)
        pmap[learn] = np.arange(len(learn))
    n_pairs = int(pmap.max(initial=-1) + 1)
    theta0_pairs = np.array([session.theta0[pmap == p].mean(axis=0)
                             for p in range(n_pairs)]).reshape(-1, 2)
    n = len(idx)
    if weighting == "uniform" or n == 0:
        w = np.ones(n)
    elif weighting == "semantic":
        learned = pmap >= 0
        w = 1.0 + settings.beta * share[idx][:, learned].sum(axis=1)
    else:
        w = 1.0 / (sigma2[idx] + settings.gp_eps)
    if n:
        w = w / w.mean()
    return Problem(session=session, idx=idx, f0=res.force, f_wish=f_wish, rho_hat=rho_hat,
                   sigma2=sigma2, weights=w, pmap=pmap, theta0_pairs=theta0_pairs,
                   lam=settings.lam, n_excluded=n_excl, share=share, informativeness=info,
                   saturated=(res.status & Status.SATURATED) != 0)


def metrics(problem: Problem, theta: np.ndarray) -> dict[str, float]:
    """Mean Error and MSE of the per-group gains ``theta`` on the informative samples."""
    idx = problem.idx
    if idx.size == 0:
        return {"mean_error": 0.0, "mse": 0.0}
    f = forces_mod.solve(problem.session, theta, idx=idx).force
    err = np.linalg.norm(f - problem.f_wish[idx], axis=1)
    return {"mean_error": float(err.mean()), "mse": float(np.mean(err**2))}
