"""``lfh demo``: the method end to end on the bundled example session.

The example session (``lfh_casadi/data/example.lfhs``) is a seeded synthetic
flight past labelled analytic obstacles (people, cars, trees, buildings)
with a scripted user's edits; the demo fits every variant and writes the
same outputs as ``lfh fit``.
"""

from __future__ import annotations

import argparse
from pathlib import Path

EXAMPLE = Path(__file__).resolve().parent / "data" / "example.lfhs"


def register(sub) -> None:
    """Add the ``demo`` parser."""
    p = sub.add_parser("demo", help="run the method end to end on the bundled example")
    p.add_argument("--out", type=Path, default=Path("lfh-demo"), help="output folder")
    p.add_argument("--method", choices=("bilevel", "diffqp"), default="bilevel")
    p.add_argument("--quiet", action="store_true")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """Fit the example session and print the table."""
    from .cli_fit import run as run_fit

    ns = argparse.Namespace(session=EXAMPLE, annotations=None, variant=None, k=2, lam=1e-4,
                            method=args.method, out=args.out, quiet=args.quiet)
    code = run_fit(ns)
    if not args.quiet:
        print(f"\nOutputs in {args.out}/ (report.md, metrics.json, forces.png, gains-*.toml)")
    return code
