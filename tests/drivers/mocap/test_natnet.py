"""NatNet motion-capture driver tests.

Against NatNet 3.1, 4.0 and 4.1 streams, unicast and multicast, on 127.0.0.1
(tests/support/peers/natnet_server.py): packet decoding and validation, the
y-up -> z-up conversion, Motive's timestamps on the host clock against the
server's own truth, the node's poses on a loopback Zenoh bus feeding an SDF
scene, and the failsafes (stream stops -> tripped status, no hang).
"""

from __future__ import annotations

import math
import struct
import time

import numpy as np
import pytest

from drivers.errors import DriverTimeout, ProtocolError
from drivers.mocap.natnet import NatNetClient
from drivers.mocap.natnet_wire import (
    NAT_FRAMEOFDATA,
    FrameOfData,
    HostClock,
    parse_frame,
    parse_model_defs,
    split_packet,
)
from drivers.mocap.node import MocapToWorld, NatNetNode, NatNetSettings, pose_to_rigid
from lfh_casadi.errors import ValidationError
from tests.support.net import free_tcp_port, free_udp_port
from tests.support.net import wait_until as _wait
from tests.support.peers.natnet_server import Body, NatNetServer

pytestmark = pytest.mark.timeout(30)


def _bodies() -> list[Body]:
    half = math.sqrt(0.5)
    return [Body(1, "drone", (1.0, 2.0, 3.0)),
            Body(2, "tree 3", (0.5, 0.0, -4.0), (0.0, half, 0.0, half)),   # 90 deg about y
            Body(3, "ghost", (0.0, 0.0, 0.0), tracked=False)]


# ---------------------------------------------------------------- packets


def test_a_frame_decodes_to_its_rigid_bodies_and_tracking_flags() -> None:
    srv = NatNetServer(_bodies())
    try:
        msg_id, payload = split_packet(srv.frame())
        assert msg_id == NAT_FRAMEOFDATA
        frame = parse_frame(payload)
        assert frame.frame_number == 1
        ids = [rb.id for rb in frame.rigid_bodies]
        assert ids == [1, 2, 3]
        drone = frame.rigid_bodies[0]
        np.testing.assert_allclose(drone.pos_m, [1.0, 2.0, 3.0])
        np.testing.assert_allclose(drone.quat_xyzw, [0, 0, 0, 1])
        assert drone.tracking_valid and not frame.rigid_bodies[2].tracking_valid
        assert drone.mean_error_m == pytest.approx(0.0002)
        defs = parse_model_defs(split_packet(srv.model_defs())[1])
        assert defs.rigid_bodies == {1: "drone", 2: "tree 3", 3: "ghost"} and defs.complete
    finally:
        srv.stop()


def test_truncated_mislabelled_and_padded_packets_are_rejected_with_the_reason() -> None:
    srv = NatNetServer(_bodies())
    try:
        packet = srv.frame()
        with pytest.raises(ProtocolError, match="header says"):
            split_packet(packet[:-3])
        with pytest.raises(ProtocolError, match="shorter than"):
            split_packet(b"\x07\x00")
        payload = packet[4:]
        with pytest.raises(ProtocolError, match="does not fit|more bytes"):
            parse_frame(payload[:60])
        with pytest.raises(ProtocolError, match="more bytes"):
            parse_frame(payload[:-40])
        with pytest.raises(ProtocolError, match="trailing bytes"):
            parse_frame(payload + b"\x00" * 9)
        bad_count = struct.pack("<ii", 1, 10_000_000) + payload[8:]
        with pytest.raises(ProtocolError, match="does not fit"):
            parse_frame(bad_count)
    finally:
        srv.stop()


def test_motive_y_up_poses_become_z_up_world_poses() -> None:
    t = MocapToWorld("y")
    p, q = t.apply(np.array([1.0, 2.0, 3.0]), np.array([0.0, 0.0, 0.0, 1.0]))
    np.testing.assert_allclose(p, [1.0, -3.0, 2.0])              # (x, -z, y)
    np.testing.assert_allclose(q, [0, 0, 0, 1], atol=1e-12)
    half = math.sqrt(0.5)
    _, q = t.apply(np.zeros(3), np.array([0.0, half, 0.0, half]))   # yaw about Motive's up
    np.testing.assert_allclose(q, [0, 0, half, half], atol=1e-12)   # = yaw about world z
    t2 = MocapToWorld("z", (10.0, 0.0, 0.0), math.pi / 2)
    p, _ = t2.apply(np.array([1.0, 0.0, 0.5]), np.array([0.0, 0.0, 0.0, 1.0]))
    np.testing.assert_allclose(p, [10.0, 1.0, 0.5], atol=1e-12)
    with pytest.raises(Exception, match="up"):
        MocapToWorld("x")


# ---------------------------------------------------------------- the client


def test_a_server_with_another_bitstream_version_or_none_is_a_clear_error() -> None:
    data_port = free_udp_port()
    with NatNetServer(_bodies(), data_port=data_port, natnet_version=(4, 1, 0, 0)) as srv:
        with NatNetClient(("127.0.0.1", srv.port), data_port=data_port) as c:
            c.connect(1.0)                                        # 4.1 is decoded now
        assert c.version == (4, 1)
    with NatNetServer(_bodies(), data_port=data_port, natnet_version=(5, 0, 0, 0)) as srv:
        with NatNetClient(("127.0.0.1", srv.port), data_port=data_port) as c:
            with pytest.raises(ProtocolError, match="set Motive's bitstream version"):
                c.connect(1.0)
    silent = free_udp_port()
    with NatNetServer(_bodies(), data_port=data_port, natnet_version=(2, 9, 0, 0)) as srv:
        with NatNetClient(("127.0.0.1", srv.port), data_port=data_port) as c:
            with pytest.raises(ProtocolError, match="3.x and 4.x"):
                c.connect(1.0)
    with NatNetClient(("127.0.0.1", silent), data_port=free_udp_port()) as c:
        t0 = time.monotonic()
        with pytest.raises(DriverTimeout, match=f"127.0.0.1:{silent}"):
            c.connect(0.3)
        assert time.monotonic() - t0 < 1.0


# ---------------------------------------------------------------- NatNet 4.x


VERSIONS = [(3, 1, 0, 0), (4, 0, 0, 0), (4, 1, 0, 0)]


@pytest.mark.parametrize("version", VERSIONS, ids=["3.1", "4.0", "4.1"])
def test_every_version_decodes_its_frames_and_model_definitions(version) -> None:
    srv = NatNetServer(_bodies(), natnet_version=version, extra_model_types=True)
    try:
        frame = parse_frame(split_packet(srv.frame())[1], version)
        assert [rb.id for rb in frame.rigid_bodies] == [1, 2, 3]      # the asset's 501 skipped
        np.testing.assert_allclose(frame.rigid_bodies[1].pos_m, [0.5, 0.0, -4.0])
        assert frame.stamp_transmit_ticks - frame.stamp_exposure_ticks == 40_000   # 4 ms
        assert (frame.precision_s > 0) == (version[0] >= 4)
        defs = parse_model_defs(split_packet(srv.model_defs())[1], version)
        names = {1: "drone", 2: "tree 3", 3: "ghost"}
        if version[:2] >= (4, 1):                  # sizes: the force plate is skipped
            assert defs.complete and defs.rigid_bodies == {**names, 99: "late"}
        else:                                      # no sizes: the parse stops at it
            assert not defs.complete and defs.rigid_bodies == names
    finally:
        srv.stop()


@pytest.mark.parametrize("streamed, read_as", [((4, 1, 0, 0), (3, 1)), ((3, 1, 0, 0), (4, 1)),
                                               ((4, 1, 0, 0), (4, 0)), ((4, 0, 0, 0), (3, 1))])
def test_a_frame_read_as_another_version_is_rejected_not_misread(streamed, read_as) -> None:
    srv = NatNetServer(_bodies(), natnet_version=streamed)
    try:
        with pytest.raises(ProtocolError):
            parse_frame(split_packet(srv.frame())[1], read_as)
    finally:
        srv.stop()


def test_a_wrong_section_size_in_a_4_1_frame_is_named() -> None:
    srv = NatNetServer(_bodies(), natnet_version=(4, 1, 0, 0))
    try:
        payload = bytearray(split_packet(srv.frame())[1])
        i = payload.find(struct.pack("<ii", 3, 3 * 38))     # rigid body count, section size
        assert i > 0
        payload[i + 4:i + 8] = struct.pack("<i", 3 * 38 - 2)
        with pytest.raises(ProtocolError, match="rigid body section decoded to offset"):
            parse_frame(bytes(payload), (4, 1))
    finally:
        srv.stop()


def _frames_of(client_kw: dict, server_kw: dict, n: int = 20):
    data_port = free_udp_port()
    got: list[FrameOfData] = []
    with NatNetServer(_bodies(), data_port=data_port, rate_hz=100.0, **server_kw) as srv:
        with NatNetClient(("127.0.0.1", srv.port), data_port=data_port,
                          on_frame=lambda f, _rx: got.append(f), **client_kw) as c:
            c.connect(1.0)
            c.request_model_defs(1.0)
            assert _wait(lambda: len(got) >= n, 3.0), (len(got), c.counts)
            time.sleep(1.1)                                   # one keep-alive period
            return c, srv, list(got)


@pytest.mark.parametrize("version", VERSIONS, ids=["3.1", "4.0", "4.1"])
@pytest.mark.parametrize("transport", ["unicast", "multicast-auto", "multicast-asked"])
def test_the_client_receives_every_version_unicast_and_multicast(version, transport) -> None:
    server_kw = {"natnet_version": version, "multicast": transport != "unicast"}
    client_kw = {"multicast": True} if transport == "multicast-asked" else {}
    c, srv, frames = _frames_of(client_kw, server_kw)
    assert c.version == version[:2] and c.model_defs.rigid_bodies[2] == "tree 3"
    assert c.counts["malformed"] == 0
    np.testing.assert_allclose(frames[-1].rigid_bodies[0].pos_m, [1.0, 2.0, 3.0])
    numbers = [f.frame_number for f in frames]
    assert numbers == sorted(numbers)
    if transport == "unicast":
        assert c.joined_group == "" and srv.keepalives >= 1
    else:
        assert c.joined_group == "239.255.42.99" and srv.keepalives == 0


@pytest.mark.parametrize("streamed, announced", [((3, 1, 0, 0), (4, 1, 0, 0)),
                                                 ((4, 1, 0, 0), (3, 1, 0, 0))])
def test_a_stream_in_another_version_than_announced_is_decoded_as_it_is(streamed,
                                                                         announced) -> None:
    c, _srv, frames = _frames_of({}, {"natnet_version": streamed,
                                      "announced_version": announced})
    assert c.version == streamed[:2] and c.counts["version_switch"] == 1
    assert c.model_defs.rigid_bodies == {1: "drone", 2: "tree 3", 3: "ghost"}
    assert c.counts["malformed"] == 0
    np.testing.assert_allclose(frames[-1].rigid_bodies[0].pos_m, [1.0, 2.0, 3.0])


def test_two_multicast_clients_on_one_host_share_the_stream() -> None:
    data_port = free_udp_port()
    counts = [0, 0]

    def counter(i):
        def on_frame(_f, _rx):
            counts[i] += 1
        return on_frame

    with NatNetServer(_bodies(), data_port=data_port, multicast=True,
                      natnet_version=(4, 1, 0, 0)) as srv:
        with NatNetClient(("127.0.0.1", srv.port), data_port=data_port, on_frame=counter(0)) as a, \
                NatNetClient(("127.0.0.1", srv.port), data_port=data_port, multicast=True,
                             on_frame=counter(1)) as b:
            a.connect(1.0)
            b.connect(1.0)
            assert _wait(lambda: min(counts) > 30, 3.0), counts


def test_unicast_asked_of_a_multicasting_server_is_a_clear_error() -> None:
    data_port = free_udp_port()
    with NatNetServer(_bodies(), data_port=data_port, multicast=True) as srv:
        with NatNetClient(("127.0.0.1", srv.port), data_port=data_port, multicast=False) as c:
            with pytest.raises(ProtocolError, match="multicasts to 239.255.42.99.*--unicast"):
                c.connect(1.0)
        c2 = NatNetClient(("127.0.0.1", srv.port), data_port=data_port, multicast=True,
                          multicast_group="not a group")
        with pytest.raises(ValidationError, match="not a group") as err:
            c2.open()
        assert err.value.field == "multicast_group" and c2._cmd is None   # closed again
    with pytest.raises(ValidationError, match="multicast address") as err:
        NatNetSettings(multicast_group="10.0.0.1")
    assert err.value.field == "multicast_group"


# ---------------------------------------------------------------- timestamps


def _frame(exposure: int, transmit: int) -> FrameOfData:
    return FrameOfData(1, (), 0.0, exposure, transmit)


def test_the_host_clock_is_the_lower_envelope_of_the_receive_delays() -> None:
    rng = np.random.default_rng(3)
    hz, true_offset, latency = 1_000_000, 1000.0, 0.008      # host = server + 1000 s
    clock = HostClock(hz, drift_s_per_s=1e-4)
    errors = []
    for k in range(600):                                     # 5 s at 120 Hz
        t_server = 50.0 + k / 120
        delay = 0.0002 + rng.exponential(0.002)              # transit + scheduling, >= 0.2 ms
        f = _frame(int((t_server - latency) * hz), int(t_server * hz))
        rx = t_server + true_offset + delay
        clock.update(f, rx)
        errors.append(clock.exposure_s(f, rx) - (t_server - latency + true_offset))
    errors = np.array(errors[60:])
    # the estimate lags the truth by the smallest delay seen (0.2 ms), never by the jitter
    assert np.all(errors >= 0.0002 - 2e-6) and np.all(errors < 0.0006), errors.max()
    assert np.std(errors) < 1e-4 < np.std(rng.exponential(0.002, 1000)) / 10
    # a restarted server (its clock jumps back) restarts the estimate
    f = _frame(int(1.0 * hz), int(1.01 * hz))
    clock.update(f, 5000.0)
    assert clock.resets == 2 and clock.exposure_s(f, 5000.0) == pytest.approx(5000.0 - 0.01)
    # no clock: the receive time
    assert HostClock(0).exposure_s(f, 7.0) == 7.0


def test_frame_stamps_are_the_exposure_on_the_host_clock_not_the_reception() -> None:
    latency = 0.020
    c, srv, frames = _frames_of({}, {"natnet_version": (4, 1, 0, 0), "multicast": True,
                                     "latency_s": latency}, n=60)
    err_ms = np.array([(f.exposure_host_ns - srv.exposure_wall_ns[f.frame_number]) * 1e-6
                       for f in frames[10:]])
    print(f"natnet exposure stamp error: median {np.median(err_ms):.3f} ms, "
          f"max {err_ms.max():.3f} ms over {err_ms.size} frames; "
          f"latency {c.latency_s * 1e3:.1f} ms")
    # (a preempted receiver or peer spoils single frames on a loaded machine: percentiles)
    assert abs(np.median(err_ms)) < 0.5 and np.mean(np.abs(err_ms) < 2.0) > 0.95, err_ms
    # receive - exposure, the exposure being an estimate on the host clock (within 1 ms, above)
    assert latency - 1e-3 <= c.latency_s < latency + 0.1, c.latency_s


# ---------------------------------------------------------------- the node


@pytest.mark.timeout(40)
def test_the_node_publishes_world_poses_that_move_an_sdf_obstacle_and_fails_safe() -> None:
    pytest.importorskip("zenoh")
    from bridge import messages as M
    from bridge.config import BusSettings, open_session
    from bridge.keys import Keys
    from lfh_casadi.constraints.primitives import Sphere
    from lfh_casadi.constraints.sdf import SdfGrid, SdfObstacle, SdfScene, SdfSceneSettings

    keys = Keys("mc")
    data_port, bus_port = free_udp_port(), free_tcp_port()
    poses: dict[str, list[tuple[float, M.Pose]]] = {}

    def on_pose(sample) -> None:
        body = str(sample.key_expr).rsplit("/", 1)[1]
        poses.setdefault(body, []).append((time.monotonic(),
                                           M.decode_pose(sample.payload.to_bytes())))

    with NatNetServer(_bodies(), data_port=data_port, rate_hz=100.0) as srv:
        settings = NatNetSettings(("127.0.0.1", srv.port), data_port=data_port,
                                  body_names={1: "drone_1"}, stale_s=0.3, reconnect_s=0.2)
        node = NatNetNode(keys, settings, BusSettings(listen=bus_port))
        with node, open_session(BusSettings(connect=(f"tcp/127.0.0.1:{bus_port}",))) as s:
            s.declare_subscriber(keys.family("pose"), on_pose)
            assert _wait(lambda: len(poses.get("tree_3", [])) > 20 and "drone_1" in poses)
            assert "ghost" not in poses                           # untracked: not published
            assert set(poses) == {"drone_1", "tree_3"}            # config name wins, sanitised
            drone = poses["drone_1"][-1][1]
            np.testing.assert_allclose(drone.pos_m, [1.0, -3.0, 2.0], atol=1e-6)
            assert drone.frame_id == "world"
            tree = poses["tree_3"][-1][1]
            np.testing.assert_allclose(tree.pos_m, [0.5, 4.0, 0.0], atol=1e-6)
            half = math.sqrt(0.5)
            np.testing.assert_allclose(tree.quat_xyzw, [0, 0, half, half], atol=1e-6)
            st = node.status()
            assert st.watchdog == M.WATCHDOG_WARN and "ghost" in st.message
            assert st.counters["bodies/untracked/ghost"] > 0
            assert srv.keepalives >= 1                            # unicast keep-alive

            # the tree's pose moves its SDF: a unit sphere, the drone 2 m from its centre
            grid = SdfGrid.from_primitive(Sphere((0.0, 0.0, 0.0), 1.0), 0.05, 2.0)
            scene = SdfScene([SdfObstacle("tree_3", grid, 0)], SdfSceneSettings(0.3, 1.5))
            scene.set_pose("tree_3", pose_to_rigid(tree))
            rows = scene.constraints(np.array([0.5, 5.5, 0.0]))
            assert rows.m == 1
            assert rows.h[0] == pytest.approx(1.5 - 1.0 - 0.3, abs=0.01)
            np.testing.assert_allclose(rows.grad[0], [0.0, 1.0, 0.0], atol=0.02)

            # a moving body: its new pose arrives
            srv.set_body(2, pos_m=(0.5, 1.0, -4.0))
            assert _wait(lambda: abs(poses["tree_3"][-1][1].pos_m[2] - 1.0) < 1e-6)

            # malformed datagrams are dropped and counted; the stream goes on
            n = len(poses["drone_1"])
            srv.send_raw(b"\x07\x00\xff\x00garbage")
            srv.send_raw(srv.frame()[:-10])
            assert _wait(lambda: node.client.counts["malformed"] >= 2)
            assert _wait(lambda: len(poses["drone_1"]) > n + 10)

            # the server vanishes: the status trips within stale_s, no pose is published
            srv.pause()
            t_pause = time.monotonic()
            assert _wait(lambda: node.status().watchdog == M.WATCHDOG_TRIPPED, 2.0, 0.002)
            trip_s = time.monotonic() - t_pause
            print(f"natnet: status tripped {trip_s * 1e3:.0f} ms after the stream stopped")
            assert 0.25 < trip_s < 0.3 + 0.1, trip_s
            assert "no NatNet frames from 127.0.0.1" in node.status().message
            time.sleep(0.05)
            n = len(poses["drone_1"])
            time.sleep(0.3)
            assert len(poses["drone_1"]) == n
            # ... and comes back: NAT_CONNECT is re-sent and frames resume
            connects = srv.connects
            srv.pause(False)
            assert _wait(lambda: node.status().watchdog != M.WATCHDOG_TRIPPED, 3.0)
            assert srv.connects > connects
            srv.pause()
            t0 = time.monotonic()
        assert time.monotonic() - t0 < 3.0            # stop with a silent server: no hang


def test_a_node_whose_server_does_not_answer_fails_to_start_quickly() -> None:
    pytest.importorskip("zenoh")
    from bridge.config import BusSettings
    from bridge.keys import Keys

    silent = free_udp_port()
    node = NatNetNode(Keys("mc"), NatNetSettings(("127.0.0.1", silent),
                                                 data_port=free_udp_port(),
                                                 connect_timeout_s=0.3),
                      BusSettings(listen=free_tcp_port()))
    t0 = time.monotonic()
    with pytest.raises(DriverTimeout, match="NAT_SERVERINFO"):
        node.start()
    assert time.monotonic() - t0 < 1.5
    assert node.client._cmd is None                   # sockets closed again


def test_node_poses_carry_the_exposure_stamp_over_multicast_natnet_4_1() -> None:
    pytest.importorskip("zenoh")
    from bridge import messages as M
    from bridge.config import BusSettings, open_session
    from bridge.keys import Keys

    keys = Keys("mc")
    data_port, bus_port = free_udp_port(), free_tcp_port()
    latency = 0.020
    got: list[tuple[int, M.Pose]] = []

    def on_pose(sample) -> None:
        got.append((time.time_ns(), M.decode_pose(sample.payload.to_bytes())))

    with NatNetServer(_bodies()[:1], data_port=data_port, rate_hz=100.0, multicast=True,
                      natnet_version=(4, 1, 0, 0), latency_s=latency) as srv:
        node = NatNetNode(keys, NatNetSettings(("127.0.0.1", srv.port), data_port=data_port),
                          BusSettings(listen=bus_port))
        with node, open_session(BusSettings(connect=(f"tcp/127.0.0.1:{bus_port}",))) as s:
            s.declare_subscriber(keys.pose("drone").key, on_pose)
            assert _wait(lambda: len(got) > 80, 5.0)
            status = node.status()
        truth = np.array(sorted(srv.exposure_wall_ns.values()))
    assert node.client.joined_group == "239.255.42.99"
    stamps = np.array([p.stamp_ns for _, p in got[10:]])
    # each stamp is one of the server's exposure instants (10 ms apart), not a receive time
    nearest = np.abs(truth[np.searchsorted(truth, stamps).clip(1, truth.size - 1) - 1] - stamps)
    nearest = np.minimum(nearest, np.abs(
        truth[np.searchsorted(truth, stamps).clip(0, truth.size - 1)] - stamps))
    assert np.median(nearest) < 0.5e6 and np.mean(nearest < 2e6) > 0.95, nearest
    delay_ms = np.array([(rx - p.stamp_ns) * 1e-6 for rx, p in got[10:]])
    assert np.all(delay_ms >= latency * 1e3), delay_ms.min()          # exposure precedes
    assert np.median(delay_ms) < latency * 1e3 + 25               # + bus and scheduling
    # receive - estimated exposure: within the estimate's error (1 ms) of the peer's 20 ms
    assert status.rates_hz.get("latency_ms", 0) >= 19, status
    assert "latency" in status.message, status


def test_the_command_line_picks_the_transport() -> None:
    from drivers.mocap.node import build_parser

    p = build_parser()
    assert p.parse_args([]).multicast is None and not p.parse_args([]).unicast
    assert p.parse_args(["--multicast"]).multicast == "239.255.42.99"
    assert p.parse_args(["--multicast", "239.1.2.3"]).multicast == "239.1.2.3"
    assert p.parse_args(["--unicast"]).unicast
    with pytest.raises(SystemExit):
        p.parse_args(["--unicast", "--multicast"])
