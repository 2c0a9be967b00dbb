"""Benchmark of a rig split over two hosts (network namespaces), per link condition.

Runs the two-host simulated rig of the tests (``tests/hosts/netns.py``:
``operator`` with the stylus, its haptic loop and a recorder; ``drone`` with
the simulator, a recorder and the rig's router; mutual TLS and the rig's
access policy on every link) and a probe on each host. For each condition
(``none``, ``delay`` = ``--delay-ms`` on both directions, ``loss`` =
``--loss-pct`` on both directions; ``tc netem`` on each host's interface)
it measures for ``--seconds``, then cuts the link for ``--partition-s``:

* ``cmd_p50_ms`` / ``cmd_p99_ms``: ``cmd_vel`` stamp (the stylus's wall
  clock at sending) to its arrival on the drone host, through both routers;
* ``state_hz`` / ``state_gap_p99_ms``: the drone's ``state`` arriving on
  the operator host, its rate and the p99 of the time between two (the
  probe has no send time of it);
* ``watchdog_s``: from the cut to the first sample with the watchdog bit
  (the loop saw its inputs go stale; expected about ``stale_s``);
* ``force_zero_s``: from the cut to the last non-zero force of the
  operator's loop (0 when the force was already zero; target: within
  ``stale_s`` + ``ramp_s``);
* ``healthy_s``: from the link's return to the first sample without the
  watchdog bit (inputs fresh again; target 2 s).

Every namespace shares the kernel's clock, so the cross-host latencies need
no offset. Needs root (``ip netns``); run from the repository root::

    python scripts/bench_hosts.py [--seconds 10] [--json FILE]
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import os
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
ROBOT = "bench1"


def _netns_module():
    """Load ``tests/hosts/netns.py`` by path (the tests are not an installed package)."""
    spec = importlib.util.spec_from_file_location("lfh_bench_netns",
                                                  ROOT / "tests" / "hosts" / "netns.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _pct(values, q: float) -> float:
    return float(np.percentile(values, q)) if len(values) else float("nan")


def analyse(probe: dict, windows: list[dict]) -> list[dict]:
    """Return one result row per condition from the probes' logs and the phase times."""
    rows = []
    op, dr = probe["operator"], probe["drone"]
    for w in windows:
        t0, t1, tp, th = w["t_measure"], w["t_partition"], w["t_partition"], w["t_heal"]
        lat = [(t - s) * 1e3 for t, s, *_ in dr["cmd_vel"] if t0 <= t < t1]
        st = [t for t, _ in op["state"] if t0 <= t < t1]
        gaps = np.diff(st) * 1e3 if len(st) > 1 else []
        # the loop's tick stamps, not arrival times: what the loop did when
        nonzero = [st for _, f, st in op["force"] if tp <= st < th and f > 0.0]
        after = [st for _, _f, st in op["force"] if tp <= st < th]
        fresh = [st for _, _seq, status, st, *_ in op["sample"] if st >= th and not status & 64]
        stale = [st for _, _seq, status, st, *_ in op["sample"] if tp <= st < th and status & 64]
        rows.append({
            "condition": w["name"],
            "cmd_n": len(lat),
            "cmd_p50_ms": _pct(lat, 50), "cmd_p99_ms": _pct(lat, 99),
            "state_hz": len(st) / (t1 - t0),
            "state_gap_p99_ms": _pct(gaps, 99),
            "watchdog_s": (min(stale) - tp) if stale else float("nan"),
            "force_zero_s": (max(nonzero) - tp) if nonzero else 0.0,
            "force_msgs_in_cut": len(after),
            "healthy_s": (min(fresh) - th) if fresh else float("nan"),
        })
    return rows


def main(argv: list[str] | None = None) -> int:
    """Run the benchmark and print its table."""
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seconds", type=float, default=10.0, help="measuring time per condition")
    p.add_argument("--partition-s", type=float, default=2.0, help="length of each cut [s]")
    p.add_argument("--delay-ms", type=float, default=20.0, help="netem delay of 'delay'")
    p.add_argument("--loss-pct", type=float, default=5.0, help="netem loss of 'loss'")
    p.add_argument("--json", type=Path, help="also write the rows as JSON")
    args = p.parse_args(argv)
    netns = _netns_module()
    reason = netns.netns_unavailable()
    if reason:
        print(f"bench_hosts: {reason}", file=sys.stderr)
        return 2
    conditions = [("none", 0.0, 0.0), ("delay", args.delay_ms, 0.0),
                  ("loss", 0.0, args.loss_pct)]
    no_netem = netns.netem_unavailable()
    if no_netem:  # only the unimpaired link (and its cuts) can be measured here
        print(f"bench_hosts: delay and loss left out: {no_netem}", file=sys.stderr)
        skipped = [c[0] for c in conditions[1:]]
        conditions = conditions[:1]
    else:
        skipped = []
    procs: list[subprocess.Popen] = []
    with tempfile.TemporaryDirectory() as d, netns.HostNet(["operator", "drone"]) as net:
        tmp = Path(d)
        try:
            rig_file = netns.two_host_rig(tmp, net, ROBOT)
            logs = {h: [] for h in ("operator", "drone")}
            ups = {}
            for host in ("drone", "operator"):
                ups[host] = net.popen(host, [sys.executable, "-m", "lfh_casadi.cli.main", "up",
                                             str(rig_file), "--host", host, "--no-record"],
                                      cwd=tmp, stdout=subprocess.PIPE,
                                      stderr=subprocess.STDOUT, text=True)
                procs.append(ups[host])
                threading.Thread(target=lambda h=host: logs[h].extend(ups[h].stdout),
                                 daemon=True).start()
            t_end = time.monotonic() + 180
            while not all("running" in "".join(v) for v in logs.values()):
                if time.monotonic() > t_end:
                    print("bench_hosts: the rig did not start:", logs, file=sys.stderr)
                    return 1
                time.sleep(0.5)
            probes, out = {}, {h: [] for h in ("operator", "drone")}
            for host in ("operator", "drone"):
                probes[host] = net.popen(host, [sys.executable, "-m", "tests.hosts.probe",
                                                str(rig_file), host, "3600"],
                                         stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                                         text=True)
                procs.append(probes[host])
                probes[host].stdout.readline()
                threading.Thread(target=lambda h=host: out[h].extend(probes[h].stdout),
                                 daemon=True).start()
            time.sleep(8.0)  # links up, inputs fresh
            windows = []
            for name, delay, loss in conditions:
                for host in ("operator", "drone"):
                    net.netem(host, delay, loss)
                time.sleep(2.0)
                w = {"name": name, "t_measure": time.time()}
                time.sleep(args.seconds)
                w["t_partition"] = time.time()
                net.partition("drone")
                time.sleep(args.partition_s)
                net.heal("drone")
                w["t_heal"] = time.time()
                time.sleep(6.0)
                windows.append(w)
            for host in ("operator", "drone"):
                net.netem(host)
                probes[host].stdin.close()
            for host in ("operator", "drone"):
                probes[host].wait(120)
            for host in ("operator", "drone"):
                ups[host].send_signal(signal.SIGINT)
            for host in ("operator", "drone"):
                ups[host].wait(90)
            time.sleep(0.5)
            probe = {h: json.loads(out[h][-1]) for h in out}
        finally:
            for proc in procs:
                if proc.poll() is None:  # lfh up stops its nodes on SIGINT
                    proc.send_signal(signal.SIGINT)
            for proc in procs:
                try:
                    proc.wait(30)
                except subprocess.TimeoutExpired:
                    proc.kill()
                    proc.wait(10)
    rows = analyse(probe, windows)
    print(f"two hosts (network namespaces, mutual TLS), {args.seconds:g} s per condition, "
          f"{args.partition_s:g} s cuts; load average {os.getloadavg()[0]:.1f}")
    head = ("condition", "cmd p50 ms", "cmd p99 ms", "state Hz", "state gap p99 ms",
            "stale s", "force->0 s", "healthy s")
    print("| " + " | ".join(head) + " |")
    print("|" + "---|" * len(head))
    for r in rows:
        print(f"| {r['condition']} | {r['cmd_p50_ms']:.2f} | {r['cmd_p99_ms']:.2f} | "
              f"{r['state_hz']:.0f} | {r['state_gap_p99_ms']:.1f} | {r['watchdog_s']:.3f} | "
              f"{r['force_zero_s']:.3f} | "
              f"{r['healthy_s']:.2f} |")
    for name in skipped:
        print(f"| {name} | n/a: {no_netem} | | | | | | |")
    if args.json:
        args.json.write_text(json.dumps({"rows": rows, "skipped": skipped,
                                         "skipped_why": no_netem, "conditions": [
            {"name": n, "delay_ms": d, "loss_pct": lo} for n, d, lo in conditions]}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
