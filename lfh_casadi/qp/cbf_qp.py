r"""The CBF-QP and its parametric sensitivities as named CasADi Functions.

For a double integrator in ``d`` dimensions and up to ``m_max`` constraint
rows, :func:`force_function` returns a ``casadi.Function``

    ``lfh_force_d{d}_m{m}(x_v, u_ref, h, g, H, k1, k2, mask, k_f)
    -> (u_cbf, F, mu, status)``

that solves

.. math::

    u_{cbf} = \arg\min_u \tfrac12 \|u - u_{ref}\|^2 \quad
    \text{s.t.}\quad x_v^T H_i x_v + g_i^T u + k_{2,i} g_i^T x_v + k_{1,i} h_i \ge 0

for every row ``i`` with ``mask[i] = 1`` and returns the haptic force
``F = k_f (u_cbf - u_ref)`` and the multipliers ``mu`` of the rows as given
(``u_cbf = u_ref + sum_i mu_i g_i``).

Inputs (column vectors / matrices, SI units):

==========  =========  =====================================================
name        shape      meaning
==========  =========  =====================================================
``x_v``     (d, 1)     velocity [m/s]
``u_ref``   (d, 1)     reference acceleration [m/s^2]
``h``       (m, 1)     barrier values [m]
``g``       (m, d)     barrier gradients dh/dx_p, one row per constraint
``H``       (m, d*d)   barrier Hessians, each row-major flattened
``k1``      (m, 1)     clearance gain of each row [1/s^2]
``k2``      (m, 1)     approach-rate gain of each row [1/s]
``mask``    (m, 1)     1 = row in use, 0 = unused slot
``k_f``     (1, 1)     force gain [N/(m/s^2)]
==========  =========  =====================================================

The rule for everything that is not a clean QP (status bits: :class:`lfh_casadi.qp.status.Status`):

* **bad input** -- a non-finite or absurd (``|x| > LIMIT``) ``x_v``,
  ``u_ref`` or ``k_f``, or a negative ``k_f``: zero force, zero multipliers,
  ``u_cbf = 0`` (when ``u_ref`` itself is unusable) or ``u_ref``;
  status bit ``BAD_INPUT``.
* **degenerate row** -- a used row with ``||g|| <= G_EPS``, a negative gain,
  a non-finite entry in ``h``, ``g``, ``k1``, ``k2`` or in its Hessian term
  ``x_v' H_i x_v``, or a sum of the magnitudes of those above ``LIMIT``: the
  row is ignored (its ``mu`` is 0);
  status bit ``DEGENERATE``.  Duplicated or near-parallel rows are *not*
  degenerate: the solver handles them.
* **infeasible** -- the used rows admit no ``u``: the answer of the relaxed
  QP ``min 1/2 ||u - u_ref||^2 + W/2 ||s||^2  s.t. rows/||g_i|| + s >= 0``
  (``W = RELAX_WEIGHT``, one slack per unit-scaled row, so the answer does
  not depend on the scale of ``h``), which is always feasible, finite and
  continuous; status bit ``RELAXED``.  ``mu`` are then the relaxed
  multipliers (``mu_i ||g_i|| = W s_i``).
* **solver failure** -- a non-finite solver result: zero force, status bit
  ``SOLVER_FAILED``.

Rows are scaled to unit ``||g||`` before the solve, which leaves the hard
QP's ``u_cbf`` unchanged and keeps the solver well conditioned.
"""

from __future__ import annotations

import functools

import casadi as ca
import numpy as np

#: Largest magnitude accepted for any input entry; beyond it the entry counts
#: as non-finite (positions, speeds, gains and curvatures of a drone are far
#: below it, and products of three such values stay finite in double).
LIMIT = 1e8
#: Rows whose gradient norm is at most this are degenerate (ignored).
G_EPS = 1e-9
#: Weight of the slack in the relaxed QP used when the rows are infeasible.
RELAX_WEIGHT = 1e6
#: Problems whose |u_ref| or |b| exceed this are solved scaled down to it.
QP_SCALE = 1e4
#: Relative tolerance of the feasibility check of the hard QP's answer.
FEAS_TOL = 1e-7
#: Multipliers above this (on unit rows, relative to 1 + |u_ref|) count as active.
ACTIVE_TOL = 1e-9

#: The QP plugin: ``daqp`` (dual active set) generates self-contained C.
QP_PLUGIN = "daqp"


INPUT_NAMES = ("x_v", "u_ref", "h", "g", "H", "k1", "k2", "mask", "k_f")
OUTPUT_NAMES = ("u_cbf", "F", "mu", "status")
SENS_OUTPUT_NAMES = ("u_cbf", "F", "mu", "status", "dF_dk1", "dF_dk2")


def _finite(x: ca.MX) -> ca.MX:
    """1 where ``|x| < LIMIT`` (0 for NaN, inf and absurd values), elementwise."""
    return ca.fabs(x) < LIMIT


def _isfinite(x: ca.MX) -> ca.MX:
    """1 where ``x`` is finite (0 for NaN and inf), elementwise."""
    return ca.fabs(x) < ca.inf


def _all(x: ca.MX) -> ca.MX:
    """1 if every element of the 0/1 expression ``x`` is 1.

    A sum, not ``mmin``: in generated C ``mmin`` is a chain of calls to
    libm's ``fmin``, a sum is inline adds (``x`` is 0/1, never NaN).
    """
    return ca.sum1(ca.vec(x)) > x.numel() - 0.5 if x.numel() > 0 else ca.MX(1)


def _any(x: ca.SX) -> ca.SX:
    """1 if some element of the 0/1 expression ``x`` is 1 (a sum, as in :func:`_all`)."""
    return ca.sum1(ca.vec(x)) > 0.5


def _max_of(x: ca.SX) -> ca.SX:
    """Largest element of ``x`` to within rounding; ``x`` must be finite and at most 1e300.

    A tree of ``max(a, b) = (a + b + |a - b|) / 2``: arithmetic only, so the
    generated C has no data-dependent branch (a selection tree mispredicts
    about half its branches on random data; ``mmax`` is a chain of libm
    ``fmax`` calls).  Used where a rounding-level error is harmless (the
    problem scale and the feasibility tolerance).
    """
    items = [x[i] for i in range(x.numel())]
    while len(items) > 1:
        pairs = [0.5 * ((a + b) + ca.fabs(a - b))
                 for a, b in zip(items[::2], items[1::2], strict=False)]
        items = pairs + ([items[-1]] if len(items) % 2 else [])
    return items[0]


def _clean(x: ca.MX) -> ca.MX:
    """``x`` with non-finite or absurd entries replaced by 0."""
    return ca.if_else(_finite(x), x, 0)


def _check_dims(d: int, m_max: int) -> None:
    if d not in (2, 3):
        raise ValueError(f"dimension d={d!r} is not supported; expected 2 or 3")
    if not isinstance(m_max, (int, np.integer)) or m_max < 1:
        raise ValueError(f"m_max={m_max!r} must be a positive integer (constraint slots)")


def _symbols(d: int, m: int, row_major: bool = False) -> list[ca.MX]:
    shapes = {
        "x_v": (d, 1), "u_ref": (d, 1), "h": (m, 1), "g": (m, d), "H": (m, d * d),
        "k1": (m, 1), "k2": (m, 1), "mask": (m, 1), "k_f": (1, 1),
    }
    if row_major:  # CasADi is column-major: a (d, m) matrix is stored like C's g[m][d]
        shapes.update(g=(d, m), H=(d * d, m))
    return [ca.MX.sym(n, *shapes[n]) for n in INPUT_NAMES]


def _conic(name: str, nx: int, m: int) -> ca.Function:
    qp = {"h": ca.Sparsity.diag(nx), "a": ca.Sparsity.dense(m, nx)}
    return ca.conic(name, QP_PLUGIN, qp, {"error_on_fail": False})


@functools.lru_cache(maxsize=None)
def _relax_switch(d: int, m: int) -> ca.Function:
    """Switch(c, u1, lam1, A, b, u_ref): [u1; lam1] if c == 0, else the relaxed QP."""
    u1, lam1 = ca.MX.sym("u1", d), ca.MX.sym("lam1", m)
    A, b, ur = ca.MX.sym("A", m, d), ca.MX.sym("b", m), ca.MX.sym("u_ref", d)
    keep = ca.Function(f"lfh_keep_d{d}_m{m}", [u1, lam1, A, b, ur], [ca.vertcat(u1, lam1)])
    soft = _conic(f"lfh_relaxed_qp_d{d}_m{m}", d + m, m)
    Hs = ca.diag(ca.vertcat(ca.DM.ones(d), RELAX_WEIGHT * ca.DM.ones(m)))
    r2 = soft(h=Hs, g=ca.vertcat(-ur, ca.DM.zeros(m)), a=ca.horzcat(A, -ca.DM.eye(m)),
              lba=-ca.inf, uba=b, lbx=-ca.inf, ubx=ca.inf)
    relax = ca.Function(f"lfh_relax_d{d}_m{m}", [u1, lam1, A, b, ur],
                        [ca.vertcat(r2["x"][:d], r2["lam_a"])])
    return ca.Function.if_else(f"lfh_relax_switch_d{d}_m{m}", relax, keep)


def _symbols_sx(d: int, m: int, row_major: bool = False) -> list[ca.SX]:
    return [ca.SX.sym(x.name(), x.sparsity()) for x in _symbols(d, m, row_major)]


@functools.lru_cache(maxsize=None)
def _clean_inputs(d: int) -> ca.Function:
    """(x_v, u_ref, k_f) -> (x_v, u_ref, k_f cleaned, good_in, ur_ok).

    A Function of its own: inside one SX graph the selections would be pushed
    into every product that uses them and repeated there.
    """
    x_v, u_ref, k_f = ca.SX.sym("x_v", d), ca.SX.sym("u_ref", d), ca.SX.sym("k_f")
    ur_ok = _all(_finite(u_ref))
    good_in = ca.logic_and(ca.logic_and(_all(_finite(x_v)), ur_ok),
                           ca.logic_and(_finite(k_f), k_f >= 0))
    return ca.Function(f"lfh_clean_d{d}", [x_v, u_ref, k_f],
                       [_clean(x_v), _clean(u_ref), _clean(k_f), good_in, ur_ok])


@functools.lru_cache(maxsize=None)
def _pre(d: int, m: int, row_major: bool = False, extras: bool = True) -> ca.Function:
    """Scalar (SX) pre-processing: validated, unit-scaled rows and flags.

    Built as SX so the generated C is straight-line scalar code (an MX graph
    would be one loop and one temporary per elementwise operation).  Takes
    the cleaned ``x_v``, ``u_ref`` (see :func:`_clean_inputs`).  ``extras``
    adds the two outputs only the sensitivities use (``h`` and ``g_i' x_v``
    of the rows in use, 0 elsewhere).
    """
    _, _, h, g_in, H_in, k1, k2, mask, _ = _symbols_sx(d, m, row_major)
    g, H = (g_in.T, H_in.T) if row_major else (g_in, H_in)   # SX transposes cost nothing
    xv, ur = ca.SX.sym("xv", d), ca.SX.sym("ur", d)
    # One magnitude per row: NaN, inf or an absurd entry anywhere in the row
    # makes it fail the comparison (cheaper than a test per entry).  Raw row
    # data is only ever used through an if_else on `ok`, which selects
    # without arithmetic, so a bad row's NaN cannot leak.
    # The Hessian enters only through x_v' H_i x_v = H[i, :] . kron(x_v, x_v)
    # (H_i row-major): a NaN or inf in H makes that term NaN, which the same
    # magnitude test catches; an absurd H_i is harmless when its term is not.
    quad = ca.mtimes(H, ca.kron(xv, xv))
    row_mag = (ca.fabs(h) + ca.fabs(k1) + ca.fabs(k2) + ca.sum2(ca.fabs(g)) + ca.fabs(quad))
    row_fin = ca.logic_and(row_mag < LIMIT, ca.logic_and(k1 >= 0, k2 >= 0))
    gnorm = ca.sqrt(ca.sum2(g * g))
    used = mask > 0.5
    ok = ca.logic_and(ca.logic_and(used, row_fin), gnorm > G_EPS)
    degenerate = _any(ca.logic_and(used, ca.logic_not(ok)))

    safe_norm = ca.if_else(ok, gnorm, 1)
    # CasADi folds x * (1 / y) into x / y, so the products below are divisions
    # by safe_norm; sqrt(1 / ||g||^2) would keep them products, but measured
    # slower (one division and one root in a chain on every row).
    inv_norm = 1 / safe_norm
    ok_d = ca.repmat(ok, 1, d)
    A = ca.if_else(ok_d, g * ca.repmat(-inv_norm, 1, d), 0)     # unit rows: A u <= b
    g_xv = ca.mtimes(g, xv)
    B = quad + k2 * g_xv + k1 * h                               # B_i of the CBF row
    b = ca.if_else(ok, B * inv_norm, ca.inf)

    # The projection is positively homogeneous in (u_ref, b): a problem with
    # magnitudes beyond QP_SCALE is solved scaled down to QP_SCALE and its
    # answer scaled back (daqp fails on huge violations otherwise; its
    # tolerances are absolute, so ordinary problems are left unscaled).
    b_max = _max_of(ca.if_else(ok, ca.fabs(b), 0))             # finite: ok rows only
    scale = _max_of(ca.vertcat(ca.fabs(ur), b_max)) / QP_SCALE  # ur is cleaned
    sigma = ca.if_else(scale > 1, scale, 1)
    inv_sigma = 1 / sigma                      # one division (exactly 1 when unscaled)
    feas_tol = FEAS_TOL * (1 + b_max) * inv_sigma
    outs = [A, b * inv_sigma, ur * inv_sigma, sigma, ok, degenerate, safe_norm, feas_tol]
    if extras:
        outs += [ca.if_else(ok, h, 0), ca.if_else(ok, g_xv, 0)]
    name = f"lfh_pre{'_rm' if row_major else ''}{'' if extras else '_core'}_d{d}_m{m}"
    return ca.Function(name, [xv, ur, h, g_in, H_in, k1, k2, mask], outs)


@functools.lru_cache(maxsize=None)
def _check(d: int, m: int) -> ca.Function:
    """(u1, A, bs, ok, tol) -> 1 if the hard QP's answer satisfies every used row.

    A row test each, summed (no ``mmax``: see :func:`_all`); a NaN answer
    fails its test, so the relaxed QP is tried.
    """
    u1, A, bs = ca.SX.sym("u1", d), ca.SX.sym("A", m, d), ca.SX.sym("bs", m)
    ok, tol = ca.SX.sym("ok", m), ca.SX.sym("tol")
    row_ok = ca.if_else(ok, ca.mtimes(A, u1) - bs <= tol, 1)
    return ca.Function(f"lfh_check_d{d}_m{m}", [u1, A, bs, ok, tol], [_all(row_ok)])


@functools.lru_cache(maxsize=None)
def _post(d: int, m: int, extras: bool = True) -> ca.Function:
    """Scalar (SX) post-processing: outputs and status from the QP answer.

    ``extras`` adds the outputs only the sensitivities use (the multipliers
    of the unit rows, and whether the answer is live).
    """
    sol = ca.SX.sym("sol", d + m)
    urs, sigma, ok = ca.SX.sym("urs", d), ca.SX.sym("sigma"), ca.SX.sym("ok", m)
    safe_norm, good_in = ca.SX.sym("safe_norm", m), ca.SX.sym("good_in")
    degenerate, ur, ur_ok = ca.SX.sym("degenerate"), ca.SX.sym("ur", d), ca.SX.sym("ur_ok")
    kf, feasible = ca.SX.sym("kf"), ca.SX.sym("feasible")
    du = sigma * (sol[:d] - urs)          # u_cbf - u_ref, exact 0 when inactive
    u, lam = ur + du, sigma * sol[d:]
    # finiteness only: relaxed multipliers are W * slack and may exceed LIMIT
    solved_ok = ca.logic_and(_all(_isfinite(u)), _all(_isfinite(lam)))
    live = ca.logic_and(good_in, solved_ok)
    lam = ca.if_else(ok, lam, 0)
    u_out = ca.if_else(live, u, ca.if_else(ur_ok, ur, ca.DM.zeros(d)))
    F = ca.if_else(live, kf * du, ca.DM.zeros(d))
    mu = ca.if_else(live, lam / safe_norm, ca.DM.zeros(m))
    status = (
        ca.if_else(ca.logic_and(live, ca.logic_not(feasible)), 1, 0)
        + 2 * degenerate
        + 4 * ca.logic_not(good_in)
        + 8 * ca.logic_and(good_in, ca.logic_not(solved_ok))
    )
    ins = [sol, urs, sigma, ok, safe_norm, good_in, degenerate, ur, ur_ok, kf, feasible]
    outs = [u_out, F, mu, status] + ([lam, live] if extras else [])
    return ca.Function(f"lfh_post{'' if extras else '_core'}_d{d}_m{m}", ins, outs)


def _graph(d: int, m: int, with_sens: bool, row_major: bool = False):
    """Build the expression graph; returns (inputs, outputs)."""
    syms = x_v, u_ref, h, g, H, k1, k2, mask, k_f = _symbols(d, m, row_major)
    xv, ur, kf, good_in, ur_ok = _clean_inputs(d)(x_v, u_ref, k_f)
    pre = _pre(d, m, row_major, extras=with_sens)(xv, ur, h, g, H, k1, k2, mask)
    A, bs, urs, sigma, ok, degenerate, safe_norm, feas_tol = pre[:8]

    hard = _conic(f"lfh_qp_d{d}_m{m}", d, m)
    r1 = hard(h=ca.DM.eye(d), g=-urs, a=A, lba=-ca.inf, uba=bs,
              lbx=-ca.inf, ubx=ca.inf)
    u1, lam1 = r1["x"], r1["lam_a"]
    feasible = _check(d, m)(u1, A, bs, ok, feas_tol)

    # relaxed QP, evaluated only when the hard answer violates a row: a
    # Switch between two Functions of the *values* (u1, lam1, A, b, u_ref),
    # so the hard QP is not evaluated a second time inside the branch.
    sol = _relax_switch(d, m)(ca.logic_not(feasible), u1, lam1, A, bs, urs)
    post = _post(d, m, extras=with_sens)(
        sol, urs, sigma, ok, safe_norm, good_in, degenerate, ur, ur_ok, kf, feasible)
    outs = list(post[:4])
    if not with_sens:
        return syms, outs
    lam, live = post[4:]

    # Sensitivities from the KKT differential on the active set S:
    #   du + A_S' dlam_S = 0,   A_S du - delta dlam_S = db_S
    # (delta = 1/W for the relaxed QP, a tiny regulariser for the hard QP).
    act = ca.logic_and(ok, lam > ACTIVE_TOL * (1 + ca.norm_2(ur)))
    delta = ca.if_else(feasible, 1e-12, 1.0 / RELAX_WEIGHT)
    K = ca.blockcat([
        [ca.DM.eye(d), A.T],
        [A * ca.repmat(act, 1, d), -ca.diag(ca.if_else(act, delta, 1.0))],
    ])
    h_ok, g_xv = pre[8:]
    db_dk1 = ca.if_else(act, h_ok / safe_norm, 0)
    db_dk2 = ca.if_else(act, g_xv / safe_norm, 0)
    rhs = ca.vertcat(ca.DM.zeros(d, m), ca.diag(db_dk1))
    rhs2 = ca.vertcat(ca.DM.zeros(d, m), ca.diag(db_dk2))
    solved = ca.solve(K, ca.horzcat(rhs, rhs2), "qr", {})
    du_dk1, du_dk2 = solved[:d, :m], solved[:d, m:]
    gate = ca.if_else(live, kf, 0)
    outs += [gate * du_dk1, gate * du_dk2]
    return syms, outs


@functools.lru_cache(maxsize=None)
def force_function(d: int = 3, m_max: int = 16) -> ca.Function:
    """Named CasADi Function ``lfh_force_d{d}_m{m_max}``: the CBF-QP force.

    Parameters
    ----------
    d
        Spatial dimension, 2 or 3.
    m_max
        Number of constraint slots; unused slots have ``mask = 0``.

    Returns
    -------
    casadi.Function
        ``(x_v, u_ref, h, g, H, k1, k2, mask, k_f) -> (u_cbf, F, mu, status)``;
        see the module docstring for shapes and the status rule.
    """
    _check_dims(d, m_max)
    syms, outs = _graph(d, int(m_max), with_sens=False)
    return ca.Function(f"lfh_force_d{d}_m{m_max}", syms, outs,
                       list(INPUT_NAMES), list(OUTPUT_NAMES))


@functools.lru_cache(maxsize=None)
def force_function_row_major(d: int = 3, m_max: int = 16) -> ca.Function:
    """:func:`force_function` with ``g`` and ``H`` in C's row-major layout.

    Named ``lfh_force_rm_d{d}_m{m_max}``; the same graph, except that ``g``
    is a (d, m) and ``H`` a (d*d, m) input, which CasADi stores exactly as C
    stores ``g[m][d]`` and ``H[m][d][d]``.  ``lfh codegen`` generates C from
    it, so the C wrapper passes the caller's arrays without transposing.
    """
    _check_dims(d, m_max)
    syms, outs = _graph(d, int(m_max), with_sens=False, row_major=True)
    return ca.Function(f"lfh_force_rm_d{d}_m{m_max}", syms, outs,
                       list(INPUT_NAMES), list(OUTPUT_NAMES))


@functools.lru_cache(maxsize=None)
def sensitivity_function(d: int = 3, m_max: int = 16) -> ca.Function:
    """Named CasADi Function ``lfh_force_sens_d{d}_m{m_max}``.

    Same inputs as :func:`force_function`; outputs
    ``(u_cbf, F, mu, status, dF_dk1, dF_dk2)`` where ``dF_dk1[:, i]`` is the
    derivative of the force with respect to row ``i``'s ``k1`` (shape d x m).
    The derivative is the one-sided one of the active set the solver found
    (rows with zero multiplier count as inactive); it is zero for ignored rows
    and whenever the force is forced to zero.
    """
    _check_dims(d, m_max)
    syms, outs = _graph(d, int(m_max), with_sens=True)
    return ca.Function(f"lfh_force_sens_d{d}_m{m_max}", syms, outs,
                       list(INPUT_NAMES), list(SENS_OUTPUT_NAMES))
