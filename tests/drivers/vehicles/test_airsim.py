"""AirSim driver tests.

Against a msgpack-rpc peer on 127.0.0.1 (tests/support/peers/airsim_rpc_peer.py): the
RPC client and AirSim types, frame conversions, the node's state, images and
camera pose on a loopback Zenoh bus, turned into FPV constraints by the FPV node
(h of a wall at a known distance), and
the failsafes (commands stop -> hold; simulator vanishes -> tripped status, no
hang).
"""

from __future__ import annotations

import time

import numpy as np
import pytest

pytest.importorskip("msgpack")

from drivers.errors import LinkLost, RpcError  # noqa: E402
from drivers.vehicles.airsim import (  # noqa: E402
    DEPTH_PERSPECTIVE,
    SEGMENTATION,
    AirSimClient,
    ImageRequest,
    segmentation_labels,
)
from tests.support.net import free_tcp_port as free_port  # noqa: E402
from tests.support.net import wait_until as _wait
from tests.support.peers.airsim_rpc_peer import AirSimRpcPeer  # noqa: E402

pytestmark = pytest.mark.timeout(30)

WALL = (153, 108, 6)


# ---------------------------------------------------------------- client


def test_the_client_reads_state_and_images_in_the_world_frame() -> None:
    with AirSimRpcPeer() as peer, AirSimClient("127.0.0.1", peer.port, timeout_s=1.0) as c:
        assert c.ping() is True
        c.enable_api_control(True)
        assert c.arm_disarm(True) and peer.api_control and peer.armed
        st = c.get_multirotor_state()
        np.testing.assert_allclose(st.pos_m, [1.0, -2.0, 3.0])      # NED (1, 2, -3) -> z up
        np.testing.assert_allclose(st.quat_xyzw, [0, 0, 0, 1])
        depth, seg = c.sim_get_images([ImageRequest("0", DEPTH_PERSPECTIVE, True, False),
                                       ImageRequest("0", SEGMENTATION, False, False)])
        assert depth.pixels.shape == (48, 64) and depth.pixels.dtype == np.float32
        np.testing.assert_allclose(depth.pixels, peer.ranges(), rtol=1e-6)
        labels = segmentation_labels(seg.pixels, {WALL: 7})
        assert labels.shape == (48, 64)
        assert (labels[:4] == 0).all() and (labels[4:] == 7).all()
        pose = depth.camera_pose_world()
        np.testing.assert_allclose(pose.translation, [1.0, -2.0, 3.0])
        np.testing.assert_allclose(pose.rotation @ [0, 0, 1], [1, 0, 0])   # optical z: north
        np.testing.assert_allclose(pose.rotation @ [0, 1, 0], [0, 0, -1])  # image down: down


def test_move_by_velocity_does_not_wait_for_the_motion_to_end_and_errors_are_clear() -> None:
    with AirSimRpcPeer() as peer, AirSimClient("127.0.0.1", peer.port, timeout_s=1.0) as c:
        t0 = time.monotonic()
        c.move_by_velocity([1.0, 0.5, 0.2], 5.0, yaw_rate_world_rad_s=0.1)
        assert time.monotonic() - t0 < 0.1                 # the RPC answers in 5 s
        assert _wait(lambda: len(peer.commands) == 1)
        _, vx, vy, vz, duration, yaw_mode = peer.commands[0]
        assert (vx, vy, vz, duration) == pytest.approx((1.0, -0.5, -0.2, 5.0))
        assert yaw_mode["is_rate"] is True
        assert yaw_mode["yaw_or_rate"] == pytest.approx(-np.degrees(0.1))
        with pytest.raises(RpcError, match="could not find function 'hover'"):
            c.rpc.call("hover", "")
        assert c.ping()                                     # still usable
    t0 = time.monotonic()
    with pytest.raises(LinkLost, match="connect failed"):
        AirSimClient("127.0.0.1", free_port(), timeout_s=0.5).connect()
    assert time.monotonic() - t0 < 1.0


# ---------------------------------------------------------------- the node


@pytest.mark.timeout(40)
def test_the_fpv_node_makes_the_wall_row_of_its_frames_and_the_node_fails_safe() -> None:
    pytest.importorskip("zenoh")
    from bridge import messages as M
    from bridge.config import BusSettings, open_session
    from bridge.keys import Keys
    from bridge.nodes.fpv_constraints import FpvConstraintNode, FpvNodeSettings
    from drivers.vehicles.airsim_node import AirSimNode, AirSimSettings

    keys = Keys("as")
    bus_port = free_port()
    got: dict[str, list] = {"constraints": [], "state": [], "depth": [], "labels": [],
                            "pose": []}

    def on_any(sample) -> None:
        key = str(sample.key_expr)
        spec = keys.spec_for(key)
        name = key.rsplit("/", 1)[1] if spec.name == "image" else spec.name
        if name in got:
            got[name].append(M.decode(spec.ros_type, sample.payload.to_bytes()))

    fpv = FpvNodeSettings(label_groups={1: 2}, d_safe=1.5, percentile=5.0, hfov_deg=90.0,
                          depth_convention="perspective", min_pixels=10)
    with AirSimRpcPeer(wall_distance_m=4.0) as peer:
        settings = AirSimSettings(port=peer.port, segmentation_colors={WALL: 1},
                                  state_hz=50.0, camera_hz=20.0, cmd_rate_hz=50.0,
                                  cmd_timeout_s=0.2, cmd_duration_s=0.5, rpc_timeout_s=0.5,
                                  reconnect_s=0.2)
        node = AirSimNode(keys, settings, BusSettings(listen=bus_port))
        bus = BusSettings(connect=(f"tcp/127.0.0.1:{bus_port}",))
        with node, FpvConstraintNode(keys, fpv, bus=bus), open_session(bus) as s:
            s.declare_subscriber(keys.all, on_any)
            cmd_pub = s.declare_publisher(keys.cmd_vel.key)
            assert _wait(lambda: len(got["constraints"]) >= 3 and len(got["state"]) >= 5, 10.0)
            assert peer.api_control and peer.armed

            # the constraint row of the wall: h = (5th percentile of the ROI ranges) - d_safe
            rows = got["constraints"][-1].constraints
            assert rows.m == 1 and rows.group.tolist() == [2]
            expected_d = np.percentile(peer.ranges()[12:36, 16:48], 5.0)
            assert rows.h[0] == pytest.approx(expected_d - 1.5, abs=1e-5)
            assert rows.h[0] == pytest.approx(4.0 - 1.5, abs=0.05)
            np.testing.assert_allclose(rows.grad[0], [-1.0, 0.0, 0.0], atol=0.03)
            assert np.array_equal(rows.hess[0], np.zeros((3, 3)))
            depth = got["depth"][-1]
            assert depth.encoding == "32FC1" and depth.to_array().shape == (48, 64)
            labels = got["labels"][-1].to_array()
            assert labels[0, 0] == 0 and labels[-1, -1] == 1
            # the rows are stamped like the frame they come from, whose pose came with it
            assert got["constraints"][-1].stamp_ns in {p.stamp_ns for p in got["pose"]}
            pose = got["pose"][-1]
            np.testing.assert_allclose(pose.pos_m, [1.0, -2.0, 3.0])
            st = got["state"][-1]
            assert st.frame_id == "world" and abs(st.pos_m[2] - 3.0) < 0.5

            # commands are forwarded in NED; when they stop, a hold follows in time
            t_end = time.monotonic() + 0.5
            while time.monotonic() < t_end:
                cmd_pub.put(M.encode(M.VelocityCommand([1.0, 0.5, 0.2], [0, 0, 0.1],
                                                       time.time_ns())))
                time.sleep(0.01)
            t_last = time.monotonic()
            moving = [c for c in peer.commands if c[1] != 0.0]
            assert moving, "no command reached the simulator"
            _, vx, vy, vz, duration, yaw = moving[-1]
            assert (vx, vy, vz, duration) == pytest.approx((1.0, -0.5, -0.2, 0.5), abs=1e-6)
            assert node.status().watchdog == M.WATCHDOG_OK

            def first_hold_after() -> float | None:
                for t, vx, vy, vz, *_ in list(peer.commands):
                    if t > t_last and (vx, vy, vz) == (0.0, 0.0, 0.0):
                        return t
                return None

            assert _wait(lambda: first_hold_after() is not None, 2.0)
            hold_s = first_hold_after() - t_last
            print(f"airsim: hold {hold_s * 1e3:.0f} ms after the last cmd_vel")
            assert hold_s < 0.2 + 1 / 50 + 0.1, hold_s
            st = node.status()
            assert st.watchdog == M.WATCHDOG_WARN and "holding" in st.message
            assert st.counters["watchdog/hold"] >= 1

            # the simulator vanishes: a clear tripped status, nothing published, no hang
            peer.vanish()
            t_gone = time.monotonic()
            assert _wait(lambda: node.status().watchdog == M.WATCHDOG_TRIPPED, 3.0, 0.002)
            trip_s = time.monotonic() - t_gone
            msg = node.status().message
            assert "AirSim at 127.0.0.1" in msg, msg
            print(f"airsim: status tripped {trip_s * 1e3:.0f} ms after the simulator vanished")
            assert trip_s < 0.5 + 0.2, trip_s
            time.sleep(0.2)
            n = len(got["constraints"]), len(got["state"])
            time.sleep(0.3)
            assert (len(got["constraints"]), len(got["state"])) == n
            t0 = time.monotonic()
        assert time.monotonic() - t0 < 3.0


def test_without_msgpack_the_client_names_the_airsim_extra(monkeypatch) -> None:
    import sys

    from drivers.errors import MissingExtra

    monkeypatch.setitem(sys.modules, "msgpack", None)       # import msgpack -> ImportError
    with pytest.raises(MissingExtra, match=r"\.\[airsim\]"):
        AirSimClient("127.0.0.1", free_port())


def test_the_drivers_are_in_the_registry() -> None:
    from drivers import registry

    for name in ("touch", "keyboard", "natnet", "airsim"):
        assert callable(registry.load(name))
    assert registry.EXTRAS["airsim"] == "airsim"
