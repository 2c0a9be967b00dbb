"""The simulated rig split over two hosts (network namespaces), through link faults.

Two namespaces joined by a bridge (:class:`tests.hosts.netns.HostNet`):
``operator`` (10.77.0.1: the scripted stylus with the haptic loop, a
recorder) and ``drone`` (10.77.0.2: the simulator, a recorder; the rig's
router). Each runs ``lfh up RIG --host NAME`` inside its namespace, and a
probe (``tests/hosts/probe.py``) logs what its host's bus carries. One run,
in phases: healthy, a 2 s partition (``ip link set down``), healthy again,
the drone host's router SIGKILLed (``lfh up`` restarts it), healthy again,
Ctrl-C. The tests then check each phase against the rig's own timeouts.

Skipped (with the reason) unless namespaces can be made (root, iproute2).
"""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

pytest.importorskip("zenoh")
pytest.importorskip("rosbags")

from lfh_casadi.cli.rig import load_rig  # noqa: E402
from tests.hosts.netns import (  # noqa: E402
    HostNet,
    HostProcesses,
    netns_unavailable,
    two_host_rig,
)

ROBOT = "hosts1"
PARTITION_S = 2.0


def _first_after(rows: list, t0: float, pred=lambda r: True) -> float | None:
    for r in rows:
        if r[0] >= t0 and pred(r):
            return r[0]
    return None


@pytest.fixture(scope="module")
def faults(tmp_path_factory):
    """Run the two-host rig through a partition and a router restart; the logs of it all."""
    reason = netns_unavailable()
    if reason:
        pytest.skip(reason)
    tmp = tmp_path_factory.mktemp("hosts")
    net = HostNet(["operator", "drone"])
    run = HostProcesses(net)
    try:
        # each recorder records every key: the drone's marks the partition in the samples
        rig_file = two_host_rig(tmp, net, ROBOT, record_scope="rig")
        rig = load_rig(rig_file)
        logs = {h: [] for h in ("operator", "drone")}
        ups = {}
        for host in ("drone", "operator"):  # the router host first (the other connects to it)
            ups[host] = run.up(host, rig_file, tmp, logs[host])
        probe_out = {h: [] for h in ("operator", "drone")}
        probes = {}
        for host in ("operator", "drone"):
            probes[host] = run.probe(host, rig_file, probe_out[host])
        marks: dict[str, float] = {}

        # wait until the drone's status reaches the operator (routers linked, nodes up)
        t0 = time.monotonic()
        t_end = t0 + 120
        while time.monotonic() < t_end:
            if "running" in "".join(logs["operator"]) and "running" in "".join(logs["drone"]):
                break
            time.sleep(0.5)
        marks["t_up"] = time.time()
        time.sleep(8.0)                      # healthy: force, state and samples flowing
        marks["t_partition"] = time.time()
        net.partition("drone")
        time.sleep(PARTITION_S)
        net.heal("drone")
        marks["t_heal"] = time.time()
        time.sleep(10.0)
        pid = int(re.search(r"started router \(pid (\d+)\)", "".join(logs["drone"])).group(1))
        marks["t_router_kill"] = time.time()
        subprocess.run(["kill", "-9", str(pid)], check=False)
        time.sleep(25.0)
        marks["t_end"] = time.time()
        # the rig's status over the bus, from the operator host (both hosts' clocks)
        st = subprocess.run([*net.exec_prefix("operator"), sys.executable, "-m",
                             "lfh_casadi.cli.main", "status", "--rig", str(rig_file), "--host",
                             "operator", "--json", "--seconds", "3"],
                            capture_output=True, text=True, timeout=120, cwd=tmp)
        for host in ("operator", "drone"):
            probes[host].stdin.close()
        for host in ("operator", "drone"):
            probes[host].wait(60)
        for host in ("operator", "drone"):
            ups[host].send_signal(signal.SIGINT)
        codes = {h: ups[h].wait(90) for h in ups}
        run.join_readers()
        data = {h: json.loads(probe_out[h][-1]) for h in probe_out}
        keep = os.environ.get("LFH_HOSTS_KEEP")   # a folder to keep the logs in, to look at
        if keep:
            Path(keep).mkdir(parents=True, exist_ok=True)
            (Path(keep) / "probe.json").write_text(json.dumps({"marks": marks, **data}))
            for h, v in logs.items():
                (Path(keep) / f"up-{h}.log").write_text("".join(v))
        yield {"rig": rig, "tmp": tmp, "marks": marks, "probe": data, "codes": codes,
               "logs": {h: "".join(v) for h, v in logs.items()}, "status": st}
    finally:
        run.stop()
        net.close()


@pytest.mark.timeout(600)
def test_both_hosts_run_and_ctrl_c_stops_them_cleanly(faults) -> None:
    assert faults["codes"] == {"drone": 0, "operator": 0}, faults["logs"]
    log = faults["logs"]["drone"]
    assert "restarting router" in log, log            # the killed router came back
    for host in ("operator", "drone"):
        assert (faults["tmp"] / f"{host}-flight" / "metadata.yaml").exists(), faults["logs"]


@pytest.mark.timeout(600)
def test_state_crosses_the_link_and_force_ramps_to_zero_in_a_partition(faults) -> None:
    m, op, rig = faults["marks"], faults["probe"]["operator"], faults["rig"]
    tp, th = m["t_partition"], m["t_heal"]
    before = [r for r in op["state"] if tp - 4.0 <= r[0] < tp]
    assert len(before) > 4.0 * 20, "the drone's state does not reach the operator host"
    # no state from the drone while cut off (a packet in flight at most)
    during = [r for r in op["state"] if tp + 0.2 <= r[0] < th]
    assert len(during) <= 2, during[:5]
    # the loop keeps running on the operator host; its force is zero once stale + ramp
    # (windows on the loop's tick stamps: what the loop did then, however late it arrived)
    settle = rig.haptic.stale_s + rig.haptic.ramp_s + 0.05
    forces = [f for _, f, stamp in op["force"] if tp + settle <= stamp < th]
    assert len(forces) > 100, "the haptic loop stopped during the partition"
    assert max(forces) == 0.0, max(forces)
    samples = [r for r in op["sample"] if tp + settle <= r[3] < th]
    assert samples and all(r[2] & 64 for r in samples), samples[:5]   # watchdog bit


@pytest.mark.timeout(600)
def test_the_rig_is_healthy_again_after_the_link_returns(faults) -> None:
    m, op = faults["marks"], faults["probe"]["operator"]
    th = m["t_heal"]
    t_state = _first_after(op["state"], th)
    assert t_state is not None and t_state - th < 8.0, t_state
    t_fresh = _first_after([[r[3], *r[:3]] for r in op["sample"]], th,
                           lambda r: not r[3] & 64)
    assert t_fresh is not None and t_fresh - th < 8.0, t_fresh
    # and after the router restart
    tk = m["t_router_kill"]
    t_back = _first_after(op["state"], tk + 0.5)
    assert t_back is not None and t_back < m["t_end"], "no state after the router restart"


@pytest.mark.timeout(600)
def test_the_drone_holds_when_the_operators_commands_stop(faults) -> None:
    m, dr, rig = faults["marks"], faults["probe"]["drone"], faults["rig"]
    tp, th = m["t_partition"], m["t_heal"]
    speeds = [v for t, v in dr["state"] if tp + rig.sim.cmd_timeout_s + 1.0 <= t < th]
    assert speeds, "no state on the drone host during the partition"
    assert max(speeds) < 0.05, max(speeds)
    timeouts = [c.get("watchdog/cmd_timeout", 0) for t, n, _, c in dr["status"]
                if n == "sim" and t > tp]
    assert timeouts and max(timeouts) >= 1


@pytest.mark.timeout(600)
def test_each_recorder_keeps_what_it_received_and_counts_the_gaps(faults) -> None:
    from bridge import messages as M
    from bridge.recording import read_messages

    tmp = faults["tmp"]
    seqs = []
    for msg in read_messages(tmp / "drone-flight", topics=[f"/lfh/{ROBOT}/sample"]):
        seqs.append(M.decode("lfh_msgs/msg/Sample", msg.data).seq)
    assert seqs, "the drone host's recorder has no samples"
    holes = [b - a for a, b in zip(seqs, seqs[1:], strict=False) if b - a > 1]
    assert max(holes) > 0.5 * PARTITION_S * 1000 * 0.5, holes   # the partition's samples
    gaps = [c.get("samples/gaps", 0) for t, n, _, c in faults["probe"]["drone"]["status"]
            if n == "recorder-drone"]
    assert max(gaps) >= 1
    # nothing it received is lost: every message it took is in the file (each host's)
    for host in ("operator", "drone"):
        log = faults["logs"][host]
        m = re.search(rf"recorder-{host} stopped;.*'received': (\d+), 'written': (\d+)", log)
        assert m, log
        received, written = int(m.group(1)), int(m.group(2))
        clock_topic = f"/lfh/{ROBOT}/clock_offsets"
        in_file = clocks = 0
        for msg in read_messages(tmp / f"{host}-flight"):
            if msg.topic != clock_topic:
                in_file += 1
                continue
            # the recorder's own measurements of both hosts' clocks (one kernel clock:
            # the true offset is 0, the estimate's error at most half the round trip)
            clocks += 1
            c = M.decode("lfh_msgs/msg/ClockOffsets", msg.data)
            for h, (offset, rtt) in c.offsets.items():
                assert abs(offset) <= rtt // 2 + 50_000, (host, h, offset, rtt)
        assert received == written == in_file, (host, received, written, in_file)
        assert clocks >= 1, (host, "no clock offsets in the recording")


@pytest.mark.timeout(600)
def test_lfh_status_shows_both_hosts_with_a_clock_offset(faults) -> None:
    st = faults["status"]
    rows = [json.loads(ln) for ln in st.stdout.splitlines() if ln.strip()]
    hosts = {r["host"]: r for r in rows if "clock_offset_ms" in r}
    assert set(hosts) == {"operator", "drone"}, (st.stdout, st.stderr)
    for h in hosts.values():
        # one kernel clock for every namespace: the true offset is 0, the estimate's error
        # at most half the round trip
        assert h["clock_rtt_ms"] is not None
        assert abs(h["clock_offset_ms"]) <= h["clock_rtt_ms"] / 2 + 0.05, h
    nodes = {r["node"]: r["host"] for r in rows if "node" in r}
    assert nodes.get("sim") == "drone", rows
    # each host's recorder reports as its own
    assert nodes.get("recorder-drone") == "drone", rows
    assert nodes.get("recorder-operator") == "operator", rows
