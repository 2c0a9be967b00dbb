"""``lfh eval`` and the joint ``lfh fit`` end to end on small synthetic flights.

``lfh eval``'s numbers are checked against an exact evaluation computed in
the test (:func:`tests.lfh_casadi.fit.test_flights.exact_eval`: forces.solve
and the GP per flight).
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from lfh_casadi.cli.main import main
from lfh_casadi.session import model as session_mod
from lfh_casadi.session.files import save_annotations, save_gains
from tests.lfh_casadi.fit.test_flights import THETA_STAR, exact_eval, flights_of_one_preference


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    """Two flights as .lfhs files (the first with its edits, the second without) and edits."""
    d = tmp_path_factory.mktemp("flights")
    fl = flights_of_one_preference((1, 2), n_samples=200)
    a = session_mod.save(fl[0].session, d / "a.lfhs")
    b = session_mod.save(fl[1].session.with_annotations(None), d / "b.lfhs")
    edits_b = save_annotations(fl[1].session.annotations, d / "b-edits.toml")
    gains = save_gains(d / "gains-star.toml", fl[0].session.group_names, THETA_STAR,
                       variant="star")
    return dict(dir=d, a=a, b=b, edits_b=edits_b, gains=gains, flights=fl)


def test_eval_equals_an_exact_evaluation(files, tmp_path, capsys):
    out = tmp_path / "eval"
    code = main(["eval", "--gains", str(files["gains"]), str(files["a"]), str(files["b"]),
                 "--annotations-for", f"b={files['edits_b']}", "--out", str(out)])
    assert code == 0
    doc = json.loads((out / "metrics.json").read_text())
    assert doc["gains"] == str(files["gains"])
    assert list(doc["sessions"]) == ["a", "b"]
    for name, f in zip(("a", "b"), files["flights"], strict=True):
        want = exact_eval(f.session, THETA_STAR)
        got = doc["sessions"][name]
        assert set(got) == {"n_informative", "nominal_mse", "mse", "mean_error",
                            "mse_reduction_pct"}
        for k, v in want.items():
            assert got[k] == pytest.approx(v, rel=1e-9, abs=1e-12), (name, k)
    table = capsys.readouterr().out
    assert "| a |" in table and "| b |" in table


@pytest.mark.parametrize("case,needle", [
    ("no-edits", "'b' has no edits"),
    ("unknown-group", "unknown groups ['boat']"),
    ("bad-pair", "expected SESSION=FILE"),
    ("unmatched", "'c' matches none"),
    ("annotations-two", "--annotations: applies to one session only"),
])
def test_eval_refuses_bad_input_with_exit_code_2(files, tmp_path, capsys, case, needle):
    gains = files["gains"]
    extra = []
    if case == "unknown-group":
        gains = save_gains(tmp_path / "g.toml", ["boat"], np.array([[1.0, 2.0]]))
        extra = ["--annotations-for", f"b={files['edits_b']}"]
    elif case == "bad-pair":
        extra = ["--annotations-for", "b"]
    elif case == "unmatched":
        extra = ["--annotations-for", f"c={files['edits_b']}"]
    elif case == "annotations-two":
        extra = ["--annotations", str(files["edits_b"])]
    code = main(["eval", "--gains", str(gains), str(files["a"]), str(files["b"]), *extra])
    assert code == 2
    assert needle in capsys.readouterr().err


def test_joint_fit_and_cross_validation_end_to_end(files, tmp_path):
    out = tmp_path / "fit"
    code = main(["fit", str(files["a"]), str(files["b"]), "--annotations-for",
                 f"{files['b']}={files['edits_b']}", "--variant", "topk", "--method", "diffqp",
                 "--cross-validate", "--out", str(out), "--quiet"])
    assert code == 0
    doc = json.loads((out / "metrics.json").read_text())
    assert set(doc["variants"]) == {"nominal", "topk"}
    assert doc["n_samples"] == 400
    assert set(doc["variants"]["topk"]["flights"]) == {"a", "b"}
    assert sum(f["n_informative"] for f in doc["variants"]["topk"]["flights"].values()) \
        == doc["n_informative"]
    cv = doc["cross_validation"]
    assert [(f["held_out"], f["trained_on"]) for f in cv["folds"]] == [("a", ["b"]),
                                                                       ("b", ["a"])]
    for name, f in zip(("a", "b"), files["flights"], strict=True):
        r = cv["flights"][name]["topk"]
        gains = np.array(list(r["gains"].values()))
        want = exact_eval(f.session, gains)
        assert r["heldout_mse_reduction_pct"] == pytest.approx(want["mse_reduction_pct"],
                                                               rel=1e-9)
        if r["own_mse_reduction_pct"] > 0:
            assert r["kept_pct"] == pytest.approx(
                100 * r["heldout_mse_reduction_pct"] / r["own_mse_reduction_pct"])
    assert (out / "cross_validation.png").stat().st_size > 0
    assert "Leave-one-flight-out" in (out / "report.md").read_text()
    # the fitted gains file scores the same through lfh eval
    ev = tmp_path / "eval"
    assert main(["eval", "--gains", str(out / "gains-topk.toml"), str(files["a"]),
                 "--out", str(ev)]) == 0
    got = json.loads((ev / "metrics.json").read_text())["sessions"]["a"]
    assert got["mse"] == pytest.approx(doc["variants"]["topk"]["flights"]["a"]["mse"], rel=1e-9)


def test_cross_validate_needs_two_sessions(files, capsys):
    assert main(["fit", str(files["a"]), "--cross-validate", "--quiet"]) == 2
    assert "at least 2 flights" in capsys.readouterr().err
