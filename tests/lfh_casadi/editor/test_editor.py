"""The preference editor: its pure model, and the window driven by synthetic events (Agg)."""

from __future__ import annotations

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402
from matplotlib.backend_bases import KeyEvent, MouseEvent  # noqa: E402

from lfh_casadi.cli.inputs import (
    EXAMPLE,  # noqa: E402
    load_any,  # noqa: E402
)
from lfh_casadi.cli.main import main as lfh_main  # noqa: E402
from lfh_casadi.editor.model import LENGTH_SCALE_FACTOR, AnnotationModel, frame_lookup  # noqa: E402
from lfh_casadi.editor.view import AnnotateView  # noqa: E402
from lfh_casadi.errors import ValidationError  # noqa: E402
from lfh_casadi.preference import gp  # noqa: E402
from lfh_casadi.session.files import load_annotations, save_annotations  # noqa: E402
from lfh_casadi.session.model import Annotations  # noqa: E402


def flight(n: int = 300, d: int = 3, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Sample times (100 Hz) and a smooth nominal force with quiet stretches."""
    rng = np.random.default_rng(seed)
    t = np.arange(n) * 0.01
    f = np.sin(t[:, None] * rng.uniform(1, 4, d) + rng.uniform(0, 6, d))
    f[(t > 0.3 * t[-1]) & (t < 0.5 * t[-1])] = 0.0
    return t, f


def assert_matches_gp(model: AnnotationModel) -> None:
    mean, var = gp.posterior(model.annotations(), model.t)
    got_mean, got_var = model.posterior()
    np.testing.assert_allclose(got_mean, mean, atol=1e-9)
    np.testing.assert_allclose(got_var, var, atol=1e-9)
    idx, band = model.band()
    np.testing.assert_allclose(band, var[idx], atol=1e-9)


# ---------------------------------------------------------------------- model

def test_set_rho_creates_then_updates_the_edit_at_the_cursor():
    m = AnnotationModel(*flight())
    m.set_index(50)
    m.set_rho(2.0)
    m.set_rho(2.5)
    assert m.edits == [(pytest.approx(0.5), 2.5)]
    m.step(10)   # 0.1 s = r / 5 away: beyond the snap distance
    assert m.edit_at_cursor() is None
    base = m.rho_hat()[m.index]  # next to an edit of 2.5: close to it
    m.nudge_rho(0.1)
    assert m.m == 2 and m.edits[1][1] == pytest.approx(base + 0.1, abs=1e-3)


def test_posterior_stays_equal_to_gp_posterior_through_adds_deletes_undos_and_r_changes():
    t, f = flight(800)
    m = AnnotationModel(t, f, Annotations([0.5, 2.0], [1.5, 0.4], length_scale=0.2))
    rng = np.random.default_rng(1)
    for _ in range(30):
        m.set_index(int(rng.integers(m.n)))
        m.set_rho(float(rng.uniform(0, 3)))
    assert_matches_gp(m)
    for _ in range(10):
        m.set_index(int(rng.integers(m.n)))
        m.delete_nearest()
    assert_matches_gp(m)
    for _ in range(4):
        m.undo_delete()
    m.scale_length_scale(LENGTH_SCALE_FACTOR)
    assert_matches_gp(m)
    m.set_length_scale(0.05)
    m.set_rho(0.0)
    assert_matches_gp(m)


def test_keys_a_few_samples_from_an_edit_change_it_instead_of_adding_a_conflicting_one():
    t = np.arange(3000) * 1e-3   # 1 kHz: an arrow step is 1 ms
    m = AnnotationModel(t, np.ones((t.size, 3)), length_scale=0.5)
    m.seek(1.0)
    m.set_rho(1.6)
    m.step(3)
    assert m.edit_time_at_cursor() == pytest.approx(1.0)
    m.nudge_rho(0.3)
    assert m.edits == [(pytest.approx(1.0), pytest.approx(1.9))]
    assert m.rho_hat().min() > 0.99 and m.rho_hat().max() < 1.91   # no overshoot
    m.step(int(0.1 * 0.5 / 1e-3))   # past r/10: a new edit
    m.set_rho(1.0)
    assert m.m == 2


def test_delete_removes_the_nearest_edit_and_undo_restores_it():
    m = AnnotationModel(*flight(), Annotations([0.5, 1.0, 2.0], [2.0, 0.5, 1.5]))
    m.seek(0.9)
    assert m.delete_nearest() == (1.0, 0.5)
    assert [e[0] for e in m.edits] == [0.5, 2.0]
    assert m.undo_delete() == (1.0, 0.5)
    assert m.edits == [(0.5, 2.0), (1.0, 0.5), (2.0, 1.5)]
    assert m.undo_delete() is None
    assert AnnotationModel(*flight()).delete_nearest() is None


def test_length_scale_is_clipped_and_rho_stays_in_range():
    m = AnnotationModel(*flight())
    m.set_length_scale(1e-9)
    assert m.length_scale == m.length_scale_range[0]
    with pytest.raises(ValidationError):
        m.set_length_scale(-1.0)
    m.set_rho(-3.0)
    assert m.edits[0][1] == 0.0


def test_every_change_is_autosaved_to_out(tmp_path):
    out = tmp_path / "edits.toml"
    m = AnnotationModel(*flight(), out=out)
    assert not out.exists()  # opening writes nothing
    m.set_index(10)
    m.set_rho(1.7)
    assert load_annotations(out).rho.tolist() == [1.7]
    m.scale_length_scale(2.0)
    assert load_annotations(out).length_scale == pytest.approx(m.length_scale)
    assert not m.dirty


def test_without_autosave_only_save_writes(tmp_path):
    out = tmp_path / "edits.toml"
    m = AnnotationModel(*flight(), out=out, autosave=False)
    m.set_rho(2.0)
    assert not out.exists() and m.dirty
    m.save()
    assert out.exists() and not m.dirty
    with pytest.raises(ValidationError):
        AnnotationModel(*flight()).save()


def test_frame_lookup_holds_each_frame_until_the_next_and_validates_images():
    a, b = np.zeros((4, 6, 3)), np.ones((4, 6, 3))
    look = frame_lookup([(1.0, b), (0.0, a)])
    assert look(-1.0) is a and look(0.5) is a and look(1.0) is b and look(9.0) is b
    assert frame_lookup(None) is None
    with pytest.raises(ValidationError):
        frame_lookup([(0.0, np.zeros(5))])
    with pytest.raises(ValidationError):
        frame_lookup(lambda t: np.zeros((2, 2, 7)))


def test_model_rejects_bad_inputs():
    with pytest.raises(ValidationError):
        AnnotationModel(np.array([0.0, 0.0]), np.zeros((2, 3)))
    with pytest.raises(ValidationError):
        AnnotationModel(np.arange(3.0), np.zeros((2, 3)))


# ----------------------------------------------------------------------- view

@pytest.fixture
def view(tmp_path):
    t, f = flight(400)
    model = AnnotationModel(t, f, out=tmp_path / "edits.toml")
    v = AnnotateView(model, title="test")
    yield v
    plt.close(v.fig)


def key(v: AnnotateView, k: str) -> None:
    v.canvas.callbacks.process("key_press_event", KeyEvent("key_press_event", v.canvas, k))


def click(v: AnnotateView, ax, x: float, y: float, button: int = 1, release: bool = True) -> None:
    px, py = ax.transData.transform((x, y))
    v.canvas.callbacks.process("button_press_event",
                               MouseEvent("button_press_event", v.canvas, px, py, button=button))
    if release:
        v.canvas.callbacks.process("button_release_event",
                                   MouseEvent("button_release_event", v.canvas, px, py,
                                              button=button))


def test_keys_step_edit_delete_and_change_r_and_the_saved_file_matches(view, tmp_path):
    m = view.model
    for k in ["right"] * 3 + ["shift+right"]:
        key(view, k)
    assert m.index == 13
    key(view, "up")
    key(view, "up")
    assert m.edits == [(pytest.approx(0.13), pytest.approx(1.2))]
    for _ in range(5):
        key(view, "shift+right")
    view.s_rho.set_val(0.5)  # the rho slider sets rho at the cursor
    key(view, "shift+right")
    key(view, "a")  # same rho (the slider's) one step further on
    assert [round(r, 6) for _, r in m.edits] == [1.2, 0.5, 0.5]
    key(view, "d")
    assert m.m == 2
    key(view, "u")
    key(view, "delete")
    r0 = m.length_scale
    key(view, "]")
    key(view, "]")
    key(view, "[")
    assert m.length_scale == pytest.approx(r0 * LENGTH_SCALE_FACTOR)
    key(view, "s")
    saved = load_annotations(tmp_path / "edits.toml")
    np.testing.assert_allclose(saved.t, [0.13, 0.63])
    np.testing.assert_allclose(saved.rho, [1.2, 0.5])
    assert saved.length_scale == pytest.approx(r0 * LENGTH_SCALE_FACTOR)
    # the drawn curves are the GP's, computed independently
    mean, var = gp.posterior(saved, m.t)
    np.testing.assert_allclose(view.line_edit.get_ydata(),
                               mean * np.linalg.norm(m.force0_n, axis=1), atol=1e-9)
    np.testing.assert_allclose(view.line_rho.get_ydata(), mean, atol=1e-9)
    np.testing.assert_allclose(view.pts_rho.get_ydata(), saved.rho)


def test_clicks_on_the_timeline_seek_delete_and_drag_an_edit(view):
    m = view.model
    click(view, view.ax_mag, 2.5, 0.2)
    assert m.t_now == pytest.approx(2.5)
    key(view, "down")
    assert m.m == 1
    click(view, view.ax_rho, 1.0, 1.0)
    assert m.t_now == pytest.approx(1.0)
    # grab the edit point at t=2.5 on the rho timeline and drag it to rho=2.2
    rho0 = m.edits[0][1]
    click(view, view.ax_rho, 2.5, rho0, release=False)
    px, py = view.ax_rho.transData.transform((2.5, 2.2))
    view.canvas.callbacks.process("motion_notify_event",
                                  MouseEvent("motion_notify_event", view.canvas, px, py, button=1))
    view.canvas.callbacks.process("button_release_event",
                                  MouseEvent("button_release_event", view.canvas, px, py, button=1))
    assert m.m == 1 and m.edits[0][1] == pytest.approx(2.2, abs=0.02)
    click(view, view.ax_mag, 2.4, 0.1, button=3)  # right click: delete the nearest edit
    assert m.m == 0


def test_play_advances_the_cursor_and_space_toggles(view):
    key(view, " ")
    assert view.playing
    view.tick(elapsed=0.5)
    assert view.model.t_now == pytest.approx(0.5)
    key(view, " ")
    assert not view.playing
    view.tick(elapsed=1.0)
    assert view.model.t_now == pytest.approx(0.5)


def test_frames_are_shown_when_given_and_q_closes(tmp_path):
    t, f = flight(100, d=2)
    frames = [(0.0, np.zeros((8, 8, 3))), (0.5, np.ones((8, 8, 3)))]
    v = AnnotateView(AnnotationModel(t, f), frames=frames)
    v.model.seek(0.6)
    v.refresh()
    assert v.fpv_image.get_array().mean() == 1.0
    assert v.arrows[0][1] is None  # 2-D session: no xz, yz planes
    key(v, "q")
    assert not plt.fignum_exists(v.fig.number)


def test_lfh_annotate_renders_the_example_and_resumes_from_out(tmp_path):
    out = tmp_path / "ex.toml"
    save_annotations(Annotations([1.0], [2.0], length_scale=0.7), out)
    png = tmp_path / "shot.png"
    assert lfh_main(["annotate", str(EXAMPLE), "--out", str(out), "--screenshot", str(png),
                     "--at", "1"]) == 0
    assert png.stat().st_size > 10_000
    assert load_annotations(out).t.tolist() == [1.0]  # opening does not rewrite
    n = load_any(EXAMPLE).n
    assert n == 600


def test_no_edit_needs_a_full_redraw_even_when_the_force_grows_past_the_axes(view):
    m = view.model
    full = []
    view.canvas.mpl_connect("draw_event", lambda _e: full.append(1))
    lims = [ax.get_ylim() for ax in (view.ax_mag, view.ax_rho, view.ax_plane[1][0])]
    m.set_index(int(np.argmax(m.norm0_n)))   # the largest nominal force
    view.s_rho.set_val(5.0)                  # 5x: past every force axis
    for k in ["down", "up", "]", "[", "d", "u"]:
        key(view, k)
    assert m.edits[0][1] == pytest.approx(5.0) and not full
    assert [ax.get_ylim() for ax in (view.ax_mag, view.ax_rho, view.ax_plane[1][0])] == lims
    # beyond the axes: the edit point sits on the |F| axis's top edge as a triangle,
    # the edited arrow is shortened to the box and dashed, the original is not
    assert view.pts_mag.get_xdata().size == 0
    np.testing.assert_allclose(view.pts_over.get_ydata(), [view.ax_mag.get_ylim()[1]])
    q = view.arrows[1][0]
    assert q.clipped and q.line.get_linestyle() != "-"
    assert np.abs(q.line.get_xydata()).max() <= view.plane_lim
    assert not view.arrows[0][0].clipped and view.arrows[0][0].line.get_linestyle() == "-"
    # the rho axis shows the rho slider's whole range
    lo, hi = view.ax_rho.get_ylim()
    assert lo < 0.0 and hi > view.s_rho.valmax


def test_the_info_line_is_drawn_as_its_glyphs(view):
    """MonoText draws the same ink as matplotlib's Text of the same monospace string."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    from lfh_casadi.editor.text import MonoText

    def ink(text: str, mono: bool) -> np.ndarray:
        fig = Figure(figsize=(3, 0.5), dpi=100)
        canvas = FigureCanvasAgg(fig)
        if mono:
            fig.add_artist(MonoText(fig, 0.05, 0.3, text, 9))
        else:
            fig.text(0.05, 0.3, text, fontsize=9, family="monospace")
        canvas.draw()
        return 255 - np.asarray(canvas.buffer_rgba())[..., 0].astype(int)

    a, b = ink("t = 12.345 ρ ±2σ", True), ink("t = 12.345 ρ ±2σ", False)
    assert a.sum() == pytest.approx(b.sum(), rel=0.1)
    cols = np.flatnonzero(a.sum(axis=0))
    ref = np.flatnonzero(b.sum(axis=0))
    assert abs(cols[0] - ref[0]) <= 2 and abs(cols[-1] - ref[-1]) <= 0.1 * (ref[-1] - ref[0])
    assert not np.array_equal(a, ink("t = 12.346 ρ ±2σ", True))
    # after an edit the drawn info line says so
    view.model.set_index(20)
    key(view, "up")
    assert view.info.get_text().rstrip().endswith("edit") and "1.10" in view.info.get_text()


def test_a_snapshot_shows_what_the_window_shows(view, tmp_path):
    """The translucent ±2σ band is drawn once in a snapshot, as on screen (not twice)."""
    view.refresh()
    screen = np.asarray(view.canvas.buffer_rgba())[..., :3].astype(int).copy()
    png = tmp_path / "snap.png"
    view.snapshot(png)
    snap = (plt.imread(png)[..., :3] * 255).round().astype(int)
    assert snap.shape == screen.shape
    t_mid = 0.5 * (view.model.t[0] + view.model.t[-1])
    x, y = view.ax_rho.transData.transform((t_mid, 2.5))   # inside the band, off the curves
    row, col = int(round(screen.shape[0] - y)), int(round(x))
    assert (screen[row, col] < 250).any()                  # the band is there
    np.testing.assert_allclose(snap[row, col], screen[row, col], atol=3)
