"""``lfh demo``: the method end to end in the MuJoCo simulator, for both safety representations.

For each scenario (``fpv``: semantic constraints from the rendered depth and
labels; ``sdf``: signed distance grids of the same obstacles) a scripted
operator flies the demo world with nominal gains, a scripted annotator edits
the force at a few instants, every variant is fitted, and the best gains fly
again (see :mod:`lfh_casadi.cli.scenarios`).  Writes ``report.md``, ``metrics.json``
and the figures into ``--out`` and prints the result tables.
``--seconds`` shortens the flights (the tests use a few seconds).
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

from lfh_casadi.fit.pipeline import METHODS


def register(sub) -> None:
    """Add the ``demo`` parser."""
    p = sub.add_parser("demo", help="run the method end to end in the simulator (FPV and SDF)",
                       description=__doc__.splitlines()[0])
    p.add_argument("--scenario", choices=("fpv", "sdf", "both"), default="both",
                   help="safety representation (default: both)")
    p.add_argument("--out", type=Path, default=Path("lfh-demo"), help="output folder")
    p.add_argument("--seconds", type=float, default=40.0,
                   help="length of each flight [s] (default 40: one lap)")
    p.add_argument("--seed", type=int, default=0, help="seed of the start and the wobble")
    p.add_argument("--method", choices=METHODS, default="bilevel")
    p.add_argument("--quiet", action="store_true", help="no progress on stderr")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """Run the demo and print the tables."""
    from lfh_casadi.cli.fit import progress_printer
    from lfh_casadi.cli.scenarios import SCENARIOS, DemoSettings, run_demo
    from lfh_casadi.fit.report import table

    progress = progress_printer(args.quiet)
    say = None if progress is None else (
        lambda m: None if m.startswith(("bilevel", "diffqp")) else progress(m))
    scenarios = SCENARIOS if args.scenario == "both" else (args.scenario,)
    t0 = time.perf_counter()
    settings = DemoSettings(seconds=args.seconds, seed=args.seed, method=args.method)
    results = run_demo(scenarios, args.out, settings, say)
    for name, res in results.items():
        print(f"\n{name.upper()} ({res.nominal.n} samples, {res.nominal.annotations.m} edits; "
              f"second flight with the {res.variant} gains)")
        print(table(res.report))
    print(f"\nOutputs in {args.out}/ (report.md, metrics.json, before-after-*.png, "
          f"<scenario>/forces.png, <scenario>/gains-*.toml); {time.perf_counter() - t0:.0f} s")
    return 0
