"""Exact CBF-QP forces of a whole session at given gains (batched).

Every sample's QP is solved by the compiled CasADi force function
(:mod:`lfh_casadi.qp.cbf_qp`, compiled by :mod:`lfh_casadi.qp.compiled`), mapped
over the samples in chunks, so a session of 10^5 samples costs a fraction of
a second.  This is the one place the project turns a session and gains into
forces: the fit's exact re-evaluation, the metrics and the reports use it.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import casadi as ca
import numpy as np

from lfh_casadi.errors import ValidationError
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
def _mapped(d: int, m: int, n: int, sens: bool) -> ca.Function:
    base = sensitivity_function(d, m) if sens else force_function(d, m)
    return compiled(base).map(n, "serial")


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
    h, grad, hess, used = session.h[sel], session.grad_h[sel], session.hess_h[sel], session.used[sel]
    k1, k2 = k1[sel], k2[sel]
    if session.m == 0:
        h, grad, hess = np.zeros((n, 1)), np.zeros((n, 1, d)), np.zeros((n, 1, d, d))
        used, k1, k2 = np.zeros((n, 1), bool), np.zeros((n, 1)), np.zeros((n, 1))
    outs = {k: [] for k in ("u", "F", "mu", "st", "d1", "d2")}
    for a in range(0, n, CHUNK):
        b = min(n, a + CHUNK)
        c = b - a
        size = CHUNK if n > CHUNK else c
        pad = size - c

        def col(x):  # (c, r) -> DM (r, size) column per sample
            x = x.reshape(c, -1)
            if pad:
                x = np.concatenate([x, np.zeros((pad, x.shape[1]))])
            return ca.DM(np.ascontiguousarray(x.T))

        def blk(x, cols):  # (c, m, cols) -> DM (m, cols*size), blocks side by side
            x = x.reshape(c, m, cols)
            if pad:
                x = np.concatenate([x, np.zeros((pad, m, cols))])
            return ca.DM(np.ascontiguousarray(x.transpose(1, 0, 2).reshape(m, -1)))

        args = [col(x_v[a:b]), col(u_ref[a:b]), col(h[a:b]), blk(grad[a:b], d),
                blk(hess[a:b], d * d), col(k1[a:b]), col(k2[a:b]),
                col(used[a:b].astype(float)), ca.DM(session.k_f)]
        res = _mapped(d, m, size, sensitivities)(*args)
        outs["u"].append(np.array(res[0]).T[:c])
        outs["F"].append(np.array(res[1]).T[:c])
        outs["mu"].append(np.array(res[2]).T[:c])
        outs["st"].append(np.array(res[3]).reshape(-1)[:c])
        if sensitivities:
            outs["d1"].append(np.array(res[4]).reshape(d, size, m).transpose(1, 0, 2)[:c])
            outs["d2"].append(np.array(res[5]).reshape(d, size, m).transpose(1, 0, 2)[:c])
    cat = {k: (np.concatenate(v) if v else None) for k, v in outs.items()}
    if n == 0:
        cat = {"u": np.zeros((0, d)), "F": np.zeros((0, d)), "mu": np.zeros((0, m)),
               "st": np.zeros(0), "d1": None, "d2": None}
    mu = cat["mu"][:, : session.m] if session.m else np.zeros((n, 0))
    d1 = cat["d1"][:, :, : session.m] if sensitivities and cat["d1"] is not None else None
    d2 = cat["d2"][:, :, : session.m] if sensitivities and cat["d2"] is not None else None
    return Forces(u_cbf=cat["u"], force=cat["F"], mu=mu, status=cat["st"].astype(np.int64),
                  dF_dk1=d1, dF_dk2=d2)


class StepSolver:
    """Solve one CBF-QP at a time with preallocated buffers (simulators, loops).

    Wraps the compiled force function through ``casadi.Function.buffer`` so a
    call costs a few microseconds plus the Python around it.

    Parameters
    ----------
    d, m_max
        Dimension and number of constraint slots.
    k_f
        Force gain.
    """

    def __init__(self, d: int, m_max: int, k_f: float) -> None:
        self.d, self.m = d, m_max
        fn = compiled(force_function(d, m_max))
        self._fn = fn  # keep the Function alive while its buffer is used
        self._buf, self._call = fn.buffer()
        self._in = [np.zeros(d), np.zeros(d), np.zeros(m_max), np.zeros(m_max * d),
                    np.zeros(m_max * d * d), np.zeros(m_max), np.zeros(m_max), np.zeros(m_max),
                    np.array([float(k_f)])]
        self._out = [np.zeros(d), np.zeros(d), np.zeros(m_max), np.zeros(1)]
        for i, a in enumerate(self._in):
            self._buf.set_arg(i, memoryview(a))
        for i, a in enumerate(self._out):
            self._buf.set_res(i, memoryview(a))

    def solve(self, x_v: np.ndarray, u_ref: np.ndarray, rows, k1: np.ndarray,
              k2: np.ndarray) -> tuple[np.ndarray, np.ndarray, int]:
        """Force for one instant.

        Parameters
        ----------
        x_v, u_ref
            (d,) velocity and reference acceleration.
        rows
            a :class:`~lfh_casadi.constraints.rows.ConstraintSet`; rows beyond
            ``m_max`` are dropped (the closest ones, smallest ``h``, are kept).
        k1, k2
            (m,) gains of each row.

        Returns
        -------
        force, mu, status
            (d,) force, (m,) multipliers of the rows kept, status bits.
        """
        d, m = self.d, self.m
        order = np.argsort(rows.h)[:m] if rows.m > m else np.arange(rows.m)
        r = len(order)
        x_in = self._in
        x_in[0][:] = x_v
        x_in[1][:] = u_ref
        for a in x_in[2:8]:
            a[:] = 0.0
        x_in[2][:r] = rows.h[order]
        # CasADi is column-major: g (m, d) is stored column by column
        x_in[3].reshape(d, m)[:, :r] = rows.grad[order].T
        x_in[4].reshape(d * d, m)[:, :r] = rows.hess[order].reshape(r, d * d).T
        x_in[5][:r] = np.asarray(k1)[order]
        x_in[6][:r] = np.asarray(k2)[order]
        x_in[7][:r] = 1.0
        self._call()
        mu = np.zeros(rows.m)
        mu[order] = self._out[2][:r]
        return self._out[1].copy(), mu, int(self._out[3][0])
