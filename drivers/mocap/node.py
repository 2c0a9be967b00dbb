"""The OptiTrack motion-capture driver as a bus node (``lfh run natnet``).

Wire format
-----------
Bus side: publishes ``lfh/<robot>/pose/<body>`` (``Pose`` in the world frame
``frame_id``, stamped with the frame's **mid-exposure time on this host's
wall clock**, see *Timestamps*) for every tracked rigid body of every frame,
and ``lfh/<robot>/status/mocap``. Mocap side: the NatNet 3.x / 4.x stream of
:mod:`drivers.mocap.natnet` (``NAT_CONNECT`` / ``NAT_SERVERINFO`` and
``NAT_MODELDEF`` on the command port, ``NAT_FRAMEOFDATA`` multicast or
unicast on the data port, keep-alives once a second in unicast).

Address form
------------
``--server HOST:PORT`` (Motive's command port, default ``127.0.0.1:1510``),
``--local-ip`` (our interface, default ``127.0.0.1``: unicast sockets bind
it, the multicast group is joined on it), ``--data-port`` (default 1511),
``--multicast [GROUP]`` / ``--unicast`` (default: as Motive's
``NAT_SERVERINFO`` says; Motive multicasts to ``239.255.42.99`` by
default), plus the bus flags.

Timestamps
----------
``Pose.stamp_ns`` = the frame's camera mid-exposure on the host's wall clock
(``time.time_ns`` scale): ``stamp_camera_mid_exposure / HighResClockFrequency
+ offset``, the offset between Motive's clock and ours being the lower
envelope of ``receive time − stamp_transmit / HighResClockFrequency`` over
the frames (:class:`drivers.mocap.natnet_wire.HostClock`). This takes out
Motive's own latency (exposure → transmit, reported by Motive in the same
frame) and the receiver's scheduling jitter; the smallest network transit
seen remains (tens of µs on a LAN). A server that sends no high-resolution
clock (``HighResClockFrequency`` 0 or zero stamps) gives the receive time.
The status shows the latest latency (receive − exposure) and its rate map
carries ``latency_ms``. Motive's ``timestamp`` [s] and 4.x's precision
timestamp are decoded but not used (the latter needs Motive's clock synced
to ours, which NatNet does not say).

Bodies
------
Rigid-body id -> name comes from Motive's model definitions
(``NAT_MODELDEF``), overridden by ``--body ID=NAME``; a body with no name is
published as ``rb<ID>``. Characters that cannot be in a key chunk become
``_``. A body whose tracking-valid flag is off is not published (the last
pose stays in force downstream) and is counted (``bodies/untracked/<name>``).

Frames
------
Motive streams **y up** by default (x, y up, z: right-handed, the ground
plane is x-z). The bus world is **z up**. :class:`MocapToWorld` applies

    ``C = R_x(+90°)``: ``(x, y, z)_mocap -> (x, -z, y)_world``,
    ``p_world = R_z(yaw) C p_mocap + offset``,
    ``R_world_body = R_z(yaw) C R_mocap_body C^T``,

so a body at identity in Motive (its own axes y up too) is at identity in
the world (x forward, y left, z up). With Motive set to stream z up use
``--up z`` (``C = I``). ``--offset`` and ``--yaw`` place the mocap origin in
the world. The SDF constraints use these poses directly:
``scene.set_pose(name, RigidPose.from_quaternion(pose.quat_xyzw, pose.pos_m,
order="xyzw"))`` (:func:`pose_to_rigid`).

Failsafes
---------
* **stream stops** (Motive closed, cable out): no frame for ``stale_s``
  (default 0.5 s) -> watchdog TRIPPED, ``"no NatNet frames from HOST:PORT
  for X s"``; no poses are published (consumers see them age), and
  ``NAT_CONNECT`` is re-sent every ``reconnect_s`` until frames come back.
* **malformed packets** (wrong length, truncated, other bitstream version):
  dropped and counted (``natnet/malformed``), never fatal.
* At start, a server that does not answer ``NAT_CONNECT`` within
  ``connect_timeout_s`` is an error (``DriverTimeout``): ``lfh run natnet``
  exits with a message instead of waiting silently.
"""

from __future__ import annotations

import argparse
import logging
import math
import re
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from bridge import messages as M
from bridge.config import BusSettings
from bridge.keys import Keys
from bridge.nodes.base import Node, RateMeter
from drivers.errors import DriverTimeout, ProtocolError
from drivers.frames import matrix_to_quat_xyzw
from drivers.mocap.natnet import NatNetClient
from drivers.mocap.natnet_wire import COMMAND_PORT, DATA_PORT, MULTICAST_GROUP, FrameOfData
from drivers.node_cli import driver_parser, finish_parser, run_driver, server_address, to_stderr
from lfh_casadi.checks import require_positive
from lfh_casadi.constraints.rigid import RigidPose, quaternion_to_matrix
from lfh_casadi.errors import ValidationError

log = logging.getLogger(__name__)

#: ``R_x(+90°)``: Motive's y-up axes to the bus's z-up axes.
C_Y_UP = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])
_BAD_CHARS = re.compile(r"[^A-Za-z0-9_-]")


@dataclass(frozen=True)
class MocapToWorld:
    """Mocap frame -> bus world frame (see the module docstring).

    Attributes
    ----------
    up
        ``"y"`` (Motive's default) or ``"z"`` (Motive streaming z up).
    offset_m
        (3,) world position of the mocap origin [m].
    yaw_rad
        Rotation of the (z-up) mocap axes about world z [rad].
    """

    up: str = "y"
    offset_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    yaw_rad: float = 0.0
    rotation: np.ndarray = field(init=False, repr=False, compare=False)
    axes: np.ndarray = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        if self.up not in ("y", "z"):
            raise ValidationError("up", f"expected 'y' or 'z', got {self.up!r}")
        off = np.asarray(self.offset_m, dtype=float).reshape(-1)
        if off.shape != (3,) or not np.isfinite(off).all():
            raise ValidationError("offset_m", f"expected 3 finite numbers, got {self.offset_m!r}")
        if not math.isfinite(self.yaw_rad):
            raise ValidationError("yaw_rad", f"expected a finite angle, got {self.yaw_rad!r}")
        c = C_Y_UP if self.up == "y" else np.eye(3)
        cy, sy = math.cos(self.yaw_rad), math.sin(self.yaw_rad)
        rz = np.array([[cy, -sy, 0.0], [sy, cy, 0.0], [0.0, 0.0, 1.0]])
        object.__setattr__(self, "offset_m", tuple(float(v) for v in off))
        object.__setattr__(self, "axes", c)
        object.__setattr__(self, "rotation", rz @ c)

    def apply(self, pos_m: np.ndarray, quat_xyzw: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """World ``(position [m], quaternion xyzw)`` of a mocap pose."""
        p = self.rotation @ np.asarray(pos_m, dtype=float) + np.asarray(self.offset_m)
        r_m = quaternion_to_matrix(quat_xyzw, order="xyzw")
        r_w = self.rotation @ r_m @ self.axes.T
        return p, matrix_to_quat_xyzw(r_w)


def pose_to_rigid(pose: M.Pose) -> RigidPose:
    """Return the :class:`~lfh_casadi.constraints.rigid.RigidPose` of a bus pose.

    For ``SdfScene.set_pose``.
    """
    return RigidPose.from_quaternion(pose.quat_xyzw, pose.pos_m, order="xyzw")


def body_key_name(name: str) -> str:
    """Return a rigid-body name made safe for a key chunk (``"Drone 1"`` -> ``"Drone_1"``)."""
    out = _BAD_CHARS.sub("_", name.strip())
    return out or "_"


@dataclass(frozen=True)
class NatNetSettings:
    """Settings of the mocap node."""

    #: Motive's command address
    server: tuple[str, int] = ("127.0.0.1", COMMAND_PORT)
    #: our interface (both sockets bind it)
    local_ip: str = "127.0.0.1"
    #: port our data socket binds
    data_port: int = DATA_PORT
    #: rigid-body id -> name, overriding Motive's model definitions
    body_names: Mapping[int, str] = field(default_factory=dict)
    #: mocap -> world transform
    to_world: MocapToWorld = field(default_factory=MocapToWorld)
    #: world frame name of the poses
    frame_id: str = "world"
    #: no frame for this long -> watchdog TRIPPED [s]
    stale_s: float = 0.5
    #: NAT_CONNECT resend period while the stream is stale [s]
    reconnect_s: float = 1.0
    #: how long start waits for NAT_SERVERINFO / NAT_MODELDEF [s]
    connect_timeout_s: float = 2.0
    #: None: multicast or unicast as the server says; True: join multicast_group; False: unicast
    multicast: bool | None = None
    #: the group joined with multicast=True
    multicast_group: str = MULTICAST_GROUP

    def __post_init__(self) -> None:
        require_positive(self, "stale_s", "reconnect_s", "connect_timeout_s")
        if self.multicast not in (None, True, False):
            raise ValidationError("multicast", f"expected None, True or False, got "
                                               f"{self.multicast!r}")
        parts = str(self.multicast_group).split(".")
        if len(parts) != 4 or not all(p.isdigit() and int(p) < 256 for p in parts) or not (
                224 <= int(parts[0]) <= 239):
            raise ValidationError("multicast_group", f"expected an IPv4 multicast address "
                                                     f"(224.0.0.0-239.255.255.255), got "
                                                     f"{self.multicast_group!r}")
        if not isinstance(self.to_world, MocapToWorld):
            raise ValidationError("to_world", "expected a MocapToWorld")
        names = {}
        for k, v in dict(self.body_names).items():
            if isinstance(k, bool) or not isinstance(k, int) or not isinstance(v, str) or not v:
                raise ValidationError("body_names", f"expected int id -> name, got {k!r}: {v!r}")
            names[k] = body_key_name(v)
        object.__setattr__(self, "body_names", names)


class NatNetNode(Node):
    """NatNet rigid bodies -> ``pose/<body>`` (see the module docstring).

    Parameters
    ----------
    keys
        The robot's keys.
    settings
        Server address, names, frame transform, timeouts.
    bus
        Bus session settings.
    name
        Node name (``status/<name>``).
    """

    def __init__(self, keys: Keys, settings: NatNetSettings = NatNetSettings(),
                 bus: BusSettings | None = None, name: str = "mocap") -> None:
        super().__init__(name, keys, bus, period_s=0.05)
        self.settings = settings
        self.client = NatNetClient(settings.server, settings.local_ip, settings.data_port,
                                   self._on_frame, multicast=settings.multicast,
                                   multicast_group=settings.multicast_group)
        self.rates = {k: RateMeter() for k in ("frames", "poses")}
        self._pubs: dict[str, Any] = {}
        self._names: dict[int, str] = {}
        self._untracked: set[str] = set()
        self._next_reconnect = 0.0
        self.last_poses: dict[str, M.Pose] = {}

    # -------------------------------------------------------------- lifecycle

    def start(self) -> None:
        """Open the sockets, connect (``NAT_CONNECT``), read the model definitions, start."""
        self.client.open()
        try:
            self.client.connect(self.settings.connect_timeout_s)
            try:
                self.client.request_model_defs(self.settings.connect_timeout_s)
            except (DriverTimeout, ProtocolError) as exc:
                log.warning("mocap: no model definitions (%s); names from the settings only",
                            exc)
            self._update_names()
            super().start()
        except BaseException:
            self.client.close()
            raise

    def _finish(self) -> None:
        self.client.close()

    def _update_names(self) -> None:
        names = {i: body_key_name(n) for i, n in self.client.model_defs.rigid_bodies.items()}
        names.update(self.settings.body_names)
        self._names = names
        log.info("mocap: rigid bodies %s", names)

    def body_name(self, rb_id: int) -> str:
        """Return the key name of a rigid-body id."""
        return self._names.get(rb_id, f"rb{rb_id}")

    # -------------------------------------------------------------- frames

    def _on_frame(self, frame: FrameOfData, _rx: float) -> None:
        if self.session is None:
            return
        stamp = frame.exposure_host_ns or time.time_ns()
        self.rates["frames"].tick()
        for rb in frame.rigid_bodies:
            name = self.body_name(rb.id)
            if not rb.tracking_valid:
                self.counters.add(f"bodies/untracked/{name}")
                self._untracked.add(name)
                continue
            self._untracked.discard(name)
            if not (np.isfinite(rb.pos_m).all() and np.isfinite(rb.quat_xyzw).all()
                    and np.linalg.norm(rb.quat_xyzw) > 0.5):
                self.counters.add(f"bodies/invalid/{name}")
                continue
            pos, quat = self.settings.to_world.apply(rb.pos_m, rb.quat_xyzw)
            msg = M.Pose(pos, quat, stamp, self.settings.frame_id)
            pub = self._pubs.get(name)
            if pub is None:
                pub = self._pubs[name] = self.session.declare_publisher(self.keys.pose(name).key)
            pub.put(M.encode(msg))
            self.last_poses[name] = msg
            self.rates["poses"].tick()

    def _periodic(self, now: float) -> None:
        if self.client.frame_age_s(now) > self.settings.stale_s and now >= self._next_reconnect:
            self._next_reconnect = now + self.settings.reconnect_s
            try:
                self.client.send_connect()
            except OSError as exc:
                self.fault("fault/reconnect", str(exc))

    # -------------------------------------------------------------- health

    def health(self) -> tuple[dict[str, float], int, str]:
        """Rates, watchdog and a one-line state for the status message."""
        now = time.monotonic()
        rates = {f"{k}_hz": m.rate(now) for k, m in self.rates.items()}
        latency = self.client.latency_s
        if math.isfinite(latency):
            rates["latency_ms"] = latency * 1e3
        age = self.client.frame_age_s(now)
        if age > self.settings.stale_s:
            since = "ever" if math.isinf(age) else f"{age:.1f} s"
            return rates, M.WATCHDOG_TRIPPED, (f"no NatNet frames from {self.client.peer} "
                                               f"for {since}")
        if self._untracked:
            return rates, M.WATCHDOG_WARN, f"not tracked: {', '.join(sorted(self._untracked))}"
        lat = f", latency {latency * 1e3:.1f} ms" if math.isfinite(latency) else ""
        return rates, M.WATCHDOG_OK, (f"frame {self.client.last_frame_number}{lat}, bodies "
                                      f"{sorted(self.last_poses)}")

    def status(self) -> M.Status:
        """Return the status, with the NatNet client's packet counters."""
        st = super().status()
        extra = {f"natnet/{k}": v for k, v in self.client.counts.items()}
        return M.Status(st.node, st.rates_hz, {**st.counters, **extra}, st.watchdog,
                        st.message, st.stamp_ns)


# ---------------------------------------------------------------- command line


def _body(text: str) -> tuple[int, str]:
    rb_id, sep, name = text.partition("=")
    if not sep or not rb_id.strip().lstrip("-").isdigit() or not name.strip():
        raise argparse.ArgumentTypeError(f"expected ID=NAME such as 1=drone, got {text!r}")
    return int(rb_id), name.strip()


def build_parser() -> argparse.ArgumentParser:
    """Build the ``lfh run natnet`` argument parser."""
    p = driver_parser("lfh run natnet", __doc__, "r1")
    p.add_argument("--server", type=server_address, default=("127.0.0.1", COMMAND_PORT),
                   metavar="HOST:PORT", help="Motive's command port (default 127.0.0.1:1510)")
    p.add_argument("--local-ip", default="127.0.0.1", help="our interface (default 127.0.0.1)")
    p.add_argument("--data-port", type=int, default=DATA_PORT, help="data port (default 1511)")
    mode = p.add_mutually_exclusive_group()
    mode.add_argument("--multicast", nargs="?", const=MULTICAST_GROUP, default=None,
                      metavar="GROUP", help="join this multicast group (default group "
                                            "239.255.42.99); default: as Motive says")
    mode.add_argument("--unicast", action="store_true",
                      help="unicast only (error if Motive multicasts); default: as Motive says")
    p.add_argument("--body", type=_body, action="append", default=[], metavar="ID=NAME",
                   help="name a rigid body (repeatable; overrides Motive's names)")
    p.add_argument("--up", choices=("y", "z"), default="y",
                   help="Motive's up axis as streamed (default y)")
    p.add_argument("--offset", default="0,0,0", metavar="X,Y,Z",
                   help="world position of the mocap origin [m]")
    p.add_argument("--yaw", type=float, default=0.0, metavar="DEG",
                   help="mocap axes' rotation about world z [deg]")
    p.add_argument("--stale", type=float, default=0.5, metavar="S",
                   help="no frame for this long: status tripped (default 0.5)")
    return finish_parser(p)


def main(argv: Sequence[str] | None = None) -> int:
    """Run the mocap driver until Ctrl-C / SIGTERM; 0 on a clean stop."""
    args = build_parser().parse_args(argv)
    return run_driver(args, _build_node,
                      (DriverTimeout, ProtocolError, ValidationError, ValueError, OSError),
                      to_stderr("lfh run natnet"))


def _build_node(args: argparse.Namespace, bus: BusSettings) -> NatNetNode:
    offset = tuple(float(v) for v in args.offset.split(","))
    to_world = MocapToWorld(args.up, offset, math.radians(args.yaw))  # type: ignore[arg-type]
    multicast = True if args.multicast else (False if args.unicast else None)
    settings = NatNetSettings(args.server, args.local_ip, args.data_port, dict(args.body),
                              to_world, stale_s=args.stale, multicast=multicast,
                              multicast_group=args.multicast or MULTICAST_GROUP)
    return NatNetNode(Keys(args.robot), settings, bus)


if __name__ == "__main__":
    raise SystemExit(main())
