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

A rig that names ``[hosts]`` runs one part per machine: ``lfh up RIG
--host NAME`` starts that host's Zenoh router (a child process, ``python -m
lfh_casadi.cli.up --router RIG NAME``) on the host's ``endpoint`` (the
rig's ``router`` host listens; every other host's router also connects to
it), then the host's nodes, each a Zenoh client of its own host's router
over the host's Unix socket (:func:`host_socket`; TLS only between hosts). The
router answers clock queries on ``lfh/<robot>/clock/<host>`` (``lfh
status`` measures each host's clock offset with them).

Supervision: a node that ends on its own is restarted or stops the rig, by
its ``[supervise]`` policy (:class:`~lfh_casadi.cli.rig.Supervision`; by
default the recorder, the live view and the router restart, the others
stop the rig). A restarted recorder writes a new folder (``<out>-r1``,
``-r2``, ...). More than ``max_restarts`` restarts of one node within
``restart_window_s`` stop the rig.

``lfh up --check RIG`` starts nothing: it validates the rig file (an error
names the field), says what each node needs (device, library, address,
files, the keys it waits for and who publishes them) and whether the
timeouts agree with each source's rate; exit code 0 when nothing is
missing, 1 otherwise (warnings alone do not fail).
"""

from __future__ import annotations

import argparse
import collections
import os
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from lfh_casadi.errors import ValidationError

#: timeouts must span at least this many periods of the source they watch
TIMEOUT_PERIODS = 3.0
#: the longest Unix socket path Linux takes (``sun_path``, 108 bytes with its NUL)
SOCKET_PATH_MAX = 107

#: what each driver drives, and the parsed arguments that hold its addresses
DRIVER_NEEDS: dict[str, tuple[str, tuple[str, ...]]] = {
    "tello": ("a Tello drone (its Wi-Fi)", ("tello", "state")),
    "mavlink": ("a MAVLink autopilot or SITL", ("address",)),
    "touch": ("a Geomagic Touch (OpenHaptics)", ("device",)),
    "keyboard": ("the terminal's keyboard", ()),
    "natnet": ("OptiTrack Motive streaming NatNet", ("server", "local_ip", "data_port")),
    "airsim": ("an AirSim simulator", ("airsim",)),
    "mock": ("none (a simulated vehicle)", ()),
}
#: Python modules a driver imports besides the bus
DRIVER_LIBRARIES: dict[str, tuple[str, ...]] = {"mavlink": ("pymavlink",), "airsim": ("msgpack",)}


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
    p.add_argument("--check", action="store_true",
                   help="start nothing: validate the rig and say what each node needs")
    p.add_argument("--host", metavar="NAME",
                   help="a rig with [hosts]: start this host's router and nodes")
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
        args = list(rig.drivers[name].args)
        if name in ("touch", "keyboard") and rig.path is not None and not any(
                a.split("=", 1)[0] == "--rig" for a in args):
            cmd += ["--rig", str(rig.path)]   # the servo loop's [haptic] and [gains]
        cmd += args
    return cmd


def _socket_accepts(path: Path) -> bool:
    """Return whether something accepts connections on the Unix socket ``path``."""
    s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    try:
        s.connect(str(path))
        return True
    except OSError:
        return False
    finally:
        s.close()


def wait_for_socket(path: Path, timeout_s: float) -> bool:
    """Wait until something accepts on the Unix socket ``path``; False on timeout."""
    t_end = time.monotonic() + timeout_s
    while not _socket_accepts(path):
        if time.monotonic() >= t_end:
            return False
        time.sleep(0.1)
    return True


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
        """Start one node in its own process group (a restart replaces the ended one).

        On Linux the node also gets SIGINT if ``lfh up`` itself dies without
        stopping it (SIGKILL, a crash): its own clean stop runs (a driver's
        hold, the recorder's footer) instead of a node left running alone.
        """
        proc = subprocess.Popen(cmd, start_new_session=True, preexec_fn=_interrupt_with_parent)
        ended = [i for i, (n, p) in enumerate(self.procs) if n == name and p.poll() is not None]
        if ended:
            self.procs[ended[0]] = (name, proc)
        else:
            self.procs.append((name, proc))
        print(f"lfh up: started {name} (pid {proc.pid})", file=sys.stderr, flush=True)
        return proc

    def exited(self) -> list[tuple[str, int]]:
        """Nodes that have ended, with their exit codes."""
        return [(n, p.returncode) for n, p in self.procs if p.poll() is not None]

    def stop(self, grace_s: float) -> dict[str, int]:
        """SIGINT every node (recorder, then router last), wait ``grace_s`` each, then kill."""
        last = ("record", "router")
        groups = [[x for x in reversed(self.procs) if x[0] not in last]]
        groups += [[x for x in self.procs if x[0] == n] for n in last]
        codes: dict[str, int] = {}
        for group in (g for g in groups if g):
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


def _interrupt_with_parent() -> None:
    """In the child, before exec: SIGINT when the parent dies (``PR_SET_PDEATHSIG``; Linux)."""
    if not sys.platform.startswith("linux"):
        return
    import ctypes

    try:
        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(1, int(signal.SIGINT), 0, 0, 0)   # PR_SET_PDEATHSIG = 1
    except (OSError, AttributeError):   # no prctl: the node outlives a killed lfh up
        pass


class Restarts:
    """Restart budget of each node: ``max_restarts`` within ``window_s`` (monotonic time)."""

    def __init__(self, max_restarts: int, window_s: float) -> None:
        self.max_restarts = int(max_restarts)
        self.window_s = float(window_s)
        self._times: dict[str, collections.deque[float]] = {}
        #: restarts made per node
        self.count: dict[str, int] = {}

    def allow(self, node: str, now: float) -> bool:
        """Whether ``node`` may restart at ``now``; counts the restart if so."""
        times = self._times.setdefault(node, collections.deque())
        while times and now - times[0] > self.window_s:
            times.popleft()
        if len(times) >= self.max_restarts:
            return False
        times.append(now)
        self.count[node] = self.count.get(node, 0) + 1
        return True


def restart_folder(out: Path, n: int) -> Path:
    """Return the recording folder of a recorder's ``n``-th restart, ``<out>-r<n>``."""
    return out.with_name(f"{out.name}-r{n}")


def router_command(rig: Any, host: str) -> list[str]:
    """Command line of ``host``'s Zenoh router process (``python -m lfh_casadi.cli.up``)."""
    return [sys.executable, "-m", "lfh_casadi.cli.up", "--router", str(rig.path), host]


def host_socket(rig: Any, host: str) -> Path:
    """Path of the Unix socket ``host``'s router listens on for the host's own nodes.

    ``$XDG_RUNTIME_DIR/lfh/<robot>-<host>.sock``, or ``/tmp/lfh-<uid>/...``
    without it: in a folder only this user may open (mode 0700), so only
    this user's processes on this machine reach it.
    """
    rig.host(host)
    base = os.environ.get("XDG_RUNTIME_DIR")
    folder = Path(base) / "lfh" if base else Path(f"/tmp/lfh-{os.getuid()}")
    path = folder / f"{rig.robot}-{host}.sock"
    if len(os.fsencode(path)) > SOCKET_PATH_MAX:
        raise ValidationError("XDG_RUNTIME_DIR", f"the router's socket path {str(path)!r} is "
                                                 f"longer than {SOCKET_PATH_MAX} bytes; use a "
                                                 f"shorter XDG_RUNTIME_DIR or robot id")
    return path


def local_endpoint(rig: Any, host: str) -> str:
    """Return the endpoint the nodes of ``host`` connect to: its router's Unix socket."""
    return f"unixsock-stream/{host_socket(rig, host)}"


def prepare_socket(path: Path) -> None:
    """Make the socket's folder (mode 0700) and remove a socket no router listens on.

    Raises
    ------
    ValidationError
        When a router already listens there, or the folder is another user's
        or open to others.
    """
    import stat

    folder = path.parent
    folder.mkdir(mode=0o700, parents=True, exist_ok=True)
    st = folder.stat()
    if st.st_uid != os.getuid() or stat.S_IMODE(st.st_mode) & 0o077:
        raise ValidationError("socket", f"{str(folder)!r} must be this user's and closed to "
                                        f"others (mode 0700): the host's nodes reach its "
                                        f"router there; remove it or chmod 700 it")
    if not path.exists():
        return
    if not _socket_accepts(path):
        path.unlink()    # left by a router that died: nothing listens on it
        return
    raise ValidationError("socket", f"a router already listens on {str(path)!r}: is this "
                                    f"host's part of the rig running already?")


def router_settings(rig: Any, host: str) -> Any:
    """Bus settings of ``host``'s router: listens on its endpoint, connects to the rig's router.

    It also listens on the host's Unix socket (:func:`host_socket`), for the
    host's own nodes.
    """
    from bridge.config import BusSettings

    h = rig.host(host)
    connect = () if host == rig.router else (rig.hosts[rig.router].endpoint,)
    return BusSettings(mode="router", listen=(h.endpoint, local_endpoint(rig, host)),
                       connect=connect, security=rig.bus_security(host))


def host_node_command(name: str, rig: Any, host: str, out: Path | None = None) -> list[str]:
    """Return the command line of node ``name`` on ``host``: a client of the host's router.

    Clients, not peers: the router routes every message, so two nodes of one
    host need no direct link (peers would gossip loopback locators whose TLS
    name checks fail). A node reaches its router over the host's Unix socket
    (:func:`local_endpoint`): no TCP, no TLS on the machine itself. With
    ``[security]`` the node gets the host's TLS files and the rig's access
    policy (``bridge.config.security_args``, which trusts the socket's links
    as the host's own) and ``--robot``.
    """
    from bridge.config import security_args

    cmd = node_command(name, rig, None, local_endpoint(rig, host), out) + ["--mode", "client"]
    if name == "record":
        cmd += ["--host", host]    # its [record] scope
    security = rig.bus_security(host)
    if security is not None:
        if name not in rig.drivers:
            cmd += ["--robot", rig.robot]
        cmd += security_args(security)
    return cmd


def clock_reply(host: str, now_ns: int, counters: dict[str, int] | None = None) -> bytes:
    """Payload of a clock reply: a :class:`~bridge.messages.Status` stamped with ``now_ns``.

    ``counters``: the router's refusal counts (:class:`bridge.audit.AccessAudit`).
    """
    from bridge import messages as M

    return M.encode(M.Status(host, counters=counters or {}, message="clock", stamp_ns=now_ns))


def serve_router(rig: Any, host: str, clock: Any = time.time_ns) -> int:
    """Run ``host``'s Zenoh router until SIGINT/SIGTERM; answer its clock queries.

    The router listens on the host's endpoint; a host other than the rig's
    ``router`` also connects to the router host. Queries on
    ``lfh/<robot>/clock/<host>`` get a ``Status`` whose ``stamp_ns`` is this
    host's wall clock (``clock()``) when the query arrived. A router with the
    rig's ``[security]`` (and ``audit``, the default) counts what its mutual
    TLS and access control refuse
    (:class:`bridge.audit.AccessAudit`: ``tls/refused``, ``acl/denied``,
    ``acl/denied/<action>``), says the first of each kind on stderr, and puts
    the counts into its clock replies (``lfh status`` prints them per host).
    """
    import threading

    import zenoh

    settings = router_settings(rig, host)
    prepare_socket(host_socket(rig, host))
    stop = threading.Event()

    def on_signal(_sig: int, _frame: Any) -> None:
        stop.set()

    signal.signal(signal.SIGINT, on_signal)
    signal.signal(signal.SIGTERM, on_signal)
    key = rig.keys.clock(host)
    audit = None
    if settings.security is not None and rig.security is not None and rig.security.audit:
        from bridge.audit import AccessAudit

        said: set[str] = set()

        def on_refusal(counter: str, detail: str) -> None:
            if counter not in said:
                said.add(counter)
                print(f"lfh up: router {host} refused: {counter} {detail} (counted; "
                      "lfh status shows the counts)", file=sys.stderr, flush=True)

        audit = AccessAudit(on_refusal=on_refusal).start()

    def on_query(query: Any) -> None:
        try:
            query.reply(key, clock_reply(host, clock(),
                                         audit.counters() if audit is not None else None))
        except Exception:  # noqa: BLE001 - a failed reply must not stop the router
            pass

    session = zenoh.open(settings.to_zenoh())
    try:
        queryable = session.declare_queryable(key, on_query)
        print(f"lfh up: router of host {host} on {', '.join(settings.listen)}"
              + (f", connected to {settings.connect[0]}" if settings.connect else ""),
              file=sys.stderr, flush=True)
        while not stop.wait(0.2):
            pass
        queryable.undeclare()
    finally:
        session.close()
    print(f"lfh: router {host} stopped", file=sys.stderr, flush=True)
    return 0

#: where Linux (6.15 and later) keeps the ceiling of TCP's retransmission timeout
TCP_RTO_MAX_SYSCTL = Path("/proc/sys/net/ipv4/tcp_rto_max_ms")
#: the ceiling a host of a multi-host rig should have [ms] (the sysctl's own minimum)
TCP_RTO_MAX_WANT_MS = 1000


def tcp_rto_advice(path: Path = TCP_RTO_MAX_SYSCTL) -> str | None:
    """Return a warning when this host's TCP would keep a rig's link silent long after it heals.

    After a cut, TCP resends only when its retransmission timeout expires,
    and the timeout doubles per attempt (0.2, 0.4, ... 120 s by default), so
    a link that heals after 2 s can stay silent for another second or more
    (docs/rig.md, "Faults across hosts"). ``None`` when the ceiling is at
    most :data:`TCP_RTO_MAX_WANT_MS`.
    """
    try:
        value = int(path.read_text().split()[0])
    except FileNotFoundError:
        return (f"this kernel has no {path} (Linux 6.15 and later): after a link cut, "
                "the bus between hosts can stay silent for seconds after the link returns "
                "(TCP retransmission backoff)")
    except (OSError, ValueError, IndexError):
        return None
    if value <= TCP_RTO_MAX_WANT_MS:
        return None
    return (f"net.ipv4.tcp_rto_max_ms is {value}: after a link cut the bus between hosts "
            f"stays silent until TCP's next retransmission, up to {value / 1000:g} s after "
            f"the link returns; set it with 'sysctl -w net.ipv4.tcp_rto_max_ms="
            f"{TCP_RTO_MAX_WANT_MS}' on every host of the rig (it applies to connections "
            "opened afterwards)")


def run(args: argparse.Namespace) -> int:
    """Run ``lfh up``."""
    from lfh_casadi.cli.rig import load_rig, sim_rig_path

    rig_path = (args.rig or sim_rig_path()).resolve()
    rig = load_rig(rig_path)
    if args.check:
        return print_check(rig)
    host = None
    try:
        if args.host is not None:
            host = rig.host(args.host)
            host_socket(rig, host.name)    # a path the kernel takes
        elif rig.hosts:
            raise ValidationError("host", f"the rig spans hosts {sorted(rig.hosts)}: start "
                                          f"one host's part with --host NAME")
    except ValidationError as exc:
        print(f"lfh up: error: {exc}", file=sys.stderr)
        return 2
    if host is not None and (advice := tcp_rto_advice()) is not None:
        print(f"lfh up: warning: {advice}", file=sys.stderr)
    nodes = host.nodes if host is not None else rig.nodes
    names = [n for n in nodes if (not args.only or n in args.only)
             and not (args.no_record and n == "record")]
    if not names and host is None:
        print("lfh up: no nodes to start", file=sys.stderr)
        return 2
    procs = Rig()
    stopping = False
    restarts = Restarts(rig.supervise.max_restarts, rig.supervise.restart_window_s)
    commands: dict[str, list[str]] = {}
    out = Path(args.out) if args.out is not None else None

    def on_signal(_sig: int, _frame: Any) -> None:
        raise KeyboardInterrupt

    old_term = signal.signal(signal.SIGTERM, on_signal)
    # own SIGINT handler too: a process started with SIGINT ignored (a
    # background job, some CI runners) would otherwise never see Ctrl-C
    old_int = signal.signal(signal.SIGINT, on_signal)
    t_end = time.monotonic() + args.seconds if args.seconds > 0 else float("inf")
    failed = False
    try:
        if host is not None:
            commands["router"] = router_command(rig, host.name)
            procs.start("router", commands["router"])
            sock = host_socket(rig, host.name)
            if not (wait_for_port(host.endpoint, 30.0) and wait_for_socket(sock, 10.0)):
                print(f"lfh up: the router of host {host.name} does not listen on "
                      f"{host.endpoint} and {sock}", file=sys.stderr)
                failed = True
        for i, name in enumerate(names if not failed else ()):
            if host is not None:  # every node connects to its host's router
                commands[name] = host_node_command(name, rig, host.name, out)
            else:
                listen = rig.endpoint if i == 0 else None
                connect = None if i == 0 else rig.endpoint
                commands[name] = node_command(name, rig, listen, connect, out)
            procs.start(name, commands[name])
            if host is None and i == 0 and not wait_for_port(rig.endpoint, 30.0):
                print(f"lfh up: {name} does not listen on {rig.endpoint}", file=sys.stderr)
                failed = True
                break
        where = f" host {host.name}" if host is not None else ""
        print(f"lfh up: rig {rig.robot}{where} running ({', '.join(names) or 'router only'}); "
              f"Ctrl-C stops it", file=sys.stderr, flush=True)
        while not failed and time.monotonic() < t_end:
            failed, done = supervise_once(procs, rig, restarts, commands, out)
            if done:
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


def supervise_once(procs: Rig, rig: Any, restarts: Restarts, commands: dict[str, list[str]],
                   out: Path | None) -> tuple[bool, bool]:
    """Handle the nodes that ended since the last call; return ``(failed, stop the rig)``.

    A node whose policy is ``restart`` is started again (a recorder into a new
    folder) while its budget lasts; any other ending stops the rig, failed
    unless every ended node exited with 0.
    """
    ended = procs.exited()
    if not ended:
        return False, False
    stop = []
    for name, code in ended:
        print(f"lfh up: {name} exited with code {code}", file=sys.stderr, flush=True)
        if rig.supervise.policy(name) != "restart":
            stop.append((name, code))
            continue
        if not restarts.allow(name, time.monotonic()):
            print(f"lfh up: {name} ended {restarts.max_restarts + 1} times within "
                  f"{restarts.window_s:g} s; giving up ([supervise] max_restarts, "
                  f"restart_window_s): stopping the rig", file=sys.stderr, flush=True)
            stop.append((name, code or 1))
            continue
        cmd = commands[name]
        if name == "record":
            n = restarts.count[name]
            base = out if out is not None else Path(rig.record.path_for(rig.robot))
            folder = str(restart_folder(base, n))
            i = 1 + cmd.index("lfh_casadi.cli.record")
            if out is not None:    # lfh up's --out, replaced
                cmd = [*cmd[:i], folder, *cmd[i + 1:]]
            else:
                cmd = [*cmd[:i], folder, *cmd[i:]]
        print(f"lfh up: restarting {name} ([supervise] {name} = \"restart\")",
              file=sys.stderr, flush=True)
        procs.start(name, cmd)
    if stop:
        return any(code != 0 for _, code in stop), True
    return False, False


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m lfh_casadi.cli.up --router RIG HOST``: one host's router (started by lfh up)."""
    from lfh_casadi.cli.rig import load_rig

    p = argparse.ArgumentParser(prog="python -m lfh_casadi.cli.up",
                                description="run one host's Zenoh router of a rig")
    p.add_argument("--router", nargs=2, metavar=("RIG", "HOST"), required=True)
    args = p.parse_args(argv)
    rig_path, host = args.router
    try:
        return serve_router(load_rig(rig_path), host)
    except ValidationError as exc:    # e.g. its socket taken by a router still running
        print(f"lfh up: router {host}: error: {exc}", file=sys.stderr)
        return 2


# ---------------------------------------------------------------- lfh up --check


def _driver_args(name: str, rig: Any) -> argparse.Namespace:
    """Return the driver's arguments as its own parser reads them (``ValueError`` if refused)."""
    import contextlib
    import importlib
    import io

    from drivers.registry import DRIVERS

    module_name, _ = DRIVERS[name].split(":")
    module = importlib.import_module(module_name)
    if module_name == "drivers.devices.node":
        parser = module.build_parser(f"lfh run {name}", name == "keyboard")
    else:
        parser = module.build_parser()
    err = io.StringIO()
    try:
        with contextlib.redirect_stderr(err):
            return parser.parse_args([*rig.drivers[name].args, "--robot", rig.robot])
    except SystemExit:
        lines = [ln for ln in err.getvalue().splitlines() if "error:" in ln]
        raise ValueError(lines[-1].split("error:", 1)[1].strip() if lines
                         else "refused") from None


def _library(module: str) -> str | None:
    """``None`` if ``module`` imports, else the reason."""
    import importlib.util

    try:
        return None if importlib.util.find_spec(module) is not None else "not installed"
    except (ImportError, ValueError) as exc:
        return str(exc)


def _hd_library(path: str | None) -> tuple[str, str | None]:
    """Return the OpenHaptics library a ``touch`` driver loads and why it is missing (or None)."""
    import ctypes.util
    import os

    lib = path or os.environ.get("LFH_HD_LIB") or ""
    if lib:
        return lib, None if Path(lib).exists() else "file not found"
    found = ctypes.util.find_library("HD")
    return (found or "libHD.so"), None if found else (
        "not on the loader's path; install OpenHaptics or pass --hd-lib PATH (or $LFH_HD_LIB)")


def check_rig(rig: Any) -> tuple[list[str], list[str], list[str]]:
    """Say what each node of ``rig`` needs, and what is missing or inconsistent.

    Returns
    -------
    needs, warnings, errors
        Lines to print: one block per node; warnings (the rig can start);
        errors (it cannot, or a timeout cannot hold), each naming the field.
    """
    from drivers.registry import DRIVERS, EXTRAS

    needs: list[str] = []
    warnings: list[str] = []
    errors: list[str] = []
    #: key -> [(publisher, rate_hz or None)]
    pubs: dict[str, list[tuple[str, float | None]]] = {}
    waits: list[tuple[str, str, str]] = []   # (node, key, the timeout field watching it)

    def publishes(node: str, key: str, rate: float | None) -> None:
        pubs.setdefault(key, []).append((node, rate))

    for name in rig.nodes:
        lines: list[str] = []
        if name == "haptic":
            h = rig.haptic
            lines += ["device: none (the force goes to the device node over the bus)",
                      f"waits for: cmd_vel (device_timeout_s = {h.device_timeout_s:g} s), "
                      f"state and constraints (stale_s = {h.stale_s:g} s)"]
            waits += [(name, "cmd_vel", f"haptic.device_timeout_s={h.device_timeout_s}"),
                      (name, "state", f"haptic.stale_s={h.stale_s}"),
                      (name, "constraints", f"haptic.stale_s={h.stale_s}")]
            lines.append(f"groups: {', '.join(rig.gains.group_names)}")
        elif name == "sim":
            lib = "mujoco" if rig.sim.simulator.startswith("mujoco") else None
            lines.append(f"library: {lib or 'none beyond numpy'} ({rig.sim.simulator})")
            if lib and _library(lib):
                errors.append(f"sim.simulator: {rig.sim.simulator!r} needs {lib} "
                              f"({_library(lib)}): pip install -e '.[sim]'")
            publishes(name, "state", 100.0)
            if rig.sim.simulator == "mujoco-fpv":  # images and camera pose; the fpv node's rows
                publishes(name, "pose", rig.sim.camera_hz)
            else:
                publishes(name, "constraints", rig.sim.constraints_hz)
            if rig.sim.camera_hz > 0:
                publishes(name, "image", rig.sim.camera_hz)
            waits.append((name, "cmd_vel", f"sim.cmd_timeout_s={rig.sim.cmd_timeout_s}"))
        elif name == "stylus":
            lines.append("device: none (a scripted operator)")
            publishes(name, "cmd_vel", rig.stylus.rate_hz)
            if rig.stylus.loop == "servo":   # the haptic loop runs in this process
                h = rig.haptic
                lines.append(f"haptic loop: in this process (C servo at {rig.stylus.rate_hz:g} "
                             f"Hz); waits for: state and constraints (stale_s = "
                             f"{h.stale_s:g} s)")
                waits += [(name, "state", f"haptic.stale_s={h.stale_s}"),
                          (name, "constraints", f"haptic.stale_s={h.stale_s}")]
        elif name == "record":
            lines.append(f"folder: {rig.record.out} (a rosbag2 folder, MCAP storage)")
            for lib in ("rosbags", "mcap"):
                if _library(lib):
                    errors.append(f"record: needs {lib} ({_library(lib)}): "
                                  f"pip install -e '.[bus]'")
        elif name == "foxglove":
            f = rig.foxglove
            lines.append(f"library: foxglove-sdk; address: ws://{f.host}:{f.port}")
            if _library("foxglove"):
                errors.append("foxglove: needs foxglove-sdk (not installed): "
                              "pip install -e '.[viz]'")
        elif name == "mocap-state":
            m = rig.mocap_state
            lines += [f"waits for: pose/{m.body} (mocap at {m.mocap_rate_hz:g} Hz; "
                      f"max_gap_s = {m.filter.max_gap_s:g} s)",
                      f"publishes: state at {m.mocap_rate_hz:g} Hz"]
            publishes(name, "state", m.mocap_rate_hz)
            if m.filter.max_gap_s < TIMEOUT_PERIODS / m.mocap_rate_hz:
                errors.append(f"mocap-state.max_gap_s = {m.filter.max_gap_s:g} s is shorter "
                              f"than {TIMEOUT_PERIODS:g} mocap frames at mocap_rate_hz = "
                              f"{m.mocap_rate_hz:g} Hz: a dropped frame would lose the track")
            waits.append((name, f"pose/{m.body}", f"mocap-state.max_gap_s={m.filter.max_gap_s}"))
        elif name == "sdf":
            from bridge.nodes.sdf_constraints import load_world
            from lfh_casadi.errors import ValidationError

            sd = rig.sdf
            try:
                world = load_world(rig.world_path, rig.gains.group_names)
            except ValidationError as exc:
                errors.append(f"sdf.world: {exc}")
                world = None
            lines.append(f"world file: {rig.world_path}"
                         + (f" ({len(world.obstacles)} obstacles)" if world else ""))
            bodies = world.bodies if world else ()
            lines.append("waits for: state (state_stale_s = "
                         f"{sd.state_stale_s:g} s)" + "".join(f", pose/{b}" for b in bodies))
            lines.append(f"publishes: constraints at {sd.rate_hz:g} Hz")
            if not 30.0 <= sd.rate_hz <= 100.0:
                warnings.append(f"sdf.rate_hz = {sd.rate_hz:g} Hz is outside 30-100 Hz, "
                                "the range the haptic loop's rows are propagated over")
            publishes(name, "constraints", sd.rate_hz)
            waits.append((name, "state", f"sdf.state_stale_s={sd.state_stale_s}"))
            for b in bodies:
                waits.append((name, f"pose/{b}", ""))
        elif name == "fpv":
            from lfh_casadi.errors import ValidationError

            fp = rig.fpv
            try:
                fp.source_settings(rig.gains.group_names)
            except ValidationError as exc:
                errors.append(f"fpv.{exc.field}: {str(exc).split(': ', 1)[-1]}")
            lines += [f"waits for: image/{fp.depth_image}, image/{fp.labels_image}, "
                      f"pose/{fp.camera} (image_stale_s = {fp.image_stale_s:g} s)",
                      "publishes: constraints at the image rate"]
            publishes(name, "constraints", None)
            for key in (f"image/{fp.depth_image}", f"image/{fp.labels_image}", f"pose/{fp.camera}"):
                waits.append((name, key, ""))
        elif name in DRIVERS:
            device, addr_fields = DRIVER_NEEDS.get(name, ("?", ()))
            lines.append(f"device: {device}")
            try:
                args = _driver_args(name, rig)
            except ModuleNotFoundError as exc:
                errors.append(f"drivers.{name}: needs {exc.name} (not installed): "
                              f"pip install -e '.[{EXTRAS.get(name, 'bus')}]'")
                needs += [f"{name}:", *(f"  {ln}" for ln in lines)]
                continue
            except ValueError as exc:
                errors.append(f"drivers.{name}.args: lfh run {name} refuses them: {exc}")
                needs += [f"{name}:", *(f"  {ln}" for ln in lines)]
                continue
            addrs = [f"{f} = {_fmt_addr(getattr(args, f, None))}" for f in addr_fields]
            libs = list(DRIVER_LIBRARIES.get(name, ()))
            if name == "tello" and getattr(args, "video", False):
                libs.append("av")
                addrs.append(f"video_address = {_fmt_addr(args.video_address)}")
            if name == "touch":
                lib, why = _hd_library(getattr(args, "hd_lib", None))
                lines.append(f"library: {lib}" + (f" (MISSING: {why})" if why else ""))
                if why:
                    errors.append(f"drivers.touch: the OpenHaptics library {lib}: {why}")
            for lib in libs:
                why = _library(lib)
                lines.append(f"library: {lib}" + (f" (MISSING: {why})" if why else ""))
                if why:
                    errors.append(f"drivers.{name}: needs {lib} ({why}): "
                                  f"pip install -e '.[{EXTRAS.get(name, 'bus')}]'")
            if addrs:
                lines.append("address: " + ", ".join(addrs))
            rate = {"tello": 10.0, "mock": getattr(args, "state_rate", None),
                    "airsim": None, "mavlink": None}
            if name in rate and getattr(args, "no_state", False):
                lines.append("publishes: no state (--no-state)")
            elif name in rate:
                publishes(name, "state", rate[name])
                lines.append("publishes: state at " + (f"{rate[name]:g} Hz" if rate[name]
                                                       else "the vehicle's telemetry rate"))
            if name in ("touch", "keyboard"):
                publishes(name, "cmd_vel", float(getattr(args, "rate", 1000.0)))
                if getattr(args, "loop", "servo") == "servo":   # the haptic loop in the driver
                    h = rig.haptic
                    where = ("the OpenHaptics servo callback" if name == "touch"
                             else "a C timer thread")
                    lines.append(f"haptic loop: in this process (C servo in {where}); waits "
                                 f"for: state and constraints (stale_s = {h.stale_s:g} s)")
                    waits += [(name, "state", f"haptic.stale_s={h.stale_s}"),
                              (name, "constraints", f"haptic.stale_s={h.stale_s}")]
            if name == "natnet":
                publishes(name, "pose", None)
                lines.append("publishes: pose/<body> at Motive's rate")
            if name == "airsim":
                publishes(name, "image", None)
                publishes(name, "pose", None)
        needs += [f"{name}:", *(f"  {ln}" for ln in lines)]

    for node, key, timeout in waits:
        family = key.split("/", 1)[0]
        sources = [(n, r) for n, r in pubs.get(family, []) if n != node]
        if not sources:
            warnings.append(f"{node}: nothing in this rig publishes {key}; it must come from "
                            f"another machine on the bus")
            continue
        # (once, for the haptic loop: the remote one, or the servo of a device node)
        if family == "state" and len(sources) > 1 and timeout.startswith("haptic."):
            warnings.append(f"state: published by {' and '.join(n for n, _ in sources)}; every "
                            f"consumer sees both streams interleaved; give the vehicle driver "
                            f"--no-state where mocap-state provides it")
        if not timeout:
            continue
        if family == "state" and any(n == "mocap-state" for n, _ in sources):
            sources = [(n, r) for n, r in sources if n == "mocap-state"]  # the rig's estimate
        field_name, value = timeout.split("=")
        limit = float(value)
        for src, rate in sources:
            if rate and limit < TIMEOUT_PERIODS / rate:
                errors.append(f"{field_name} = {limit:g} s is shorter than "
                              f"{TIMEOUT_PERIODS:g} periods of {key} from {src} ({rate:g} Hz, "
                              f"{TIMEOUT_PERIODS / rate:g} s): one late message would trip it; "
                              f"raise it or feed {key} faster")
    return needs, warnings, errors


def _is_loopback(endpoint: str) -> bool:
    from bridge.security import is_loopback

    return is_loopback(endpoint)


def _fmt_addr(value: Any) -> str:
    if isinstance(value, tuple) and len(value) == 2:
        return f"{value[0]}:{value[1]}"
    return "default" if value is None else str(value)


def print_check(rig: Any) -> int:
    """Print :func:`check_rig` for ``lfh up --check``; 0 when nothing is missing."""
    needs, warnings, errors = check_rig(rig)
    print(f"rig {rig.path}: robot {rig.robot}, endpoint {rig.endpoint}, nodes "
          f"{', '.join(rig.nodes)}")
    blocks: dict[str, list[str]] = {}
    name = ""
    for line in needs:  # "node:" then its indented lines
        if not line.startswith(" "):
            name = line.rstrip(":")
        blocks.setdefault(name, []).append(line)
    for h in rig.hosts.values():
        role = "the rig's router" if h.name == rig.router else f"router -> {rig.router}"
        print(f"host {h.name} ({h.endpoint}, {role}): lfh up RIG --host {h.name}")
        for n in h.nodes:
            for line in blocks.get(n, []):
                print(f"    {line}")
        if rig.security is not None:
            files = (rig.security.cert(h.name), rig.security.key(h.name))
            if h.name == rig.router:
                files = (rig.security.ca, *files)
            for f in files:
                if not Path(f).is_file():
                    errors.append(f"security: {h.name} needs {f} (not found): make the "
                                  f"rig's certificates with `lfh certs RIG --out DIR`")
        elif not all(_is_loopback(e) for e in (h.endpoint, rig.endpoint)):
            errors.append(f"hosts.{h.name}.endpoint: {h.endpoint} is beyond loopback: the "
                          f"bus there needs a [security] table (lfh certs RIG --out DIR)")
    if not rig.hosts:
        for line in needs:
            print(f"  {line}")
    for w in warnings:
        print(f"warning: {w}")
    for e in errors:
        print(f"error: {e}")
    print("lfh up --check: " + ("ok" if not errors else f"{len(errors)} problem(s)"))
    return 1 if errors else 0


if __name__ == "__main__":
    sys.exit(main())
