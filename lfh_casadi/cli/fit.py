"""``lfh fit``: fit the CBF gains of one or several recorded sessions to their edits."""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from lfh_casadi.fit.flights import FLIGHT_WEIGHTS
from lfh_casadi.fit.pipeline import METHODS
from lfh_casadi.fit.problem import VARIANTS, FitSettings


def register(sub) -> None:
    """Add the ``fit`` parser."""
    p = sub.add_parser("fit", help="fit gains to a session's edits",
                       description="Fit per-group CBF gains so the force matches the edits. "
                       "Several sessions are fitted jointly: one gain set for the edits of all "
                       "of them, top-K chosen over all.")
    p.add_argument("sessions", type=Path, nargs="+", metavar="SESSION",
                   help="session file(s) (.lfhs, .npz layout, recording)")
    add_annotation_args(p)
    p.add_argument("--flight-weight", choices=FLIGHT_WEIGHTS, default="equal",
                   help="joint fits: 'equal' (default) gives each flight the same total weight, "
                   "so a long flight does not drown a short one's edits; 'samples' weighs "
                   "every informative sample the same")
    p.add_argument("--cross-validate", action="store_true",
                   help="also fit leave-one-flight-out (>= 2 sessions) and report, per "
                   "held-out flight, the MSE reduction kept against its own fit")
    p.add_argument("--variant", action="append", choices=[*VARIANTS, "all"],
                   help="variant to fit; repeat, or 'all' (default: all)")
    p.add_argument("--k", type=int, default=2, help="K of the top-K variants (default 2)")
    p.add_argument("--lam", type=float, default=FitSettings.lam, help="regularization λ")
    p.add_argument("--method", choices=METHODS, default="bilevel")
    p.add_argument("--out", type=Path, default=Path("lfh-fit"), help="output folder")
    p.add_argument("--quiet", action="store_true", help="no progress on stderr")
    p.set_defaults(func=run)


def add_annotation_args(p) -> None:
    """Add ``--annotations FILE`` (one session) and ``--annotations-for SESSION=FILE``."""
    p.add_argument("--annotations", type=Path,
                   help="edits TOML (overrides the session's own; one session only)")
    p.add_argument("--annotations-for", action="append", default=[], metavar="SESSION=FILE",
                   help="edits TOML for one of the sessions (its path as given or its file "
                   "name without suffix); repeat")


def load_flights(paths: list[Path], annotations: Path | None = None,
                 annotations_for: list[str] = ()) -> list:
    """Load the sessions as named flights, with the edits given on the command line.

    Raises
    ------
    ValidationError
        ``--annotations`` with several sessions, a malformed or unmatched
        ``--annotations-for``, or an unreadable file.
    """
    from lfh_casadi.cli.inputs import load_any
    from lfh_casadi.errors import ValidationError
    from lfh_casadi.fit.flights import Flight, unique_names
    from lfh_casadi.session.files import load_annotations

    if annotations is not None and len(paths) > 1:
        raise ValidationError("--annotations", "applies to one session only; with several "
                              "give --annotations-for SESSION=FILE per session")
    names = unique_names([p.name if p.is_dir() else p.stem for p in paths])
    edits: dict[int, Path] = {0: annotations} if annotations is not None else {}
    for item in annotations_for:
        key, sep, file = item.partition("=")
        if not sep or not key or not file:
            raise ValidationError("--annotations-for", f"expected SESSION=FILE, got {item!r}")
        hits = [i for i, (p, n) in enumerate(zip(paths, names, strict=True))
                if key in (str(p), n) or Path(key).resolve() == p.resolve()]
        if len(hits) != 1:
            raise ValidationError("--annotations-for", f"{key!r} matches "
                                  f"{'none' if not hits else 'several'} of the sessions "
                                  f"{[str(p) for p in paths]} (names {names})")
        edits[hits[0]] = Path(file)
    flights = []
    for i, (path, name) in enumerate(zip(paths, names, strict=True)):
        session = load_any(path)
        if i in edits:
            session = session.with_annotations(load_annotations(edits[i]))
        flights.append(Flight(name, session))
    return flights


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
    from lfh_casadi.errors import ValidationError
    from lfh_casadi.fit.pipeline import cross_validate, fit_flights, folds
    from lfh_casadi.fit.report import cv_table, flights_table, table, write_outputs

    progress = progress_printer(args.quiet)
    if args.cross_validate:
        folds(len(args.sessions))   # refuse before loading anything
    flights = load_flights(args.sessions, args.annotations, args.annotations_for)
    settings = FitSettings(k=args.k, lam=args.lam)
    try:  # fail before the fit, not after it, when the output folder cannot be made
        args.out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ValidationError("--out", f"cannot create the output folder ({exc.strerror})",
                              str(args.out)) from None
    if progress:
        for f in flights:
            progress(f"loaded {f.session.n} samples, {f.session.n_groups} groups "
                     f"from {f.session.source or f.name}")
    report = fit_flights(flights, args.variant, args.method, settings, args.flight_weight,
                         progress)
    if args.cross_validate:
        report.cross_validation = cross_validate(flights, args.variant, args.method, settings,
                                                 args.flight_weight, progress)
    files = write_outputs(report, args.out)
    print(table(report))
    if len(flights) > 1:
        print()
        print(flights_table(report))
    if report.cross_validation is not None:
        print()
        print(cv_table(report.cross_validation))
    if progress:
        progress(f"wrote {', '.join(str(p) for p in files.values())}")
    return 0
