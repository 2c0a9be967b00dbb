"""``lfh status``: each node's rates, faults and watchdog state while a rig runs.

Listens on ``lfh/<robot>/status/*`` for ``--seconds`` (nodes report about
once a second) and prints one block per node; ``--watch`` keeps printing.
By default it connects to the endpoint of the rig (``--rig``, default the
bundled simulated rig).

For a rig with ``[hosts]`` it connects to the router host's endpoint (or,
with ``--host NAME``, to that host's router), groups the nodes by host
and shows each host's clock offset measured over the bus: ``--clock-rounds``
NTP-style exchanges on ``lfh/<robot>/clock/*`` (send time ``t0``, the
host's stamp ``t_h``, receive time ``t1``: offset ``t_h - (t0 + t1) / 2``,
known to within half the round trip; the exchange with the shortest round
trip is kept). A positive offset means the host's clock is ahead of this
one; a node's stamp ``t`` from that host is ``t - offset`` here.
"""

from __future__ import annotations

import argparse
import json
import sys
import threading
import time
from typing import Any

from bridge.clocks import clock_offset, measure_clocks  # noqa: F401 - also lfh status's names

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
    p.add_argument("--host", metavar="NAME",
                   help="a rig with [hosts]: connect through this host's router")
    p.add_argument("--clock-rounds", type=int, default=8, metavar="N",
                   help="clock exchanges per host for the offsets (8; 0: none)")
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


def format_clock(host: str, clock: tuple[int, int] | None) -> str:
    """Return the header line of one host: its clock offset, or that it did not answer."""
    if clock is None:
        return f"== host {host}: clock not reached (its router does not answer)"
    offset, rtt = clock
    return (f"== host {host}: clock offset {offset / 1e6:+.3f} ms "
            f"(± {rtt / 2e6:.3f} ms, round trip {rtt / 1e6:.3f} ms)")


def status_name(node: str, host: str | None = None) -> str:
    """Return the name a rig node reports under.

    ``record`` reports as ``recorder``, and on host ``host`` of a rig with
    hosts as ``recorder-<host>`` (one recorder per host).
    """
    if node == "record":
        return f"recorder-{host}" if host else "recorder"
    return node


def collect(keys: Any, bus: Any, seconds: float, on_update: Any = None,
            clocks: dict[str, tuple[int, int]] | None = None,
            clock_rounds: int = 0, routers: dict[str, Any] | None = None) -> dict[str, Any]:
    """Latest status per node heard within ``seconds``: ``{node: (Status, rx time)}``.

    With ``clock_rounds`` > 0 the hosts' clock offsets (:func:`measure_clocks`)
    are measured at the end and stored into ``clocks``, and each host router's
    last clock reply (with its refusal counts) into ``routers``.
    """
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
        if clock_rounds > 0 and clocks is not None:
            clocks.update(measure_clocks(session, keys, clock_rounds, replies=routers))
    with lock:  # a callback still running may add a node while the caller iterates
        return dict(latest)


def run(args: argparse.Namespace) -> int:
    """Run ``lfh status``."""
    import dataclasses

    from bridge.config import settings_from_args
    from bridge.keys import Keys
    from lfh_casadi.cli.rig import load_rig, sim_rig_path
    from lfh_casadi.errors import ValidationError

    rig = load_rig(args.rig or sim_rig_path())
    keys = Keys(args.robot) if args.robot else rig.keys
    bus = settings_from_args(args)
    endpoint = rig.endpoint
    if args.host is not None:
        try:
            endpoint = rig.host(args.host).endpoint
        except ValidationError as exc:
            print(f"lfh status: error: {exc}", file=sys.stderr)
            return 2
    if not bus.connect and bus.mode != "router":
        security = bus.security
        if security is None and rig.security is not None:  # the rig's TLS, as that host
            try:
                security = rig.bus_security(args.host or rig.router)
            except ValidationError as exc:
                print(f"lfh status: error: {exc}", file=sys.stderr)
                return 2
        mode = "client" if rig.hosts else bus.mode   # through a host's router
        bus = dataclasses.replace(bus, mode=mode, listen=None if mode == "client" else bus.listen,
                                  connect=(endpoint,), security=security)
    seconds = args.seconds
    rounds = args.clock_rounds if rig.hosts else 0
    while True:
        clocks: dict[str, tuple[int, int]] = {}
        routers: dict[str, Any] = {}
        latest = collect(keys, bus, seconds, clocks=clocks, clock_rounds=rounds,
                         routers=routers)
        now = time.monotonic()
        if rig.hosts:
            print_hosts(rig, latest, clocks, now, args.json, routers)
        elif args.json:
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
            if rig.hosts:
                return 0 if latest and len(clocks) == len(rig.hosts) else 1
            return 0 if latest else 1
        seconds = 1.0


def format_refusals(counters: dict[str, int]) -> str | None:
    """Return a host router's refusal line (``tls/refused``, ``acl/denied/*``), or None."""
    if "acl/denied" not in counters and "tls/refused" not in counters:
        return None
    acl = ", ".join(f"{k.rsplit('/', 1)[1]} {v}" for k, v in sorted(counters.items())
                    if k.startswith("acl/denied/"))
    return (f"   refused by its router: {counters.get('tls/refused', 0)} TLS handshake(s), "
            f"{counters.get('acl/denied', 0)} message(s) the access policy denies"
            + (f" ({acl})" if acl else ""))


def print_hosts(rig: Any, latest: dict[str, Any], clocks: dict[str, tuple[int, int]],
                now: float, as_json: bool, routers: dict[str, Any] | None = None) -> None:
    """Print the nodes of a rig with ``[hosts]`` grouped by host, each host's clock first.

    JSON: one object per host (``host``, ``clock_offset_ms``, ``clock_rtt_ms``,
    ``refused``: a secured router's refusal counts or ``null``, ``nodes``),
    then one per node heard (with its ``host``, or ``null`` for a node the rig
    does not place).
    """
    routers = routers or {}
    placed: dict[str, str] = {}
    for h in rig.hosts.values():
        for n in h.nodes:
            placed.setdefault(status_name(n, h.name), h.name)
    if as_json:
        for h in rig.hosts.values():
            c = clocks.get(h.name)
            print(json.dumps({"host": h.name, "endpoint": h.endpoint,
                              "clock_offset_ms": c[0] / 1e6 if c else None,
                              "clock_rtt_ms": c[1] / 1e6 if c else None,
                              "refused": (routers[h.name].counters or None)
                              if h.name in routers else None,
                              "nodes": [status_name(n, h.name) for n in h.nodes]}))
        for st, _ in latest.values():
            print(json.dumps({"node": st.node, "host": placed.get(st.node),
                              "watchdog": st.watchdog, "message": st.message,
                              "rates_hz": st.rates_hz, "counters": st.counters}))
        return
    print(f"-- {rig.robot}: {len(rig.hosts)} host(s), {len(latest)} node(s) heard")
    for h in rig.hosts.values():
        print(format_clock(h.name, clocks.get(h.name)))
        if h.name in routers and (line := format_refusals(routers[h.name].counters)):
            print(line)
        for n in h.nodes:
            name = status_name(n, h.name)
            if name in latest:
                st, t = latest[name]
                print(format_status(st, now - t))
            else:
                print(f"{name:<10} no status heard")
    others = sorted(n for n in latest if n not in placed)
    if others:
        print("== not in the rig's hosts")
        for name in others:
            st, t = latest[name]
            print(format_status(st, now - t))
