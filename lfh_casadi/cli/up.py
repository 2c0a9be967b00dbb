"""``lfh up RIG.toml``: start a whole rig, one process per node; Ctrl-C stops it cleanly.

Rig nodes run as ``python -m lfh_casadi.cli.run NAME --rig RIG.toml`` (the
recorder as ``lfh_casadi.cli.record``); a drone driver of the rig as
``python -m lfh_casadi.cli.run NAME --robot ROBOT <bus flags> <its args>``
(the ``[drivers.NAME] args`` of the rig file).

The first node of the rig listens on the rig's ``endpoint`` (loopback by
default); the others connect to it and find each other through Zenoh
gossip (multicast scouting stays off). Children run in their own process
groups: on Ctrl-C (SIGINT) or SIGTERM ``lfh up`` sends them SIGINT (the
recorder last, so it records the others' last words), waits up to
``--grace`` seconds, then terminates whatever is left.
"""

from __future__ import annotations

import argparse
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path
from typing import Any


def register(sub) -> None:
    """Add the ``up`` parser."""
    p = sub.add_parser("up", help="start a whole rig (one process per node)",
                       description=__doc__.splitlines()[0])
    p.add_argument("rig", nargs="?", type=Path,
                   help="rig file (default: the bundled simulated rig)")
    p.add_argument("--only", action="append", metavar="NODE",
                   help="start only these nodes of the rig (repeatable)")
    p.add_argument("--no-record", action="store_true", help="leave the recorder out")
    p.add_argument("--out", type=Path, help="recording folder (default: the rig's)")
    p.add_argument("--seconds", type=float, default=0.0,
                   help="stop the rig after this many seconds (default: Ctrl-C)")
    p.add_argument("--grace", type=float, default=5.0,
                   help="seconds each node gets to stop before it is terminated (5)")
    p.set_defaults(func=run)


def node_command(name: str, rig: Any, listen: str | None, connect: str | None,
                 out: Path | None = None) -> list[str]:
    """Return the command line of one node process of ``rig`` (a :class:`~lfh_casadi.cli.rig.Rig`).

    A rig node reads the rig file (``--rig``); a driver gets ``--robot`` (the
    rig's robot), the bus flags, then its ``[drivers.NAME] args``.
    """
    cmd = [sys.executable, "-m"]
    if name in rig.drivers:
        cmd += ["lfh_casadi.cli.run", name, "--robot", rig.robot]
    else:
        if rig.path is None:
            raise ValueError("the rig has no file path; load it with load_rig(path)")
        cmd += ["lfh_casadi.cli.record"] if name == "record" else ["lfh_casadi.cli.run", name]
        if name == "record" and out is not None:
            cmd.append(str(out))
        cmd += ["--rig", str(rig.path)]
    if listen:
        cmd += ["--listen", listen]
    if connect:
        cmd += ["--connect", connect]
    if name in rig.drivers:
        cmd += list(rig.drivers[name].args)
    return cmd


def wait_for_port(endpoint: str, timeout_s: float) -> bool:
    """Whether a TCP endpoint ``tcp/host:port`` accepts connections within ``timeout_s``."""
    if not endpoint.startswith("tcp/"):
        time.sleep(min(timeout_s, 1.0))
        return True
    host, _, port = endpoint[4:].rpartition(":")
    host = host.strip("[]")
    t_end = time.monotonic() + timeout_s
    while time.monotonic() < t_end:
        try:
            with socket.create_connection((host, int(port)), timeout=0.2):
                return True
        except OSError:
            time.sleep(0.05)
    return False


class Rig:
    """The child processes of a running rig."""

    def __init__(self) -> None:
        self.procs: list[tuple[str, subprocess.Popen[Any]]] = []

    def start(self, name: str, cmd: list[str]) -> subprocess.Popen[Any]:
        """Start one node in its own process group."""
        proc = subprocess.Popen(cmd, start_new_session=True)
        self.procs.append((name, proc))
        print(f"lfh up: started {name} (pid {proc.pid})", file=sys.stderr, flush=True)
        return proc

    def exited(self) -> list[tuple[str, int]]:
        """Nodes that have ended, with their exit codes."""
        return [(n, p.returncode) for n, p in self.procs if p.poll() is not None]

    def stop(self, grace_s: float) -> dict[str, int]:
        """SIGINT every node (recorder last), wait ``grace_s`` each, then terminate/kill."""
        order = [x for x in reversed(self.procs) if x[0] != "record"]
        order += [x for x in self.procs if x[0] == "record"]
        codes: dict[str, int] = {}
        for group in (order[:-1], order[-1:]) if order and order[-1][0] == "record" else (order,):
            for _, p in group:
                if p.poll() is None:
                    try:
                        p.send_signal(signal.SIGINT)
                    except ProcessLookupError:
                        pass
            for name, p in group:
                try:
                    codes[name] = p.wait(grace_s)
                except subprocess.TimeoutExpired:
                    print(f"lfh up: {name} did not stop in {grace_s:g} s; terminating",
                          file=sys.stderr)
                    p.terminate()
                    try:
                        codes[name] = p.wait(2.0)
                    except subprocess.TimeoutExpired:
                        p.kill()
                        codes[name] = p.wait()
        return codes


def run(args: argparse.Namespace) -> int:
    """Run ``lfh up``."""
    from lfh_casadi.cli.rig import load_rig, sim_rig_path

    rig_path = (args.rig or sim_rig_path()).resolve()
    rig = load_rig(rig_path)
    names = [n for n in rig.nodes if (not args.only or n in args.only)
             and not (args.no_record and n == "record")]
    if not names:
        print("lfh up: no nodes to start", file=sys.stderr)
        return 2
    procs = Rig()
    stopping = False

    def on_signal(_sig: int, _frame: Any) -> None:
        raise KeyboardInterrupt

    old_term = signal.signal(signal.SIGTERM, on_signal)
    # own SIGINT handler too: a process started with SIGINT ignored (a
    # background job, some CI runners) would otherwise never see Ctrl-C
    old_int = signal.signal(signal.SIGINT, on_signal)
    t_end = time.monotonic() + args.seconds if args.seconds > 0 else float("inf")
    failed = False
    try:
        for i, name in enumerate(names):
            listen = rig.endpoint if i == 0 else None
            connect = None if i == 0 else rig.endpoint
            procs.start(name, node_command(name, rig, listen, connect, args.out))
            if i == 0 and not wait_for_port(rig.endpoint, 30.0):
                print(f"lfh up: {name} does not listen on {rig.endpoint}", file=sys.stderr)
                failed = True
                break
        print(f"lfh up: rig {rig.robot} running ({', '.join(names)}); Ctrl-C stops it",
              file=sys.stderr, flush=True)
        while not failed and time.monotonic() < t_end:
            ended = procs.exited()
            if ended:
                for name, code in ended:
                    print(f"lfh up: {name} exited with code {code}", file=sys.stderr)
                failed = any(code != 0 for _, code in ended)
                break
            time.sleep(0.2)
    except KeyboardInterrupt:
        stopping = True
    finally:
        signal.signal(signal.SIGINT, signal.SIG_IGN)  # a second Ctrl-C must not abort the stop
        codes = procs.stop(args.grace)
        signal.signal(signal.SIGINT, old_int)
        signal.signal(signal.SIGTERM, old_term)
    print(f"lfh up: stopped {codes}", file=sys.stderr)
    bad = {n: c for n, c in codes.items() if c not in (0, -signal.SIGINT, 130)}
    if bad and not stopping:
        return 1
    return 1 if failed or bad else 0
