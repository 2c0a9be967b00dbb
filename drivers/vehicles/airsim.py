"""AirSim-family simulators (AirSim, Cosys-AirSim) over their msgpack-rpc API.

Wire format
-----------
msgpack-rpc over one TCP connection (the protocol of rpclib, which AirSim's
server uses): a request is the msgpack array ``[0, msgid, method, params]``,
a response ``[1, msgid, error, result]`` (``error`` nil on success). Calls
may be pipelined; responses are matched by ``msgid``. Structures travel as
msgpack maps with AirSim's field names (``MSGPACK_DEFINE_MAP``):
``Vector3r {x_val, y_val, z_val}``, ``Quaternionr {w_val, x_val, y_val,
z_val}``, ``ImageRequest {camera_name, image_type, pixels_as_float,
compress}``, ``YawMode {is_rate, yaw_or_rate}``. The calls used:

=========================  ===========================================  ==================
method                     params                                       result
=========================  ===========================================  ==================
``ping``                   ``[]``                                       ``true``
``enableApiControl``       ``[is_enabled, vehicle_name]``               nil
``armDisarm``              ``[arm, vehicle_name]``                      bool
``getMultirotorState``     ``[vehicle_name]``                           ``MultirotorState``
``moveByVelocity``         ``[vx, vy, vz, duration, drivetrain,         bool, **when the
                           yaw_mode, vehicle_name]`` (NED m/s, s)       motion ends**
``land``                   ``[timeout_sec, vehicle_name]``              bool, **when
                                                                        landed**
``simGetImages``           ``[[ImageRequest...], vehicle_name]``        ``[ImageResponse...]``
=========================  ===========================================  ==================

The transport is :class:`drivers.vehicles.msgpack_rpc.MsgpackRpcClient`.

``moveByVelocity`` answers only when the command's ``duration`` ran out or a
newer command replaced it (``land`` once landed), so it is sent without waiting
(:meth:`~drivers.vehicles.msgpack_rpc.MsgpackRpcClient.notify_call`);
``duration`` is therefore also a failsafe of its own: a vehicle whose
driver died stops after it.

Address form
------------
``host:port``, default ``127.0.0.1:41451`` (AirSim's ``ApiServerPort``),
plus the vehicle name (``""`` = the first vehicle) and the camera name
(``"0"`` = front centre).

Frames and units
----------------
AirSim is **NED** (x north, y east, z down) with FRD bodies and cameras. The
bus world is **z up**: ``p_world = C p_ned`` with ``C = diag(1, -1, -1)``
(x north = forward at yaw 0, y west = left, z up), bodies FLU
(``R_world_body = C R_ned_frd C``), and the camera's optical frame
``R_world_optical = C R_ned_camera R_FRD_FROM_OPTICAL``
(:data:`lfh_casadi.constraints.fpv.R_FRD_FROM_OPTICAL`). Yaw rates flip sign and are
degrees per second on the AirSim side.

Optional dependency: the ``msgpack`` package (``pip install -e '.[airsim]'``).
"""

from __future__ import annotations

import logging
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from drivers.errors import ProtocolError
from drivers.vehicles.msgpack_rpc import MsgpackRpcClient
from lfh_casadi.constraints.fpv import R_FRD_FROM_OPTICAL
from lfh_casadi.constraints.rigid import RigidPose, quaternion_to_matrix

log = logging.getLogger(__name__)

DEFAULT_PORT = 41451
#: ``C``: NED to the bus world (z up), and FRD to FLU.
C_NED_TO_WORLD = np.diag([1.0, -1.0, -1.0])

# ImageType of AirSim / Cosys-AirSim (ImageCaptureBase::ImageType)
SCENE = 0
DEPTH_PLANAR = 1
DEPTH_PERSPECTIVE = 2
DEPTH_VIS = 3
SEGMENTATION = 5
#: DrivetrainType.MaxDegreeOfFreedom: the yaw follows yaw_mode, not the velocity.
DRIVETRAIN_MAX_DOF = 0


# ---------------------------------------------------------------- AirSim types


def _v3(d: Mapping[str, Any], what: str) -> np.ndarray:
    try:
        return np.array([float(d["x_val"]), float(d["y_val"]), float(d["z_val"])])
    except (KeyError, TypeError, ValueError) as exc:
        raise ProtocolError(what, f"expected a Vector3r map, got {str(d)[:80]}") from exc


def _q(d: Mapping[str, Any], what: str) -> np.ndarray:
    """``(w, x, y, z)`` of a Quaternionr map."""
    try:
        return np.array([float(d["w_val"]), float(d["x_val"]), float(d["y_val"]),
                         float(d["z_val"])])
    except (KeyError, TypeError, ValueError) as exc:
        raise ProtocolError(what, f"expected a Quaternionr map, got {str(d)[:80]}") from exc


def ned_quat_to_world_xyzw(q_wxyz: np.ndarray) -> np.ndarray:
    """World (z up, FLU body) quaternion ``(x, y, z, w)`` of an NED/FRD one ``(w, x, y, z)``.

    Conjugating by ``C`` (180 deg about x) flips the y and z parts.
    """
    w, x, y, z = (float(v) for v in q_wxyz)
    q = np.array([x, -y, -z, w])
    n = float(np.linalg.norm(q))
    if not math.isfinite(n) or n < 1e-9:
        raise ProtocolError("orientation", f"not a quaternion: {q_wxyz}")
    return q / n


@dataclass(frozen=True, eq=False)
class MultirotorState:
    """``getMultirotorState`` converted to the bus world (see the module docstring).

    Attributes
    ----------
    pos_m, vel_m_s
        (3,) position [m] and velocity [m/s], world frame.
    quat_xyzw
        (4,) body (FLU) orientation in the world.
    ang_vel_rad_s
        (3,) body (FLU) angular velocity [rad/s].
    timestamp_ns
        Simulator time [ns].
    landed_state
        0 landed, 1 flying.
    """

    pos_m: np.ndarray
    vel_m_s: np.ndarray
    quat_xyzw: np.ndarray
    ang_vel_rad_s: np.ndarray
    timestamp_ns: int
    landed_state: int

    @classmethod
    def from_msgpack(cls, d: Any) -> MultirotorState:
        """Decode the ``MultirotorState`` map."""
        what = "MultirotorState"
        if not isinstance(d, Mapping) or "kinematics_estimated" not in d:
            raise ProtocolError(what, f"expected a map with kinematics_estimated, got "
                                      f"{str(d)[:80]}")
        k = d["kinematics_estimated"]
        c = C_NED_TO_WORLD
        return cls(c @ _v3(k["position"], what), c @ _v3(k["linear_velocity"], what),
                   ned_quat_to_world_xyzw(_q(k["orientation"], what)),
                   c @ _v3(k["angular_velocity"], what), int(d.get("timestamp", 0)),
                   int(d.get("landed_state", 0)))


@dataclass(frozen=True)
class ImageRequest:
    """An ``ImageRequest`` (camera, image type, float pixels, compression)."""

    camera_name: str = "0"
    image_type: int = DEPTH_PERSPECTIVE
    pixels_as_float: bool = True
    compress: bool = False

    def to_msgpack(self) -> dict[str, Any]:
        """Return the msgpack map AirSim reads."""
        return {"camera_name": self.camera_name, "image_type": int(self.image_type),
                "pixels_as_float": bool(self.pixels_as_float), "compress": bool(self.compress)}


@dataclass(frozen=True, eq=False)
class ImageResponse:
    """One ``ImageResponse``: pixels and the camera pose at capture.

    Attributes
    ----------
    image_type
        The request's image type.
    width, height
        Size [px].
    pixels
        (h, w) float32 for float images; (h, w, channels) uint8 otherwise.
    camera_pos_ned_m
        (3,) camera position, NED [m].
    camera_quat_ned_wxyz
        (4,) camera (FRD) orientation, NED.
    time_stamp_ns
        Capture time (simulator clock) [ns].
    """

    image_type: int
    width: int
    height: int
    pixels: np.ndarray
    camera_pos_ned_m: np.ndarray
    camera_quat_ned_wxyz: np.ndarray
    time_stamp_ns: int

    @classmethod
    def from_msgpack(cls, d: Any) -> ImageResponse:
        """Decode the map; checks that the pixel count matches the size."""
        what = "ImageResponse"
        if not isinstance(d, Mapping):
            raise ProtocolError(what, f"expected a map, got {type(d).__name__}")
        try:
            w, h = int(d["width"]), int(d["height"])
            as_float = bool(d.get("pixels_as_float", False))
            pos = _v3(d["camera_position"], what)
            quat = _q(d["camera_orientation"], what)
        except (KeyError, TypeError, ValueError) as exc:
            raise ProtocolError(what, f"missing or bad field: {exc}") from exc
        if w <= 0 or h <= 0:
            message = d.get("message", "")
            raise ProtocolError(what, f"empty image {w}x{h} (camera or image type not "
                                      f"available?) {message}")
        if as_float:
            px = np.asarray(d.get("image_data_float", []), dtype=np.float32)
            if px.size != w * h:
                raise ProtocolError(what, f"{px.size} float pixels for {w}x{h}")
            pixels = px.reshape(h, w)
        else:
            raw = d.get("image_data_uint8", b"")
            px = np.frombuffer(bytes(raw) if not isinstance(raw, bytes) else raw, np.uint8) \
                if not isinstance(raw, list) else np.asarray(raw, dtype=np.uint8)
            if px.size % (w * h) or px.size // (w * h) not in (1, 3, 4):
                raise ProtocolError(what, f"{px.size} bytes for {w}x{h}: expected 1, 3 or 4 "
                                          "channels (uncompressed; set compress=False)")
            pixels = px.reshape(h, w, px.size // (w * h))
        return cls(int(d.get("image_type", -1)), w, h, pixels, pos, quat,
                   int(d.get("time_stamp", 0)))

    def camera_pose_world(self) -> RigidPose:
        """Return the optical camera's pose in the bus world (``R_WC`` of the FPV rows)."""
        r_ned_cam = quaternion_to_matrix(self.camera_quat_ned_wxyz, order="wxyz")
        r = C_NED_TO_WORLD @ r_ned_cam @ R_FRD_FROM_OPTICAL
        return RigidPose(r, C_NED_TO_WORLD @ self.camera_pos_ned_m)


def segmentation_labels(pixels: np.ndarray, colors: Mapping[tuple[int, int, int], int],
                        channel_order: str = "bgr", unknown: int = 0) -> np.ndarray:
    """Integer labels of a segmentation image through a colour table.

    Parameters
    ----------
    pixels
        (h, w, 3|4) uint8 image as AirSim sends it.
    colors
        ``(r, g, b)`` -> label.
    channel_order
        Order of the first three channels (``"bgr"``: AirSim's uncompressed
        images; ``"rgb"``).
    unknown
        Label of a colour not in the table.

    Returns
    -------
    numpy.ndarray
        (h, w) uint16 labels.
    """
    if pixels.ndim != 3 or pixels.shape[2] < 3:
        raise ProtocolError("segmentation image", f"expected (h, w, 3|4) pixels, got "
                                                  f"{pixels.shape}")
    idx = {"bgr": (2, 1, 0), "rgb": (0, 1, 2)}[channel_order]
    px = pixels.astype(np.uint32)
    packed = (px[..., idx[0]] << 16) | (px[..., idx[1]] << 8) | px[..., idx[2]]
    out = np.full(packed.shape, unknown, dtype=np.uint16)
    if colors:
        keys = np.array([(r << 16) | (g << 8) | b for (r, g, b) in colors], dtype=np.uint32)
        vals = np.array(list(colors.values()), dtype=np.uint16)
        order = np.argsort(keys)
        keys, vals = keys[order], vals[order]
        pos = np.clip(np.searchsorted(keys, packed), 0, len(keys) - 1)
        hit = keys[pos] == packed
        out[hit] = vals[pos[hit]]
    return out


# ---------------------------------------------------------------- client


class AirSimClient:
    """The AirSim calls the driver needs, on one :class:`MsgpackRpcClient`.

    Parameters
    ----------
    host, port
        The simulator's API server.
    vehicle_name
        ``""``: the first vehicle.
    timeout_s
        Response wait [s].
    """

    def __init__(self, host: str = "127.0.0.1", port: int = DEFAULT_PORT,
                 vehicle_name: str = "", timeout_s: float = 2.0) -> None:
        self.rpc = MsgpackRpcClient(host, port, timeout_s)
        self.vehicle_name = vehicle_name

    @property
    def peer(self) -> str:
        """``host:port``."""
        return self.rpc.peer

    @property
    def connected(self) -> bool:
        """Whether the connection is up."""
        return self.rpc.connected

    def connect(self) -> None:
        """Connect and ``ping``.

        Raises
        ------
        LinkLost
            If the server refuses or drops the connection.
        DriverTimeout
            If ``ping`` gets no answer in time.
        """
        self.rpc.connect()
        try:
            if self.ping() is not True:
                raise ProtocolError("ping", "the server did not answer true")
        except BaseException:
            self.rpc.close()
            raise

    def close(self) -> None:
        """Close the connection."""
        self.rpc.close()

    def __enter__(self) -> AirSimClient:
        self.connect()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def ping(self) -> bool:
        """``ping``: ``True`` when the server is up."""
        return self.rpc.call("ping")

    def enable_api_control(self, enabled: bool = True) -> None:
        """``enableApiControl``."""
        self.rpc.call("enableApiControl", bool(enabled), self.vehicle_name)

    def arm_disarm(self, arm: bool = True) -> bool:
        """``armDisarm``; whether it succeeded."""
        return bool(self.rpc.call("armDisarm", bool(arm), self.vehicle_name))

    def get_multirotor_state(self) -> MultirotorState:
        """``getMultirotorState`` in the bus world frame."""
        return MultirotorState.from_msgpack(self.rpc.call("getMultirotorState",
                                                          self.vehicle_name))

    def move_by_velocity(self, vel_world_m_s: Sequence[float], duration_s: float,
                         yaw_rate_world_rad_s: float = 0.0) -> None:
        """``moveByVelocity`` of a world-frame velocity, not waiting for the motion's end.

        Parameters
        ----------
        vel_world_m_s
            (3,) velocity in the bus world frame [m/s] (sent as NED).
        duration_s
            How long AirSim keeps it before hovering [s].
        yaw_rate_world_rad_s
            Yaw rate about world z (up) [rad/s]; sent as NED degrees per second.
        """
        v = C_NED_TO_WORLD @ np.asarray(vel_world_m_s, dtype=float).reshape(3)
        if not (np.isfinite(v).all() and math.isfinite(duration_s)
                and math.isfinite(yaw_rate_world_rad_s)):
            v, yaw_rate_world_rad_s = np.zeros(3), 0.0
        yaw_mode = {"is_rate": True, "yaw_or_rate": -math.degrees(yaw_rate_world_rad_s)}
        self.rpc.notify_call("moveByVelocity", float(v[0]), float(v[1]), float(v[2]),
                             float(duration_s), DRIVETRAIN_MAX_DOF, yaw_mode, self.vehicle_name)

    def land(self, timeout_s: float = 20.0) -> None:
        """``land`` ``[timeout_sec, vehicle_name]``, not waiting: it answers on touchdown."""
        self.rpc.notify_call("land", float(timeout_s), self.vehicle_name)

    def sim_get_images(self, requests: Sequence[ImageRequest]) -> list[ImageResponse]:
        """``simGetImages``, one response per request."""
        raw = self.rpc.call("simGetImages", [r.to_msgpack() for r in requests],
                            self.vehicle_name)
        if not isinstance(raw, list) or len(raw) != len(requests):
            raise ProtocolError("simGetImages", f"expected {len(requests)} responses, got "
                                                f"{str(raw)[:80]}")
        return [ImageResponse.from_msgpack(r) for r in raw]
