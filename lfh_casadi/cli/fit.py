"""``lfh fit``: fit the CBF gains of a recorded session to its edits."""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from lfh_casadi.fit.pipeline import METHODS, fit_session
from lfh_casadi.fit.problem import VARIANTS, FitSettings


def register(sub) -> None:
    """Add the ``fit`` parser."""
    p = sub.add_parser("fit", help="fit gains to a session's edits",
                       description="Fit per-group CBF gains so the force matches the edits.")
    p.add_argument("session", type=Path, help="session file (.lfhs, .npz layout)")
    p.add_argument("--annotations", type=Path, help="edits TOML (overrides the session's own)")
    p.add_argument("--variant", action="append", choices=[*VARIANTS, "all"],
                   help="variant to fit; repeat, or 'all' (default: all)")
    p.add_argument("--k", type=int, default=2, help="K of the top-K variants (default 2)")
    p.add_argument("--lam", type=float, default=FitSettings.lam, help="regularization λ")
    p.add_argument("--method", choices=METHODS, default="bilevel")
    p.add_argument("--out", type=Path, default=Path("lfh-fit"), help="output folder")
    p.add_argument("--quiet", action="store_true", help="no progress on stderr")
    p.set_defaults(func=run)


def progress_printer(quiet: bool):
    """Return a callback printing elapsed time and a message on stderr (or nothing)."""
    if quiet:
        return None
    t0 = time.perf_counter()

    def show(msg: str) -> None:
        print(f"[{time.perf_counter() - t0:6.1f}s] {msg}", file=sys.stderr, flush=True)

    return show


def run(args: argparse.Namespace) -> int:
    """Run ``lfh fit``."""
    from lfh_casadi.cli.inputs import load_any
    from lfh_casadi.errors import ValidationError
    from lfh_casadi.fit.report import table, write_outputs
    from lfh_casadi.session.files import load_annotations

    progress = progress_printer(args.quiet)
    session = load_any(args.session)
    if args.annotations:
        session = session.with_annotations(load_annotations(args.annotations))
    settings = FitSettings(k=args.k, lam=args.lam)
    try:  # fail before the fit, not after it, when the output folder cannot be made
        args.out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ValidationError("--out", f"cannot create the output folder ({exc.strerror})",
                              str(args.out)) from None
    if progress:
        progress(f"loaded {session.n} samples, {session.n_groups} groups from {args.session}")
    report = fit_session(session, args.variant, args.method, settings, progress)
    files = write_outputs(report, args.out)
    print(table(report))
    if progress:
        progress(f"wrote {', '.join(str(p) for p in files.values())}")
    return 0
