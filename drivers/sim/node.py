"""The simulator as a bus node (``lfh run sim``).

Wire format
-----------
Subscribes ``cmd_vel`` (the operator's command, or the haptic loop's stop
command); publishes ``state`` every simulator step (``1/dt``, 100 Hz for the
analytic simulator), ``constraints`` at ``constraints_hz`` and, when the
simulator renders, ``image/<name>`` for each image of ``render()``
(``depth`` as ``32FC1`` [m], ``labels`` as ``mono8``/``16UC1``, ``rgb`` as
``rgb8``) at ``camera_hz``, with, for a simulator that has a camera pose
(MuJoCo), ``pose/<camera>`` (``fpv``): the optical camera-to-world pose
stamped like the images. Publishes ``status/sim``.

The MuJoCo FPV simulator (``mujoco-fpv``) computes no rows here: it
publishes depth, ``instances`` (label = obstacle index) and the camera
pose, and the FPV node (``lfh run fpv``, an ``[fpv]`` table such as
:meth:`drivers.sim.mujoco_sim.MujocoDroneSim.fpv_node_table` gives) turns
them into ``constraints``; ``constraints_hz`` does not apply to it.

A failing camera does not make the drone's state stale: the state is
published every step whatever happens to the rows and the images; a failure
of ``constraints()`` is counted as ``fault/constraints`` (those rows are not
published, so the haptic loop's stale-constraints watchdog sees it) and a
failure of ``render()`` as ``fault/camera``. Only a failing ``step()`` counts
as ``fault/periodic``. The simulator is built and reset in the thread that
starts the node and stepped and rendered in the node's thread, so a rendering
simulator must render from any thread (:class:`drivers.sim.render.CameraRenderer` does).

Like a drone driver, the node executes the last command; with no command for
``cmd_timeout_s`` it commands zero velocity (hover) and says so on its
status. Any simulator with the ``drivers/sim/base.py`` interface (``dt``,
``reset``, ``step``, ``constraints``, ``render``) plugs in; the default is
:class:`drivers.sim.synthetic.SyntheticSim`.
"""

from __future__ import annotations

import math
import threading
import time
from dataclasses import dataclass
from typing import Any

import numpy as np

from bridge import messages as M
from bridge.config import BusSettings
from bridge.keys import Keys
from bridge.nodes.base import Node, RateMeter
from drivers.frames import matrix_to_quat_xyzw
from lfh_casadi.checks import require_positive
from lfh_casadi.errors import ValidationError


@dataclass(frozen=True)
class SimSettings:
    """Settings of the simulator node (the ``[sim]`` table of a rig file)."""

    #: which simulator: "synthetic" (analytic, fast), "mujoco-fpv" or "mujoco-sdf"
    simulator: str = "synthetic"
    #: world seed of the analytic simulator and reset seed (the stylus flies the same world)
    seed: int = 0
    #: constraint publication rate [Hz]
    constraints_hz: float = 30.0
    #: camera rate [Hz] (0: no images)
    camera_hz: float = 30.0
    #: no cmd_vel for this long -> hover (zero velocity command) [s]
    cmd_timeout_s: float = 0.2
    #: real-time factor (1: wall-clock time)
    speed: float = 1.0
    #: world frame of state and constraints
    frame_id: str = "world"

    def __post_init__(self) -> None:
        require_positive(self, "constraints_hz", "camera_hz", allow_zero=True)
        require_positive(self, "cmd_timeout_s", "speed")
        if self.simulator not in SIMULATORS:
            raise ValidationError("simulator", f"expected one of {SIMULATORS}, "
                                               f"got {self.simulator!r}")

    @classmethod
    def from_mapping(cls, table: dict[str, Any]) -> SimSettings:
        """Read the settings from a TOML table; unknown keys raise naming them."""
        from bridge.nodes.haptic import _from_mapping

        return _from_mapping(cls, table, "sim")


#: Simulators a rig can name.
SIMULATORS = ("synthetic", "mujoco-fpv", "mujoco-sdf")


def make_simulator(settings: SimSettings) -> Any:
    """Build the simulator of ``settings.simulator`` (MuJoCo imported only when named)."""
    if settings.simulator == "synthetic":
        from drivers.sim.synthetic import SyntheticSim

        return SyntheticSim(seed=settings.seed)
    from drivers.sim.mujoco_sim import MujocoDroneSim
    from drivers.sim.world import default_world

    source = settings.simulator.split("-", 1)[1]
    return MujocoDroneSim(default_world(), source=source, detect=source != "fpv")


def simulator_waypoints(settings: SimSettings) -> np.ndarray:
    """Return the waypoint loop of the simulator's world (what the scripted stylus flies)."""
    if settings.simulator == "synthetic":
        from lfh_casadi.scripted.synthetic import make_world

        return make_world(settings.seed).waypoints
    from drivers.sim.world import default_world

    return np.asarray(default_world().waypoints, dtype=float)


_IMAGE_ENCODING = {"depth": "32FC1", "rgb": "rgb8"}


def image_message(name: str, pixels: np.ndarray, stamp_ns: int) -> M.Image:
    """Return the :class:`~bridge.messages.Image` of one rendered image."""
    arr = np.asarray(pixels)
    if name in _IMAGE_ENCODING:
        enc = _IMAGE_ENCODING[name]
    elif arr.dtype == np.uint8:
        enc = "mono8" if arr.ndim == 2 else "rgb8"
    elif arr.dtype in (np.uint16, np.int16, np.int32, np.int64):
        enc = "16UC1"
    else:
        enc = "32FC1"
    return M.Image.from_array(arr, enc, stamp_ns, frame_id=f"camera_{name}")


class SimNode(Node):
    """The simulator node (see the module docstring).

    Parameters
    ----------
    keys
        The robot's keys.
    sim
        A simulator with the DroneSim interface.
    settings
        Rates and timeouts.
    bus
        Session settings.
    """

    def __init__(self, keys: Keys, sim: Any, settings: SimSettings = SimSettings(),
                 bus: BusSettings | None = None, status_period_s: float = 1.0) -> None:
        super().__init__("sim", keys, bus, period_s=float(sim.dt) / settings.speed,
                         status_period_s=status_period_s)
        self.sim = sim
        self.settings = settings
        self._lock = threading.Lock()
        self._cmd = np.zeros(3)
        self._cmd_rx = -math.inf
        self._hovering = True
        self.rates = {k: RateMeter() for k in ("step", "cmd_vel", "constraints", "images")}
        self._next_tick = 0.0
        self._next_cons = 0.0
        self._next_cam = 0.0
        self.last_state: Any = None
        #: whether the simulator's own rows are published (not for the MuJoCo FPV camera)
        self.publishes_rows = bool(getattr(sim, "computes_rows", True))

    def _declare(self, session: Any) -> None:
        k = self.keys
        self._state_pub = session.declare_publisher(k.state.key, express=True)
        self._cons_pub = session.declare_publisher(k.constraints.key, express=True)
        self._image_pubs: dict[str, Any] = {}
        camera = getattr(self.sim, "camera_name", None)
        self._pose_pub = None if camera is None else session.declare_publisher(
            k.pose(camera).key)
        self.subscribe(k.cmd_vel.key, self._on_cmd, "cmd_vel")
        self.last_state = self.sim.reset(self.settings.seed)

    def _on_cmd(self, sample: Any) -> None:
        msg = self.decoder.decode(sample.key_expr, sample.payload)
        if msg is None:
            return
        with self._lock:
            self._cmd, self._cmd_rx = msg.vel_m_s, time.monotonic()
            self.rates["cmd_vel"].tick()

    def _next_delay(self, now: float) -> float:
        return self._next_tick - now

    def _periodic(self, now: float) -> None:
        s = self.settings
        if self._next_tick == 0.0:
            self._next_tick = now
        if now < self._next_tick:
            return
        self._next_tick += self.period_s
        if self._next_tick < now - 0.5:  # far behind (suspended?): do not run a burst
            self._next_tick = now + self.period_s
            self.counters.add("overrun")
        with self._lock:
            hover = now - self._cmd_rx > s.cmd_timeout_s
            cmd = np.zeros(3) if hover else self._cmd
            if hover and not self._hovering:
                self.fault("watchdog/cmd_timeout", "no cmd_vel: hovering")
            self._hovering = hover
        st = self.sim.step(cmd)
        self.last_state = st
        t_ns = time.time_ns()
        self.rates["step"].tick()
        self._state_pub.put(M.encode(M.State(st.x_p, st.x_v, matrix_to_quat_xyzw(st.R_wb),
                                             stamp_ns=t_ns, frame_id=s.frame_id)))
        if self.publishes_rows and s.constraints_hz > 0 and now >= self._next_cons:
            self._next_cons = max(self._next_cons + 1.0 / s.constraints_hz, now - 0.1)
            self._publish_constraints(t_ns)
        if s.camera_hz > 0 and now >= self._next_cam:
            self._next_cam = max(self._next_cam + 1.0 / s.camera_hz, now - 0.1)
            self._publish_images(t_ns)

    def _publish_constraints(self, t_ns: int) -> None:
        try:
            rows = self.sim.constraints()
        except Exception:  # noqa: BLE001 - the state keeps flowing; the rows go stale, visibly
            self.fault("fault/constraints", "no rows published", exc_info=True)
            return
        self._cons_pub.put(M.encode(M.ConstraintArray(rows, t_ns, self.settings.frame_id)))
        self.rates["constraints"].tick()

    def _publish_images(self, t_ns: int) -> None:
        try:
            images = self.sim.render() or {}
        except Exception:  # noqa: BLE001 - a failing camera must not stop state and rows
            self.fault("fault/camera", "no images published", exc_info=True)
            return
        if images and self._pose_pub is not None:  # the pose the images were rendered from
            pose = self.sim.camera_pose()
            quat = matrix_to_quat_xyzw(pose.rotation)
            self._pose_pub.put(M.encode(M.Pose(pose.translation, quat, t_ns,
                                               self.settings.frame_id)))
        for name, pixels in images.items():
            pub = self._image_pubs.get(name)
            if pub is None:
                pub = self.session.declare_publisher(self.keys.image(name).key)
                self._image_pubs[name] = pub
            pub.put(M.encode(image_message(name, pixels, t_ns)))
            self.rates["images"].tick()

    def health(self) -> tuple[dict[str, float], int, str]:
        """Rates and whether the drone hovers for lack of commands."""
        rates = {k: r.rate() for k, r in self.rates.items()}
        if self._hovering:
            return rates, M.WATCHDOG_WARN, "no cmd_vel: hovering"
        return rates, M.WATCHDOG_OK, f"t = {getattr(self.last_state, 't', 0.0):.1f} s"
