"""``lfh demo`` end to end on very short flights (the fast path)."""

from __future__ import annotations

import json

import pytest

pytest.importorskip("mujoco")

from lfh_casadi.cli.main import main  # noqa: E402

VARIANT_KEYS = {"mean_error", "mse", "mse_reduction_pct", "fit_seconds", "method",
                "learned_groups", "gains"}


@pytest.fixture(scope="module")
def demo_out(tmp_path_factory):
    out = tmp_path_factory.mktemp("demo")
    assert main(["demo", "--seconds", "2", "--out", str(out), "--quiet"]) == 0
    return out


def test_the_demo_writes_the_documented_files(demo_out):
    for name in ("report.md", "metrics.json", "before-after-fpv.png", "before-after-sdf.png"):
        assert (demo_out / name).stat().st_size > 0, name
    for sc in ("fpv", "sdf"):
        for name in ("forces.png", "metrics.json", "report.md", "gains-grouped.toml",
                     "nominal.lfhs", "learned.lfhs"):
            assert (demo_out / sc / name).stat().st_size > 0, f"{sc}/{name}"
    report = (demo_out / "report.md").read_text()
    assert "| Method | Mean Error | MSE |" in report
    assert "before-after-fpv.png" in report and "sdf/forces.png" in report


def test_the_demo_metrics_hold_one_fit_document_per_scenario(demo_out):
    doc = json.loads((demo_out / "metrics.json").read_text())
    assert set(doc) == {"scenarios"} and set(doc["scenarios"]) == {"fpv", "sdf"}
    for sc, m in doc["scenarios"].items():
        # shaped like `lfh fit`'s metrics.json (the scenario folder holds that very file) ...
        fit_doc = json.loads((demo_out / sc / "metrics.json").read_text())
        assert {k: v for k, v in m.items() if k != "flights"} == fit_doc
        assert {"n_samples", "n_informative", "n_excluded_infeasible", "variants"} <= set(m)
        assert list(m["variants"])[0] == "nominal"
        assert set(m["variants"]) == {"nominal", "global", "grouped", "topk", "topk-semantic",
                                      "topk-gp"}
        for v in m["variants"].values():
            assert VARIANT_KEYS <= set(v)
            assert set(v["gains"]) == {"person", "car", "tree", "building"}
        assert m["n_samples"] == 100 and m["n_informative"] > 0
        # ... plus a summary of the two flights
        f = m["flights"]
        assert f["deployed_variant"] in m["variants"]
        assert f["n_edits"] >= 1
        assert set(f["group_impulse_learned_Ns"]) == {"person", "car", "tree", "building"}


def test_one_scenario_can_be_run_alone(tmp_path):
    assert main(["demo", "--scenario", "sdf", "--seconds", "2", "--out", str(tmp_path),
                 "--quiet"]) == 0
    doc = json.loads((tmp_path / "metrics.json").read_text())
    assert set(doc["scenarios"]) == {"sdf"}


def test_a_flight_too_short_to_feel_a_force_says_to_fly_longer(tmp_path, capsys):
    assert main(["demo", "--scenario", "sdf", "--seconds", "0.5", "--out", str(tmp_path),
                 "--quiet"]) == 2
    assert "fly longer" in capsys.readouterr().err
