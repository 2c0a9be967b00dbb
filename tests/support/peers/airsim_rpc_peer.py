"""A msgpack-rpc server on 127.0.0.1 answering AirSim's multirotor API, for tests.

It speaks msgpack-rpc as rpclib does (``[0, msgid, method, params]`` ->
``[1, msgid, error, result]``, floats packed single precision) and answers:

* ``ping`` -> true; ``enableApiControl``; ``armDisarm`` -> true;
* ``getMultirotorState`` -> a ``MultirotorState`` map (NED) of a vehicle that
  integrates the commanded velocity;
* ``moveByVelocity`` -> recorded (time, vx, vy, vz, duration, yaw mode); like
  AirSim it answers only when the motion ends: after ``duration`` (true) or
  when a newer command replaces it (false);
* ``simGetImages`` -> per request an ``ImageResponse``: DepthPerspective
  (float) of a wall perpendicular to the camera axis at ``wall_distance_m``
  (the range of pixel ``(u, v)`` is ``D |((u - cx)/f, (v - cy)/f, 1)|``,
  ``f`` from a 90 deg FOV), and Segmentation (uncompressed BGR) with the
  wall in ``wall_rgb`` and a band of ``sky_rgb`` along the top rows; the
  camera sits at the vehicle, looking north (identity orientation in NED);
* anything else -> an error string, as rpclib does for an unbound name.

``vanish()`` closes the listening socket and every connection at once (a
simulator that crashes).
"""

from __future__ import annotations

import math
import socket
import threading
import time
from typing import Any

import msgpack
import numpy as np


class AirSimRpcPeer:
    """See the module docstring.

    Parameters
    ----------
    port
        TCP port on 127.0.0.1 (0: any free port, see :attr:`port`).
    width, height
        Image size [px].
    wall_distance_m
        Distance of the wall along the camera axis [m].
    """

    def __init__(self, port: int = 0, width: int = 64, height: int = 48,
                 wall_distance_m: float = 4.0, wall_rgb: tuple[int, int, int] = (153, 108, 6),
                 sky_rgb: tuple[int, int, int] = (0, 0, 0)) -> None:
        self.width, self.height = width, height
        self.wall_distance_m = wall_distance_m
        self.wall_rgb, self.sky_rgb = wall_rgb, sky_rgb
        self.pos_ned = np.array([1.0, 2.0, -3.0])
        self.vel_ned = np.zeros(3)
        self.commands: list[tuple[float, float, float, float, float, Any]] = []
        self.calls: dict[str, int] = {}
        self.api_control = False
        self.armed = False
        self._lock = threading.Lock()
        self._t_last = time.monotonic()
        self._current_move: threading.Event | None = None
        self._srv = socket.socket()
        self._srv.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self._srv.bind(("127.0.0.1", port))
        self._srv.listen(8)
        self.port = self._srv.getsockname()[1]
        self._conns: list[socket.socket] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._accept, name="airsim-peer", daemon=True)

    def __enter__(self) -> AirSimRpcPeer:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.vanish()

    def vanish(self) -> None:
        """Close the listener and every connection."""
        self._stop.set()
        try:
            self._srv.close()
        except OSError:
            pass
        with self._lock:
            conns, self._conns = self._conns, []
        for c in conns:
            try:
                c.shutdown(socket.SHUT_RDWR)
            except OSError:
                pass
            c.close()

    # -------------------------------------------------------------- server

    def _accept(self) -> None:
        while not self._stop.is_set():
            try:
                conn, _ = self._srv.accept()
            except OSError:
                return
            with self._lock:
                self._conns.append(conn)
            threading.Thread(target=self._serve, args=(conn,), daemon=True).start()

    def _serve(self, conn: socket.socket) -> None:
        unpacker = msgpack.Unpacker(raw=False)
        send_lock = threading.Lock()

        def reply(msgid: int, error: Any, result: Any) -> None:
            data = msgpack.packb([1, msgid, error, result], use_bin_type=True,
                                 use_single_float=True)
            with send_lock:
                try:
                    conn.sendall(data)
                except OSError:
                    pass

        while not self._stop.is_set():
            try:
                chunk = conn.recv(65536)
            except OSError:
                return
            if not chunk:
                return
            unpacker.feed(chunk)
            for msg in unpacker:
                kind, msgid, method, params = msg
                if kind != 0:
                    continue
                self.calls[method] = self.calls.get(method, 0) + 1
                if method == "moveByVelocity":
                    self._move(msgid, params, reply)
                    continue
                handler = getattr(self, f"_rpc_{method}", None)
                if handler is None:
                    reply(msgid, f"rpclib: server could not find function '{method}' with "
                                 f"argument count {len(params)}.", None)
                    continue
                try:
                    reply(msgid, None, handler(*params))
                except Exception as exc:  # noqa: BLE001 - an error reply, like rpclib
                    reply(msgid, f"{type(exc).__name__}: {exc}", None)

    # -------------------------------------------------------------- vehicle

    def _integrate(self) -> None:
        now = time.monotonic()
        with self._lock:
            self.pos_ned = self.pos_ned + self.vel_ned * (now - self._t_last)
            self._t_last = now

    def _move(self, msgid: int, params: list, reply) -> None:
        vx, vy, vz, duration, drivetrain, yaw_mode, _vehicle = params
        self._integrate()
        done = threading.Event()
        with self._lock:
            previous, self._current_move = self._current_move, done
            self.vel_ned = np.array([vx, vy, vz], dtype=float)
            self.commands.append((time.monotonic(), vx, vy, vz, duration, yaw_mode))
        if previous is not None:
            previous.set()                       # replaced: that call answers false

        def finish() -> None:
            replaced = done.wait(duration)
            if not replaced:
                self._integrate()
                with self._lock:
                    if self._current_move is done:
                        self.vel_ned = np.zeros(3)   # duration over: hover
            reply(msgid, None, not replaced)

        threading.Thread(target=finish, daemon=True).start()

    @staticmethod
    def _v3(v: np.ndarray) -> dict[str, float]:
        return {"x_val": float(v[0]), "y_val": float(v[1]), "z_val": float(v[2])}

    def _rpc_ping(self) -> bool:
        return True

    def _rpc_enableApiControl(self, enabled: bool, vehicle: str) -> None:  # noqa: N802
        self.api_control = bool(enabled)

    def _rpc_armDisarm(self, arm: bool, vehicle: str) -> bool:  # noqa: N802
        self.armed = bool(arm)
        return True

    def _rpc_getMultirotorState(self, vehicle: str) -> dict[str, Any]:  # noqa: N802
        self._integrate()
        with self._lock:
            pos, vel = self.pos_ned.copy(), self.vel_ned.copy()
        zero = self._v3(np.zeros(3))
        return {
            "collision": {"has_collided": False},
            "kinematics_estimated": {
                "position": self._v3(pos),
                "orientation": {"w_val": 1.0, "x_val": 0.0, "y_val": 0.0, "z_val": 0.0},
                "linear_velocity": self._v3(vel), "angular_velocity": zero,
                "linear_acceleration": zero, "angular_acceleration": zero},
            "gps_location": {"latitude": 47.6, "longitude": -122.1, "altitude": 120.0},
            "timestamp": time.time_ns(), "landed_state": 1,
            "rc_data": {}, "ready": True, "ready_message": "", "can_arm": True,
        }

    def ranges(self) -> np.ndarray:
        """(h, w) DepthPerspective of the wall [m]."""
        f = 0.5 * self.width / math.tan(math.radians(90.0) / 2)
        cx, cy = (self.width - 1) / 2, (self.height - 1) / 2
        u = (np.arange(self.width) - cx) / f
        v = (np.arange(self.height) - cy) / f
        return self.wall_distance_m * np.sqrt(1 + u[None, :] ** 2 + v[:, None] ** 2)

    def _image(self, req: dict[str, Any]) -> dict[str, Any]:
        with self._lock:
            pos = self.pos_ned.copy()
        resp = {"camera_name": req["camera_name"], "camera_position": self._v3(pos),
                "camera_orientation": {"w_val": 1.0, "x_val": 0.0, "y_val": 0.0, "z_val": 0.0},
                "time_stamp": time.time_ns(), "message": "", "pixels_as_float":
                req["pixels_as_float"], "compress": req["compress"], "width": self.width,
                "height": self.height, "image_type": req["image_type"],
                "image_data_uint8": b"", "image_data_float": []}
        if req["image_type"] == 2 and req["pixels_as_float"]:
            resp["image_data_float"] = self.ranges().astype(np.float32).reshape(-1).tolist()
        elif req["image_type"] == 5 and not req["pixels_as_float"]:
            img = np.empty((self.height, self.width, 3), dtype=np.uint8)
            img[:] = self.wall_rgb[::-1]                       # BGR
            img[:4] = self.sky_rgb[::-1]
            resp["image_data_uint8"] = img.tobytes()
        else:
            resp.update(width=0, height=0, message="image type not simulated by the peer")
        return resp

    def _rpc_simGetImages(self, requests: list, vehicle: str) -> list:  # noqa: N802
        return [self._image(r) for r in requests]
