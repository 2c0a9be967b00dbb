"""Benchmark of a rig split over two hosts (network namespaces), per link condition.

Runs the two-host simulated rig of the tests (``tests/hosts/netns.py``:
``operator`` with the stylus, its haptic loop and a recorder; ``drone`` with
the simulator, a recorder and the rig's router; mutual TLS and the rig's
access policy on every link) and a probe on each host. For each condition
(``none``, ``delay`` = ``--delay-ms`` on both directions, ``loss`` =
``--loss-pct`` on both directions; ``tc netem`` on each host's interface,
or the user-space link emulator ``tests/hosts/linkemu.py`` where the kernel
has no netem: ``--link``) it measures for ``--seconds``, then cuts the link
``--cuts`` times for ``--partition-s`` each:

* ``cmd_p50_ms`` / ``cmd_p99_ms``: ``cmd_vel`` stamp (the stylus's wall
  clock at sending) to its arrival on the drone host, through both routers;
* ``state_hz`` / ``state_gap_p99_ms``: the drone's ``state`` arriving on
  the operator host, its rate and the p99 of the time between two (the
  probe has no send time of it);
* per cut (the row shows the worst, ``cuts`` in the JSON each):
  ``watchdog_s``, from the cut to the first sample with the watchdog bit
  (the loop saw its inputs go stale; expected about ``stale_s``);
  ``force_zero_s``, from the cut to the last non-zero force of the
  operator's loop (0 when the force was already zero; target: within
  ``stale_s`` + ``ramp_s``); ``healthy_s``, from the link's return to the
  first sample without the watchdog bit (inputs fresh again; target 2 s).

During the first condition's measuring time, intruders in a third namespace
(``tests/hosts/intruder.py``: no certificate; a rig-CA certificate of a host
the rig does not name, at each router) publish ``cmd_vel`` and ``gains``
and subscribe to every key; ``intruder_accepted`` counts what of theirs
arrived anywhere (their ``cmd_vel`` on the drone host, their gains in the
operator's loop, any rig message they received; target 0). With the
emulator, its CPU share and own latency under the rig's traffic (that
window, unimpaired) are a row. Then, with the rig stopped and only the two
routers running, ``tests/hosts/latency.py`` measures ``cmd_vel`` one-way
latency between the same namespaces through the routers and peer-to-peer,
both at once (one message on each path every tick, so that both see the
same load; ``--latency-s`` each) with each of
``--latency-delays`` (0, 1 and 10 ms) added on both directions (target:
routed p99 at most 0.5 ms above direct p99 at 0 ms).

``--tcp-rto-max-ms`` sets the hosts' ``net.ipv4.tcp_rto_max_ms`` (Linux
6.15+): the routers' TCP retransmission backoff sets the healthy-again time
(docs/rig.md, "Faults across hosts").

Every namespace shares the kernel's clock, so the cross-host latencies need
no offset. Needs root (``ip netns``); run from the repository root::

    python scripts/bench_hosts.py [--seconds 10] [--cuts 3] [--json FILE]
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


def _netns_module(name: str = "netns"):
    """Load ``tests/hosts/<name>.py`` by path (the tests are not an installed package)."""
    spec = importlib.util.spec_from_file_location(f"lfh_bench_{name}",
                                                  ROOT / "tests" / "hosts" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _pct(values, q: float) -> float:
    return float(np.percentile(values, q)) if len(values) else float("nan")


def _worst(values: list[float]) -> float:
    """Return the largest of ``values``, NaN (never happened) when any is."""
    return float("nan") if any(np.isnan(values)) else float(max(values))


def _cut(op: dict, tp: float, th: float) -> dict:
    """Return the times of one cut (``tp`` to ``th``) from the operator's probe log."""
    # the loop's tick stamps, not arrival times: what the loop did when
    nonzero = [st for _, f, st in op["force"] if tp <= st < th and f > 0.0]
    after = [st for _, _f, st in op["force"] if tp <= st < th]
    fresh = [st for _, _seq, status, st, *_ in op["sample"] if st >= th and not status & 64]
    stale = [st for _, _seq, status, st, *_ in op["sample"] if tp <= st < th and status & 64]
    return {"watchdog_s": (min(stale) - tp) if stale else float("nan"),
            "force_zero_s": (max(nonzero) - tp) if nonzero else 0.0,
            "force_msgs_in_cut": len(after),
            "healthy_s": (min(fresh) - th) if fresh else float("nan")}


def analyse(probe: dict, windows: list[dict]) -> list[dict]:
    """Return one result row per condition from the probes' logs and the phase times.

    A condition's cut times are the worst over its cuts (``cuts`` has each).
    """
    rows = []
    op, dr = probe["operator"], probe["drone"]
    for w in windows:
        t0, t1 = w["t_measure"], w["t_partition"]
        lat = [(t - s) * 1e3 for t, s, *_ in dr["cmd_vel"] if t0 <= t < t1]
        st = [t for t, _ in op["state"] if t0 <= t < t1]
        gaps = np.diff(st) * 1e3 if len(st) > 1 else []
        cuts = [_cut(op, tp, th) for tp, th in w["cuts"]]
        rows.append({
            "condition": w["name"],
            "cmd_n": len(lat),
            "cmd_p50_ms": _pct(lat, 50), "cmd_p99_ms": _pct(lat, 99),
            "state_hz": len(st) / (t1 - t0),
            "state_gap_p99_ms": _pct(gaps, 99),
            **{k: _worst([c[k] for c in cuts]) for k in ("watchdog_s", "force_zero_s",
                                                          "healthy_s")},
            "force_msgs_in_cut": min(c["force_msgs_in_cut"] for c in cuts),
            "cuts": cuts,
        })
    return rows


def _intruders(net, tmp: Path, seconds: float) -> dict[str, dict]:
    """Run the intruders (in ``intruder``'s namespace) for ``seconds``; their reports."""
    ca = str(tmp / "certs" / "ca.pem")
    unnamed = ["--cert", str(tmp / "certs" / "intruder.pem"),
               "--key", str(tmp / "certs" / "intruder.key")]
    who = {"no-cert@drone": ("drone", []), "unnamed-cert@drone": ("drone", unnamed),
           "unnamed-cert@operator": ("operator", unnamed)}
    port = {"drone": 7447, "operator": 7448}     # the routers of netns.two_host_rig
    procs = {k: net.popen("intruder", [sys.executable, "-m", "tests.hosts.intruder",
                                       f"tls/{net.addr[h]}:{port[h]}", ROBOT, f"{seconds:g}",
                                       "--ca", ca, *extra],
                          stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
             for k, (h, extra) in who.items()}
    out = {}
    for k, proc in procs.items():
        proc.stdout.readline()
        out[k] = json.loads(proc.stdout.read().splitlines()[-1])
        proc.wait(30)
    return out


def intruder_accepted(probe: dict, intruded: dict[str, dict]) -> int:
    """Messages of the intruders that reached the rig, or rig messages that reached them."""
    intruder = _netns_module("intruder")
    stamp_s, k1_bad = intruder.INTRUDER_STAMP_NS * 1e-9, intruder.INTRUDER_K1
    cmd = sum(1 for h in probe.values() for _t, stamp, *_ in h["cmd_vel"]
              if abs(stamp - stamp_s) < 1e-9)
    gains = sum(1 for *_, k1 in probe["operator"]["sample"] if k1_bad in k1)
    received = sum(sum(v["received"].values()) for v in intruded.values())
    return cmd + gains + received


def _latency(net, rig_file: Path, seconds: float, delays_ms: list[float],
             procs: list) -> dict[float, dict[str, list[float]]]:
    """``cmd_vel`` latencies [ms], operator -> drone, routed and direct, per added delay."""
    routers = {}
    for host in ("drone", "operator"):    # the rig's router host first
        routers[host] = net.popen(host, [sys.executable, "-m", "lfh_casadi.cli.up", "--router",
                                         str(rig_file), host],
                                  stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        procs.append(routers[host])
    time.sleep(3.0)
    out: dict[float, dict[str, list[float]]] = {}
    direct = f"tcp/{net.addr['drone']}:7460"
    for delay in delays_ms:
        for host in ("operator", "drone"):
            net.netem(host, delay)
        # both paths at once (each tick one message on each): the same load on both
        sub = net.popen("drone", [sys.executable, "-m", "tests.hosts.latency", "sub",
                                  str(rig_file), "drone", direct],
                        stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
        procs.append(sub)
        sub.stdout.readline()
        time.sleep(1.0)
        pub = net.popen("operator", [sys.executable, "-m", "tests.hosts.latency", "pub",
                                     str(rig_file), "operator", direct, f"{seconds:g}", "200"])
        procs.append(pub)
        pub.wait(seconds + 90)
        sub.stdin.close()
        out[delay] = json.loads(sub.stdout.read().splitlines()[-1])
        sub.wait(30)
    for host in ("operator", "drone"):
        net.netem(host)
    for r in routers.values():
        r.send_signal(signal.SIGINT)
    for r in routers.values():
        r.wait(30)
    return out


def _link_cost(net, before: dict, t_before: float) -> dict:
    """Return the link emulator's CPU and own latency since ``before`` (its stats then)."""
    now = net.emulator_stats()
    packets = now["forwarded"] - before["forwarded"]
    cpu = now["cpu_s"] - before["cpu_s"]
    return {"packets": packets, "cpu_s": cpu, "wall_s": time.time() - t_before,
            "cpu_share": cpu / max(1e-9, time.time() - t_before),
            "cpu_us_per_packet": cpu / max(1, packets) * 1e6,
            "late_us_p50": now["late_us"][0], "late_us_p99": now["late_us"][1],
            "realtime": now["realtime"], "lost": now["lost"], "cut": now["cut"]}


def main(argv: list[str] | None = None) -> int:
    """Run the benchmark and print its table."""
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seconds", type=float, default=10.0, help="measuring time per condition")
    p.add_argument("--partition-s", type=float, default=2.0, help="length of each cut [s]")
    p.add_argument("--cuts", type=int, default=3, help="cuts per condition")
    p.add_argument("--delay-ms", type=float, default=20.0, help="added delay of 'delay'")
    p.add_argument("--loss-pct", type=float, default=5.0, help="added loss of 'loss'")
    p.add_argument("--latency-s", type=float, default=10.0,
                   help="routed-vs-direct latency: seconds per path and delay (0: leave it out)")
    p.add_argument("--latency-delays", default="0,1,10",
                   help="added delays [ms] of the routed-vs-direct rows, comma-separated")
    p.add_argument("--link", choices=("auto", "bridge", "emulator"), default="auto",
                   help="the hosts' link: a bridge with tc netem, the user-space link "
                        "emulator, or the bridge where the kernel has netem (auto)")
    p.add_argument("--tcp-rto-max-ms", type=int, default=None, metavar="MS",
                   help="the hosts' net.ipv4.tcp_rto_max_ms (Linux 6.15+; default: the "
                        "kernel's, 120000): bounds TCP's retransmission backoff in a cut")
    p.add_argument("--json", type=Path, help="also write the rows as JSON")
    args = p.parse_args(argv)
    netns = _netns_module()
    reason = netns.netns_unavailable()
    if reason:
        print(f"bench_hosts: {reason}", file=sys.stderr)
        return 2
    try:
        delays = [float(x) for x in args.latency_delays.split(",") if x.strip()]
    except ValueError:
        p.error(f"--latency-delays: expected comma-separated numbers [ms], got "
                f"{args.latency_delays!r}")
    if args.cuts < 1:
        p.error("--cuts: expected at least 1")
    conditions = [("none", 0.0, 0.0), ("delay", args.delay_ms, 0.0),
                  ("loss", 0.0, args.loss_pct)]
    procs: list[subprocess.Popen] = []
    intruded: dict[str, dict] = {}
    latency: dict[float, dict[str, list[float]]] = {}
    link_cost: dict = {}
    with tempfile.TemporaryDirectory() as d, \
            netns.HostNet(["operator", "drone", "intruder"], link=args.link,
                          tcp_rto_max_ms=args.tcp_rto_max_ms) as net:
        tmp = Path(d)
        emulated = net.impair == "linkemu"
        try:
            rig_file = netns.two_host_rig(tmp, net, ROBOT)
            from lfh_casadi.cli.rig import load_rig

            rig_haptic = load_rig(rig_file).haptic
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
                w = {"name": name, "t_measure": time.time(), "cuts": []}
                if not windows:
                    t_cost, cost0 = time.time(), net.emulator_stats() if emulated else {}
                    intruded = _intruders(net, tmp, args.seconds)
                    if emulated:    # the emulator under the rig's traffic, unimpaired
                        link_cost = _link_cost(net, cost0, t_cost)
                else:
                    time.sleep(args.seconds)
                w["t_partition"] = time.time()
                for _ in range(args.cuts):
                    tp = time.time()
                    net.partition("drone")
                    time.sleep(args.partition_s)
                    net.heal("drone")
                    w["cuts"].append((tp, time.time()))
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
            if args.latency_s > 0:
                latency = _latency(net, rig_file, args.latency_s, delays, procs)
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
        impair = net.impair
    rows = analyse(probe, windows)
    accepted = intruder_accepted(probe, intruded)
    print(f"two hosts (network namespaces, mutual TLS; delay, loss and cuts by {impair}), "
          f"{args.seconds:g} s per condition, {args.cuts} cuts of {args.partition_s:g} s each; "
          f"tcp_rto_max_ms {args.tcp_rto_max_ms or 'kernel default'}; "
          f"load average {os.getloadavg()[0]:.1f}")
    head = ("condition", "cmd p50 ms", "cmd p99 ms", "state Hz", "state gap p99 ms",
            "stale s", "force->0 s", "healthy s (each cut)")
    print("| " + " | ".join(head) + " |")
    print("|" + "---|" * len(head))
    label = {"none": "none", "delay": f"{args.delay_ms:g} ms delay",
             "loss": f"{args.loss_pct:g} % loss"}
    for r in rows:
        each = ", ".join(f"{c['healthy_s']:.2f}" for c in r["cuts"])
        print(f"| {label[r['condition']]} | {r['cmd_p50_ms']:.2f} | {r['cmd_p99_ms']:.2f} | "
              f"{r['state_hz']:.0f} | {r['state_gap_p99_ms']:.1f} | {r['watchdog_s']:.3f} | "
              f"{r['force_zero_s']:.3f} | {r['healthy_s']:.2f} ({each}) |")
    h = rig_haptic
    print(f"| target | | | | | ~{h.stale_s:g} (stale_s) | <= {h.stale_s + h.ramp_s:g} "
          f"(stale_s + ramp_s) | <= 2 |")
    print()
    print("| measure | value | target |")
    print("|---|---|---|")
    tries = ", ".join(f"{k}: {v['attempts']} opens, {v['refused']} refused, {v['puts']} puts"
                      for k, v in intruded.items())
    print(f"| messages accepted from the intruders ({tries}) | {accepted} | 0 |")
    if link_cost:
        c = link_cost
        print(f"| link emulator, the rig's traffic unimpaired: CPU share of one core "
              f"({c['packets']} packets in {c['wall_s']:.0f} s) | {100 * c['cpu_share']:.1f} % "
              f"({c['cpu_us_per_packet']:.0f} us/packet) | |")
        print(f"| link emulator's own latency p50 / p99 us (whole run; real-time "
              f"{'on' if c['realtime'] else 'off'}) | {c['late_us_p50']:.0f} / "
              f"{c['late_us_p99']:.0f} | << 1000 |")
    lat = {d: {k: (_pct(v, 50), _pct(v, 99), len(v)) for k, v in by.items()}
           for d, by in latency.items()}
    if lat:
        print()
        print("| added delay ms | routed p50 / p99 ms | direct p50 / p99 ms | "
              "routed - direct p99 ms | target |")
        print("|---|---|---|---|---|")
        for d, by in lat.items():
            (rp50, rp99, rn), (dp50, dp99, dn) = by["routed"], by["direct"]
            target = "<= 0.5" if d == 0 else ""
            print(f"| {d:g} | {rp50:.3f} / {rp99:.3f} (n={rn}) | {dp50:.3f} / {dp99:.3f} "
                  f"(n={dn}) | {rp99 - dp99:.3f} | {target} |")
    if args.json:
        args.json.write_text(json.dumps({
            "impair": impair, "tcp_rto_max_ms": args.tcp_rto_max_ms, "rows": rows,
            "intruder_accepted": accepted,
            "intruders": intruded, "link_emulator": link_cost,
            "latency_ms": [{"delay_ms": d, **{k: {"p50": a, "p99": b, "n": n}
                                              for k, (a, b, n) in by.items()}}
                           for d, by in lat.items()],
            "conditions": [{"name": n, "delay_ms": dl, "loss_pct": lo}
                           for n, dl, lo in conditions]}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
