"""``lfh demo`` end to end on very short flights (the fast path)."""

from __future__ import annotations

import json

import numpy as np
import pytest

pytest.importorskip("mujoco")

from lfh_casadi.cli.main import main  # noqa: E402
from lfh_casadi.cli.scenarios import PREFERENCE, group_impulse  # noqa: E402
from lfh_casadi.session import model as session_mod  # noqa: E402

#: flight length of the shared demo run [s]: the shortest on which both scenarios' scripted
#: operator passes every group (people, cars, trees, buildings) and the annotator edits near
#: each (at 12 s the FPV flight has not reached the trees yet)
SECONDS = 16
#: the variants that learn per-group gains (global shares one pair and can only compromise)
PER_GROUP = ("grouped", "topk", "topk-semantic", "topk-gp")
#: a group takes part in the direction check when its nominal impulse is at least this [N s]
MIN_IMPULSE_NS = 0.1

VARIANT_KEYS = {"mean_error", "mse", "mse_reduction_pct", "fit_seconds", "method",
                "learned_groups", "gains"}


@pytest.fixture(scope="module")
def demo_out(tmp_path_factory):
    out = tmp_path_factory.mktemp("demo")
    assert main(["demo", "--seconds", str(SECONDS), "--out", str(out), "--quiet"]) == 0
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
        assert m["n_samples"] == SECONDS * 50 and m["n_informative"] > 0   # 50 Hz
        # ... plus a summary of the two flights
        f = m["flights"]
        assert f["deployed_variant"] in m["variants"]
        assert f["n_edits"] >= 1
        assert set(f["group_impulse_learned_Ns"]) == {"person", "car", "tree", "building"}


def test_on_both_scenarios_the_learned_gains_match_the_edits_better_than_nominal(demo_out):
    for sc, m in json.loads((demo_out / "metrics.json").read_text())["scenarios"].items():
        v = m["variants"]
        nominal_mse = v["nominal"]["mse"]
        assert nominal_mse > 0, sc
        for name, res in v.items():        # the fit never does worse than where it started
            assert res["mse"] <= nominal_mse * (1 + 1e-9), (sc, name, res["mse"], nominal_mse)
        for name in PER_GROUP:
            assert v[name]["mse"] < 0.5 * nominal_mse, (sc, name, v[name]["mse"], nominal_mse)
            assert v[name]["mse_reduction_pct"] > 50.0, (sc, name)
        assert v["grouped"]["mse"] < v["global"]["mse"], sc


def test_each_groups_learned_force_moves_the_way_its_edits_asked(demo_out):
    """The learned force is stronger near people, weaker near trees, about none near buildings.

    Why the force and not the gains: for one active constraint of group ``s`` the CBF-QP
    (DESIGN.md §2) projects ``u_ref`` onto the half-space ``g·u + b ≥ 0`` with
    ``b = x_vᵀ H x_v + k2 ḣ + k1 h`` (``ḣ = g·x_v``), so
    ``|F| = k_f max(0, −(g·u_ref + b)) / ‖g‖``: the force grows as ``b`` falls.  Near an
    obstacle ``h > 0`` and, approaching, ``ḣ < 0``: a larger ``k1`` weakens the force, a larger
    ``k2`` strengthens it, and how much each weighs depends on the flight's ``h, ḣ``.  A fit
    may well raise both (it does for the people here), so the sign of ``Δk1`` or ``Δk2`` alone
    says nothing; the force the operator feels does.  The criterion is therefore each group's
    force impulse ``∫ |F| share_s dt`` (``share_s``: the group's part of the multiplier mass)
    on the *same* recorded nominal flight re-solved with exact QPs, with the learned gains
    against the nominal ones (:func:`lfh_casadi.cli.scenarios.group_impulse`).  The scripted
    annotator wants (:data:`~lfh_casadi.cli.scenarios.PREFERENCE`) the force stronger near
    people, unchanged near cars, weaker near trees and none near buildings.  Only a variant's
    learned groups are held to it (top-K keeps the others at Θ0), only groups the flight met,
    and the second flight (closed loop with the deployed gains) must show the clear cases too.
    """
    for sc, m in json.loads((demo_out / "metrics.json").read_text())["scenarios"].items():
        session = session_mod.load(demo_out / sc / "nominal.lfhs")
        names = session.group_names
        before = group_impulse(session, session.theta0)
        met = {g for g in names if before[g] >= MIN_IMPULSE_NS}
        assert met == set(PREFERENCE), (sc, before)   # the flight passes every group
        for variant in ("grouped", "topk"):
            res = m["variants"][variant]
            theta = np.array([res["gains"][g] for g in names], dtype=float)
            after = group_impulse(session, theta)
            checked = set(res["learned_groups"]) & met
            assert "person" in checked, (sc, variant, res["learned_groups"])
            for g in checked:
                how = PREFERENCE[g][1]
                ratio = after[g] / before[g]
                msg = f"{sc} {variant}: {g} should be {how}: {before[g]:.3f} -> {after[g]:.3f} N s"
                if how == "stronger":
                    assert ratio > 1.25, msg
                elif how == "unchanged":
                    assert abs(ratio - 1.0) < 0.1, msg
                elif how == "weaker":
                    assert ratio < 0.9, msg
                else:                                                    # "none"
                    assert ratio < 0.5, msg
            for g in set(names) - set(res["learned_groups"]):            # kept at Θ0
                assert res["gains"][g] == list(m["variants"]["nominal"]["gains"][g]), (sc, g)
        # the grouped variant learns every group the flight met, trees included
        assert met <= set(m["variants"]["grouped"]["learned_groups"]), sc
        # the second flight, with the deployed gains, feels it too
        f = m["flights"]
        flown0, flown1 = f["group_impulse_nominal_Ns"], f["group_impulse_learned_Ns"]
        assert flown1["person"] > 1.25 * flown0["person"], (sc, flown0, flown1)
        assert flown1["building"] < 0.5 * flown0["building"], (sc, flown0, flown1)


def test_one_scenario_can_be_run_alone(tmp_path):
    assert main(["demo", "--scenario", "sdf", "--seconds", "2", "--out", str(tmp_path),
                 "--quiet"]) == 0
    doc = json.loads((tmp_path / "metrics.json").read_text())
    assert set(doc["scenarios"]) == {"sdf"}


def test_a_flight_too_short_to_feel_a_force_says_to_fly_longer(tmp_path, capsys):
    assert main(["demo", "--scenario", "sdf", "--seconds", "0.5", "--out", str(tmp_path),
                 "--quiet"]) == 2
    assert "fly longer" in capsys.readouterr().err
