"""MAVLink driver against a pymavlink vehicle peer on 127.0.0.1 (real MAVLink 2 frames)."""

from __future__ import annotations

import builtins
import dataclasses
import math
import threading
import time

import numpy as np
import pytest

from drivers import registry
from drivers.errors import CommandRejected, DriverTimeout, MissingExtra
from drivers.vehicles.mavlink import MavlinkClient, SigningFailed
from drivers.vehicles.mavlink_wire import (
    VELOCITY_YAW_RATE_MASK,
    load_signing_key,
    ned_frd_to_world_flu,
    world_to_ned,
)
from lfh_casadi.errors import ValidationError
from tests.support.peers import Collector, Publisher, free_port, wait_until
from tests.support.processes import module_process, sigterm

pytest.importorskip("pymavlink")
zenoh = pytest.importorskip("zenoh")

from bridge import messages as M  # noqa: E402
from bridge.config import BusSettings, open_session  # noqa: E402
from bridge.keys import Keys  # noqa: E402
from drivers.vehicles.mavlink_node import (  # noqa: E402
    MavlinkNode,
    MavlinkSettings,
    build_parser,
    message_rates,
)
from tests.support.peers.mavlink_vehicle import MavlinkVehicle  # noqa: E402

pytestmark = pytest.mark.timeout(30)



# ------------------------------------------------------------------ frames


def rot_wxyz(q) -> np.ndarray:
    w, x, y, z = q
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                     [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                     [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])


def test_world_enu_and_ned_vectors_swap_with_one_involution() -> None:
    np.testing.assert_array_equal(world_to_ned([1.0, 2.0, 3.0]), [2.0, 1.0, -3.0])
    v = np.random.default_rng(0).normal(size=3)
    np.testing.assert_allclose(world_to_ned(world_to_ned(v)), v)


def test_attitude_conversion_matches_the_rotation_matrices() -> None:
    p = np.array([[0, 1, 0], [1, 0, 0], [0, 0, -1.0]])       # NED -> ENU (and back)
    flip = np.diag([1.0, -1.0, -1.0])                          # FLU -> FRD
    rng = np.random.default_rng(1)
    for _ in range(20):
        q = rng.normal(size=4)
        q /= np.linalg.norm(q)
        x, y, z, w = ned_frd_to_world_flu(q)
        np.testing.assert_allclose(rot_wxyz([w, x, y, z]), p @ rot_wxyz(q) @ flip, atol=1e-12)
    # a vehicle heading east in NED (yaw +90 deg) has the world heading 0 (along x = east)
    x, y, z, w = ned_frd_to_world_flu([math.cos(math.pi / 4), 0, 0, math.sin(math.pi / 4)])
    np.testing.assert_allclose(rot_wxyz([w, x, y, z]) @ [1, 0, 0], [1, 0, 0], atol=1e-12)


def test_the_setpoint_type_mask_asks_for_velocity_and_yaw_rate_only() -> None:
    assert VELOCITY_YAW_RATE_MASK == 0b0000_0101_1100_0111 == 1479


# ------------------------------------------------------------------ client vs vehicle


@pytest.fixture
def link():
    """A vehicle sending to a driver port (the PX4 SITL way): (vehicle, driver address)."""
    port = free_port()
    vehicle = MavlinkVehicle(f"udpout:127.0.0.1:{port}")
    vehicle.start()
    yield vehicle, f"udpin:127.0.0.1:{port}"
    vehicle.stop()


def test_setpoints_stream_at_the_configured_rate_with_the_velocity_mask(link) -> None:
    vehicle, address = link
    with MavlinkClient(address, setpoint_rate_hz=40) as c:
        c.wait_heartbeat(3)
        c.set_velocity_ned([1.0, -0.5, 0.2], 0.3)
        t0 = time.monotonic()
        while time.monotonic() - t0 < 1.0:
            c.set_velocity_ned([1.0, -0.5, 0.2], 0.3)
            time.sleep(0.02)
    sps = [s for s in vehicle.setpoints if t0 + 0.1 < s.t < t0 + 1.0]
    rate = (len(sps) - 1) / (sps[-1].t - sps[0].t)
    assert 36 <= rate <= 44, rate
    assert {(s.type_mask, s.frame, s.target_system) for s in sps} == {(1479, 1, 1)}
    assert sps[-1].vel_ned_m_s == pytest.approx((1.0, -0.5, 0.2))
    assert sps[-1].yaw_rate_rad_s == pytest.approx(0.3)
    assert len(vehicle.gcs_heartbeats) >= 1


def test_rates_below_twenty_hertz_are_rejected() -> None:
    with pytest.raises(ValidationError) as err:
        MavlinkClient("udpin:127.0.0.1:1", setpoint_rate_hz=10)
    assert err.value.field == "setpoint_rate_hz"
    with pytest.raises(ValidationError):
        MavlinkClient("udp 127.0.0.1 14550")


def test_arming_and_mode_changes_are_acknowledged_commands(link) -> None:
    vehicle, address = link
    with MavlinkClient(address) as c:
        assert c.wait_heartbeat(3).mode == "POSCTL"
        c.set_mode("OFFBOARD")
        c.arm()
        assert wait_until(lambda: c.heartbeat.armed and c.heartbeat.mode == "OFFBOARD", 2.5)
        with pytest.raises(ValidationError, match="unknown PX4 mode"):
            c.set_mode("GUIDED")
        with pytest.raises(CommandRejected):
            c.command_long(31000)     # MAV_CMD_USER_1: the vehicle says UNSUPPORTED
    assert vehicle.armed and vehicle.mode == "OFFBOARD"


def test_ardupilot_modes_come_from_its_own_table() -> None:
    port = free_port()
    with MavlinkVehicle(f"udpout:127.0.0.1:{port}", autopilot="ardupilot") as vehicle, \
            MavlinkClient(f"udpin:127.0.0.1:{port}") as c:
        assert c.wait_heartbeat(3).mode == "LOITER"
        c.set_mode("GUIDED")
        assert vehicle.mode == "GUIDED"


def test_odometry_body_velocity_is_rotated_into_ned() -> None:
    port = free_port()
    with MavlinkVehicle(f"udpout:127.0.0.1:{port}", armed=True, mode="OFFBOARD",
                        odometry=True, tau_s=0.0) as vehicle, \
            MavlinkClient(f"udpin:127.0.0.1:{port}") as c:
        vehicle.yaw = math.radians(60)
        c.wait_heartbeat(3)
        t0 = time.monotonic()
        while time.monotonic() - t0 < 0.6:
            c.set_velocity_ned([0.0, 1.0, 0.0])
            time.sleep(0.02)
        st = c.state
    assert st.source in ("ODOMETRY", "ATTITUDE", "LOCAL_POSITION_NED")
    np.testing.assert_allclose(st.vel_ned_m_s, [0.0, 1.0, 0.0], atol=1e-3)


def test_a_driver_sending_first_works_too() -> None:
    port = free_port()
    with MavlinkVehicle(f"udpin:127.0.0.1:{port}"), \
            MavlinkClient(f"udpout:127.0.0.1:{port}") as c:
        assert c.wait_heartbeat(3).autopilot == 12   # PX4


def test_no_vehicle_gives_a_timeout_error_not_a_hang() -> None:
    with MavlinkClient(f"udpin:127.0.0.1:{free_port()}") as c:
        t0 = time.monotonic()
        with pytest.raises(DriverTimeout) as err:
            c.wait_heartbeat(0.3)
    assert isinstance(err.value, TimeoutError) and time.monotonic() - t0 < 0.8
    assert "HEARTBEAT" in str(err.value)


def test_signed_links_are_followed_and_unsigned_setpoints_are_rejected(tmp_path) -> None:
    key_file = tmp_path / "key.txt"
    key_file.write_text("correct horse battery staple\n")
    key = load_signing_key(key_file)
    assert len(key) == 32
    port = free_port()
    with MavlinkVehicle(f"udpout:127.0.0.1:{port}", signing_key=key) as vehicle:
        with MavlinkClient(f"udpin:127.0.0.1:{port}") as unsigned:
            unsigned.wait_heartbeat(3)   # an unsigned receiver accepts signed frames (MAVLink 2)
            time.sleep(0.2)
        assert vehicle.setpoints == [] and vehicle.bad_data > 5   # but ours are rejected
        with MavlinkClient(f"udpin:127.0.0.1:{port}", signing_key=key) as signed:
            signed.wait_heartbeat(3)
            assert wait_until(lambda: len(vehicle.setpoints) > 5, 2.0)
        assert all(s.signed for s in vehicle.setpoints)


def test_signing_keys_load_from_raw_hex_or_passphrase_files(tmp_path) -> None:
    raw = bytes(range(32))
    (tmp_path / "raw").write_bytes(raw)
    (tmp_path / "hex").write_text(raw.hex())
    assert load_signing_key(tmp_path / "raw") == raw == load_signing_key(tmp_path / "hex")
    (tmp_path / "empty").write_text("")
    with pytest.raises(ValidationError):
        load_signing_key(tmp_path / "empty")
    with pytest.raises(ValidationError):
        load_signing_key(tmp_path / "missing")


def test_a_missing_pymavlink_names_the_extra_to_install(monkeypatch) -> None:
    real_import = builtins.__import__

    def no_pymavlink(name, *args, **kw):
        if name.startswith("pymavlink"):
            raise ImportError(f"No module named {name!r}", name=name)
        return real_import(name, *args, **kw)

    monkeypatch.setattr(builtins, "__import__", no_pymavlink)
    with pytest.raises(MissingExtra) as err:
        MavlinkClient(f"udpin:127.0.0.1:{free_port()}").open()
    assert isinstance(err.value, ImportError)
    assert "pip install -e '.[mavlink]'" in str(err.value)


# ------------------------------------------------------------------ the bus node


@pytest.fixture
def bus():
    port = free_port(kind=1)   # SOCK_STREAM
    with open_session(BusSettings(listen=port)) as session:
        yield session, BusSettings(connect=[f"tcp/127.0.0.1:{port}"])


def cmd(v, yaw_rate=0.0) -> bytes:
    return M.encode(M.VelocityCommand(np.asarray(v, float), [0, 0, yaw_rate], time.time_ns()))


def last_vel(vehicle: MavlinkVehicle):
    """Velocity of the vehicle's newest setpoint, or None."""
    sps = vehicle.setpoints
    return sps[-1].vel_ned_m_s if sps else None


def flight_commands(vehicle: MavlinkVehicle) -> list:
    """The vehicle's commands other than telemetry-rate requests."""
    return [c for c in vehicle.commands if c[1] != 511]   # MAV_CMD_SET_MESSAGE_INTERVAL


def node_for(address: str, bus_settings: BusSettings, **kw) -> MavlinkNode:
    return MavlinkNode(Keys("m1"), MavlinkSettings(address=address, **kw), bus_settings,
                       status_period_s=0.2)


def test_bus_velocity_flies_the_vehicle_and_its_state_comes_back_in_the_world_frame(bus) -> None:
    session, bus_settings = bus
    keys = Keys("m1")
    states = Collector(session, keys.state.key, M.decode_state)
    port = free_port()
    with MavlinkVehicle(f"udpout:127.0.0.1:{port}") as vehicle, \
            node_for(f"udpin:127.0.0.1:{port}", bus_settings, arm=True, set_mode="OFFBOARD"):
        assert vehicle.active
        with Publisher(session, keys.cmd_vel.key, lambda: cmd([0.4, 0.8, 0.2], 0.5)):
            assert wait_until(lambda: (s := states.last()) is not None and s.pos_m[1] > 0.5,
                              4.0)
            st = states.last()
        pos_ned, vel_ned = vehicle.snapshot()
    # world (east, north, up) = NED (y, x, -z)
    np.testing.assert_allclose(st.vel_m_s, [0.4, 0.8, 0.2], atol=0.05)
    moving = [s for s in vehicle.setpoints if s.vel_ned_m_s != (0.0, 0.0, 0.0)][-1]
    np.testing.assert_allclose(moving.vel_ned_m_s, [0.8, 0.4, -0.2])
    assert moving.yaw_rate_rad_s == pytest.approx(-0.5)   # CCW about up = CW about down
    assert pos_ned[0] > 0.5 and pos_ned[1] > 0.25 and pos_ned[2] < -0.1
    assert st.ang_vel_rad_s[2] == pytest.approx(0.5, abs=0.01)


def test_no_arming_or_mode_change_without_the_flags(bus) -> None:
    _, bus_settings = bus
    port = free_port()
    with MavlinkVehicle(f"udpout:127.0.0.1:{port}") as vehicle:
        with node_for(f"udpin:127.0.0.1:{port}", bus_settings, hold_on_exit_s=0.0):
            assert wait_until(lambda: len(vehicle.setpoints) > 5, 2.0)
        assert flight_commands(vehicle) == [] and not vehicle.armed and vehicle.mode == "POSCTL"


def test_commands_stop_the_vehicle_gets_a_zero_velocity_hold_within_the_timeout(bus) -> None:
    session, bus_settings = bus
    keys = Keys("m1")
    status = Collector(session, keys.status("mavlink").key, M.decode_status)
    port = free_port()
    with MavlinkVehicle(f"udpout:127.0.0.1:{port}") as vehicle, \
            node_for(f"udpin:127.0.0.1:{port}", bus_settings, arm=True, set_mode="OFFBOARD",
                     cmd_timeout_s=0.25, setpoint_rate_hz=50):
        pub = Publisher(session, keys.cmd_vel.key, lambda: cmd([1.0, 0.0, 0.0]))
        with pub:
            assert wait_until(lambda: last_vel(vehicle) == (0.0, 1.0, 0.0), 3.0)
        t_last = pub.last_t
        assert wait_until(lambda: last_vel(vehicle) == (0.0, 0.0, 0.0), 1.0)
        sps = list(vehicle.setpoints)
        i_moving = max(i for i, s in enumerate(sps) if s.vel_ned_m_s != (0.0, 0.0, 0.0))
        delay = sps[i_moving + 1].t - t_last    # the first hold after the last command
        assert 0.2 < delay < 0.25 + 0.15, delay   # timeout + one period + scheduling
        assert wait_until(lambda: abs(vehicle.snapshot()[1][1]) < 0.01, 1.0)   # it stopped
        assert wait_until(lambda: any(s.watchdog == M.WATCHDOG_WARN and "holding" in s.message
                                      for s in status.since(t_last)), 1.0)
    print(f"mavlink hold delay after the last cmd_vel: {delay * 1000:.0f} ms")


def test_stopping_the_node_holds_then_lands_when_asked(bus) -> None:
    session, bus_settings = bus
    keys = Keys("m1")
    port = free_port()
    with MavlinkVehicle(f"udpout:127.0.0.1:{port}", armed=True, mode="OFFBOARD") as vehicle:
        node = node_for(f"udpin:127.0.0.1:{port}", bus_settings, land_on_exit=True,
                        hold_on_exit_s=0.3, cmd_timeout_s=5.0)
        node.start()
        with Publisher(session, keys.cmd_vel.key, lambda: cmd([0.5, 0.0, 0.0])):
            assert wait_until(lambda: last_vel(vehicle) == (0.0, 0.5, 0.0), 3.0)
            t0 = time.monotonic()
            node.stop()
            stop_s = time.monotonic() - t0
        n = len(vehicle.setpoints)
        time.sleep(0.2)
        assert len(vehicle.setpoints) == n                      # the stream stopped
    after = [s for s in vehicle.setpoints if s.t > t0]
    assert after and all(s.vel_ned_m_s == (0.0, 0.0, 0.0) for s in after[-10:])
    assert vehicle.mode == "LAND" and stop_s < 1.5


def test_a_vanished_vehicle_gives_a_clear_status_and_no_hang(bus) -> None:
    session, bus_settings = bus
    keys = Keys("m1")
    status = Collector(session, keys.status("mavlink").key, M.decode_status)
    port = free_port()
    vehicle = MavlinkVehicle(f"udpout:127.0.0.1:{port}")
    vehicle.start()
    node = node_for(f"udpin:127.0.0.1:{port}", bus_settings, heartbeat_timeout_s=1.2)
    node.start()
    try:
        t_gone = time.monotonic()
        vehicle.stop()
        assert wait_until(lambda: any(s.watchdog == M.WATCHDOG_TRIPPED
                                      and "vehicle lost: no HEARTBEAT" in s.message
                                      for s in status.since(t_gone)), 3.0)
        assert node.counters.get("link/lost") == 1
    finally:
        t0 = time.monotonic()
        node.stop()
    assert time.monotonic() - t0 < 1.5


def test_a_node_without_a_vehicle_fails_to_start_in_bounded_time(bus) -> None:
    _, bus_settings = bus
    node = node_for(f"udpin:127.0.0.1:{free_port()}", bus_settings, wait_heartbeat_s=0.3)
    t0 = time.monotonic()
    with pytest.raises(DriverTimeout):
        node.start()
    assert time.monotonic() - t0 < 1.0 and not node.running


# ------------------------------------------------------------------ rates, ids, signing


def test_the_node_asks_for_fifty_hertz_state_from_a_ten_hertz_autopilot(bus) -> None:
    session, bus_settings = bus
    keys = Keys("m1")
    states = Collector(session, keys.state.key, M.decode_state)
    port = free_port()
    with MavlinkVehicle(f"udpout:127.0.0.1:{port}", rate_hz=10) as vehicle:
        with node_for(f"udpin:127.0.0.1:{port}", bus_settings, hold_on_exit_s=0.0) as node:
            t0 = time.monotonic()
            time.sleep(1.0)
            n_bus = len(states.since(t0))
            status = node.status()
        sent = {name: vehicle.rate_of(name, t0) for name in ("LOCAL_POSITION_NED", "ATTITUDE")}
    asked = [c for c in vehicle.commands if c[1] == 511]
    assert sorted((int(p[0]), p[1]) for _, _, p in asked) == [(30, 20000.0), (32, 20000.0)]
    assert all(42 <= r <= 55 for r in sent.values()), sent
    assert 35 <= n_bus <= 60, n_bus           # the bus state follows LOCAL_POSITION_NED
    assert status.watchdog != M.WATCHDOG_TRIPPED and "refused" not in status.message


def test_without_a_rate_request_state_stays_at_the_autopilot_rate(bus) -> None:
    session, bus_settings = bus
    keys = Keys("m1")
    states = Collector(session, keys.state.key, M.decode_state)
    port = free_port()
    with MavlinkVehicle(f"udpout:127.0.0.1:{port}", rate_hz=10) as vehicle, \
            node_for(f"udpin:127.0.0.1:{port}", bus_settings, hold_on_exit_s=0.0,
                     message_rates_hz=message_rates(0.0, [])):
        t0 = time.monotonic()
        time.sleep(1.0)
        n_bus = len(states.since(t0))
    assert 8 <= n_bus <= 12 and vehicle.commands == []


@pytest.mark.parametrize("peer_kw, expected", [
    ({"refuse_intervals": ("ATTITUDE",)}, "ATTITUDE at 50 Hz: MAV_RESULT_DENIED"),
    ({"silent_intervals": ("LOCAL_POSITION_NED",)}, "LOCAL_POSITION_NED at 50 Hz: no COMMAND_ACK"),
])
def test_a_refused_rate_is_a_counted_fault_and_a_warn_status(bus, peer_kw, expected) -> None:
    _, bus_settings = bus
    port = free_port()
    with MavlinkVehicle(f"udpout:127.0.0.1:{port}", **peer_kw), \
            node_for(f"udpin:127.0.0.1:{port}", bus_settings, hold_on_exit_s=0.0) as node:
        status = node.status()
    assert status.watchdog == M.WATCHDOG_WARN
    assert status.message == f"telemetry rate refused: {expected}"
    assert status.counters["fault/message_rate"] == 1


def test_an_acked_rate_that_is_not_streamed_is_a_warn_status(bus, monkeypatch) -> None:
    _, bus_settings = bus
    monkeypatch.setattr(MavlinkNode, "RATE_GRACE_S", 0.6)
    port = free_port()
    with MavlinkVehicle(f"udpout:127.0.0.1:{port}", rate_hz=10,
                        ignore_intervals=("LOCAL_POSITION_NED", "ATTITUDE")), \
            node_for(f"udpin:127.0.0.1:{port}", bus_settings, hold_on_exit_s=0.0) as node:
        assert wait_until(lambda: "asked for 50 Hz" in node.status().message, 3.0), \
            node.status().message
        got = float(node.status().message.split()[2])
    assert 5 <= got <= 12, got                    # the peer's own 10 Hz (1 s window)


def test_message_rate_flags_add_and_override_messages() -> None:
    assert message_rates(50, []) == (("LOCAL_POSITION_NED", 50.0), ("ATTITUDE", 50.0))
    assert message_rates(20, ["odometry=100", "ATTITUDE=0"]) == (
        ("LOCAL_POSITION_NED", 20.0), ("ATTITUDE", 0.0), ("ODOMETRY", 100.0))
    with pytest.raises(ValidationError, match="NAME=HZ"):
        message_rates(50, ["ODOMETRY:100"])
    with pytest.raises(ValidationError) as err:
        MavlinkClient("udpin:127.0.0.1:1").request_message_rates([("NO_SUCH_MESSAGE", 5)])
    assert "unknown MAVLink message 'NO_SUCH_MESSAGE'" in str(err.value)
    with pytest.raises(ValidationError):
        MavlinkSettings(message_rates_hz=(("ATTITUDE", -1.0),))


def test_our_ids_default_to_a_companion_computer_not_the_ground_station(bus) -> None:
    _, bus_settings = bus
    args = build_parser().parse_args(["--source-system", "7", "--source-component", "195"])
    assert (args.source_system, args.source_component) == (7, 195)
    assert args.no_state is False and build_parser().parse_args(["--no-state"]).no_state
    assert MavlinkSettings(publish_state=False).node_settings().publish_state is False
    for sysid, comp in ((1, 191), (7, 195)):
        port = free_port()
        with MavlinkVehicle(f"udpout:127.0.0.1:{port}") as vehicle:
            with node_for(f"udpin:127.0.0.1:{port}", bus_settings, hold_on_exit_s=0.0,
                          source_system=sysid, source_component=comp):
                assert wait_until(lambda: vehicle.heartbeat_ids, 2.0)
        assert vehicle.heartbeat_ids == {(sysid, comp)}
        assert 255 not in {s for s, _ in vehicle.heartbeat_ids}
    for bad in (0, 256, True):
        with pytest.raises(ValidationError) as err:
            MavlinkSettings(source_system=bad)
        assert err.value.field == "source_system"


def test_ids_that_clash_with_the_vehicle_are_refused_at_start(bus) -> None:
    _, bus_settings = bus
    port = free_port()
    with MavlinkVehicle(f"udpout:127.0.0.1:{port}"):
        node = node_for(f"udpin:127.0.0.1:{port}", bus_settings, source_system=1,
                        source_component=1)
        with pytest.raises(ValidationError, match="the vehicle uses our ids 1/1"):
            node.start()


def test_a_wrong_signing_key_is_named_as_such_not_as_the_addresses() -> None:
    key, wrong = bytes(range(32)), bytes(range(1, 33))
    port = free_port()
    with MavlinkVehicle(f"udpout:127.0.0.1:{port}", signing_key=key), \
            MavlinkClient(f"udpin:127.0.0.1:{port}", signing_key=wrong) as c:
        with pytest.raises(SigningFailed) as err:
            c.wait_heartbeat(1.2)
    assert isinstance(err.value, DriverTimeout) and err.value.bad_signature >= 2
    assert "signed with another key" in str(err.value) and "addresses" not in str(err.value)


def test_a_signing_driver_and_an_unsigned_vehicle_are_named_as_such() -> None:
    port = free_port()
    with MavlinkVehicle(f"udpout:127.0.0.1:{port}"), \
            MavlinkClient(f"udpin:127.0.0.1:{port}", signing_key=bytes(32)) as c:
        with pytest.raises(SigningFailed) as err:
            c.wait_heartbeat(1.2)
    assert err.value.unsigned >= 2 and err.value.bad_signature == 0
    assert "does not sign" in str(err.value)


def test_a_signing_vehicle_and_an_unsigned_driver_is_a_warn_status(bus) -> None:
    _, bus_settings = bus
    port = free_port()
    with MavlinkVehicle(f"udpout:127.0.0.1:{port}", signing_key=bytes(range(32)),
                        silent_intervals=("LOCAL_POSITION_NED", "ATTITUDE")) as vehicle:
        # our unsigned rate requests are dropped by the vehicle: keep them short
        node = node_for(f"udpin:127.0.0.1:{port}", bus_settings, hold_on_exit_s=0.0,
                        message_rates_hz=message_rates(0.0, []))
        with node:
            assert wait_until(lambda: node.client.counts["signed_rx"] > 0, 2.0)
            status = node.status()
        assert vehicle.setpoints == []
    assert status.watchdog == M.WATCHDOG_WARN and "vehicle signs its messages" in status.message


# ------------------------------------------------------------------ command line


def test_registry_loads_the_mavlink_main() -> None:
    assert registry.load("mavlink").__module__ == "drivers.vehicles.mavlink_node"


def test_the_driver_process_holds_on_sigterm_and_exits_cleanly() -> None:
    port = free_port()
    with MavlinkVehicle(f"udpout:127.0.0.1:{port}", armed=True, mode="OFFBOARD") as vehicle, \
            module_process("drivers.vehicles.mavlink_node", "--robot", "m2",
                           "--address", f"udpin:127.0.0.1:{port}", "--wait-heartbeat", "5",
                           "--seconds", "20") as proc:
        assert wait_until(lambda: len(vehicle.setpoints) > 10, 10.0)
        time.sleep(1.5)   # past the first vehicle heartbeat: the node is up
        out = sigterm(proc)
    assert proc.returncode == 0, out
    assert vehicle.setpoints[-1].vel_ned_m_s == (0.0, 0.0, 0.0)
    assert flight_commands(vehicle) == []


# ------------------------------------------------------------------ end to end


class ConstraintSource:
    """The perception stand-in: rows of the seeded analytic world at the drone's bus state."""

    def __init__(self, session, keys: Keys, world, rate_hz: float = 30.0) -> None:
        from lfh_casadi.scripted.synthetic import FlightConfig

        self.world, self.cfg, self.keys = world, FlightConfig(), keys
        self.states = Collector(session, keys.state.key, M.decode_state)
        self.pub = session.declare_publisher(keys.constraints.key)
        self.period_s = 1.0 / rate_hz
        self.sent = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def __enter__(self):
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        self._thread.join(2.0)

    def _run(self) -> None:
        while not self._stop.is_set():
            st = self.states.last()
            if st is not None:
                rows = self.world.constraints(st.pos_m, self.cfg.d_safe, self.cfg.activation)
                self.pub.put(M.encode(M.ConstraintArray(rows, time.time_ns(), "world")))
                self.sent += 1
            self._stop.wait(self.period_s)


@pytest.mark.timeout(120)
def test_stylus_haptic_loop_mavlink_driver_and_vehicle_fly_a_recorded_flight_that_fits(
        tmp_path) -> None:
    """Scripted stylus -> haptic loop -> MAVLink driver -> vehicle peer -> recorder -> lfh fit."""
    pytest.importorskip("rosbags")
    from bridge import recording as R
    from bridge.nodes.haptic import HapticLoop
    from bridge.nodes.recorder import Recorder
    from bridge.nodes.stylus import StylusNode
    from lfh_casadi.cli.rig import load_rig, sim_rig_path
    from lfh_casadi.scripted.synthetic import make_world
    from tests.support.fitting import assert_the_fit_reduced_the_mse, edits_at_force_peaks, lfh_fit

    rig = load_rig(sim_rig_path())
    keys = Keys("e2e")
    world = make_world(rig.sim.seed)
    start_world = world.waypoints[0].astype(float)
    port = free_port(kind=1)
    hub = BusSettings(listen=port)
    peer = BusSettings(connect=[f"tcp/127.0.0.1:{port}"])
    out = tmp_path / "flight"
    mav_port = free_port()
    vehicle = MavlinkVehicle(f"udpout:127.0.0.1:{mav_port}", tau_s=0.1,
                             pos_ned_m=tuple(world_to_ned(start_world)))
    driver = MavlinkNode(keys, MavlinkSettings(address=f"udpin:127.0.0.1:{mav_port}",
                                               set_mode="OFFBOARD", arm=True,
                                               max_speed_m_s=5.0), peer)
    haptic = HapticLoop(keys, rig.gains, rig.haptic, hub)
    recorder = Recorder(keys, out, rig.record, peer)
    # the remote loop (lfh run haptic's HapticLoop): the stylus only publishes cmd_vel
    stylus = StylusNode(keys, world.waypoints, dataclasses.replace(rig.stylus, loop="remote"),
                        peer)
    with vehicle, haptic, driver, recorder:
        with open_session(peer) as session, ConstraintSource(session, keys, world) as cons:
            with stylus:
                time.sleep(8.0)
            time.sleep(0.3)
        n_setpoints = len(vehicle.setpoints)
        traj = np.array(vehicle.trajectory)
    assert cons.sent > 100 and n_setpoints > 8 * 40
    # the vehicle flew the operator's loop: it left the first waypoint by metres
    moved = np.linalg.norm(traj[-1, 1:] - traj[0, 1:])
    assert moved > 2.0, moved

    session = R.load_session(out)
    assert len(session.t) > 1000
    # the recorded drone state is the vehicle's integrated trajectory, in the world frame
    traj_world = np.array([world_to_ned(p) for p in traj[:, 1:]])
    d_min = np.min(np.linalg.norm(traj_world[None, :, :] - session.x_p[::200, None, :], axis=2),
                   axis=1)
    assert d_min.max() < 0.2, d_min.max()
    # stronger at the three largest forces: reachable with one global (k1, k2) (h > 0 on a
    # safe flight, so a smaller k1 lowers every bound B and the projection pushes harder)
    edits = edits_at_force_peaks(session, (1.6, 1.4, 1.5))
    assert edits.m == 3, edits
    metrics = lfh_fit(out, edits, tmp_path / "fit", variant="global", method="diffqp")
    assert (tmp_path / "fit" / "gains-global.toml").exists()
    assert_the_fit_reduced_the_mse(metrics, "global")
