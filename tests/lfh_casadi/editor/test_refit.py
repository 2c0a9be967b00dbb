"""The editor's live refit: the drawn curve, debounce and supersede, failures, the child process."""

from __future__ import annotations

import os
import signal
import threading
import time

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402
from matplotlib.backend_bases import KeyEvent  # noqa: E402

from lfh_casadi.cli.annotate import LiveRefit  # noqa: E402
from lfh_casadi.cli.inputs import EXAMPLE, load_any  # noqa: E402
from lfh_casadi.cli.main import main as lfh_main  # noqa: E402
from lfh_casadi.editor.model import AnnotationModel  # noqa: E402
from lfh_casadi.editor.refit import (  # noqa: E402
    BackgroundRefit,
    ProcessRefitter,
    RefitError,
    RefitFailure,
    RefitRequest,
    RefitResult,
)
from lfh_casadi.editor.view import REFIT_STALE_ALPHA, AnnotateView  # noqa: E402
from lfh_casadi.fit.pipeline import fit_session  # noqa: E402
from lfh_casadi.fit.problem import build_problem  # noqa: E402
from lfh_casadi.fit.refit import SessionRefit  # noqa: E402
from lfh_casadi.qp import forces  # noqa: E402
from lfh_casadi.session.model import Annotations  # noqa: E402


@pytest.fixture(scope="module")
def session():
    """The bundled example flight (600 samples, 9 edits, 320 informative samples)."""
    return load_any(EXAMPLE)


def key(v: AnnotateView, k: str) -> None:
    v.canvas.callbacks.process("key_press_event", KeyEvent("key_press_event", v.canvas, k))


def settle(v: AnnotateView, timeout: float = 60.0) -> None:
    """Wait for the refit of the edits on screen and let the view pick it up (its GUI timer)."""
    assert v.refit.wait(timeout)
    assert v.poll_refit()


def result(req: RefitRequest, n: int = 5, d: int = 3) -> RefitResult:
    return RefitResult(req.version, "fake", ("a",), np.ones((1, 2)),
                       np.full((n, d), float(req.version)), ["a"], 1.0, 2.0, 0.0)


class Recorder:
    """A refitter that records its requests; ``gate`` (if set) holds each call until set."""

    def __init__(self, delay: float = 0.0, gate: threading.Event | None = None,
                 fail: bool = False) -> None:
        self.seen: list[RefitRequest] = []
        self.delay, self.gate, self.fail = delay, gate, fail
        self.started = threading.Event()

    def __call__(self, req: RefitRequest) -> RefitResult:
        self.seen.append(req)
        self.started.set()
        if self.gate is not None:
            assert self.gate.wait(10)
        time.sleep(self.delay)
        if self.fail:
            raise ValueError("no gains for these edits")
        return result(req)


def request(version: int) -> RefitRequest:
    return RefitRequest(version, Annotations([0.1 * version], [1.5]))


# -------------------------------------------------------------- the curve

def test_the_refit_curve_equals_forces_solve_of_the_fitted_gains(session, tmp_path):
    model = AnnotationModel.from_session(session, out=tmp_path / "e.toml")
    # on all 320 informative samples, full fits (--refit-samples 0 --refit-cold): lfh fit's
    refit = BackgroundRefit(LiveRefit(session, "topk", max_samples=0, warm=False), "topk",
                            debounce_s=0.0)
    view = AnnotateView(model, refit=refit)
    try:
        settle(view)                                   # the edits it opened with
        model.set_index(int(np.argmax(model.norm0_n)))
        for k in ["up", "up", "up"]:
            key(view, k)
        settle(view)
        r = view.refit_result
        assert r.version == model.version and not view.refit_stale
        # independent: exact QPs at the fitted gains on every sample
        want = np.linalg.norm(forces.solve(session, r.theta).force, axis=1)
        np.testing.assert_allclose(view.line_refit.get_ydata(), want, rtol=0, atol=1e-12)
        assert view.line_refit.get_visible() and view.line_refit.get_alpha() == 1.0
        # on every informative sample, the live refit is lfh fit's own result
        fitted = fit_session(session.with_annotations(model.annotations()), ["topk"])
        np.testing.assert_allclose(r.theta, fitted.variants["topk"].theta, rtol=1e-9)
        assert r.mse_reduction_pct == pytest.approx(fitted.variants["topk"].mse_reduction_pct)
        # the gains per group are in the window
        text = view.refit_text.get_text()
        for g in r.learned_groups:
            k1, k2 = r.gains[g]
            assert f"{g} k1={k1:.3g} k2={k2:.3g}" in text
        i = model.index
        assert f"{want[i]:9.3f}" in view.info.get_text()
        key(view, "shift+right")            # the refit's force at the cursor, in the planes
        i = model.index
        f = forces.solve(session, r.theta, idx=np.array([i])).force[0]
        for q, (a, b) in zip(view.refit_arrows, [(0, 1), (0, 2), (1, 2)], strict=True):
            scale = 1.0 if not q.clipped else np.abs(q.line.get_xydata()[1]).max() / max(
                abs(f[a]), abs(f[b]))
            np.testing.assert_allclose(q.line.get_xydata()[1], scale * f[[a, b]], atol=1e-12)
    finally:
        refit.close()
        plt.close(view.fig)


def test_the_refit_problem_is_lfh_fits_problem_for_the_same_edits(session):
    ann = Annotations([1.0, 3.0, 4.2], [2.0, 0.4, 1.5], length_scale=0.3)
    s = session.with_annotations(ann)
    ref = build_problem(s, "topk-gp")
    for variant, rho_hat in (("topk-gp", None), ("topk", AnnotationModel(s.t, np.zeros((s.n, 3)),
                                                                         ann).rho_hat())):
        live = SessionRefit(session, variant)
        got = build_problem(s, variant, cache=live.cache(ann, rho_hat))
        np.testing.assert_array_equal(got.idx, ref.idx)
        np.testing.assert_allclose(got.f_wish, ref.f_wish, atol=1e-9)
        np.testing.assert_array_equal(got.pmap, ref.pmap)
        if variant == "topk-gp":
            np.testing.assert_allclose(got.weights, ref.weights, rtol=1e-9)


@pytest.mark.parametrize("variant", ["topk", "grouped"])
def test_a_refit_on_a_subset_of_the_samples_reduces_the_mse_about_as_much(session, variant):
    sub = SessionRefit(session, variant, max_samples=200)(session.annotations)
    full = SessionRefit(session, variant, max_samples=0)(session.annotations)
    assert (sub.n_fitted, full.n_fitted, sub.n_informative) == (200, 320, 320)
    assert full.mse_reduction_pct > 50
    assert abs(sub.mse_reduction_pct - full.mse_reduction_pct) < 1.0   # both on all 320
    np.testing.assert_allclose(sub.force_n, forces.solve(session, sub.theta).force, atol=1e-12)


def test_warm_refits_follow_the_full_fit_through_successive_edits(session):
    warm = SessionRefit(session, "topk")
    cold = SessionRefit(session, "topk", warm=False)
    ann = session.annotations
    rho = ann.rho.copy()
    rng = np.random.default_rng(3)
    kinds = []
    for _ in range(6):
        j = rng.integers(ann.m)
        rho[j] = float(np.clip(rho[j] + rng.choice([-0.4, 0.4]), 0.0, 5.0))
        a = Annotations(ann.t, rho.copy(), ann.length_scale, ann.noise)
        w, c = warm(a), cold(a)
        kinds.append(w.info["fit"])
        assert w.mse <= c.mse * (1 + 1e-3) + 1e-12          # as good as the full fit
        np.testing.assert_allclose(w.theta, c.theta, atol=2e-2)
        np.testing.assert_allclose(w.force_n, forces.solve(session, w.theta).force, atol=1e-12)
    assert kinds == ["full"] + ["warm"] * 5
    for _ in range(8):   # a full fit at least every FULL_EVERY calls
        kinds.append(warm(a).info["fit"])
    assert "full" in kinds[6:]


def test_no_edits_refit_to_the_nominal_gains(session):
    r = SessionRefit(session, "topk")(Annotations(np.zeros(0), np.zeros(0)))
    np.testing.assert_array_equal(r.theta, session.theta0)
    np.testing.assert_allclose(r.force_n, forces.solve(session, session.theta0).force)
    assert r.learned_groups == [] and r.mse == r.nominal_mse == 0.0


# --------------------------------------------------- debounce and supersede

def test_two_quick_edits_give_one_refit_of_the_latest_edits():
    rec = Recorder()
    bg = BackgroundRefit(rec, debounce_s=0.3)
    try:
        bg.request(request(1))
        time.sleep(0.05)
        bg.request(request(2))
        assert bg.wait(5)
        out = bg.take()
        assert out.version == 2 and bg.take() is None
        assert [r.version for r in rec.seen] == [2]
        assert rec.seen[0].annotations.t.tolist() == [pytest.approx(0.2)]
    finally:
        bg.close()


def test_a_refit_waits_for_quiet():
    rec = Recorder()
    bg = BackgroundRefit(rec, debounce_s=0.3)
    try:
        t0 = time.perf_counter()
        bg.request(request(1))
        assert bg.wait(5)
        assert time.perf_counter() - t0 >= 0.3
    finally:
        bg.close()


def test_an_edit_during_a_refit_drops_that_refits_result():
    gate = threading.Event()
    rec = Recorder(gate=gate)
    bg = BackgroundRefit(rec, debounce_s=0.0)
    try:
        bg.request(request(1))
        assert rec.started.wait(5)          # refitting version 1
        bg.request(request(2))
        gate.set()
        assert bg.wait(5)
        assert bg.take().version == 2
        assert [r.version for r in rec.seen] == [1, 2] and bg.dropped == 1
    finally:
        bg.close()


def test_the_view_never_draws_a_result_for_older_edits(tmp_path):
    n = 200
    model = AnnotationModel(np.arange(n) * 0.01, np.ones((n, 3)), out=tmp_path / "e.toml")
    gate = threading.Event()   # holds the refit of version 2 until set

    def refit(req: RefitRequest) -> RefitResult:
        if req.version >= 2:
            assert gate.wait(10)
        return result(req, n=n)

    bg = BackgroundRefit(refit, debounce_s=0.0)
    view = AnnotateView(model, refit=bg)   # asks for version 0 (no edits)
    try:
        settle(view)
        assert view.refit_result.version == 0
        model.set_index(50)
        key(view, "up")                      # version 1
        assert view.refit_stale and view.line_refit.get_alpha() == REFIT_STALE_ALPHA
        assert view.refit_text.get_text().startswith("refitting")
        assert bg.wait(5)                    # version 1's result is ready ...
        key(view, "up")                      # ... but version 2 came before the GUI timer
        assert not view.poll_refit()
        assert view.refit_result.version == 0 and view.refit_stale
        np.testing.assert_allclose(view.line_refit.get_ydata(), 0.0)   # still version 0's, faint
        gate.set()
        settle(view)
        assert view.refit_result.version == model.version == 2 and not view.refit_stale
        np.testing.assert_allclose(view.line_refit.get_ydata(), np.sqrt(3) * 2)
        assert view.line_refit.get_alpha() == 1.0
        assert not view.refit_text.get_text().startswith("refitting")
    finally:
        bg.close()
        plt.close(view.fig)


def test_the_gui_timer_keeps_polling_while_nothing_is_new(tmp_path):
    """Matplotlib drops a timer callback that returns False; the poll must stay registered."""
    n = 100
    model = AnnotationModel(np.arange(n) * 0.01, np.ones((n, 3)), out=tmp_path / "e.toml")
    gate = threading.Event()

    def refit(req: RefitRequest) -> RefitResult:
        assert gate.wait(10)
        return result(req, n=n)

    bg = BackgroundRefit(refit, debounce_s=0.0)
    view = AnnotateView(model, refit=bg)
    try:
        for _ in range(3):
            view.refit_timer._on_timer()      # a tick with nothing new
        assert view.refit_result is None and view.refit_timer.callbacks
        gate.set()
        assert bg.wait(5)
        view.refit_timer._on_timer()          # what the window's timer does
        assert view.refit_result is not None and view.refit_result.version == model.version
    finally:
        bg.close()
        plt.close(view.fig)


def test_a_failing_refit_shows_a_message_and_the_editor_keeps_working(tmp_path):
    n = 200
    out = tmp_path / "e.toml"
    model = AnnotationModel(np.arange(n) * 0.01, np.ones((n, 3)), out=out)
    bg = BackgroundRefit(Recorder(fail=True), "topk", debounce_s=0.0)
    view = AnnotateView(model, refit=bg)
    try:
        model.set_index(50)
        key(view, "up")
        assert bg.wait(5)
        assert view.poll_refit()
        assert isinstance(view.refit_error, str) and "no gains for these edits" in view.refit_error
        assert view.refit_text.get_text().startswith("refit topk failed: ValueError")
        for k in ["right"] * 30 + ["up", "d", "u", "]"]:   # keys still work, edits still saved
            key(view, k)
        assert model.m == 2 and model.index == 80
        from lfh_casadi.session.files import load_annotations
        assert load_annotations(out).t.size == 2
        assert view.refit_error is None            # a new request clears the old message
        assert bg.wait(5) and view.poll_refit() and "failed" in view.refit_text.get_text()
    finally:
        bg.close()
        plt.close(view.fig)


def test_a_refitter_that_returns_garbage_is_a_failure_too():
    bg = BackgroundRefit(lambda req: None, debounce_s=0.0)
    try:
        bg.request(request(3))
        assert bg.wait(5)
        out = bg.take()
        assert isinstance(out, RefitFailure) and out.version == 3
    finally:
        bg.close()


# ------------------------------------------------------------ child process

def test_the_child_process_gives_the_in_process_result_and_restarts_after_dying(session):
    req = RefitRequest(7, session.annotations)
    here = LiveRefit(session, "global")(req)
    child = ProcessRefitter(LiveRefit, session, "global")
    try:
        there = child(req)
        assert there.version == 7
        np.testing.assert_allclose(there.theta, here.theta, rtol=1e-12)
        np.testing.assert_allclose(there.force_n, here.force_n, rtol=1e-12)
        pid = child.pid
        os.kill(pid, signal.SIGKILL)        # the child this test started, by its id
        while child.alive:
            time.sleep(0.01)
        again = child(req)                  # started again
        assert child.pid != pid
        np.testing.assert_allclose(again.theta, here.theta, rtol=1e-12)
    finally:
        child.close()
    assert child.pid is None and not child.alive


def test_a_child_that_cannot_start_says_why(session):
    child = ProcessRefitter(LiveRefit, session, "no-such-variant")
    try:
        with pytest.raises(RefitError, match="could not start.*unknown variant"):
            child(RefitRequest(0, session.annotations))
    finally:
        child.close()


# --------------------------------------------------------------------- CLI

def test_lfh_annotate_screenshot_draws_the_refit_and_refit_off_does_not(tmp_path, capsys):
    png = tmp_path / "shot.png"
    assert lfh_main(["annotate", str(EXAMPLE), "--out", str(tmp_path / "e.toml"),
                     "--screenshot", str(png), "--refit", "grouped"]) == 0
    with_refit = plt.imread(png)[..., :3]
    assert lfh_main(["annotate", str(EXAMPLE), "--out", str(tmp_path / "e.toml"),
                     "--screenshot", str(png), "--refit", "off"]) == 0
    without = plt.imread(png)[..., :3]
    green = np.array(matplotlib.colors.to_rgb("tab:green"))

    def greenish(img):
        return int((np.abs(img - green).max(axis=2) < 0.05).sum())

    assert greenish(with_refit) > 50 * greenish(without) + 100
    assert lfh_main(["annotate", str(EXAMPLE), "--screenshot", str(png),
                     "--refit", "bogus"]) == 2
    assert "unknown variant 'bogus'" in capsys.readouterr().err


def test_a_script_without_a_main_guard_can_run_the_refit_in_a_child(tmp_path):
    import subprocess
    import sys

    script = tmp_path / "unguarded.py"
    script.write_text(
        "from lfh_casadi.cli.annotate import LiveRefit\n"
        "from lfh_casadi.cli.inputs import EXAMPLE, load_any\n"
        "from lfh_casadi.editor.refit import ProcessRefitter, RefitRequest\n"
        "s = load_any(EXAMPLE)\n"
        "child = ProcessRefitter(LiveRefit, s, 'global')\n"
        "print('learned', child(RefitRequest(1, s.annotations)).learned_groups)\n"
        "child.close()\n")
    done = subprocess.run([sys.executable, str(script)], capture_output=True, text=True,
                          timeout=120)
    assert done.returncode == 0, done.stderr
    assert done.stdout.count("learned") == 1 and "person" in done.stdout
