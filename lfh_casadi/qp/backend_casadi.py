"""The ``casadi`` backend: the interpreted CasADi force Function, same answers, slower."""

from __future__ import annotations

import functools

import casadi as ca
import numpy as np

from lfh_casadi.qp import codegen, packing
from lfh_casadi.qp.cbf_qp import force_function
from lfh_casadi.qp.solver_base import BatchResult, ForceResult, SolverBase
from lfh_casadi.qp.status import BY_VALUE as _STATUS
from lfh_casadi.qp.status import Status


class InterpretedForce(SolverBase):
    """The interpreted CasADi Function behind the :class:`CompiledForce` interface."""

    backend = "casadi"

    def __init__(self, dim: int, m_max: int) -> None:
        codegen.check_size(dim, m_max)
        self.dim, self.m_max = dim, m_max
        self.fn = force_function(dim, m_max)
        self.name = self.fn.name()

    def solve_batch(self, x_v, u_ref, h, g, H=None, *, k1, k2, mask=None, k_f=1.0,
                    f_max=float("inf"), timed: bool = False) -> BatchResult:
        """Many independent steps through ``Function.map`` (``timed`` is ignored)."""
        N, n, a = self._batch_args(x_v, u_ref, h, g, H, k1, k2, mask, k_f, f_max)
        d = self.dim
        args = packing.mapped_inputs(a["x_v"], a["u_ref"], a["h"], a["g"], a["H"], a["k1"],
                                     a["k2"], a["mask"], a["k_f"], m=self.m_max)
        u, F, mu, st = packing.evaluate(_mapped(d, self.m_max, N), args)
        u, F = packing.from_columns(u, N).copy(), packing.from_columns(F, N).copy()
        mu = packing.from_columns(mu, N)[:, :n].copy()
        status = packing.from_columns(st, N)[:, 0].astype(np.int64)
        fmax = a["f_max"]
        bad = ~(fmax >= 0)
        keep = bad & ((status & Status.BAD_INPUT) == 0)
        u[keep] = a["u_ref"][keep]
        status[bad] |= Status.BAD_INPUT
        F[bad], mu[bad] = 0.0, 0.0
        nonfin = ~np.all(np.isfinite(F), axis=1)
        status[nonfin] |= Status.SOLVER_FAILED
        F[nonfin], mu[nonfin] = 0.0, 0.0
        norm = np.linalg.norm(F, axis=1)
        sat = (norm > fmax) & ~bad       # a zero force is not clipped by a negative f_max
        with np.errstate(divide="ignore", invalid="ignore"):
            F[sat] *= (fmax[sat] / norm[sat])[:, None]
        status[sat] |= Status.SATURATED
        u = np.where(np.isfinite(u), u, 0.0)
        mu = np.where(np.isfinite(mu), mu, 0.0)
        return BatchResult(F.reshape(N, d), u, mu, status)

    def solve(self, x_v, u_ref, h, g, H=None, *, k1, k2, mask=None, k_f: float = 1.0,
              f_max: float = float("inf")) -> ForceResult:
        """Force of one step (same contract as :meth:`CompiledForce.solve`)."""
        n = self._n_rows(h)
        d = self.dim
        r = self.solve_batch(
            np.reshape(x_v, (1, d)), np.reshape(u_ref, (1, d)), np.reshape(h, (1, n)),
            np.reshape(g, (1, n, d)), None if H is None else np.reshape(H, (1, n, d, d)),
            k1=np.reshape(k1, (1, n)), k2=np.reshape(k2, (1, n)),
            mask=None if mask is None else np.reshape(mask, (1, n)),
            k_f=[k_f], f_max=[f_max])
        return ForceResult(r.F[0], r.u_cbf[0], r.mu[0], _STATUS[int(r.status[0])])


@functools.lru_cache(maxsize=16)
def _mapped(dim: int, m_max: int, N: int) -> ca.Function:
    """``force_function(dim, m_max).map(N)`` (kept: a map costs a few ms to build)."""
    return force_function(dim, m_max).map(N)


