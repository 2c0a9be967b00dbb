"""The CBF-QP: CasADi Functions, their compiled and generated C forms, one solver front-end.

:mod:`~lfh_casadi.qp.cbf_qp` builds the named Functions;
:mod:`~lfh_casadi.qp.compiled` compiles them for batch use;
:mod:`~lfh_casadi.qp.codegen` writes the drop-in C package (``c_src/``),
patching CasADi's C with the checked patches of :mod:`~lfh_casadi.qp.patches`;
:mod:`~lfh_casadi.qp.binding` loads one step solver from its table of
backends, one per file (:mod:`~lfh_casadi.qp.backend_c`: the generated C;
:mod:`~lfh_casadi.qp.backend_casadi`: the interpreted Function; both on
:mod:`~lfh_casadi.qp.solver_base`);
:mod:`~lfh_casadi.qp.packing` lays row-major problems out for the mapped
Functions; :mod:`~lfh_casadi.qp.forces` solves a whole session.
"""
