"""NatNet motion-capture driver tests.

Against a NatNet 3.1 stream on 127.0.0.1 (tests/support/peers/natnet_server.py):
packet decoding and validation, the y-up -> z-up conversion, the node's poses
on a loopback Zenoh bus feeding an SDF scene, and the failsafes (stream stops
-> tripped status, no hang).
"""

from __future__ import annotations

import math
import struct
import time

import numpy as np
import pytest

from drivers.errors import DriverTimeout, ProtocolError
from drivers.mocap.natnet import NatNetClient
from drivers.mocap.natnet_wire import NAT_FRAMEOFDATA, parse_frame, parse_model_defs, split_packet
from drivers.mocap.node import MocapToWorld, NatNetNode, NatNetSettings, pose_to_rigid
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
            with pytest.raises(ProtocolError, match="set Motive's bitstream version"):
                c.connect(1.0)
    silent = free_udp_port()
    with NatNetClient(("127.0.0.1", silent), data_port=free_udp_port()) as c:
        t0 = time.monotonic()
        with pytest.raises(DriverTimeout, match=f"127.0.0.1:{silent}"):
            c.connect(0.3)
        assert time.monotonic() - t0 < 1.0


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
