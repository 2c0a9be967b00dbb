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


def main() -> None:
    """Run the benchmark and print median and max per kind of event."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--session", type=Path, default=None, help="session file (default: synthetic)")
    ap.add_argument("--samples", type=int, default=10_000, help="samples of the synthetic session")
    ap.add_argument("--edits", type=int, default=100, help="edits to create")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--backend", default="Agg", help="matplotlib backend (TkAgg needs a display)")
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


if __name__ == "__main__":
    main()
