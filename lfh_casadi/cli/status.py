"""``lfh status``: each node's rates, faults and watchdog state while a rig runs.

Listens on ``lfh/<robot>/status/*`` for ``--seconds`` (nodes report about
once a second) and prints one block per node; ``--watch`` keeps printing.
By default it connects to the endpoint of the rig (``--rig``, default the
bundled simulated rig).
"""

from __future__ import annotations

import argparse
import json
import sys
import threading
import time
from typing import Any

WATCHDOG_NAMES = {0: "ok", 1: "WARN", 2: "TRIPPED"}


def register(sub) -> None:
    """Add the ``status`` parser."""
    from bridge.config import add_bus_arguments

    p = sub.add_parser("status", help="show the nodes' rates, faults and watchdogs",
                       description=__doc__.splitlines()[0])
    p.add_argument("--rig", help="rig file (robot and endpoint; default: the bundled one)")
    p.add_argument("--robot", help="robot id (default: the rig's)")
    p.add_argument("--seconds", type=float, default=2.5, help="listen this long (2.5 s)")
    p.add_argument("--watch", action="store_true", help="keep printing until Ctrl-C")
    p.add_argument("--json", action="store_true", help="print JSON, one object per node")
    add_bus_arguments(p)
    p.set_defaults(func=run)


def format_status(st: Any, age_s: float) -> str:
    """Return a few lines for one node's status."""
    rates = ", ".join(f"{k} {v:.0f} Hz" for k, v in st.rates_hz.items())
    faults = {k: v for k, v in st.counters.items()
              if v and (k.startswith(("fault/", "watchdog/", "dropped/", "rows/", "gains/")))}
    other = {k: v for k, v in st.counters.items() if k not in faults}
    lines = [f"{st.node:<10} watchdog {WATCHDOG_NAMES.get(st.watchdog, st.watchdog):<8} "
             f"{st.message}  ({age_s:.1f} s ago)",
             f"{'':<10} rates: {rates or '-'}"]
    if faults:
        lines.append(f"{'':<10} faults: " + ", ".join(f"{k}={v}" for k, v in faults.items()))
    if other:
        lines.append(f"{'':<10} counters: " + ", ".join(f"{k}={v}" for k, v in other.items()))
    return "\n".join(lines)


def collect(keys: Any, bus: Any, seconds: float, on_update: Any = None) -> dict[str, Any]:
    """Latest status per node heard within ``seconds``: ``{node: (Status, rx time)}``."""
    from bridge import decoding as D
    from bridge import messages as M
    from bridge.config import open_session

    latest: dict[str, Any] = {}
    lock = threading.Lock()
    decoder = D.Decoder(keys)

    def on_sample(sample: Any) -> None:
        msg = decoder.decode(sample.key_expr, sample.payload)
        if isinstance(msg, M.Status):
            with lock:
                latest[msg.node] = (msg, time.monotonic())

    with open_session(bus) as session:
        sub = session.declare_subscriber(keys.family("status"), on_sample)
        t_end = time.monotonic() + seconds
        while time.monotonic() < t_end:
            time.sleep(min(0.1, max(0.0, t_end - time.monotonic())))
            if on_update is not None:
                with lock:
                    on_update(dict(latest))
        sub.undeclare()
    with lock:  # a callback still running may add a node while the caller iterates
        return dict(latest)


def run(args: argparse.Namespace) -> int:
    """Run ``lfh status``."""
    import dataclasses

    from bridge.config import settings_from_args
    from bridge.keys import Keys
    from lfh_casadi.cli.rig import load_rig, sim_rig_path

    rig = load_rig(args.rig or sim_rig_path())
    keys = Keys(args.robot) if args.robot else rig.keys
    bus = settings_from_args(args)
    if not bus.connect and bus.mode != "router":
        bus = dataclasses.replace(bus, connect=(rig.endpoint,))
    seconds = args.seconds
    while True:
        latest = collect(keys, bus, seconds)
        now = time.monotonic()
        if args.json:
            for st, _ in latest.values():
                print(json.dumps({"node": st.node, "watchdog": st.watchdog,
                                  "message": st.message, "rates_hz": st.rates_hz,
                                  "counters": st.counters}))
        elif not latest:
            print(f"lfh status: no node of {keys.robot} reported within {seconds:g} s "
                  f"(is the rig up? connected to {', '.join(bus.connect) or 'nothing'})",
                  file=sys.stderr)
        else:
            print(f"-- {keys.robot}: {len(latest)} node(s)")
            for name in sorted(latest):
                st, t = latest[name]
                print(format_status(st, now - t))
        sys.stdout.flush()
        if not args.watch:
            return 0 if latest else 1
        seconds = 1.0
