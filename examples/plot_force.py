"""Subscribe to a rig's haptic force and samples and plot them live.

Keys: ``lfh/<robot>/force`` (``geometry_msgs/msg/WrenchStamped``, the force
F [N] in ``wrench.force``) and ``lfh/<robot>/sample`` (``lfh_msgs/msg/Sample``,
one haptic-loop step: the rows the QP used, the gains, ``force_n``, the QP
status), both at the loop's rate (1 kHz). Upper plot: the force components
and |F| over the last ``--window`` seconds; lower plot: the smallest barrier
value ``h`` of the rows the QP used and how many rows it used.

The Zenoh callbacks only queue the payloads; the main thread decodes them
with rosbags and redraws at ``--fps``. ``--headless --seconds N --out
FILE.csv`` collects for N seconds without a window and writes one CSV row
per message (``key, stamp_ns, fx, fy, fz, n_rows, h_min, status, seq``; the
last four empty on force rows); ``--png FILE`` also saves the figure.

Run (a rig running, e.g. ``lfh up``)::

    python examples/plot_force.py
    python examples/plot_force.py --headless --seconds 5 --out force.csv
"""

from __future__ import annotations

import argparse
import collections
import csv
import sys
import threading
import time
from pathlib import Path
from typing import Any

import common
import numpy as np

CSV_FIELDS = ("key", "stamp_ns", "fx", "fy", "fz", "n_rows", "h_min", "status", "seq")


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    """Parse the command line."""
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    common.add_bus_arguments(p)
    p.add_argument("--window", type=float, default=10.0,
                   help="seconds of history shown (default 10)")
    p.add_argument("--fps", type=float, default=10.0, help="redraws per second (default 10)")
    p.add_argument("--seconds", type=float, default=0.0,
                   help="stop after this many seconds (default: until the window is closed "
                        "or Ctrl-C; required with --headless)")
    p.add_argument("--headless", action="store_true", help="no window (with --seconds)")
    p.add_argument("--out", type=Path, help="write every decoded message to this CSV file")
    p.add_argument("--png", type=Path, help="save the final figure to this PNG file")
    p.add_argument("--wait", type=float, default=10.0,
                   help="fail if no force arrives within this many seconds (default 10)")
    args = p.parse_args(argv)
    if args.headless and args.seconds <= 0:
        p.error("--headless needs --seconds N (N > 0)")
    if args.window <= 0 or args.fps <= 0:
        p.error("--window and --fps must be > 0")
    return args


class Collector:
    """The payloads of the two keys, queued by the Zenoh callbacks, decoded on demand."""

    def __init__(self, store: Any, robot: str) -> None:
        self.store = store
        self.force_key = common.key(robot, "force")
        self.sample_key = common.key(robot, "sample")
        self._lock = threading.Lock()
        self._raw: collections.deque[tuple[str, bytes]] = collections.deque(maxlen=200_000)
        self.rows: list[dict[str, Any]] = []
        self.errors = 0
        self.last_error: Exception | None = None
        #: force messages decoded so far
        self.n_force = 0

    def on_sample(self, sample: Any) -> None:
        """Zenoh callback: queue the payload (decoding happens in the main thread)."""
        with self._lock:
            self._raw.append((str(sample.key_expr), sample.payload.to_bytes()))

    def drain(self) -> int:
        """Decode what arrived since the last call; how many messages were decoded."""
        with self._lock:
            raw, self._raw = self._raw, collections.deque(maxlen=self._raw.maxlen)
        n = 0
        for k, data in raw:
            try:
                row = self._decode(k, data)
            except Exception as exc:  # noqa: BLE001 - a bad payload is counted, not fatal
                self.errors += 1
                self.last_error = exc
                continue
            self.rows.append(row)
            self.n_force += row["key"] == "force"
            n += 1
        return n

    def trim(self, window_s: float) -> None:
        """Forget the rows older than ``window_s`` before the newest one (bounded memory)."""
        if self.rows:
            t_min = self.rows[-1]["stamp_ns"] - int(window_s * 1e9)
            i = 0
            while i < len(self.rows) and self.rows[i]["stamp_ns"] < t_min:
                i += 1
            if i:
                del self.rows[:i]

    def _decode(self, k: str, data: bytes) -> dict[str, Any]:
        if k == self.force_key:
            msg = self.store.deserialize_cdr(data, "geometry_msgs/msg/WrenchStamped")
            f = msg.wrench.force
            return {"key": "force", "stamp_ns": stamp_ns(msg.header), "fx": f.x, "fy": f.y,
                    "fz": f.z}
        msg = self.store.deserialize_cdr(data, "lfh_msgs/msg/Sample")
        f = np.zeros(3)
        f[:len(msg.force_n)] = msg.force_n
        h = np.asarray(msg.constraints.h)
        return {"key": "sample", "stamp_ns": stamp_ns(msg.header), "fx": f[0], "fy": f[1],
                "fz": f[2], "n_rows": len(h), "h_min": float(h.min()) if len(h) else "",
                "status": int(msg.status), "seq": int(msg.seq)}


def stamp_ns(header: Any) -> int:
    """Return ``header.stamp`` in integer nanoseconds."""
    return int(header.stamp.sec) * 1_000_000_000 + int(header.stamp.nanosec)


class Plot:
    """The two-axes figure: force components and |F|; the rows' smallest h and their count."""

    def __init__(self, interactive: bool) -> None:
        import matplotlib

        if not interactive:
            matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        self.plt = plt
        if interactive:
            plt.ion()
        self.fig, (self.ax_f, self.ax_h) = plt.subplots(2, 1, sharex=True, figsize=(9, 6))
        self.lines_f = [self.ax_f.plot([], [], label=n, lw=1)[0]
                        for n in ("Fx", "Fy", "Fz", "|F|")]
        self.ax_f.set_ylabel("force [N]")
        self.ax_f.legend(loc="upper left")
        self.line_h, = self.ax_h.plot([], [], color="C4", lw=1, label="min h")
        self.ax_h.set_ylabel("min h of the rows [m]")
        self.ax_n = self.ax_h.twinx()
        self.line_n, = self.ax_n.step([], [], color="C5", lw=1, where="post", label="rows")
        self.ax_n.set_ylabel("rows in the QP")
        self.ax_h.set_xlabel("time [s]")
        self.closed = False
        self.fig.canvas.mpl_connect("close_event", self._on_close)
        self.t0: int | None = None

    def _on_close(self, _event: Any) -> None:
        self.closed = True

    def update(self, rows: list[dict[str, Any]], window_s: float) -> None:
        """Show the last ``window_s`` seconds of ``rows``."""
        if not rows:
            return
        if self.t0 is None:
            self.t0 = rows[0]["stamp_ns"]
        t_end = (rows[-1]["stamp_ns"] - self.t0) * 1e-9
        recent = []
        for r in reversed(rows):
            t = (r["stamp_ns"] - self.t0) * 1e-9
            if t < t_end - window_s:
                break
            recent.append((t, r))
        recent.reverse()
        force = [(t, r) for t, r in recent if r["key"] == "force"]
        samples = [(t, r) for t, r in recent if r["key"] == "sample"]
        if force:
            t = np.array([x[0] for x in force])
            f = np.array([[r["fx"], r["fy"], r["fz"]] for _, r in force])
            for i, line in enumerate(self.lines_f[:3]):
                line.set_data(t, f[:, i])
            self.lines_f[3].set_data(t, np.linalg.norm(f, axis=1))
        if samples:
            t = np.array([x[0] for x in samples])
            h = np.array([np.nan if r["h_min"] == "" else r["h_min"] for _, r in samples])
            self.line_h.set_data(t, h)
            self.line_n.set_data(t, [r["n_rows"] for _, r in samples])
        for ax in (self.ax_f, self.ax_h, self.ax_n):
            ax.relim()
            ax.autoscale_view()
        self.ax_f.set_xlim(max(0.0, t_end - window_s), max(t_end, 1e-3))
        self.fig.canvas.draw_idle()

    def pause(self, seconds: float) -> None:
        """Let the window process events for ``seconds``."""
        self.plt.pause(seconds)

    def save(self, path: Path) -> None:
        """Write the figure to ``path``."""
        self.fig.savefig(path, dpi=100)


def write_csv(path: Path, rows: list[dict[str, Any]]) -> None:
    """Write the decoded rows to ``path`` (columns :data:`CSV_FIELDS`)."""
    with open(path, "w", newline="") as fh:
        w = csv.DictWriter(fh, CSV_FIELDS, restval="")
        w.writeheader()
        w.writerows(rows)


def main(argv: list[str] | None = None) -> int:
    """Plot (or collect, ``--headless``) the force and samples of a running rig."""
    args = parse_args(argv)

    def body() -> int:
        store = common.load_typestore(args.msg_dir)
        col = Collector(store, args.robot)
        plot = None if args.headless and args.png is None else Plot(not args.headless)
        with common.open_session(args.connect) as session:
            subs = [session.declare_subscriber(k, col.on_sample)
                    for k in (col.force_key, col.sample_key)]
            print(f"listening on {col.force_key} and {col.sample_key} ({args.connect})",
                  file=sys.stderr, flush=True)
            t_start = time.monotonic()
            period = 1.0 / args.fps
            try:
                while True:
                    col.drain()
                    if args.out is None:
                        col.trim(args.window)
                    now = time.monotonic()
                    if not col.n_force and now - t_start > args.wait:
                        raise common.nothing_heard("force", args.robot, args.connect, args.wait)
                    if args.seconds and now - t_start >= args.seconds:
                        break
                    if plot is not None and not args.headless:
                        plot.update(col.rows, args.window)
                        plot.pause(period)
                        if plot.closed:
                            break
                    else:
                        time.sleep(period)
            except KeyboardInterrupt:  # Ctrl-C: stop and write what arrived
                pass
            for s in subs:
                s.undeclare()
        col.drain()
        n_sample = sum(r["key"] == "sample" for r in col.rows)
        print(f"{col.n_force} force and {n_sample} sample messages decoded "
              f"({col.errors} undecodable)", file=sys.stderr)
        if col.errors:
            problem = common.not_decodable("sample", args.robot, col.errors, col.last_error)
            if not n_sample:
                raise problem
            print(f"warning: {problem}", file=sys.stderr)
        if args.out is not None:
            write_csv(args.out, col.rows)
        if plot is not None and args.png is not None:
            plot.update(col.rows, args.window)
            plot.save(args.png)
        return 0

    return common.run(body)


if __name__ == "__main__":
    sys.exit(main())
