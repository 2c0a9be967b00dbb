"""A minimal recorder: chosen keys of a rig into a rosbag2 folder (MCAP or SQLite 3).

Subscribes the chosen keys (names under ``lfh/<robot>/`` such as ``force``,
``state``, ``image/*``, ``**`` for all, or whole key expressions such as ``lfh/sim1/pose/*``)
and writes every payload unchanged (it is CDR already) with rosbags' rosbag2
writer: one topic per concrete key (``/lfh/<robot>/force``, ...) with its
ROS 2 type from the bus's key table, receive time as the log time. The
Zenoh callbacks only queue; the main thread writes. Any rosbag2 reader
opens the result (``ros2 bag info``, rosbags' ``AnyReader``, Foxglove for
MCAP, ``lfh fit`` when it holds ``sample``).

Run (a rig running, e.g. ``lfh up``)::

    python examples/record_keys.py --key force --key state --seconds 10 --out my-bag
"""

from __future__ import annotations

import argparse
import queue
import sys
import time
from pathlib import Path
from typing import Any

import common
from rosbags.rosbag2 import StoragePlugin, Writer


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    """Parse the command line."""
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    common.add_bus_arguments(p)
    p.add_argument("--key", action="append", required=True, dest="keys",
                   help="a key to record: a name under lfh/<robot>/ (force, sample, state, "
                        "image/*, ...) or a key expression lfh/... (repeatable)")
    p.add_argument("--out", type=Path, required=True,
                   help="the rosbag2 folder to create (must not exist)")
    p.add_argument("--storage", choices=("mcap", "sqlite3"), default="mcap",
                   help="rosbag2 storage (default mcap)")
    p.add_argument("--seconds", type=float, default=0.0,
                   help="stop after this many seconds (default: Ctrl-C)")
    args = p.parse_args(argv)
    for k in args.keys:
        name = k.split("/")[2] if k.startswith("lfh/") and k.count("/") >= 2 else k.split("/")[0]
        if name not in common.KEYS and name != "**":
            p.error(f"--key {k}: unknown key {name!r}; expected one of {', '.join(common.KEYS)} "
                    f"(or ** for all)")
    if args.out.exists():
        p.error(f"--out {args.out}: exists already; give a new folder")
    return args


class Recorder:
    """Writes queued payloads into a rosbag2 writer, one connection per concrete key."""

    def __init__(self, writer: Writer, store: Any) -> None:
        self.writer, self.store = writer, store
        self.queue: queue.SimpleQueue[tuple[str, int, bytes]] = queue.SimpleQueue()
        self.connections: dict[str, Any] = {}
        self.counts: dict[str, int] = {}
        self.skipped: dict[str, int] = {}

    def on_sample(self, sample: Any) -> None:
        """Zenoh callback: queue (key, receive time [ns], payload)."""
        self.queue.put((str(sample.key_expr), time.time_ns(), sample.payload.to_bytes()))

    def write_pending(self) -> int:
        """Write everything queued; how many messages were written."""
        n = 0
        while True:
            try:
                k, t_ns, data = self.queue.get_nowait()
            except queue.Empty:
                return n
            conn = self.connections.get(k)
            if conn is None:
                try:
                    msgtype = common.ros_type(k)
                except common.ExampleError:
                    self.skipped[k] = self.skipped.get(k, 0) + 1
                    continue
                conn = self.writer.add_connection("/" + k, msgtype, typestore=self.store)
                self.connections[k] = conn
            self.writer.write(conn, t_ns, data)
            self.counts[k] = self.counts.get(k, 0) + 1
            n += 1


def key_expr(name: str, robot: str) -> str:
    """Return the key expression of a ``--key`` value."""
    return name if name.startswith("lfh/") else common.key(robot, name)


def main(argv: list[str] | None = None) -> int:
    """Record the chosen keys until ``--seconds`` pass or Ctrl-C."""
    args = parse_args(argv)

    def body() -> int:
        store = common.load_typestore(args.msg_dir)
        storage = StoragePlugin.MCAP if args.storage == "mcap" else StoragePlugin.SQLITE3
        exprs = [key_expr(k, args.robot) for k in args.keys]
        with common.open_session(args.connect) as session:
            writer = Writer(args.out, version=9, storage_plugin=storage)
            writer.open()
            rec = Recorder(writer, store)
            subs = [session.declare_subscriber(e, rec.on_sample) for e in exprs]
            print(f"recording {', '.join(exprs)} into {args.out} ({args.storage}); Ctrl-C stops",
                  file=sys.stderr, flush=True)
            t0 = time.monotonic()
            try:
                while not args.seconds or time.monotonic() - t0 < args.seconds:
                    rec.write_pending()
                    time.sleep(0.02)
            except KeyboardInterrupt:
                pass
            finally:
                for s in subs:
                    s.undeclare()
                rec.write_pending()
                writer.close()
        for k, n in sorted(rec.counts.items()):
            print(f"{k}: {n} messages", file=sys.stderr)
        if not rec.counts:
            print(f"warning: nothing arrived on {', '.join(exprs)}; check --robot and that "
                  f"the rig runs (`lfh status --robot {args.robot} --connect {args.connect}`)",
                  file=sys.stderr)
        return 0

    return common.run(body)


if __name__ == "__main__":
    sys.exit(main())
