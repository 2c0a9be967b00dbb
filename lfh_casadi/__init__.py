"""lfh_casadi: Learning from Haptics with a CasADi CBF-QP and a bilevel Ipopt fit.

The core, one subpackage per stage of the flow (imports point down the list):

``session``
    The recorded flight (:class:`~lfh_casadi.session.Session`), its two file
    formats, and the edits and gains TOML files.
``constraints``
    Constraint rows (:class:`~lfh_casadi.constraints.ConstraintSet`) and their
    sources: primitives, rigid poses, SDF grids, FPV depth + label images.
``qp``
    The CBF-QP as named CasADi Functions, its status bits, the compiled and
    generated C forms (``c_src/``), one force-solver front-end and the
    batched forces of a session.
``scripted``
    The scripted operator and annotator, and synthetic flights.
``editor``
    The replay editor where a user makes the edits (``lfh annotate``).
``preference``
    The GP that turns sparse edits into a desired force scale.
``fit``
    The learning problem, the bilevel (Ipopt) and DiffQP fits, the pipeline
    over variants and its reports (the gains files).
``loop``
    The haptic control law: stylus to ``x_vd`` to ``u_ref``, the rows the QP
    takes, the gains per row, the stale-input ramp.
``cli``
    The command line ``lfh``: the top layer, above :mod:`bridge` and
    :mod:`drivers`.
"""
