"""What every force-solver backend shares: results, argument checks, the interface.

The backends (:mod:`~lfh_casadi.qp.backend_c`, :mod:`~lfh_casadi.qp.backend_casadi`)
build on :class:`SolverBase`; :mod:`~lfh_casadi.qp.binding` picks one.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple, Protocol

import numpy as np

from lfh_casadi.errors import ValidationError
from lfh_casadi.qp.status import Status

_F64 = np.float64


class ForceResult(NamedTuple):
    """One step's answer.

    Attributes
    ----------
    F
        Haptic force [N], shape (d,), ``|F| <= f_max``.
    u_cbf
        Safe acceleration of the QP [m/s^2], shape (d,).
    mu
        Multipliers of the rows as given, shape (n,).
    status
        :class:`Status` bits.
    """

    F: np.ndarray
    u_cbf: np.ndarray
    mu: np.ndarray
    status: Status


_tuple_new = tuple.__new__  # ForceResult without its Python-level __new__ (about 1 us less)


@dataclass(frozen=True)
class BatchResult:
    """Answers of many independent steps (leading axis: the step)."""

    F: np.ndarray
    u_cbf: np.ndarray
    mu: np.ndarray
    status: np.ndarray
    #: wall time of each step inside the C library [ns] (None unless timed)
    elapsed_ns: np.ndarray | None = None


def _rows(name: str, value, shape: tuple[int, ...]) -> np.ndarray:
    arr = np.asarray(value, dtype=_F64)
    if arr.shape != shape:
        try:
            arr = np.broadcast_to(arr, shape)
        except ValueError:
            raise ValidationError(
                name, f"got shape {arr.shape}; expected {shape} (or broadcastable)") from None
    return np.ascontiguousarray(arr)


class SolverBase:
    """Shared argument handling of both solvers."""

    dim: int
    m_max: int
    backend: str

    def _n_rows(self, h) -> int:
        n = int(np.shape(h)[-1]) if np.ndim(h) else 1
        if n > self.m_max:
            raise ValidationError(
                "h", f"{n} rows given; this solver has m_max={self.m_max} slots "
                "(keep the nearest rows or generate a larger solver)")
        return n

    def set_rows(self, h, g, H=None, *, k1, k2, mask=None, k_f: float = 1.0,
                 f_max: float = float("inf")) -> None:
        """Keep constraint rows (and ``k_f``, ``f_max``) for the following :meth:`step` calls.

        For a loop whose rows change at the perception rate while ``x_v``
        and ``u_ref`` change every step.
        """
        self._n_rows(h)
        self._resident = dict(h=h, g=g, H=H, k1=k1, k2=k2, mask=mask, k_f=k_f, f_max=f_max)

    def step(self, x_v, u_ref) -> "ForceResult":
        """Force of one step with the rows of the last :meth:`set_rows`."""
        rows = getattr(self, "_resident", None)
        if rows is None:
            raise ValidationError("rows", "call set_rows(...) before step(...)")
        return self.solve(x_v, u_ref, **rows)

    def _batch_args(self, x_v, u_ref, h, g, H, k1, k2, mask, k_f, f_max):
        x_v = np.asarray(x_v, dtype=_F64)
        if x_v.ndim != 2 or x_v.shape[1] != self.dim:
            raise ValidationError("x_v", f"got shape {x_v.shape}; expected (N, {self.dim})")
        N, d = x_v.shape[0], self.dim
        n = self._n_rows(np.empty(np.shape(h)[-1:]))
        out = dict(
            x_v=np.ascontiguousarray(x_v), u_ref=_rows("u_ref", u_ref, (N, d)),
            h=_rows("h", h, (N, n)), g=_rows("g", g, (N, n, d)),
            H=None if H is None else _rows("H", H, (N, n, d, d)),
            k1=_rows("k1", k1, (N, n)), k2=_rows("k2", k2, (N, n)),
            mask=None if mask is None else np.ascontiguousarray(
                np.broadcast_to(np.asarray(mask) != 0, (N, n)), dtype=np.uint8),
            k_f=_rows("k_f", k_f, (N,)), f_max=_rows("f_max", f_max, (N,)),
        )
        return N, n, out


class ForceSolver(Protocol):
    """What every backend of :func:`load` offers (see :class:`CompiledForce` for the contract)."""

    #: name of the backend in :data:`BACKENDS`
    backend: str
    #: spatial dimension d
    dim: int
    #: constraint slots: the largest row count accepted
    m_max: int
    #: name of the solved CasADi Function
    name: str

    def solve(self, x_v, u_ref, h, g, H=None, *, k1, k2, mask=None, k_f: float = 1.0,
              f_max: float = float("inf")) -> ForceResult:
        """Force of one step (also keeps the rows for :meth:`step`)."""
        ...

    def solve_batch(self, x_v, u_ref, h, g, H=None, *, k1, k2, mask=None, k_f=1.0,
                    f_max=float("inf"), timed: bool = False) -> BatchResult:
        """Many independent steps; leading axis N on every array."""
        ...

    def set_rows(self, h, g, H=None, *, k1, k2, mask=None, k_f: float = 1.0,
                 f_max: float = float("inf")) -> None:
        """Keep constraint rows, ``k_f`` and ``f_max`` for the following :meth:`step` calls."""
        ...

    def step(self, x_v, u_ref) -> ForceResult:
        """Force of one step with the rows of the last :meth:`set_rows` (or :meth:`solve`)."""
        ...
