r"""Fitting the gains: the bilevel NLP (Ipopt) and the first-order DiffQP baseline.

**Bilevel** (:func:`fit_bilevel`).  Every informative sample's QP is replaced
by its KKT conditions on unit-scaled rows.  With the multipliers ``lam`` of
all rows stacked, ``u_j = u_ref_j + sum_r n_r lam_r`` and the row slacks

.. math::  s = c + M\theta + K\lambda,\qquad s \ge 0,\ \lambda \ge 0,\
           \lambda_r s_r \le \tau

are linear in ``(theta, lam)`` (``M`` maps the learned gains into the rows,
``K`` is the block-diagonal Gram matrix of each sample's unit normals).  The
force is ``F = k_f N lam``, so the objective is a convex quadratic and the
only non-convexity is the relaxed complementarity.  Ipopt solves a sequence
of ``tau`` values, each warm-started from the last; the first start point is
the exact QP solution at the start ``theta`` (a feasible point, pushed into
the interior by Ipopt).  Candidate starts are screened on the exact loss
(cheap batched QPs on at most ``max_screen_samples`` informative samples) and
the best ``n_starts`` solved (further ones up to ``n_polished`` are only
polished); the KKT NLP only has to find the basin, so it
uses at most ``max_kkt_samples`` informative samples, evenly spaced in time
(its cost stays fixed as N grows).  Each result is re-evaluated with exact QPs
on all informative samples and polished on the exact loss by
bounded least squares with the exact sensitivities.  The reported
loss is always the exact one.

**DiffQP** (:func:`fit_diffqp`).  The paper's method: Adam on ``theta`` with
the gradient from the QP sensitivities, projected onto Ω, 120 epochs.
"""

from __future__ import annotations

import dataclasses
import hashlib
import threading
import time
from collections import OrderedDict
from dataclasses import dataclass, field

import casadi as ca
import numpy as np
import scipy.optimize
import scipy.sparse as sp

from lfh_casadi.fit.problem import Problem
from lfh_casadi.qp.forces import solve

#: expand the NLP to SX (faster evaluation, slower construction)
EXPAND = False


@dataclass
class FitResult:
    """Outcome of one fit."""

    #: (G, 2) per-group gains
    theta: np.ndarray
    #: the learned vector (2P,)
    x: np.ndarray
    #: exact loss L + R at x
    loss: float
    method: str
    seconds: float
    info: dict = field(default_factory=dict)


@dataclass(frozen=True)
class BilevelSettings:
    """Settings of the bilevel fit."""

    #: complementarity relaxations, relative to the square of the row scale
    taus: tuple[float, ...] = (1e-2, 1e-4, 1e-6)
    #: candidate starts screened on the exact loss (besides theta0)
    n_candidates: int = 24
    #: starts solved with Ipopt (the best screened ones); the other screened
    #: starts up to ``n_polished`` are polished on the exact loss only
    n_starts: int = 1
    #: screened starts polished on the exact loss (the Ipopt ones included)
    n_polished: int = 1
    #: Ipopt iteration limit per tau
    max_iter: int = 300
    #: Ipopt tolerance of the intermediate tau
    stage_tol: float = 1e-5
    #: Ipopt tolerance of the last tau
    final_tol: float = 1e-8
    #: Ipopt's push of the start point into the interior (``bound_push`` and
    #: ``bound_frac``): the exact QP start lies on the bounds
    bound_push: float = 1e-2
    #: polish the result on the exact loss
    polish: bool = True
    #: above this many KKT rows only the first start is solved with Ipopt
    large_rows: int = 20000
    #: the KKT NLP uses at most this many informative samples, evenly spaced
    #: in time; it only has to find the basin: the polish and the reported
    #: loss always use all of them (keeps the Ipopt part a fixed cost; the
    #: exact evaluations grow linearly in N)
    max_kkt_samples: int = 60
    #: the screening of the candidate starts uses at most this many
    #: informative samples, evenly spaced in time
    max_screen_samples: int = 120
    seed: int = 0


def _kkt_data(problem: Problem):
    """Constant matrices of the KKT model over the informative samples' rows."""
    s = problem.session
    idx = problem.idx
    used = s.used[idx]
    j_of, i_of = np.nonzero(used)                  # row -> (local sample, slot)
    samp = idx[j_of]
    g = s.grad_h[samp, i_of]                       # (R, d)
    gn = np.linalg.norm(g, axis=1)
    nrm = g / gn[:, None]
    xv = s.x_v[samp]
    quad = np.einsum("ri,rij,rj->r", xv, s.hess_h[samp, i_of], xv)
    dh = s.h[samp, i_of] / gn
    dv = np.einsum("ri,ri->r", g, xv) / gn
    c = quad / gn + np.einsum("ri,ri->r", nrm, s.u_ref[samp])
    grp = s.group[samp, i_of]
    pair = problem.pmap[grp]
    fixed = pair < 0
    c = c + np.where(fixed, s.theta0[grp, 0] * dh + s.theta0[grp, 1] * dv, 0.0)
    R, P, d, n = len(samp), problem.n_pairs, s.d, len(idx)
    rows = np.flatnonzero(~fixed)
    M = sp.coo_matrix(
        (np.concatenate([dh[rows], dv[rows]]),
         (np.concatenate([rows, rows]), np.concatenate([2 * pair[rows], 2 * pair[rows] + 1]))),
        shape=(R, 2 * P)).tocsc()
    # block-diagonal Gram matrix of the unit normals of each sample
    starts = np.concatenate([[0], np.cumsum(used.sum(axis=1))])
    ki, kj, kv = [], [], []
    for cnt in np.unique(np.diff(starts)):
        if cnt == 0:
            continue
        blocks = np.flatnonzero(np.diff(starts) == cnt)
        base = starts[blocks][:, None] + np.arange(cnt)[None, :]          # (b, cnt)
        nb = nrm[base]                                                     # (b, cnt, d)
        gram = np.einsum("bid,bjd->bij", nb, nb)
        ki.append(np.repeat(base, cnt, axis=1).reshape(-1))
        kj.append(np.tile(base, (1, cnt)).reshape(-1))
        kv.append(gram.reshape(-1))
    K = sp.coo_matrix((np.concatenate(kv), (np.concatenate(ki), np.concatenate(kj))),
                      shape=(R, R)).tocsc() if ki else sp.csc_matrix((R, R))
    Nm = sp.coo_matrix((nrm.reshape(-1), (np.repeat(j_of * d, d) + np.tile(np.arange(d), R),
                                          np.repeat(np.arange(R), d))), shape=(n * d, R)).tocsc()
    return dict(c=c, M=M, K=K, N=Nm, gn=gn, j_of=j_of, i_of=i_of, R=R)


def _dm(a: sp.spmatrix) -> ca.DM:
    a = a.tocsc()
    a.sort_indices()
    return ca.DM(ca.Sparsity(a.shape[0], a.shape[1], a.indptr.tolist(), a.indices.tolist()),
                 a.data.tolist())


class _BilevelNLP:
    """The relaxed KKT NLP of a problem, built once and solved for several tau and starts.

    The desired forces and the weights are parameters (with ``tau``), so one
    instance serves every problem of the same structure (see :func:`_nlp_for`):
    a refit after an edit reuses the Ipopt instances.
    """

    def __init__(self, problem: Problem, settings: BilevelSettings, data: dict | None = None,
                 ) -> None:
        self.p, self.settings = problem, settings
        data = _kkt_data(problem) if data is None else data
        self.data = data
        self.lock = threading.Lock()
        s = problem.session
        R, P = data["R"], problem.n_pairs
        self.R, self.P = R, P
        x = ca.MX.sym("x", 2 * P + 2 * R)
        theta, lam, slack = x[: 2 * P], x[2 * P: 2 * P + R], x[2 * P + R:]
        n = max(len(problem.idx), 1)
        w = ca.MX.sym("w", n * s.d)
        fw = ca.MX.sym("fw", n * s.d)
        f = s.k_f * ca.mtimes(_dm(data["N"]), lam)
        e = f - fw
        obj = ca.sum1(w * e * e) / n + problem.lam * ca.sumsqr(theta - problem.x0())
        g_eq = slack - (ca.DM(data["c"]) + ca.mtimes(_dm(data["M"]), theta)
                        + ca.mtimes(_dm(data["K"]), lam))
        tau = ca.MX.sym("tau")
        g_cc = lam * slack - tau
        nlp = {"x": x, "p": ca.vertcat(tau, w, fw), "f": obj, "g": ca.vertcat(g_eq, g_cc)}
        def options(tol: float) -> dict:
            return {"print_time": False, "expand": EXPAND, "ipopt": {
                "print_level": 0, "sb": "yes", "max_iter": settings.max_iter, "tol": tol,
                "acceptable_tol": 100 * tol, "mu_strategy": "adaptive",
                "warm_start_init_point": "yes", "warm_start_bound_push": 1e-9,
                "warm_start_mult_bound_push": 1e-9, "bound_push": settings.bound_push,
                "bound_frac": settings.bound_push,
                "mu_init": 1e-4,
            }}

        # intermediate tau only need to move towards the right basin: loose tolerance
        # (one Ipopt instance per tolerance, built on first use)
        self._nlp, self._options, self._solvers = nlp, options, {}
        lo, hi = problem.bounds
        self.lbx = np.concatenate([np.full(2 * P, lo), np.zeros(2 * R)])
        self.ubx = np.concatenate([np.full(2 * P, hi), np.full(2 * R, np.inf)])
        self.lbg = np.concatenate([np.zeros(R), np.full(R, -np.inf)])
        self.ubg = np.zeros(2 * R)
        ur = np.linalg.norm(s.u_ref[problem.idx], axis=1)
        self.scale2 = float(np.mean(ur) + 1e-3) ** 2 if len(ur) else 1.0

    def solver(self, tol: float) -> ca.Function:
        """Return the Ipopt instance with tolerance ``tol`` (built once)."""
        if tol not in self._solvers:
            self._solvers[tol] = ca.nlpsol(f"lfh_bilevel_{len(self._solvers)}", "ipopt",
                                           self._nlp, self._options(tol))
        return self._solvers[tol]

    def start_point(self, xt: np.ndarray, problem: Problem | None = None) -> np.ndarray:
        """Exact QP solution at ``xt`` as a feasible NLP point."""
        p, data = problem or self.p, self.data
        res = solve(p.session, p.theta_full(xt), idx=p.idx)
        lam = res.mu[data["j_of"], data["i_of"]] * data["gn"]
        lam = np.maximum(lam, 0.0)
        slack = data["c"] + data["M"] @ xt + data["K"] @ lam
        return np.concatenate([xt, lam, np.maximum(slack, 0.0)])

    def solve(self, xt: np.ndarray, problem: Problem | None = None) -> tuple[np.ndarray, dict]:
        """Solve the tau sequence from the learned vector ``xt`` (for ``problem``'s wishes)."""
        problem = problem or self.p
        with self.lock:
            return self._solve(xt, problem)

    def _solve(self, xt: np.ndarray, problem: Problem) -> tuple[np.ndarray, dict]:
        x0 = self.start_point(xt, problem)
        d = problem.session.d
        values = np.concatenate([np.repeat(problem.weights, d),
                                 problem.f_wish[problem.idx].reshape(-1)])
        lam_g, lam_x = None, None
        stats = []
        for k, tau in enumerate(self.settings.taus):
            last = k == len(self.settings.taus) - 1
            solver = self.solver(self.settings.final_tol if last else self.settings.stage_tol)
            args = dict(x0=x0, p=np.concatenate([[tau * self.scale2], values]), lbx=self.lbx,
                        ubx=self.ubx, lbg=self.lbg, ubg=self.ubg)
            if lam_g is not None:
                args.update(lam_g0=lam_g, lam_x0=lam_x)
            sol = solver(**args)
            st = solver.stats()
            stats.append({"tau": tau, "status": st["return_status"], "iter": st["iter_count"]})
            if not np.all(np.isfinite(np.array(sol["x"]))):
                break
            x0, lam_g, lam_x = np.array(sol["x"]).reshape(-1), sol["lam_g"], sol["lam_x"]
        lo, hi = problem.bounds
        return np.clip(x0[: 2 * self.P], lo, hi), {"ipopt": stats}


#: recently built NLPs by structure (see :func:`_nlp_for`)
_NLP_CACHE: OrderedDict[str, _BilevelNLP] = OrderedDict()
_NLP_CACHE_SIZE = 4
_NLP_CACHE_LOCK = threading.Lock()


def _nlp_for(problem: Problem, settings: BilevelSettings) -> tuple[_BilevelNLP, bool]:
    """Return the relaxed KKT NLP of ``problem`` and whether it came from the cache.

    The key is everything the NLP is built from except the desired forces and
    the weights (its parameters): the KKT matrices, the regularization, Ω,
    the row scale and the settings.
    """
    data = _kkt_data(problem)
    s = problem.session
    h = hashlib.sha1(repr((settings, problem.lam, problem.bounds, s.k_f, s.d,
                           int(problem.idx.size), EXPAND)).encode())
    for a in (data["c"], data["gn"], data["j_of"], data["i_of"], problem.x0(),
              s.u_ref[problem.idx]):
        h.update(np.ascontiguousarray(a).tobytes())
    for name in ("M", "K", "N"):
        m = data[name]
        for a in (m.indptr, m.indices, m.data):
            h.update(np.ascontiguousarray(a).tobytes())
    key = h.hexdigest()
    with _NLP_CACHE_LOCK:
        nlp = _NLP_CACHE.get(key)
        if nlp is not None:
            _NLP_CACHE.move_to_end(key)
            return nlp, True
    nlp = _BilevelNLP(problem, settings, data)
    with _NLP_CACHE_LOCK:
        _NLP_CACHE[key] = nlp
        while len(_NLP_CACHE) > _NLP_CACHE_SIZE:
            _NLP_CACHE.popitem(last=False)
    return nlp, False


def _kkt_subset(problem: Problem, max_samples: int, per_pair: int = 10) -> Problem:
    """Return the problem on at most about ``max_samples`` samples for the KKT NLP.

    Evenly spaced in time (:meth:`Problem.restricted`), plus, for a learned
    pair whose groups carry nominal multiplier mass in fewer than
    ``per_pair`` of the chosen samples, evenly spaced samples where they do
    (a group met only in a short stretch of the flight still shapes the NLP).
    Samples whose nominal force was clipped at ``f_max`` are left out when
    others remain (the KKT conditions model the unclipped force).
    """
    sat = problem.saturated
    if sat is not None and sat[problem.idx].any() and not sat[problem.idx].all():
        keep_u = ~sat[problem.idx]
        w = problem.weights[keep_u]
        problem = dataclasses.replace(problem, idx=problem.idx[keep_u], weights=w / w.mean())
    n = problem.idx.size
    if n <= max_samples:
        return problem
    keep = set(np.unique(np.linspace(0, n - 1, max_samples).round().astype(int)).tolist())
    share = problem.share[problem.idx]
    for pair in range(problem.n_pairs):
        where = np.flatnonzero(share[:, problem.pmap == pair].sum(axis=1) > 0)
        want = min(per_pair, where.size)
        if want and np.isin(where, list(keep)).sum() < want:
            extra = where[np.unique(np.linspace(0, where.size - 1, want).round().astype(int))]
            keep.update(extra.tolist())
    keep_a = np.array(sorted(keep))
    w = problem.weights[keep_a]
    return dataclasses.replace(problem, idx=problem.idx[keep_a], weights=w / w.mean())


def _candidates(problem: Problem, n: int, seed: int) -> np.ndarray:
    """theta0 plus log-uniform random points in Ω (each (2P,))."""
    lo, hi = problem.bounds
    rng = np.random.default_rng(seed)
    rand = np.exp(rng.uniform(np.log(lo), np.log(hi), size=(n, 2 * problem.n_pairs)))
    return np.vstack([problem.x0()[None, :], rand])


def polish(problem: Problem, x: np.ndarray, max_nfev: int = 60) -> tuple[np.ndarray, float]:
    """Bounded least squares on the exact loss from ``x`` (exact sensitivities)."""
    lo, hi = problem.bounds
    cache: dict = {}

    def both(z):
        key = z.tobytes()
        if key not in cache:
            cache.clear()
            r, J, _ = problem.residuals(z, jac=True)
            cache[key] = (r, J)
        return cache[key]

    sol = scipy.optimize.least_squares(
        lambda z: both(z)[0], np.clip(x, lo, hi), jac=lambda z: both(z)[1],
        bounds=(lo, hi), method="trf", x_scale="jac", max_nfev=max_nfev,
        ftol=1e-12, xtol=1e-10, gtol=1e-12)
    return sol.x, float(2 * sol.cost)


def fit_bilevel(problem: Problem, settings: BilevelSettings = BilevelSettings(),
                progress=None) -> FitResult:
    """Fit the learned gains of ``problem`` by the bilevel NLP (see the module docstring)."""
    t0 = time.perf_counter()
    if problem.n_pairs == 0 or problem.idx.size == 0:
        x = problem.x0()
        return FitResult(problem.theta_full(x), x, problem.loss(x), "bilevel",
                         time.perf_counter() - t0, {"note": "nothing to learn"})
    screen = problem.restricted(settings.max_screen_samples)
    kkt = _kkt_subset(problem, settings.max_kkt_samples)
    cands = _candidates(problem, settings.n_candidates, settings.seed)
    losses = np.array([screen.loss(c) for c in cands])
    order = np.argsort(losses)
    n_run = max(settings.n_starts, settings.n_polished if settings.polish else 0)
    starts = [cands[i] for i in order[:n_run]]
    nlp, cached = _nlp_for(kkt, settings)
    best = (np.inf, None, None)
    runs = []
    for k, xs in enumerate(starts):
        if progress:
            progress(f"bilevel start {k + 1}/{len(starts)}")
        if k == 0 or (k < settings.n_starts and nlp.R <= settings.large_rows):
            xb, info = nlp.solve(xs, kkt)
        else:
            xb = np.asarray(xs, dtype=float)
            info = {"ipopt": "skipped: polish only"}
        lb = problem.loss(xb)
        run = {"start_loss": float(losses[order[k]]), "bilevel_loss": lb, **info}
        if settings.polish:
            xp, lp = polish(problem, xb)
            run["polished_loss"] = lp
            if lp < lb:
                xb, lb = xp, lp
        runs.append(run)
        if lb < best[0]:
            best = (lb, xb, k)
    screened = problem.loss(cands[order[0]]) if screen is not problem else float(losses[order[0]])
    if screened < best[0]:  # never return worse than the best screened start
        best = (screened, cands[order[0]].copy(), None)
    x = best[1]
    return FitResult(problem.theta_full(x), x, float(best[0]), "bilevel",
                     time.perf_counter() - t0,
                     {"runs": runs, "best_start": best[2], "n_rows": nlp.R,
                      "kkt_samples": int(kkt.idx.size),
                      "screen_samples": int(screen.idx.size), "nlp_cached": cached})


@dataclass(frozen=True)
class DiffQPSettings:
    """Settings of the DiffQP baseline (Adam on the exact loss)."""

    epochs: int = 120
    lr: float = 0.05
    beta1: float = 0.9
    beta2: float = 0.999
    eps: float = 1e-8


def fit_diffqp(problem: Problem, settings: DiffQPSettings = DiffQPSettings(),
               progress=None) -> FitResult:
    """Fit with the paper's first-order method: Adam with QP sensitivities, projected onto Ω."""
    t0 = time.perf_counter()
    x = problem.x0()
    lo, hi = problem.bounds
    if problem.n_pairs == 0 or problem.idx.size == 0:
        return FitResult(problem.theta_full(x), x, problem.loss(x), "diffqp",
                         time.perf_counter() - t0, {"note": "nothing to learn"})
    m1 = np.zeros_like(x)
    m2 = np.zeros_like(x)
    best = (np.inf, x.copy())
    for epoch in range(1, settings.epochs + 1):
        r, J, _ = problem.residuals(x, jac=True)
        loss = float(r @ r)
        if loss < best[0]:
            best = (loss, x.copy())
        grad = 2 * J.T @ r
        m1 = settings.beta1 * m1 + (1 - settings.beta1) * grad
        m2 = settings.beta2 * m2 + (1 - settings.beta2) * grad**2
        mh = m1 / (1 - settings.beta1**epoch)
        vh = m2 / (1 - settings.beta2**epoch)
        x = np.clip(x - settings.lr * mh / (np.sqrt(vh) + settings.eps), lo, hi)
        if progress and epoch % 20 == 0:
            progress(f"diffqp epoch {epoch}/{settings.epochs} loss {loss:.4g}")
    final = problem.loss(x)
    if final < best[0]:
        best = (final, x)
    return FitResult(problem.theta_full(best[1]), best[1], float(best[0]), "diffqp",
                     time.perf_counter() - t0, {"epochs": settings.epochs})
