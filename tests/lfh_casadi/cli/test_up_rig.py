"""The whole simulated rig over Zenoh on 127.0.0.1, as separate processes.

scripted stylus with the haptic loop in its process (the C servo on a C timer
thread, ``--loop servo``) -> simulated drone -> recorder -> ``lfh fit`` on the
recording; ``lfh status`` while it runs; a subscriber written only with
eclipse-zenoh and rosbags decodes every key of the README's table; Ctrl-C
(SIGINT) stops ``lfh up`` cleanly.
"""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import threading
import time

import numpy as np
import pytest

zenoh = pytest.importorskip("zenoh")
pytest.importorskip("rosbags")

from bridge import messages as M  # noqa: E402
from bridge.config import BusSettings, open_session  # noqa: E402
from bridge.keys import Keys  # noqa: E402
from lfh_casadi.cli.rig import load_rig, sim_rig_path  # noqa: E402
from tests.support import REPO_ROOT  # noqa: E402
from tests.support.net import free_tcp_port, loopback_endpoint  # noqa: E402

ROOT = REPO_ROOT
ROBOT = "rigtest"


def lfh(*args: str) -> list[str]:
    return [sys.executable, "-m", "lfh_casadi.cli.main", *args]


@pytest.fixture(scope="module")
def rig_run(tmp_path_factory):
    """Run the bundled rig (own port and robot id) for a few seconds; stop it with SIGINT.

    While it runs: ``lfh status --json``, the independent subscriber, and
    extra publishers for the keys the simulated rig does not use (gains,
    image, pose).
    """
    tmp = tmp_path_factory.mktemp("rig")
    port = free_tcp_port()
    text = sim_rig_path().read_text()
    text = text.replace('robot = "sim1"', f'robot = "{ROBOT}"')
    text = text.replace('endpoint = "tcp/127.0.0.1:7448"',
                        f'endpoint = "{loopback_endpoint(port)}"')
    rig_file = tmp / "rig.toml"
    rig_file.write_text(text)
    rig = load_rig(rig_file)
    assert rig.robot == ROBOT and rig.endpoint.endswith(str(port))
    out = tmp / "flight"
    up = subprocess.Popen(lfh("up", str(rig_file), "--out", str(out)), cwd=tmp,
                          stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    log: list[str] = []
    reader = threading.Thread(target=lambda: log.extend(up.stdout), daemon=True)
    reader.start()
    result = {"tmp": tmp, "rig": rig, "out": out, "log": log}
    try:
        t_end = time.monotonic() + 30
        while not (out / f"{out.name}.mcap").exists() and time.monotonic() < t_end:
            time.sleep(0.1)
        result["t_ready"] = time.monotonic()
        time.sleep(0.5)
        ep = rig.endpoint
        # listens until every key of the table arrived, then 3 s more; 20 s at most
        indep = subprocess.Popen(
            [sys.executable, str(ROOT / "tests" / "support" / "bus_independent_subscriber.py"),
             str(ROOT / "README.md"), str(ROOT / "bridge" / "msg" / "lfh_msgs" / "msg"), ROBOT,
             ep, "3.0", "20.0"], stdout=subprocess.PIPE, text=True)
        status = subprocess.Popen(lfh("status", "--rig", str(rig_file), "--json", "--seconds",
                                      "2.5"), stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                  text=True)
        ready = indep.stdout.readline().split()
        assert ready[:1] == ["subscribed"] and len(ready) == 2, ready
        indep_zid = ready[1]
        keys = Keys(ROBOT)
        img = M.encode(M.Image.from_array(np.ones((4, 6), dtype=np.float32), "32FC1",
                                          time.time_ns()))
        # gains the loop knows (unchanged values), published like lfh fit would
        gains = M.encode(M.Gains(rig.gains.group_names, rig.gains.k1, rig.gains.k2, "fit:test"))
        with open_session(BusSettings(connect=[ep])) as s:
            # A Zenoh peer delivers a put only over a link to the subscriber's session (made
            # by gossip discovery, seconds on a loaded machine): wait for it (bounded), then
            # keep publishing the keys the simulated rig does not use until the subscriber
            # is done, so none is sent into the void (gains, "on change": re-sent unchanged
            # once a second, like a tool re-announcing them).
            t0 = time.monotonic()
            while (indep_zid not in {str(z) for z in s.info.peers_zid()}
                   and indep.poll() is None and time.monotonic() < t0 + 20):
                time.sleep(0.02)
            result["linked_s"] = time.monotonic() - t0
            next_gains = 0.0
            while indep.poll() is None and time.monotonic() < t0 + 30:
                s.put(keys.image("fpv").key, img)
                s.put(keys.pose("tree_1").key, M.encode(M.Pose([1.0, 2.0, 0.0],
                                                               stamp_ns=time.time_ns())))
                if time.monotonic() >= next_gains:
                    s.put(keys.gains.key, gains)
                    next_gains = time.monotonic() + 1.0
                time.sleep(0.05)
        out_status, err_status = status.communicate(timeout=30)
        result["status"] = (status.returncode, out_status, err_status)
        out_indep, _ = indep.communicate(timeout=30)
        result["independent"] = json.loads(out_indep.strip().splitlines()[-1])
        t0 = time.monotonic()
        result["run_s"] = t0 - result["t_ready"]
        up.send_signal(signal.SIGINT)
        result["up_code"] = up.wait(timeout=30)
        result["stop_s"] = time.monotonic() - t0
    finally:
        if up.poll() is None:
            up.kill()
            up.wait(5)
        reader.join(5)
    return result


@pytest.mark.timeout(120)
def test_lfh_up_runs_every_node_and_ctrl_c_stops_it_cleanly(rig_run) -> None:
    log = "".join(rig_run["log"])
    assert rig_run["up_code"] == 0, log
    assert rig_run["stop_s"] < 15, log
    for name in ("sim", "stylus", "recorder"):
        assert f"lfh: {name} stopped" in log, log
    assert "lfh: haptic" not in log, log     # no separate haptic-loop process: the servo loop
    assert (rig_run["out"] / "metadata.yaml").exists()       # closed, not killed


@pytest.mark.timeout(120)
def test_lfh_status_shows_each_nodes_rate_faults_and_watchdog(rig_run) -> None:
    code, out, err = rig_run["status"]
    assert code == 0, err
    nodes = {d["node"]: d for d in map(json.loads, out.splitlines())}
    assert {"haptic", "sim", "stylus", "recorder"} <= set(nodes), out
    # rates of the running nodes (nominal 1 kHz and 100 Hz), measured while this test's own
    # Python subscriber decodes every payload on the same 2 cores: the status shows live
    # rates, not their nominal values (a fresh CI machine gave the sim 45.8 Hz once)
    assert nodes["haptic"]["rates_hz"]["step"] > 300
    assert nodes["sim"]["rates_hz"]["step"] > 25
    assert nodes["haptic"]["watchdog"] in (0, 1, 2)
    assert "steps" in nodes["haptic"]["counters"]
    # status/haptic comes from the servo loop in the stylus process: the C servo's counters
    servo = nodes["haptic"]["counters"]
    assert servo["servo/ticks"] > 300 and servo["servo/overflows"] == 0, servo
    assert "servo/missed" in servo and "servo/realtime" in servo


@pytest.mark.timeout(120)
def test_an_independent_subscriber_decodes_every_key_of_the_readme_table(rig_run) -> None:
    stats = rig_run["independent"]
    assert len(stats) == 9, stats
    for key, st in stats.items():
        assert st["received"] > 0, (key, st)
        assert st["errors"] == 0 and st["decoded"] == st["received"], (key, st)
    # a Python subscriber decoding every payload keeps up with part of the 1 kHz stream on a
    # loaded machine (Zenoh drops on its link only; the recorder's test checks completeness)
    assert stats["lfh/<robot>/sample"]["received"] > 300
    assert "constraints" in stats["lfh/<robot>/sample"]["example"]["fields"]


@pytest.mark.timeout(120)
def test_the_recording_holds_every_step_and_lfh_fit_reads_it(rig_run, tmp_path) -> None:
    from bridge import recording as R
    from tests.support.fitting import assert_the_fit_reduced_the_mse, edits_at_force_peaks, lfh_fit

    out = rig_run["out"]
    counts: dict[str, int] = {}
    seqs = []
    for m in R.read_messages(out):
        counts[m.key] = counts.get(m.key, 0) + 1
        if m.key.endswith("/sample"):
            seqs.append(M.decode_sample(m.data).seq)
    keys = Keys(ROBOT)
    for key in (keys.cmd_vel, keys.state, keys.constraints, keys.force, keys.sample,
                keys.gains, keys.image("fpv"), keys.pose("tree_1"), keys.status("haptic")):
        assert counts.get(key.key, 0) > 0, (key.key, counts)
    seqs = np.asarray(seqs)
    # the recorder started after the loop: from its first sample on, none is missing
    assert np.all(np.diff(seqs) == 1), np.flatnonzero(np.diff(seqs) != 1)
    session = R.load_session(out)
    assert session.group_names == rig_run["rig"].gains.group_names
    assert session.f_max == rig_run["rig"].haptic.f_max      # the loop's clip is recorded
    # stronger at the three largest forces: reachable with one global (k1, k2) (on a safe
    # flight h > 0, so a smaller k1 lowers every bound B = x_vᵀHx_v + k2 ḣ + k1 h and the
    # projection pushes harder), so the fit on the recording must match the edits better
    edits = edits_at_force_peaks(session, (1.6, 1.4, 1.5))
    assert edits.m == 3, edits
    metrics = lfh_fit(out, edits, tmp_path / "fit", variant="global", method="diffqp")
    assert (tmp_path / "fit" / "gains-global.toml").exists()
    assert_the_fit_reduced_the_mse(metrics, "global")
    assert "Global" in metrics["stdout"]
