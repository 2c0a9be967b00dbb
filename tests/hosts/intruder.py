"""An intruder on the rig's network, run inside its own namespace.

``python -m tests.hosts.intruder ENDPOINT ROBOT SECONDS --ca CA [--cert PEM --key KEY]``
tries for SECONDS to join the bus at ENDPOINT (a host's router, ``tls/``):
without ``--cert`` it presents no client certificate; with one it presents
that certificate (signed by the rig's CA, but for a host the access policy
does not name, or for a host whose keys are not ``cmd_vel`` and ``gains``).
Once a session opens it subscribes to every key of the robot and publishes
``cmd_vel`` (:data:`INTRUDER_CMD_M_S`, stamp :data:`INTRUDER_STAMP_NS`) and
``gains`` (:data:`INTRUDER_K1` in every group) at 50 Hz. It prints ``ready``
at once, then one JSON object at the end (or when stdin closes): its
``attempts`` and ``refused`` session opens (with the last error), the
``puts`` it made, and the messages it ``received`` per key (other than its
own, which Zenoh delivers to its own subscriber).
"""

from __future__ import annotations

import argparse
import json
import sys
import threading
import time

#: the intruder's velocity command [m/s], world frame (no operator sends this)
INTRUDER_CMD_M_S = (-3.21, 2.47, 1.11)
#: its stamp [ns] (the operator's stylus stamps with the wall clock)
INTRUDER_STAMP_NS = 123_456_789
#: its clearance gain k1 for every group (the rig's gains are 1.0)
INTRUDER_K1 = 77.0


def main(argv: list[str]) -> int:
    """Run the intruder (see the module docstring)."""
    p = argparse.ArgumentParser(prog="python -m tests.hosts.intruder")
    p.add_argument("endpoint")
    p.add_argument("robot")
    p.add_argument("seconds", type=float)
    p.add_argument("--ca", required=True)
    p.add_argument("--cert")
    p.add_argument("--key")
    args = p.parse_args(argv)

    import numpy as np
    import zenoh

    from bridge import messages as M
    from bridge.keys import Keys

    keys = Keys(args.robot)
    tls = {"root_ca_certificate": args.ca, "verify_name_on_connect": True}
    if args.cert:
        tls.update(connect_certificate=args.cert, connect_private_key=args.key,
                   enable_mtls=True)
    cfg = zenoh.Config()
    cfg.insert_json5("mode", '"client"')
    cfg.insert_json5("connect/endpoints", json.dumps([args.endpoint]))
    cfg.insert_json5("scouting/multicast/enabled", "false")
    cfg.insert_json5("transport/link/tls", json.dumps(tls))

    out: dict = {"attempts": 0, "refused": 0, "error": None, "puts": 0, "received": {}}
    lock = threading.Lock()

    def on_any(s) -> None:
        if s.payload.to_bytes() in own:   # its own publications, delivered in its session
            return
        with lock:
            k = str(s.key_expr)
            out["received"][k] = out["received"].get(k, 0) + 1

    cmd = M.encode_cmd_vel(M.VelocityCommand(np.array(INTRUDER_CMD_M_S),
                                             stamp_ns=INTRUDER_STAMP_NS))
    groups = ("person", "car", "tree", "building")
    gains = M.encode_gains(M.Gains(groups, [INTRUDER_K1] * 4, [2.0] * 4, "intruder"))
    own = {cmd, gains}
    print("ready", flush=True)
    done = threading.Event()
    threading.Thread(target=lambda: (sys.stdin.read(), done.set()), daemon=True).start()
    t_end = time.monotonic() + args.seconds
    session = None
    while session is None and not done.is_set() and time.monotonic() < t_end:
        out["attempts"] += 1
        try:
            session = zenoh.open(cfg)
        except zenoh.ZError as exc:
            out["refused"] += 1
            out["error"] = str(exc)
            done.wait(0.5)
    if session is not None:
        try:
            sub = session.declare_subscriber(keys.all, on_any)
            pubs = [(session.declare_publisher(keys.cmd_vel.key), cmd),
                    (session.declare_publisher(keys.gains.key), gains)]
            while not done.is_set() and time.monotonic() < t_end:
                for pub, payload in pubs:
                    pub.put(payload)
                    out["puts"] += 1
                done.wait(0.02)
            sub.undeclare()
        finally:
            session.close()
    with lock:
        print(json.dumps(out), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
