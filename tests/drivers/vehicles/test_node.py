"""The generic vehicle node around the mock backend, over a real Zenoh bus on 127.0.0.1."""

from __future__ import annotations

import math
import time

import numpy as np
import pytest

from drivers.vehicles.mock import MockVehicle
from lfh_casadi.errors import ValidationError
from tests.support.peers import Collector, Publisher, free_port, wait_until
from tests.support.processes import module_process, sigterm

zenoh = pytest.importorskip("zenoh")

from bridge import messages as M  # noqa: E402
from bridge.config import BusSettings, open_session  # noqa: E402
from bridge.keys import Keys  # noqa: E402
from drivers.vehicles.node import VehicleNode, VehicleNodeSettings  # noqa: E402

pytestmark = pytest.mark.timeout(30)

KEYS = Keys("v1")


@pytest.fixture
def bus():
    port = free_port(kind=1)   # SOCK_STREAM
    with open_session(BusSettings(listen=port)) as session:
        yield session, BusSettings(connect=[f"tcp/127.0.0.1:{port}"])


def cmd(v, yaw_rate=0.0, frame_id="world") -> bytes:
    return M.encode(M.VelocityCommand(np.asarray(v, float), [0, 0, yaw_rate], time.time_ns(),
                                      frame_id))


def node_for(vehicle: MockVehicle, bus_settings: BusSettings, **kw) -> VehicleNode:
    return VehicleNode(KEYS, vehicle, VehicleNodeSettings(**kw), bus_settings,
                       status_period_s=0.1)


def moving(vehicle: MockVehicle) -> list[tuple[float, np.ndarray, float]]:
    return [c for c in list(vehicle.commands) if np.any(c[1] != 0.0)]


def test_commands_fly_the_vehicle_and_its_state_comes_back_on_the_bus(bus) -> None:
    session, bus_settings = bus
    states = Collector(session, KEYS.state.key, M.decode_state)
    status = Collector(session, KEYS.status("mock").key, M.decode_status)
    vehicle = MockVehicle(state_rate_hz=50.0)
    with node_for(vehicle, bus_settings, command_rate_hz=50.0):
        t0 = time.monotonic()
        with Publisher(session, KEYS.cmd_vel.key, lambda: cmd([0.5, -0.25, 0.1], 0.3)):
            assert wait_until(lambda: (s := states.last()) is not None and s.pos_m[0] > 0.3, 3.0)
            def forwarding() -> list:
                return [s for s in status.since(t0)
                        if s.watchdog == M.WATCHDOG_OK and s.message == "forwarding cmd_vel"]

            assert wait_until(lambda: len(forwarding()) > 1, 2.0)
            during = forwarding()[1]     # a whole status period in flight
        st = states.last()
    assert st.frame_id == "world"
    np.testing.assert_allclose(st.vel_m_s, [0.5, -0.25, 0.1], atol=1e-9)
    assert st.pos_m[1] < -0.1 and st.pos_m[2] > 0.03          # it went where it was told
    assert st.ang_vel_rad_s[2] == pytest.approx(0.3)
    assert during.rates_hz["state_hz"] > 20 and during.rates_hz["commands_hz"] > 20
    assert during.counters["mock/commands"] > 5


def test_commands_stop_the_vehicle_holds_within_the_timeout(bus) -> None:
    session, bus_settings = bus
    status = Collector(session, KEYS.status("mock").key, M.decode_status)
    vehicle = MockVehicle()
    with node_for(vehicle, bus_settings, cmd_timeout_s=0.25, command_rate_hz=50.0) as node:
        pub = Publisher(session, KEYS.cmd_vel.key, lambda: cmd([0.4, 0.0, 0.0]))
        with pub:
            assert wait_until(lambda: moving(vehicle), 3.0)
        t_last = pub.last_t
        assert wait_until(lambda: np.all(vehicle.commands[-1][1] == 0.0), 1.0)
        cmds = list(vehicle.commands)
        i = max(k for k, c in enumerate(cmds) if np.any(c[1] != 0.0))
        delay = cmds[i + 1][0] - t_last            # the first hold after the last command
        assert 0.2 < delay < 0.25 + 0.15, delay    # timeout + one period + scheduling
        time.sleep(0.3)
        assert wait_until(lambda: any(s.watchdog == M.WATCHDOG_WARN and "holding" in s.message
                                      for s in status.since(t_last)), 1.0)
        assert node.counters.get("watchdog/hold") == 1     # once per hold, not per period
        position = vehicle.read_state().pos_m.copy()
        time.sleep(0.2)
        np.testing.assert_allclose(vehicle.read_state().pos_m, position)   # it stopped
    print(f"generic node hold delay after the last cmd_vel: {delay * 1000:.0f} ms")


def test_stopping_the_node_holds_then_lands_a_vehicle_it_took_off(bus) -> None:
    session, bus_settings = bus
    vehicle = MockVehicle(takeoff=True)
    node = node_for(vehicle, bus_settings, cmd_timeout_s=5.0)
    node.start()
    assert vehicle.flying
    with Publisher(session, KEYS.cmd_vel.key, lambda: cmd([0.3, 0.0, 0.0])):
        assert wait_until(lambda: moving(vehicle), 3.0)
        t0 = time.monotonic()
        node.stop()
        stop_s = time.monotonic() - t0
    assert not vehicle.flying and len(vehicle.lands) == 1
    t_hold, v_hold, _ = vehicle.commands[-1]
    assert np.all(v_hold == 0.0) and t0 < t_hold <= vehicle.lands[0]   # hold, then land
    assert stop_s < 1.0


def test_land_on_exit_lands_even_a_vehicle_that_took_off_elsewhere(bus) -> None:
    _, bus_settings = bus
    kept, landed = MockVehicle(), MockVehicle()
    with node_for(kept, bus_settings):
        pass
    with node_for(landed, bus_settings, land_on_exit=True):
        pass
    assert kept.lands == [] and len(landed.lands) == 1


def test_a_silent_vehicle_trips_the_watchdog_without_blocking_the_commands(bus) -> None:
    session, bus_settings = bus
    status = Collector(session, KEYS.status("mock").key, M.decode_status)
    vehicle = MockVehicle(state_timeout_s=0.3)
    with node_for(vehicle, bus_settings) as node, \
            Publisher(session, KEYS.cmd_vel.key, lambda: cmd([0.2, 0.0, 0.0])):
        assert wait_until(lambda: moving(vehicle), 3.0)
        t_gone = time.monotonic()
        vehicle.go_silent()
        assert wait_until(lambda: any(s.watchdog == M.WATCHDOG_TRIPPED
                                      and "no state from the mock vehicle" in s.message
                                      for s in status.since(t_gone)), 2.0)
        trip_s = time.monotonic() - t_gone
        assert node.counters.get("link/lost") == 1
        n = len(moving(vehicle))
        assert wait_until(lambda: len(moving(vehicle)) > n + 3, 1.0)   # still commanded
        t_back = time.monotonic()
        vehicle.resume()
        assert wait_until(lambda: any(s.watchdog == M.WATCHDOG_OK
                                      for s in status.since(t_back)), 2.0)
        assert node.counters.get("link/lost") == 1
    assert 0.3 <= trip_s < 0.3 + 0.5, trip_s


def test_a_low_battery_lands_once_and_stops_forwarding(bus) -> None:
    session, bus_settings = bus
    vehicle = MockVehicle(takeoff=True, battery_pct=50.0)
    with node_for(vehicle, bus_settings, min_battery_pct=20.0) as node, \
            Publisher(session, KEYS.cmd_vel.key, lambda: cmd([0.2, 0.0, 0.0])):
        assert wait_until(lambda: moving(vehicle), 3.0)
        vehicle.battery_pct = 15.0
        assert wait_until(lambda: not vehicle.flying, 2.0)
        n = len(vehicle.commands)
        time.sleep(0.3)
        assert len(vehicle.commands) == n                       # nothing forwarded since
        _, watchdog, message = node.health()
        assert node.counters.get("fault/land") == 1 and len(vehicle.lands) == 1
    assert watchdog == M.WATCHDOG_TRIPPED and message == "fault: battery 15 % below 20 %; landed"


def test_a_fault_during_the_takeoff_lands_once_the_takeoff_is_done(bus) -> None:
    _, bus_settings = bus
    vehicle = MockVehicle(takeoff=True, battery_pct=5.0)
    real_connect = vehicle.connect

    def slow_takeoff() -> None:
        real_connect()
        assert wait_until(lambda: node.faulted, 2.0)   # the fault came while taking off
        assert vehicle.lands == []                     # and did not race it

    vehicle.connect = slow_takeoff  # type: ignore[method-assign]
    node = node_for(vehicle, bus_settings, min_battery_pct=10.0)
    with node:
        assert len(vehicle.lands) == 1 and not vehicle.flying


def test_failing_sends_are_counted_and_enough_in_a_row_land(bus) -> None:
    session, bus_settings = bus
    vehicle = MockVehicle(takeoff=True)
    with node_for(vehicle, bus_settings, max_send_faults=5, command_rate_hz=50.0) as node:
        assert wait_until(lambda: vehicle.commands, 2.0)
        vehicle.fail_sends = True
        assert wait_until(lambda: node.faulted, 2.0)
        assert node.counters.get("fault/send") == 5 and node.counters.get("fault/land") == 1
        assert wait_until(lambda: not vehicle.flying, 1.0)
    assert "5 sends failed" in node.faulted


def test_fast_commands_are_scaled_down_and_other_frames_dropped(bus) -> None:
    session, bus_settings = bus
    vehicle = MockVehicle()
    with node_for(vehicle, bus_settings, max_speed_m_s=1.0) as node:
        with Publisher(session, KEYS.cmd_vel.key, lambda: cmd([3.0, 4.0, 0.0], frame_id="map")):
            assert wait_until(lambda: node.counters.get("dropped/cmd_vel/frame") > 3, 2.0)
            assert moving(vehicle) == []
        with Publisher(session, KEYS.cmd_vel.key, lambda: cmd([3.0, 4.0, 0.0])):
            assert wait_until(lambda: moving(vehicle), 2.0)
        _, v, _ = moving(vehicle)[-1]
    np.testing.assert_allclose(v, [0.6, 0.8, 0.0])
    assert node.counters.get("cmd_vel/clamped") > 0


def test_without_publish_state_the_vehicle_flies_but_its_state_stays_off_the_bus(bus) -> None:
    session, bus_settings = bus
    states = Collector(session, KEYS.state.key, M.decode_state)
    vehicle = MockVehicle(state_rate_hz=50.0)
    with node_for(vehicle, bus_settings, command_rate_hz=50.0, publish_state=False) as node:
        with Publisher(session, KEYS.cmd_vel.key, lambda: cmd([0.5, 0.0, 0.0])):
            assert wait_until(lambda: moving(vehicle), 3.0)       # commands still go out
            assert wait_until(lambda: node.rates["state"].count > 20, 3.0)   # it reports
            time.sleep(0.2)
    assert states.last() is None                              # ... but none on the bus
    assert node.status().rates_hz["state_hz"] >= 0.0


@pytest.mark.parametrize("field, value", [
    ("publish_state", "no"), ("cmd_timeout_s", 0.0), ("command_rate_hz", math.inf),
    ("max_speed_m_s", -1.0),
    ("min_battery_pct", 120.0), ("max_send_faults", 0), ("period_s", True),
])
def test_bad_node_settings_are_refused_naming_the_field(field, value) -> None:
    with pytest.raises(ValidationError) as err:
        VehicleNodeSettings(**{field: value})
    assert err.value.field == field


def test_a_simulator_flies_behind_the_same_node(bus) -> None:
    from drivers.sim.synthetic import SyntheticSim
    from drivers.sim.vehicle import SimVehicle

    session, bus_settings = bus
    states = Collector(session, KEYS.state.key, M.decode_state)
    sim = SyntheticSim(seed=0)
    start = sim.waypoints[0]
    vehicle = SimVehicle(sim)
    with node_for(vehicle, bus_settings, command_rate_hz=50.0, cmd_timeout_s=0.2) as node:
        assert vehicle.flying
        with Publisher(session, KEYS.cmd_vel.key, lambda: cmd([1.0, 0.0, 0.0])):
            assert wait_until(lambda: (s := states.last()) is not None
                              and s.pos_m[0] > start[0] + 0.3, 3.0)
        assert wait_until(lambda: node.holding, 1.0)
        v_hold = vehicle.read_state().vel_m_s[0]
        time.sleep(0.4)
        v_later = vehicle.read_state().vel_m_s[0]
    assert v_hold > 0.5 and 0.0 <= v_later < 0.4 * v_hold     # slowing down (tau_v = 0.25 s)
    assert not vehicle.flying                                  # landed on exit


def test_lfh_run_mock_serves_a_mock_vehicle_that_obeys_the_bus(bus) -> None:
    session, bus_settings = bus
    keys = Keys("mock2")
    states = Collector(session, keys.state.key, M.decode_state)
    with module_process("drivers.vehicles.mock", "--robot", "mock2", "--start", "1,2,3",
                        "--connect", bus_settings.connect[0], "--seconds", "20") as proc:
        assert wait_until(lambda: states.last() is not None, 10.0)
        np.testing.assert_allclose(states.last().pos_m, [1.0, 2.0, 3.0])
        with Publisher(session, keys.cmd_vel.key, lambda: cmd([0.0, -1.0, 0.0])):
            assert wait_until(lambda: states.last().pos_m[1] < 1.7, 3.0)
        out = sigterm(proc)
    assert proc.returncode == 0, out
