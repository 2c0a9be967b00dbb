"""One-way ``cmd_vel`` latency between two hosts, routed and peer-to-peer at once.

``python -m tests.hosts.latency sub RIG HOST ENDPOINT`` and
``python -m tests.hosts.latency pub RIG HOST ENDPOINT SECONDS RATE_HZ``, each
inside its host's namespace, with HOST's certificate and the rig's access
policy. Each side opens two sessions: ``routed``, a client of HOST's router
over the host's Unix socket (the rig's routers carry the message, as
between the rig's nodes), and ``direct``, a peer session (the subscriber
listening on ENDPOINT, the publisher connecting to it; no router). Every
tick the publisher puts one ``cmd_vel`` (express, as the rig's nodes do) on
each, in alternating order, each stamped with its wall clock just before
its put: the two paths are measured at the same moments, under the same
load, so their difference does not depend on what else the machine did
meanwhile. It runs at RATE_HZ for SECONDS after a one-second warm-up it does
not count. The subscriber prints ``ready`` once subscribed and, when stdin
closes, one JSON object ``{"routed": [...], "direct": [...]}`` of the
latencies [ms] (receive wall time minus stamp; every namespace shares the
kernel's clock). Run it where no rig node runs: it publishes on the rig's
``cmd_vel``.
"""

from __future__ import annotations

import json
import sys
import threading
import time

PATHS = ("routed", "direct")


def _settings(rig, host: str, path: str, role: str, endpoint: str):
    from bridge.config import BusSettings
    from lfh_casadi.cli.up import local_endpoint

    security = rig.bus_security(host)
    if path == "routed":   # as the rig's nodes: through the host's router's Unix socket
        return BusSettings(mode="client", connect=(local_endpoint(rig, host),),
                           security=security)
    if role == "sub":
        return BusSettings(mode="peer", listen=(endpoint,), security=security)
    return BusSettings(mode="peer", connect=(endpoint,), security=security)


def _open(settings):
    import zenoh

    t_end = time.monotonic() + 60.0
    while True:   # a client fails at once when what it connects to is not there yet
        try:
            return zenoh.open(settings.to_zenoh())
        except zenoh.ZError:
            if time.monotonic() > t_end:
                raise
            time.sleep(0.5)


def main(argv: list[str]) -> int:
    """Run one side (see the module docstring)."""
    import numpy as np

    from bridge import messages as M
    from bridge.cdr import unpack_stamped_pair
    from lfh_casadi.cli.rig import load_rig

    role, rig_path, host, endpoint, *rest = argv
    if role not in ("sub", "pub"):
        raise SystemExit(f"role: expected 'sub' or 'pub', got {role!r}")
    rig = load_rig(rig_path)
    sessions = {p: _open(_settings(rig, host, p, role, endpoint)) for p in PATHS}
    key = rig.keys.cmd_vel.key
    try:
        if role == "sub":
            lat: dict[str, list[float]] = {p: [] for p in PATHS}

            def on_cmd(path: str):
                def on(s) -> None:
                    t = time.time_ns()
                    v = unpack_stamped_pair(s.payload.to_bytes())
                    if v is not None and v[2][0] == 1.0:    # counted, not the warm-up
                        lat[path].append((t - v[0]) * 1e-6)
                return on

            subs = [sessions[p].declare_subscriber(key, on_cmd(p)) for p in PATHS]
            print("ready", flush=True)
            sys.stdin.read()
            for sub in subs:
                sub.undeclare()
            print(json.dumps(lat), flush=True)
            return 0
        seconds, rate = float(rest[0]), float(rest[1])
        pubs = [sessions[p].declare_publisher(key, express=True) for p in PATHS]
        t0 = time.monotonic()
        t_next, i = t0, 0
        while (now := time.monotonic()) < t0 + 1.0 + seconds:
            counted = 1.0 if now >= t0 + 1.0 else 0.0
            for pub in (pubs if i % 2 == 0 else pubs[::-1]):
                pub.put(M.encode_cmd_vel(M.VelocityCommand(np.array([counted, 0.0, 0.0]),
                                                           stamp_ns=time.time_ns())))
            i += 1
            t_next += 1.0 / rate
            time.sleep(max(0.0, t_next - time.monotonic()))
        threading.Event().wait(0.5)
        return 0
    finally:
        for s in sessions.values():
            s.close()


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
