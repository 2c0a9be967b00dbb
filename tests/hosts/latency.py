"""One-way ``cmd_vel`` latency between two hosts, routed or peer-to-peer.

``python -m tests.hosts.latency sub RIG HOST MODE [ENDPOINT]`` and
``python -m tests.hosts.latency pub RIG HOST MODE [ENDPOINT] SECONDS RATE_HZ``,
each inside its host's namespace, with HOST's certificate and the rig's
access policy. MODE ``routed``: a client of HOST's router over the host's
Unix socket (the rig's routers carry the message, as between the rig's nodes); ``direct``: a peer
session, the subscriber listening on ENDPOINT and the publisher connecting
to it (no router). The publisher puts ``cmd_vel`` (express, as the rig's
nodes do) stamped with its wall clock at RATE_HZ for SECONDS, after a
one-second warm-up it does not count; the subscriber prints ``ready`` once
subscribed and, when stdin closes, one JSON list of the latencies [ms]
(receive wall time minus stamp; every namespace shares the kernel's
clock). Run it where no rig node runs: it
publishes on the rig's ``cmd_vel``.
"""

from __future__ import annotations

import json
import sys
import threading
import time


def _settings(rig, host: str, mode: str, role: str, endpoint: str | None):
    from bridge.config import BusSettings

    security = rig.bus_security(host)
    if mode == "routed":   # as the rig's nodes: through the host's router's Unix socket
        from lfh_casadi.cli.up import local_endpoint

        return BusSettings(mode="client", connect=(local_endpoint(rig, host),),
                           security=security)
    if mode != "direct" or endpoint is None:
        raise SystemExit(f"mode: expected 'routed' or 'direct ENDPOINT', got {mode!r}")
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

    role, rig_path, host, mode, *rest = argv
    rig = load_rig(rig_path)
    endpoint = rest.pop(0) if mode == "direct" else None
    session = _open(_settings(rig, host, mode, role, endpoint))
    key = rig.keys.cmd_vel.key
    try:
        if role == "sub":
            lat: list[float] = []

            def on_cmd(s) -> None:
                t = time.time_ns()
                v = unpack_stamped_pair(s.payload.to_bytes())
                if v is not None and v[2][0] == 1.0:    # counted, not the warm-up
                    lat.append((t - v[0]) * 1e-6)

            sub = session.declare_subscriber(key, on_cmd)
            print("ready", flush=True)
            sys.stdin.read()
            sub.undeclare()
            print(json.dumps(lat), flush=True)
            return 0
        seconds, rate = float(rest[0]), float(rest[1])
        pub = session.declare_publisher(key, express=True)   # as the rig's cmd_vel publishers
        t0 = time.monotonic()
        t_next = t0
        while (now := time.monotonic()) < t0 + 1.0 + seconds:
            counted = 1.0 if now >= t0 + 1.0 else 0.0
            pub.put(M.encode_cmd_vel(M.VelocityCommand(np.array([counted, 0.0, 0.0]),
                                                       stamp_ns=time.time_ns())))
            t_next += 1.0 / rate
            time.sleep(max(0.0, t_next - time.monotonic()))
        threading.Event().wait(0.5)
        return 0
    finally:
        session.close()


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
