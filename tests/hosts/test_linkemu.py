"""The user-space link emulator (:mod:`tests.hosts.linkemu`) against what it claims.

Two hosts joined by the emulator, two joined by a Linux bridge (the
reference), a UDP echo on each second host; the round trips and counts of
``linkemu ping`` (its own clock, not the emulator's) check the delay, the
loss rate, a partition and the emulator's own added latency; a TCP
transfer through loss checks that the kernels' retransmission carries the
data whole, and a TCP stream through a cut shows how long the kernel's
retransmission backoff holds it after the heal (and ``tcp_rto_max_ms``
bounding it).

Skipped (with the reason) unless namespaces can be made (root, iproute2).
"""

from __future__ import annotations

import hashlib
import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from tests.hosts.netns import REPO_ROOT, RTO_MAX_SYSCTL, HostNet, netns_unavailable

PORT = 9000
#: the cut of the retransmission-backoff test [s]
CUT_S = 4.0


@pytest.fixture(scope="module")
def nets():
    """(emulated, bridged) host pairs, each with a UDP echo on its second host."""
    reason = netns_unavailable()
    if reason:
        pytest.skip(reason)
    made, echoes = [], []
    try:
        for hosts, link in ((("ea", "eb"), "emulator"), (("ba", "bb"), "bridge")):
            net = HostNet(hosts, net=79, link=link)
            made.append(net)
            echo = net.popen(hosts[1], [sys.executable, "-m", "tests.hosts.linkemu", "echo",
                                        str(PORT)],
                             stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
            echoes.append(echo)
            assert echo.stdout.readline().strip() == "ready"
        yield made[0], made[1]
    finally:
        for echo in echoes:
            echo.kill()
            echo.wait(10)
        for net in made:
            net.close()


def _ping(net: HostNet, count: int, rate_hz: float = 500.0) -> dict:
    a, b = list(net.addr)
    r = subprocess.run([*net.exec_prefix(a), sys.executable, "-m", "tests.hosts.linkemu", "ping",
                        net.addr[b], str(PORT), str(count), str(rate_hz)],
                       capture_output=True, text=True, cwd=REPO_ROOT, timeout=120,
                       env={"PYTHONPATH": str(REPO_ROOT)})
    assert r.returncode == 0, r.stderr
    return json.loads(r.stdout.splitlines()[-1])


def _clear(net: HostNet) -> None:
    for h in net.addr:
        net.netem(h)
        net.heal(h)


@pytest.mark.timeout(300)
def test_with_zero_settings_the_emulator_adds_well_under_a_millisecond(nets) -> None:
    emu, bridge = nets
    assert emu.impair == "linkemu" and bridge.impair == "tc netem"
    # alternate the two paths, so that the machine's load falls on both alike
    rtt = {"emu": [], "bridge": []}
    for _ in range(3):
        rtt["emu"] += _ping(emu, 300)["rtt_ms"]
        rtt["bridge"] += _ping(bridge, 300)["rtt_ms"]
    p50 = {k: float(np.percentile(v, 50)) for k, v in rtt.items()}
    p99 = {k: float(np.percentile(v, 99)) for k, v in rtt.items()}
    print(f"UDP round trip, ms: emulator p50 {p50['emu']:.3f} p99 {p99['emu']:.3f}; "
          f"bridge p50 {p50['bridge']:.3f} p99 {p99['bridge']:.3f}; "
          f"emulator stats {emu.emulator_stats()}")
    assert len(rtt["emu"]) == 900 and len(rtt["bridge"]) == 900
    # a round trip crosses the emulator twice: under 0.25 ms each at the median
    assert p50["emu"] - p50["bridge"] < 0.5, p50
    # the tail is the machine's scheduling (a Python process waiting for a core)
    assert p99["emu"] < p99["bridge"] + 10.0, p99


@pytest.mark.timeout(300)
def test_the_delay_of_each_host_adds_to_the_round_trip(nets) -> None:
    emu, _ = nets
    a, b = list(emu.addr)
    try:
        emu.netem(a, delay_ms=20.0)
        emu.netem(b, delay_ms=5.0)
        rtt = np.array(_ping(emu, 200, 100.0)["rtt_ms"])
        assert len(rtt) == 200
        assert rtt.min() >= 25.0, rtt.min()                     # never early
        assert np.percentile(rtt, 50) < 25.0 + 2.0, np.percentile(rtt, 50)
        emu.netem(a, delay_ms=10.0, jitter_ms=5.0)
        emu.netem(b)
        rtt = np.array(_ping(emu, 300, 100.0)["rtt_ms"])
        assert rtt.min() >= 5.0 and np.percentile(rtt, 50) < 10.0 + 3.0, rtt
        assert np.percentile(rtt, 90) - np.percentile(rtt, 10) > 4.0    # it varies
    finally:
        _clear(emu)


@pytest.mark.timeout(300)
def test_loss_drops_that_share_of_packets_each_way(nets) -> None:
    emu, _ = nets
    a, b = list(emu.addr)
    n = 2000
    try:
        emu.netem(a, loss_pct=20.0)
        got = _ping(emu, n, 1000.0)["received"] / n
        sigma = (0.8 * 0.2 / n) ** 0.5
        assert abs(got - 0.8) < 5 * sigma, got
        emu.netem(b, loss_pct=20.0)          # both ways: 0.8 * 0.8 come back
        got = _ping(emu, n, 1000.0)["received"] / n
        sigma = (0.64 * 0.36 / n) ** 0.5
        assert abs(got - 0.64) < 5 * sigma, got
    finally:
        _clear(emu)


@pytest.mark.timeout(300)
def test_a_partition_drops_everything_until_healed(nets) -> None:
    emu, _ = nets
    a, b = list(emu.addr)
    before = emu.emulator_stats()["cut"]
    try:
        emu.partition(b)
        assert _ping(emu, 100)["received"] == 0
        assert emu.emulator_stats()["cut"] - before == 100   # every datagram, at the emulator
        emu.heal(b)
        assert _ping(emu, 100)["received"] == 100
    finally:
        _clear(emu)


_SERVER = """
import hashlib, socket, sys
s = socket.socket(); s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
s.bind(("0.0.0.0", int(sys.argv[1]))); s.listen(1); print("ready", flush=True)
c, _ = s.accept(); h = hashlib.sha256(); n = 0
while (b := c.recv(65536)):
    h.update(b); n += len(b)
print(n, h.hexdigest(), flush=True)
"""

_CLIENT = """
import socket, sys
c = socket.create_connection((sys.argv[1], int(sys.argv[2])), timeout=60)
c.sendall(sys.stdin.buffer.read()); c.close()
"""


@pytest.mark.timeout(300)
def test_tcp_carries_data_whole_through_loss_and_delay(nets) -> None:
    emu, _ = nets
    a, b = list(emu.addr)
    data = np.random.default_rng(0).bytes(1 << 20)
    stats0 = emu.emulator_stats()
    before = stats0["lost"]
    server = emu.popen(b, [sys.executable, "-c", _SERVER, "9100"], stdout=subprocess.PIPE,
                       text=True)
    try:
        assert server.stdout.readline().strip() == "ready"
        for h in (a, b):
            emu.netem(h, delay_ms=5.0, loss_pct=5.0)
        r = emu.popen(a, [sys.executable, "-c", _CLIENT, emu.addr[b], "9100"],
                      stdin=subprocess.PIPE, stderr=subprocess.PIPE)
        _, err = r.communicate(data, timeout=120)
        assert r.returncode == 0, err
        n, digest = server.stdout.readline().split()
        assert int(n) == len(data) and digest == hashlib.sha256(data).hexdigest()
        stats = emu.emulator_stats()
        assert stats["lost"] - before > 20   # the kernels retransmitted
        # the bytes the sender's kernel put on the link: the data, its resent segments and
        # the headers; the receiver's are its ACKs (a few per cent of that)
        sent = {h: stats["bytes_from"][emu.addr[h]] - stats0["bytes_from"][emu.addr[h]]
                for h in (a, b)}
        assert len(data) < sent[a] < 1.5 * len(data), sent
        assert sent[b] < 0.2 * len(data), sent
    finally:
        server.kill()
        server.wait(10)
        _clear(emu)


_TICKS_SERVER = """
import socket, sys, time
s = socket.socket(); s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
s.bind(("0.0.0.0", int(sys.argv[1]))); s.listen(1); print("ready", flush=True)
c, _ = s.accept(); got = []
while (b := c.recv(65536)):
    got.append(time.time())
print(" ".join(f"{t:.4f}" for t in got), flush=True)
"""

_TICKS_CLIENT = """
import socket, sys, time
c = socket.create_connection((sys.argv[1], int(sys.argv[2])), timeout=60)
c.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
t_end = time.monotonic() + float(sys.argv[3])
while time.monotonic() < t_end:
    c.send(b"x"); time.sleep(0.01)
c.close()
"""


def _resumed_after_heal(net: HostNet, cut_s: float, port: int) -> float:
    """Seconds from a cut's end to the first byte of a 100 Hz TCP stream across it."""
    a, b = list(net.addr)
    server = net.popen(b, [sys.executable, "-c", _TICKS_SERVER, str(port)],
                       stdout=subprocess.PIPE, text=True)
    try:
        assert server.stdout.readline().strip() == "ready"
        client = net.popen(a, [sys.executable, "-c", _TICKS_CLIENT, net.addr[b], str(port),
                               str(cut_s + 8.0)])
        time.sleep(1.5)
        net.partition(b)
        time.sleep(cut_s)
        net.heal(b)
        t_heal = time.time()
        client.wait(60)
        got = [float(t) for t in server.stdout.readline().split()]
        return min(t for t in got if t >= t_heal) - t_heal
    finally:
        server.kill()
        server.wait(10)


@pytest.mark.timeout(300)
def test_tcp_rto_max_bounds_how_long_a_connection_waits_after_a_cut(nets) -> None:
    # a 4 s cut: TCP's retransmission backoff (0.2 s doubling: 0.2, 0.6, 1.4, 3.0,
    # 6.2 s after the first lost segment) next tries about 6.2 s after the cut began,
    # 2.2 s after it ends; with tcp_rto_max_ms = 1000 it tries every second from
    # 1.4 s on, so the stream resumes within about 1 s of the heal
    emu, _ = nets
    default = _resumed_after_heal(emu, CUT_S, 9200)
    if not Path(RTO_MAX_SYSCTL).exists():
        pytest.skip(f"this kernel has no {RTO_MAX_SYSCTL} (Linux 6.15 and later)")
    bounded_net = HostNet(("ra", "rb"), net=79, link="emulator", tcp_rto_max_ms=1000)
    try:
        bounded = _resumed_after_heal(bounded_net, CUT_S, 9200)
    finally:
        bounded_net.close()
    print(f"a {CUT_S:g} s cut: the TCP stream resumed {default:.2f} s after the heal with the "
          f"kernel's backoff, {bounded:.2f} s with tcp_rto_max_ms 1000")
    assert default > 1.5, default
    assert bounded < 1.3, bounded
