"""An AirSim-family simulator as a bus node (``lfh run airsim``).

Wire format
-----------
Bus side: subscribes ``lfh/<robot>/cmd_vel`` (world frame); publishes
``lfh/<robot>/state`` (``State``, at ``state_hz``), ``image/depth``
(``32FC1``, DepthPerspective [m]) and ``image/labels`` (``16UC1``, labels
from the segmentation colours) at ``camera_hz`` with ``pose/<pose_name>``
(``Pose``, default ``pose/fpv``: the optical camera-to-world pose AirSim
returned with those images, stamped like them), and ``status/airsim``.
The driver computes no constraint rows: the FPV node (``lfh run fpv``,
:mod:`bridge.nodes.fpv_constraints`) makes them from these three keys; its
``[fpv]`` table needs ``depth_convention = "perspective"`` and ``hfov_deg``
equal to ``fov_deg``. Simulator side: msgpack-rpc
(:mod:`drivers.vehicles.airsim`): ``getMultirotorState``, ``simGetImages``
(DepthPerspective as float + Segmentation uncompressed),
``moveByVelocity``, ``enableApiControl``, ``armDisarm``, ``ping``.

Address form
------------
``--airsim HOST:PORT`` (default ``127.0.0.1:41451``), ``--vehicle NAME``
(default the first), ``--camera NAME`` (default ``"0"``), plus the bus flags.

Two connections, each with its own thread: the node's thread does commands
and state on one (an :class:`AirSimVehicle` under the generic vehicle node,
:mod:`drivers.vehicles.node`); a camera thread fetches and publishes images
on the other, so a slow image never delays a command.

Frames
------
World = AirSim's NED turned z up (x north, y west, z up; see
:mod:`drivers.vehicles.airsim`). The published camera pose is the one AirSim
returns with the images (``R_WC = C R_ned_cam R_FRD_FROM_OPTICAL``); the
camera's horizontal field of view is ``fov_deg`` (AirSim's default 90°).
Segmentation colour ``(r, g, b)`` -> label comes from ``segmentation_colors``
(AirSim's palette colour of each object id); label -> group is the FPV
node's ``label_groups``.

Failsafes
---------
* **commands stop**: no ``cmd_vel`` for ``cmd_timeout_s`` (default 0.25 s)
  -> ``moveByVelocity(0, 0, 0)`` (hold) at ``cmd_rate_hz``, counter
  ``watchdog/hold``, watchdog WARN ``"no cmd_vel: holding (zero velocity)..."``.
  Every command carries ``duration = cmd_duration_s`` (0.5 s), so even if
  this node dies the vehicle hovers after that long.
* **simulator gone** (closed, crashed, unreachable): calls fail with a
  bounded timeout; the status goes TRIPPED ``"no connection to AirSim at
  HOST:PORT: ..."``, no state or constraints are published (the haptic loop
  sees them go stale and ramps the force down), and the node reconnects
  every ``reconnect_s``. Stopping never waits longer than the RPC timeout.
  A failed call counts as ``fault/airsim_rpc`` (commands and state) or
  ``fault/airsim_images`` (camera); any other camera failure as
  ``fault/camera``.
* **exit**: a last hold command, then the connections close.

Status: rates ``cmd_vel_hz``, ``commands_hz``, ``state_hz``, ``frames_hz``;
counters ``airsim/connects`` and ``airsim/connect_failed``.
"""

from __future__ import annotations

import argparse
import logging
import math
import threading
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from bridge import messages as M
from bridge.config import BusSettings
from bridge.keys import Keys, _check_name
from bridge.nodes.base import RateMeter
from drivers.errors import DriverError
from drivers.frames import matrix_to_quat_xyzw
from drivers.node_cli import driver_parser, finish_parser, run_driver, server_address, to_stderr
from drivers.vehicles.airsim import (
    DEFAULT_PORT,
    DEPTH_PERSPECTIVE,
    SEGMENTATION,
    AirSimClient,
    ImageRequest,
    segmentation_labels,
)
from drivers.vehicles.base import Vehicle, VehicleState, VehicleTexts
from drivers.vehicles.node import VehicleNode, VehicleNodeSettings
from lfh_casadi.checks import require_positive
from lfh_casadi.errors import ValidationError

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class AirSimSettings:
    """Settings of the AirSim node."""

    #: simulator API server
    host: str = "127.0.0.1"
    port: int = DEFAULT_PORT
    #: vehicle name ("" = the first vehicle)
    vehicle_name: str = ""
    #: camera name ("0" = front centre)
    camera_name: str = "0"
    #: horizontal field of view of the camera [deg] (the FPV node's ``hfov_deg``)
    fov_deg: float = 90.0
    #: segmentation colour (r, g, b) -> label
    segmentation_colors: Mapping[tuple[int, int, int], int] = field(
        default_factory=lambda: {(255, 255, 255): 1})
    #: channel order of uncompressed segmentation images ("bgr" for AirSim)
    segmentation_channel_order: str = "bgr"
    #: state rate [Hz]
    state_hz: float = 50.0
    #: image rate [Hz] (0: no camera)
    camera_hz: float = 10.0
    #: the camera pose goes on ``pose/<pose_name>`` (the FPV node's ``camera``)
    pose_name: str = "fpv"
    #: command forwarding rate [Hz]
    cmd_rate_hz: float = 20.0
    #: no cmd_vel for this long -> hold (zero velocity) [s]
    cmd_timeout_s: float = 0.25
    #: duration of each moveByVelocity [s] (the vehicle's own failsafe)
    cmd_duration_s: float = 0.5
    #: RPC response timeout [s]
    rpc_timeout_s: float = 1.0
    #: reconnect period while disconnected [s]
    reconnect_s: float = 1.0
    #: no state for this long -> status tripped [s]
    state_timeout_s: float = 0.5
    #: enableApiControl + armDisarm on connect
    take_control: bool = True
    #: world frame of state, commands and constraints
    frame_id: str = "world"
    #: the timeout AirSim's ``land`` gets (sent only by a fault or a land on exit) [s]
    land_timeout_s: float = 20.0

    def __post_init__(self) -> None:
        require_positive(self, "fov_deg", "state_hz", "cmd_rate_hz", "cmd_timeout_s",
                         "cmd_duration_s", "rpc_timeout_s", "land_timeout_s", "reconnect_s",
                         "state_timeout_s")
        if not (isinstance(self.camera_hz, (int, float)) and 0 <= self.camera_hz < 1000):
            raise ValidationError("camera_hz", f"expected a rate >= 0, got {self.camera_hz!r}")
        if self.cmd_duration_s <= 1.0 / self.cmd_rate_hz:
            raise ValidationError("cmd_duration_s", f"must exceed the command period "
                                                    f"{1.0 / self.cmd_rate_hz:.3f} s, or the "
                                                    "vehicle hovers between commands")
        _check_name("pose_name", self.pose_name)
        if self.segmentation_channel_order not in ("bgr", "rgb"):
            raise ValidationError("segmentation_channel_order", "expected 'bgr' or 'rgb'")
        colors = {}
        for rgb, label in dict(self.segmentation_colors).items():
            rgb_t = tuple(int(c) for c in rgb)
            if len(rgb_t) != 3 or not all(0 <= c <= 255 for c in rgb_t) or \
                    isinstance(label, bool) or not isinstance(label, int) or \
                    not 0 <= label < 65536:
                raise ValidationError("segmentation_colors", f"expected (r, g, b) -> label "
                                                             f"in [0, 65535], got {rgb!r}: "
                                                             f"{label!r}")
            colors[rgb_t] = label
        object.__setattr__(self, "segmentation_colors", colors)


    def node_settings(self) -> VehicleNodeSettings:
        """Return the generic node's part of these settings."""
        return VehicleNodeSettings(cmd_timeout_s=self.cmd_timeout_s,
                                   command_rate_hz=self.cmd_rate_hz,
                                   period_s=min(0.01, 0.5 / self.cmd_rate_hz),
                                   frame_id=self.frame_id)


class AirSimVehicle(Vehicle):
    """An AirSim multirotor behind the vehicle interface, on one :class:`AirSimClient`.

    It has no thread of its own: :meth:`service` (on the node's thread)
    connects, reconnects every ``reconnect_s`` and polls the state at
    ``state_hz``. A failed call closes the connection (a reconnect follows).

    Parameters
    ----------
    settings
        Address, vehicle, rates and timeouts.
    """

    name = "airsim"
    texts = VehicleTexts(hold_word="hold", hold_text="holding (zero velocity)",
                         command_rate="commands", send_fault="fault/airsim_rpc")

    def __init__(self, settings: AirSimSettings = AirSimSettings()) -> None:
        super().__init__()
        self.settings = s = settings
        self.ctl = AirSimClient(s.host, s.port, s.vehicle_name, s.rpc_timeout_s)
        self._counts = {"connects": 0, "connect_failed": 0}
        self._next_connect = 0.0
        self._next_state = 0.0
        self._last_state = -math.inf
        self._error = "not connected yet"

    def connect(self) -> None:
        """Nothing yet: :meth:`service` connects (the node starts without a simulator)."""

    def close(self) -> None:
        """Close the connection."""
        self.ctl.close()

    def service(self, now: float) -> bool:
        """Connect when due, poll the state when due; whether the connection is up."""
        if not self._connect(now):
            return False
        s = self.settings
        if now >= self._next_state:
            self._next_state = max(self._next_state + 1.0 / s.state_hz, now)
            st = self._call(self.ctl.get_multirotor_state)
            self._last_state = time.monotonic()
            state = VehicleState(st.pos_m, st.vel_m_s, st.quat_xyzw, st.ang_vel_rad_s,
                                 self._last_state)
            self._emit(state)
        return True

    def _connect(self, now: float) -> bool:
        if self.ctl.connected:
            return True
        if now < self._next_connect:
            return False
        self._next_connect = now + self.settings.reconnect_s
        try:
            self.ctl.connect()
            if self.settings.take_control:
                self.ctl.enable_api_control(True)
                self.ctl.arm_disarm(True)
        except DriverError as exc:
            self.ctl.close()
            self._error = str(exc)
            self._counts["connect_failed"] += 1
            return False
        log.info("airsim: connected to %s", self.ctl.peer)
        self._counts["connects"] += 1
        self._error = ""
        return True

    def _call(self, fn: Any, *args: Any) -> Any:
        """Call ``fn``; on a :class:`DriverError` drop the connection (reconnect later), raise."""
        try:
            return fn(*args)
        except DriverError as exc:
            self._error = str(exc)
            self.ctl.close()
            self._next_connect = time.monotonic() + self.settings.reconnect_s
            raise

    def send_velocity(self, vel_world_m_s: np.ndarray, yaw_rate_rad_s: float,
                      stamp_ns: int) -> None:
        """``moveByVelocity`` for ``cmd_duration_s`` (the vehicle hovers after it)."""
        self._call(self.ctl.move_by_velocity, vel_world_m_s, self.settings.cmd_duration_s,
                   float(yaw_rate_rad_s))

    def hold(self) -> None:
        """``moveByVelocity(0, 0, 0)`` for ``cmd_duration_s``."""
        self._call(self.ctl.move_by_velocity, np.zeros(3), self.settings.cmd_duration_s)

    def land(self) -> bool:
        """Send AirSim's ``land`` (not waiting for the touchdown); whether it went out."""
        try:
            self.ctl.land(self.settings.land_timeout_s)
            return True
        except DriverError as exc:
            log.error("airsim: land failed: %s", exc)
            return False

    def link_problem(self, now: float) -> str | None:
        """Return why there is no connection or no recent state, or ``None``."""
        peer = self.ctl.peer
        if not self.ctl.connected:
            return f"no connection to AirSim at {peer}: {self._error}"
        age = now - self._last_state
        if age > self.settings.state_timeout_s:
            since = "ever" if math.isinf(age) else f"{age:.1f} s"
            return f"no state from AirSim at {peer} for {since}"
        return None

    def counts(self) -> Mapping[str, int]:
        """Return the connects and failed connects."""
        return dict(self._counts)


class AirSimNode(VehicleNode):
    """AirSim state, images and camera pose out; ``cmd_vel`` in (see the module docstring).

    Parameters
    ----------
    keys
        The robot's keys.
    settings
        Address, rates, camera and constraint settings, failsafe times.
    bus
        Bus session settings.
    name
        Node name (``status/<name>``).
    """

    def __init__(self, keys: Keys, settings: AirSimSettings = AirSimSettings(),
                 bus: BusSettings | None = None, name: str = "airsim") -> None:
        vehicle = AirSimVehicle(settings)
        self.settings, self.ctl, s = settings, vehicle.ctl, settings
        super().__init__(keys, vehicle, settings.node_settings(), bus, name=name)
        self.cam = AirSimClient(s.host, s.port, s.vehicle_name, s.rpc_timeout_s)
        self.rates["frames"] = RateMeter()
        self._cam_error: str | None = None
        self._cam_thread: threading.Thread | None = None
        self._cam_stop = threading.Event()
        self._pubs: dict[str, Any] = {}
        #: the stamp and size of the last frame published
        self.last_frame: tuple[int, int, int] | None = None

    # -------------------------------------------------------------- lifecycle

    def _declare(self, session: Any) -> None:
        super()._declare(session)
        k = self.keys
        self._pubs = {"pose": session.declare_publisher(k.pose(self.settings.pose_name).key),
                      "depth": session.declare_publisher(k.image("depth").key),
                      "labels": session.declare_publisher(k.image("labels").key)}
        if self.settings.camera_hz > 0:
            self._cam_stop.clear()
            self._cam_thread = threading.Thread(target=self._camera_main, name="lfh-airsim-cam",
                                                daemon=True)
            self._cam_thread.start()

    def _finish(self) -> None:
        self._cam_stop.set()
        if self._cam_thread is not None:
            self._cam_thread.join(self.settings.rpc_timeout_s + 1.0)
            self._cam_thread = None
        try:
            super()._finish()
        finally:
            self.cam.close()

    # -------------------------------------------------------------- camera

    def _requests(self) -> list[ImageRequest]:
        c = self.settings.camera_name
        return [ImageRequest(c, DEPTH_PERSPECTIVE, True, False),
                ImageRequest(c, SEGMENTATION, False, False)]

    def _camera_main(self) -> None:
        s = self.settings
        period = 1.0 / s.camera_hz
        next_t = time.monotonic()
        while not self._cam_stop.is_set():
            if not self.cam.connected:
                try:
                    self.cam.connect()
                    self._cam_error = None
                except DriverError as exc:
                    self._cam_error = str(exc)
                    self._cam_stop.wait(s.reconnect_s)
                    continue
            try:
                self._camera_step()
            except DriverError as exc:
                self._cam_error = str(exc)
                self.fault("fault/airsim_images", str(exc))
                if isinstance(exc, (ConnectionError, TimeoutError)):
                    self.cam.close()
            except Exception as exc:  # noqa: BLE001 - the camera thread must keep running
                self._cam_error = f"{type(exc).__name__}: {exc}"
                self.fault("fault/camera", str(exc), exc_info=True)
            next_t = max(next_t + period, time.monotonic())
            self._cam_stop.wait(max(0.0, next_t - time.monotonic()))

    def _camera_step(self) -> None:
        s = self.settings
        depth_r, seg_r = self.cam.sim_get_images(self._requests())
        if (depth_r.width, depth_r.height) != (seg_r.width, seg_r.height):
            raise ValidationError("images", f"depth {depth_r.width}x{depth_r.height} and "
                                            f"segmentation {seg_r.width}x{seg_r.height} differ")
        depth = depth_r.pixels
        labels = segmentation_labels(seg_r.pixels, s.segmentation_colors,
                                     s.segmentation_channel_order)
        pose = depth_r.camera_pose_world()
        stamp = time.time_ns()
        self._pubs["pose"].put(M.encode(M.Pose(pose.translation,
                                               matrix_to_quat_xyzw(pose.rotation), stamp,
                                               s.frame_id)))
        self._pubs["depth"].put(M.encode(M.Image.from_array(depth, "32FC1", stamp,
                                                            "camera_depth")))
        self._pubs["labels"].put(M.encode(M.Image.from_array(labels, "16UC1", stamp,
                                                             "camera_labels")))
        self.last_frame = (stamp, depth_r.width, depth_r.height)
        self._cam_error = None
        with self._lock:
            self.rates["frames"].tick()

    # -------------------------------------------------------------- health

    def _warning(self) -> str | None:
        if self._cam_error is not None and self.settings.camera_hz > 0:
            return f"camera: {self._cam_error}"
        return None

    def _detail(self) -> str:
        if self.last_frame is None:
            return "no camera frame yet"
        return f"camera frames {self.last_frame[1]}x{self.last_frame[2]}"


# ---------------------------------------------------------------- command line


def _color(text: str) -> tuple[tuple[int, int, int], int]:
    try:
        rgb, label = text.split("=")
        r, g, b = (int(v) for v in rgb.split(","))
        return (r, g, b), int(label)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(f"expected R,G,B=LABEL such as 153,108,6=1, "
                                         f"got {text!r}") from exc


def build_parser() -> argparse.ArgumentParser:
    """Build the ``lfh run airsim`` argument parser."""
    d = AirSimSettings()
    p = driver_parser("lfh run airsim", __doc__, "r1")
    p.add_argument("--airsim", type=server_address, default=(d.host, d.port), metavar="HOST:PORT",
                   help="simulator API server (default 127.0.0.1:41451)")
    p.add_argument("--vehicle", default="", help="vehicle name (default: the first)")
    p.add_argument("--camera", default="0", help="camera name (default 0)")
    p.add_argument("--fov", type=float, default=d.fov_deg, metavar="DEG",
                   help="camera horizontal FOV (default 90)")
    p.add_argument("--color", type=_color, action="append", default=[], metavar="R,G,B=LABEL",
                   help="segmentation colour -> label (repeatable; default 255,255,255=1)")
    p.add_argument("--pose-name", default=d.pose_name, metavar="NAME",
                   help="the camera pose goes on pose/NAME (default fpv, the fpv node's camera)")
    p.add_argument("--camera-hz", type=float, default=d.camera_hz, help="image rate (10)")
    p.add_argument("--state-hz", type=float, default=d.state_hz, help="state rate (50)")
    p.add_argument("--cmd-timeout", type=float, default=d.cmd_timeout_s, metavar="S",
                   help="hold after this long without cmd_vel (default 0.25)")
    return finish_parser(p)


def main(argv: Sequence[str] | None = None) -> int:
    """Run the AirSim driver until Ctrl-C / SIGTERM; 0 on a clean stop."""
    args = build_parser().parse_args(argv)
    return run_driver(args, _build_node, (DriverError, ValidationError, OSError),
                      to_stderr("lfh run airsim"))


def _build_node(args: argparse.Namespace, bus: BusSettings) -> AirSimNode:
    settings = AirSimSettings(args.airsim[0], args.airsim[1], args.vehicle, args.camera,
                              args.fov, dict(args.color) or {(255, 255, 255): 1},
                              state_hz=args.state_hz, camera_hz=args.camera_hz,
                              pose_name=args.pose_name, cmd_timeout_s=args.cmd_timeout)
    return AirSimNode(Keys(args.robot), settings, bus)


if __name__ == "__main__":
    raise SystemExit(main())
