"""Exact CBF-QP forces of a whole session at given gains (batched).

Every sample's QP is solved by the compiled CasADi force function
(:mod:`lfh_casadi.qp.cbf_qp`, compiled by :mod:`lfh_casadi.qp.compiled`), mapped
over the samples in chunks, so a session of 10^5 samples costs a fraction of
a second.  This is the one place the project turns a session and gains into
forces: the fit's exact re-evaluation, the metrics and the reports use it.

Saturation: when the session records the loop's force limit
(``session.f_max``), a force above it is scaled to it, direction kept, and
the sample carries :attr:`~lfh_casadi.qp.status.Status.SATURATED`, as the
generated C solver does in the loop (``|F| = f_max (1 - 2e-15)``); its
sensitivities are those of the clipped force,
``dF_sat/dk = f_max/|F| (I - F̂F̂ᵀ) dF/dk``. So offline forces are the
forces the operator felt. ``u_cbf`` and ``mu`` stay those of the QP.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import casadi as ca
import numpy as np

from lfh_casadi.errors import ValidationError
from lfh_casadi.qp import packing
from lfh_casadi.qp.cbf_qp import force_function, sensitivity_function
from lfh_casadi.qp.compiled import compiled
from lfh_casadi.qp.status import Status
from lfh_casadi.session.model import Session

#: samples per mapped call
CHUNK = 4096


@dataclass(frozen=True)
class Forces:
    """Result of solving every sample's CBF-QP.

    Attributes
    ----------
    u_cbf, force
        (N, d) safe acceleration and haptic force.
    mu
        (N, m) multipliers per slot (``u_cbf = u_ref + sum_i mu_i g_i``).
    status
        (N,) :class:`~lfh_casadi.qp.status.Status` bits.
    dF_dk1, dF_dk2
        (N, d, m) force sensitivities per slot, when requested.
    """

    u_cbf: np.ndarray
    force: np.ndarray
    mu: np.ndarray
    status: np.ndarray
    dF_dk1: np.ndarray | None = None
    dF_dk2: np.ndarray | None = None

    @property
    def relaxed(self) -> np.ndarray:
        """(N,) bool: the sample's constraint set was infeasible."""
        return (self.status & Status.RELAXED) != 0


@functools.lru_cache(maxsize=None)
def _base(d: int, m: int, sens: bool) -> ca.Function:
    # compiled() serializes its argument to find the library (ms): once per (d, m, sens)
    return compiled(sensitivity_function(d, m) if sens else force_function(d, m))


@functools.lru_cache(maxsize=None)
def _mapped(d: int, m: int, n: int, sens: bool) -> ca.Function:
    return _base(d, m, sens).map(n, "serial")


def row_gains(session: Session, theta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per-slot gains (N, m) for per-group gains ``theta`` (G, 2)."""
    theta = np.asarray(theta, dtype=float)
    if theta.shape != (session.n_groups, 2):
        raise ValidationError("theta", f"expected shape ({session.n_groups}, 2), got {theta.shape}")
    g = np.where(session.used, session.group, 0)
    k1 = np.where(session.used, theta[g, 0], 0.0) if session.n_groups else np.zeros(g.shape)
    k2 = np.where(session.used, theta[g, 1], 0.0) if session.n_groups else np.zeros(g.shape)
    return k1, k2


def solve(session: Session, theta: np.ndarray, sensitivities: bool = False,
          idx: np.ndarray | None = None) -> Forces:
    """Solve the CBF-QP of every sample (or of the samples ``idx``) at ``theta``.

    Parameters
    ----------
    session
        The recorded samples.
    theta
        (G, 2) gains ``(k1, k2)`` per group.
    sensitivities
        Also return ``dF/dk1`` and ``dF/dk2`` per slot.
    idx
        Sample indices to solve (default: all).
    """
    k1, k2 = row_gains(session, theta)
    sel = slice(None) if idx is None else np.asarray(idx)
    d, m = session.d, max(session.m, 1)
    x_v, u_ref = session.x_v[sel], session.u_ref[sel]
    n = x_v.shape[0]
    h, grad, hess = session.h[sel], session.grad_h[sel], session.hess_h[sel]
    used, k1, k2 = session.used[sel], k1[sel], k2[sel]
    outs = {k: [] for k in ("u", "F", "mu", "st", "d1", "d2")}
    for a in range(0, n, CHUNK):
        b = min(n, a + CHUNK)
        c = b - a
        size = CHUNK if n > CHUNK else c   # one map size for every chunk of a large session
        args = packing.mapped_inputs(x_v[a:b], u_ref[a:b], h[a:b], grad[a:b], hess[a:b],
                                     k1[a:b], k2[a:b], used[a:b], session.k_f, m=m, size=size)
        res = packing.evaluate(_mapped(d, m, size, sensitivities), args)
        outs["u"].append(packing.from_columns(res[0], c))
        outs["F"].append(packing.from_columns(res[1], c))
        outs["mu"].append(packing.from_columns(res[2], c))
        outs["st"].append(packing.from_columns(res[3], c)[:, 0])
        if sensitivities:
            outs["d1"].append(packing.from_blocks(res[4], c, m))
            outs["d2"].append(packing.from_blocks(res[5], c, m))
    cat = {k: (np.concatenate(v) if v else None) for k, v in outs.items()}
    if n == 0:
        cat = {"u": np.zeros((0, d)), "F": np.zeros((0, d)), "mu": np.zeros((0, m)),
               "st": np.zeros(0), "d1": None, "d2": None}
    mu = cat["mu"][:, : session.m] if session.m else np.zeros((n, 0))
    d1 = cat["d1"][:, :, : session.m] if sensitivities and cat["d1"] is not None else None
    d2 = cat["d2"][:, :, : session.m] if sensitivities and cat["d2"] is not None else None
    force, status = cat["F"], cat["st"].astype(np.int64)
    if session.f_max is not None and n:
        force, status, d1, d2 = _saturate(force, status, d1, d2, session.f_max)
    return Forces(u_cbf=cat["u"], force=force, mu=mu, status=status, dF_dk1=d1, dF_dk2=d2)


def _saturate(force: np.ndarray, status: np.ndarray, d1: np.ndarray | None,
              d2: np.ndarray | None, f_max: float):
    """Clip ``|F| <= f_max`` like the loop (see the module docstring); new arrays."""
    norm = np.linalg.norm(force, axis=1)
    sat = norm > f_max
    if not sat.any():
        return force, status, d1, d2
    limit = f_max * (1.0 - 2e-15)   # the generated solver's clip, so |F| <= f_max holds
    scale = limit / norm[sat]
    force, status = force.copy(), status.copy()
    unit = force[sat] / norm[sat, None]
    force[sat] = unit * limit
    status[sat] |= int(Status.SATURATED)
    if d1 is not None and d2 is not None:
        # d(limit F/|F|) = limit/|F| (I - u u^T) dF
        proj = scale[:, None, None] * (np.eye(force.shape[1])[None] - unit[:, :, None]
                                       * unit[:, None, :])
        d1, d2 = d1.copy(), d2.copy()
        d1[sat] = proj @ d1[sat]
        d2[sat] = proj @ d2[sat]
    return force, status, d1, d2
