"""The paper's rig on 127.0.0.1, every device a peer speaking its real protocol.

* **OptiTrack**: the NatNet server peer streams two rigid bodies at 120 Hz,
  the Tello (wherever the Tello peer has flown) and a post (fixed);
* **Tello**: the SDK peer receives the driver's ``rc`` commands over UDP and
  integrates them; the driver runs ``--no-state`` (mocap is the state), and
  with ``video`` the video peer streams a real H.264 clip to the driver's
  video port (``--video``);
* **Touch**: ``lfh run touch`` (a process, as ``lfh up`` starts it) on the
  stand-in HD library, its stylus held 20 mm off the neutral point, so the
  operator asks for 0.3 m/s towards the post; the haptic loop runs as
  ``lfh run touch`` runs it;
* the nodes of ``tello-touch-optitrack.toml``: natnet, mocap-state, sdf and the
  Tello driver in this process, each its own Zenoh session, and ``lfh record``
  (a process, as ``lfh up`` starts it).

:class:`PaperRig` starts all of it (``with PaperRig(...) as rig:``) and keeps
what the bus carried, with receive times (``time.monotonic``), for the tests
to check; leaving the block stops everything and keeps the touch's log.
"""

from __future__ import annotations

import contextlib
import os
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from bridge import messages as M
from bridge.config import BusSettings, open_session
from bridge.keys import Keys
from bridge.nodes.mocap_state import MocapStateNode, MocapStateSettings
from bridge.nodes.sdf_constraints import SdfConstraintNode, SdfNodeSettings, load_world
from drivers.mocap.node import NatNetNode, NatNetSettings
from drivers.vehicles.tello_node import TelloNode, TelloSettings
from drivers.vehicles.tello_video import TelloVideoSettings
from tests.support.fake_hd import build_fake_hd
from tests.support.net import free_tcp_port, free_udp_port, wait_until
from tests.support.peers.natnet_server import Body, NatNetServer
from tests.support.peers.tello_peer import TelloPeer
from tests.support.peers.tello_video_peer import TelloVideoPeer

ROBOT = "e2e"
POST = np.array([1.6, 0.0, 0.8])       # world [m], the post's centre (sphere r = 0.3 m)
RADIUS = 0.3
D_SAFE = 0.2
GROUPS = ("person", "tree", "building")
TELLO_BODY, POST_BODY = 1, 2
# Timeouts: the shipped rig's are 3-6 periods of each source (mocap-state max_gap_s 0.05 s,
# stale_s 0.1 s); here every node shares one Python process on a shared 2-core machine,
# where a pose can wait 100 ms for the interpreter, so they are a few times longer.
STALE_S = 0.3                          # [haptic] stale_s of the rig file
MAX_GAP_S = 0.25                       # mocap-state: no pose for this long -> tracking lost
RAMP_S = 0.1                           # the haptic loop's ramp_s (its default)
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
stale_s = {stale_s}
device_timeout_s = 0.2
"""


def world_to_mocap(p: np.ndarray) -> tuple[float, float, float]:
    """Motive's y-up frame of a world (z up) point: the inverse of (x, -z, y)."""
    return (float(p[0]), float(p[2]), float(-p[1]))


def tello_world(peer: TelloPeer) -> np.ndarray:
    """The peer's position in the world (its takeoff frame is x forward, y right, z down)."""
    x, y, z = peer.pos_m
    return np.array([x, -y, -z])


def tello_world_at(peer: TelloPeer, t: float) -> np.ndarray:
    """The peer's position in the world at ``time.monotonic`` ``t``."""
    x, y, z = peer.pos_at(t)
    return np.array([x, -y, -z])


def tello_world_vel(peer: TelloPeer) -> np.ndarray:
    """The peer's true velocity in the world [m/s] (what it integrates from ``rc``)."""
    vx, vy, vz = peer.vel_m_s
    return np.array([vx, -vy, -vz])


@dataclass
class Stream:
    """Messages of one key with their receive times (``time.monotonic``)."""

    t: list[float] = field(default_factory=list)
    msgs: list[Any] = field(default_factory=list)

    def add(self, msg: Any) -> None:
        """Keep ``msg``, received now (``t`` last, so a reader never sees a time alone)."""
        self.msgs.append(msg)
        self.t.append(time.monotonic())

    def since(self, t0: float) -> list[Any]:
        """Messages received after ``t0``."""
        n = len(self.t)
        return [m for t, m in zip(self.t[:n], self.msgs[:n], strict=True) if t > t0]

    def __len__(self) -> int:
        return len(self.t)


class PaperRig:
    """The rig of the module docstring, started by ``with``.

    Parameters
    ----------
    folder
        Where the HD library, world and rig files and the recording (``flight``) go.
    video_units
        H.264 access units the video peer streams (``encode_clip``); None: no video.
    record
        Run the recorder (``folder / "flight"``).
    tello, video, mocap
        Changes of the Tello driver's, its video's and the mocap-state's settings.
    """

    def __init__(self, folder: Path, video_units: list[bytes] | None = None,
                 record: bool = True, tello: dict[str, Any] | None = None,
                 video: dict[str, Any] | None = None,
                 mocap: dict[str, Any] | None = None) -> None:
        self.folder = folder
        self.keys = Keys(ROBOT)
        self.out = folder / "flight" if record else None
        self.video_units = video_units
        self._tello_changes = tello or {}
        self._video_changes = video or {}
        self._mocap_changes = {"body": "tello", "max_gap_s": MAX_GAP_S, **(mocap or {})}
        #: ``force`` (Force), ``state`` (State), ``image`` (Image receive times only)
        self.forces, self.states, self.images = Stream(), Stream(), Stream()
        #: the peer's true world velocity at each NatNet frame's exposure (time.monotonic)
        self.truth: list[tuple[float, np.ndarray]] = []
        #: time.time() - time.monotonic() on this host (state stamps are wall clock)
        self.wall_minus_monotonic_s = time.time() - time.monotonic()
        #: ``status/<node>`` by node name
        self.status: dict[str, Stream] = {n: Stream() for n in ("mocap-state", "tello", "recorder")}
        self.log = ""
        #: ``lfh record``'s output (once stopped)
        self.record_log = ""
        self.recorder: subprocess.Popen[str] | None = None
        self._stack = contextlib.ExitStack()

    # ------------------------------------------------------------------ start

    def __enter__(self) -> PaperRig:
        try:
            self._start()
        except BaseException:
            self._stack.close()
            raise
        return self

    def __exit__(self, *exc: object) -> None:
        self._stack.close()

    def _start(self) -> None:
        tmp, keys = self.folder, self.keys
        hd = build_fake_hd(tmp)
        (tmp / "world.toml").write_text(WORLD)
        port = free_tcp_port()
        self.endpoint = f"tcp/127.0.0.1:{port}"
        rig = tmp / "rig.toml"
        rig.write_text(RIG.format(robot=ROBOT, endpoint=self.endpoint, stale_s=STALE_S))
        listen, connect = BusSettings(listen=port), BusSettings(connect=(self.endpoint,))

        self.natnet = NatNetServer([Body(TELLO_BODY, "tello", world_to_mocap(np.zeros(3))),
                                    Body(POST_BODY, "post", world_to_mocap(POST))],
                                   data_port=free_udp_port(), rate_hz=120.0)
        self.tello = TelloPeer(state_port=free_udp_port())
        self._stack.enter_context(self.natnet)
        self._stack.enter_context(self.tello)
        video = None
        self.video_peer: TelloVideoPeer | None = None
        if self.video_units is not None:
            vport = free_udp_port()
            video = TelloVideoSettings(address=("127.0.0.1", vport), **self._video_changes)
            self.video_peer = self._stack.enter_context(TelloVideoPeer(self.video_units, vport))
        bus = self._stack.enter_context(open_session(listen))
        bus.declare_subscriber(keys.force.key, lambda s: self.forces.add(
            M.decode(keys.force.ros_type, s.payload.to_bytes())))
        bus.declare_subscriber(keys.state.key, self._on_state)
        bus.declare_subscriber(keys.image("rgb").key, lambda s: self.images.add(None))
        for name, stream in self.status.items():
            bus.declare_subscriber(keys.status(name).key, lambda s, st=stream: st.add(
                M.decode_status(s.payload.to_bytes())))
        # Motive sees the Tello where the peer has flown it, at each frame's exposure
        self.natnet.follow(TELLO_BODY, self._exposed)

        world = load_world(tmp / "world.toml", GROUPS)
        self.tello_node = TelloNode(keys, TelloSettings(
            remote=self.tello.address, local=("127.0.0.1", 0),
            state=("127.0.0.1", self.tello.state_port), takeoff=True, full_scale_m_s=1.0,
            publish_state=False, video=video, **self._tello_changes), connect,
            status_period_s=0.2)
        self.mocap_node = MocapStateNode(keys, MocapStateSettings.from_mapping(
            self._mocap_changes), connect)
        # the recorder first (and stopped last): it records everything the others publish;
        # a process of its own, as lfh up runs it (it writes 1 kHz samples and the video)
        if self.out is not None:
            self.recorder = subprocess.Popen(
                [sys.executable, "-m", "lfh_casadi.cli.main", "record", str(self.out),
                 "--robot", ROBOT, "--rig", str(rig), "--connect", self.endpoint],
                stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
            self._stack.callback(self._stop_recorder)
            assert wait_until(lambda: len(self.status["recorder"]) > 0
                              or self.recorder.poll() is not None, 30.0, 0.05), \
                "lfh record sent no status"
            assert self.recorder.poll() is None, self._stop_recorder()
        self.nodes: list[Any] = [
            NatNetNode(keys, NatNetSettings(server=("127.0.0.1", self.natnet.port),
                                            data_port=self.natnet.data_port,
                                            body_names={TELLO_BODY: "tello",
                                                        POST_BODY: "post"}), connect),
            self.mocap_node,
            SdfConstraintNode(keys, world, SdfNodeSettings(world="world.toml", rate_hz=50.0,
                                                           d_safe=D_SAFE,
                                                           activation_distance=1.5,
                                                           state_stale_s=STALE_S), connect),
            self.tello_node,
        ]
        for node in self.nodes:
            node.start()
            self._stack.callback(node.stop)
        # the stylus rests at the device's origin, 20 mm before the neutral point on the
        # device's z: with the axis map world x <- -z that is 15 mm past the dead band,
        # 0.3 m/s towards the post (+x)
        env = {**os.environ, "LFH_HD_LIB": str(hd)}
        self.touch = subprocess.Popen(
            [sys.executable, "-m", "lfh_casadi.cli.run", "touch", "--robot", ROBOT,
             "--rig", str(rig), "--connect", self.endpoint, "--neutral", "0,0,20",
             "--max-force", "3.0"],
            env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        self._stack.callback(self._stop_touch)
        self.t_touch = time.monotonic()

    def _exposed(self, t: float) -> tuple[float, float, float]:
        """The Tello's position in Motive's frame at exposure ``t``; keeps the true velocity."""
        self.truth.append((t, tello_world_vel(self.tello)))
        return world_to_mocap(tello_world_at(self.tello, t))

    def truth_vel_at(self, stamp_ns: np.ndarray) -> np.ndarray:
        """The peer's true world velocity at wall-clock stamps (the last frame's before each)."""
        n = len(self.truth)
        t = np.array([x[0] for x in self.truth[:n]])
        v = np.array([x[1] for x in self.truth[:n]])
        k = np.searchsorted(t, np.asarray(stamp_ns) * 1e-9 - self.wall_minus_monotonic_s)
        return v[np.clip(k - 1, 0, n - 1)]

    def _on_state(self, sample: Any) -> None:
        self.states.add(M.decode_state(sample.payload.to_bytes()))

    def _stop_recorder(self) -> str:
        proc = self.recorder
        if proc is not None and proc.returncode is None:
            proc.terminate()
            try:
                self.record_log = proc.communicate(timeout=20)[0]
            except subprocess.TimeoutExpired:
                proc.kill()
                self.record_log = proc.communicate()[0]
        return self.record_log

    def _stop_touch(self) -> None:
        if self.touch.returncode is not None:
            return
        self.touch.terminate()
        try:
            self.log = self.touch.communicate(timeout=10)[0]
        except subprocess.TimeoutExpired:
            self.touch.kill()
            self.log = self.touch.communicate()[0]

    # ------------------------------------------------------------------ flying

    def describe(self) -> tuple[Any, ...]:
        """What a failed wait shows: touch's exit code, node statuses, the drone, counts."""
        return (self.touch.poll(), [n.status().message for n in self.nodes],
                tello_world(self.tello), len(self.states), len(self.forces))

    def fly_until_near(self, margin_m: float = 0.25, timeout_s: float = 45.0) -> None:
        """Wait until the mocap state is ``margin_m`` from the post's surface."""
        def near() -> bool:
            return bool(self.states.msgs) and float(
                np.linalg.norm(self.states.msgs[-1].pos_m - POST)) < RADIUS + margin_m

        assert wait_until(near, timeout_s=timeout_s, period_s=0.05), self.describe()

    def stop_touch(self) -> str:
        """Stop ``lfh run touch`` now; return its log."""
        self._stop_touch()
        return self.log
