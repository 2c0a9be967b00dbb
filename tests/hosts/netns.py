"""Emulated hosts for the multi-host tests: Linux network namespaces joined by veth pairs.

:class:`HostNet` makes one namespace per host and a hub namespace holding a
Linux bridge; each host's ``eth0`` is one end of a veth pair whose other end
is a port of that bridge, with an address ``10.<net>.0.<i>/24``. Nothing is
routed beyond the bridge: the addresses exist only inside these namespaces.

Faults act on a host's ``eth0``: :meth:`HostNet.netem` (``tc qdisc ... netem
delay/loss``), :meth:`HostNet.partition` / :meth:`HostNet.heal`
(``ip link set down/up``). With ``link="emulator"`` (or ``"auto"`` on a
kernel without ``sch_netem``) there is no bridge: the user-space link
emulator (:mod:`tests.hosts.linkemu`) joins the hosts through a TUN device
in each (``lfhtun0``, holding the host's address), and delay, loss and
partitions are its settings (:attr:`HostNet.impair` says which is in use).
:meth:`HostNet.close` kills what still runs in the namespaces (and the
emulator) and deletes them (their veths go with them), safe to call twice; the ``hostnet``
fixtures call it in ``finally``.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import signal
import subprocess
import sys
import threading
from collections.abc import Sequence
from pathlib import Path

#: the device the link emulator makes in each host (``tests.hosts.linkemu.TUN_NAME``)
TUN_NAME = "lfhtun0"
#: the sysctl that bounds TCP's retransmission backoff (per network namespace)
RTO_MAX_SYSCTL = "/proc/sys/net/ipv4/tcp_rto_max_ms"
#: the repository (this file is loaded by path from scripts/bench_hosts.py too)
REPO_ROOT = Path(__file__).resolve().parents[2]


def netns_unavailable() -> str | None:
    """The reason network namespaces cannot be made here, or ``None`` when they can."""
    if not sys.platform.startswith("linux"):
        return "network namespaces need Linux"
    if os.geteuid() != 0:
        return "network namespaces need root (CI runs these tests as root)"
    for tool in ("ip", "tc"):
        if shutil.which(tool) is None:
            return f"the {tool!r} tool (iproute2) is not installed"
    probe = f"lfhprobe{os.getpid()}"
    r = subprocess.run(["ip", "netns", "add", probe], capture_output=True, text=True)
    if r.returncode != 0:
        return f"ip netns add failed: {r.stderr.strip()}"
    subprocess.run(["ip", "netns", "del", probe], capture_output=True)
    r = subprocess.run(["tc", "qdisc", "show"], capture_output=True, text=True)
    if r.returncode != 0:
        return f"tc does not run: {r.stderr.strip()}"
    return None


def netem_unavailable() -> str | None:
    """The reason ``tc netem`` (delay, loss) cannot be used here, or ``None`` when it can.

    Some kernels (a minimal VM's) are built without ``sch_netem``.
    """
    probe = f"lfhnetem{os.getpid()}"
    r = subprocess.run(["ip", "netns", "add", probe], capture_output=True, text=True)
    if r.returncode != 0:
        return f"ip netns add failed: {r.stderr.strip()}"
    try:
        _run("ip", "-n", probe, "link", "add", "v0", "type", "veth", "peer", "name", "v1")
        r = subprocess.run(["ip", "netns", "exec", probe, "tc", "qdisc", "add", "dev", "v0",
                            "root", "netem", "delay", "1ms"], capture_output=True, text=True)
        if r.returncode != 0:
            return f"tc netem is not available in this kernel ({r.stderr.strip()})"
        return None
    except RuntimeError as exc:
        return str(exc)
    finally:
        subprocess.run(["ip", "netns", "del", probe], capture_output=True)


def _run(*cmd: str) -> None:
    r = subprocess.run(cmd, capture_output=True, text=True)
    if r.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd)}: {r.stderr.strip()}")


class HostNet:
    """Hosts as network namespaces on one bridge (see the module docstring).

    Parameters
    ----------
    hosts
        Host names, in address order: the first is ``10.<net>.0.1``.
    net
        Second octet of the hosts' subnet.
    link
        ``"bridge"`` (veths on a Linux bridge; faults by ``tc netem`` and
        ``ip link``), ``"emulator"`` (the user-space link emulator) or
        ``"auto"`` (the bridge where ``tc netem`` exists, else the emulator).
    tcp_rto_max_ms
        The hosts' ``net.ipv4.tcp_rto_max_ms`` (Linux 6.15 and later; the
        kernel's default is 120000): the longest a TCP connection waits
        between two retransmissions, so how long after a partition heals a
        connection carries data again. ``None`` leaves the kernel's default.

    Attributes
    ----------
    impair
        What delays and drops packets: ``"tc netem"`` or ``"linkemu"``.
    """

    def __init__(self, hosts: Sequence[str], net: int = 77, link: str = "bridge",
                 tcp_rto_max_ms: int | None = None) -> None:
        if link not in ("bridge", "emulator", "auto"):
            raise ValueError(f"link: expected 'bridge', 'emulator' or 'auto', got {link!r}")
        if link == "auto":
            link = "bridge" if netem_unavailable() is None else "emulator"
        self.link = link
        self.impair = "tc netem" if link == "bridge" else "linkemu"
        tag = f"{os.getpid() % 100000}"
        self.tag = tag
        self.hub = f"lfhhub{tag}"
        self.ns = {h: f"lfh{h[:6]}{tag}" for h in hosts}
        self.addr = {h: f"10.{net}.0.{i + 1}" for i, h in enumerate(hosts)}
        self._made: list[str] = []
        self._emu: subprocess.Popen | None = None
        try:
            if link == "bridge":
                self._build(hosts)
            else:
                self._build_emulated(hosts)
            if tcp_rto_max_ms is not None:
                if not Path(RTO_MAX_SYSCTL).exists():
                    raise RuntimeError(f"tcp_rto_max_ms: this kernel has no {RTO_MAX_SYSCTL} "
                                       f"(Linux 6.15 and later)")
                for h in hosts:
                    _run(*self.exec_prefix(h), "sysctl", "-qw",
                         f"net.ipv4.tcp_rto_max_ms={int(tcp_rto_max_ms)}")
        except BaseException:
            self.close()
            raise

    def _build_emulated(self, hosts: Sequence[str]) -> None:
        for h in hosts:
            _run("ip", "netns", "add", self.ns[h])
            self._made.append(self.ns[h])
            _run("ip", "-n", self.ns[h], "link", "set", "lo", "up")
        self._emu = subprocess.Popen(
            [sys.executable, "-m", "tests.hosts.linkemu",
             *(f"{self.ns[h]}={self.addr[h]}" for h in hosts)],
            cwd=REPO_ROOT, env={**os.environ, "PYTHONPATH": str(REPO_ROOT)},
            stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
        line = self._emu.stdout.readline().strip()
        if line != "ready":
            raise RuntimeError(f"the link emulator did not start (said {line!r})")
        for h in hosts:
            ns = self.ns[h]
            _run("ip", "-n", ns, "addr", "add", f"{self.addr[h]}/24", "dev", TUN_NAME)
            _run("ip", "-n", ns, "link", "set", TUN_NAME, "up")

    def emulator(self, line: str) -> str:
        """Send one command line to the link emulator (``link="emulator"``); its answer."""
        if self._emu is None or self._emu.poll() is not None:
            raise RuntimeError("no link emulator runs (HostNet(link='emulator') starts one)")
        self._emu.stdin.write(line + "\n")
        self._emu.stdin.flush()
        answer = self._emu.stdout.readline().strip()
        if answer.startswith("error") or not answer:
            raise RuntimeError(f"link emulator: {answer or 'no answer'}")
        return answer

    def emulator_stats(self) -> dict:
        """The link emulator's counters, CPU time [s] and own latency (``late_us`` p50, p99)."""
        return json.loads(self.emulator("stats"))

    def _build(self, hosts: Sequence[str]) -> None:
        _run("ip", "netns", "add", self.hub)
        self._made.append(self.hub)
        _run("ip", "-n", self.hub, "link", "add", "br0", "type", "bridge")
        _run("ip", "-n", self.hub, "link", "set", "br0", "up")
        for i, h in enumerate(hosts):
            ns = self.ns[h]
            _run("ip", "netns", "add", ns)
            self._made.append(ns)
            _run("ip", "-n", ns, "link", "set", "lo", "up")
            peer = f"p{i}h{self.tag}"[:15]
            _run("ip", "-n", ns, "link", "add", "eth0", "type", "veth", "peer", "name", peer,
                 "netns", self.hub)
            _run("ip", "-n", self.hub, "link", "set", peer, "master", "br0")
            _run("ip", "-n", self.hub, "link", "set", peer, "up")
            _run("ip", "-n", ns, "addr", "add", f"{self.addr[h]}/24", "dev", "eth0")
            _run("ip", "-n", ns, "link", "set", "eth0", "up")

    def endpoint(self, host: str, port: int) -> str:
        """Zenoh TCP endpoint of ``host`` on ``port``."""
        return f"tcp/{self.addr[host]}:{port}"

    def exec_prefix(self, host: str) -> list[str]:
        """Command prefix that runs a program inside ``host``'s namespace."""
        return ["ip", "netns", "exec", self.ns[host]]

    def popen(self, host: str, cmd: Sequence[str], **kw) -> subprocess.Popen:
        """Start ``cmd`` inside ``host``'s namespace (repository root, PYTHONPATH set)."""
        env = {**os.environ, "PYTHONPATH": str(REPO_ROOT), **kw.pop("env", {})}
        return subprocess.Popen([*self.exec_prefix(host), *cmd], cwd=kw.pop("cwd", REPO_ROOT),
                                env=env, **kw)

    def netem(self, host: str, delay_ms: float = 0.0, loss_pct: float = 0.0,
              jitter_ms: float = 0.0) -> None:
        """Delay and/or drop packets leaving ``host``; zeros remove it.

        ``tc netem`` on the bridge, the link emulator's settings otherwise
        (see :attr:`impair`). ``jitter_ms``: the delay varies uniformly by
        that much either way.
        """
        if self._emu is not None:
            self.emulator(f"set {self.addr[host]} {delay_ms:g} {jitter_ms:g} {loss_pct:g}")
            return
        ns = self.ns[host]
        subprocess.run(["ip", "netns", "exec", ns, "tc", "qdisc", "del", "dev", "eth0", "root"],
                       capture_output=True)
        if delay_ms <= 0 and loss_pct <= 0:
            return
        cmd = ["ip", "netns", "exec", ns, "tc", "qdisc", "add", "dev", "eth0", "root", "netem"]
        if delay_ms > 0:
            cmd += ["delay", f"{delay_ms:g}ms"]
            if jitter_ms > 0:
                cmd += [f"{jitter_ms:g}ms", "distribution", "uniform"]
        if loss_pct > 0:
            cmd += ["loss", f"{loss_pct:g}%"]
        _run(*cmd)

    def partition(self, host: str) -> None:
        """Cut ``host`` off the others.

        On the bridge its ``eth0`` goes down (the host's sends fail at once);
        with the emulator every packet from or to it is dropped (its device
        stays up, as with a cable pulled at a switch).
        """
        if self._emu is not None:
            self.emulator(f"partition {self.addr[host]}")
            return
        _run("ip", "-n", self.ns[host], "link", "set", "eth0", "down")

    def heal(self, host: str) -> None:
        """Join ``host`` again."""
        if self._emu is not None:
            self.emulator(f"heal {self.addr[host]}")
            return
        _run("ip", "-n", self.ns[host], "link", "set", "eth0", "up")

    def close(self) -> None:
        """Kill whatever still runs in the namespaces made (and the emulator), then delete them."""
        if self._emu is not None:
            if self._emu.poll() is None:
                self._emu.kill()
            self._emu.wait(10)
            self._emu = None
        for ns in self._made:
            r = subprocess.run(["ip", "netns", "pids", ns], capture_output=True, text=True)
            for pid in r.stdout.split():
                try:
                    os.kill(int(pid), signal.SIGKILL)
                except (ProcessLookupError, ValueError):
                    pass
        while self._made:
            subprocess.run(["ip", "netns", "del", self._made.pop()], capture_output=True)

    def __enter__(self) -> HostNet:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class HostProcesses:
    """The processes a namespace test starts, the lines they print, and their stop.

    ``up`` and ``probe`` start ``lfh up RIG --host H`` and ``tests.hosts.probe``
    in a host's namespace, with a thread collecting what each prints;
    :meth:`stop` (call it in ``finally``) sends SIGINT to what still runs (``lfh
    up`` stops its nodes on it) and kills what does not end within 30 s.
    """

    def __init__(self, net: HostNet) -> None:
        self.net = net
        self.procs: list[subprocess.Popen] = []
        self.threads: list[threading.Thread] = []

    def start(self, host: str, cmd: Sequence[str], lines: list[str] | None = None,
              **kw) -> subprocess.Popen:
        """Start ``cmd`` in ``host``'s namespace; collect its stdout into ``lines`` if given."""
        if lines is not None:
            kw.setdefault("stdout", subprocess.PIPE)
            kw.setdefault("text", True)
        p = self.net.popen(host, cmd, **kw)
        self.procs.append(p)
        if lines is not None:
            t = threading.Thread(target=lambda: lines.extend(p.stdout), daemon=True)
            t.start()
            self.threads.append(t)
        return p

    def up(self, host: str, rig_file: Path, tmp: Path, lines: list[str]) -> subprocess.Popen:
        """``lfh up RIG --host HOST --out TMP/HOST-flight`` (stdout and stderr into ``lines``)."""
        return self.start(host, [sys.executable, "-m", "lfh_casadi.cli.main", "up",
                                 str(rig_file), "--host", host,
                                 "--out", str(tmp / f"{host}-flight")],
                          lines, cwd=tmp, stderr=subprocess.STDOUT)

    def probe(self, host: str, rig_file: Path, lines: list[str],
              seconds: float = 300) -> subprocess.Popen:
        """``tests.hosts.probe`` on ``host`` (its JSON into ``lines``), once it says ready."""
        p = self.net.popen(host, [sys.executable, "-m", "tests.hosts.probe", str(rig_file),
                                  host, f"{seconds:g}"],
                           stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
        self.procs.append(p)
        assert p.stdout.readline().strip() == "ready"
        t = threading.Thread(target=lambda: lines.extend(p.stdout), daemon=True)
        t.start()
        self.threads.append(t)
        return p

    def join_readers(self, timeout_s: float = 10.0) -> None:
        """Wait for the reader threads (their processes have ended)."""
        for t in self.threads:
            t.join(timeout_s)

    def stop(self) -> None:
        """SIGINT to every process still running, then kill what does not end in 30 s."""
        for p in self.procs:
            if p.poll() is None:
                p.send_signal(signal.SIGINT)
        for p in self.procs:
            try:
                p.wait(30)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait(10)


def two_host_rig(tmp: Path, net: HostNet, robot: str, record_scope: str = "host") -> Path:
    """Write the bundled sim rig split over ``net``'s hosts ``operator`` and ``drone``.

    The simulator runs on ``drone`` (the rig's router host, port 7447), the
    rest on ``operator`` (port 7448), one recorder on each (``[record] scope``
    ``record_scope``: ``"rig"`` makes each record every key); the rig's
    certificates (``lfh certs``' :func:`~bridge.security.write_rig_certs`)
    go to ``tmp/certs``, named by its ``[security]`` table (with one for
    every other host of ``net``, a certificate of the rig's CA that the rig
    does not name).
    """
    from bridge.security import write_rig_certs
    from lfh_casadi.cli.rig import load_rig, sim_rig_path

    text = sim_rig_path().read_text()
    base = load_rig(sim_rig_path())
    op_nodes = [n for n in base.nodes if n != "sim"]
    if "record" not in op_nodes:
        op_nodes.append("record")
    text = text.replace('robot = "sim1"', f'robot = "{robot}"')
    text = re.sub(r'(?m)^endpoint = .*$', 'router = "drone"', text)
    text = re.sub(r'(?m)^nodes = .*$', "", text)
    hosts = (f'\n[hosts.operator]\nendpoint = "{net.endpoint("operator", 7448)}"\n'
             f"nodes = {json.dumps(op_nodes)}\n"
             f'[hosts.drone]\nendpoint = "{net.endpoint("drone", 7447)}"\n'
             f'nodes = ["sim", "record"]\n')
    hosts += '\n[security]\nca = "certs/ca.pem"\ncerts = "certs"\n'
    text = text.replace("\n[gains]", hosts + "\n[gains]", 1)
    assert text.count("\n[record]\n") == 1
    text = text.replace("\n[record]\n", f'\n[record]\nscope = "{record_scope}"\n')
    # every host of net gets a rig-CA certificate (one the rig does not name: an intruder's)
    write_rig_certs({h: net.endpoint(h, 7447) for h in net.addr}, tmp / "certs")
    path = tmp / "two-host-rig.toml"
    path.write_text(text)
    rig = load_rig(path)
    assert rig.router == "drone" and rig.hosts_of("sim") == ("drone",)
    return path


#: the post near the MAVLink vehicle's start (world frame, ENU [m]) and its radius [m]
MAVLINK_POST_M = (0.45, 0.0, 1.0)
MAVLINK_POST_RADIUS_M = 0.2
#: the vehicle's start, local NED [m] (world (0, 0, 1): 0.25 m from the post's surface)
MAVLINK_START_NED_M = (0.0, 0.0, -1.0)

_MAVLINK_RIG = """\
format = "lfh-rig"
version = 1
robot = "{robot}"
router = "operator"

[hosts.operator]
endpoint = "{operator}"
nodes = ["stylus", "record"]

[hosts.drone]
endpoint = "{drone}"
nodes = ["mavlink", "sdf", "record"]

[security]
ca = "certs/ca.pem"
certs = "certs"

[supervise]
record = "restart"

[drivers.mavlink]
args = ["--address", "udpin:127.0.0.1:14540", "--max-speed", "5.0"]

[gains]
person = {{ k1 = 1.0, k2 = 2.0 }}
car = {{ k1 = 1.0, k2 = 2.0 }}
tree = {{ k1 = 1.0, k2 = 2.0 }}
building = {{ k1 = 1.0, k2 = 2.0 }}

[haptic]
dim = 3
k_f = 1.0
f_max = 10.0
dt_ref = 0.5
stale_s = 0.1
ramp_s = 0.1
device_timeout_s = 0.05

[sdf]
world = "post-world.toml"
rate_hz = 50.0
d_safe = 0.3
activation_distance = 1.5
state_stale_s = 0.3

[stylus]
rate_hz = 1000.0
seed = 0
loop = "servo"

[record]
flush_s = 0.1
"""

_POST_WORLD = """\
format = "lfh-world"
version = 1
spacing = 0.05

[[obstacles]]
name = "post"
group = "tree"
shape = "sphere"
radius = {radius}
position = [{x}, {y}, {z}]
"""


def mavlink_two_host_rig(tmp: Path, net: HostNet, robot: str) -> Path:
    """Write the MAVLink rig split over ``net``'s hosts ``operator`` and ``drone``.

    ``operator`` (the rig's router, port 7447): the scripted stylus with its
    servo loop, a recorder. ``drone`` (port 7448): the MAVLink driver
    (``udpin:127.0.0.1:14540`` inside the drone's namespace, where
    ``tests/hosts/mavpeer.py`` plays the autopilot), the SDF constraint node
    on a world with one post (:data:`MAVLINK_POST_M`) near the vehicle's
    start, a recorder. Certificates (``tmp/certs``) for both hosts and for
    every other host of ``net`` (a rig-CA certificate the rig does not name).
    """
    from bridge.security import write_rig_certs
    from lfh_casadi.cli.rig import load_rig

    x, y, z = MAVLINK_POST_M
    (tmp / "post-world.toml").write_text(_POST_WORLD.format(radius=MAVLINK_POST_RADIUS_M,
                                                             x=x, y=y, z=z))
    path = tmp / "two-host-mavlink-rig.toml"
    path.write_text(_MAVLINK_RIG.format(robot=robot, operator=net.endpoint("operator", 7447),
                                        drone=net.endpoint("drone", 7448)))
    ports = {"operator": 7447, "drone": 7448}
    write_rig_certs({h: net.endpoint(h, ports.get(h, 7449)) for h in net.addr}, tmp / "certs")
    rig = load_rig(path)
    assert rig.router == "operator" and rig.hosts_of("mavlink") == ("drone",)
    return path
