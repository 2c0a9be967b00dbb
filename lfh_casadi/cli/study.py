"""``lfh study``: tools for studies across flights and participants.

``lfh study report DIR`` fits every participant of a study folder (layout
below) jointly on all their annotated flights and leave-one-flight-out, and
writes one table (``report.md``), ``study.json`` and one figure
(``study.png``); the numbers are defined in :mod:`lfh_casadi.fit.study`.
The layout (``docs/study.md``)::

    DIR/<participant>/<flight>/   one recording and its edits
        a rosbag2 folder (lfh record), a .mcap, .lfhs or .npz file --
          or the flight folder is itself the rosbag2 folder
        edits.toml (or <name>.annotations.toml, as lfh annotate writes it);
          without one, the recording's own edits (a .lfhs may hold them)

Names are the folder names; entries starting with ``.`` are skipped. A file
that belongs in a flight folder (a recording or edits) anywhere else, a
flight folder without a recording or with several, or several edits files,
is an error naming the path and the fix; a flight without edits, a
participant without annotated flights and any other file are left out with
a note (in ``report.md``, ``study.json`` and on stderr).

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


#: suffixes of a recording or session file in a flight folder
SESSION_SUFFIXES = (".lfhs", ".npz", ".mcap")
#: the edits file of a flight: ``edits.toml`` or ``<name>.annotations.toml`` (lfh annotate's)
EDITS_NAME, EDITS_SUFFIX = "edits.toml", ".annotations.toml"
LAYOUT = ("the layout is DIR/<participant>/<flight>/ holding one recording and its edits.toml "
          "(see docs/study.md)")


@dataclass(frozen=True)
class FlightFolder:
    """One flight folder of a study: its recording and its edits file (None: the recording's)."""

    participant: str
    name: str
    path: Path
    recording: Path
    edits: Path | None


@dataclass
class Layout:
    """A scanned study folder: participant -> flight folders (in name order), and notes."""

    root: Path
    participants: dict[str, list[FlightFolder]]
    #: (path, what was left out and why)
    notes: list[tuple[str, str]]


def is_rosbag(path: Path) -> bool:
    """Say if ``path`` is a rosbag2 folder: ``metadata.yaml`` or ``.mcap`` files (cut: no yaml)."""
    return path.is_dir() and ((path / "metadata.yaml").exists() or any(path.glob("*.mcap")))


def is_edits(path: Path) -> bool:
    """Say if ``path`` is an edits file by its name (``edits.toml``, ``*.annotations.toml``)."""
    return path.is_file() and (path.name == EDITS_NAME or path.name.endswith(EDITS_SUFFIX))


def is_session_file(path: Path) -> bool:
    """Say if ``path`` is a recording or session file (``.lfhs``, ``.npz``, ``.mcap``)."""
    return path.is_file() and path.suffix.lower() in SESSION_SUFFIXES


def _entries(folder: Path, skip: set[Path]) -> list[Path]:
    return sorted(e for e in folder.iterdir()
                  if not e.name.startswith(".") and e.resolve() not in skip)


def _misplaced(path: Path, where: str) -> None:
    from lfh_casadi.errors import ValidationError

    kind = "an edits file" if is_edits(path) else "a recording"
    raise ValidationError("layout", f"{kind} directly in {where}; move it into its flight "
                          f"folder: {LAYOUT}", str(path))


def _flight(participant: str, folder: Path, skip: set[Path],
            notes: list[tuple[str, str]]) -> FlightFolder:
    from lfh_casadi.errors import ValidationError

    own = is_rosbag(folder)   # the flight folder is the rosbag2 folder itself
    recordings = [folder] if own else []
    edits: list[Path] = []
    for e in _entries(folder, skip):
        if own and (e.name == "metadata.yaml" or e.suffix.lower() == ".mcap"):
            continue          # the folder's own recording
        if is_edits(e):
            edits.append(e)
        elif is_rosbag(e) or is_session_file(e):
            recordings.append(e)
        elif e.suffix == ".toml" and e.name.startswith("gains"):
            notes.append((str(e), "not used (a gains file; the recording holds the gains "
                          "the flight was flown with)"))
        else:
            notes.append((str(e), "ignored (not a recording or an edits file)"))
    if not recordings:
        raise ValidationError("layout", "no recording in this flight folder; put the rosbag2 "
                              "folder of lfh record, or a .mcap, .lfhs or .npz file, in it "
                              "(or remove the folder)", str(folder))
    if len(recordings) > 1:
        names = [e.name if e != folder else "its own .mcap files" for e in recordings]
        raise ValidationError("layout", f"several recordings {names}; "
                              "keep one per flight folder (one folder per flight)", str(folder))
    if len(edits) > 1:
        raise ValidationError("layout", f"several edits files {[e.name for e in edits]}; "
                              "keep one per flight folder", str(folder))
    return FlightFolder(participant, folder.name, folder, recordings[0],
                        edits[0] if edits else None)


def scan(root: str | Path, skip: tuple[Path, ...] = ()) -> Layout:
    """Scan a study folder (layout in the module docstring); nothing is loaded.

    ``skip``: folders to leave out (the output folder, if it is inside ``root``).

    Raises
    ------
    ValidationError
        ``root`` is not a folder or holds no participant folder, a recording
        or edits file is outside a flight folder, a flight folder holds no
        recording or several, or several edits files.
    """
    from lfh_casadi.errors import ValidationError

    root = Path(root)
    if not root.is_dir():
        raise ValidationError("DIR", "no such folder" if not root.exists() else
                              f"not a folder; {LAYOUT}", str(root))
    skipped = {Path(p).resolve() for p in skip}
    notes: list[tuple[str, str]] = []
    participants: dict[str, list[FlightFolder]] = {}
    for p in _entries(root, skipped):
        if is_session_file(p) or is_edits(p) or is_rosbag(p):
            _misplaced(p, "the study folder")
        if not p.is_dir():
            notes.append((str(p), "ignored (not a participant folder)"))
            continue
        flights = []
        for f in _entries(p, skipped):
            if is_session_file(f) or is_edits(f):
                _misplaced(f, f"the participant folder {p.name}")
            if not f.is_dir():
                notes.append((str(f), "ignored (not a flight folder)"))
                continue
            flights.append(_flight(p.name, f, skipped, notes))
        if not flights:
            notes.append((str(p), "no flight folders; participant left out"))
        participants[p.name] = flights
    if not participants:
        raise ValidationError("DIR", f"no participant folders in it; {LAYOUT}", str(root))
    return Layout(root, participants, notes)


def load_layout(layout: Layout, progress=None) -> dict[str, list]:
    """Load every flight folder's session with its edits: participant -> annotated flights.

    A flight without edits (no edits file, and none in its recording) is left
    out with a note in ``layout.notes``; so is a participant without any.
    """
    from lfh_casadi.cli.inputs import load_any
    from lfh_casadi.fit.flights import Flight
    from lfh_casadi.session.files import load_annotations

    out: dict[str, list] = {}
    for p, folders in layout.participants.items():
        out[p] = []
        for ff in folders:
            session = load_any(ff.recording)
            if ff.edits is not None:
                session = session.with_annotations(load_annotations(ff.edits))
            if session.annotations is None or session.annotations.m == 0:
                layout.notes.append((str(ff.path), "no edits: flight left out; annotate it with "
                                     f"lfh annotate {ff.recording} --out "
                                     f"{ff.path / EDITS_NAME}"))
                continue
            if progress:
                progress(f"{p}/{ff.name}: {session.n} samples, {session.annotations.m} edits")
            out[p].append(Flight(ff.name, session))
        if folders and not out[p]:
            layout.notes.append((str(layout.root / p), "no annotated flight; participant "
                                 "left out"))
    return out


def register(sub) -> None:
    """Add the ``study`` parser and its ``report`` and ``unblind`` sub-commands."""
    from lfh_casadi.fit.flights import FLIGHT_WEIGHTS
    from lfh_casadi.fit.pipeline import METHODS
    from lfh_casadi.fit.problem import VARIANTS, FitSettings

    p = sub.add_parser("study", help="study tools (report: gains and held-out reductions per "
                       "participant; unblind: which A/B gain set flew when)",
                       description=__doc__.splitlines()[0])
    tools = p.add_subparsers(dest="study_command", metavar="TOOL")
    r = tools.add_parser("report", help="fit every participant of a study folder jointly and "
                         "leave-one-flight-out; one table and one figure",
                         description="Fit each participant of DIR on all their annotated "
                         "flights (in-sample) and leave-one-flight-out (held-out); write "
                         "report.md, study.json, study.png and per participant lfh fit's "
                         "outputs. Layout: DIR/<participant>/<flight>/ holding one recording "
                         "(rosbag2 folder, .mcap, .lfhs or .npz) and its edits.toml.")
    r.add_argument("dir", type=Path, metavar="DIR", help="the study folder")
    r.add_argument("--variant", action="append",
                   choices=[*(v for v in VARIANTS if v != "nominal"), "all"],
                   help="variant to fit; repeat, or 'all' (default: topk)")
    r.add_argument("--k", type=int, default=2, help="K of the top-K variants (default 2)")
    r.add_argument("--lam", type=float, default=FitSettings.lam, help="regularization λ")
    r.add_argument("--method", choices=METHODS, default="bilevel")
    r.add_argument("--flight-weight", choices=FLIGHT_WEIGHTS, default="equal",
                   help="as lfh fit: 'equal' (default) gives each flight the same weight")
    r.add_argument("--out", type=Path, default=Path("lfh-study"),
                   help="output folder (default lfh-study; skipped if inside DIR)")
    r.add_argument("--quiet", action="store_true", help="no progress on stderr")
    r.set_defaults(func=run_report)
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


def _rel(path: Path, out: Path) -> str:
    return path.relative_to(out).as_posix()


def write_participant(result, out: Path) -> dict:
    """Write a participant's files into ``out/<participant>/``; return their paths by variant.

    ``lfh fit``'s outputs of the joint fit (``metrics.json`` with its
    ``cross_validation``, ``gains-VARIANT.toml``, ``report.md``, figures) and,
    per held-out flight, ``without-<flight>/gains-VARIANT.toml``: the gains
    fitted on the other flights (what ``lfh eval`` can score on it).
    """
    from lfh_casadi.fit.report import write_outputs
    from lfh_casadi.session.files import save_gains

    folder = out / result.name
    files = write_outputs(result.report, folder)
    rep = result.report
    paths: dict[str, dict] = {}
    for v in rep.variants:
        if v == "nominal":
            continue
        paths[v] = {"gains_file": _rel(files[f"gains-{v}"], out), "flights": {}}
        for flight, per in (rep.cross_validation or {"flights": {}})["flights"].items():
            gains = per[v]["gains"]
            held = folder / f"without-{flight}"
            held.mkdir(exist_ok=True)
            f = save_gains(held / f"gains-{v}.toml", list(gains), list(gains.values()),
                           variant=v, method=rep.variants[v].method,
                           source=f"{result.name} without {flight}")
            paths[v]["flights"][flight] = _rel(f, out)
    return paths


def plot_study(doc: dict, path: Path) -> Path:
    """Draw the study figure: per variant, learned gains and each participant's reductions.

    Per variant a row: k1 and k2 per group, a bar per participant (log
    scale; hatched: the group keeps θ0; black tick: θ0), and each
    participant's in-sample and held-out MSE reduction.
    """
    import matplotlib
    import numpy as np

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.ticker import ScalarFormatter

    from lfh_casadi.fit.report import LABELS

    parts = [p for p, d in doc["participants"].items() if "variants" in d]
    groups: list[str] = []
    for p in parts:
        groups += [g for g in doc["participants"][p]["group_names"] if g not in groups]
    variants = doc["variants"]
    fig, axes = plt.subplots(len(variants), 3, figsize=(13, 3.8 * len(variants)),
                             squeeze=False, gridspec_kw={"width_ratios": [1, 1, 1.1]})
    width = 0.8 / max(len(parts), 1)
    colors = plt.get_cmap("tab10")
    x = np.arange(len(groups))
    for row, v in enumerate(variants):
        for col, name in enumerate(("k1 [1/s²]", "k2 [1/s]")):
            ax = axes[row][col]
            labelled = [False] * len(parts)
            for i, p in enumerate(parts):
                pd = doc["participants"][p]
                r = pd["variants"][v]
                off = (i - (len(parts) - 1) / 2) * width
                for gi, g in enumerate(groups):
                    if g not in r["gains"]:
                        continue
                    k, k0, xg = r["gains"][g][col], pd["theta0"][g][col], x[gi] + off
                    if g in r["learned_groups"]:   # a bar from θ0 to the learned gain
                        ax.bar(xg, k - k0, width * 0.9, bottom=k0, color=colors(i % 10),
                               label=p if not labelled[i] else None)
                        ax.plot(xg, k, "o", color=colors(i % 10), ms=4)
                        labelled[i] = True
                    else:
                        ax.plot(xg, k, "o", mfc="none", color=colors(i % 10), ms=5)
            for gi, g in enumerate(groups):
                k0 = next(doc["participants"][p]["theta0"][g][col] for p in parts
                          if g in doc["participants"][p]["theta0"])
                ax.hlines(k0, x[gi] - 0.45, x[gi] + 0.45, color="k", lw=1.0)
            ax.set_yscale("log")
            ax.yaxis.set_major_formatter(ScalarFormatter())
            ax.yaxis.set_minor_formatter(ScalarFormatter())
            ax.tick_params(axis="y", which="minor", labelsize=7)
            ax.set_xticks(x, groups)
            ax.set_title(f"{LABELS.get(v, v)}: {name.split()[0]} (bar from θ0, black; "
                         "o: kept θ0)", fontsize=9)
            ax.set_ylabel(name)
        axes[row][0].legend(fontsize=8, loc="best", framealpha=0.8)
        ax = axes[row][2]
        xp = np.arange(len(parts))
        ins = [doc["participants"][p]["variants"][v]["in_sample_mse_reduction_pct"] or 0.0
               for p in parts]
        held = [doc["participants"][p]["variants"][v]["heldout_mse_reduction_pct"]
                for p in parts]
        ax.bar(xp - 0.2, ins, 0.4, color="0.6", label="in-sample (all flights)")
        ax.bar(xp + 0.2, [h or 0.0 for h in held], 0.4, color="tab:blue",
               label="held-out (other flights)")
        top = max([100.0, *ins, *(h or 0.0 for h in held)])
        for k, h in enumerate(held):
            if h is None:
                ax.text(xp[k] + 0.2, 0.02 * top, "n/a\n(one\nflight)", ha="center",
                        va="bottom", fontsize=7)
        ax.set_ylim(min([0.0, *ins, *(h or 0.0 for h in held)]) * 1.1, top * 1.25)
        ax.axhline(0, color="k", lw=0.6)
        ax.set_xticks(xp, parts, rotation=30, ha="right", fontsize=8)
        ax.set_ylabel("MSE reduction vs nominal [%]")
        ax.set_title("mean over each participant's flights", fontsize=9)
        ax.legend(fontsize=8, loc="upper center", ncol=2, framealpha=0.8)
    fig.suptitle("Learned gains per participant and group; in-sample and held-out reductions")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return Path(path)


def report_md(doc: dict) -> str:
    """Return ``report.md``: the study table, the figure, per-flight numbers and the notes."""
    from lfh_casadi.fit.study import flights_table, table

    n_flights = sum(len(d.get("flights", {})) for d in doc["participants"].values())
    md = ["# lfh study report", "",
          f"Study `{doc['dir']}`: {len(doc['participants'])} participants, {n_flights} annotated "
          f"flights; variants {', '.join(doc['variants'])} ({doc['method']}, K={doc['k']}, "
          f"λ={doc['lam']:g}, --flight-weight {doc['flight_weight']}).", "",
          table(doc), "",
          "MSE reductions vs the nominal gains, each flight on its own edits (exact QPs), mean "
          "over the participant's flights: **in-sample** with the gains fitted on all their "
          "flights (the learned k1, k2 above), **held-out** with the gains fitted on their "
          "other flights, **kept** = held-out / own-fit reduction. (θ0): a group the variant "
          "does not learn keeps the nominal gains.", "",
          "![study](study.png)", "", "## Per flight", "", flights_table(doc), ""]
    if doc["notes"]:
        md += ["## Notes", ""] + [f"- `{n['path']}`: {n['note']}" for n in doc["notes"]] + [""]
    return "\n".join(md)


def run_report(args: argparse.Namespace) -> int:
    """Run ``lfh study report``."""
    from lfh_casadi.cli.fit import progress_printer
    from lfh_casadi.errors import ValidationError
    from lfh_casadi.fit.pipeline import expand_variants
    from lfh_casadi.fit.problem import FitSettings
    from lfh_casadi.fit.study import fit_participant, participant_doc, study_doc, table

    progress = progress_printer(args.quiet)
    variants = [v for v in expand_variants(args.variant or ["topk"]) if v != "nominal"]
    settings = FitSettings(k=args.k, lam=args.lam)
    if args.out.resolve() == args.dir.resolve():
        raise ValidationError("--out", "is the study folder itself; give another folder "
                              f"(e.g. {args.dir / 'report'}, which the scan skips)",
                              str(args.out))
    layout = scan(args.dir, skip=(args.out,))
    flights = load_layout(layout, progress)
    if not any(flights.values()):
        raise ValidationError("DIR", "no annotated flight in the study; "
                              + "; ".join(f"{p}: {n}" for p, n in layout.notes[-5:]),
                              str(args.dir))
    try:
        args.out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ValidationError("--out", f"cannot create the output folder ({exc.strerror})",
                              str(args.out)) from None
    docs: dict[str, dict] = {}
    for p, fl in flights.items():
        if not fl:
            docs[p] = {"note": "no annotated flight"}
            continue
        if progress:
            progress(f"participant {p}: {len(fl)} flight{'' if len(fl) == 1 else 's'}")
        res = fit_participant(p, fl, variants, args.method, settings, args.flight_weight,
                              progress)
        files = write_participant(res, args.out)
        folders = {ff.name: ff for ff in layout.participants[p]}
        info = {f.name: {"recording": str(folders[f.name].recording),
                         "edits": None if folders[f.name].edits is None
                         else str(folders[f.name].edits)} for f in fl}
        pd = participant_doc(res, info)
        pd["metrics_file"] = f"{p}/metrics.json"
        layout.notes += [(str(folders[n].path), "no informative samples (no nominal force to "
                          "match): it adds nothing to the fit and is left out of the "
                          "participant's means") for n, f in pd["flights"].items()
                         if f["n_informative"] == 0]
        for v, r in pd["variants"].items():
            r["gains_file"] = files[v]["gains_file"]
            for n, f in r["flights"].items():
                f["heldout_gains_file"] = files[v]["flights"].get(n)
        docs[p] = pd
    doc = study_doc(docs, variants, args.method, settings, args.flight_weight,
                    dir=str(args.dir),
                    notes=[{"path": path, "note": note} for path, note in layout.notes])
    (args.out / "study.json").write_text(json.dumps(doc, indent=2))
    plot_study(doc, args.out / "study.png")
    (args.out / "report.md").write_text(report_md(doc))
    print(table(doc))
    for n in doc["notes"]:
        print(f"lfh study report: note: {n['path']}: {n['note']}", file=sys.stderr)
    if progress:
        progress(f"wrote {args.out / 'report.md'}, study.json, study.png")
    return 0
