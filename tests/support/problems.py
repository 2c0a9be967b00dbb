"""Problem builders shared by the core tests.

* :func:`make_geometry` draws one random CBF-QP instance (``d`` = 2 or 3,
  ``m`` slots, some masked with garbage in them) that is feasible by
  construction: a point ``u_star`` satisfies every used row with a margin.
* :func:`call_force` evaluates a CasADi force (or sensitivity) Function on
  such an instance and returns numpy arrays.
* :func:`osqp_hard` and :func:`osqp_relaxed` solve the same QPs with OSQP at
  tight tolerance: the independent reference every force test compares to.
* :func:`tiny_arrays` is a small session in the plain-array layout.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
import osqp
import scipy.sparse as sp

OSQP_TOL = dict(eps_abs=1e-10, eps_rel=1e-10, polishing=True, verbose=False,
                max_iter=50_000)


@dataclass(frozen=True)
class Geometry:
    """One CBF-QP instance in the force function's input layout (numpy)."""

    x_v: np.ndarray      # (d,)
    u_ref: np.ndarray    # (d,)
    h: np.ndarray        # (m,)
    g: np.ndarray        # (m, d)
    H: np.ndarray        # (m, d, d)
    k1: np.ndarray       # (m,)
    k2: np.ndarray       # (m,)
    mask: np.ndarray     # (m,) 0/1
    k_f: float = 1.0

    @property
    def d(self) -> int:
        return int(self.x_v.shape[0])

    @property
    def m(self) -> int:
        return int(self.h.shape[0])

    @property
    def used(self) -> np.ndarray:
        return self.mask > 0.5

    def constants(self) -> np.ndarray:
        """c_i of every slot: row i reads ``g_i' u + c_i >= 0``."""
        quad = np.einsum("i,kij,j->k", self.x_v, self.H, self.x_v)
        return quad + self.k2 * (self.g @ self.x_v) + self.k1 * self.h

    def with_(self, **kw) -> "Geometry":
        return replace(self, **kw)

    def only(self, keep: np.ndarray) -> "Geometry":
        """The instance restricted to the slots ``keep`` (bool or index)."""
        keep = np.asarray(keep)
        return Geometry(self.x_v, self.u_ref, self.h[keep], self.g[keep], self.H[keep],
                        self.k1[keep], self.k2[keep], self.mask[keep], self.k_f)


def make_geometry(seed: int, d: int, m: int, n_used: int | None = None,
                  garbage: bool = True, k_f: float | None = None) -> Geometry:
    """A random feasible instance; masked slots hold garbage (NaN/huge) when ``garbage``."""
    rng = np.random.default_rng(seed)
    n_used = m if n_used is None else n_used
    x_v = rng.normal(scale=1.0, size=d)
    u_ref = rng.normal(scale=2.0, size=d)
    g = rng.normal(size=(m, d))
    g *= (rng.uniform(0.3, 3.0, size=m) / np.linalg.norm(g, axis=1))[:, None]
    A = rng.normal(scale=0.5, size=(m, d, d))
    H = 0.5 * (A + A.transpose(0, 2, 1))
    k1 = rng.uniform(0.2, 5.0, size=m)
    k2 = rng.uniform(0.2, 5.0, size=m)
    # feasible by construction: u_star satisfies every row with margin >= 0
    u_star = u_ref + rng.normal(scale=1.5, size=d)
    margin = rng.exponential(0.5, size=m)
    c = -g @ u_star + margin
    quad = np.einsum("i,kij,j->k", x_v, H, x_v)
    h = (c - quad - k2 * (g @ x_v)) / k1
    mask = np.zeros(m)
    mask[rng.permutation(m)[:n_used]] = 1.0
    if garbage:
        free = mask < 0.5
        h = np.where(free, rng.choice([np.nan, 1e12, -3.0], size=m), h)
        g = np.where(free[:, None], rng.normal(size=(m, d)) * 1e3, g)
        k1 = np.where(free, -1.0, k1)
    kf = float(rng.uniform(0.5, 3.0)) if k_f is None else float(k_f)
    return Geometry(x_v, u_ref, h, g, H, k1, k2, mask, kf)


def _args(geo: Geometry) -> list:
    d, m = geo.d, geo.m
    return [geo.x_v, geo.u_ref, geo.h, geo.g, geo.H.reshape(m, d * d), geo.k1, geo.k2,
            geo.mask, geo.k_f]


def call_force(fn, geo: Geometry) -> dict[str, np.ndarray]:
    """Evaluate a force/sensitivity Function; outputs by name as numpy arrays."""
    res = fn(*_args(geo))
    out = {}
    for name, val in zip(fn.name_out(), res, strict=True):
        a = np.array(val)
        if name in ("dF_dk1", "dF_dk2"):
            out[name] = a.reshape(geo.d, geo.m)
        elif name == "status":
            out[name] = int(round(float(a.reshape(-1)[0])))
        else:
            out[name] = a.reshape(-1)
    return out


def _osqp(P, q, A, lo, hi):
    """Solve with OSQP at tight tolerance; retry unscaled if it reports inaccuracy."""
    status = []
    for extra in ({}, {"scaling": 0, "sigma": 1e-9}, {"scaling": 0}):
        solver = osqp.OSQP()
        solver.setup(P, q, A, lo, hi, **OSQP_TOL, **extra)
        r = solver.solve(raise_error=False)
        if r.info.status == "solved":
            return r
        status.append(r.info.status)
    raise AssertionError(f"OSQP did not solve the reference QP: {status}")


def osqp_hard(geo: Geometry) -> tuple[np.ndarray, np.ndarray]:
    """OSQP: u minimising 1/2|u - u_ref|^2 s.t. g_i'u + c_i >= 0 (used rows); (u, mu)."""
    used = geo.used
    G, c = geo.g[used], geo.constants()[used]
    d = geo.d
    r = _osqp(sp.csc_matrix(np.eye(d)), -geo.u_ref, sp.csc_matrix(G), -c, np.full(len(c), np.inf))
    mu = np.zeros(geo.m)
    mu[used] = -r.y          # OSQP: P x + q + A'y = 0, y <= 0 at an active lower bound
    return r.x, mu


def osqp_relaxed(geo: Geometry, weight: float) -> tuple[np.ndarray, np.ndarray]:
    """OSQP: min 1/2|u - u_ref|^2 + W/2|s|^2 s.t. n_i'u + c_i/|g_i| + s_i >= 0 (unit rows).

    Solved in the variables ``(u, sigma)`` with ``s = sigma / sqrt(W)`` so the
    Hessian is the identity (OSQP is inaccurate with a 1e6 spread in P).
    Returns ``(u, s)``.
    """
    used = geo.used
    gn = np.linalg.norm(geo.g[used], axis=1)
    N, c = geo.g[used] / gn[:, None], geo.constants()[used] / gn
    d, k = geo.d, len(c)
    P = sp.eye(d + k, format="csc")
    q = np.concatenate([-geo.u_ref, np.zeros(k)])
    A = sp.csc_matrix(np.hstack([N, np.eye(k) / np.sqrt(weight)]))
    r = _osqp(P, q, A, -c, np.full(k, np.inf))
    return r.x[:d], r.x[d:] / np.sqrt(weight)


def tiny_arrays(n: int = 6, m: int = 3, d: int = 3, seed: int = 0) -> dict[str, np.ndarray]:
    """A small session in the plain-array .npz layout: 2 groups, compact slots, edits."""
    rng = np.random.default_rng(seed)
    counts = np.array([(j % (m + 1)) for j in range(n)])
    counts[0] = m                                   # the widest sample fills every slot
    group = -np.ones((n, m), dtype=np.int64)
    for j, c in enumerate(counts):
        group[j, :c] = rng.integers(0, 2, size=c)
    used = group >= 0
    hess = rng.normal(size=(n, m, d, d))
    return {
        "t": np.cumsum(rng.uniform(0.01, 0.02, size=n)),
        "x_p": rng.normal(size=(n, d)), "x_v": rng.normal(size=(n, d)),
        "x_vd": rng.normal(size=(n, d)), "u_ref": rng.normal(size=(n, d)),
        "h": np.where(used, rng.normal(size=(n, m)), 0.0),
        "grad_h": np.where(used[..., None], rng.normal(size=(n, m, d)), 0.0),
        "hess_h": np.where(used[..., None, None], hess + hess.transpose(0, 1, 3, 2), 0.0),
        "group": group, "group_names": np.array(["person", "tree"]),
        "theta0": np.array([[1.0, 2.0], [0.5, 1.5]]), "k_f": np.array(1.25),
        "theta_bounds": np.array([0.1, 10.0]), "dt_ref": np.array(0.4),
        "annot_t": np.array([0.02, 0.05]), "annot_rho": np.array([1.5, 0.3]),
        "gp_length_scale": np.array(0.2), "gp_noise": np.array(1e-3),
    }
