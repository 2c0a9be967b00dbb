"""The paper's rig end to end on 127.0.0.1, every device a peer speaking its real protocol.

* **OptiTrack**: the NatNet server peer streams two rigid bodies at 120 Hz,
  the Tello (wherever the Tello peer has flown) and a post (fixed);
* **Tello**: the SDK peer receives the driver's ``rc`` commands over UDP and
  integrates them; the driver runs ``--no-state`` (mocap is the state);
* **Touch**: ``lfh run touch`` (a process, as ``lfh up`` starts it) on the
  stand-in HD library, its stylus held 20 mm off the neutral point, so the
  operator asks for 0.3 m/s towards the post; the haptic loop runs as
  ``lfh run touch`` runs it;
* the nodes of ``tello-touch-optitrack.toml``: natnet, mocap-state, sdf, the
  Tello driver, the recorder (in this process, each its own Zenoh session).

What a user wants to see: the drone flies towards the post, the force on the
stylus rises as it nears it and points away from the post (against the
motion), and the recording opens as ``lfh fit``'s input with samples that
carry the post's rows.
"""

from __future__ import annotations

import math
import os
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

zenoh = pytest.importorskip("zenoh")
pytest.importorskip("rosbags")

from bridge import messages as M  # noqa: E402
from bridge.config import BusSettings, open_session  # noqa: E402
from bridge.keys import Keys  # noqa: E402
from bridge.nodes.mocap_state import MocapStateNode, MocapStateSettings  # noqa: E402
from bridge.nodes.recorder import Recorder  # noqa: E402
from bridge.nodes.sdf_constraints import SdfConstraintNode, SdfNodeSettings, load_world  # noqa: E402
from drivers.mocap.node import NatNetNode, NatNetSettings  # noqa: E402
from drivers.vehicles.tello_node import TelloNode, TelloSettings  # noqa: E402
from lfh_casadi.cli.inputs import load_any  # noqa: E402
from tests.support.fake_hd import build_fake_hd  # noqa: E402
from tests.support.net import free_tcp_port, free_udp_port, wait_until  # noqa: E402
from tests.support.peers.natnet_server import Body, NatNetServer  # noqa: E402
from tests.support.peers.tello_peer import TelloPeer  # noqa: E402

pytestmark = pytest.mark.timeout(90)

ROBOT = "e2e"
POST = np.array([1.6, 0.0, 0.8])       # world [m], the post's centre (sphere r = 0.3 m)
RADIUS = 0.3
GROUPS = ("person", "tree", "building")
WORLD = f"""
format = "lfh-world"
version = 1
spacing = 0.05

[[obstacles]]
name = "post"
group = "tree"
body = "post"
shape = "sphere"
radius = {RADIUS}
"""
RIG = """
format = "lfh-rig"
version = 1
robot = "{robot}"
endpoint = "{endpoint}"
nodes = ["natnet", "mocap-state", "sdf", "touch", "tello", "record"]

[gains]
person = {{ k1 = 1.0, k2 = 2.0 }}
tree = {{ k1 = 1.0, k2 = 2.0 }}
building = {{ k1 = 1.0, k2 = 2.0 }}

[haptic]
dim = 3
k_f = 1.0
f_max = 3.0
dt_ref = 0.5
stale_s = 0.3
device_timeout_s = 0.2
"""


def world_to_mocap(p: np.ndarray) -> tuple[float, float, float]:
    """Motive's y-up frame of a world (z up) point: the inverse of (x, -z, y)."""
    return (float(p[0]), float(p[2]), float(-p[1]))


def tello_world(peer: TelloPeer) -> np.ndarray:
    """The peer's position in the world (its takeoff frame is x forward, y right, z down)."""
    x, y, z = peer.pos_m
    return np.array([x, -y, -z])


@pytest.mark.skipif(sys.platform != "linux", reason="the stand-in HD library is built for Linux")
def test_the_force_rises_near_the_post_points_away_and_the_flight_is_recorded(
        tmp_path: Path) -> None:
    hd = build_fake_hd(tmp_path)
    (tmp_path / "world.toml").write_text(WORLD)
    port = free_tcp_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    rig = tmp_path / "rig.toml"
    rig.write_text(RIG.format(robot=ROBOT, endpoint=endpoint))
    keys = Keys(ROBOT)
    listen, connect = BusSettings(listen=port), BusSettings(connect=(endpoint,))

    natnet = NatNetServer([Body(1, "tello", world_to_mocap(np.zeros(3))),
                           Body(2, "post", world_to_mocap(POST))],
                          data_port=free_udp_port(), rate_hz=120.0)
    tello = TelloPeer(state_port=free_udp_port())
    stop = threading.Event()

    def track() -> None:               # Motive sees the Tello where the peer has flown it
        while not stop.is_set():
            natnet.set_body(1, pos_m=world_to_mocap(tello_world(tello)))
            stop.wait(0.004)

    forces: list[tuple[float, M.Force]] = []
    states: list[M.State] = []
    out = tmp_path / "flight"
    world = load_world(tmp_path / "world.toml", GROUPS)
    env = {**os.environ, "LFH_HD_LIB": str(hd)}
    touch = None
    tracker = threading.Thread(target=track, daemon=True)
    with natnet, tello, open_session(listen) as bus:
        bus.declare_subscriber(keys.force.key, lambda s: forces.append(
            (time.monotonic(), M.decode(keys.force.ros_type, s.payload.to_bytes()))))
        bus.declare_subscriber(keys.state.key, lambda s: states.append(
            M.decode_state(s.payload.to_bytes())))
        tracker.start()
        nodes = [
            NatNetNode(keys, NatNetSettings(server=("127.0.0.1", natnet.port),
                                            data_port=natnet.data_port,
                                            body_names={1: "tello", 2: "post"}), connect),
            MocapStateNode(keys, MocapStateSettings.from_mapping(
                {"body": "tello", "max_gap_s": 0.1}), connect),
            SdfConstraintNode(keys, world, SdfNodeSettings(world="world.toml", rate_hz=50.0,
                                                           d_safe=0.2, activation_distance=1.5,
                                                           state_stale_s=0.2), connect),
            TelloNode(keys, TelloSettings(remote=tello.address, local=("127.0.0.1", 0),
                                          state=("127.0.0.1", tello.state_port), takeoff=True,
                                          full_scale_m_s=1.0, publish_state=False), connect),
            Recorder(keys, out, bus=connect),
        ]
        try:
            for node in nodes:
                node.start()
            # the stylus rests at the device's origin, 20 mm before the neutral point on the
            # device's z: with the axis map world x <- -z that is 15 mm past the dead band,
            # 0.3 m/s towards the post (+x)
            touch = subprocess.Popen(
                [sys.executable, "-m", "lfh_casadi.cli.run", "touch", "--robot", ROBOT,
                 "--rig", str(rig), "--connect", endpoint, "--neutral", "0,0,20",
                 "--max-force", "3.0"],
                env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
            # it flies towards the post until 0.25 m from its surface
            def near() -> bool:
                return bool(states) and np.linalg.norm(states[-1].pos_m - POST) < RADIUS + 0.25

            ok = wait_until(near, timeout_s=45.0, period_s=0.05)
            assert ok, (touch.poll(), [n.status().message for n in nodes],
                        tello_world(tello), len(states), len(forces))
        finally:
            if touch is not None:
                touch.terminate()
                try:
                    log = touch.communicate(timeout=10)[0]
                except subprocess.TimeoutExpired:
                    touch.kill()
                    log = touch.communicate()[0]
            for node in reversed(nodes):
                node.stop()
            stop.set()
            tracker.join(2.0)

    # the mocap state is the only state (the Tello driver ran --no-state) and it moved +x
    assert all(s.frame_id == "world" for s in states)
    assert states[-1].pos_m[0] > 0.8, states[-1].pos_m
    # the force against the drone's distance to the post: it rises as the drone nears the
    # post and points away from it
    got = [(np.linalg.norm(f.force_n), f.force_n) for _, f in forces]
    assert got, log
    mags = np.array([g[0] for g in got])
    assert mags.max() > 0.3, (mags.max(), log)
    strong = [f for m, f in got if m > 0.1]
    assert all(f[0] < 0 for f in strong)                         # away from the post (-x)
    third = len(mags) // 3
    print(f"paper rig: {len(states)} states, {len(forces)} forces; |F| median first third "
          f"{np.median(mags[:third]):.3f} N, last third {np.median(mags[-third:]):.3f} N, "
          f"max {mags.max():.3f} N; drone at {np.round(states[-1].pos_m, 3)}")
    assert np.median(mags[-third:]) > 2 * np.median(mags[:third]) + 0.05, \
        (np.median(mags[:third]), np.median(mags[-third:]))

    # the recording opens as lfh fit's input: samples with the post's rows
    session = load_any(out)
    assert session.t.size > 100
    active = session.group >= 0
    assert active.any() and set(session.group[active].tolist()) == {GROUPS.index("tree")}
    i = int(np.argmax(active.any(axis=1) * np.arange(session.t.size)))   # the last active
    d = np.linalg.norm(session.x_p[i] - POST) - RADIUS - 0.2
    j = int(np.flatnonzero(active[i])[0])
    print(f"paper rig: {session.t.size} samples, last h {session.h[i, j]:.4f} m, analytic "
          f"{d:.4f} m")
    assert session.h[i, j] == pytest.approx(d, abs=0.05)         # h: the analytic distance
    assert math.isfinite(session.k_f)
