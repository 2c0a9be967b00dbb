"""``lfh run NAME`` runs drivers as well as rig nodes; rig files start drivers; ``lfh up`` flies.

The end-to-end test starts the shipped ``mavlink-rig.toml`` (scripted
stylus with the haptic loop's C servo in its process, MAVLink driver,
recorder) with ``lfh up`` against the pymavlink vehicle peer, all on
127.0.0.1 with explicit ports and multicast scouting off, and stops it with
SIGINT.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time
import types

import pytest

from bridge.keys import Keys
from bridge.nodes.serve import serve
from drivers import registry
from lfh_casadi.cli import main as cli
from lfh_casadi.cli import run as cli_run
from lfh_casadi.cli.rig import load_rig, parse_rig
from lfh_casadi.cli.up import node_command
from lfh_casadi.errors import ValidationError
from tests.support import REPO_ROOT
from tests.support.net import free_tcp_port, free_udp_port, loopback_endpoint

ROOT = REPO_ROOT
MAVLINK_RIG = ROOT / "lfh_casadi" / "data" / "mavlink-rig.toml"

pytestmark = pytest.mark.timeout(30)


def rig_doc(**extra) -> dict:
    return {"robot": "r1", "gains": {"person": {"k1": 1.0, "k2": 2.0}}, **extra}


# ------------------------------------------------------------------ lfh run NAME


def test_lfh_run_tello_help_shows_the_tello_drivers_own_options(capsys) -> None:
    with pytest.raises(SystemExit) as exit_:
        cli.main(["run", "tello", "--help"])
    assert exit_.value.code == 0
    out = capsys.readouterr().out
    assert out.startswith("usage: lfh run tello")
    for option in ("--tello HOST:PORT", "--takeoff", "--no-land", "--connect"):
        assert option in out, out


def test_the_module_lfh_up_starts_dispatches_to_drivers_too() -> None:
    res = subprocess.run([sys.executable, "-m", "lfh_casadi.cli.run", "mavlink", "--help"],
                         capture_output=True, text=True, timeout=20, cwd=ROOT)
    assert res.returncode == 0, res.stderr
    assert "usage: lfh run mavlink" in res.stdout and "--address" in res.stdout


def test_a_global_verbose_flag_goes_to_the_driver(capsys) -> None:
    with pytest.raises(SystemExit) as exit_:
        cli.main(["-v", "run", "tello", "--help"])
    assert exit_.value.code == 0 and "usage: lfh run tello" in capsys.readouterr().out


def test_lfh_run_help_lists_rig_nodes_and_drivers(capsys) -> None:
    with pytest.raises(SystemExit) as exit_:
        cli.main(["run", "--help"])
    assert exit_.value.code == 0
    out = capsys.readouterr().out
    for name in (*cli_run.NODES, *registry.DRIVERS):
        assert name in out, (name, out)
    assert "--rig" in out and "extra [mavlink]" in out


@pytest.mark.parametrize("main", [cli.main, cli_run.main], ids=["lfh", "cli_run"])
def test_an_unknown_name_exits_2_listing_every_node_and_driver(main, capsys) -> None:
    assert main(["run", "telo"] if main is cli.main else ["telo"]) == 2
    err = capsys.readouterr().err
    assert "'telo'" in err
    for name in (*cli_run.NODES, *registry.DRIVERS):
        assert name in err, (name, err)


def test_a_driver_named_after_rig_options_says_to_put_it_first(capsys) -> None:
    assert cli.main(["run", "--robot", "x", "tello"]) == 2
    assert "lfh run tello --help" in capsys.readouterr().err


def test_a_missing_optional_dependency_names_the_extra(monkeypatch, capsys) -> None:
    monkeypatch.setitem(registry.DRIVERS, "fake", "no_such_module_for_lfh:main")
    monkeypatch.setitem(registry.EXTRAS, "fake", "fakeextra")
    assert cli.main(["run", "fake"]) == 2
    err = capsys.readouterr().err
    assert "lfh run fake: error:" in err and "pip install -e '.[fakeextra]'" in err


def test_a_dependency_missing_at_start_names_the_extra_too(monkeypatch, capsys) -> None:
    def main(argv):
        raise ModuleNotFoundError("No module named 'zenoh'", name="zenoh")

    monkeypatch.setitem(sys.modules, "lfh_fake_driver", types.SimpleNamespace(main=main))
    monkeypatch.setitem(registry.DRIVERS, "fake", "lfh_fake_driver:main")
    monkeypatch.setitem(registry.EXTRAS, "fake", "mavlink")
    assert cli_run.main(["fake", "--x"]) == 2
    assert "pip install -e '.[bus]'" in capsys.readouterr().err   # zenoh is in the bus extra


def test_driver_arguments_reach_the_driver_untouched(monkeypatch) -> None:
    seen = []
    monkeypatch.setitem(sys.modules, "lfh_fake_driver",
                        types.SimpleNamespace(main=lambda argv: seen.append(argv) or 7))
    monkeypatch.setitem(registry.DRIVERS, "fake", "lfh_fake_driver:main")
    assert cli.main(["run", "fake", "--rig", "x", "-h"]) == 7
    assert seen == [["--rig", "x", "-h"]]


# ------------------------------------------------------------------ serve (rig nodes and drivers)


class FakeNode:
    """A node that runs until stopped; ``on_start`` / ``on_stop`` run inside start / stop."""

    name = "fake"
    keys = Keys("f1")

    def __init__(self, on_start=None, on_stop=None) -> None:
        self.on_start, self.on_stop = on_start, on_stop
        self.started = self.stopped = False

    def start(self) -> None:
        if self.on_start:
            self.on_start()
        self.started = True

    def stop(self) -> None:
        if self.on_stop:
            self.on_stop()
        self.stopped = True

    @property
    def running(self) -> bool:
        return self.started and not self.stopped

    def wait(self, timeout_s: float) -> bool:
        time.sleep(timeout_s)
        return False

    def status(self):
        return types.SimpleNamespace(message="fine", counters={"fault/x": 1, "timing/p50": 3})


def signal_self(sig: int):
    return lambda: (os.kill(os.getpid(), sig), time.sleep(0.05))


def test_a_signal_while_starting_ends_serve_cleanly_and_restores_the_handlers(capsys) -> None:
    before = signal.getsignal(signal.SIGINT), signal.getsignal(signal.SIGTERM)
    node = FakeNode(on_start=signal_self(signal.SIGINT))
    assert serve(node) == 0
    assert not node.started and not node.stopped     # start cleans up after itself
    assert "interrupted while starting" in capsys.readouterr().err
    assert (signal.getsignal(signal.SIGINT), signal.getsignal(signal.SIGTERM)) == before


def test_sigterm_stops_a_running_node_and_signals_while_stopping_are_ignored(capsys) -> None:
    def stopping() -> None:
        signal_self(signal.SIGINT)()
        signal_self(signal.SIGTERM)()

    node = FakeNode(on_stop=stopping)
    threading.Timer(0.3, lambda: os.kill(os.getpid(), signal.SIGTERM)).start()
    t0 = time.monotonic()
    assert serve(node, seconds=10.0) == 0
    assert time.monotonic() - t0 < 3.0 and node.stopped
    err = capsys.readouterr().err
    assert err.count("is stopping (bounded), please wait") == 2
    assert "lfh: fake stopped; fine; counters {'fault/x': 1}" in err


def test_serve_ends_after_seconds() -> None:
    node = FakeNode()
    t0 = time.monotonic()
    assert serve(node, seconds=0.3) == 0
    assert 0.25 < time.monotonic() - t0 < 2.0 and node.stopped


# ------------------------------------------------------------------ rig files with drivers


def test_a_rig_with_a_driver_loads_and_lfh_up_builds_the_driver_command(tmp_path) -> None:
    rig_file = tmp_path / "rig.toml"
    rig_file.write_text('robot = "px9"\nendpoint = "tcp/127.0.0.1:7600"\n'
                        'nodes = ["haptic", "mavlink", "record"]\n'
                        '[gains]\nperson = { k1 = 1.0, k2 = 2.0 }\n'
                        '[drivers.mavlink]\n'
                        'args = ["--address", "udpin:127.0.0.1:14550"]\n')
    rig = load_rig(rig_file)
    assert rig.nodes == ("haptic", "mavlink", "record")
    assert rig.drivers["mavlink"].args == ("--address", "udpin:127.0.0.1:14550")
    ep = "tcp/127.0.0.1:7600"
    assert node_command("mavlink", rig, None, ep) == [
        sys.executable, "-m", "lfh_casadi.cli.run", "mavlink", "--robot", "px9",
        "--connect", ep, "--address", "udpin:127.0.0.1:14550"]
    assert node_command("mavlink", rig, ep, None)[5:9] == ["px9", "--listen", ep, "--address"]
    # rig nodes still read the rig file
    assert node_command("haptic", rig, ep, None) == [
        sys.executable, "-m", "lfh_casadi.cli.run", "haptic", "--rig", str(rig_file),
        "--listen", ep]
    assert node_command("record", rig, None, ep, tmp_path / "o")[2:5] == [
        "lfh_casadi.cli.record", str(tmp_path / "o"), "--rig"]


def test_a_driver_without_a_table_runs_without_arguments() -> None:
    rig = parse_rig(rig_doc(nodes=["tello"]))
    assert rig.drivers["tello"].args == ()


@pytest.mark.parametrize("extra, field", [
    ({"nodes": ["haptic", "telo"]}, "nodes"),
    ({"nodes": ["mavlink"], "drivers": {"mavlnk": {"args": []}}}, "drivers.mavlnk"),
    ({"nodes": ["haptic"], "drivers": {"mavlink": {"args": []}}}, "drivers.mavlink"),
    ({"nodes": ["mavlink"], "drivers": {"mavlink": {"argz": []}}}, "drivers.mavlink.argz"),
    ({"nodes": ["mavlink"], "drivers": {"mavlink": {"args": "--arm"}}}, "drivers.mavlink.args"),
    ({"nodes": ["mavlink"], "drivers": {"mavlink": {"args": ["--robot", "x"]}}},
     "drivers.mavlink.args"),
    ({"nodes": ["tello"], "drivers": {"tello": {"args": ["--connect=tcp/1.2.3.4:1"]}}},
     "drivers.tello.args"),
    ({"nodes": ["tello"], "drivers": {"tello": ["--takeoff"]}}, "drivers.tello"),
    ({"nodes": ["tello"], "drivers": "tello"}, "drivers"),
])
def test_bad_driver_settings_name_the_key(extra, field) -> None:
    with pytest.raises(ValidationError) as err:
        parse_rig(rig_doc(**extra))
    assert err.value.field == field, str(err.value)


def test_an_unknown_node_name_lists_the_drivers_too() -> None:
    with pytest.raises(ValidationError, match="mavlink"):
        parse_rig(rig_doc(nodes=["haptic", "px4"]))


def test_the_shipped_mavlink_rig_runs_the_loop_the_stylus_the_driver_and_the_recorder() -> None:
    rig = load_rig(MAVLINK_RIG)
    assert rig.nodes == ("stylus", "mavlink", "record")
    assert rig.stylus.loop == "servo"        # the haptic loop runs in the stylus process
    assert "--address" in rig.drivers["mavlink"].args


# ------------------------------------------------------------------ lfh up, for real


@pytest.mark.timeout(60)
def test_lfh_up_of_the_mavlink_rig_flies_the_vehicle_and_stops_cleanly_on_sigint(
        tmp_path) -> None:
    pytest.importorskip("pymavlink")
    pytest.importorskip("zenoh")
    pytest.importorskip("rosbags")
    from tests.support.peers.mavlink_vehicle import MavlinkVehicle

    port, mav_port = free_tcp_port(), free_udp_port()
    text = MAVLINK_RIG.read_text()
    for old, new in [('robot = "px4"', 'robot = "uptest"'),
                     ("tcp/127.0.0.1:7448", loopback_endpoint(port)),
                     ("udpin:127.0.0.1:14540", f"udpin:127.0.0.1:{mav_port}")]:
        assert old in text
        text = text.replace(old, new)
    rig_file = tmp_path / "rig.toml"
    rig_file.write_text(text)
    out = tmp_path / "flight"
    with MavlinkVehicle(f"udpout:127.0.0.1:{mav_port}", armed=True, mode="OFFBOARD") as vehicle:
        up = subprocess.Popen([sys.executable, "-m", "lfh_casadi.cli.main", "up", str(rig_file),
                               "--out", str(out), "--grace", "5"], cwd=tmp_path,
                              stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        log: list[str] = []
        reader = threading.Thread(target=lambda: log.extend(up.stdout), daemon=True)
        reader.start()
        try:
            t_end = time.monotonic() + 25
            moving = False
            while time.monotonic() < t_end and up.poll() is None and not moving:
                moving = any(any(v != 0.0 for v in sp.vel_ned_m_s) for sp in vehicle.setpoints)
                time.sleep(0.1)
            assert moving, "".join(log)          # stylus -> cmd_vel -> driver -> vehicle
            time.sleep(0.5)
            t0 = time.monotonic()
            up.send_signal(signal.SIGINT)
            code = up.wait(timeout=20)
            stop_s = time.monotonic() - t0
        finally:
            if up.poll() is None:
                up.kill()
                up.wait(5)
            reader.join(5)
        last = vehicle.setpoints[-1].vel_ned_m_s
    text_log = "".join(log)
    assert code == 0, text_log
    assert stop_s < 15, text_log
    assert "lfh: mavlink running on lfh/uptest/" in text_log, text_log
    for name in ("stylus", "mavlink", "recorder"):
        assert f"lfh: {name} stopped" in text_log, text_log
    assert last == (0.0, 0.0, 0.0)                 # the driver held the vehicle on its way out
    assert (out / "metadata.yaml").exists()         # the recorder closed its bag
