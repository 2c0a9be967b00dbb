"""The controller half of the ``lfh annotate`` window: keys, mouse, widgets, playback.

:class:`EditorControls` turns keys, clicks, drags and widget changes into
calls on the :class:`~lfh_casadi.editor.model.AnnotationModel` and asks the
view to redraw (:meth:`~lfh_casadi.editor.view.AnnotateView.refresh`); it
also runs playback (a timer at the sink's speed) and starts and stops the
force sink (:class:`~lfh_casadi.editor.sink.ForceSink`). It is a mixin of
:class:`~lfh_casadi.editor.view.AnnotateView`, which builds the widgets and
connects these handlers; it holds no state of its own beyond the view's.
"""

from __future__ import annotations

import logging
import time
from typing import TYPE_CHECKING

import matplotlib.pyplot as plt
import numpy as np
from matplotlib.backend_bases import KeyEvent, MouseEvent

from lfh_casadi.editor.model import LENGTH_SCALE_FACTOR, RHO_STEP, AnnotationModel
from lfh_casadi.editor.sink import ForceSink

if TYPE_CHECKING:
    from matplotlib.backend_bases import TimerBase

log = logging.getLogger(__name__)

#: keys that move the cursor (they stop playback)
_CURSOR_KEYS = ("left", "right", "shift+left", "shift+right", "home", "end")


class EditorControls:
    """Event handlers and actions of the editor window (mixed into the view).

    Expects of the class it is mixed into: ``model``, ``sink``, ``speed``,
    ``fig``, ``timer``, ``refit_timer`` (or None), the timeline axes ``ax_mag`` and ``ax_rho``, the
    editable ``status`` line, :meth:`refresh`, and the flags set up by the
    view (``playing``, ``_play_t0``, ``_drag``, ``_syncing``).
    """

    model: AnnotationModel
    sink: ForceSink | None
    speed: float
    timer: TimerBase
    refit_timer: TimerBase | None
    status: str
    playing: bool

    def delete_nearest(self, t: float | None = None) -> None:
        """Delete the edit nearest to ``t`` (default: the cursor)."""
        gone = self.model.delete_nearest(t)
        self.status = ("nothing to delete" if gone is None
                       else f"deleted edit t={gone[0]:.3f} s ρ={gone[1]:.2f} (u: undo)")
        self.refresh()

    def undo_delete(self) -> None:
        """Restore the last deleted edit."""
        back = self.model.undo_delete()
        self.status = ("nothing to undo" if back is None
                       else f"restored edit t={back[0]:.3f} s ρ={back[1]:.2f}")
        self.refresh()

    def add_edit(self) -> None:
        """Add an edit at the cursor with the ρ slider's value."""
        self.model.add_edit()
        self.status = f"edit at t={self.model.t_now:.3f} s ρ={self.model.rho_pending:.2f}"
        self.refresh()

    def save(self) -> None:
        """Save the edits to the model's ``out`` file."""
        try:
            path = self.model.save()
            self.status = f"saved {self.model.m} edits to {path}"
        except Exception as exc:  # shown in the window, the editor keeps running
            log.error("save failed: %s", exc)
            self.status = f"save failed: {exc}"
        self.refresh()

    def toggle_play(self) -> None:
        """Start or stop playback at real time."""
        self.playing = not self.playing
        if self.playing:
            if self.model.index >= self.model.n - 1:
                self.model.set_index(0)
            self._play_t0 = (time.perf_counter(), self.model.t_now)
            self.timer.start()
        else:
            self.timer.stop()
            self._stop_replay()
        self.refresh()

    def toggle_replay(self) -> None:
        """Play the edited force from the cursor through the sink (with playback), or stop it."""
        r = self.sink
        if r is None:
            self.status = "no --replay ENDPOINT: b does nothing"
        elif r.running:
            self._stop_replay()
            self.status = "replay stopped (zero force sent)"
            if self.playing:
                self.toggle_play()
                return
        else:
            m = self.model
            if m.index >= m.n - 1:
                m.set_index(0)
            i = m.index
            rho = m.rho_hat()[i:]
            r.start(m.t[i:], rho[:, None] * m.force0_n[i:], rho_hat=rho, force0_n=m.force0_n[i:])
            self.status = (f"replaying the edited force on {r.target} from t={m.t_now:.3f} s "
                           "(b or space: stop)")
            if not self.playing:
                self.toggle_play()
                return
        self.refresh()

    def _stop_replay(self) -> None:
        if self.sink is not None and self.sink.running:
            self.sink.stop()

    def tick(self, elapsed: float | None = None) -> None:
        """Advance playback (timer callback); ``elapsed`` [s] of flight time overrides the clock."""
        if not self.playing:
            return
        wall0, t0 = self._play_t0
        dt = (time.perf_counter() - wall0) * self.speed if elapsed is None else elapsed
        self.model.seek(t0 + dt)
        if self.model.index >= self.model.n - 1:
            self.playing = False
            self.timer.stop()
        self.refresh()

    def on_key(self, event: KeyEvent) -> None:
        """Key bindings (see :data:`HELP`)."""
        m = self.model
        key = event.key
        actions = {
            "left": lambda: m.step(-1), "right": lambda: m.step(1),
            "shift+left": lambda: m.step(-10), "shift+right": lambda: m.step(10),
            "home": lambda: m.set_index(0), "end": lambda: m.set_index(m.n - 1),
            "up": lambda: m.nudge_rho(RHO_STEP), "down": lambda: m.nudge_rho(-RHO_STEP),
            "shift+up": lambda: m.nudge_rho(RHO_STEP), "shift+down": lambda: m.nudge_rho(-RHO_STEP),
            "[": lambda: m.scale_length_scale(1.0 / LENGTH_SCALE_FACTOR),
            "]": lambda: m.scale_length_scale(LENGTH_SCALE_FACTOR),
        }
        if key in actions:
            if self.playing and key in _CURSOR_KEYS:
                self.toggle_play()
            actions[key]()
            self.refresh()
        elif key in ("a", "A"):
            self.add_edit()
        elif key in ("d", "delete", "backspace"):
            self.delete_nearest()
        elif key in ("u", "ctrl+z"):
            self.undo_delete()
        elif key == " ":
            self.toggle_play()
        elif key == "b":
            self.toggle_replay()
        elif key in ("s", "ctrl+s"):
            self.save()
        elif key in ("q", "escape"):
            self.close()

    def close(self) -> None:
        """Close the window (edits were autosaved if enabled)."""
        self.timer.stop()
        if self.refit_timer is not None:
            self.refit_timer.stop()
        self._stop_replay()
        if self.model.dirty and not self.model.autosave:
            log.warning("quitting with %d unsaved change(s)", self.model.version)
        plt.close(self.fig)

    def _timeline_axes(self, event: MouseEvent) -> bool:
        return event.inaxes in (self.ax_mag, self.ax_rho) and event.xdata is not None

    def on_press(self, event: MouseEvent) -> None:
        """Click on a timeline: seek; drag a point on the ρ timeline: set that edit's ρ."""
        if not self._timeline_axes(event):
            return
        m = self.model
        if event.button == 3:
            self.delete_nearest(event.xdata)
            return
        if event.button != 1:
            return
        if event.inaxes is self.ax_rho and m.m:
            # grab an edit point within 8 px
            xy = self.ax_rho.transData.transform(np.array(m.edits))
            dist = np.hypot(xy[:, 0] - event.x, xy[:, 1] - event.y)
            k = int(np.argmin(dist))
            if dist[k] <= 8.0:
                m.seek(m.edits[k][0])
                self._drag = "rho"
                m.set_rho(event.ydata)
                self.refresh()
                return
        self._drag = "seek"
        m.seek(event.xdata)
        self.refresh()

    def on_motion(self, event: MouseEvent) -> None:
        """Drag: keep seeking, or keep setting the grabbed edit's ρ."""
        if (self._drag is None or event.inaxes not in (self.ax_mag, self.ax_rho)
                or event.xdata is None):
            return
        if self._drag == "seek":
            if self.model.seek(event.xdata):
                self.refresh()
        elif self._drag == "rho" and event.inaxes is self.ax_rho:
            if self.model.set_rho(event.ydata):
                self.refresh()

    def on_release(self, _event: MouseEvent) -> None:
        """End a drag."""
        self._drag = None

    def _on_time_slider(self, val: float) -> None:
        if not self._syncing and self.model.seek(val):
            self.refresh()

    def _on_rho_slider(self, val: float) -> None:
        if not self._syncing:
            self.model.set_rho(val)
            self.refresh()

    def _on_r_slider(self, val: float) -> None:
        if not self._syncing:
            self.model.set_length_scale(10.0 ** val)
            self.refresh()
