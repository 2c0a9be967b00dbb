"""The status bits of one force evaluation: one flag type for every layer.

Each producer sets its own bits and passes the others through:

* the CBF-QP Functions (:mod:`lfh_casadi.qp.cbf_qp`, their ``status``
  output): ``RELAXED``, ``DEGENERATE``, ``BAD_INPUT``, ``SOLVER_FAILED``;
* the generated C wrapper (``lfh_force_eval``, ``enum lfh_force_status`` in
  ``c_src/lfh_force.h``) and the solvers of :mod:`lfh_casadi.qp.binding`:
  also ``SATURATED`` and ``BAD_ARGUMENT``;
* the haptic loop (the ``status`` field of every recorded ``Sample``):
  also ``WATCHDOG``.

The values are part of the file formats (recorded samples) and of the C
API; ``tests/lfh_casadi/qp/test_status.py`` holds them against the C header and
the message definition.
"""

from __future__ import annotations

import enum


class Status(enum.IntFlag):
    """Status bits of one force evaluation (see the module docstring for who sets which)."""

    OK = 0
    #: the constraint set was infeasible; the answer of the relaxed QP is returned
    RELAXED = 1
    #: at least one used row was degenerate and ignored
    DEGENERATE = 2
    #: x_v, u_ref, k_f or f_max unusable (non-finite, absurd or negative): zero force
    BAD_INPUT = 4
    #: the QP solver returned a non-finite answer: zero force
    SOLVER_FAILED = 8
    #: |F| was clipped to f_max
    SATURATED = 16
    #: the call itself was malformed (row count, NULL pointer): zero force
    BAD_ARGUMENT = 32
    #: a watchdog scaled this step's force (stale state or constraints)
    WATCHDOG = 64


#: bits that mean the force is zero whatever the rows asked for
ZERO_FORCE = Status.BAD_INPUT | Status.SOLVER_FAILED | Status.BAD_ARGUMENT

#: Status of every value below 128 (constructing an IntFlag costs microseconds)
BY_VALUE = tuple(Status(i) for i in range(128))
