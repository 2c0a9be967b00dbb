"""Row-major problem arrays to and from the force Functions' mapped, column-major layout.

The project keeps constraint rows as C and numpy do, row-major: ``g`` of
shape (N, n, d) is ``g[p, i, j] = dh_i/dx_j`` of problem ``p``.  The CBF-QP
Functions of :mod:`lfh_casadi.qp.cbf_qp` take one problem's ``g`` as an
(m, d) matrix and ``H`` as (m, d*d), and ``Function.map(size)`` stacks
``size`` problems side by side (problem ``p``'s ``g`` is columns
``p*d .. p*d+d-1``); CasADi stores every matrix column by column.

:func:`mapped_inputs` is the one place that layout is written: it pads the
rows to the Function's ``m`` slots (unused slots have ``mask = 0``) and the
problems to the map's ``size`` (extra problems are all zero), in one copy
per input.  :func:`from_columns` and :func:`from_blocks` read the mapped
outputs back, one problem per leading index.  Used by
:func:`lfh_casadi.qp.forces.solve` (whole sessions, sensitivities) and by
the interpreted backend of :mod:`lfh_casadi.qp.binding`.
"""

from __future__ import annotations

import casadi as ca
import numpy as np

from lfh_casadi.errors import ValidationError


def _columns(x: np.ndarray, rows: int, size: int) -> np.ndarray:
    """(N, r) -> (rows, size), column-major: problem p is column p, zero-padded."""
    n_prob, r = x.shape
    out = np.zeros((size, rows))
    out[:n_prob, :r] = x
    return out.T


def _blocks(x: np.ndarray, rows: int, size: int, cols: int) -> np.ndarray:
    """(N, r, cols) -> (rows, size*cols), column-major: problem p is columns p*cols ..."""
    n_prob, r = x.shape[:2]
    out = np.zeros((size, cols, rows))
    out[:n_prob, :, :r] = x.reshape(n_prob, r, cols).transpose(0, 2, 1)
    return out.reshape(size * cols, rows).T


def mapped_inputs(x_v, u_ref, h, g, H, k1, k2, mask, k_f, *, m: int | None = None,
                  size: int | None = None) -> list[np.ndarray]:
    """Pack ``N`` row-major problems as the nine inputs of ``force_function(d, m).map(size)``.

    The same inputs serve :func:`~lfh_casadi.qp.cbf_qp.sensitivity_function`.

    Parameters
    ----------
    x_v, u_ref
        (N, d) velocity [m/s] and reference acceleration [m/s^2].
    h, k1, k2
        (N, n) barrier values and gains of the ``n`` rows of each problem.
    g
        (N, n, d) barrier gradients, one row per constraint.
    H
        (N, n, d, d) barrier Hessians, or None (all zero).
    mask
        (N, n) rows in use (nonzero = used), or None (every row used).
    k_f
        Force gain: one number for every problem, or (N,) one per problem
        (extra problems get 0).
    m
        Slots of the Function (default ``n``, at least 1); rows ``n..m-1``
        are unused (``mask = 0``).
    size
        Problems of the map (default ``N``); problems ``N..size-1`` are all
        zero (their answers are to be dropped).

    Returns
    -------
    list of numpy.ndarray
        ``x_v`` (d, size), ``u_ref`` (d, size), ``h`` (m, size),
        ``g`` (m, size*d), ``H`` (m, size*d*d), ``k1``, ``k2``, ``mask``
        (m, size) and ``k_f`` (1, size), each stored column-major (Fortran
        order, as CasADi stores it), so :func:`evaluate` passes them
        without a copy.

    Raises
    ------
    ValidationError
        If ``n > m`` or ``N > size``.
    """
    x_v = np.asarray(x_v, dtype=float)
    n_prob, d = x_v.shape
    h = np.asarray(h, dtype=float)
    n = h.shape[1]
    m = max(n, 1) if m is None else m
    size = n_prob if size is None else size
    if n > m:
        raise ValidationError("h", f"{n} rows given for a Function of {m} slots")
    if n_prob > size:
        raise ValidationError("x_v", f"{n_prob} problems given for a map of {size}")
    if mask is None:
        used = _columns(np.ones((n_prob, n)), m, size)
    else:
        used = _columns(np.asarray(mask, dtype=float), m, size)
    kf = _columns(np.broadcast_to(np.asarray(k_f, dtype=float), (n_prob,)).reshape(n_prob, 1),
                  1, size)
    return [
        _columns(x_v, d, size), _columns(np.asarray(u_ref, dtype=float), d, size),
        _columns(h, m, size),
        _blocks(np.asarray(g, dtype=float), m, size, d),
        (np.zeros((size * d * d, m)).T if H is None
         else _blocks(np.asarray(H, dtype=float), m, size, d * d)),
        _columns(np.asarray(k1, dtype=float), m, size),
        _columns(np.asarray(k2, dtype=float), m, size),
        used, kf,
    ]


def evaluate(fn: ca.Function, inputs: list[np.ndarray]) -> list[np.ndarray]:
    """Evaluate ``fn`` on full-size dense inputs, passing numpy memory as it is.

    A plain call converts every argument to and from ``casadi.DM``, which
    costs far more than a compiled mapped Function's work; through
    ``Function.buffer`` the column-major inputs of :func:`mapped_inputs`
    are read in place and the outputs written into numpy arrays.

    Returns
    -------
    list of numpy.ndarray
        ``fn``'s outputs in their own shapes (stored column-major).
    """
    dense = all(fn.nnz_in(i) == fn.numel_in(i) for i in range(fn.n_in())) and all(
        fn.nnz_out(i) == fn.numel_out(i) for i in range(fn.n_out()))
    if not dense:
        return [np.asarray(o) for o in fn(*inputs)]
    buf, run = fn.buffer()
    # CasADi's (r, c) column-major matrix is numpy's C-ordered (c, r) array
    args = [np.ascontiguousarray(np.broadcast_to(a, fn.size_in(i)).T)
            for i, a in enumerate(inputs)]
    outs = [np.empty(fn.size_out(i)[::-1]) for i in range(fn.n_out())]
    for i, a in enumerate(args):
        buf.set_arg(i, memoryview(a))
    for i, o in enumerate(outs):
        buf.set_res(i, memoryview(o))
    run()
    return [o.T for o in outs]


def from_columns(x, n: int) -> np.ndarray:
    """Unpack a mapped (r, size) output as (n, r): the first ``n`` problems, one per row."""
    return np.asarray(x).T[:n]


def from_blocks(x, n: int, cols: int) -> np.ndarray:
    """Unpack a mapped (r, size*cols) output as (n, r, cols): the first ``n`` problems' blocks."""
    t = np.asarray(x).T                     # (size*cols, r)
    return t.reshape(-1, cols, t.shape[1]).transpose(0, 2, 1)[:n]
