"""``lfh study unblind``: the stretches of a recording equal the switches that were made."""

from __future__ import annotations

import json

import numpy as np
import pytest

pytest.importorskip("rosbags")

from bridge import messages as M  # noqa: E402
from bridge import recording as R  # noqa: E402
from bridge.keys import Keys  # noqa: E402
from lfh_casadi.cli.main import main  # noqa: E402
from lfh_casadi.constraints.rows import ConstraintSet  # noqa: E402

KEYS = Keys("r1")
ROWS = M.ConstraintArray(ConstraintSet(np.array([0.5]), np.array([[-1.0, 0.0, 0.0]]),
                                       np.zeros((1, 3, 3)), np.array([0])))
# the switches made: (first sample, source of the set, ramp samples)
SCRIPT = [(0, "nominal", 0), (40, "ab:A", 10), (130, "ab:B", 25), (200, "ab:A", 5),
          (330, "ab:B", 80)]          # the last stretch ends mid-ramp
N = 360


def source_of(j: int) -> str:
    start, src, ramp = [s for s in SCRIPT if s[0] <= j][-1]
    return f"{src} (ramping)" if j < start + ramp else src


def write_recording(path) -> None:
    with R.RecordingWriter(path, flush_s=0.05) as w:
        for j in range(N):
            gains = M.Gains(("person",), [1.0 + j / N], [2.0], source_of(j))
            smp = M.Sample(1_000_000 + j, j * 1e-3, [0, 0, 1.0], [1.0, 0, 0], [1.5, 0, 0],
                           [1.0, 0, 0], ROWS, gains, 1.0, 0.5, [0.0, 0.0, 0.0], 0, j)
            w.write(KEYS.sample.key, M.Sample.ros_type, 10 + j, M.encode(smp))
            if j % 50 == 0:
                w.write(KEYS.force.key, M.Force.ros_type, 10 + j, M.encode(M.Force([0, 0, 0])))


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


def test_a_recording_without_samples_is_an_error_naming_it(tmp_path, capsys) -> None:
    with R.RecordingWriter(tmp_path / "bag") as w:
        w.write(KEYS.force.key, M.Force.ros_type, 1, M.encode(M.Force([0.0, 0.0, 0.0])))
    assert main(["study", "unblind", str(tmp_path / "bag")]) == 2
    assert "no haptic-loop samples" in capsys.readouterr().err
