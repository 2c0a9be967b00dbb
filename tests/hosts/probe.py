"""A bus probe for the multi-host tests, run inside one host's namespace.

``python -m tests.hosts.probe RIG HOST SECONDS`` connects a client to HOST's
router (with its certificate when the rig has ``[security]``), prints
``ready`` once subscribed, then for SECONDS (or until
stdin closes) logs what arrives with its wall-clock receive time, and
prints one JSON object at the end (times in s of the wall clock; a
stamp is the loop tick's, so windows on it do not depend on delivery):

- ``force``: ``[t_rx, |F|, stamp]`` of every ``force`` message (fast CDR reader), on
  a host whose nodes publish it (``force`` and ``sample`` are not pulled across);
- ``state``: ``[t_rx, |v|]`` of every ``state`` message;
- ``cmd_vel``: ``[t_rx, stamp, vx, vy, vz]`` of every ``cmd_vel`` [s, m/s] (the stylus
  stamps at sending);
- ``sample``: ``[t_rx, seq, status, stamp, k1]`` of every 10th ``sample`` (full decode;
  ``k1`` the gains the tick used, per group);
- ``status``: ``[t_rx, node, watchdog, counters]`` of every ``status/*``.
"""

from __future__ import annotations

import json
import math
import sys
import threading
import time


def main(argv: list[str]) -> int:
    """Run the probe (see the module docstring)."""
    from bridge import decoding as D
    from bridge import messages as M
    from bridge.cdr import read_odometry, unpack_stamped_pair
    from bridge.config import BusSettings
    from bridge.security import host_publications
    from lfh_casadi.cli.rig import load_rig

    rig, host, seconds = load_rig(argv[0]), argv[1], float(argv[2])
    keys = rig.keys
    log: dict[str, list] = {"force": [], "state": [], "sample": [], "status": [],
                            "cmd_vel": []}
    lock = threading.Lock()
    n_sample = [0]

    def on_force(s) -> None:
        t = time.time()
        v = unpack_stamped_pair(s.payload.to_bytes())
        if v is not None:
            with lock:
                log["force"].append([t, math.sqrt(sum(x * x for x in v[2][:3])),
                                     v[0] * 1e-9])

    def on_cmd(s) -> None:
        t = time.time()
        v = unpack_stamped_pair(s.payload.to_bytes())
        if v is not None:
            with lock:
                log["cmd_vel"].append([t, v[0] * 1e-9, *v[2][:3]])

    def on_state(s) -> None:
        t = time.time()
        v = read_odometry(s.payload.to_bytes())
        if v is not None:
            with lock:
                log["state"].append([t, math.sqrt(sum(x * x for x in v[4][:3]))])

    def on_sample(s) -> None:
        n_sample[0] += 1
        if n_sample[0] % 10:
            return
        t = time.time()
        m = D.safe_decode("lfh_msgs/msg/Sample", s.payload.to_bytes())
        if m is not None:
            with lock:
                log["sample"].append([t, int(m.seq), int(m.status), m.stamp_ns * 1e-9,
                                      [float(k) for k in m.gains.k1]])

    def on_status(s) -> None:
        t = time.time()
        m = D.safe_decode("lfh_msgs/msg/Status", s.payload.to_bytes())
        if isinstance(m, M.Status):
            with lock:
                log["status"].append([t, m.node, m.watchdog, dict(m.counters)])

    bus = BusSettings(mode="client", connect=(rig.host(host).endpoint,),
                      security=rig.bus_security(host))
    import zenoh

    t_end = time.monotonic() + 60.0
    while True:  # a client fails at once when its router is not there yet: retry
        try:
            session = zenoh.open(bus.to_zenoh())
            break
        except zenoh.ZError:
            if time.monotonic() > t_end:
                raise
            time.sleep(0.5)
    try:
        subs = [session.declare_subscriber(keys.state.key, on_state),
                session.declare_subscriber(keys.cmd_vel.key, on_cmd),
                session.declare_subscriber(keys.family("status"), on_status)]
        # the loop's 1 kHz streams only where they are published: a probe elsewhere
        # would pull them across the link, which no node of a real rig does
        local = host_publications(rig.robot, host, rig.host(host).nodes)
        for key, on in ((keys.force.key, on_force), (keys.sample.key, on_sample)):
            if key in local:
                subs.append(session.declare_subscriber(key, on))
        print("ready", flush=True)
        done = threading.Event()
        threading.Thread(target=lambda: (sys.stdin.read(), done.set()), daemon=True).start()
        done.wait(seconds)
        for sub in subs:
            sub.undeclare()
    finally:
        session.close()
    with lock:
        print(json.dumps(log), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
