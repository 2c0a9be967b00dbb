"""The Tello drone driver as a bus node (``lfh run tello``).

Wire format
-----------
Bus side: subscribes ``lfh/<robot>/cmd_vel`` (``VelocityCommand`` in the
world frame), publishes ``lfh/<robot>/state`` (``State``, at the Tello's
10 Hz) and ``lfh/<robot>/status/tello``. Vehicle side: the Tello SDK over
UDP (ASCII commands, ``rc a b c d`` at ``rc_rate_hz``, state packets), see
:mod:`drivers.vehicles.tello`.

Address form
------------
``--tello HOST:PORT`` (default ``192.168.10.1:8889``), ``--local HOST:PORT``
(our command socket, default ``0.0.0.0:0``), ``--state HOST:PORT`` (where the
state packets arrive, default ``0.0.0.0:8890``), plus the bus flags of
:func:`bridge.config.add_bus_arguments`.

Frames and units
----------------
World frame = the Tello's takeoff frame: x forward at yaw 0, y left, z up
(ENU-like, as on the rest of the bus). The command is rotated into the body
frame with the current heading and scaled so that ``full_scale_m_s`` is stick
100 (a faster command is scaled down as a vector, keeping its direction),
see :func:`drivers.vehicles.tello_wire.world_to_rc`. The published
position is dead-reckoned in x and y from the Tello's velocity (it drifts;
the Tello has no position sensor) and is the height ``h`` in z.

Failsafes
---------
The generic vehicle node (:mod:`drivers.vehicles.node`) runs them around a
:class:`TelloVehicle`:

* **commands stop**: no ``cmd_vel`` for ``cmd_timeout_s`` (receive time,
  default 0.25 s) → ``rc 0 0 0 0`` (hover) at the rc rate, counter
  ``watchdog/hover``, watchdog WARN ``"no cmd_vel: hovering; rc (0, 0, 0, 0)"``.
* **exit** (Ctrl-C, SIGTERM, :meth:`TelloNode.stop`) → hover, then
  ``land`` (bounded wait), then the sockets close.
* **fault** → land and stop forwarding (counter ``fault/land``): battery
  below ``min_battery_pct``, or ``rc`` sends failing ``max_send_faults``
  times in a row (each counted as ``fault/rc_send``).
* **Tello silent**: no state packet for ``state_timeout_s`` → watchdog
  TRIPPED with the message ``"no state from the Tello for X s"``, counter
  ``link/lost`` (once per loss); ``rc`` keeps going out (the operator's
  commands, or hover without them: the driver never blocks on the link), and
  the land on exit is bounded by ``land_timeout_s`` per attempt.

Status: rates ``cmd_vel_hz``, ``rc_hz``, ``state_hz``; the link's packet
counters as ``tello/<key>`` (:attr:`drivers.vehicles.tello.TelloClient.counts`).

Video
-----
With ``--video`` (``TelloSettings.video``, extra ``tello``: PyAV) the node
sends ``streamon``, decodes the H.264 stream arriving at ``--video-address``
(default ``0.0.0.0:11111``) and publishes each frame as ``Image`` ``rgb8`` on
``lfh/<robot>/image/<--video-camera>`` (default ``rgb``), rate ``video_hz``.
A lost stream is counted as ``fault/video_lost``, the status goes WARN and
``streamon`` is retried; flying goes on. See :mod:`drivers.vehicles.tello_video`.
"""

from __future__ import annotations

import argparse
import logging
import math
import threading
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from bridge.config import BusSettings
from bridge.keys import Keys
from drivers.errors import CommandRejected, DriverTimeout
from drivers.frames import euler_to_quat_xyzw
from drivers.node_cli import driver_parser, finish_parser, host_port, run_driver
from drivers.vehicles.base import Vehicle, VehicleState, VehicleTexts
from drivers.vehicles.node import VehicleNode, VehicleNodeSettings
from drivers.vehicles.tello import COMMAND_PORT, STATE_PORT, TELLO_IP, TelloClient
from drivers.vehicles.tello_video import VIDEO_PORT, TelloVideoFeed, TelloVideoSettings
from drivers.vehicles.tello_wire import TelloState, tello_to_world, world_to_rc
from lfh_casadi.checks import require_positive
from lfh_casadi.errors import ValidationError

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class TelloSettings:
    """Settings of the Tello driver (validated when built)."""

    #: the drone's command address (ip, port)
    remote: tuple[str, int] = (TELLO_IP, COMMAND_PORT)
    #: our command socket (ip, port); port 0 = any free one
    local: tuple[str, int] = ("0.0.0.0", 0)
    #: where state packets arrive (ip, port)
    state: tuple[str, int] = ("0.0.0.0", STATE_PORT)
    #: speed [m/s] that stick 100 gives (calibrate per drone and speed setting)
    full_scale_m_s: float = 1.0
    #: yaw rate [rad/s] that stick 100 gives
    full_scale_yaw_rad_s: float = math.radians(100.0)
    #: metres per second of one vgx/vgy/vgz unit (0.1 = dm/s)
    vel_unit_m_s: float = 0.1
    #: rate of rc commands [Hz]
    rc_rate_hz: float = 20.0
    #: no cmd_vel for this long -> hover [s]
    cmd_timeout_s: float = 0.25
    #: no state packet for this long -> watchdog tripped [s]
    state_timeout_s: float = 1.0
    #: wait for the reply to a plain command [s]
    reply_timeout_s: float = 1.0
    #: wait for the reply to takeoff / land [s]
    land_timeout_s: float = 8.0
    #: take off when the node starts
    takeoff: bool = False
    #: land on exit (also when the node did not take off itself)
    land_on_exit: bool = True
    #: land (fault) below this battery level [%]
    min_battery_pct: float = 10.0
    #: consecutive rc send failures that count as a fault
    max_send_faults: int = 5
    #: frame name of commands and state
    frame_id: str = "world"
    #: the video (streamon, decode, image/<camera>); None: no video
    video: TelloVideoSettings | None = None
    #: publish the Tello's own state on ``state`` (False where mocap is the state source)
    publish_state: bool = True

    def __post_init__(self) -> None:
        require_positive(self, "full_scale_m_s", "full_scale_yaw_rad_s", "vel_unit_m_s",
                         "rc_rate_hz", "cmd_timeout_s", "state_timeout_s", "reply_timeout_s",
                         "land_timeout_s")
        if not 0.0 <= self.min_battery_pct <= 100.0:
            raise ValidationError("min_battery_pct", f"expected 0..100, got {self.min_battery_pct}")
        if self.rc_rate_hz > 100:
            raise ValidationError("rc_rate_hz", f"expected <= 100 Hz (the Tello drops faster "
                                                f"rc), got {self.rc_rate_hz}")


    def node_settings(self) -> VehicleNodeSettings:
        """Return the generic node's part of these settings."""
        return VehicleNodeSettings(cmd_timeout_s=self.cmd_timeout_s,
                                   command_rate_hz=self.rc_rate_hz,
                                   land_on_exit=self.land_on_exit,
                                   min_battery_pct=self.min_battery_pct,
                                   max_send_faults=self.max_send_faults, frame_id=self.frame_id,
                                   publish_state=self.publish_state)


class TelloVehicle(Vehicle):
    """A Tello behind the vehicle interface, over one :class:`TelloClient`.

    Commands become ``rc`` sticks through the heading of the latest state
    (:func:`drivers.vehicles.tello_wire.world_to_rc`); states are dead-reckoned in
    x and y from the Tello's velocity, with the height ``h`` in z.

    Parameters
    ----------
    settings
        Addresses, scales and timeouts.
    """

    name = "tello"
    texts = VehicleTexts(hold_word="hover", hold_text="hovering", command_rate="rc",
                         send_fault="fault/rc_send")

    def __init__(self, settings: TelloSettings = TelloSettings()) -> None:
        super().__init__()
        self.settings = settings
        self.client = TelloClient(settings.remote, settings.local, settings.state,
                                  reply_timeout_s=settings.reply_timeout_s,
                                  motion_timeout_s=settings.land_timeout_s,
                                  on_state=self._on_tello_state)
        self._lock = threading.Lock()
        self._pos_m = np.zeros(3)
        self._last_state_t: float | None = None
        self._yaw_rad = 0.0
        #: the last rc sticks sent
        self.last_rc: tuple[int, int, int, int] = (0, 0, 0, 0)

    def connect(self) -> None:
        """Open the sockets, enter SDK mode (``command``), take off if asked."""
        self.client.open()
        try:
            self.client.connect()
            if self.settings.takeoff:
                self.client.takeoff()
        except BaseException:
            if self.client.flying or self.settings.takeoff:   # a takeoff may be under way
                self.client.safe_land()
            self.client.close()
            raise

    def close(self) -> None:
        """Close the sockets."""
        self.client.close()

    def send_velocity(self, vel_world_m_s: np.ndarray, yaw_rate_rad_s: float,
                      stamp_ns: int) -> None:
        """Send the ``rc`` sticks of a world-frame velocity (scaled, direction kept)."""
        s = self.settings
        with self._lock:
            yaw = self._yaw_rad
        rc = world_to_rc(vel_world_m_s, yaw_rate_rad_s, yaw, s.full_scale_m_s,
                         s.full_scale_yaw_rad_s)
        self.client.rc(*rc)
        self.last_rc = rc

    def hold(self) -> None:
        """Send ``rc 0 0 0 0`` (hover)."""
        self.client.hover()
        self.last_rc = (0, 0, 0, 0)

    def land(self) -> bool:
        """Hover, then ``land`` (bounded by ``land_timeout_s`` per attempt)."""
        return self.client.safe_land()

    @property
    def flying(self) -> bool:
        """Whether this client took off and has not landed."""
        return self.client.flying

    def link_problem(self, now: float) -> str | None:
        """Return ``"no state from the Tello for X s"`` after ``state_timeout_s`` of silence."""
        age = self.client.state_age_s(now)
        if age > self.settings.state_timeout_s:
            since = "ever" if math.isinf(age) else f"{age:.1f} s"
            return f"no state from the Tello for {since}"
        return None

    def counts(self) -> Mapping[str, int]:
        """Return the link's packet counters."""
        return dict(self.client.counts)

    def describe(self) -> str:
        """Return the last sticks, ``"rc (a, b, c, d)"``."""
        return f"rc {self.last_rc}"

    def _on_tello_state(self, state: TelloState, t: float) -> None:
        vel, yaw = tello_to_world(state, self.settings.vel_unit_m_s)
        with self._lock:
            if self._last_state_t is not None:
                dt = min(t - self._last_state_t, 0.5)  # a gap does not teleport the estimate
                self._pos_m[:2] += vel[:2] * dt
            self._last_state_t = t
            self._pos_m[2] = state.height_cm / 100.0
            self._yaw_rad = yaw
            r, p = math.radians(state.roll_deg), -math.radians(state.pitch_deg)
            st = VehicleState(self._pos_m.copy(), vel, euler_to_quat_xyzw(r, p, yaw), np.zeros(3),
                              t, state.battery_pct)
        self._emit(st)


class TelloNode(VehicleNode):
    """The ``lfh run tello`` node: a :class:`VehicleNode` around a :class:`TelloVehicle`.

    Built from the robot's ``keys``, the driver ``settings``, the ``bus``
    settings and the status period; ``client`` is the drone's
    :class:`~drivers.vehicles.tello.TelloClient` (see the module docstring).
    """

    def __init__(self, keys: Keys, settings: TelloSettings = TelloSettings(),
                 bus: BusSettings | None = None, status_period_s: float = 1.0) -> None:
        vehicle = TelloVehicle(settings)
        self.settings, self.client = settings, vehicle.client
        super().__init__(keys, vehicle, settings.node_settings(), bus, status_period_s)
        #: the video part (None without ``settings.video``)
        self.video = (TelloVideoFeed(self, self.client, settings.video)
                      if settings.video is not None else None)

    # -- video hooks (drivers.vehicles.tello_video); without video these do nothing more

    def _declare(self, session: Any) -> None:
        super()._declare(session)
        if self.video is not None:
            self.video.start(session)

    def _periodic(self, now: float) -> None:
        super()._periodic(now)
        if self.video is not None:
            self.video.watch(now)

    def _finish(self) -> None:
        try:
            if self.video is not None:
                self.video.stop()
        finally:
            super()._finish()

    def _warning(self) -> str | None:
        return self.video.problem(time.monotonic()) if self.video is not None else None


# ---------------------------------------------------------------- command line


def build_parser() -> argparse.ArgumentParser:
    """Build the ``lfh run tello`` argument parser."""
    d = TelloSettings()
    p = driver_parser("lfh run tello", __doc__, "tello")
    p.add_argument("--tello", type=host_port, default=d.remote, metavar="HOST:PORT",
                   help="the drone's command address (default 192.168.10.1:8889)")
    p.add_argument("--local", type=host_port, default=d.local, metavar="HOST:PORT",
                   help="our command socket (default 0.0.0.0:0, any free port)")
    p.add_argument("--state", type=host_port, default=d.state, metavar="HOST:PORT",
                   help="where state packets arrive (default 0.0.0.0:8890)")
    p.add_argument("--full-scale", type=float, default=d.full_scale_m_s, metavar="M_S",
                   help="speed [m/s] of stick 100 (default 1.0)")
    p.add_argument("--rc-rate", type=float, default=d.rc_rate_hz, metavar="HZ",
                   help="rc command rate (default 20)")
    p.add_argument("--cmd-timeout", type=float, default=d.cmd_timeout_s, metavar="S",
                   help="hover after this long without cmd_vel (default 0.25)")
    p.add_argument("--takeoff", action="store_true", help="take off when started")
    p.add_argument("--no-land", action="store_true",
                   help="do not send land on exit unless this node took off")
    v = TelloVideoSettings()
    p.add_argument("--video", action=argparse.BooleanOptionalAction, default=False,
                   help="streamon, decode the H.264 video (PyAV: extra 'tello') and publish it "
                        "as image/<camera> (default: no video)")
    p.add_argument("--video-address", type=host_port, default=v.address, metavar="HOST:PORT",
                   help=f"where the video datagrams arrive (default 0.0.0.0:{VIDEO_PORT})")
    p.add_argument("--video-camera", default=v.camera, metavar="NAME",
                   help="camera name of the frames, key image/NAME (default rgb)")
    p.add_argument("--video-scale", type=float, default=v.scale, metavar="S",
                   help="publish frames scaled by S in (0, 1] (default 1: 960x720)")
    p.add_argument("--no-state", action="store_true",
                   help="keep the Tello's own 10 Hz state off the bus (mocap-state provides it)")
    return finish_parser(p)


def main(argv: Sequence[str] | None = None) -> int:
    """Run the Tello driver until Ctrl-C / SIGTERM; 0 on a clean stop."""
    args = build_parser().parse_args(argv)
    # a bad setting raises here, outside run_driver's startup-error handling
    video = (TelloVideoSettings(address=args.video_address, camera=args.video_camera,
                                scale=args.video_scale) if args.video else None)
    settings = TelloSettings(remote=args.tello, local=args.local, state=args.state,
                             full_scale_m_s=args.full_scale, rc_rate_hz=args.rc_rate,
                             cmd_timeout_s=args.cmd_timeout, takeoff=args.takeoff,
                             land_on_exit=not args.no_land, video=video,
                             publish_state=not args.no_state)
    return run_driver(args, lambda a, bus: TelloNode(Keys(a.robot), settings, bus),
                      (DriverTimeout, CommandRejected, ValidationError, OSError),
                      lambda exc: log.error("tello: %s", exc))


if __name__ == "__main__":
    raise SystemExit(main())
