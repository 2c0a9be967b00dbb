"""The MAVLink rig over two hosts through a link with 50 ms delay and 5 % loss each way.

The rig of ``test_netns_mavlink`` (:func:`tests.hosts.netns.mavlink_two_host_rig`:
the stylus and its servo loop on ``operator``, the MAVLink driver, its test
vehicle and the SDF node on ``drone``, a recorder on each), with the
haptic loop's ``stale_s`` at 0.5 s (a link with 50 ms of delay and TCP's
retransmissions of lost packets needs more than the 0.1 s of one
machine). One run: healthy for a few seconds, then :data:`DELAY_MS` and
:data:`LOSS_PCT` on the packets leaving each host (``tc netem`` where the
kernel has it, the user-space link emulator otherwise:
:attr:`tests.hosts.netns.HostNet.impair`) for :data:`IMPAIRED_S`, then
clean again. It checks, in the impaired window: the commands arrive on the
drone host later by at least the delay (the impairment is on the path);
the vehicle keeps receiving setpoints that follow the operator's commands
at most of the clean rate, holding (its command timeout) at most 5 points
more often than on the clean link; the operator's state keeps 70 % of its
rate; the force keeps flowing and the loop's inputs are stale at most 10 %
of the time; both recordings decode fully in rosbags' AnyReader and in
``mcap``, each holding its own host's streams.

What crosses the link matters: at 50 ms and 5 % loss each way TCP's
loss-limited throughput is about 100 kB/s. With each host's recorder
recording every key (``[record] scope = "rig"``) the operator's 1 kHz
``sample`` and ``force`` crossed too, and the link backed up for seconds
(seen: holds 7-11 %, samples 4 s late, 16 % of them stale). With ``scope =
"host"`` (the default) only ``cmd_vel``, ``state``, ``constraints`` and the
status cross (seen: no holds, no stale sample).

Skipped (with the reason) unless namespaces can be made (root, iproute2).
"""

from __future__ import annotations

import json
import re
import signal
import time

import numpy as np
import pytest

pytest.importorskip("zenoh")
pytest.importorskip("pymavlink")
pytest.importorskip("rosbags")
pytest.importorskip("mcap_ros2")

from lfh_casadi.cli.rig import load_rig  # noqa: E402
from tests.hosts.netns import (  # noqa: E402
    HostNet,
    HostProcesses,
    mavlink_two_host_rig,
    netns_unavailable,
)
from tests.hosts.test_netns_mavlink import _decoded_in_both, _ned, start_mavpeer  # noqa: E402

ROBOT = "mav2"
HOSTS = ("operator", "drone")
DELAY_MS = 50.0
LOSS_PCT = 5.0
IMPAIRED_S = 20.0
#: the loop's stale time on this rig [s]: the delay, and a retransmission or two
STALE_S = 0.5
LAG_S = 10.0


@pytest.fixture(scope="module")
def impaired(tmp_path_factory):
    """Run the MAVLink rig over two hosts, healthy then impaired; the logs of it all."""
    reason = netns_unavailable()
    if reason:
        pytest.skip(reason)
    tmp = tmp_path_factory.mktemp("impaired")
    net = HostNet(list(HOSTS), net=76, link="auto")
    run = HostProcesses(net)
    try:
        rig_file = mavlink_two_host_rig(tmp, net, ROBOT)
        text = re.sub(r"(?m)^stale_s = .*$", f"stale_s = {STALE_S}", rig_file.read_text())
        rig_file.write_text(text)
        rig = load_rig(rig_file)
        assert rig.haptic.stale_s == STALE_S
        peer = start_mavpeer(run)
        logs: dict[str, list[str]] = {h: [] for h in HOSTS}
        ups = {}
        for host in HOSTS:      # the router host first
            ups[host] = run.up(host, rig_file, tmp, logs[host])
        probe_out: dict[str, list[str]] = {h: [] for h in HOSTS}
        probes = {}
        for host in HOSTS:
            probes[host] = run.probe(host, rig_file, probe_out[host])
        t_end = time.monotonic() + 120
        while time.monotonic() < t_end:
            if all("running" in "".join(logs[h]) for h in HOSTS):
                break
            time.sleep(0.5)
        marks = {"t_up": time.time()}
        emulated = net.impair == "linkemu"
        time.sleep(1.0)
        stats0 = net.emulator_stats() if emulated else {}
        t0 = time.time()
        time.sleep(5.0)
        marks["t_clean_end"] = time.time()
        stats1 = net.emulator_stats() if emulated else {}
        # what each host sends across the clean link [B/s]: the rig's own traffic
        sent_b_s = {h: (stats1["bytes_from"][net.addr[h]] - stats0["bytes_from"][net.addr[h]])
                    / (marks["t_clean_end"] - t0) for h in HOSTS} if emulated else {}
        for host in HOSTS:
            net.netem(host, DELAY_MS, LOSS_PCT)
        marks["t_impaired"] = time.time()
        time.sleep(IMPAIRED_S)
        marks["t_impaired_end"] = time.time()
        link_stats = net.emulator_stats() if emulated else {}
        for host in HOSTS:
            net.netem(host)
        time.sleep(2.0)
        for h in HOSTS:
            probes[h].stdin.close()
        for h in HOSTS:
            probes[h].wait(60)
        for h in HOSTS:
            ups[h].send_signal(signal.SIGINT)
        codes = {h: ups[h].wait(90) for h in HOSTS}
        peer.stdin.close()
        vehicle = json.loads(peer.stdout.read().splitlines()[-1])
        peer.wait(30)
        run.join_readers()
        data = {h: json.loads(probe_out[h][-1]) for h in HOSTS}
        print(f"impairment by {net.impair}: {DELAY_MS:g} ms, {LOSS_PCT:g} % each way; "
              f"emulator {link_stats}; sent across the clean link, B/s: {sent_b_s}")
        yield {"rig": rig, "tmp": tmp, "marks": marks, "probe": data, "vehicle": vehicle,
               "sent_b_s": sent_b_s,
               "codes": codes, "impair": net.impair, "link": link_stats,
               "logs": {h: "".join(v) for h, v in logs.items()}}
    finally:
        run.stop()
        net.close()


def _windows(m: dict) -> dict[str, tuple[float, float]]:
    # the impaired window from 1 s in (the queues of the clean link drained)
    return {"clean": (m["t_up"] + 1.0, m["t_clean_end"]),
            "impaired": (m["t_impaired"] + 1.0, m["t_impaired_end"])}


@pytest.mark.timeout(600)
def test_the_impairment_is_on_the_path_and_both_hosts_stop_cleanly(impaired) -> None:
    assert impaired["codes"] == {"operator": 0, "drone": 0}, impaired["logs"]
    w = _windows(impaired["marks"])
    lat = {k: [(t - s) * 1e3 for t, s, *_ in impaired["probe"]["drone"]["cmd_vel"]
               if a <= t < b] for k, (a, b) in w.items()}
    assert lat["clean"] and lat["impaired"], {k: len(v) for k, v in lat.items()}
    # every command crossed the link: not one arrived sooner than the delay
    assert min(lat["impaired"]) >= DELAY_MS, min(lat["impaired"])
    if impaired["impair"] == "linkemu":
        lost = impaired["link"]["lost"]
        assert lost > 0.02 * impaired["link"]["forwarded"], impaired["link"]


@pytest.mark.timeout(600)
def test_only_what_the_drone_hosts_nodes_use_crosses_the_link(impaired) -> None:
    # the operator's 1 kHz streams: cmd_vel crosses (the driver's), sample and force do not
    # (each host's recorder records its own: [record] scope = "host"). One cmd_vel is one
    # TCP segment of about 150 bytes on a clean link; with sample and force as well the
    # operator sent 970 kB/s (seen with scope = "rig"), 190 kB/s without
    sent = impaired["sent_b_s"]
    if not sent:
        pytest.skip("the link's bytes are counted by the link emulator only")
    assert sent["operator"] < 300 * 1000, sent


@pytest.mark.timeout(600)
def test_the_vehicle_follows_the_operator_and_does_not_hold(impaired) -> None:
    from bridge import messages as M
    from bridge.recording import read_messages

    recorded = read_messages(impaired["tmp"] / "operator-flight",
                             topics=[f"/lfh/{ROBOT}/cmd_vel"])
    sent = sorted((c.stamp_ns * 1e-9, *_ned(c.vel_m_s))
                  for c in (M.decode_cmd_vel(x.data) for x in recorded))
    sent_t = np.array([r[0] for r in sent])
    sent_v = np.array([r[1:] for r in sent])
    rate, held = {}, {}
    for name, (t0, t1) in _windows(impaired["marks"]).items():
        sp = [s for s in impaired["vehicle"]["setpoints"] if t0 <= s[0] < t1]
        rate[name] = len(sp) / (t1 - t0)
        moving = [s for s in sp if np.linalg.norm(s[1:]) > 1e-3]
        held[name] = 1.0 - len(moving) / max(1, len(sp))
        matched = 0
        for t, *v in moving:
            win = (sent_t >= t - LAG_S) & (sent_t <= t + 0.005)
            if win.any() and np.min(np.linalg.norm(sent_v[win] - np.array(v), axis=1)) < 1e-4:
                matched += 1
        assert matched >= 0.95 * len(moving), (name, matched, len(moving))
    print(f"setpoints per s {rate}, share of holds {held}")
    assert rate["impaired"] > 0.7 * rate["clean"], rate
    # the driver holds after its command timeout (0.25 s) without cmd_vel: a lost segment
    # resent once (200 ms and more) may get there, rarely
    assert held["impaired"] <= held["clean"] + 0.05, held


@pytest.mark.timeout(600)
def test_state_and_force_keep_flowing_and_the_inputs_are_mostly_fresh(impaired) -> None:
    op = impaired["probe"]["operator"]
    w = _windows(impaired["marks"])
    state_hz = {k: sum(1 for t, _ in op["state"] if a <= t < b) / (b - a)
                for k, (a, b) in w.items()}
    assert state_hz["impaired"] > 0.7 * state_hz["clean"], state_hz
    a, b = w["impaired"]
    samples = [r for r in op["sample"] if a <= r[3] < b]
    stale = [r for r in samples if r[2] & 64]
    forces = [f for _, f, st in op["force"] if a <= st < b]
    print(f"state Hz {state_hz}; impaired: {len(samples)} samples, {len(stale)} stale, "
          f"{sum(f > 0 for f in forces)} of {len(forces)} forces non-zero")
    assert len(samples) > 50 and forces
    # TCP resends a lost segment after at least 200 ms, a twice lost one after 600 ms:
    # stale stretches may happen (the loop then ramps the force to zero), seldom
    assert len(stale) <= 0.1 * len(samples), (len(stale), len(samples), stale[:5])
    assert max(forces) > 0.05, max(forces)


@pytest.mark.timeout(600)
def test_recordings_through_the_impaired_link_decode_fully_in_both_readers(impaired) -> None:
    tmp = impaired["tmp"]
    n, topics = _decoded_in_both(tmp / "operator-flight")
    assert {f"/lfh/{ROBOT}/cmd_vel", f"/lfh/{ROBOT}/sample"} <= topics, topics
    # each host's recorder records its own host's streams ([record] scope = "host"),
    # and pulls nothing across the link that only the other host publishes
    assert not topics & {f"/lfh/{ROBOT}/state", f"/lfh/{ROBOT}/constraints"}, topics
    n, topics = _decoded_in_both(tmp / "drone-flight")
    assert {f"/lfh/{ROBOT}/state", f"/lfh/{ROBOT}/constraints"} <= topics, topics
    assert not topics & {f"/lfh/{ROBOT}/{k}" for k in ("cmd_vel", "force", "sample")}, topics
