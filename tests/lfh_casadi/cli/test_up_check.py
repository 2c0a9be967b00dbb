"""``lfh up --check RIG``: the bundled mocap rigs, what each node needs, bad rigs named."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

pytest.importorskip("zenoh")

from lfh_casadi.cli.rig import load_rig  # noqa: E402
from lfh_casadi.cli.up import check_rig  # noqa: E402
from tests.support import REPO_ROOT  # noqa: E402

DATA = REPO_ROOT / "lfh_casadi" / "data"


def lfh_check(rig: Path, env_extra: dict[str, str] | None = None) -> subprocess.CompletedProcess:
    import os

    env = {**os.environ, **(env_extra or {})}
    return subprocess.run([sys.executable, "-m", "lfh_casadi.cli.main", "up", "--check",
                           str(rig)], capture_output=True, text=True, env=env, timeout=60)


def rig_copy(tmp_path: Path, name: str, *changes: tuple[str, str]) -> Path:
    text = (DATA / name).read_text()
    text = text.replace('world = "world-example.toml"', f'world = "{DATA / "world-example.toml"}"')
    for old, new in changes:
        assert old in text, old
        text = text.replace(old, new)
    path = tmp_path / name
    path.write_text(text)
    return path


def test_the_papers_rig_says_what_each_node_needs_and_starts_nothing(tmp_path) -> None:
    hd = tmp_path / "libHD.so"
    hd.write_bytes(b"")                                          # stands in for OpenHaptics
    out = lfh_check(DATA / "tello-touch-optitrack.toml", {"LFH_HD_LIB": str(hd)})
    assert out.returncode == 0, out.stdout + out.stderr
    text = out.stdout
    for needed in ("natnet:", "OptiTrack Motive", "server = 192.168.1.100:1510",
                   "mocap-state:", "pose/tello (mocap at 120 Hz", "state at 120 Hz",
                   "sdf:", "world-example.toml (4 obstacles)", "pose/person_1, pose/trolley",
                   "constraints at 50 Hz", "touch:", f"library: {hd}",
                   "tello:", "tello = 192.168.10.1:8889", "record:", "lfh up --check: ok"):
        assert needed in text, needed
    assert "warning: state:" not in text          # the Tello runs --no-state: one source
    assert "publishes: no state (--no-state)" in text
    assert "lfh up: started" not in out.stderr


def test_the_mavlink_mocap_rig_checks_and_a_missing_device_library_is_named(tmp_path) -> None:
    rig = load_rig(DATA / "mavlink-mocap-rig.toml")
    needs, warnings, errors = check_rig(rig)
    assert any("pose/quad (mocap at 240 Hz" in n for n in needs)
    assert any("udpin:0.0.0.0:14540" in n for n in needs)
    assert [e for e in errors if not e.startswith("drivers.touch")] == []
    hd = tmp_path / "nowhere" / "libHD.so"
    out = lfh_check(DATA / "mavlink-mocap-rig.toml", {"LFH_HD_LIB": str(hd)})
    assert out.returncode == 1
    assert f"error: drivers.touch: the OpenHaptics library {hd}: file not found" in out.stdout


@pytest.mark.parametrize("change, message", [
    (("rate_hz = 50.0", "rate_hz = 0.0"), "sdf.rate_hz"),
    (("body_stale_s = 0.5", "body_stale_s = 0.5\nspeed = 2"), "sdf.speed"),
    (("warmup_poses = 5", "warmup_poses = 0"), "mocap-state.warmup_poses"),
    (("body = \"tello\"", "body = \"tello 1\""), "mocap-state.body"),
])
def test_a_bad_table_fails_before_anything_starts_naming_the_field(tmp_path, change,
                                                                   message) -> None:
    out = lfh_check(rig_copy(tmp_path, "tello-touch-optitrack.toml", change))
    assert out.returncode == 2
    assert message in out.stderr and "lfh up: started" not in out.stderr


@pytest.mark.parametrize("change, message", [
    (("stale_s = 0.1                     # state", "stale_s = 0.03 # state"),
     "haptic.stale_s = 0.03 s is shorter than 3 periods of constraints from sdf (50 Hz"),
    (("max_gap_s = 0.05", "max_gap_s = 0.02"),
     "mocap-state.max_gap_s = 0.02 s is shorter than 3 mocap frames"),
    (("state_stale_s = 0.1", "state_stale_s = 0.01"),
     "sdf.state_stale_s = 0.01 s is shorter than 3 periods of state from mocap-state"),
    (('"--tello", "192.168.10.1:8889"', '"--tello", "nohost"'), "drivers.tello.args"),
    (('person = { k1', 'people = { k1'), "sdf.world"),
])
def test_timeouts_that_disagree_with_a_rate_and_bad_references_are_errors(tmp_path, change,
                                                                         message) -> None:
    rig = load_rig(rig_copy(tmp_path, "tello-touch-optitrack.toml", change))
    _, _, errors = check_rig(rig)
    assert any(message in e for e in errors), errors


def test_a_hosts_tcp_retransmission_ceiling_is_checked_before_its_part_of_a_rig_starts(
        tmp_path: Path) -> None:
    from lfh_casadi.cli.up import tcp_rto_advice

    sysctl = tmp_path / "tcp_rto_max_ms"
    sysctl.write_text("120000\n")                     # the kernel's default
    advice = tcp_rto_advice(sysctl)
    assert advice is not None and "120 s" in advice
    assert "sysctl -w net.ipv4.tcp_rto_max_ms=1000" in advice
    sysctl.write_text("1000\n")
    assert tcp_rto_advice(sysctl) is None
    advice = tcp_rto_advice(tmp_path / "absent")      # a kernel before 6.15
    assert advice is not None and "6.15" in advice
    sysctl.write_text("not a number\n")
    assert tcp_rto_advice(sysctl) is None             # unreadable: no advice, no crash
