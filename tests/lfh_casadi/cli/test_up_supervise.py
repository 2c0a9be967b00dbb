"""Node supervision of ``lfh up``, on the bundled sim rig on 127.0.0.1.

A killed recorder restarts into a new folder; a killed simulator (the
vehicle) stops the rig cleanly.
"""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import threading

import pytest

pytest.importorskip("zenoh")
pytest.importorskip("rosbags")

from lfh_casadi.cli.rig import load_rig, sim_rig_path  # noqa: E402
from tests.support.net import free_tcp_port, loopback_endpoint, wait_until  # noqa: E402

ROBOT = "supervise1"


def _pid(log: list[str], name: str, nth: int = 0) -> int:
    pids = re.findall(rf"started {name} \(pid (\d+)\)", "".join(log))
    return int(pids[nth])


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    # a zombie of a child lfh up has reaped is gone; one it has not is still "alive" here
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().split(")")[-1].split()[0] != "Z"
    except OSError:
        return False


def _size(path) -> int:
    try:
        return path.stat().st_size
    except OSError:
        return -1


@pytest.mark.timeout(300)
def test_a_killed_recorder_restarts_into_a_new_folder_and_a_killed_sim_stops_the_rig(
        tmp_path) -> None:
    text = sim_rig_path().read_text()
    text = text.replace('robot = "sim1"', f'robot = "{ROBOT}"')
    text = text.replace('endpoint = "tcp/127.0.0.1:7448"',
                        f'endpoint = "{loopback_endpoint(free_tcp_port())}"')
    rig_file = tmp_path / "rig.toml"
    rig_file.write_text(text)
    rig = load_rig(rig_file)
    assert rig.supervise.policy("record") == "restart" and rig.supervise.policy("sim") == "stop"
    out = tmp_path / "flight"
    up = subprocess.Popen([sys.executable, "-m", "lfh_casadi.cli.main", "up", str(rig_file),
                           "--out", str(out)], cwd=tmp_path, stdout=subprocess.PIPE,
                          stderr=subprocess.STDOUT, text=True)
    log: list[str] = []
    reader = threading.Thread(target=lambda: log.extend(up.stdout), daemon=True)
    reader.start()
    try:
        first = out / "flight.mcap"
        assert wait_until(lambda: _size(first) > 0, 120, 0.2), "".join(log)
        size = _size(first)
        assert wait_until(lambda: _size(first) > size, 30, 0.2), "the recording does not grow"
        rec = _pid(log, "record")
        os.kill(rec, signal.SIGKILL)
        second = tmp_path / "flight-r1" / "flight-r1.mcap"
        assert wait_until(lambda: _size(second) > 0, 120, 0.2), "".join(log)
        size = _size(second)
        assert wait_until(lambda: _size(second) > size + 10_000, 60, 0.2), \
            "the new recording does not grow"
        assert "restarting record" in "".join(log)
        assert up.poll() is None, "".join(log)              # the rig kept running
        children = [_pid(log, n) for n in rig.nodes if n not in ("record", "sim")]
        children.append(_pid(log, "record", 1))
        os.kill(_pid(log, "sim"), signal.SIGKILL)
        code = up.wait(90)
        reader.join(10)
        text_log = "".join(log)
        assert code == 1, text_log                          # the rig stopped, failed
        assert "sim exited with code -9" in text_log
        assert "restarting sim" not in text_log
        assert not any(_alive(p) for p in children), text_log
        # the others were stopped cleanly: the second recording was closed, not killed
        assert (tmp_path / "flight-r1" / "metadata.yaml").exists(), text_log
        assert not (out / "metadata.yaml").exists()         # the killed one was cut
    finally:
        if up.poll() is None:
            up.kill()
            up.wait(10)


@pytest.mark.timeout(200)
def test_a_killed_lfh_up_leaves_no_node_running_and_the_recording_closed(tmp_path) -> None:
    """SIGKILL of ``lfh up`` itself: each node gets SIGINT (PR_SET_PDEATHSIG) and stops cleanly."""
    text = sim_rig_path().read_text()
    text = text.replace('robot = "sim1"', 'robot = "supervise2"')
    text = text.replace('endpoint = "tcp/127.0.0.1:7448"',
                        f'endpoint = "{loopback_endpoint(free_tcp_port())}"')
    rig_file = tmp_path / "rig.toml"
    rig_file.write_text(text)
    rig = load_rig(rig_file)
    out = tmp_path / "flight"
    up = subprocess.Popen([sys.executable, "-m", "lfh_casadi.cli.main", "up", str(rig_file),
                           "--out", str(out)], cwd=tmp_path, stdout=subprocess.PIPE,
                          stderr=subprocess.STDOUT, text=True)
    log: list[str] = []
    reader = threading.Thread(target=lambda: log.extend(up.stdout), daemon=True)
    reader.start()
    children: list[int] = []
    try:
        first = out / "flight.mcap"
        assert wait_until(lambda: _size(first) > 0, 120, 0.2), "".join(log)
        children = [_pid(log, n) for n in rig.nodes]
        up.kill()
        up.wait(10)
        # orphans are reaped by init (or the container's reaper): gone, not zombies here
        assert wait_until(lambda: not any(_alive(p) for p in children), 60, 0.2), \
            [p for p in children if _alive(p)]
        assert (out / "metadata.yaml").exists()    # the recorder closed its file itself
    finally:
        for p in children:
            if _alive(p):
                os.kill(p, signal.SIGKILL)
