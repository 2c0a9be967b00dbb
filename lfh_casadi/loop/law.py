r"""The haptic force law of one tick, and the state it carries between ticks.

Math
----
.. math::

    u_{ref} = (x_{vd} - x_v) / \Delta t_{ref},\qquad
    F = k_f\,(u_{cbf} - u_{ref}),\quad |F| \le f_{max}

with ``u_cbf`` from the CBF-QP of the rows (the generated C solver,
:func:`lfh_casadi.qp.binding.load`). Row ``i`` of group ``s_i`` takes the
gains ``(k1, k2)`` of that group from the :class:`~lfh_casadi.loop.gains.GainsTable`.
At most ``m_max`` rows enter the QP: the smallest ``h`` (:func:`closest_rows`).
A ramped gains update (:meth:`GainsTable.update` with ``ramp_s > 0``) moves
the table to each tick's time before the rows are packed, so the force of
a gain switch is continuous in time and each tick uses, and reports
through the table, the gains of that instant.

Safety rules
------------
* A tick never returns a non-finite force or one above ``f_max``: such a
  solver answer becomes ``F = 0`` with :attr:`Status.SOLVER_FAILED`.
* **stale inputs**: when the state or the rows are older than ``stale_s``
  (their ages come in with every tick; ``inf``: never received) the force
  scale ramps to zero over ``ramp_s``, and back up to one over ``ramp_s``
  when both are fresh again; a tick whose scale is below one carries
  :attr:`Status.WATCHDOG`. The first tick with fresh inputs starts at full
  scale.

Events
------
The law does no I/O: what a loop counts it reports through two callables
given to :class:`ForceLaw`: ``fault(counter, message)`` for events
(``rows/truncated``, ``rows/unknown_group``, ``watchdog/state_stale``,
``watchdog/constraints_stale``, ``fault/force_out_of_range``) and
``count(counter)`` for per-tick conditions (``fault/bad_input``,
``watchdog/no_state``, ``fault/solver_failed``).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, NamedTuple

import numpy as np

from lfh_casadi.checks import require_positive
from lfh_casadi.constraints.rows import ConstraintSet
from lfh_casadi.errors import ValidationError
from lfh_casadi.loop.gains import GainsTable
from lfh_casadi.qp.status import Status


@dataclass(frozen=True)
class LawSettings:
    """Settings of the force law (the law's part of the ``[haptic]`` table of a rig file)."""

    #: spatial dimension d (2 or 3)
    dim: int = 3
    #: constraint rows the QP takes (the closest ones are kept)
    m_max: int = 16
    #: force gain k_f [N/(m/s^2)]
    k_f: float = 1.0
    #: force limit |F| <= f_max [N]
    f_max: float = 10.0
    #: time constant of u_ref = (x_vd - x_v) / dt_ref [s]
    dt_ref: float = 0.5
    #: state / constraints older than this ramp the force to zero [s]
    stale_s: float = 0.1
    #: time for the force to ramp from full to zero (and back) [s]
    ramp_s: float = 0.1
    #: gains of rows whose group the loop has no gains for (k1, k2)
    default_gains: tuple[float, float] = (1.0, 2.0)

    #: the positive time and gain settings checked by :meth:`__post_init__`
    _positive = ("k_f", "f_max", "dt_ref", "stale_s", "ramp_s")

    def __post_init__(self) -> None:
        """Check every field.

        Raises
        ------
        ValidationError
            Naming the first field that is out of range.
        """
        if self.dim not in (2, 3):
            raise ValidationError("dim", f"expected 2 or 3, got {self.dim!r}")
        if not (isinstance(self.m_max, int) and 1 <= self.m_max <= 64):
            raise ValidationError("m_max", f"expected an int in [1, 64], got {self.m_max!r}")
        require_positive(self, *self._positive)
        k = tuple(self.default_gains)
        if len(k) != 2 or not all(isinstance(x, (int, float)) and x > 0 for x in k):
            raise ValidationError("default_gains", f"expected (k1, k2) > 0, got {k!r}")
        object.__setattr__(self, "default_gains", (float(k[0]), float(k[1])))


def closest_rows(rows: ConstraintSet, m_max: int) -> ConstraintSet:
    """Return the ``m_max`` rows of smallest ``h`` in their given order (``rows`` itself if fewer).

    Ties keep the earlier row.
    """
    if rows.m <= m_max:
        return rows
    keep = np.sort(np.argsort(rows.h, kind="stable")[:m_max])
    return ConstraintSet(rows.h[keep], rows.grad[keep], rows.hess[keep], rows.group[keep])


class Tick(NamedTuple):
    """What one tick of the law gives.

    Attributes
    ----------
    force
        (d,) force [N], finite, ``|F| <= f_max`` (times the ramp scale).
    u_ref
        (d,) reference acceleration ``(x_vd - x_v) / dt_ref`` [m/s^2].
    status
        :class:`~lfh_casadi.qp.status.Status` bits of the tick, as an ``int``.
    rows
        The rows the QP took (at most ``m_max``; the given set if it fitted).
    """

    force: np.ndarray
    u_ref: np.ndarray
    status: int
    rows: ConstraintSet


_tuple_new = tuple.__new__  # a Tick without its Python-level __new__
# the bits as plain ints: ``int & Status.X`` runs the enum's Python-level operator
_BAD_INPUT = int(Status.BAD_INPUT)
_SOLVER_FAILED = int(Status.SOLVER_FAILED)
_WATCHDOG = int(Status.WATCHDOG)


def _ignore(*_args: Any) -> None:
    pass


class ForceLaw:
    """The force law of the haptic loop, with its ramp and row-packing state.

    Not thread-safe: the caller serialises :meth:`step` and changes of
    :attr:`gains` (the bus node holds its lock around both).

    Parameters
    ----------
    settings
        Law settings (:class:`LawSettings`, or a subclass such as the bus
        node's settings).
    gains
        The gains table; updates go through it (:meth:`GainsTable.update`).
    solver
        A force solver with the interface of :func:`lfh_casadi.qp.binding.load`
        (``set_rows`` / ``step``; default: loaded for ``(dim, m_max)``).
    fault, count
        Where events and per-tick conditions are reported (see the module
        docstring); default: nowhere.

    Raises
    ------
    ValidationError
        If ``solver`` is not for ``dim`` or has fewer than ``m_max`` slots.
    """

    def __init__(self, settings: LawSettings, gains: GainsTable, solver: Any = None, *,
                 fault: Callable[[str, str], None] = _ignore,
                 count: Callable[[str], None] = _ignore) -> None:
        if solver is None:
            from lfh_casadi.qp import binding

            solver = binding.load(settings.dim, settings.m_max)
        if solver.dim != settings.dim or solver.m_max < settings.m_max:
            raise ValidationError("solver", f"expected a solver for dim={settings.dim}, "
                                            f"m_max>={settings.m_max}, got {solver.dim}, "
                                            f"{solver.m_max}")
        self.settings = settings
        self.gains = gains
        self.solver = solver
        self._fault = fault
        self._count = count
        #: force scale of the stale-input ramp, in [0, 1]
        self.scale = 0.0
        self._last_step: float | None = None
        #: (rows given, rows used) of the last cut
        self._cut: tuple[ConstraintSet, ConstraintSet] | None = None
        #: (rows, gains version) last packed into the solver with set_rows
        self._packed: tuple[ConstraintSet, int] | None = None

    def ramp(self, now: float, state_age: float, rows_age: float) -> float:
        """Advance the stale-input ramp to ``now``; the new scale.

        Parameters
        ----------
        now
            Time of the tick [s] (any monotonic clock).
        state_age, rows_age
            Seconds since the state and the rows were received (``inf``: never).
        """
        s = self.settings
        stale = (state_age > s.stale_s) or (rows_age > s.stale_s)
        last = self._last_step
        dt = 0.0 if last is None else now - last
        self._last_step = now
        was = self.scale
        if stale:
            self.scale = max(0.0, was - dt / s.ramp_s)
            if was == 1.0:
                which = "state" if state_age > s.stale_s else "constraints"
                self._fault(f"watchdog/{which}_stale", "force ramps to zero")
        else:
            self.scale = 1.0 if last is None else min(1.0, was + dt / s.ramp_s)
        return self.scale

    def select(self, rows: ConstraintSet) -> ConstraintSet:
        """Return the rows the QP takes from ``rows`` (cut to ``m_max``), cached per set.

        A group index past the gains table's end gets the default gains.
        """
        cut = self._cut
        if cut is not None and cut[0] is rows:
            return cut[1]
        m_max = self.settings.m_max
        used = closest_rows(rows, m_max)
        if used is not rows:
            self._fault("rows/truncated", f"{rows.m} rows, the QP takes {m_max}")
        if used.m and used.group.max() >= len(self.gains):
            top = int(used.group.max())
            for _ in self.gains.ensure(top):
                self._fault("rows/unknown_group", f"row group {top} has no gains; using "
                                                  f"{self.gains.default}")
        self._cut = (rows, used)
        return used

    def step(self, x_vd: np.ndarray, x_v: np.ndarray, rows: ConstraintSet, now: float,
             state_age: float, rows_age: float) -> Tick:
        """Force of one tick.

        Parameters
        ----------
        x_vd
            (d,) commanded velocity [m/s].
        x_v
            (d,) velocity of the drone [m/s]; NaN before the first state.
        rows
            The latest constraint rows (any number; see :meth:`select`).
        now
            Time of the tick [s].
        state_age, rows_age
            Seconds since the state and the rows were received (``inf``: never).

        Returns
        -------
        Tick
            Force, ``u_ref``, status and the rows used.
        """
        s = self.settings
        scale = self.ramp(now, state_age, rows_age)
        used = self.select(rows)
        u_ref = (x_vd - x_v) / s.dt_ref
        # rows change at the constraint rate, x_v and u_ref every tick: pack
        # the rows into the solver only when they or the gains changed (each
        # tick of a ramped gains update: the table moves to ``now`` first)
        gains = self.gains
        if gains.ramping:
            gains.advance(now)
        packed = self._packed
        if packed is None or packed[0] is not used or packed[1] != gains.version:
            k1, k2 = gains.row_gains(used.group)
            self.solver.set_rows(used.h, used.grad, used.hess, k1=k1, k2=k2, k_f=s.k_f,
                                 f_max=s.f_max)
            self._packed = (used, gains.version)
        r = self.solver.step(x_v, u_ref)
        force = np.asarray(r.F, dtype=float)
        status = int(r.status)
        norm = math.hypot(*force.tolist())
        if not (math.isfinite(norm) and norm <= s.f_max * (1 + 1e-9)):
            self._fault("fault/force_out_of_range", f"|F| = {norm}")
            force = np.zeros(s.dim)
            status |= _SOLVER_FAILED
        if status & _BAD_INPUT:  # before the first state the inputs are NaN by design
            self._count("watchdog/no_state" if state_age == math.inf else "fault/bad_input")
        if status & _SOLVER_FAILED:
            self._count("fault/solver_failed")
        if scale < 1.0:
            force = force * scale
            status |= _WATCHDOG
        return _tuple_new(Tick, (force, u_ref, status, used))
