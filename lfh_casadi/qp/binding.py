"""One force-solver front-end over a small table of backends.

:func:`load` returns a solver for ``(dim, m_max)`` from :data:`BACKENDS`:

================  ============================================================
backend           what answers
================  ============================================================
``generated_c``   the generated C library of :mod:`lfh_casadi.qp.codegen`
                  through ctypes (:class:`CompiledForce`), built on demand
                  into the cache (``$LFH_CACHE``, see
                  :func:`lfh_casadi.qp.compiled.cache_dir`) under a key of
                  (dim, m_max, build options, CasADi version, sources, patches)
``casadi``        the interpreted CasADi Function (:class:`InterpretedForce`),
                  the same answers, slower
================  ============================================================

By default it is the generated C, or -- when no C compiler works, CasADi's
C cannot be patched (:class:`~lfh_casadi.qp.patches.CodegenError`) or
``LFH_NO_COMPILE=1`` -- the interpreted Function, announced by one warning.

Every solver has the interface of :class:`ForceSolver`: row-major arrays
(``g`` of shape (n, d), ``H`` of shape (n, d, d)) for ``n <= m_max`` rows,
the rule of ``lfh_force.h`` (``|F| <= f_max``, status bits :class:`Status`),
``solve`` / ``solve_batch`` / ``set_rows`` + ``step``, and ``.backend``,
``.dim``, ``.m_max``.

Examples
--------
>>> solver = load(3, 16)
>>> r = solver.solve(x_v, u_ref, h, g, k1=k1, k2=k2, k_f=0.5, f_max=3.0)
>>> r.F, r.status
"""

from __future__ import annotations

import ctypes
import functools
import logging
import os
import shutil
import tempfile
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import NamedTuple, Protocol

import casadi as ca
import numpy as np

from lfh_casadi.errors import CompilerUnavailable, ValidationError
from lfh_casadi.qp import codegen, compiled, packing
from lfh_casadi.qp.cbf_qp import force_function
from lfh_casadi.qp.patches import CodegenError
from lfh_casadi.qp.status import BY_VALUE as _STATUS
from lfh_casadi.qp.status import Status

log = logging.getLogger(__name__)

_F64 = np.float64
_PTR = ctypes.c_void_p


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


class _Base:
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


class CompiledForce(_Base):
    """The generated C library through ctypes; owns one work block.

    Not thread-safe: use one instance per thread (each has its own work
    memory, so instances may run concurrently).

    Parameters
    ----------
    library
        Path of a ``liblfh_force.so`` built by :mod:`lfh_casadi.qp.codegen`.
    """

    backend = "generated_c"

    def __init__(self, library: Path) -> None:
        self.library = Path(library)
        lib = ctypes.CDLL(str(self.library))
        self._lib = lib
        lib.lfh_force_work_size.restype = ctypes.c_size_t
        lib.lfh_force_work_init.restype = _PTR
        lib.lfh_force_work_init.argtypes = [_PTR, ctypes.c_size_t]
        lib.lfh_force_name.restype = ctypes.c_char_p
        lib.lfh_force_eval.restype = ctypes.c_int
        lib.lfh_force_eval.argtypes = [
            _PTR, _PTR, _PTR, ctypes.c_int, _PTR, _PTR, _PTR, _PTR, _PTR, _PTR,
            ctypes.c_double, ctypes.c_double, _PTR, _PTR, _PTR]
        lib.lfh_force_eval_batch.restype = ctypes.c_int
        lib.lfh_force_eval_batch.argtypes = [
            _PTR, ctypes.c_long, ctypes.c_int, *([_PTR] * 15)]
        lib.lfh_force_arena_stats.restype = ctypes.c_long
        lib.lfh_force_arena_stats.argtypes = [_PTR, _PTR, _PTR]
        lib.lfh_force_persistent_bytes.restype = ctypes.c_size_t
        if lib.lfh_force_api_version() != 1:
            raise ValidationError("library", f"{library}: C API version "
                                  f"{lib.lfh_force_api_version()} is not 1; rebuild it")
        self.dim = int(lib.lfh_force_dim())
        self.m_max = int(lib.lfh_force_m_max())
        self.name = lib.lfh_force_name().decode()
        # work memory: a numpy buffer owned by this object, 64-byte aligned
        size = int(lib.lfh_force_work_size())
        self._work_buf = np.zeros(size + 64, dtype=np.uint8)
        base = self._work_buf.ctypes.data
        offset = (-base) % 64
        self._work = lib.lfh_force_work_init(base + offset, size)
        if not self._work:
            raise ValidationError("library", f"{library}: work memory initialisation failed")
        # the QP workspaces are set up now, not in the first (infeasible) step
        lib.lfh_force_work_warm_up.argtypes = [_PTR]
        if lib.lfh_force_work_warm_up(self._work) != 0:
            raise ValidationError("library", f"{library}: work memory warm-up failed")
        # solve()/step() write one step into a buffer bound to the work block
        # (lfh_force_bind) and call lfh_force_eval_bound(work): one ready-made
        # pointer argument, so ctypes converts nothing per call
        d, m = self.dim, self.m_max
        lib.lfh_force_bound_size.restype = ctypes.c_int
        self._in = np.zeros(int(lib.lfh_force_bound_size()), dtype=_F64)
        self._out = np.zeros(2 * d + m, dtype=_F64)
        if lib.lfh_force_bind(ctypes.c_void_p(self._work), ctypes.c_void_p(self._in.ctypes.data),
                              ctypes.c_void_p(self._out.ctypes.data)) != 0:
            raise ValidationError("library", f"{library}: binding the step buffers failed")
        if self._in.size != 5 + 2 * d + m * (4 + d + d * d):
            raise ValidationError("library",
                                  f"{library}: unexpected step buffer layout; rebuild it")
        buf = self._in
        self._head = memoryview(buf[:5])  # n_rows, with_H, with_mask, k_f, f_max
        self._xv, self._ur = buf[5:5 + d], buf[5 + d:5 + 2 * d]
        o = 5 + 2 * d
        h_, k1_, k2_, mask_ = (buf[o + i * m:o + (i + 1) * m] for i in range(4))
        g_ = buf[o + 4 * m:o + (4 + d) * m].reshape(m, d)
        H_ = buf[o + (4 + d) * m:].reshape(m, d, d)
        #: per row count n: the views rows 0..n-1 of h, k1, k2, mask, g, H
        self._views = [(h_[:n], k1_[:n], k2_[:n], mask_[:n], g_[:n], H_[:n])
                       for n in range(m + 1)]
        #: per row count n: the outputs F, u_cbf, mu[:n] in the output buffer
        self._outs = [self._out[:2 * d + n] for n in range(m + 1)]
        self._out_n: np.ndarray | None = None  # set by set_rows()
        raw = ctypes.CDLL(str(self.library)).lfh_force_eval_bound
        raw.restype = ctypes.c_int
        self._eval = functools.partial(raw, ctypes.c_void_p(self._work))

    def solve(self, x_v, u_ref, h, g, H=None, *, k1, k2, mask=None, k_f: float = 1.0,
              f_max: float = float("inf")) -> ForceResult:
        """Force of one step; rows are row-major (``g``: (n, d), ``H``: (n, d, d)).

        Scalars broadcast to their rows.  Also keeps the rows (and ``k_f``,
        ``f_max``) for later :meth:`step` calls.
        """
        self._write_rows(h, g, H, k1, k2, mask, k_f, f_max)
        return self.step(x_v, u_ref)

    def set_rows(self, h, g, H=None, *, k1, k2, mask=None, k_f: float = 1.0,
                 f_max: float = float("inf")) -> None:
        """Write constraint rows, ``k_f`` and ``f_max`` once for the following :meth:`step` calls.

        For a loop whose rows change at the perception rate while ``x_v``
        and ``u_ref`` change every step: :meth:`step` then copies only those.

        Raises
        ------
        ValidationError
            Naming the argument whose length or shape does not fit.
        """
        self._write_rows(h, g, H, k1, k2, mask, k_f, f_max)

    def _write_rows(self, h, g, H, k1, k2, mask, k_f, f_max) -> None:
        try:
            n = len(h)
            vh, vk1, vk2, vmask, vg, vH = self._views[n]
            vh[...] = h
            vk1[...] = k1
            vk2[...] = k2
            vg[...] = g
            if H is not None:
                vH[...] = H
            if mask is not None:
                vmask[...] = mask
            head = self._head  # a memoryview: its item writes are the cheapest
            head[0] = n
            head[1] = H is not None
            head[2] = mask is not None
            head[3] = k_f
            head[4] = f_max
        except (ValueError, TypeError, IndexError) as exc:
            self._out_n = None  # the buffer may be half written: no step() until fixed
            self._refuse_rows(h, g, H, k1, k2, mask, k_f, f_max, exc)
        self._out_n = self._outs[n]

    def _refuse_rows(self, h, g, H, k1, k2, mask, k_f, f_max, exc: Exception):
        """Raise the ValidationError that names what :meth:`set_rows` could not take."""
        d = self.dim
        n = self._n_rows(h)
        for name, value, shape in (("k1", k1, (n,)), ("k2", k2, (n,)), ("g", g, (n, d)),
                                   ("H", H, (n, d, d)), ("mask", mask, (n,))):
            if value is not None:
                _rows(name, value, shape)
        for name, value in (("k_f", k_f), ("f_max", f_max)):
            try:
                float(value)
            except (TypeError, ValueError):
                raise ValidationError(name, f"expected a number, got {value!r}") from None
        raise ValidationError("arguments", f"cannot use these rows ({n} rows of dimension {d}): "
                              f"{exc}") from None

    def step(self, x_v, u_ref) -> ForceResult:
        """Force of one step with the rows of the last :meth:`set_rows` (or :meth:`solve`)."""
        out_n = self._out_n
        if out_n is None:
            raise ValidationError("rows", "call set_rows(...) before step(...)")
        try:
            self._xv[...] = x_v
            self._ur[...] = u_ref
        except (ValueError, TypeError) as exc:
            raise ValidationError("arguments", f"expected x_v, u_ref of length {self.dim}: "
                                  f"{exc}") from None
        status = self._eval()
        o = out_n.copy()
        d = self.dim
        return _tuple_new(ForceResult, (o[:d], o[d:2 * d], o[2 * d:], _STATUS[status]))

    def solve_batch(self, x_v, u_ref, h, g, H=None, *, k1, k2, mask=None, k_f=1.0,
                    f_max=float("inf"), timed: bool = False) -> BatchResult:
        """Many independent steps in one C loop; leading axis N on every array."""
        N, n, a = self._batch_args(x_v, u_ref, h, g, H, k1, k2, mask, k_f, f_max)
        d = self.dim
        F = np.zeros((N, d))
        u = np.zeros((N, d))
        mu = np.zeros((N, n))
        st = np.zeros(N, dtype=np.intc)
        el = np.zeros(N) if timed else None

        def p(x):
            return None if x is None else x.ctypes.data

        rc = self._lib.lfh_force_eval_batch(
            self._work, N, n, p(a["x_v"]), p(a["u_ref"]), p(a["h"]), p(a["g"]), p(a["H"]),
            p(a["k1"]), p(a["k2"]), p(a["mask"]), p(a["k_f"]), p(a["f_max"]),
            p(F), p(u), p(mu), p(st), p(el))
        if rc != 0:
            raise ValidationError("arguments", f"lfh_force_eval_batch refused them (status {rc})")
        return BatchResult(F, u, mu, st.astype(np.int64), el)

    def persistent_bytes(self) -> int:
        """Bytes of the work block's persistent region in use (the QP solver's workspaces)."""
        return int(self._lib.lfh_force_persistent_bytes(ctypes.c_void_p(self._work)))

    def arena_stats(self) -> tuple[int, int, int]:
        """(heap fallbacks, peak arena bytes of one call, arena capacity) since creation."""
        peak, cap = ctypes.c_size_t(), ctypes.c_size_t()
        fb = self._lib.lfh_force_arena_stats(self._work, ctypes.addressof(peak),
                                             ctypes.addressof(cap))
        return int(fb), int(peak.value), int(cap.value)


class InterpretedForce(_Base):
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


def package_dir(dim: int, m_max: int) -> Path:
    """Cache folder of the built package for ``(dim, m_max)``."""
    return compiled.cache_dir() / f"lfh_force_d{dim}_m{m_max}-{codegen.package_key(dim, m_max)}"


def build_cached(dim: int, m_max: int) -> Path:
    """Path of the cached library for ``(dim, m_max)``, building it if needed.

    Raises
    ------
    CompilerUnavailable
        If there is no compiler or the build fails.
    """
    final = package_dir(dim, m_max)
    lib = final / codegen.LIB_NAME
    if lib.exists():
        return lib
    final.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{final.name}.", dir=final.parent))
    try:
        pkg = codegen.generate_package(tmp, dim, m_max)
        codegen.build_package(pkg)
        try:
            os.rename(tmp, final)  # atomic; fails if another process won the race
        except OSError:
            if not lib.exists():
                raise
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)
    return lib


def _generated_c(dim: int, m_max: int) -> CompiledForce:
    """Load the generated C library for ``(dim, m_max)``, building it into the cache if needed."""
    return CompiledForce(build_cached(dim, m_max))


#: The solver backends by name: each makes a solver for ``(dim, m_max)``.
BACKENDS: dict[str, Callable[[int, int], ForceSolver]] = {
    "generated_c": _generated_c,
    "casadi": InterpretedForce,
}
#: The backend :func:`load` tries first, and the one it falls back to.
DEFAULT_BACKEND, FALLBACK_BACKEND = "generated_c", "casadi"
#: Why the default backend may be unavailable (each answered by the fallback).
UNAVAILABLE = (CompilerUnavailable, CodegenError, OSError)


def load(dim: int = 3, m_max: int = 16, backend: str | None = None) -> ForceSolver:
    """Solver for ``(dim, m_max)``: the generated C library, else the interpreted Function.

    Parameters
    ----------
    dim, m_max
        Spatial dimension (2 or 3) and constraint slots (1..256).
    backend
        A name of :data:`BACKENDS` to get exactly that backend (its errors
        propagate; ``LFH_NO_COMPILE`` is not consulted).  None (default):
        ``generated_c``, falling back to ``casadi`` -- with one warning per
        reason, the same answers, only slower -- when ``LFH_NO_COMPILE=1``,
        no C compiler works or CasADi's C cannot be patched.

    Raises
    ------
    ValidationError
        If the size is not supported or ``backend`` is not a known name
        (the message lists the known ones).
    """
    codegen.check_size(dim, m_max)
    if backend is not None:
        make = BACKENDS.get(backend)
        if make is None:
            raise ValidationError("backend", f"got {backend!r}; known backends: "
                                             f"{', '.join(BACKENDS)}")
        return make(dim, m_max)
    if os.environ.get("LFH_NO_COMPILE") == "1":
        compiled._warn_once("LFH_NO_COMPILE=1")
        return BACKENDS[FALLBACK_BACKEND](dim, m_max)
    try:
        return BACKENDS[DEFAULT_BACKEND](dim, m_max)
    except UNAVAILABLE as exc:
        compiled._warn_once(f"generated C force solver unavailable: {str(exc).splitlines()[0]}")
        return BACKENDS[FALLBACK_BACKEND](dim, m_max)
