"""The command line ``lfh`` (the top layer: it wires the core, the bus and the drivers).

:func:`lfh_casadi.cli.main.main` is the entry point; each sub-command is a
module of its own, imported only when it runs.
"""
