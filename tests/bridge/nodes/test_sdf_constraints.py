"""The SDF constraint node over Zenoh on 127.0.0.1: state and body poses published here.

A world file with a fixed post (sphere) and a crate (box) carried by the
mocap body ``crate``; the rows' ``h`` is compared with the analytic
distance, the crate's grid is moved (no grid is computed after start), the
rate is the one set, and a stale state stops the rows.
"""

from __future__ import annotations

import time

import numpy as np
import pytest

zenoh = pytest.importorskip("zenoh")

from bridge import messages as M  # noqa: E402
from bridge.config import BusSettings, open_session  # noqa: E402
from bridge.keys import Keys  # noqa: E402
from bridge.nodes.sdf_constraints import (  # noqa: E402
    PoseTails,
    SdfConstraintNode,
    SdfNodeSettings,
    load_world,
)
from lfh_casadi.constraints import sdf_grid  # noqa: E402
from lfh_casadi.errors import ValidationError  # noqa: E402
from tests.support.net import free_tcp_port, wait_until  # noqa: E402

pytestmark = pytest.mark.timeout(60)

GROUPS = ("person", "tree", "building")
WORLD = """
format = "lfh-world"
version = 1
spacing = 0.05

[[obstacles]]
name = "post"
group = "tree"
shape = "sphere"
radius = 0.4
position = [0.0, 0.0, 1.0]

[[obstacles]]
name = "crate"
group = "building"
body = "crate"
shape = "box"
half = [0.25, 0.25, 0.25]
"""


def test_rows_of_a_fixed_and_a_moving_obstacle_at_the_set_rate(tmp_path, monkeypatch) -> None:
    (tmp_path / "world.toml").write_text(WORLD)
    world = load_world(tmp_path / "world.toml", GROUPS)
    keys = Keys("sdft")
    port = free_tcp_port()
    settings = SdfNodeSettings(world="world.toml", rate_hz=50.0, d_safe=0.2,
                               activation_distance=1.2, state_stale_s=0.2)
    node = SdfConstraintNode(keys, world, settings, BusSettings(listen=port))
    built = []
    original = sdf_grid.SdfGrid.__post_init__
    monkeypatch.setattr(sdf_grid.SdfGrid, "__post_init__",
                        lambda self: (built.append(1), original(self))[1])
    rows: list[tuple[float, M.ConstraintArray]] = []
    x_p = np.array([0.9, 0.0, 1.0])                              # 0.9 m from the post's centre
    with node, open_session(BusSettings(connect=(f"tcp/127.0.0.1:{port}",))) as s:
        s.declare_subscriber(keys.constraints.key, lambda x: rows.append(
            (time.monotonic(), M.decode(keys.constraints.ros_type, x.payload.to_bytes()))))
        state_pub = s.declare_publisher(keys.state.key)
        crate_pub = s.declare_publisher(keys.pose("crate").key)

        def send_state() -> None:
            state_pub.put(M.encode(M.State(x_p, np.zeros(3), stamp_ns=time.time_ns())))

        # the crate has no pose yet: only the post's row
        assert wait_until(lambda: len(rows) > 3, timeout_s=5.0, each=send_state)
        c = rows[-1][1].constraints
        assert c.m == 1 and c.group[0] == GROUPS.index("tree")
        assert c.h[0] == pytest.approx(0.9 - 0.4 - 0.2, abs=2e-3)
        assert node.status().watchdog == M.WATCHDOG_WARN and "crate" in node.status().message

        # a pose in another frame, bytes that are no Pose: dropped and counted, no crate
        crate_pub.put(M.encode(M.Pose(np.array([1.5, 0.0, 1.0]), frame_id="map")))
        assert wait_until(lambda: node.counters.get("dropped/pose/frame") == 1, 3.0,
                          each=send_state)
        crate_pub.put(b"\x00\x01\x00\x00" + bytes(80))
        assert wait_until(lambda: node.decoder.dropped(keys.pose("crate").key) == 1, 3.0,
                          each=send_state)
        assert rows[-1][1].constraints.m == 1 and node.scene.unplaced == ("crate",)

        # the crate arrives 0.6 m beyond the drone along +x (face at 1.25 m: 0.35 m away)
        crate_pub.put(M.encode(M.Pose(np.array([1.5, 0.0, 1.0]))))
        assert wait_until(lambda: rows[-1][1].constraints.m == 2, 3.0, each=send_state)
        c = rows[-1][1].constraints
        assert c.h[1] == pytest.approx(1.25 - 0.9 - 0.2, abs=2e-3)
        assert c.group[1] == GROUPS.index("building")
        np.testing.assert_allclose(c.grad[1], [-1.0, 0.0, 0.0], atol=1e-3)

        # it moves (and turns 45 deg about z): its edge now points at the drone
        half = np.sqrt(0.5)
        crate_pub.put(M.encode(M.Pose(np.array([1.6, 0.0, 1.0]),
                                      np.array([0.0, 0.0, np.sin(np.pi / 8), np.cos(np.pi / 8)]))))
        edge = 1.6 - 0.25 / half * 1.0                           # the vertical edge at x = 1.246
        assert wait_until(lambda: abs(rows[-1][1].constraints.h[-1] - (edge - 0.9 - 0.2)) < 3e-3,
                          3.0, each=send_state)

        # rate: the rows come at rate_hz while the state is fresh
        n0, t0 = len(rows), time.monotonic()
        wait_until(lambda: time.monotonic() - t0 > 1.0, 2.0, each=send_state)
        rate = (len(rows) - n0) / (time.monotonic() - t0)
        assert 35.0 < rate < 60.0

        # the state stops: so do the rows
        time.sleep(0.3)
        n = len(rows)
        time.sleep(0.3)
        assert len(rows) == n
        assert node.status().watchdog == M.WATCHDOG_TRIPPED
    assert built == []                                           # grids moved, never recomputed
    # an update is ~1 ms; its CPU time bounds the computation, the wall-clock time also
    # counts the preemption of a loaded machine
    assert node.update_times_s and np.median(node.update_times_s) < 0.01
    assert max(node.update_cpu_s) < 0.05


def test_a_bad_world_or_setting_names_the_field(tmp_path) -> None:
    (tmp_path / "w.toml").write_text(WORLD.replace('group = "tree"', 'group = "shrub"'))
    with pytest.raises(ValidationError, match=r"w.toml: obstacles\[0\] \(post\)\.group"):
        load_world(tmp_path / "w.toml", GROUPS)
    with pytest.raises(ValidationError, match="world file not found"):
        load_world(tmp_path / "none.toml", GROUPS)
    with pytest.raises(ValidationError, match="sdf.rate_hz"):
        SdfNodeSettings.from_mapping({"rate_hz": 0})
    with pytest.raises(ValidationError, match="sdf.colour"):
        SdfNodeSettings.from_mapping({"colour": 1})


def test_pose_tails_read_what_the_decoder_reads_and_refuse_what_it_refuses() -> None:
    rng = np.random.default_rng(7)
    tails = PoseTails("world")
    raws, truth = [], []
    for k in range(40):
        q = rng.normal(size=4)
        msg = M.Pose(rng.normal(size=3), q / np.linalg.norm(q), stamp_ns=k * 7_919_000_123)
        raws.append(M.encode(msg))
        truth.append(M.decode(M.Pose.ros_type, raws[-1]))
    assert all(tails.matches(r) for r in raws)
    pose7, ok = tails.read(raws)
    assert ok.all()
    for p7, msg in zip(pose7, truth, strict=True):
        np.testing.assert_array_equal(p7[:3], msg.pos_m)
        np.testing.assert_allclose(p7[3:], msg.quat_xyzw, rtol=0, atol=1e-15)
    # another frame or layout: left to the decoder
    assert not tails.matches(M.encode(M.Pose(np.zeros(3), frame_id="map")))
    assert not tails.matches(raws[0][:-8])
    assert not tails.matches(raws[0] + b"\x00")
    # numbers the message refuses: refused here too (the decoder then counts them)
    good = bytearray(raws[0])
    bad_nan, bad_norm, bad_stamp = bytearray(good), bytearray(good), bytearray(good)
    bad_nan[-56:-48] = np.float64(np.nan).tobytes()
    bad_norm[-8:] = np.float64(3.0).tobytes()                # w = 3: norm far from 1
    bad_stamp[8:12] = (1_500_000_000).to_bytes(4, "little")  # nanosec >= 1e9
    _, ok = tails.read([bytes(good), bytes(bad_nan), bytes(bad_norm), bytes(bad_stamp)])
    assert ok.tolist() == [True, False, False, False]
    for raw in (bad_nan, bad_norm, bad_stamp):
        with pytest.raises(Exception):  # noqa: B017 - the codec's own error types
            M.decode(M.Pose.ros_type, bytes(raw))
