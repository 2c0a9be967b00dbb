"""``lfh codegen``: generate (and build) the C force solver for a haptic loop.

Writes a self-contained folder (see :mod:`lfh_casadi.qp.codegen`) and compiles
its shared library with the system C compiler; the folder, copied anywhere,
rebuilds with ``make``.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from lfh_casadi.qp import codegen


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add the ``codegen`` sub-command."""
    p = subparsers.add_parser("codegen", help="generate the C force solver (lfh_force.h)",
                              description=__doc__.splitlines()[0])
    p.add_argument("--dim", type=int, default=3, choices=codegen.D_CHOICES,
                   help="spatial dimension d (default 3)")
    p.add_argument("--m-max", type=int, default=16,
                   help=f"constraint slots, 1..{codegen.M_MAX_LIMIT} (default 16)")
    p.add_argument("--out", type=Path, default=None,
                   help="output folder (default ./lfh_force_d{dim}_m{m_max})")
    p.add_argument("--no-build", action="store_true",
                   help="only write the sources; build later with make")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """Generate the folder, build the library unless ``--no-build``."""
    codegen.check_size(args.dim, args.m_max)
    out = args.out or Path(f"lfh_force_d{args.dim}_m{args.m_max}")
    pkg = codegen.generate_package(out, args.dim, args.m_max)
    print(f"wrote {pkg.fn_name} sources to {pkg.path}/ (API: {pkg.path / 'lfh_force.h'})")
    if args.no_build:
        print(f"build with: make -C {pkg.path}")
        return 0
    lib = codegen.build_package(pkg)
    print(f"built {lib}")
    print(f"example 1 kHz loop: make -C {pkg.path} run")
    return 0
