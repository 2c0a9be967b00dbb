"""Redraw time of the preference editor per edit on a 10^4-sample flight.

Builds the ``lfh annotate`` window (Agg canvas by default; ``--backend
TkAgg`` under a display, e.g. ``xvfb-run``, includes the blit to the
window), then sends the same synthetic key events a user would (move the
cursor, ↑ to create an edit, ↑ again to change it, ``[``/``]`` for ``r``,
``d`` to delete; half the edits at 2.5 to 5 times the force, past the
axes) and times each event end to end: model update (incremental GP),
autosave, artist updates and the blitted redraw.  The table gives the
median, p95 and the worst event; an event that needed a full redraw
(``canvas.draw()``, timed separately for comparison) is counted.

Then the live refit (``lfh annotate --refit VARIANT``), on the session's own
edits: a GUI-like loop sends, at a human pace, a click on the timeline and
an edit (↑/↓ on an edit), then for 0.8 s cursor keys and a mouse drag every
50 ms, and polls the refit as often as the window's timer does.  It
reports, with the refit off, in a child process (what ``lfh annotate``
does) and in a thread of the editor's process, the refit latency (the edit
event's scheduled time to the end of the poll that drew the refit curve)
and the latency of the key and mouse events (scheduled time to handled:
waiting for the GIL included).  Last, the live refit's MSE reduction
against a refit on every informative sample.
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path

import matplotlib
import numpy as np

from lfh_casadi.session import model as session_mod
from lfh_casadi.session.model import Annotations

#: refit modes of the paced part: off, child process, thread
MODES = ("off", "process", "thread")


def load_session(path: Path | None, n: int) -> session_mod.Session:
    """Return the session at ``path``, or a seeded synthetic one cached in the temp folder."""
    if path is not None:
        return session_mod.load(path)
    cache = Path(tempfile.gettempdir()) / f"lfh-bench-annotate-{n}.lfhs"
    if not cache.exists():
        from lfh_casadi.scripted.synthetic import make_session

        print(f"generating a {n}-sample session (cached in {cache}) ...", flush=True)
        s, _ = make_session(n, seed=0)
        session_mod.save(s, cache)
    return session_mod.load(cache)


def stats(a) -> str:
    """``median p95 max`` [ms] of seconds ``a``."""
    a = np.asarray(a, dtype=float) * 1e3
    if a.size == 0:
        return f"{'-':>7} {'-':>7} {'-':>7}"
    return f"{np.median(a):7.1f} {np.percentile(a, 95):7.1f} {a.max():7.1f}"


class Paced:
    """One editor window of the live-refit part, in one refit mode (see the module docstring)."""

    def __init__(self, session, mode: str, variant: str, samples: int | None) -> None:
        from lfh_casadi.cli.annotate import LiveRefit, open_refit
        from lfh_casadi.editor.model import AnnotationModel
        from lfh_casadi.editor.refit import BackgroundRefit
        from lfh_casadi.editor.view import AnnotateView

        self.mode = mode
        self.model = AnnotationModel.from_session(session,
                                                  out=Path(tempfile.mkdtemp()) / "bench.toml")
        self.refit = None
        t_open = time.perf_counter()
        if mode == "process":
            self.refit = open_refit(session, variant, samples)
        elif mode == "thread":
            self.refit = BackgroundRefit(LiveRefit(session, variant, samples), variant)
        self.view = AnnotateView(self.model, title=f"bench {mode}", refit=self.refit)
        self.out: dict = {"refit": [], "key": [], "mouse": [], "edit": [], "compute": [],
                          "missed": 0, "unchanged": 0}
        if self.refit is not None:   # the first refit: process start, imports, NLP build
            if not self.refit.wait(120):
                raise RuntimeError("the first refit did not finish in 120 s")
            self.view.poll_refit()
            self.out["first"] = time.perf_counter() - t_open
            if self.view.refit_error:
                raise RuntimeError(self.view.refit_error)

    def _mouse(self, kind: str, t: float) -> None:
        from matplotlib.backend_bases import MouseEvent

        px, py = self.view.ax_mag.transData.transform((t, 0.1))
        c = self.view.canvas
        c.callbacks.process(kind, MouseEvent(kind, c, px, py, button=1))

    def _key(self, k: str) -> None:
        from matplotlib.backend_bases import KeyEvent

        c = self.view.canvas
        c.callbacks.process("key_press_event", KeyEvent("key_press_event", c, k))

    def trial(self, te: float, nudge: str, arrows: list[str]) -> None:
        """Click at ``te``, ``nudge`` the edit there, then keys and a drag for 0.8 s; poll."""
        from lfh_casadi.editor.view import REFIT_POLL_MS

        out, view, poll_s = self.out, self.view, REFIT_POLL_MS / 1e3
        t0 = time.perf_counter() + 0.2
        sched = [(t0 - 0.15, "mouse", lambda: self._mouse("button_press_event", te)),
                 (t0 - 0.12, "untimed", lambda: self._mouse("button_release_event", 0.0)),
                 (t0, "edit", lambda: self._key(nudge)),
                 (t0 + 0.05, "mouse", lambda: self._mouse("button_press_event", te + 0.2))]
        for k in range(2, 16):
            at = t0 + 0.05 * k
            if k % 2:
                arrow = arrows[(k // 2) % len(arrows)]
                sched.append((at, "key", lambda a=arrow: self._key(a)))
            else:
                sched.append((at, "mouse", lambda t=te + 0.2 + 0.01 * k:
                              self._mouse("motion_notify_event", t)))
        sched.append((t0 + 0.79, "untimed", lambda: self._mouse("button_release_event", 0.0)))
        sched += [(t0 + poll_s * j, "poll", None) for j in range(1, int(1.0 / poll_s) + 1)]
        sched.sort(key=lambda e: e[0])
        seen = self.refit is None
        version = self.model.version
        for at, kind, fn in sched:
            wait = at - time.perf_counter()
            if wait > 0:
                time.sleep(wait)
            if kind == "poll":
                if not seen and view.poll_refit():
                    out["refit"].append(time.perf_counter() - t0)
                    out["compute"].append(view.refit_result.seconds)
                    seen = True
                continue
            fn()
            if kind != "untimed":
                out[kind].append(time.perf_counter() - at)
        if self.model.version == version:   # ρ was at its bound: nothing to refit
            out["unchanged"] += 1
        elif not seen:   # not within the trial's second: wait for it (counted, not timed)
            out["missed"] += 1
            self.refit.wait(30)
            view.poll_refit()

    def close(self) -> dict:
        """Close the window and the refit; return the timings."""
        import matplotlib.pyplot as plt

        if self.refit is not None:
            self.out["dropped"] = self.refit.dropped
            self.out["annotations"] = self.model.annotations()
            self.out["result"] = self.view.refit_result
            self.refit.close()
        plt.close(self.view.fig)
        return self.out


def main() -> None:
    """Run the benchmark and print median and max per kind of event."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--session", type=Path, default=None, help="session file (default: synthetic)")
    ap.add_argument("--samples", type=int, default=10_000, help="samples of the synthetic session")
    ap.add_argument("--edits", type=int, default=100, help="edits to create")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--backend", default="Agg", help="matplotlib backend (TkAgg needs a display)")
    ap.add_argument("--refit", default="topk", metavar="VARIANT|off",
                    help="variant of the live-refit part (off: skip it)")
    ap.add_argument("--refit-samples", type=int, default=None,
                    help="lfh annotate --refit-samples (default: its default)")
    ap.add_argument("--modes", nargs="+", default=list(MODES), choices=MODES,
                    help="refit modes of the paced part")
    ap.add_argument("--trials", type=int, default=12, help="edits of the paced part per mode")
    args = ap.parse_args()
    matplotlib.use(args.backend)
    import matplotlib.pyplot as plt
    from matplotlib.backend_bases import KeyEvent

    from lfh_casadi.editor.model import AnnotationModel
    from lfh_casadi.editor.view import AnnotateView

    session = load_session(args.session, args.samples)
    model = AnnotationModel.from_session(session, annotations=Annotations(np.zeros(0), np.zeros(0)),
                                         out=Path(tempfile.mkdtemp()) / "bench.toml")
    view = AnnotateView(model, title="bench")
    if args.backend.lower() != "agg":
        plt.show(block=False)
        plt.pause(0.5)   # mapped and drawn once
    full_draws = [0]
    view.canvas.mpl_connect("draw_event", lambda _e: full_draws.__setitem__(0, full_draws[0] + 1))
    rng = np.random.default_rng(args.seed)
    load0 = os.getloadavg()[0]
    actions = ("step", "new edit", "change rho", "r", "delete")
    times: dict[str, list[float]] = {k: [] for k in actions}
    cpu: dict[str, list[float]] = {k: [] for k in times}
    full_in: dict[str, list[bool]] = {k: [] for k in times}

    def send(kind: str, key: str) -> None:
        before = full_draws[0]
        ev = KeyEvent("key_press_event", view.canvas, key)
        t0, c0 = time.perf_counter(), time.process_time()
        view.canvas.callbacks.process("key_press_event", ev)
        times[kind].append(time.perf_counter() - t0)
        cpu[kind].append(time.process_time() - c0)
        full_in[kind].append(full_draws[0] != before)

    targets = np.sort(rng.choice(model.n, size=args.edits, replace=False))
    for k, i in enumerate(targets):
        model.set_index(int(i) - 1)
        send("step", "right")
        if k % 2:   # from 2.5 to 5 times the nominal force: past the force axes
            view.s_rho.set_val(float(rng.uniform(2.5, 5.0)))
            view.refresh()
        send("new edit", "a" if k % 2 else rng.choice(["up", "down"]))
        send("change rho", "up")
    for key in ["]", "]", "[", "[", "[", "]"]:
        send("r", key)
    for i in rng.choice(targets, size=20, replace=False):
        model.set_index(int(i))
        send("delete", "d")
    full = []
    for _ in range(5):
        t0 = time.perf_counter()
        view.canvas.draw()
        full.append(time.perf_counter() - t0)
    plt.close(view.fig)

    print(f"session: {model.n} samples, {args.edits} edits created, final {model.m} edits, "
          f"r = {model.length_scale:.3g} s; autosave on every change; load average "
          f"{load0:.2f} (start) / {os.getloadavg()[0]:.2f} (end) on {os.cpu_count()} CPUs")
    print(f"wall-clock ms per key event (model + GP + autosave + blitted {args.backend} redraw); "
          "max = the worst event; cpu = this process's CPU time (less sensitive to other load "
          "on the machine)")
    print(f"{'event':<12} {'count':>5} {'median':>8} {'p95':>8} {'max':>8} {'full draws':>11} "
          f"{'cpu median':>11} {'cpu max':>8}")
    edit_kinds = ("new edit", "change rho", "r", "delete")

    def row(name: str, ts: np.ndarray, cs: np.ndarray, full_mask: np.ndarray) -> None:
        print(f"{name:<12} {ts.size:5d} {np.median(ts):8.1f} {np.percentile(ts, 95):8.1f} "
              f"{ts.max():8.1f} {int(full_mask.sum()):11d} {np.median(cs):11.1f} {cs.max():8.1f}")

    for kind in times:
        row(kind, np.array(times[kind]) * 1e3, np.array(cpu[kind]) * 1e3,
            np.array(full_in[kind], dtype=bool))
    row("all edits", np.concatenate([np.array(times[k]) for k in edit_kinds]) * 1e3,
        np.concatenate([np.array(cpu[k]) for k in edit_kinds]) * 1e3,
        np.concatenate([np.array(full_in[k], dtype=bool) for k in edit_kinds]))
    f = np.array(full) * 1e3
    print(f"full canvas.draw() for comparison: median {np.median(f):.1f} ms, max {f.max():.1f} ms")
    worst = max(max(times[k]) for k in edit_kinds) * 1e3
    print(f"worst edit event: {worst:.1f} ms ({'under' if worst < 100 else 'OVER'} 100 ms)")
    if args.refit != "off":
        live_refit(args, session)


def live_refit(args: argparse.Namespace, session: session_mod.Session) -> None:
    """Run the paced live-refit part: a table per refit mode, then the refit's quality."""
    from lfh_casadi.editor.refit import DEBOUNCE_S
    from lfh_casadi.fit.refit import DEFAULT_MAX_SAMPLES, SessionRefit

    load0 = os.getloadavg()[0]
    runs = [Paced(session, mode, args.refit, args.refit_samples) for mode in args.modes]
    rng = np.random.default_rng(args.seed)
    edits_t = np.array(session.annotations.t)
    for k in range(args.trials):   # the modes take turns, so the machine's load hits them alike
        te, nudge = float(rng.choice(edits_t)), str(rng.choice(["up", "down"]))
        arrows = [str(a) for a in rng.choice(["right", "left"], size=7)]
        for run in runs[k % len(runs):] + runs[: k % len(runs)]:
            run.trial(te, nudge, arrows)
    res = {run.mode: run.close() for run in runs}
    samples = DEFAULT_MAX_SAMPLES if args.refit_samples is None else args.refit_samples
    print(f"\nlive refit of {args.refit} on the session's own {session.annotations.m} edits "
          f"(fit on at most {samples or 'all'} informative samples, debounce {DEBOUNCE_S} s), "
          f"{args.trials} paced edits per mode (the modes take turns), a key or mouse event "
          f"every 50 ms after each; load average {load0:.2f} (start) / "
          f"{os.getloadavg()[0]:.2f} (end)")
    print(f"{'mode':<8} {'ms from the scheduled time':<34} {'count':>5} {'median':>7} "
          f"{'p95':>7} {'max':>7}")
    rows = (("refit", "edit -> refit curve drawn"), ("compute", "refit compute (in the refitter)"),
            ("key", "key event (← →) after the edit"), ("mouse", "mouse event (click, drag)"),
            ("edit", "edit event (↑ ↓ on an edit)"))
    for mode, r in res.items():
        for k, label in rows:
            if r[k]:
                print(f"{mode:<8} {label:<34} {len(r[k]):5d} {stats(r[k])}")
        if mode != "off":
            print(f"{mode:<8} {'late (> 1 s), stale dropped, no-ops':<34} {r['missed']:5d} "
                  f"{r.get('dropped', 0):7d} {r['unchanged']:7d}")
            print(f"{mode:<8} {'open -> first refit drawn [s]':<34} {1:5d} {r['first']:7.2f}")
    print("late: refits not drawn within 1 s of their edit; no-ops: edits at a bound of ρ "
          "(nothing to refit); first refit: process start, imports, NLP build")
    for mode, r in res.items():
        if mode == "off" or r.get("result") is None:
            continue
        full = SessionRefit(session, args.refit, max_samples=0)(r["annotations"])
        live = r["result"]
        print(f"{mode}: last live refit: MSE reduction {live.mse_reduction_pct:.1f} % "
              f"(fitted on {live.info.get('n_fitted')} of {live.info.get('n_informative')} "
              f"informative samples); refit on all of them: {full.mse_reduction_pct:.1f} % in "
              f"{full.seconds:.2f} s; gains differ by at most "
              f"{np.max(np.abs(live.theta - full.theta)):.3g}")
        break


if __name__ == "__main__":
    main()
