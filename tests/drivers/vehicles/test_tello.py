"""Tello driver against a Tello-protocol UDP peer on 127.0.0.1 (real SDK wire format)."""

from __future__ import annotations

import math
import time

import numpy as np
import pytest

from drivers import registry
from drivers.errors import CommandRejected, DriverTimeout
from drivers.vehicles.tello import TelloClient
from drivers.vehicles.tello_wire import parse_state, tello_to_world, world_to_rc
from lfh_casadi.errors import ValidationError
from tests.support.peers import Collector, Publisher, free_port, wait_until
from tests.support.peers.tello_peer import TelloPeer
from tests.support.processes import module_process, sigterm

zenoh = pytest.importorskip("zenoh")

from bridge import messages as M  # noqa: E402
from bridge.config import BusSettings, open_session  # noqa: E402
from bridge.keys import Keys  # noqa: E402
from drivers.vehicles.tello_node import TelloNode, TelloSettings  # noqa: E402

pytestmark = pytest.mark.timeout(30)

SDK2 = (b"mid:-1;x:0;y:0;z:0;mpry:0,0,0;pitch:1;roll:-2;yaw:-45;vgx:3;vgy:-4;vgz:0;templ:60;"
        b"temph:62;tof:10;h:0;bat:87;baro:41.37;time:0;agx:0.00;agy:0.00;agz:-1000.00;\r\n")


# ------------------------------------------------------------------ packets and frames


def test_sdk2_and_sdk13_state_packets_parse_with_units_in_names() -> None:
    s = parse_state(SDK2)
    assert (s.pitch_deg, s.roll_deg, s.yaw_deg) == (1.0, -2.0, -45.0)
    assert s.vel_units == (3.0, -4.0, 0.0) and s.battery_pct == 87 and s.baro_m == 41.37
    s13 = parse_state("pitch:0;roll:0;yaw:0;vgx:0;vgy:0;vgz:0;templ:1;temph:2;tof:10;h:55;"
                      "bat:9;baro:1.0;time:3;agx:1;agy:2;agz:3;\r\n")
    assert s13.height_cm == 55 and s13.acc_mg == (1.0, 2.0, 3.0)


@pytest.mark.parametrize("packet, field", [
    (b"", "packet"),
    (b"\xff\xfe", "packet"),
    (b"pitch:0;roll:0;yaw:0;vgx:0;vgy:0;vgz:0;h:0;", "packet"),        # no bat
    (b"pitch:x;roll:0;yaw:0;vgx:0;vgy:0;vgz:0;h:0;bat:5;", "pitch"),
    (b"pitch:0;roll:0;yaw:nan;vgx:0;vgy:0;vgz:0;h:0;bat:5;", "yaw"),
    (b"pitch:0;roll:0;yaw:999;vgx:0;vgy:0;vgz:0;h:0;bat:5;", "yaw"),
    (b"pitch:0;roll:0;yaw:0;vgx:0;vgy:0;vgz:0;h:0;bat:150;", "bat"),
    (b"hello world", "packet"),
])
def test_malformed_state_packets_raise_validation_error_naming_the_field(packet, field) -> None:
    with pytest.raises(ValidationError) as err:
        parse_state(packet)
    assert err.value.field == field


def test_world_velocity_maps_to_body_sticks_through_the_heading_and_clamps() -> None:
    fs, fy = 1.0, math.radians(100)
    # heading 0: world x is forward, world y is left, z up; yaw rate CCW is stick -d
    assert world_to_rc([0.5, 0, 0], 0.0, 0.0, fs, fy) == (0, 50, 0, 0)
    assert world_to_rc([0, 0.5, 0], 0.0, 0.0, fs, fy) == (-50, 0, 0, 0)
    assert world_to_rc([0, 0, -0.3], math.radians(50), 0.0, fs, fy) == (0, 0, -30, -50)
    # heading +90 deg (nose along world y): world y is forward, world x is right
    assert world_to_rc([0, 0.5, 0], 0.0, math.pi / 2, fs, fy) == (0, 50, 0, 0)
    assert world_to_rc([0.5, 0, 0], 0.0, math.pi / 2, fs, fy) == (50, 0, 0, 0)
    # scaled to +-100 as a vector, yaw clamped on its own, non-finite -> 0
    assert world_to_rc([9, -9, 9], 99.0, 0.0, fs, fy) == (100, 100, 100, -100)
    assert world_to_rc([math.nan, 0, 0], math.inf, 0.0, fs, fy) == (0, 0, 0, 0)


@pytest.mark.parametrize("vel, yaw_deg", [([3, -1, 0], 90), ([0.4, 2.5, -1.0], 30),
                                          ([-5, 1, 2], -135), ([0.2, 0.1, 0.0], 10)])
def test_a_command_beyond_full_scale_keeps_its_direction(vel, yaw_deg) -> None:
    fs = 0.8
    a, b, c, _ = world_to_rc(vel, 0.0, math.radians(yaw_deg), fs, 1.0)
    # back to the world frame by hand: right = -left, rotate (forward, left) by the heading
    y = math.radians(yaw_deg)
    fwd, left = b, -a
    back = np.array([math.cos(y) * fwd - math.sin(y) * left,
                     math.sin(y) * fwd + math.cos(y) * left, c], float)
    v = np.asarray(vel, float)
    cos = back @ v / (np.linalg.norm(back) * np.linalg.norm(v))
    assert math.degrees(math.acos(min(cos, 1.0))) < 0.7     # stick rounding only
    if np.linalg.norm(v) / fs > 1:
        assert max(abs(a), abs(b), abs(c)) == 100
    else:
        np.testing.assert_allclose(back / 100 * fs, v, atol=fs / 100)   # half a stick


def test_tello_state_maps_to_world_velocity_and_counter_clockwise_heading() -> None:
    vel, yaw = tello_to_world(parse_state(SDK2), vel_unit_m_s=0.1)
    np.testing.assert_allclose(vel, [0.3, 0.4, 0.0])      # y right -> y left, dm/s -> m/s
    assert yaw == pytest.approx(math.radians(45))          # clockwise -45 = CCW +45


# ------------------------------------------------------------------ client vs peer


def client_for(peer: TelloPeer, **kw) -> TelloClient:
    return TelloClient(remote=peer.address, local=("127.0.0.1", 0),
                       state=("127.0.0.1", peer.state_port), **kw)


def test_client_commands_get_sdk_replies_and_errors_raise_command_rejected() -> None:
    with TelloPeer(state_port=free_port()) as peer, client_for(peer, reply_timeout_s=0.5) as c:
        assert c.battery_pct() == 87
        c.takeoff()
        assert c.flying and peer.flying
        with pytest.raises(CommandRejected) as err:
            c.send("takeoff")                      # already flying: the Tello says error
        assert err.value.reply == "error"
        with pytest.raises(CommandRejected, match="unknown command"):
            c.send("dance")
        with pytest.raises(ValidationError):
            c.rc(0, 101, 0, 0)
    assert peer.words()[-1] == "land" and not peer.flying   # the context manager landed


def test_a_silent_drone_gives_a_timeout_error_after_the_retries() -> None:
    with TelloPeer(state_port=free_port(), ignore=("battery?",)) as peer, \
            client_for(peer, reply_timeout_s=0.1, retries=2) as c:
        t0 = time.monotonic()
        with pytest.raises(DriverTimeout) as err:
            c.battery_pct()
        elapsed = time.monotonic() - t0
    assert isinstance(err.value, TimeoutError) and err.value.attempts == 3
    assert 0.29 < elapsed < 0.6
    assert peer.words().count("battery?") == 3


def test_a_lost_reply_is_retried() -> None:
    with TelloPeer(state_port=free_port(), drop_first=1) as peer, \
            client_for(peer, reply_timeout_s=0.1, retries=1) as c:
        assert c.battery_pct() == 87
    assert peer.words()[:4] == ["command", "command", "battery?", "battery?"]


def test_two_clients_drive_two_drones_side_by_side_on_one_machine() -> None:
    with TelloPeer(state_port=free_port()) as p1, TelloPeer(state_port=free_port()) as p2, \
            client_for(p1) as c1, client_for(p2) as c2:
        c1.takeoff()
        c2.takeoff()
        c1.rc(0, 40, 0, 0)
        c2.rc(0, -40, 0, 0)
        assert wait_until(lambda: p1.rc == (0, 40, 0, 0) and p2.rc == (0, -40, 0, 0), 2.0)
        assert wait_until(lambda: c1.latest_state and c1.latest_state[0].vel_units[0] > 0
                          and c2.latest_state and c2.latest_state[0].vel_units[0] < 0, 2.0)
    assert not p1.flying and not p2.flying


def test_malformed_state_packets_are_dropped_and_counted() -> None:
    with TelloPeer(state_port=free_port()) as peer, client_for(peer) as c:
        peer.extra_packets = [b"garbage", b"pitch:0;bat:200;"]
        assert wait_until(lambda: c.counts["state_bad"] >= 2 and c.counts["state"] >= 2, 2.0)
        assert c.latest_state[0].battery_pct == 87


def test_client_state_streams_at_ten_hertz() -> None:
    with TelloPeer(state_port=free_port()) as peer, client_for(peer) as c:
        time.sleep(1.05)
        n = c.counts["state"]
    assert 9 <= n <= 12


# ------------------------------------------------------------------ the bus node


@pytest.fixture
def bus():
    port = free_port(kind=1)   # SOCK_STREAM
    settings = BusSettings(listen=port)
    with open_session(settings) as session:
        yield session, BusSettings(connect=[f"tcp/127.0.0.1:{port}"])


def node_for(peer: TelloPeer, bus_settings: BusSettings, **kw) -> TelloNode:
    settings = TelloSettings(remote=peer.address, local=("127.0.0.1", 0),
                             state=("127.0.0.1", peer.state_port), **kw)
    return TelloNode(Keys("t1"), settings, bus_settings, status_period_s=0.2)


def cmd(v, yaw_rate=0.0) -> bytes:
    return M.encode(M.VelocityCommand(np.asarray(v, float), [0, 0, yaw_rate],
                                      time.time_ns()))


def test_bus_velocity_reaches_the_drone_as_rc_and_its_state_comes_back(bus) -> None:
    session, bus_settings = bus
    keys = Keys("t1")
    states = Collector(session, keys.state.key, M.decode_state)
    peer = TelloPeer(state_port=free_port())
    with peer, node_for(peer, bus_settings, takeoff=True, full_scale_m_s=1.0):
        with Publisher(session, keys.cmd_vel.key, lambda: cmd([0.5, 0.0, 0.2])):
            assert wait_until(lambda: peer.rc == (0, 50, 20, 0), 3.0)
            assert wait_until(lambda: (s := states.last()) is not None and s.pos_m[0] > 0.2,
                              3.0)
        last = states.last()
    assert last.frame_id == "world"
    np.testing.assert_allclose(last.vel_m_s, [0.5, 0.0, 0.2], atol=0.11)
    assert last.pos_m[2] > 0.8                     # takeoff height 0.8 m plus the climb
    assert peer.words()[:2] == ["command", "takeoff"] and peer.words()[-1] == "land"


def test_with_no_state_the_drone_flies_but_its_state_stays_off_the_bus(bus) -> None:
    from drivers.vehicles.tello_node import build_parser

    assert build_parser().parse_args(["--no-state"]).no_state is True
    session, bus_settings = bus
    keys = Keys("t1")
    states = Collector(session, keys.state.key, M.decode_state)
    peer = TelloPeer(state_port=free_port())
    with peer, node_for(peer, bus_settings, takeoff=True, publish_state=False) as node:
        with Publisher(session, keys.cmd_vel.key, lambda: cmd([0.5, 0.0, 0.2])):
            assert wait_until(lambda: peer.rc == (0, 50, 20, 0), 3.0)
            assert wait_until(lambda: node.rates["state"].count > 3, 3.0)  # the link is read
            time.sleep(0.2)
    assert states.last() is None


def test_a_fast_diagonal_command_flies_its_heading_on_the_peer(bus) -> None:
    # world (3, -1) at heading 90 deg: clamping each stick gave rc (100, -100), 45 deg off
    # the body axis; the direction is atan(1/3) = 18.4 deg, measured on the peer's motion
    session, bus_settings = bus
    keys = Keys("t1")
    peer = TelloPeer(state_port=free_port())
    peer.yaw_deg = -90.0                       # clockwise: nose along world +y
    with peer, node_for(peer, bus_settings, takeoff=True, full_scale_m_s=1.0):
        with Publisher(session, keys.cmd_vel.key, lambda: cmd([3.0, -1.0, 0.0])):
            assert wait_until(lambda: peer.rc == (100, -33, 0, 0), 3.0), peer.rc
            time.sleep(0.1)
            vx, vy, _ = peer.vel_m_s           # takeoff frame: x forward, y right
    world = np.array([vx, -vy])
    off_deg = math.degrees(math.acos(world @ [3, -1] / (np.linalg.norm(world) * math.sqrt(10))))
    assert off_deg < 0.5, (world, off_deg)      # stick rounding (33 for 33.3) only
    assert np.linalg.norm(world) == pytest.approx(math.hypot(1.0, 0.33), rel=0.01)


def test_commands_stop_the_drone_hovers_within_the_timeout(bus) -> None:
    session, bus_settings = bus
    keys = Keys("t1")
    status = Collector(session, keys.status("tello").key, M.decode_status)
    peer = TelloPeer(state_port=free_port())
    with peer, node_for(peer, bus_settings, takeoff=True, cmd_timeout_s=0.25):
        pub = Publisher(session, keys.cmd_vel.key, lambda: cmd([0.3, 0.0, 0.0]))
        with pub:
            assert wait_until(lambda: peer.rc == (0, 30, 0, 0), 3.0)
        t_last = pub.last_t
        assert wait_until(lambda: peer.rc == (0, 0, 0, 0), 1.0)
        log = list(peer.rc_log)
        i_moving = max(i for i, (_, rc) in enumerate(log) if rc != (0, 0, 0, 0))
        delay = log[i_moving + 1][0] - t_last     # the first hover after the last command
        assert 0.2 < delay < 0.25 + 0.15, delay   # timeout + one period + scheduling
        assert wait_until(lambda: any(s.watchdog == M.WATCHDOG_WARN and "hover" in s.message
                                      for s in status.since(t_last)), 1.0)
    print(f"tello hover delay after the last cmd_vel: {delay * 1000:.0f} ms")


def test_stopping_the_node_lands_the_drone(bus) -> None:
    _, bus_settings = bus
    peer = TelloPeer(state_port=free_port())
    with peer:
        node = node_for(peer, bus_settings, takeoff=True)
        node.start()
        assert peer.flying
        t0 = time.monotonic()
        node.stop()
        assert not peer.flying and peer.words()[-1] == "land"
        assert peer.landed_at - t0 < 0.5


def test_a_vanished_drone_gives_a_clear_status_and_no_hang(bus) -> None:
    session, bus_settings = bus
    keys = Keys("t1")
    status = Collector(session, keys.status("tello").key, M.decode_status)
    peer = TelloPeer(state_port=free_port())
    peer.start()
    node = node_for(peer, bus_settings, takeoff=True, state_timeout_s=0.5, land_timeout_s=0.2)
    node.start()
    try:
        assert wait_until(lambda: node.client.counts["state"] > 2, 2.0)
        t_gone = time.monotonic()
        peer.stop()
        assert wait_until(lambda: any(s.watchdog == M.WATCHDOG_TRIPPED
                                      and "no state from the Tello" in s.message
                                      for s in status.since(t_gone)), 2.0)
    finally:
        t0 = time.monotonic()
        node.stop()
        stop_s = time.monotonic() - t0
    assert stop_s < 1.5     # land: 3 attempts x 0.2 s, then the sockets close


def test_low_battery_is_a_fault_that_lands(bus) -> None:
    _, bus_settings = bus
    peer = TelloPeer(state_port=free_port(), battery_pct=5)
    with peer, node_for(peer, bus_settings, takeoff=True, min_battery_pct=10,
                        land_on_exit=False) as node:
        assert wait_until(lambda: not peer.flying, 2.0)
        assert node.counters.get("fault/land") == 1
        _, wd, msg = node.health()
        assert wd == M.WATCHDOG_TRIPPED and "battery" in msg


# ------------------------------------------------------------------ command line


def test_registry_knows_the_drivers_and_names_them_on_a_typo() -> None:
    assert registry.load("tello").__module__ == "drivers.vehicles.tello_node"
    with pytest.raises(ValidationError, match="unknown driver 'telo'") as err:
        registry.load("telo")
    assert "'mavlink'" in str(err.value) and "'tello'" in str(err.value)


def test_the_driver_process_lands_on_sigterm() -> None:
    peer = TelloPeer(state_port=free_port())
    with peer, module_process(
            "drivers.vehicles.tello_node", "--robot", "t2", "--takeoff",
            "--tello", f"127.0.0.1:{peer.address[1]}", "--local", "127.0.0.1:0",
            "--state", f"127.0.0.1:{peer.state_port}", "--seconds", "20") as proc:
        assert wait_until(lambda: peer.flying, 10.0)
        assert wait_until(lambda: len(peer.rc_log) > 3, 5.0)
        out = sigterm(proc)
    assert proc.returncode == 0, out
    assert not peer.flying and peer.words()[-1] == "land"
