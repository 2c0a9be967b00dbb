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

import os
from collections.abc import Callable

from lfh_casadi.errors import CompilerUnavailable, ValidationError
from lfh_casadi.qp import codegen, compiled
from lfh_casadi.qp.backend_c import CompiledForce, build_cached, load_generated_c, package_dir
from lfh_casadi.qp.backend_casadi import InterpretedForce
from lfh_casadi.qp.patches import CodegenError
from lfh_casadi.qp.solver_base import BatchResult, ForceResult, ForceSolver
from lfh_casadi.qp.status import Status

__all__ = ["BACKENDS", "BatchResult", "CompiledForce", "ForceResult", "ForceSolver",
           "InterpretedForce", "Status", "build_cached", "load", "package_dir"]

#: The solver backends by name: each makes a solver for ``(dim, m_max)``.
BACKENDS: dict[str, Callable[[int, int], ForceSolver]] = {
    "generated_c": load_generated_c,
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
