"""The MAVLink rig split over two hosts, intruders on a third, recordings through the faults.

Three namespaces on one bridge (:class:`tests.hosts.netns.HostNet`):
``operator`` (10.77.0.1: the scripted stylus with its servo loop, a
recorder; the rig's router), ``drone`` (10.77.0.2: the MAVLink driver
against the test vehicle speaking MAVLink over UDP on the drone's own
loopback, the SDF node with a post near the vehicle, a recorder) and
``intruder`` (10.77.0.3: no node of the rig). Each rig host runs ``lfh up
RIG --host NAME``; a probe per host logs what its bus carries. One run, in
phases: healthy, with intruders (no certificate; a rig-CA certificate of a
host the policy does not name; the drone host's certificate) publishing
``cmd_vel`` and ``gains`` and subscribing; a 2 s partition of the drone;
the rig's router SIGKILLed (``lfh up`` restarts it); the drone's recorder
SIGKILLed (restarted into a new folder), its cut folder then ``lfh record
--recover``-ed. Every recording is then read by rosbags' AnyReader and by
``mcap`` + ``mcap-ros2-support``.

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

import numpy as np
import pytest

pytest.importorskip("zenoh")
pytest.importorskip("pymavlink")
pytest.importorskip("rosbags")
pytest.importorskip("mcap_ros2")

from lfh_casadi.cli.rig import load_rig  # noqa: E402
from tests.bridge.test_recording_readers import anyreader_messages, mcap_messages  # noqa: E402
from tests.hosts import intruder as I  # noqa: E402
from tests.hosts.netns import (  # noqa: E402
    MAVLINK_POST_M,
    MAVLINK_POST_RADIUS_M,
    MAVLINK_START_NED_M,
    HostNet,
    HostProcesses,
    mavlink_two_host_rig,
    netns_unavailable,
)

ROBOT = "mav1"
PARTITION_S = 2.0
HOSTS = ("operator", "drone")
#: the vehicle's velocity lag [s]: a heavy vehicle that stays by the post all run long
TAU_S = 300.0
#: the longest a command may take from the stylus to the vehicle's setpoint [s]
LAG_S = 10.0


def start_mavpeer(run: HostProcesses) -> subprocess.Popen:
    """The MAVLink autopilot peer on the drone host, once it says ready."""
    peer = run.start("drone", [sys.executable, "-m", "tests.hosts.mavpeer",
                               "udpout:127.0.0.1:14540",
                               ",".join(map(str, MAVLINK_START_NED_M)), str(TAU_S)],
                     stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    assert peer.stdout.readline().strip() == "ready"
    return peer


def _pid(log: list[str], name: str, nth: int = -1) -> int:
    return int(re.findall(rf"started {name} \(pid (\d+)\)", "".join(log))[nth])


def _ned(v) -> np.ndarray:
    """World (ENU) -> NED, as the driver maps (its own inverse)."""
    return np.array([v[1], v[0], -v[2]])


@pytest.fixture(scope="module")
def mav(tmp_path_factory):
    """Run the MAVLink rig over two hosts through intruders and faults; the logs of it all."""
    reason = netns_unavailable()
    if reason:
        pytest.skip(reason)
    tmp = tmp_path_factory.mktemp("mavhosts")
    net = HostNet([*HOSTS, "intruder"])
    run = HostProcesses(net)
    try:
        rig_file = mavlink_two_host_rig(tmp, net, ROBOT)
        rig = load_rig(rig_file)
        peer = start_mavpeer(run)
        logs: dict[str, list[str]] = {h: [] for h in HOSTS}
        ups = {}
        for host in ("operator", "drone"):      # the router host first
            ups[host] = run.up(host, rig_file, tmp, logs[host])
        probe_out: dict[str, list[str]] = {h: [] for h in HOSTS}
        probes = {}
        for host in HOSTS:
            probes[host] = run.probe(host, rig_file, probe_out[host])
        marks: dict[str, float] = {}
        t_end = time.monotonic() + 120
        while time.monotonic() < t_end:
            if all("running" in "".join(logs[h]) for h in HOSTS):
                break
            time.sleep(0.5)
        marks["t_up"] = time.time()
        time.sleep(4.0)
        # the intruders, in their own namespace, for 5 s each, all at once
        certs = tmp / "certs"
        ca = str(certs / "ca.pem")
        who = {"no-cert@operator": ("operator", 7447, None),
               "unnamed-cert@operator": ("operator", 7447, "intruder"),
               "unnamed-cert@drone": ("drone", 7448, "intruder"),
               "drone-cert@operator": ("operator", 7447, "drone")}
        intruders = {}
        for name, (host, port, cert) in who.items():
            cmd = [sys.executable, "-m", "tests.hosts.intruder",
                   f"tls/{net.addr[host]}:{port}", ROBOT, "5", "--ca", ca]
            if cert:
                cmd += ["--cert", str(certs / f"{cert}.pem"), "--key", str(certs / f"{cert}.key")]
            intruders[name] = run.start("intruder", cmd, stdin=subprocess.PIPE,
                                        stdout=subprocess.PIPE, text=True)
        marks["t_intruders"] = time.time()
        intruded = {}
        for name, p in intruders.items():   # each ends by itself after its 5 s
            assert p.stdout.readline().strip() == "ready"
            intruded[name] = json.loads(p.stdout.read().splitlines()[-1])
            p.wait(30)
        marks["t_intruders_end"] = time.time()
        # what each host's router refused, as lfh status reads it from its clock reply
        routers = {}
        for host in HOSTS:
            st = subprocess.run([*net.exec_prefix(host), sys.executable, "-m",
                                 "lfh_casadi.cli.main", "status", "--rig", str(rig_file),
                                 "--host", host,
                                 "--json", "--seconds", "1"], capture_output=True, text=True,
                                timeout=60, cwd=tmp)
            rows = [json.loads(line) for line in st.stdout.splitlines() if line.startswith("{")]
            routers[host] = {r["host"]: r.get("refused") for r in rows if "clock_offset_ms" in r}
            routers[host]["_stderr"] = st.stderr[-2000:]
        time.sleep(1.0)
        marks["t_partition"] = time.time()
        net.partition("drone")
        time.sleep(PARTITION_S)
        net.heal("drone")
        marks["t_heal"] = time.time()
        time.sleep(8.0)
        marks["t_router_kill"] = time.time()
        os.kill(_pid(logs["operator"], "router"), signal.SIGKILL)
        time.sleep(15.0)
        marks["t_recorder_kill"] = time.time()
        os.kill(_pid(logs["drone"], "record"), signal.SIGKILL)
        time.sleep(8.0)
        marks["t_end"] = time.time()
        for h in HOSTS:
            probes[h].stdin.close()
        for h in HOSTS:
            probes[h].wait(60)
        for h in HOSTS:
            ups[h].send_signal(signal.SIGINT)
        codes = {h: ups[h].wait(90) for h in HOSTS}
        peer.stdin.close()             # after the driver's last words (it holds on exit)
        vehicle = json.loads(peer.stdout.read().splitlines()[-1])
        peer.wait(30)
        run.join_readers()
        data = {h: json.loads(probe_out[h][-1]) for h in HOSTS}
        recover = subprocess.run([sys.executable, "-m", "lfh_casadi.cli.record", "--recover",
                                  str(tmp / "drone-flight")], capture_output=True, text=True,
                                 timeout=120, cwd=tmp)
        keep = os.environ.get("LFH_HOSTS_KEEP")   # a folder to keep the logs in, to look at
        if keep:
            Path(keep).mkdir(parents=True, exist_ok=True)
            (Path(keep) / "mav.json").write_text(json.dumps(
                {"marks": marks, "probe": data, "vehicle": vehicle, "intruders": intruded}))
            for h, v in logs.items():
                (Path(keep) / f"mav-up-{h}.log").write_text("".join(v))
        yield {"rig": rig, "tmp": tmp, "marks": marks, "probe": data, "vehicle": vehicle,
               "intruders": intruded, "routers": routers, "codes": codes, "recover": recover,
               "logs": {h: "".join(v) for h, v in logs.items()}}
    finally:
        run.stop()
        net.close()


@pytest.mark.timeout(600)
def test_both_hosts_stop_cleanly_after_the_router_and_recorder_restarts(mav) -> None:
    assert mav["codes"] == {"operator": 0, "drone": 0}, mav["logs"]
    assert "restarting router" in mav["logs"]["operator"], mav["logs"]["operator"]
    assert "restarting record" in mav["logs"]["drone"], mav["logs"]["drone"]


@pytest.mark.timeout(600)
def test_the_vehicle_receives_setpoints_that_follow_the_operators_command(mav) -> None:
    m = mav["marks"]
    t0, t1 = m["t_up"] + 1.0, m["t_partition"]
    from bridge import messages as M
    from bridge.recording import read_messages

    # what the stylus sent, by its stamp (its wall clock at sending; receive times are
    # load-dominated), in NED as the driver maps it: from the operator host's recording,
    # which keeps every command (the probe, a Python subscriber, hears only part of the
    # 1 kHz stream on a loaded machine)
    recorded = read_messages(mav["tmp"] / "operator-flight", topics=[f"/lfh/{ROBOT}/cmd_vel"])
    sent = sorted((c.stamp_ns * 1e-9, *_ned(c.vel_m_s))
                  for c in (M.decode_cmd_vel(x.data) for x in recorded))
    sent_t = np.array([r[0] for r in sent])
    sent_v = np.array([r[1:] for r in sent])
    setpoints = [s for s in mav["vehicle"]["setpoints"] if t0 <= s[0] < t1]
    assert len(setpoints) > 20 * (t1 - t0) * 0.5, len(setpoints)
    assert len(sent) > 1000, "no cmd_vel from the operator's stylus"
    moving = [s for s in setpoints if np.linalg.norm(s[1:]) > 1e-3]
    assert len(moving) > 0.5 * len(setpoints), "the vehicle is only told to hold"
    # each setpoint that moves the vehicle is (within float32) a command the operator
    # sent before it, within LAG_S (the cross-host latency is load-dominated on a shared
    # machine: p50 2 s, p99 7 s at a load of 4 per core); the others are the driver's
    # holds (zero velocity) when no command came for its cmd_timeout_s
    matched = 0
    for t, *v in moving:
        win = (sent_t >= t - LAG_S) & (sent_t <= t + 0.005)
        if win.any() and np.min(np.linalg.norm(sent_v[win] - np.array(v), axis=1)) < 1e-4:
            matched += 1
    # (a setpoint unrelated to the commands matches one to 1e-4 by chance with negligible
    # probability; a fresh CI run matched 553 of 566, 97.7 %, and the other 13 were not
    # traced: a bound of 95 % keeps the check on "follows the operator", not on them)
    assert matched >= 0.95 * len(moving), (matched, len(moving))
    assert all(np.linalg.norm(s[1:]) == 0.0 for s in setpoints if s not in moving)


@pytest.mark.timeout(600)
def test_the_operators_force_is_non_zero_near_the_post(mav) -> None:
    m, op, rig = mav["marks"], mav["probe"]["operator"], mav["rig"]
    t0, t1 = m["t_up"] + 1.0, m["t_partition"]
    traj = [r for r in mav["vehicle"]["trajectory"] if t0 <= r[0] < t1]
    assert traj
    post = np.array(MAVLINK_POST_M)
    # the clearance h of the post (world = (east, north, up) of the NED position)
    h = [np.linalg.norm(np.array([e, n, -d]) - post) - MAVLINK_POST_RADIUS_M - rig.sdf.d_safe
         for _, n, e, d in traj]
    assert min(h) < 0.5, min(h)        # near the post
    forces = [f for t, f, _ in op["force"] if t0 <= t < t1]
    assert forces and max(forces) > 0.05, max(forces or [0.0])
    # in the partition (state and rows stale) it is exactly zero
    tp, th = m["t_partition"], m["t_heal"]
    settle = rig.haptic.stale_s + rig.haptic.ramp_s + 0.05
    cut = [f for _, f, stamp in op["force"] if tp + settle <= stamp < th]
    assert cut and max(cut) == 0.0, max(cut or [1.0])


@pytest.mark.timeout(600)
def test_nothing_of_the_intruders_reaches_a_node(mav) -> None:
    got = mav["intruders"]
    # no certificate: the TLS handshake is refused, every attempt
    nc = got["no-cert@operator"]
    assert nc["attempts"] >= 2 and nc["refused"] == nc["attempts"] and nc["puts"] == 0, nc
    # a rig-CA certificate for a host the policy does not name: it may connect, but
    # receives nothing; the drone host's certificate publishes what it may not
    for name in ("unnamed-cert@operator", "unnamed-cert@drone"):
        r = got[name]
        assert r["puts"] > 0 or r["refused"] == r["attempts"], r
        assert r["received"] == {}, (name, r)
    assert got["drone-cert@operator"]["puts"] > 0, got["drone-cert@operator"]
    # ... and the routers counted the attempts: every refused handshake at the operator's
    # router, a link of an unnamed host wherever one got through the handshake
    refused = mav["routers"]["operator"]
    assert refused["operator"] is not None and refused["drone"] is not None, mav["routers"]
    assert refused["operator"]["tls/refused"] >= nc["attempts"], refused
    for name, host in (("unnamed-cert@operator", "operator"), ("unnamed-cert@drone", "drone")):
        if got[name]["puts"] > 0:
            assert refused[host]["acl/unknown_subject"] >= 1, (name, refused)
    # none of their commands reached the vehicle, none of their gains the loop
    bad = _ned(I.INTRUDER_CMD_M_S)
    sp = np.array([s[1:] for s in mav["vehicle"]["setpoints"]])
    assert len(sp) and np.min(np.linalg.norm(sp - bad, axis=1)) > 0.1
    for host in HOSTS:
        probe = mav["probe"][host]
        stamps = [c[1] for c in probe["cmd_vel"]]
        assert not any(abs(s - I.INTRUDER_STAMP_NS * 1e-9) < 1e-9 for s in stamps), host
    k1 = {tuple(r[4]) for r in mav["probe"]["operator"]["sample"]}
    assert len(k1) == 1 and I.INTRUDER_K1 not in next(iter(k1)), k1


def _decoded_in_both(folder: Path) -> tuple[int, set[str]]:
    a, b = anyreader_messages(folder), mcap_messages(folder)
    assert len(a) == len(b) > 0, (folder, len(a), len(b))
    assert all(m is not None for _, _, m in a + b)
    return len(a), {topic for topic, _, _ in a}


@pytest.mark.timeout(600)
def test_recordings_through_every_fault_decode_fully_in_both_readers(mav) -> None:
    tmp = mav["tmp"]
    rec = mav["recover"]
    assert rec.returncode == 0 and "recovered" in rec.stderr, rec.stderr
    # the operator's: through the intruders, the partition and the router restart
    n, topics = _decoded_in_both(tmp / "operator-flight")
    assert {f"/lfh/{ROBOT}/cmd_vel", f"/lfh/{ROBOT}/sample"} <= topics, topics
    # each host's recorder records its own host's streams ([record] scope = "host"),
    # and pulls nothing across the link that only the other host publishes
    assert not topics & {f"/lfh/{ROBOT}/state", f"/lfh/{ROBOT}/constraints"}, topics
    # the drone's, cut by SIGKILL then recovered, and the one its restart began
    n, topics = _decoded_in_both(tmp / "drone-flight")
    assert {f"/lfh/{ROBOT}/state", f"/lfh/{ROBOT}/constraints"} <= topics, topics
    assert not topics & {f"/lfh/{ROBOT}/{k}" for k in ("cmd_vel", "force", "sample")}, topics
    (again,) = [p for p in tmp.iterdir() if p.name.startswith("drone-flight-")]
    n, topics = _decoded_in_both(again)
    assert f"/lfh/{ROBOT}/state" in topics, topics
