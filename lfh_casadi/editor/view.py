"""The matplotlib window of ``lfh annotate``.

:class:`AnnotateView` draws an :class:`~lfh_casadi.editor.model.AnnotationModel`;
its controller half (:class:`~lfh_casadi.editor.controls.EditorControls`)
turns keys, clicks and widgets into calls on it.  The window shows, at
the cursor instant, the FPV frame (or a placeholder), the force in the xy,
xz and yz planes (original ``F0`` on top, edited ``rho_hat F0`` below with,
given a live refit, the refitted force ``F(Θ̂)``; same scale), and two
timelines over the whole flight: force magnitude (nominal, edited, edit
points, ±2σ band, and with a live refit the force ``|F(Θ̂)|`` of the
refitted gains) and the scale ``rho`` itself (GP mean, ±2σ, edits).

With a :class:`~lfh_casadi.editor.refit.BackgroundRefit` (``refit=``), every
change of the edits is sent to it (:meth:`AnnotateView.refresh`), a GUI
timer polls it every :data:`REFIT_POLL_MS` (:meth:`AnnotateView.poll_refit`)
and draws a result only if it belongs to the edits on screen; until then
the last curve is drawn faint and the line above the timeline says
``refitting``.

Every changing artist is *animated*: a change restores the cached static
background and redraws only those artists (blitting), so an edit on a
10^4-sample flight costs about 20 ms; the axis limits are fixed when the
window is built (what goes beyond is clipped and marked), so a full draw
(~0.3 s) happens only on the first show and on resize.  Changing text is
drawn by :class:`~lfh_casadi.editor.text.MonoText` from a glyph atlas
(matplotlib's ``Text`` costs ~0.2 ms a character).  See ``docs/annotate.md``
for the key bindings (also in :data:`HELP` and the window title).
"""

from __future__ import annotations

import logging
from typing import Callable

import matplotlib.pyplot as plt
import numpy as np
from matplotlib.patches import Polygon
from matplotlib.ticker import MaxNLocator
from matplotlib.widgets import Button, Slider

from lfh_casadi.editor.controls import EditorControls
from lfh_casadi.editor.model import RHO_MAX, AnnotationModel, FrameSource, frame_lookup
from lfh_casadi.editor.refit import BackgroundRefit, RefitFailure, RefitRequest, RefitResult
from lfh_casadi.editor.sink import ForceSink
from lfh_casadi.editor.text import MonoText

log = logging.getLogger(__name__)

#: one-line key help (window title, bottom of the window, docs/annotate.md)
HELP = ("←/→ step · shift+←/→ 10 steps · home/end · space play/pause · ↑/↓ ρ±0.1 at cursor · "
        "a add edit (ρ slider) · d/delete remove nearest edit · u undo delete · "
        "[ / ] r ÷/× 1.25 · b replay the force on the bus · s save · q quit · "
        "click timeline: seek, drag a ρ point: set it, right-click: remove nearest edit")

#: column headers of the info line (aligned with the values, monospace)
INFO_HEADER = (f"{'t [s]':>10}{'sample':>15}{'|F0| N':>9}{'|F| N':>9}{'GP ρ':>8}{'±2σ':>6}"
               f"{'edits':>7}{'refit N':>9}")
C_NOM, C_EDIT, C_EDITPT, C_CURSOR = "0.35", "tab:red", "tab:orange", "tab:blue"
C_REFIT = "tab:green"
#: alpha of the refit curve while it belongs to older edits (a refit is pending)
REFIT_STALE_ALPHA = 0.3
#: period [ms] of the timer that picks up finished refits
REFIT_POLL_MS = 20
#: longest refit line in the window [characters]
REFIT_TEXT_CHARS = 150
PLANES = (("xy", 0, 1), ("xz", 0, 2), ("yz", 1, 2))
#: the force planes span ± this times the largest nominal force
PLANE_HEADROOM = 1.5
#: an arrow longer than this fraction of its plane's half-width is shortened to it
ARROW_FIT = 0.92
#: the |F| timeline spans [0, this times the largest nominal force]
MAG_HEADROOM = 2.0
#: playback frames per second of the play timer
PLAY_FPS = 25


class Arrow:
    """A 2-D force arrow from the origin: one line with a rotated triangle at its tip.

    (A ``Line2D`` draws several times faster than a quiver, which matters
    when nine arrows are redrawn on every cursor step.)
    """

    def __init__(self, ax, color, alpha: float = 1.0) -> None:
        (self.line,) = ax.plot([0, 0], [0, 0], color=color, alpha=alpha, lw=2.2,
                               solid_capstyle="butt", markevery=[1], ms=9, animated=True)
        #: the arrow was shortened to fit in ``limit`` (drawn dashed)
        self.clipped = False

    def set(self, u: float, v: float, limit: float = np.inf) -> None:
        """Point the arrow at ``(u, v)`` [N]; past ``limit`` in x or y, shorten it and dash it.

        "Past" is beyond :data:`ARROW_FIT` of the limit, so the head is never cut off.
        """
        reach = max(abs(u), abs(v))
        fit = ARROW_FIT * limit   # the head stays inside the axes
        self.clipped = reach > fit
        if self.clipped:
            u, v = (fit / reach) * u, (fit / reach) * v
        self.line.set_linestyle((0, (2.5, 1.2)) if self.clipped else "-")
        self.line.set_data([0.0, u], [0.0, v])
        if u == 0.0 and v == 0.0:
            self.line.set_marker("")
        else:
            self.line.set_marker((3, 0, float(np.degrees(np.arctan2(v, u))) - 90.0))


class AnnotateView(EditorControls):
    """The editor window on a model.

    Parameters
    ----------
    model
        The editor state.
    frames
        FPV frame source (see :func:`~lfh_casadi.editor.model.frame_lookup`).
    title
        Name shown in the window title (e.g. the session file).
    fig
        A figure to draw into (default: a new pyplot figure without toolbar).
    sink
        Where ``b`` plays the edited force from the cursor on (a
        :class:`~lfh_casadi.editor.sink.ForceSink`, e.g. the command line's
        bus replay to the haptic device); None: ``b`` says replay is off.
    refit
        Live refit after every change of the edits (a
        :class:`~lfh_casadi.editor.refit.BackgroundRefit`, e.g. the command
        line's ``--refit VARIANT``); None: no refit curve.  The caller closes it.
    """

    def __init__(self, model: AnnotationModel, frames: FrameSource | None = None,
                 title: str = "", fig=None, sink: ForceSink | None = None,
                 refit: BackgroundRefit | None = None) -> None:
        self.model = model
        self.sink = sink
        self.refit = refit
        #: the refit result drawn (it may belong to older edits: see :meth:`refit_stale`)
        self.refit_result: RefitResult | None = None
        #: the last refit's error message, if it failed for the edits on screen
        self.refit_error: str | None = None
        self._refit_norm = np.zeros(0)
        self._refit_serial = 0                 # results drawn so far
        self._refit_asked: int | None = None   # model version last sent to the refit
        #: playback speed (the sink's, so the cursor follows the force on the device)
        self.speed = 1.0 if sink is None else float(sink.speed)
        self.frames: Callable[[float], np.ndarray | None] | None = frame_lookup(frames, model.t_now)
        self.playing = False
        self.status = ""
        self._play_t0 = (0.0, 0.0)   # (wall clock, flight time) when play started
        self._drag: str | None = None  # "seek" or "rho" while a mouse button is held
        self._syncing = False
        self._saving = False
        # _bgs[k]: the canvas under layer k (0: static background of a full
        # draw); _keys[k]: the state layer k was drawn for
        self._bgs: list = [None, None, None, None]
        self._keys: list = [None, None, None]
        self._frame_obj = None
        if fig is None:
            with plt.rc_context({"toolbar": "None"}):
                fig = plt.figure(figsize=(15, 9), dpi=100)
        self.fig = fig
        self.canvas = fig.canvas
        # widgets draw at construction; one full draw at the end is enough
        self.canvas.draw_idle = lambda *_a, **_k: None
        try:
            self._build()
        finally:
            del self.canvas.draw_idle
        manager = getattr(self.canvas, "manager", None)
        if manager is not None:
            # the editor owns the keys (matplotlib's defaults use s, q, left, right, ...)
            if getattr(manager, "key_press_handler_id", None) is not None:
                self.canvas.mpl_disconnect(manager.key_press_handler_id)
            manager.set_window_title(f"lfh annotate {title} — {HELP}")
        self._cids = [
            self.canvas.mpl_connect("draw_event", self._on_draw),
            self.canvas.mpl_connect("key_press_event", self.on_key),
            self.canvas.mpl_connect("button_press_event", self.on_press),
            self.canvas.mpl_connect("motion_notify_event", self.on_motion),
            self.canvas.mpl_connect("button_release_event", self.on_release),
        ]
        self.timer = self.canvas.new_timer(interval=int(1000 / PLAY_FPS))
        self.timer.add_callback(self.tick)
        self.refit_timer = None
        if refit is not None:
            self.refit_timer = self.canvas.new_timer(interval=REFIT_POLL_MS)
            self.refit_timer.add_callback(self._on_refit_timer)
            self.refit_timer.start()
        self.refresh()

    # ------------------------------------------------------------- layout

    def _build(self) -> None:
        m, fig = self.model, self.fig
        # animated artists in four layers, bottom to top: the status layer
        # (status line, play label) changes rarely, the refit layer (refit
        # curve and its line of gains) when a refit arrives or goes stale, the
        # edit layer with the edits (curves, band, points, rho and r sliders),
        # the cursor layer with the cursor (arrows, cursor lines, frame, info line)
        self._status_layer: list = []
        self._refit_layer: list = []
        self._edit_layer: list = []
        self._cursor_layer: list = []
        t = m.t
        # FPV panel
        self.ax_fpv = fig.add_axes([0.03, 0.555, 0.30, 0.345])
        self.ax_fpv.set_xticks([])
        self.ax_fpv.set_yticks([])
        self.ax_fpv.set_title("FPV camera", fontsize=10)
        self.fpv_image = None
        if self.frames is None:
            self.ax_fpv.set_facecolor("0.92")
            self.ax_fpv.text(0.5, 0.5, "no camera frames\nin this recording", ha="center",
                             va="center", color="0.4", transform=self.ax_fpv.transAxes)
        else:
            img = self.frames(m.t_now)
            self.fpv_image = self.ax_fpv.imshow(np.zeros((2, 2, 3)) if img is None else img,
                                                animated=True)
            self._frame_obj = img
            self._cursor_layer.append(self.fpv_image)
        # force planes: original (top row) and edited (bottom row), same scale
        self.ax_plane: list[list] = [[], []]
        self.arrows: list[list] = [[], []]   # [row][plane] Arrow or None (2-D session)
        self.ghost = []
        self.refit_arrows: list[Arrow] = []   # F(Θ̂) at the cursor in the edited row
        x0, y0, w, h, gap = 0.385, 0.555, 0.175, 0.17, 0.025
        for row, label in enumerate((r"original $F_0$", r"edited $\hat\rho\,F_0$")):
            for col, (name, _, j) in enumerate(PLANES):
                ax = fig.add_axes([x0 + col * (w + gap), y0 + (1 - row) * (h + 0.03), w, h])
                ax.set_aspect("equal", adjustable="box")
                ax.tick_params(labelsize=7, pad=1)
                ax.xaxis.set_major_locator(MaxNLocator(3))
                ax.yaxis.set_major_locator(MaxNLocator(3))
                ax.axhline(0, color="0.85", lw=0.8)
                ax.axvline(0, color="0.85", lw=0.8)
                if row == 0:
                    ax.set_title(f"{name} plane [N]", fontsize=9)
                if col == 0:
                    ax.set_ylabel(label, fontsize=9)
                self.ax_plane[row].append(ax)
                if j >= m.force0_n.shape[1]:
                    ax.text(0.5, 0.5, "2-D session", ha="center", va="center", color="0.5",
                            transform=ax.transAxes)
                    self.arrows[row].append(None)
                    continue
                if row == 1:  # the original, faint, under the edited arrow
                    g = Arrow(ax, C_NOM, alpha=0.3)
                    self.ghost.append(g)
                    self._cursor_layer.append(g.line)
                if row == 1 and self.refit is not None:   # the refit's force, under the wish
                    f = Arrow(ax, C_REFIT, alpha=0.8)
                    self.refit_arrows.append(f)
                    self._cursor_layer.append(f.line)
                q = Arrow(ax, C_NOM if row == 0 else C_EDIT)
                self.arrows[row].append(q)
                self._cursor_layer.append(q.line)
        # timelines
        self.ax_mag = fig.add_axes([0.055, 0.30, 0.925, 0.205])
        self.ax_rho = fig.add_axes([0.055, 0.175, 0.925, 0.11], sharex=self.ax_mag)
        ax = self.ax_mag
        ax.plot(t, m.norm0_n, color=C_NOM, lw=1.0, label=r"nominal $|F_0|$")
        self.band_mag = Polygon(np.zeros((1, 2)), closed=True, color=C_EDIT, alpha=0.13, lw=0,
                                animated=True, label=r"$\pm 2\sigma$")
        ax.add_patch(self.band_mag)
        (self.line_edit,) = ax.plot(t, m.norm0_n, color=C_EDIT, lw=1.3, animated=True,
                                    label=r"edited $\hat\rho\,|F_0|$")
        (self.line_refit,) = ax.plot(t, m.norm0_n, color=C_REFIT, lw=1.2, animated=True,
                                     label=(
                                         r"refit $|F(\hat\Theta)|$" if self.refit else None))
        # under the wish in a snapshot too (savefig draws by zorder, the window by layer)
        self.line_refit.set_zorder(self.line_edit.get_zorder() - 0.1)
        # the refit variant, its gains per group and the MSE, above the |F| timeline
        self.refit_text = MonoText(fig, 0.0, 1.03, "", 8, C_REFIT, va="baseline",
                                   transform=ax.transAxes)
        self.refit_text.set_animated(True)
        ax.add_artist(self.refit_text)
        self._refit_layer += [self.line_refit, self.refit_text]
        (self.pts_mag,) = ax.plot([], [], "o", color=C_EDITPT, mec="k", mew=0.6, ms=6,
                                  animated=True, label="edits")
        # edit points above the axis: a triangle on its top edge
        (self.pts_over,) = ax.plot([], [], "^", color=C_EDITPT, mec="k", mew=0.6, ms=7,
                                   animated=True, clip_on=False)
        self.cur_mag = ax.axvline(t[0], color=C_CURSOR, lw=1.0, animated=True)
        ax.set_ylabel("|F| [N]")
        ax.legend(loc="lower right", bbox_to_anchor=(1.0, 1.0), fontsize=8,
                  ncol=5 if self.refit else 4, frameon=False, borderaxespad=0.2)
        self.line_refit.set_visible(False)   # after the legend took its look
        ax.tick_params(labelbottom=False)
        ax.set_xlim(t[0], t[-1] if t[-1] > t[0] else t[0] + 1.0)
        ax = self.ax_rho
        ax.axhline(1.0, color="0.7", lw=0.8, ls="--")
        self.band_rho = Polygon(np.zeros((1, 2)), closed=True, color=C_CURSOR, alpha=0.15, lw=0,
                                animated=True)
        ax.add_patch(self.band_rho)
        (self.line_rho,) = ax.plot(t, np.ones(m.n), color=C_CURSOR, lw=1.2, animated=True)
        (self.pts_rho,) = ax.plot([], [], "o", color=C_EDITPT, mec="k", mew=0.6, ms=6,
                                  animated=True)
        self.cur_rho = ax.axvline(t[0], color=C_CURSOR, lw=1.0, animated=True)
        ax.set_ylabel("ρ")
        ax.set_xlabel("t [s]")
        self._edit_layer += [self.band_mag, self.line_edit, self.pts_mag, self.pts_over,
                             self.band_rho, self.line_rho, self.pts_rho]
        self._cursor_layer += [self.cur_mag, self.cur_rho]
        self.warn_text = MonoText(fig, 0.005, 0.96, "", 8, "tab:red", va="top",
                                  transform=ax.transAxes)
        self.warn_text.set_animated(True)
        ax.add_artist(self.warn_text)
        self._edit_layer.append(self.warn_text)
        # widgets
        lo, hi = m.length_scale_range
        self.s_time = Slider(fig.add_axes([0.10, 0.105, 0.50, 0.022]), "time [s]", float(t[0]),
                             float(max(t[-1], t[0] + 1e-9)), valinit=float(t[0]), valfmt="%.3f")
        self.s_rho = Slider(fig.add_axes([0.10, 0.075, 0.50, 0.022]), "ρ at cursor", 0.0, RHO_MAX,
                            valinit=m.rho_pending, valfmt="%.2f")
        self.s_r = Slider(fig.add_axes([0.10, 0.045, 0.50, 0.022]), "r [s] (log)",
                          float(np.log10(lo)), float(np.log10(hi)),
                          valinit=float(np.log10(m.length_scale)), valfmt="%.3f")
        # the time slider's value is in the info line (one text less per step);
        # the others' values are MonoText (a Text costs ~0.2 ms a character)
        self.val_text = {}
        for s, layer in ((self.s_time, self._cursor_layer), (self.s_rho, self._edit_layer),
                         (self.s_r, self._edit_layer)):
            s.drawon = False
            s.label.set_fontsize(9)
            s.valtext.set_visible(False)
            for a in (s.poly, getattr(s, "_handle", None)):
                if a is not None:
                    a.set_animated(True)
                    layer.append(a)
            if s is not self.s_time:
                v = MonoText(fig, 1.02, 0.5, "", 9, va="center", transform=s.ax.transAxes)
                v.set_animated(True)
                fig.add_artist(v)
                self.val_text[s] = v
                layer.append(v)
        self.s_time.on_changed(self._on_time_slider)
        self.s_rho.on_changed(self._on_rho_slider)
        self.s_r.on_changed(self._on_r_slider)
        self.buttons = {}
        names = (("play", "▶ play"), ("add", "add edit"), ("delete", "delete"),
                 ("undo", "undo"), ("save", "save"))
        for k, (key, label) in enumerate(names):
            b = Button(fig.add_axes([0.685 + k * 0.06, 0.085, 0.055, 0.045]), label,
                       color="0.88", hovercolor="0.88")  # no hover redraws
            b.drawon = False
            b.label.set_fontsize(9)
            self.buttons[key] = b
        self.buttons["play"].label.set_animated(True)
        self._status_layer.append(self.buttons["play"].label)
        self.buttons["play"].on_clicked(lambda _e: self.toggle_play())
        self.buttons["add"].on_clicked(lambda _e: self.add_edit())
        self.buttons["delete"].on_clicked(lambda _e: self.delete_nearest())
        self.buttons["undo"].on_clicked(lambda _e: self.undo_delete())
        self.buttons["save"].on_clicked(lambda _e: self.save())
        # text
        # static headers, dynamic values only (text is the costliest thing to blit)
        fig.add_artist(MonoText(fig, 0.03, 0.975, INFO_HEADER, 9, "0.45"))
        self.info = MonoText(fig, 0.03, 0.953, "", 9)
        self.info.set_animated(True)
        fig.add_artist(self.info)
        where = ("autosaved on every change" if m.autosave else "saved when s is pressed")
        fig.text(0.685, 0.058,
                 f"edits → {m.out} ({where})" if m.out else "no --out file: s cannot save",
                 fontsize=8, color="0.3")
        self._set_limits()
        self.status_text = MonoText(fig, 0.685, 0.036, "", 8, "0.15")
        self.status_text.set_animated(True)
        fig.add_artist(self.status_text)
        cut = HELP.index(" · click")   # two lines in the window
        fig.text(0.03, 0.006, HELP[:cut] + "\n" + HELP[cut + 3:], fontsize=7.5, color="0.35",
                 linespacing=1.3)
        self._cursor_layer.append(self.info)
        self._status_layer.append(self.status_text)

    # ------------------------------------------------------------ drawing

    def _set_limits(self) -> None:
        """Fix every axis's limits once, from the nominal force and the ρ range.

        They never change while editing, so no edit needs a full redraw
        (a full draw costs ~0.3 s on a 15x9 in window). The force planes span
        ±:data:`PLANE_HEADROOM` times the largest nominal force, the |F|
        timeline up to :data:`MAG_HEADROOM` times it, the ρ timeline the ρ
        slider's range [0, RHO_MAX]. What goes beyond is clipped at the edge
        and marked: an edited arrow dashed, an edit point as ▲ at the top.
        """
        m = self.model
        fnom = max(float(m.norm0_n.max(initial=0.0)), 1e-9)
        self.plane_lim = PLANE_HEADROOM * fnom
        for row in self.ax_plane:
            for ax in row:
                ax.set_xlim(-self.plane_lim, self.plane_lim)
                ax.set_ylim(-self.plane_lim, self.plane_lim)
        self.mag_top = MAG_HEADROOM * fnom
        self.ax_mag.set_ylim(0.0, self.mag_top)
        self.ax_rho.set_ylim(-0.04 * RHO_MAX, 1.04 * RHO_MAX)

    def _update_edit_layer(self) -> None:
        m = self.model
        t = m.t
        rho_hat = m.rho_hat()
        self.line_edit.set_ydata(rho_hat * m.norm0_n)
        self.line_rho.set_ydata(rho_hat)
        lo, hi = float(rho_hat.min()), float(rho_hat.max())
        self.warn_text.set_text(
            f"GP ρ overshoots to [{lo:.2f}, {hi:.2f}]: edits close together disagree at this r; "
            "reduce r ([) or delete one (d)" if lo < -0.05 or hi > RHO_MAX + 0.05 else "")
        idx, var = m.band()
        two_sigma = 2.0 * np.sqrt(var)
        tb = t[idx]
        lo_r, hi_r = rho_hat[idx] - two_sigma, rho_hat[idx] + two_sigma
        self.band_rho.set_xy(np.column_stack([np.r_[tb, tb[::-1]], np.r_[lo_r, hi_r[::-1]]]))
        nb = m.norm0_n[idx]
        self.band_mag.set_xy(np.column_stack([np.r_[tb, tb[::-1]],
                                              np.r_[np.maximum(lo_r, 0) * nb, (hi_r * nb)[::-1]]]))
        edits = np.array(m.edits).reshape(-1, 2)
        k = np.clip(np.searchsorted(t, edits[:, 0]), 0, m.n - 1)
        mag = edits[:, 1] * m.norm0_n[k]
        over = mag > self.mag_top
        self.pts_mag.set_data(edits[~over, 0], mag[~over])
        self.pts_over.set_data(edits[over, 0], np.full(int(over.sum()), self.mag_top))
        self.pts_rho.set_data(edits[:, 0], edits[:, 1])
        self.s_rho.set_val(m.rho_pending)
        self.s_r.set_val(float(np.log10(m.length_scale)))
        self.val_text[self.s_rho].set_text(f"{m.rho_pending:.2f}")
        self.val_text[self.s_r].set_text(f"{m.length_scale:.3g}")

    def _update_status_layer(self) -> None:
        m = self.model
        unsaved = "UNSAVED changes (s: save)  " if (m.dirty and not m.autosave) else ""
        self.status_text.set_text(unsaved + self.status)
        self.buttons["play"].label.set_text("❚❚ pause" if self.playing else "▶ play")

    def _update_cursor_layer(self) -> None:
        m = self.model
        i = m.index
        t = m.t
        rho_i = m.rho_hat()[i]
        for line in (self.cur_mag, self.cur_rho):
            line.set_xdata([t[i], t[i]])
        f0 = m.force0_n[i]
        fe = rho_i * f0
        for row, f in ((0, f0), (1, fe)):
            for col, (_, a, b) in enumerate(PLANES):
                q = self.arrows[row][col]
                if q is not None:
                    q.set(f[a], f[b], self.plane_lim)
        for g, (_, a, b) in zip(self.ghost, PLANES, strict=False):   # a 2-D session: xy only
            g.set(f0[a], f0[b])
        fr = (self.refit_result.force_n[i] if self.refit_result is not None
              and not self.refit_stale else np.zeros_like(f0))
        for q, (_, a, b) in zip(self.refit_arrows, PLANES, strict=False):
            q.set(fr[a], fr[b], self.plane_lim)
        if self.fpv_image is not None:
            img = self.frames(m.t_now)
            if img is not None and img is not self._frame_obj:
                self.fpv_image.set_data(img)
                self._frame_obj = img
        te = m.edit_time_at_cursor()
        mark = ("" if te is None else "edit" if abs(te - m.t_now) <= m.tolerance
                else f"edit at {te:.3f} s")
        r = self.refit_result
        fit = ("" if r is None else f"{self._refit_norm[i]:9.3f}" if not self.refit_stale
               else f"{'…':>9}")
        self.info.set_text(f"{m.t_now:10.3f}{i + 1:>7d}/{m.n:<7d}{m.norm0_n[i]:9.3f}"
                           f"{rho_i * m.norm0_n[i]:9.3f}{rho_i:8.2f}"
                           f"{2 * np.sqrt(m.sigma2_at(i)):6.2f}{m.m:7d}{fit}  {mark}")
        self.s_time.set_val(m.t_now)

    # -------------------------------------------------------------- refit

    @property
    def refit_stale(self) -> bool:
        """The refit drawn belongs to older edits (a newer refit is pending)."""
        r = self.refit_result
        return r is not None and r.version != self.model.version

    def _refit_summary(self) -> str:
        r, err = self.refit_result, self.refit_error
        if self.refit is None:
            return ""
        if err is not None:
            return f"refit {self.refit.variant} failed: {err}"
        if r is None:
            return f"refit {self.refit.variant}: fitting …"
        if not r.learned_groups and "note" in r.info:
            return f"refit {r.variant}: {r.info['note']} (the nominal gains)"
        learned = [g for g in r.group_names if g in r.learned_groups]
        gains = "  ".join(f"{g} k1={r.gains[g][0]:.3g} k2={r.gains[g][1]:.3g}" for g in learned)
        rest = len(r.group_names) - len(learned)
        text = (f"refit {r.variant} ({r.seconds:.2f} s): {gains or 'no learned group'}"
                + (f"  · {rest} other{'s' if rest > 1 else ''} at θ0" if rest and learned else "")
                + f"  · MSE {-r.mse_reduction_pct:+.0f} %")
        if self.refit_stale:
            text = "refitting … (faint: " + text + ")"
        return text if len(text) <= REFIT_TEXT_CHARS else text[: REFIT_TEXT_CHARS - 1] + "…"

    def _update_refit_layer(self) -> None:
        r = self.refit_result
        self.line_refit.set_visible(r is not None)
        if r is not None:
            self.line_refit.set_alpha(REFIT_STALE_ALPHA if self.refit_stale else 1.0)
        err = self.refit_error is not None
        self.refit_text.set_text(self._refit_summary())
        self.refit_text.set_color("tab:red" if err else C_REFIT)

    def show_refit(self, result: RefitResult) -> None:
        """Draw ``result`` (its force ``|F(Θ̂)|`` and gains); it may belong to older edits."""
        self.refit_result = result
        self.refit_error = None
        self._refit_serial += 1
        self._refit_norm = result.norm_n
        self.line_refit.set_ydata(self._refit_norm)
        self.refresh()

    def poll_refit(self) -> bool:
        """Pick up a finished refit (GUI timer); draw it if it is for the edits on screen.

        Returns True if something new was drawn.  A failure of the current
        edits is shown as a message; a result for older edits is dropped.
        """
        if self.refit is None:
            return False
        out = self.refit.take()
        if out is None or out.version != self.model.version:
            return False
        if isinstance(out, RefitFailure):
            self.refit_error = out.message
            self.refresh()
        else:
            self.show_refit(out)
        return True

    def _on_refit_timer(self) -> None:
        # returns None, never False: matplotlib drops a timer callback that returns False
        self.poll_refit()

    def _ask_refit(self) -> None:
        m = self.model
        if self.refit is None or m.version == self._refit_asked:
            return
        self._refit_asked = m.version
        self.refit_error = None
        self.refit.request(RefitRequest(m.version, m.annotations(), m.rho_hat().copy()))

    # ------------------------------------------------------------ layers

    def _layer_keys(self) -> list:
        m = self.model
        return [(self.status, self.playing, m.dirty and not m.autosave),
                (self._refit_serial, self.refit_stale, self.refit_error),
                (m.version, m.rho_pending)]

    @property
    def _layers(self) -> list:
        return [self._status_layer, self._refit_layer, self._edit_layer, self._cursor_layer]

    def _on_draw(self, event) -> None:
        # a full draw (first show, resize, new limits): cache the static
        # background and the canvas after each of the lower layers
        if (event is not None and event.canvas is not self.canvas) or self._saving:
            return
        for a in self._mono:  # glyphs for the renderer's dpi now, not at the first edit
            a.warm(self.fig.dpi)
        self._bgs[0] = self.canvas.copy_from_bbox(self.fig.bbox)
        keys = self._layer_keys()
        for k in range(len(keys)):
            self._draw(self._layers[k])
            self._bgs[k + 1] = self.canvas.copy_from_bbox(self.fig.bbox)
            self._keys[k] = keys[k]
        self._draw(self._cursor_layer)

    @property
    def _mono(self) -> list[MonoText]:
        return [a for layer in self._layers for a in layer if isinstance(a, MonoText)]

    def _draw(self, layer) -> None:
        for a in layer:
            self.fig.draw_artist(a)

    def refresh(self) -> None:
        """Redraw after a change.

        The lowest layer whose state changed is redrawn over the cached
        canvas below it, with every layer above; the cursor layer is redrawn
        always; then one blit.  New axis limits need a full draw.  A change of
        the edits is sent to the live refit, if there is one.
        """
        self._ask_refit()
        keys = self._layer_keys()
        n_keyed = len(keys)
        full = self._bgs[0] is None
        first = 0 if full else next((k for k in range(n_keyed) if keys[k] != self._keys[k]),
                                    n_keyed)
        self._syncing = True  # setting the widgets must not call back
        try:
            if first <= 0:
                self._update_status_layer()
            if first <= 1:
                self._update_refit_layer()
            if first <= 2:
                self._update_edit_layer()
            self._update_cursor_layer()
        finally:
            self._syncing = False
        if full:
            self.canvas.draw()
            return
        self.canvas.restore_region(self._bgs[first])
        for k in range(first, n_keyed):
            self._draw(self._layers[k])
            self._bgs[k + 1] = self.canvas.copy_from_bbox(self.fig.bbox)
            self._keys[k] = keys[k]
        self._draw(self._cursor_layer)
        self.canvas.blit(self.fig.bbox)

    def snapshot(self, path) -> None:
        """Save the window as an image (animated artists included)."""
        layers = [a for layer in self._layers for a in layer]
        for a in layers:
            a.set_animated(False)
        self._saving = True   # savefig's draw_event must not draw the layers a second time
        try:
            self.fig.savefig(path, dpi=self.fig.dpi)
        finally:
            self._saving = False
            for a in layers:
                a.set_animated(True)
            self._bgs[0] = None
            self.refresh()
