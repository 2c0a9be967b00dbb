"""The MuJoCo simulator as a bus node on 127.0.0.1: camera frames, state and rows, no faults.

The node is built like ``lfh up`` builds it (the bundled rig with
``simulator = "mujoco-fpv"``, :func:`lfh_casadi.cli.run.build_node`) and
started from the test's thread, so the simulator is built and reset (and
renders its first frame) in one thread and steps and renders in the node's
own thread: the rig's situation that once left every frame failing with
``EGL_BAD_ACCESS``.  A separate Zenoh session receives what the node
publishes; the rig's FPV node (``lfh run fpv``, its ``[fpv]`` table from
``MujocoDroneSim.fpv_node_table``) turns the frames into rows.
"""

from __future__ import annotations

import dataclasses
import threading
import time
from typing import Any

import numpy as np
import pytest

from drivers.sim import render as render_mod

pytest.importorskip("zenoh")
pytest.importorskip("rosbags")
render_mod.use_egl()    # before mujoco is first imported, as the simulator does
pytest.importorskip("mujoco")
if render_mod.missing_egl_packages():
    pytest.skip(f"EGL rendering needs {render_mod.missing_egl_packages()}",
                allow_module_level=True)

from bridge import decoding as D  # noqa: E402
from bridge import messages as M  # noqa: E402
from bridge.config import BusSettings, open_session  # noqa: E402
from bridge.keys import Keys  # noqa: E402
from bridge.nodes.fpv_constraints import (  # noqa: E402
    FpvConstraintNode,
    FpvNodeSettings,
    camera_pose,
)
from drivers.sim.node import SimNode, SimSettings  # noqa: E402
from drivers.sim.synthetic import SyntheticSim  # noqa: E402
from drivers.sim.world import CameraSpec  # noqa: E402
from lfh_casadi.cli.rig import load_rig, sim_rig_path  # noqa: E402
from lfh_casadi.cli.run import build_node  # noqa: E402
from lfh_casadi.constraints.fpv import FpvConstraintSource  # noqa: E402
from lfh_casadi.errors import ValidationError  # noqa: E402
from tests.support.net import free_tcp_port as free_port  # noqa: E402

ROBOT = "framestest"
IMAGES = ("rgb", "depth", "labels", "instances")


def steps_run(node: SimNode) -> int:
    """Count the steps the node's simulator has run (state published or not)."""
    return round(node.sim.state().t / node.sim.dt)


class CountingPublisher:
    """Wraps a node's Zenoh publisher and counts its puts (what the node sent, not what arrived)."""

    def __init__(self, pub: Any) -> None:
        self.pub, self.puts = pub, 0

    def put(self, *args: Any, **kwargs: Any) -> None:
        self.puts += 1
        self.pub.put(*args, **kwargs)

    def __getattr__(self, name: str) -> Any:
        return getattr(self.pub, name)


class Listener:
    """A Zenoh session on the node's endpoint keeping what arrives under ``lfh/<robot>/``.

    ``steps_at_first_state`` is the node's :func:`steps_run` when the first state arrived.
    """

    def __init__(self, endpoint: str, node: SimNode) -> None:
        keys = node.keys
        self.endpoint, self.keys, self.node = endpoint, keys, node
        self.steps_at_first_state: int | None = None
        self.lock = threading.Lock()
        self.t_state: list[float] = []
        self.constraints: list[M.ConstraintArray] = []
        self.images: dict[str, list[M.Image]] = {}
        self.status: list[M.Status] = []
        self.poses: list[M.Pose] = []
        self.errors: list[str] = []
        self.decoder = D.Decoder(keys)

    def __enter__(self) -> Listener:
        self._cm = open_session(BusSettings(connect=[self.endpoint]))
        self.session = self._cm.__enter__()
        self.sub = self.session.declare_subscriber(f"{self.keys.prefix}/**", self._on)
        return self

    def __exit__(self, *exc: object) -> None:
        self.sub.undeclare()
        self._cm.__exit__(None, None, None)

    def _on(self, sample: Any) -> None:
        key = str(sample.key_expr)
        try:
            msg = self.decoder.decode(key, sample.payload)
        except Exception as exc:  # noqa: BLE001 - reported by the test
            msg = None
            self.errors.append(f"{key}: {exc}")
        with self.lock:
            if isinstance(msg, M.State):
                if self.steps_at_first_state is None:
                    self.steps_at_first_state = steps_run(self.node)
                self.t_state.append(time.monotonic())
            elif isinstance(msg, M.ConstraintArray):
                self.constraints.append(msg)
            elif isinstance(msg, M.Image):
                self.images.setdefault(key.rsplit("/", 1)[1], []).append(msg)
            elif isinstance(msg, M.Pose):
                self.poses.append(msg)
            elif isinstance(msg, M.Status) and msg.node == "sim":
                self.status.append(msg)
            elif msg is None:
                self.errors.append(f"{key}: not decoded")

    def count(self, name: str) -> int:
        with self.lock:
            return len(self.images.get(name, ()))


def run_node(node: SimNode, listener: Listener, frames: int, timeout_s: float,
             states: int = 0, others: tuple[Any, ...] = ()) -> None:
    """Run ``node`` until ``listener`` has ``frames`` rgb frames and ``states`` states (bounded).

    Then stop it and wait for its last status. (On a slow software renderer a
    frame can take longer than the camera period, so frames alone may arrive
    with as few states.)
    """
    node.start()
    # the states the node puts from here on, against the steps it runs
    node._state_pub = listener.state_puts = CountingPublisher(node._state_pub)
    listener.steps_at_counting = steps_run(node)
    try:
        for other in others:
            other.start()
        with listener:
            t_end = time.monotonic() + timeout_s
            while ((listener.count("rgb") < frames or len(listener.t_state) < states)
                   and time.monotonic() < t_end):
                time.sleep(0.05)
            t_stop_ns = time.time_ns()
            for other in others:
                other.stop()
            node.stop()                     # publishes a last status
            t_end = time.monotonic() + 2.0
            while time.monotonic() < t_end and not (
                    listener.status and listener.status[-1].stamp_ns >= t_stop_ns):
                time.sleep(0.05)
    finally:
        node.stop()


@pytest.fixture(scope="module")
def mujoco_run():
    """Run the rig's sim node (MuJoCo FPV) until 20 rgb frames and 60 states arrive (20 s max)."""
    rig = load_rig(sim_rig_path())
    rig = dataclasses.replace(rig, robot=ROBOT,
                              sim=dataclasses.replace(rig.sim, simulator="mujoco-fpv"))
    ep = f"tcp/127.0.0.1:{free_port()}"
    node = build_node("sim", rig, BusSettings(listen=[ep]))
    node.status_period_s = 0.5
    fpv = FpvConstraintNode(node.keys, FpvNodeSettings.from_mapping(node.sim.fpv_node_table()),
                            rig.gains.group_names, BusSettings(connect=[ep]))
    listener = Listener(ep, node)
    run_node(node, listener, frames=20, timeout_s=20.0, states=60, others=(fpv,))
    return {"node": node, "listener": listener, "fpv": fpv}


@pytest.mark.timeout(60)
def test_the_mujoco_sim_node_publishes_camera_frames_of_the_camera_size(mujoco_run) -> None:
    lst, node = mujoco_run["listener"], mujoco_run["node"]
    assert lst.count("rgb") >= 20, (lst.images.keys(), node.counters.snapshot())
    cam = CameraSpec()
    for name in IMAGES:
        frames = lst.images.get(name, [])
        assert len(frames) >= 10, (name, len(frames))
        assert {(f.height, f.width) for f in frames} == {(cam.height, cam.width)}, name
    rgb = lst.images["rgb"][-1]
    assert rgb.encoding == "rgb8"
    pixels = rgb.to_array()
    assert pixels.shape == (cam.height, cam.width, 3)
    assert np.ptp(pixels.reshape(-1, 3), axis=0).max() > 20          # an image, not a blank
    depth = lst.images["depth"][-1]
    assert depth.encoding == "32FC1"
    d = depth.to_array()
    assert np.all(np.isfinite(d)) and d.max() > 0 and np.ptp(d) > 0.1   # [m], something seen


@pytest.mark.timeout(60)
def test_the_mujoco_sim_node_keeps_publishing_state_and_constraints(mujoco_run) -> None:
    lst = mujoco_run["listener"]
    n_state = len(lst.t_state)
    assert n_state > 20 and lst.steps_at_first_state is not None, n_state
    # every step the simulator ran put its state (a failing camera once cost every 4th: the
    # frame rendered in step() raised before the state was put), counted at the publisher:
    # Zenoh's congestion control may drop a state behind a camera frame on a loaded machine
    ran = steps_run(mujoco_run["node"]) - lst.steps_at_counting
    assert lst.state_puts.puts >= ran - 1, (lst.state_puts.puts, ran)
    # and most of them arrived
    arrived = steps_run(mujoco_run["node"]) - lst.steps_at_first_state
    assert n_state - 1 >= 0.5 * arrived, (n_state, arrived)
    assert len(lst.constraints) >= 5                  # from the FPV node
    assert lst.errors == []


@pytest.mark.timeout(60)
def test_the_mujoco_sim_publishes_frames_and_camera_pose_and_the_fpv_node_makes_the_rows(
        mujoco_run) -> None:
    lst, node, fpv = mujoco_run["listener"], mujoco_run["node"], mujoco_run["fpv"]
    assert not node.publishes_rows and not node.sim.computes_rows
    with pytest.raises(ValidationError, match="lfh run fpv"):
        node.sim.constraints()
    # every frame comes with the camera pose of the same stamp, on pose/fpv
    pose_of = {p.stamp_ns: p for p in lst.poses}
    depth = {f.stamp_ns: f for f in lst.images["depth"]}
    inst = {f.stamp_ns: f for f in lst.images["instances"]}
    assert set(depth) <= set(pose_of) and len(depth) >= 10
    # the FPV node's rows (one per frame, stamped like it) equal the simulator's own
    # in-process source on the same images and pose
    source = FpvConstraintSource(node.sim.intrinsics, node.sim.fpv_settings())
    checked = unmatched = 0
    for msg in lst.constraints:
        st = msg.stamp_ns
        if not (st in depth and st in inst and st in pose_of):
            unmatched += 1   # a frame the fpv node got and this listener did not (yet)
            continue
        want = source.constraints(depth[st].to_array(), inst[st].to_array(),
                                  camera_pose(pose_of[st]))
        np.testing.assert_array_equal(msg.constraints.h, want.h)
        np.testing.assert_array_equal(msg.constraints.grad, want.grad)
        np.testing.assert_array_equal(msg.constraints.group, want.group)
        checked += want.m
    assert checked > 0                               # some obstacle was in view
    # rows are stamped like a frame: all but the odd one the listener missed match one
    assert unmatched <= max(1, len(lst.constraints) // 10), (unmatched, len(lst.constraints))
    assert fpv.counters.get("dropped/frame/garbage") == 0


@pytest.mark.timeout(60)
def test_the_mujoco_sim_node_reports_no_fault_in_its_status(mujoco_run) -> None:
    lst, node = mujoco_run["listener"], mujoco_run["node"]
    assert lst.status, "no status/sim received"
    counters = lst.status[-1].counters
    assert counters.get("fault/periodic", 0) == 0, counters
    assert {k: v for k, v in counters.items() if k.startswith("fault/") and v} == {}, counters
    assert node.counters.get("fault/periodic") == 0


class BrokenCameraSim(SyntheticSim):
    """The analytic simulator with a camera that always fails."""

    def render(self) -> dict[str, np.ndarray]:
        raise render_mod.RenderError("camera unplugged", threading.current_thread().name)


@pytest.mark.timeout(60)
def test_a_failing_camera_is_counted_and_state_and_rows_keep_flowing() -> None:
    keys = Keys(ROBOT + "broken")
    ep = f"tcp/127.0.0.1:{free_port()}"
    node = SimNode(keys, BrokenCameraSim(seed=0), SimSettings(), BusSettings(listen=[ep]),
                   status_period_s=0.5)
    listener = Listener(ep, node)
    node.start()
    try:
        with listener:
            t_end = time.monotonic() + 10
            while (len(listener.t_state) < 100 or len(listener.constraints) < 10) \
                    and time.monotonic() < t_end:
                time.sleep(0.05)
    finally:
        node.stop()
    assert len(listener.t_state) >= 100 and len(listener.constraints) >= 10
    assert listener.images == {}
    c = node.counters.snapshot()
    assert c.get("fault/camera", 0) > 0 and c.get("fault/periodic", 0) == 0, c


def test_the_bundled_mujoco_fpv_rig_runs_the_fpv_node_with_the_simulators_own_settings(
        mujoco_run) -> None:
    rig = load_rig(sim_rig_path().with_name("mujoco-fpv-rig.toml"))
    assert rig.sim.simulator == "mujoco-fpv" and "fpv" in rig.nodes
    assert rig.fpv == FpvNodeSettings.from_mapping(mujoco_run["node"].sim.fpv_node_table())
    assert rig.fpv.source_settings(rig.gains.group_names) == mujoco_run["node"].sim.fpv_settings()
