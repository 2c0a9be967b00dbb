"""``lfh eval``: score a gains file on recorded sessions against each one's own edits."""

from __future__ import annotations

import argparse
from pathlib import Path

from lfh_casadi.cli.fit import add_annotation_args


def register(sub) -> None:
    """Add the ``eval`` parser."""
    p = sub.add_parser("eval", help="score given gains on sessions (held-out flights)",
                       description="Score the gains of a gains TOML on each session against "
                       "that session's own edits (exact QPs): the held-out check of a fit.")
    p.add_argument("sessions", type=Path, nargs="+", metavar="SESSION",
                   help="session file(s) (.lfhs, .npz layout, recording)")
    p.add_argument("--gains", type=Path, required=True,
                   help="gains TOML (e.g. gains-topk.toml from lfh fit)")
    add_annotation_args(p)
    p.add_argument("--out", type=Path, help="also write metrics.json into this folder")
    p.set_defaults(func=run)


def evaluate(gains_path: Path, flights: list) -> dict:
    """Return the ``metrics.json`` document of the gains file on every flight.

    ``{"gains": FILE, "sessions": {NAME: {n_informative, nominal_mse, mse,
    mean_error, mse_reduction_pct}}}``; groups the file does not name keep the
    flight's nominal gains.
    """
    from lfh_casadi.errors import ValidationError
    from lfh_casadi.fit.pipeline import score, theta_from_gains
    from lfh_casadi.session.files import load_gains

    gains = load_gains(gains_path)
    doc = {"gains": str(gains_path), "sessions": {}}
    for f in flights:
        s = f.session
        if s.annotations is None or s.annotations.m == 0:
            raise ValidationError("annotations", f"session {f.name!r} has no edits to score "
                                  "against; add them with lfh annotate or pass --annotations-for "
                                  "SESSION=FILE", s.source)
        sc = score(s, theta_from_gains(s, gains, str(gains_path)))
        doc["sessions"][f.name] = {k: sc[k] for k in ("n_informative", "nominal_mse", "mse",
                                                      "mean_error", "mse_reduction_pct")}
    return doc


def run(args: argparse.Namespace) -> int:
    """Run ``lfh eval``."""
    from lfh_casadi.cli.fit import load_flights
    from lfh_casadi.errors import ValidationError
    from lfh_casadi.fit.report import eval_table, write_eval

    if args.out is not None:
        try:
            args.out.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise ValidationError("--out", f"cannot create the output folder ({exc.strerror})",
                                  str(args.out)) from None
    flights = load_flights(args.sessions, args.annotations, args.annotations_for)
    doc = evaluate(args.gains, flights)
    print(eval_table(doc))
    if args.out is not None:
        write_eval(doc, args.out)
    return 0
