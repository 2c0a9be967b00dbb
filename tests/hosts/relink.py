"""The time from a healed cut to the first message between two hosts' routers.

``python -m tests.hosts.relink [--cuts 5] [--cut-s 2] [--zenoh JSON]
[--tcp-rto-max-ms MS] [--link emulator]`` (root, from the repository root)
makes two hosts (:class:`tests.hosts.netns.HostNet`) with the two-host rig's
certificates (:func:`tests.hosts.netns.two_host_rig`) and runs in each a
Zenoh router with the rig's settings (``lfh_casadi.cli.up.router_settings``,
plus the ``--zenoh`` JSON object of ``path: value`` config inserts, e.g.
``{"transport/link/tx/lease": 1000}``) that itself publishes its host's key
(``cmd_vel`` on the operator, ``state`` on the drone) at 200 Hz and
subscribes to the other's. It cuts the drone off ``--cuts`` times for
``--cut-s`` (7 s apart) and prints, per direction, the time from each heal
to the first message received after it [s], then one JSON object of them.

``python -m tests.hosts.relink node RIG HOST OTHER JSON`` is one side.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

RATE_HZ = 200.0


def node(rig_path: str, host: str, other: str, extra: str) -> int:
    """Run one host's router that publishes its key and logs the other's arrivals."""
    import zenoh

    from lfh_casadi.cli.rig import load_rig
    from lfh_casadi.cli.up import router_settings

    rig = load_rig(rig_path)
    cfg = router_settings(rig, host).to_zenoh()
    for path, value in json.loads(extra).items():
        cfg.insert_json5(path, json.dumps(value))
    key = {"operator": rig.keys.cmd_vel.key, "drone": rig.keys.state.key}
    session = zenoh.open(cfg)
    got: list[float] = []
    sub = session.declare_subscriber(key[other], lambda _s: got.append(time.time()))
    pub = session.declare_publisher(key[host])
    print("ready", flush=True)
    stop = threading.Event()
    threading.Thread(target=lambda: (sys.stdin.read(), stop.set()), daemon=True).start()
    while not stop.wait(1.0 / RATE_HZ):
        pub.put(b"x" * 100)
    sub.undeclare()
    print(json.dumps(got), flush=True)
    session.close()
    return 0


def run(cuts: int, cut_s: float, extra: str, rto_max_ms: int | None, link: str) -> dict:
    """Run the two routers through the cuts; the heal-to-first-message times per receiver."""
    from tests.hosts.netns import HostNet, two_host_rig

    with tempfile.TemporaryDirectory() as d, \
            HostNet(["operator", "drone"], net=75, link=link, tcp_rto_max_ms=rto_max_ms) as net:
        rig = two_host_rig(Path(d), net, "relink1")
        procs = {}
        try:
            for host, other in (("drone", "operator"), ("operator", "drone")):
                procs[host] = net.popen(host, [sys.executable, "-m", "tests.hosts.relink",
                                               "node", str(rig), host, other, extra],
                                        stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                                        text=True)
                if procs[host].stdout.readline().strip() != "ready":
                    raise RuntimeError(f"the router of {host} did not start")
            time.sleep(4.0)
            heals = []
            for _ in range(cuts):
                net.partition("drone")
                time.sleep(cut_s)
                net.heal("drone")
                heals.append(time.time())
                time.sleep(7.0)
            got = {}
            for host, proc in procs.items():
                proc.stdin.close()
                got[host] = json.loads(proc.stdout.readline())
                proc.wait(30)
        finally:
            for proc in procs.values():
                if proc.poll() is None:
                    proc.kill()
                    proc.wait(10)
        out = {}
        for host, arrivals in got.items():
            out[f"at {host}"] = [round(min((t for t in arrivals if t >= th),
                                           default=float("nan")) - th, 3) for th in heals]
        return {"impair": net.impair, "cut_s": cut_s, "zenoh": json.loads(extra),
                "tcp_rto_max_ms": rto_max_ms, "heal_to_first_s": out}


def main(argv: list[str]) -> int:
    """Run the experiment, or one side of it (see the module docstring)."""
    if argv and argv[0] == "node":
        return node(*argv[1:5])
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--cuts", type=int, default=5)
    p.add_argument("--cut-s", type=float, default=2.0)
    p.add_argument("--zenoh", default="{}", help="JSON object of Zenoh config inserts")
    p.add_argument("--tcp-rto-max-ms", type=int, default=None)
    p.add_argument("--link", choices=("auto", "bridge", "emulator"), default="emulator")
    args = p.parse_args(argv)
    res = run(args.cuts, args.cut_s, args.zenoh, args.tcp_rto_max_ms, args.link)
    for where, times in res["heal_to_first_s"].items():
        print(f"{where}: first message {', '.join(f'{t:.2f}' for t in times)} s after each heal")
    print(json.dumps(res), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
