"""Key expressions of the lfh bus: one place for every topic, its type and rate.

Every key of a robot lives under ``lfh/<robot>/``; subscribe to
``lfh/<robot>/**`` (:attr:`Keys.all`) for everything of one robot.

==============  ==========================================  ==================================
key             ROS 2 type                                  what
==============  ==========================================  ==================================
cmd_vel         ``geometry_msgs/msg/TwistStamped``          operator's commanded velocity x_vd
state           ``nav_msgs/msg/Odometry``                   drone position and velocity
constraints     ``lfh_msgs/msg/ConstraintArray``            CBF rows (h, grad, hess, group)
force           ``geometry_msgs/msg/WrenchStamped``         haptic force to the device
sample          ``lfh_msgs/msg/Sample``                     one haptic-loop step, all QP inputs
gains           ``lfh_msgs/msg/Gains``                      CBF gains per group (on change)
replay          ``lfh_msgs/msg/Replay``                     a replayed edit (rho_hat, F0, F)
clock_offsets   ``lfh_msgs/msg/ClockOffsets``               hosts' clock offsets (recordings only)
image/<camera>  ``sensor_msgs/msg/Image``                   camera frames (depth, labels, rgb)
pose/<body>     ``geometry_msgs/msg/PoseStamped``           motion-capture body poses
status/<node>   ``lfh_msgs/msg/Status``                     node health, rates, fault counters
==============  ==========================================  ==================================

Clock queries (no topic, not in the table, never recorded): in a rig that
spans hosts each host's router answers a Zenoh query on
``lfh/<robot>/clock/<host>`` (:meth:`Keys.clock`) with a ``Status`` whose
``stamp_ns`` is that host's wall clock; ``lfh status`` measures each
host's clock offset from them.

``docs/bus.md`` holds the full table (rates, publishers, size limits); it is
generated from :meth:`Keys.table`.

Payloads are CDR-encoded ROS 2 messages (little endian, with the 4-byte
encapsulation header), exactly the bytes a ROS 2 publisher puts on the wire;
see :mod:`bridge.messages`.

Relation to ROS 2 names
-----------------------
*zenoh-bridge-ros2dds* maps a ROS 2 topic to a Zenoh key by dropping the
leading ``/`` (plus an optional namespace prefix set in the bridge), and
forwards the CDR payload unchanged. Our key ``lfh/r1/cmd_vel`` is therefore
the ROS 2 topic ``/lfh/r1/cmd_vel`` (:attr:`KeySpec.ros_topic`) of type
``geometry_msgs/msg/TwistStamped`` (:attr:`KeySpec.ros_type`): run the bridge
with no namespace and ``ros2 topic echo /lfh/r1/cmd_vel`` works; build
``bridge/msg/lfh_msgs`` in the ROS 2 workspace for the ``lfh_msgs`` types.

*rmw_zenoh* (ROS 2 Jazzy and later, no bridge) uses keys of the form
``<domain_id>/<topic without leading slash>/<dds type name>/<type hash>``,
e.g. ``0/lfh/r1/cmd_vel/geometry_msgs::msg::dds_::TwistStamped_/RIHS01_...``
(:meth:`KeySpec.rmw_zenoh_key` builds it), and attaches a sequence number,
timestamp and publisher id to every sample. Our nodes publish on the plain
keys without that attachment, so an rmw_zenoh node does not see our topics
directly: relay them (subscribe here, republish there) or go through
zenoh-bridge-ros2dds. This path is not tested here.

ROS 2 names are stricter than Zenoh keys: a name token must not start with a
digit and must not contain ``-``. Robot, camera, body and node names that
break this (e.g. ``tello-1``) are fine on the Zenoh bus but have no ROS 2
topic; :attr:`Keys.ros_compatible` says which case applies.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

from lfh_casadi.errors import ValidationError

#: First chunk of every key.
PREFIX = "lfh"

#: Allowed robot, camera, body and node names (one Zenoh key chunk).
NAME_RE = re.compile(r"[A-Za-z0-9_-]+")
#: Names that are also valid ROS 2 name tokens.
ROS_NAME_RE = re.compile(r"[A-Za-z_][A-Za-z0-9_]*")

KiB = 1024
MiB = 1024 * KiB


@dataclass(frozen=True)
class KeySpec:
    """One key of the bus and what travels on it.

    Attributes
    ----------
    name
        Short name (``"cmd_vel"``, ``"image"``); the attribute or method of
        :class:`Keys` that returns it.
    key
        The Zenoh key expression, e.g. ``"lfh/r1/cmd_vel"``; for a table row
        of a keyed family it has a ``<camera>``-style placeholder.
    ros_type
        ROS 2 message type of the payload, e.g. ``"geometry_msgs/msg/TwistStamped"``.
    rate_hz
        Nominal publication rate [Hz]; ``0.0`` means "on change".
    max_bytes
        Largest payload a :class:`bridge.decoding.Decoder` accepts by default.
    publisher
        The node(s) that publish it.
    subscribers
        The node(s) that read it.
    description
        What the payload means, with units and frames.
    """

    name: str
    key: str
    ros_type: str
    rate_hz: float
    max_bytes: int
    publisher: str
    subscribers: str
    description: str

    def __str__(self) -> str:
        return self.key

    @property
    def ros_topic(self) -> str:
        """ROS 2 topic name under zenoh-bridge-ros2dds (``"/" + key``)."""
        return "/" + self.key

    @property
    def dds_type(self) -> str:
        """DDS type name, e.g. ``"geometry_msgs::msg::dds_::TwistStamped_"``."""
        pkg, kind, typ = self.ros_type.split("/")
        return f"{pkg}::{kind}::dds_::{typ}_"

    def rmw_zenoh_key(self, domain_id: int = 0, type_hash: str | None = None) -> str:
        """Return the key rmw_zenoh (ROS 2 Jazzy+) uses for this topic.

        Parameters
        ----------
        domain_id
            ROS domain id (``ROS_DOMAIN_ID``), ``0 <= domain_id <= 232``.
        type_hash
            ``RIHS01_<hex>`` type hash; by default computed from the
            bus typestore (:func:`bridge.messages.typestore`).

        Returns
        -------
        str
            ``<domain_id>/<key>/<dds_type>/<type_hash>``.
        """
        if isinstance(domain_id, bool) or not isinstance(domain_id, int) or not (
            0 <= domain_id <= 232
        ):
            raise ValidationError("domain_id", f"expected an int in [0, 232], got {domain_id!r}")
        if type_hash is None:
            from bridge.messages.base import typestore  # rosbags only when asked

            type_hash = typestore().hash_rihs01(self.ros_type)
        return f"{domain_id}/{self.key}/{self.dds_type}/{type_hash}"


def _check_name(field: str, value: str) -> str:
    if not isinstance(value, str) or NAME_RE.fullmatch(value) is None:
        raise ValidationError(
            field,
            f"expected a non-empty name of letters, digits, '_' or '-', got {value!r}",
        )
    return value


# name -> (suffix, ros_type, rate_hz, max_bytes, publisher, subscribers, description)
_SPECS: dict[str, tuple[str, str, float, int, str, str, str]] = {
    "cmd_vel": (
        "cmd_vel", "geometry_msgs/msg/TwistStamped", 1000.0, 4 * KiB,
        "haptic device driver", "haptic loop, drone driver, recorder",
        "operator's commanded velocity x_vd [m/s] in header.frame_id (twist.linear); "
        "twist.angular.z = yaw rate [rad/s]",
    ),
    "state": (
        "state", "nav_msgs/msg/Odometry", 100.0, 16 * KiB,
        "drone / sim driver", "haptic loop, perception, recorder",
        "drone position x_p [m] and orientation in header.frame_id; twist in "
        "child_frame_id (body) as REP 105 says, x_v = R * twist.linear",
    ),
    "constraints": (
        "constraints", "lfh_msgs/msg/ConstraintArray", 30.0, 1 * MiB,
        "perception / SDF constraints", "haptic loop, recorder",
        "CBF rows h [m], grad [1], hess [1/m], group at header.stamp "
        "(camera rate for FPV perception, mocap rate for SDF)",
    ),
    "force": (
        "force", "geometry_msgs/msg/WrenchStamped", 1000.0, 4 * KiB,
        "haptic loop", "haptic device driver, recorder",
        "haptic force F = k_f (u_cbf - u_ref) [N] (wrench.force), in header.frame_id",
    ),
    "sample": (
        "sample", "lfh_msgs/msg/Sample", 1000.0, 1 * MiB,
        "haptic loop", "recorder",
        "one haptic-loop step: every QP input, the force and the QP status",
    ),
    "gains": (
        "gains", "lfh_msgs/msg/Gains", 0.0, 256 * KiB,
        "fit / operator tools", "haptic loop (hot reload), recorder",
        "CBF gains k1 [1/s^2], k2 [1/s] per named group",
    ),
    "replay": (
        "replay", "lfh_msgs/msg/Replay", 0.0, 4 * KiB,
        "lfh annotate --replay", "live view, recorder",
        "a replayed edit: sample time, the editor's scale rho_hat, F0 and rho_hat F0 [N] "
        "(at the recorded rate while a replay plays)",
    ),
    "clock_offsets": (
        "clock_offsets", "lfh_msgs/msg/ClockOffsets", 0.1, 64 * KiB,
        "recorder (into its own recording, never on the bus)", "readers of the recording",
        "the hosts' clock offsets to the recorder's clock [ns] and the round trips they were "
        "measured with (every clock_period_s of the [record] table)",
    ),
    "image": (
        "image/<camera>", "sensor_msgs/msg/Image", 30.0, 64 * MiB,
        "sim / camera driver", "perception, recorder",
        "camera frame: depth (32FC1, m), semantic labels (mono8/16UC1) or color",
    ),
    "pose": (
        "pose/<body>", "geometry_msgs/msg/PoseStamped", 120.0, 4 * KiB,
        "mocap driver", "SDF constraints, recorder",
        "pose of a tracked body (obstacle or drone) [m], in header.frame_id",
    ),
    "status": (
        "status/<node>", "lfh_msgs/msg/Status", 1.0, 256 * KiB,
        "every node", "operator tools, recorder",
        "node health: loop rates [Hz], fault and drop counters, watchdog state",
    ),
}

#: Names of the keyed families (one key per camera / body / node).
FAMILIES = ("image", "pose", "status")


class Keys:
    """All key expressions of one robot.

    Parameters
    ----------
    robot
        Robot id: letters, digits, ``_`` and ``-`` (one key chunk).

    Examples
    --------
    >>> keys = Keys("r1")
    >>> keys.cmd_vel.key
    'lfh/r1/cmd_vel'
    >>> keys.image("front").key
    'lfh/r1/image/front'
    >>> keys.all
    'lfh/r1/**'
    """

    def __init__(self, robot: str) -> None:
        self.robot = _check_name("robot", robot)
        self.prefix = f"{PREFIX}/{robot}"
        self.cmd_vel = self._spec("cmd_vel")
        self.state = self._spec("state")
        self.constraints = self._spec("constraints")
        self.force = self._spec("force")
        self.sample = self._spec("sample")
        self.gains = self._spec("gains")
        self.replay = self._spec("replay")
        self.clock_offsets = self._spec("clock_offsets")

    def __repr__(self) -> str:
        return f"Keys({self.robot!r})"

    def _spec(self, name: str, sub: str | None = None) -> KeySpec:
        suffix, ros_type, rate_hz, max_bytes, pub, subs, desc = _SPECS[name]
        if sub is not None:
            suffix = f"{name}/{sub}"
        return KeySpec(name, f"{self.prefix}/{suffix}", ros_type, rate_hz, max_bytes,
                       pub, subs, desc)

    @property
    def all(self) -> str:
        """Key expression matching every key of this robot, ``lfh/<robot>/**``."""
        return f"{self.prefix}/**"

    def image(self, camera: str) -> KeySpec:
        """Frames of one camera, ``lfh/<robot>/image/<camera>``."""
        return self._spec("image", _check_name("camera", camera))

    def pose(self, body: str) -> KeySpec:
        """Pose of one tracked body, ``lfh/<robot>/pose/<body>``."""
        return self._spec("pose", _check_name("body", body))

    def status(self, node: str) -> KeySpec:
        """Health of one node, ``lfh/<robot>/status/<node>``."""
        return self._spec("status", _check_name("node", node))

    def clock(self, host: str) -> str:
        """Clock query key of one host of a rig, ``lfh/<robot>/clock/<host>`` (not a topic)."""
        return f"{self.prefix}/clock/{_check_name('host', host)}"

    def family(self, name: str) -> str:
        """Key expression for every member of a family, e.g. ``lfh/r1/image/*``."""
        if name not in FAMILIES:
            raise ValidationError("family", f"expected one of {FAMILIES}, got {name!r}")
        return f"{self.prefix}/{name}/*"

    @property
    def ros_compatible(self) -> bool:
        """Whether the robot id is also a valid ROS 2 name token."""
        return ROS_NAME_RE.fullmatch(self.robot) is not None

    def specs(self) -> list[KeySpec]:
        """One spec per key, families with a ``<camera>``-style placeholder."""
        return [self._spec(name) for name in _SPECS]

    def spec_for(self, key_expr: str) -> KeySpec | None:
        """Return the spec of a concrete key of this robot, or ``None`` if it is not one.

        Parameters
        ----------
        key_expr
            A received key, e.g. ``"lfh/r1/image/front"``.
        """
        key_expr = str(key_expr)
        head = self.prefix + "/"
        if not key_expr.startswith(head):
            return None
        rest = key_expr[len(head):].split("/")
        if len(rest) == 1 and rest[0] in _SPECS and rest[0] not in FAMILIES:
            return self._spec(rest[0])
        if len(rest) == 2 and rest[0] in FAMILIES and NAME_RE.fullmatch(rest[1]):
            return self._spec(rest[0], rest[1])
        return None

    def table(self) -> list[dict[str, str | float | int]]:
        """Return the key table, one dict per key (used for docs/bus.md).

        Returns
        -------
        list of dict
            Keys ``key``, ``name``, ``ros_type``, ``rate_hz``, ``max_bytes``,
            ``publisher``, ``subscribers``, ``description``.
        """
        return [
            {
                "key": s.key,
                "name": s.name,
                "ros_type": s.ros_type,
                "rate_hz": s.rate_hz,
                "max_bytes": s.max_bytes,
                "publisher": s.publisher,
                "subscribers": s.subscribers,
                "description": s.description,
            }
            for s in self.specs()
        ]


def markdown_table(robot: str = "<robot>") -> str:
    """Return the key table as Markdown (the one in docs/bus.md).

    Parameters
    ----------
    robot
        Robot id to show; the default keeps the ``<robot>`` placeholder.
    """
    keys = Keys("ROBOT")
    lines = [
        "| key | ROS 2 type | rate | max payload | publisher → subscribers | payload |",
        "|---|---|---|---|---|---|",
    ]
    for row in keys.table():
        key = str(row["key"]).replace("lfh/ROBOT/", f"lfh/{robot}/")
        rate = float(row["rate_hz"])
        rate_s = "on change" if rate == 0 else f"{rate:g} Hz"
        size = int(row["max_bytes"])
        size_s = f"{size // MiB} MiB" if size >= MiB else f"{size // KiB} KiB"
        lines.append(
            f"| `{key}` | `{row['ros_type']}` | {rate_s} | {size_s} | "
            f"{row['publisher']} → {row['subscribers']} | {row['description']} |"
        )
    return "\n".join(lines) + "\n"
