"""The ``generated_c`` backend: the generated C library of :mod:`lfh_casadi.qp.codegen` via ctypes.

Built on demand into the cache (``$LFH_CACHE``, see
:func:`lfh_casadi.qp.compiled.cache_dir`) under a key of (dim, m_max, build
options, CasADi version, sources, patches).
"""

from __future__ import annotations

import ctypes
import functools
import os
import shutil
import tempfile
from pathlib import Path

import numpy as np

from lfh_casadi.errors import ValidationError
from lfh_casadi.qp import codegen, compiled
from lfh_casadi.qp.solver_base import _F64, BatchResult, ForceResult, SolverBase, _rows, _tuple_new
from lfh_casadi.qp.status import BY_VALUE as _STATUS

_PTR = ctypes.c_void_p


class CompiledForce(SolverBase):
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




def load_generated_c(dim: int, m_max: int) -> CompiledForce:
    """Load the generated C library for ``(dim, m_max)``, building it into the cache if needed."""
    return CompiledForce(build_cached(dim, m_max))
