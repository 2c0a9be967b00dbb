"""``lfh fit`` end to end: outputs, their consistency with the library, and clean errors."""

from __future__ import annotations

import json
import shutil
import struct
import subprocess
import sys
import zlib
from pathlib import Path

import numpy as np
import pytest

from lfh_casadi.cli import main as cli
from lfh_casadi.cli.inputs import EXAMPLE
from lfh_casadi.fit import problem as objective
from lfh_casadi.qp import forces
from lfh_casadi.session import files
from lfh_casadi.session import model as S

VARIANT_KEYS = {"mean_error", "mse", "mse_reduction_pct", "fit_seconds", "method", "gains"}
FAST = ["--variant", "nominal", "--variant", "global", "--quiet"]


def check_png(path: Path) -> tuple[int, int]:
    """Width and height of a PNG after checking its signature and every chunk's CRC."""
    data = path.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n"
    pos, kinds = 8, []
    while pos < len(data):
        (length,) = struct.unpack(">I", data[pos:pos + 4])
        kind, body = data[pos + 4:pos + 8], data[pos + 8:pos + 8 + length]
        (crc,) = struct.unpack(">I", data[pos + 8 + length:pos + 12 + length])
        assert zlib.crc32(kind + body) == crc, kind
        kinds.append(kind)
        pos += 12 + length
    assert kinds[0] == b"IHDR" and kinds[-1] == b"IEND" and b"IDAT" in kinds
    w, h = struct.unpack(">II", data[16:24])
    return w, h


@pytest.fixture(scope="module")
def example(tmp_path_factory) -> Path:
    dst = tmp_path_factory.mktemp("session") / "flight.lfhs"
    shutil.copy(EXAMPLE, dst)
    return dst


@pytest.fixture(scope="module")
def fit_out(example, tmp_path_factory):
    out = tmp_path_factory.mktemp("fit") / "out"
    code = cli.main(["fit", str(example), "--out", str(out), *FAST])
    return code, out


def test_fit_exits_zero_and_writes_every_output(fit_out):
    code, out = fit_out
    assert code == 0
    names = sorted(p.name for p in out.iterdir())
    assert names == ["forces.png", "gains-global.toml", "gains-nominal.toml", "metrics.json",
                     "report.md"]


def test_metrics_json_has_the_documented_keys_and_exact_values(fit_out, example):
    _, out = fit_out
    doc = json.loads((out / "metrics.json").read_text())
    assert {"n_samples", "n_informative", "variants"} <= set(doc)
    assert set(doc["variants"]) == {"nominal", "global"}
    for v in doc["variants"].values():
        assert VARIANT_KEYS <= set(v)
    s = S.load(example)
    assert doc["n_samples"] == s.n == 600
    base = objective.build_problem(s, "nominal")
    assert doc["n_informative"] == base.idx.size > 0
    nom, glob = doc["variants"]["nominal"], doc["variants"]["global"]
    assert nom["method"] == "nominal" and glob["method"] == "bilevel"
    assert nom["mse_reduction_pct"] == 0.0 and nom["fit_seconds"] == 0.0
    assert nom["gains"] == {g: list(map(float, k))
                            for g, k in zip(s.group_names, s.theta0, strict=True)}
    # the reported numbers are the exact ones at the reported gains
    theta = np.array([glob["gains"][g] for g in s.group_names])
    assert np.all(theta == theta[0])
    f = forces.solve(s, theta, idx=base.idx).force
    err = np.linalg.norm(f - base.f_wish[base.idx], axis=1)
    assert glob["mean_error"] == pytest.approx(err.mean(), rel=1e-9)
    assert glob["mse"] == pytest.approx(np.mean(err**2), rel=1e-9)
    assert glob["mse_reduction_pct"] == pytest.approx(100 * (1 - glob["mse"] / nom["mse"]),
                                                      rel=1e-9)
    assert glob["mse"] < nom["mse"]


def test_gains_files_load_and_match_metrics(fit_out):
    _, out = fit_out
    doc = json.loads((out / "metrics.json").read_text())
    for name in ("nominal", "global"):
        gains = files.load_gains(out / f"gains-{name}.toml")
        assert gains == {g: tuple(k) for g, k in doc["variants"][name]["gains"].items()}


def test_report_contains_the_table(fit_out):
    _, out = fit_out
    text = (out / "report.md").read_text()
    doc = json.loads((out / "metrics.json").read_text())
    assert "| Method | Mean Error | MSE | MSE reduction vs nominal | fit [s] |" in text
    rows = [ln for ln in text.splitlines()
            if ln.startswith("| Nominal CBF") or ln.startswith("| Global")]
    assert len(rows) == 2
    glob = next(r for r in rows if r.startswith("| Global"))
    assert f"{doc['variants']['global']['mse']:.4f}" in glob
    assert f"{doc['n_informative']} informative" in text
    assert "forces.png" in text


def test_forces_png_is_a_valid_image(fit_out):
    _, out = fit_out
    w, h = check_png(out / "forces.png")
    assert w > 200 and h > 200


def test_fit_prints_the_table_on_stdout(example, tmp_path, capsys):
    code = cli.main(["fit", str(example), "--variant", "nominal", "--out", str(tmp_path / "o"),
                     "--quiet"])
    captured = capsys.readouterr()
    assert code == 0
    assert "| Nominal CBF |" in captured.out
    assert captured.err == ""


def test_annotations_file_overrides_the_sessions_edits(example, tmp_path):
    ann = S.Annotations(np.array([1.0, 2.0]), np.array([2.0, 0.5]), 0.2)
    path = files.save_annotations(ann, tmp_path / "edits.toml")
    out = tmp_path / "o"
    assert cli.main(["fit", str(example), "--annotations", str(path), "--variant", "nominal",
                     "--out", str(out), "--quiet"]) == 0
    doc = json.loads((out / "metrics.json").read_text())
    s = S.load(example).with_annotations(ann)
    base = objective.build_problem(s, "nominal")
    assert doc["variants"]["nominal"]["mse"] == pytest.approx(
        objective.metrics(base, s.theta0)["mse"], rel=1e-12)


def make_bad_npz(path: Path) -> Path:
    s = S.load(EXAMPLE)
    arrays = S.to_arrays(s)
    arrays["x_v"] = arrays["x_v"].copy()
    arrays["x_v"][7, 1] = np.nan
    np.savez(path, **arrays)
    return path


@pytest.mark.parametrize("case", ["missing", "garbage", "truncated", "bad field", "suffix",
                                  "bad annotations"])
def test_bad_inputs_exit_2_with_a_message_naming_the_problem(case, tmp_path, capsys):
    args = []
    if case == "missing":
        path, expect = tmp_path / "nope.lfhs", ["nope.lfhs", "not found"]
    elif case == "garbage":
        path = tmp_path / "junk.lfhs"
        path.write_bytes(b"definitely not a zip file" * 40)
        expect = ["junk.lfhs", "not a session file"]
    elif case == "truncated":
        path = tmp_path / "cut.lfhs"
        path.write_bytes(EXAMPLE.read_bytes()[:5000])
        expect = ["cut.lfhs"]
    elif case == "bad field":
        path, expect = make_bad_npz(tmp_path / "nan.npz"), ["nan.npz", "x_v", "sample 7"]
    elif case == "suffix":
        path = tmp_path / "flight.csv"
        path.write_text("t,x\n")
        expect = ["flight.csv", ".csv"]
    else:
        path = EXAMPLE
        toml = tmp_path / "edits.toml"
        toml.write_text("[[edit]]\nt = 1.0\nrho = -3.0\n")
        args = ["--annotations", str(toml)]
        expect = ["edits.toml", "annot_rho"]
    code = cli.main(["fit", str(path), *args, "--out", str(tmp_path / "o"), *FAST])
    err = capsys.readouterr().err
    assert code == 2
    assert err.startswith("lfh fit: error:")
    for word in expect:
        assert word in err
    assert "Traceback" not in err
    assert not (tmp_path / "o").exists()


def test_no_command_prints_help_and_exits_2(capsys):
    assert cli.main([]) == 2
    assert "fit" in capsys.readouterr().out


def test_console_script_fits_and_reports_errors_without_traceback(example, tmp_path):
    lfh = Path(sys.executable).with_name("lfh")
    cmd = [str(lfh)] if lfh.exists() else [sys.executable, "-m", "lfh_casadi.cli.main"]
    out = tmp_path / "o"
    ok = subprocess.run([*cmd, "fit", str(example), "--out", str(out), *FAST],
                        capture_output=True, text=True, timeout=300)
    assert ok.returncode == 0, ok.stderr
    assert "| Global (bilevel) |" in ok.stdout
    doc = json.loads((out / "metrics.json").read_text())
    assert set(doc["variants"]) == {"nominal", "global"}
    check_png(out / "forces.png")
    bad = subprocess.run([*cmd, "fit", str(tmp_path / "missing.npz"), "--quiet"],
                         capture_output=True, text=True, timeout=120)
    assert bad.returncode == 2
    assert "missing.npz" in bad.stderr and "Traceback" not in bad.stderr


def test_unwritable_output_folder_exits_2_before_fitting(example, tmp_path, capsys):
    blocker = tmp_path / "file"
    blocker.write_text("")
    code = cli.main(["fit", str(example), "--out", str(blocker / "sub"), *FAST])
    err = capsys.readouterr().err
    assert code == 2
    assert "--out" in err and str(blocker / "sub") in err and "Traceback" not in err


@pytest.mark.parametrize("flag,value,key", [("--k", "0", "k"), ("--lam", "-1", "lam")])
def test_invalid_settings_exit_2_naming_the_setting(example, tmp_path, capsys, flag, value, key):
    code = cli.main(["fit", str(example), flag, value, "--out", str(tmp_path / "o"), *FAST])
    err = capsys.readouterr().err
    assert code == 2
    assert f"error: {key}:" in err
