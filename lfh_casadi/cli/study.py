"""``lfh study``: tools for studies across flights; ``unblind`` says which A/B set flew when.

``lfh study unblind RECORDING`` reads the haptic-loop samples of a recording
and splits them into stretches of one gain set: the label of a sample is the
blinded set its gains' source names (``ab:A``, ``ab:B``, ``ab:A (ramping)``
while the loop ramps to A, see :mod:`bridge.nodes.haptic`), ``-`` for gains
of no blinded set (nominal, a gains file, a message). A stretch starts with
the first sample of its label (the switch: the ramp to the new set starts
there) and ends with the last one before the next switch; ``ramp_end_s`` is
the time of its first sample on the set's own gains (none if the stretch
ended mid-ramp). Times are the samples' loop time ``t`` [s].
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any


@dataclass(frozen=True)
class Stretch:
    """One stretch of a recording flown with one gain set.

    Attributes
    ----------
    label
        ``"A"``, ``"B"``, or ``"-"`` (gains of no blinded set).
    source
        The gains source once the ramp ended (its last sample's, e.g. ``ab:A``).
    start_s, end_s
        Loop time of its first and last sample [s].
    ramp_end_s
        Loop time of its first sample off the ramp (None: it ended ramping).
    samples
        How many samples it holds.
    first_seq, last_seq
        Sequence numbers of its first and last sample.
    """

    label: str
    source: str
    start_s: float
    end_s: float
    ramp_end_s: float | None
    samples: int
    first_seq: int
    last_seq: int


def stretches(items: list[Any]) -> list[Stretch]:
    """Split samples (in loop order) into stretches of one label (see the module docstring)."""
    from bridge.nodes.haptic import ab_label

    out: list[Stretch] = []
    run: list[Any] = []

    def close() -> None:
        if not run:
            return
        steady = [s for s in run if not s.gains.source.endswith("(ramping)")]
        out.append(Stretch(ab_label(run[0].gains.source) or "-", run[-1].gains.source,
                           float(run[0].t), float(run[-1].t),
                           float(steady[0].t) if steady else None, len(run),
                           int(run[0].seq), int(run[-1].seq)))

    label = object()
    for smp in sorted(items, key=lambda s: (s.t, s.seq)):
        this = ab_label(smp.gains.source) or "-"
        if this != label:
            close()
            run = []
            label = this
        run.append(smp)
    close()
    return out


def unblind(path: str | Path, robot: str | None = None) -> list[Stretch]:
    """Return the stretches of the recording at ``path`` (see the module docstring).

    Raises
    ------
    ValidationError
        If the recording cannot be read, holds samples of several robots
        and ``robot`` is not given, or holds no samples.
    """
    from bridge.recording import samples
    from lfh_casadi.errors import ValidationError

    items, _bad = samples(path, robot)
    if not items:
        raise ValidationError("recording", "no haptic-loop samples in it; record the rig "
                                           "with lfh record (or lfh up) while the loop runs",
                              str(path))
    return stretches(items)


def format_table(rows: list[Stretch]) -> str:
    """Return the stretches as a text table."""
    lines = [f"{'set':<4} {'start_s':>9} {'ramp_end_s':>10} {'end_s':>9} {'samples':>8}  source"]
    for r in rows:
        ramp = "-" if r.ramp_end_s is None else f"{r.ramp_end_s:.3f}"
        lines.append(f"{r.label:<4} {r.start_s:>9.3f} {ramp:>10} {r.end_s:>9.3f} "
                     f"{r.samples:>8}  {r.source}")
    return "\n".join(lines)


def register(sub) -> None:
    """Add the ``study`` parser and its ``unblind`` sub-command."""
    p = sub.add_parser("study", help="study tools (unblind: which A/B gain set flew when)",
                       description=__doc__.splitlines()[0])
    tools = p.add_subparsers(dest="study_command", metavar="TOOL")
    u = tools.add_parser("unblind", help="which blinded gain set each stretch of a "
                                         "recording flew with",
                         description="Print the stretches of a recording flown with one "
                                     "gain set (A, B, or - for none).")
    u.add_argument("recording", type=Path, help="rosbag2 folder (or .mcap) from lfh record")
    u.add_argument("--robot", help="robot id (default: the only one with samples)")
    u.add_argument("--json", action="store_true", help="print a JSON list of stretches")
    u.set_defaults(func=run_unblind)
    p.set_defaults(func=lambda _a: (p.print_help(), 2)[1])


def run_unblind(args: argparse.Namespace) -> int:
    """Run ``lfh study unblind``."""
    rows = unblind(args.recording, args.robot)
    if args.json:
        print(json.dumps([asdict(r) for r in rows], indent=1))
    else:
        print(format_table(rows))
    print(f"lfh study unblind: {len(rows)} stretches, {len(rows) - 1} switches",
          file=sys.stderr)
    return 0
