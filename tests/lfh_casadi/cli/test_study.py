"""``lfh study``: ``report`` on a synthetic study folder, ``unblind`` on a scripted recording.

``report``: two participants with opposite hidden preferences for the person
group (:mod:`tests.lfh_casadi.fit.test_study`), one with a single flight, one
whose only flight has no edits, and a stray file; its held-out and in-sample
numbers are checked against ``lfh eval`` of the gains files it writes and
against an exact evaluation. ``unblind``: the stretches of a recording equal
the switches that were made.
"""

from __future__ import annotations

import contextlib
import importlib.util
import io
import json
from pathlib import Path

import numpy as np
import pytest

from lfh_casadi.cli.main import main
from lfh_casadi.cli.study import scan
from lfh_casadi.constraints.rows import ConstraintSet
from lfh_casadi.session import model as session_mod
from lfh_casadi.session.files import save_annotations
from tests.lfh_casadi.fit.test_flights import THETA0, exact_eval
from tests.lfh_casadi.fit.test_study import PREFERENCES, SEEDS, participant_flights

needs_rosbags = pytest.mark.skipif(importlib.util.find_spec("rosbags") is None,
                                   reason="needs rosbags (the bus extra)")


def bus():
    """``bridge.messages`` and ``bridge.recording`` (they need rosbags)."""
    from bridge import messages as M
    from bridge import recording as R

    return M, R


def keys():
    from bridge.keys import Keys

    return Keys("r1")


# the switches made: (first sample, source of the set, ramp samples)
SCRIPT = [(0, "nominal", 0), (40, "ab:A", 10), (130, "ab:B", 25), (200, "ab:A", 5),
          (330, "ab:B", 80)]          # the last stretch ends mid-ramp
N = 360


def source_of(j: int) -> str:
    start, src, ramp = [s for s in SCRIPT if s[0] <= j][-1]
    return f"{src} (ramping)" if j < start + ramp else src


def write_recording(path) -> None:
    M, R = bus()
    KEYS = keys()
    ROWS = M.ConstraintArray(ConstraintSet(np.array([0.5]), np.array([[-1.0, 0.0, 0.0]]),
                                           np.zeros((1, 3, 3)), np.array([0])))
    with R.RecordingWriter(path, flush_s=0.05) as w:
        for j in range(N):
            gains = M.Gains(("person",), [1.0 + j / N], [2.0], source_of(j))
            smp = M.Sample(1_000_000 + j, j * 1e-3, [0, 0, 1.0], [1.0, 0, 0], [1.5, 0, 0],
                           [1.0, 0, 0], ROWS, gains, 1.0, 0.5, [0.0, 0.0, 0.0], 0, j)
            w.write(KEYS.sample.key, M.Sample.ros_type, 10 + j, M.encode(smp))
            if j % 50 == 0:
                w.write(KEYS.force.key, M.Force.ros_type, 10 + j, M.encode(M.Force([0, 0, 0])))


@needs_rosbags
def test_unblind_reports_one_stretch_per_switch_with_its_times(tmp_path, capsys) -> None:
    write_recording(tmp_path / "bag")
    assert main(["study", "unblind", str(tmp_path / "bag"), "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert [r["label"] for r in out] == ["-", "A", "B", "A", "B"]
    ends = [s[0] for s in SCRIPT[1:]] + [N]
    for r, (start, src, ramp), end in zip(out, SCRIPT, ends, strict=True):
        assert r["first_seq"] == start and r["last_seq"] == end - 1
        assert r["samples"] == end - start
        assert r["start_s"] == pytest.approx(start * 1e-3)
        assert r["end_s"] == pytest.approx((end - 1) * 1e-3)
        if start + ramp < end:
            assert r["ramp_end_s"] == pytest.approx((start + ramp) * 1e-3)
            assert r["source"] == src
        else:
            assert r["ramp_end_s"] is None
    assert main(["study", "unblind", str(tmp_path / "bag")]) == 0
    text = capsys.readouterr()
    lines = text.out.splitlines()
    assert lines[0].split()[:2] == ["set", "start_s"] and len(lines) == 1 + len(SCRIPT)
    assert lines[2].split()[:2] == ["A", "0.040"] and "4 switches" in text.err


@needs_rosbags
def test_a_recording_without_samples_is_an_error_naming_it(tmp_path, capsys) -> None:
    M, R = bus()
    KEYS = keys()
    with R.RecordingWriter(tmp_path / "bag") as w:
        w.write(KEYS.force.key, M.Force.ros_type, 1, M.encode(M.Force([0.0, 0.0, 0.0])))
    assert main(["study", "unblind", str(tmp_path / "bag")]) == 2
    assert "no haptic-loop samples" in capsys.readouterr().err


# ---------------------------------------------------------------- lfh study report


def write_study(root: Path) -> Path:
    """Write a study folder under ``root`` and return it.

    ana (3 flights), ben (2: one .lfhs holding its own edits, one with lfh
    annotate's ``<name>.annotations.toml``), cem (1 flight), dan (1 flight,
    no edits), and stray files.
    """
    for p, seeds in [*SEEDS.items(), ("cem", (6,))]:
        fl = participant_flights(PREFERENCES["ana" if p == "cem" else p], seeds)
        for f in fl:
            d = root / p / f.name
            d.mkdir(parents=True)
            if p == "ben" and f.name == "flight1":
                session_mod.save(f.session, d / "flight.lfhs")          # edits inside
                continue
            session_mod.save(f.session.with_annotations(None), d / "flight.lfhs")
            edits = "flight.annotations.toml" if p == "ben" else "edits.toml"
            save_annotations(f.session.annotations, d / edits)
    (root / "dan" / "flight1").mkdir(parents=True)
    dan = participant_flights(PREFERENCES["ben"], (7,), n_samples=60)[0]
    session_mod.save(dan.session.with_annotations(None), root / "dan" / "flight1" / "f.lfhs")
    (root / "README.txt").write_text("consent forms are kept elsewhere\n")
    (root / "ana" / "flight1" / "notes.txt").write_text("windy\n")
    return root


def run_lfh(argv: list[str]) -> tuple[int, str, str]:
    """Run ``lfh`` in-process: exit code, stdout, stderr."""
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        code = main(argv)
    return code, out.getvalue(), err.getvalue()


@pytest.fixture(scope="module")
def report(tmp_path_factory):
    """``lfh study report DIR --out DIR/report`` (the output folder inside the study)."""
    root = write_study(tmp_path_factory.mktemp("study") / "study")
    out = root / "report"
    code, stdout, stderr = run_lfh(["study", "report", str(root), "--out", str(out)])
    assert code == 0, stderr
    return dict(root=root, out=out, stdout=stdout, stderr=stderr,
                doc=json.loads((out / "study.json").read_text()))


def test_report_writes_one_table_one_figure_and_study_json(report):
    out, doc = report["out"], report["doc"]
    assert (doc["format"], doc["version"], doc["variants"]) == ("lfh-study", 1, ["topk"])
    assert list(doc["participants"]) == ["ana", "ben", "cem", "dan"]   # not "report"
    assert [len(doc["participants"][p]["flights"]) for p in ("ana", "ben", "cem")] == [3, 2, 1]
    assert doc["participants"]["dan"] == {"note": "no annotated flight"}
    md = (out / "report.md").read_text()
    assert md.count("![study](study.png)") == 1 and (out / "study.png").stat().st_size > 10_000
    table = [line for line in report["stdout"].splitlines() if line.startswith("|")]
    assert "\n".join(table) in md
    rows = {line.split("|")[1].strip(): line for line in table[2:] if line.split("|")[1].strip()}
    assert list(rows) == ["ana", "ben", "cem", "dan"]
    assert "n/a (one flight)" in rows["cem"] and "no annotated flight" in rows["dan"]
    for p in ("ana", "ben", "cem"):
        assert (out / p / "metrics.json").exists() and (out / p / "gains-topk.toml").exists()
    ben = doc["participants"]["ben"]["flights"]
    assert ben["flight1"]["edits"] is None                     # the .lfhs's own edits
    assert ben["flight2"]["edits"].endswith("flight.annotations.toml")


def test_report_notes_name_each_left_out_path_and_the_fix(report):
    root, doc = report["root"], report["doc"]
    notes = {n["path"]: n["note"] for n in doc["notes"]}
    assert "ignored" in notes[str(root / "README.txt")]
    assert "ignored" in notes[str(root / "ana" / "flight1" / "notes.txt")]
    dan = notes[str(root / "dan" / "flight1")]
    assert "no edits" in dan and f"--out {root / 'dan' / 'flight1' / 'edits.toml'}" in dan
    assert str(root / "dan" / "flight1") in report["stderr"]
    assert str(root / "dan" / "flight1") in (report["out"] / "report.md").read_text()


def test_report_gains_follow_each_participants_hidden_preference(report):
    parts = report["doc"]["participants"]
    person = {p: np.array(parts[p]["variants"]["topk"]["gains"]["person"]) for p in ("ana", "ben")}
    assert np.all(person["ana"] < THETA0[0]) and np.all(person["ben"] > THETA0[0])


def test_report_numbers_equal_lfh_eval_of_the_gains_files_it_wrote(report, tmp_path):
    out, doc = report["out"], report["doc"]
    checked = 0
    for p in ("ana", "ben", "cem"):
        pd = doc["participants"][p]
        r = pd["variants"]["topk"]
        for n, f in r["flights"].items():
            rec, edits = pd["flights"][n]["recording"], pd["flights"][n]["edits"]
            extra = ["--annotations-for", f"{rec}={edits}"] if edits else []
            wanted = [(r["gains_file"], "in_sample_mse_reduction_pct", "in_sample_mse")]
            if f["heldout_gains_file"] is not None:
                wanted.append((f["heldout_gains_file"], "heldout_mse_reduction_pct",
                               "heldout_mse"))
            for gains, red, mse in wanted:
                ev = tmp_path / f"{p}-{n}-{red}"
                code, _, err = run_lfh(["eval", "--gains", str(out / gains), rec, *extra,
                                        "--out", str(ev)])
                assert code == 0, err
                got = next(iter(json.loads((ev / "metrics.json").read_text())["sessions"]
                                .values()))
                assert f[red] == pytest.approx(got["mse_reduction_pct"], rel=1e-9), (p, n, red)
                assert f[mse] == pytest.approx(got["mse"], rel=1e-9)
                checked += 1
    assert checked == 6 + 5      # 6 flights in-sample, 5 held out (not cem's only flight)
    # and one against the exact evaluation, past the pipeline
    fl = participant_flights(PREFERENCES["ben"], SEEDS["ben"])
    f = doc["participants"]["ben"]["variants"]["topk"]["flights"]["flight2"]
    held = np.array(list(f["heldout_gains"].values()))
    assert f["heldout_mse_reduction_pct"] == pytest.approx(
        exact_eval(fl[1].session, held)["mse_reduction_pct"], rel=1e-9)


def touch(path: Path, text: str = "") -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(text)
    return path


@pytest.mark.parametrize("case,needle", [
    ("empty", "no participant folders in it"),
    ("missing", "no such folder"),
    ("file", "not a folder"),
    ("recording-in-participant", "a recording directly in the participant folder p1; move it "
                                 "into its flight folder"),
    ("edits-in-root", "an edits file directly in the study folder"),
    ("no-recording", "no recording in this flight folder"),
    ("two-recordings", "several recordings ['a.lfhs', 'b.npz']"),
    ("two-edits", "several edits files ['a.annotations.toml', 'edits.toml']"),
    ("nothing-annotated", "no annotated flight in the study"),
    ("out-is-dir", "--out: is the study folder itself"),
])
def test_report_refuses_a_bad_folder_naming_the_path_and_the_fix(report, tmp_path, case,
                                                                 needle):
    root = tmp_path / "s"
    root.mkdir()
    where = root
    if case == "missing":
        where = root / "nope"
    elif case == "file":
        where = touch(tmp_path / "s.lfhs")
    elif case == "recording-in-participant":
        where = touch(root / "p1" / "flight.lfhs")
    elif case == "edits-in-root":
        where = touch(root / "edits.toml")
    elif case == "no-recording":
        where = root / "p1" / "f1"
        touch(where / "edits.toml")
    elif case == "two-recordings":
        where = root / "p1" / "f1"
        touch(where / "a.lfhs"), touch(where / "b.npz")
    elif case == "two-edits":
        where = root / "p1" / "f1"
        touch(where / "a.lfhs"), touch(where / "edits.toml"), touch(where / "a.annotations.toml")
    elif case == "nothing-annotated":
        src = report["root"] / "dan" / "flight1" / "f.lfhs"
        touch(root / "dan" / "flight1" / "f.lfhs")
        (root / "dan" / "flight1" / "f.lfhs").write_bytes(src.read_bytes())
    out = root if case == "out-is-dir" else tmp_path / "o"
    code, _, err = run_lfh(["study", "report", str(where if case in ("missing", "file")
                                                   else root), "--out", str(out)])
    assert code == 2
    assert needle in err and str(where) in err, err
    assert "Traceback" not in err
    if case in ("empty", "no-recording", "recording-in-participant"):
        assert "DIR/<participant>/<flight>/" in err or "lfh record" in err


def test_scan_finds_rosbag2_recordings_in_or_as_the_flight_folder(tmp_path):
    root = tmp_path / "s"
    touch(root / "p1" / "f1" / "bag" / "metadata.yaml")                 # a rosbag2 folder in it
    touch(root / "p1" / "f1" / "bag" / "bag_0.mcap")
    touch(root / "p1" / "f1" / "edits.toml")
    touch(root / "p1" / "f2" / "metadata.yaml")                         # the flight is the bag
    touch(root / "p1" / "f2" / "f2_0.mcap")
    touch(root / "p1" / "f2" / "edits.toml")
    touch(root / "p1" / "f3" / "cut_0.mcap")                            # cut: no metadata
    touch(root / "p1" / "f3" / "cut_1.mcap")
    touch(root / "p2" / "f1" / "flight.mcap")                          # one .mcap file
    touch(root / "p2" / "f1" / ".flight.lfhs.tmp")                      # hidden: skipped
    touch(root / "p2" / "f1" / "gains-topk.toml")                      # noted, not used
    touch(root / "out" / "report.md")                                   # the output folder
    layout = scan(root, skip=(root / "out",))
    got = {(f.participant, f.name): (f.recording, f.edits)
           for fl in layout.participants.values() for f in fl}
    assert got == {("p1", "f1"): (root / "p1" / "f1" / "bag", root / "p1" / "f1" / "edits.toml"),
                   ("p1", "f2"): (root / "p1" / "f2", root / "p1" / "f2" / "edits.toml"),
                   ("p1", "f3"): (root / "p1" / "f3", None),
                   ("p2", "f1"): (root / "p2" / "f1", None)}   # its .mcap, read as a folder
    assert layout.notes == [(str(root / "p2" / "f1" / "gains-topk.toml"),
                             "not used (a gains file; the recording holds the gains the flight "
                             "was flown with)")]


def write_bag(session, path: Path) -> Path:
    """Write ``session`` as the recorder would: one haptic-loop sample per sample."""
    M, R = bus()
    k = keys()
    gains = M.Gains(tuple(session.group_names), session.theta0[:, 0], session.theta0[:, 1],
                    "nominal")
    with R.RecordingWriter(path, flush_s=0.05) as w:
        for j in range(session.n):
            used = session.group[j] >= 0
            rows = M.ConstraintArray(ConstraintSet(session.h[j, used], session.grad_h[j, used],
                                                   session.hess_h[j, used],
                                                   session.group[j, used]))
            ns = 10**9 + j * 10**7
            smp = M.Sample(ns, float(session.t[j]), session.x_p[j], session.x_v[j],
                           session.x_vd[j], session.u_ref[j], rows, gains, session.k_f,
                           session.dt_ref, np.zeros(session.d), 0, j)
            w.write(k.sample.key, M.Sample.ros_type, ns, M.encode(smp))
    return path


@needs_rosbags
def test_report_reads_rosbag2_recordings_in_and_as_the_flight_folder(tmp_path):
    fl = participant_flights(PREFERENCES["ben"], (4, 5), n_samples=150)
    root = tmp_path / "s"
    write_bag(fl[0].session, root / "eve" / "flight1" / "rec")   # a rosbag2 folder in it
    write_bag(fl[1].session, root / "eve" / "flight2")           # the flight folder is the bag
    for f in fl:
        save_annotations(f.session.annotations, root / "eve" / f.name / "edits.toml")
    out = tmp_path / "o"
    code, stdout, err = run_lfh(["study", "report", str(root), "--out", str(out), "--quiet",
                                 "--variant", "topk", "--variant", "global"])
    assert code == 0, err
    doc = json.loads((out / "study.json").read_text())
    assert doc["variants"] == ["global", "topk"] == list(doc["participants"]["eve"]["variants"])
    rows = [line for line in stdout.splitlines() if line.startswith("| eve |")]
    assert [line.split("|")[3].strip() for line in rows] == ["global", "topk"]
    pd = doc["participants"]["eve"]
    assert pd["flights"]["flight1"]["recording"] == str(root / "eve" / "flight1" / "rec")
    assert pd["flights"]["flight2"]["recording"] == str(root / "eve" / "flight2")
    r = pd["variants"]["topk"]
    for f in fl:
        got = r["flights"][f.name]
        assert pd["flights"][f.name]["n_samples"] == f.session.n
        held = np.array(list(got["heldout_gains"].values()))
        assert got["heldout_mse_reduction_pct"] == pytest.approx(
            exact_eval(f.session, held)["mse_reduction_pct"], rel=1e-6)
