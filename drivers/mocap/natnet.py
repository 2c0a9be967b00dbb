"""OptiTrack NatNet client: rigid-body poses from Motive over UDP (unicast).

The packets (NatNet **3.1** bitstream: ``NAT_CONNECT`` / ``NAT_SERVERINFO``,
``NAT_REQUEST_MODELDEF`` / ``NAT_MODELDEF``, ``NAT_FRAMEOFDATA``,
``NAT_KEEPALIVE``, ``NAT_DISCONNECT``) are decoded and packed by
:mod:`drivers.mocap.natnet_wire`, whose docstring states the wire format.

Address form
------------
``server=(host, command_port)`` (default ``127.0.0.1:1510``),
``local_ip`` (the interface Motive streams to, default ``127.0.0.1``) and
``data_port`` (default 1511, where our data socket binds). Unicast only;
multicast (``239.255.42.99``) is not used.

Units and frames: positions [m] and quaternions in Motive's frame as
streamed (y up by default); :mod:`drivers.mocap.node` converts them to the
bus world frame.
"""

from __future__ import annotations

import logging
import math
import select
import socket
import threading
import time
from collections.abc import Callable

from drivers.errors import DriverTimeout, ProtocolError
from drivers.mocap.natnet_wire import (
    COMMAND_PORT,
    DATA_PORT,
    MAX_PACKET,
    NAT_CONNECT,
    NAT_DISCONNECT,
    NAT_FRAMEOFDATA,
    NAT_KEEPALIVE,
    NAT_MODELDEF,
    NAT_REQUEST_MODELDEF,
    NAT_SERVERINFO,
    FrameOfData,
    ModelDefs,
    ServerInfo,
    pack_packet,
    pack_sender,
    parse_frame,
    parse_model_defs,
    parse_server_info,
    split_packet,
)

log = logging.getLogger(__name__)


# ---------------------------------------------------------------- client


class NatNetClient:
    """A unicast NatNet 3.x client owning its two UDP sockets and receiver thread.

    Parameters
    ----------
    server
        ``(host, command port)`` of Motive.
    local_ip
        Our address Motive streams to (binds both sockets).
    data_port
        Port our data socket binds (Motive sends frames there).
    on_frame
        ``on_frame(frame, rx_monotonic_s)``, called on the receiver thread.
    keepalive_s
        ``NAT_KEEPALIVE`` period [s].
    """

    def __init__(self, server: tuple[str, int] = ("127.0.0.1", COMMAND_PORT),
                 local_ip: str = "127.0.0.1", data_port: int = DATA_PORT,
                 on_frame: Callable[[FrameOfData, float], None] | None = None,
                 keepalive_s: float = 1.0) -> None:
        self.server = (str(server[0]), int(server[1]))
        self.local_ip = local_ip
        self.data_port = int(data_port)
        self.on_frame = on_frame
        self.keepalive_s = float(keepalive_s)
        self.server_info: ServerInfo | None = None
        self.model_defs = ModelDefs()
        self.counts: dict[str, int] = {"frames": 0, "malformed": 0, "other": 0,
                                       "callback_errors": 0}
        self.last_frame_number = -1
        self._cmd: socket.socket | None = None
        self._data: socket.socket | None = None
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._replies: dict[int, tuple[bytes, threading.Event]] = {}
        self._lock = threading.Lock()
        self._last_frame_rx = -math.inf
        self._warned: set[str] = set()

    @property
    def peer(self) -> str:
        """``host:port`` of the server's command port."""
        return f"{self.server[0]}:{self.server[1]}"

    def __enter__(self) -> NatNetClient:
        self.open()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def open(self) -> None:
        """Bind the command socket (any port) and the data socket; start the receiver."""
        if self._thread is not None:
            return
        cmd = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        data = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            cmd.bind((self.local_ip, 0))
            data.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            data.bind((self.local_ip, self.data_port))
            for s in (cmd, data):
                s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
        except OSError:
            cmd.close()
            data.close()
            raise
        self._cmd, self._data = cmd, data
        self._stop.clear()
        self._thread = threading.Thread(target=self._receive, name="lfh-natnet", daemon=True)
        self._thread.start()

    def close(self) -> None:
        """Send ``NAT_DISCONNECT`` (best effort), stop the receiver, close the sockets."""
        if self._cmd is not None:
            try:
                self._cmd.sendto(pack_packet(NAT_DISCONNECT), self.server)
            except OSError:
                pass
        self._stop.set()
        if self._thread is not None:
            self._thread.join(1.0)
            self._thread = None
        for s in (self._cmd, self._data):
            if s is not None:
                s.close()
        self._cmd = self._data = None

    # -------------------------------------------------------------- requests

    def _request(self, msg_id: int, payload: bytes, reply_id: int, what: str,
                 timeout_s: float, attempts: int = 3) -> bytes:
        if self._cmd is None:
            raise ProtocolError(what, "the client is not open")
        ev = threading.Event()
        with self._lock:
            self._replies[reply_id] = (b"", ev)
        try:
            for _ in range(attempts):
                self._cmd.sendto(pack_packet(msg_id, payload), self.server)
                if ev.wait(timeout_s / attempts):
                    with self._lock:
                        return self._replies[reply_id][0]
        finally:
            with self._lock:
                self._replies.pop(reply_id, None)
        raise DriverTimeout(what, timeout_s, self.peer)

    def connect(self, timeout_s: float = 2.0) -> ServerInfo:
        """``NAT_CONNECT`` -> ``NAT_SERVERINFO``; checks the bitstream version.

        Raises
        ------
        DriverTimeout
            If the server does not answer.
        ProtocolError
            If it streams a NatNet version other than 3.x.
        """
        info = parse_server_info(self._request(NAT_CONNECT, pack_sender(), NAT_SERVERINFO,
                                               "NAT_SERVERINFO", timeout_s))
        if info.natnet_version[0] != 3:
            raise ProtocolError("NAT_SERVERINFO", f"server streams NatNet "
                                f"{'.'.join(map(str, info.natnet_version))}, this client "
                                "decodes 3.x; set Motive's bitstream version to 3.1")
        self.server_info = info
        log.info("natnet: connected to %s (%s %s, NatNet %s)", self.peer, info.app_name,
                 ".".join(map(str, info.app_version)), ".".join(map(str, info.natnet_version)))
        return info

    def request_model_defs(self, timeout_s: float = 2.0) -> ModelDefs:
        """``NAT_REQUEST_MODELDEF`` -> :class:`ModelDefs` (also kept in :attr:`model_defs`)."""
        defs = parse_model_defs(self._request(NAT_REQUEST_MODELDEF, b"", NAT_MODELDEF,
                                              "NAT_MODELDEF", timeout_s))
        if not defs.complete:
            log.info("natnet: model definitions end with a data set type we skip; "
                     "rigid bodies read so far: %s", defs.rigid_bodies)
        self.model_defs = defs
        return defs

    def send_connect(self) -> None:
        """Send one ``NAT_CONNECT`` without waiting (re-connecting after a silence)."""
        if self._cmd is not None:
            self._cmd.sendto(pack_packet(NAT_CONNECT, pack_sender()), self.server)

    def keepalive(self) -> None:
        """Send one ``NAT_KEEPALIVE``."""
        if self._cmd is not None:
            self._cmd.sendto(pack_packet(NAT_KEEPALIVE), self.server)

    def frame_age_s(self, now: float | None = None) -> float:
        """Seconds since the last valid frame (``inf`` before the first)."""
        return (time.monotonic() if now is None else now) - self._last_frame_rx

    # -------------------------------------------------------------- receiver

    def _count(self, what: str, exc: Exception | None = None) -> None:
        self.counts[what] = self.counts.get(what, 0) + 1
        if exc is not None:
            if what not in self._warned:
                self._warned.add(what)
                log.warning("natnet: %s packet dropped: %s (counted; further ones at debug)",
                            what, exc)
            else:
                log.debug("natnet: %s packet dropped: %s", what, exc)

    def _receive(self) -> None:
        next_keepalive = time.monotonic()
        socks = [s for s in (self._cmd, self._data) if s is not None]
        while not self._stop.is_set():
            now = time.monotonic()
            if now >= next_keepalive and self.server_info is not None:
                try:
                    self.keepalive()
                except OSError as exc:
                    self._count("send_errors", exc)
                next_keepalive = now + self.keepalive_s
            try:
                ready, _, _ = select.select(socks, [], [], 0.05)
            except (OSError, ValueError):
                return                              # closed under us
            for s in ready:
                try:
                    packet, _addr = s.recvfrom(MAX_PACKET)
                except OSError:
                    continue
                self._handle(packet, time.monotonic())

    def _handle(self, packet: bytes, rx: float) -> None:
        try:
            msg_id, payload = split_packet(packet)
        except ProtocolError as exc:
            self._count("malformed", exc)
            return
        if msg_id == NAT_FRAMEOFDATA:
            try:
                frame = parse_frame(payload)
            except ProtocolError as exc:
                self._count("malformed", exc)
                return
            self.counts["frames"] += 1
            self.last_frame_number = frame.frame_number
            self._last_frame_rx = rx
            if self.on_frame is not None:
                try:
                    self.on_frame(frame, rx)
                except Exception as exc:  # noqa: BLE001 - keep receiving
                    self._count("callback_errors", exc)
            return
        with self._lock:
            waiter = self._replies.get(msg_id)
            if waiter is not None:
                self._replies[msg_id] = (bytes(payload), waiter[1])
                waiter[1].set()
                return
        if msg_id == NAT_SERVERINFO:                # answer to a reconnect (send_connect)
            try:
                self.server_info = parse_server_info(payload)
                self.counts["reconnects"] = self.counts.get("reconnects", 0) + 1
            except ProtocolError as exc:
                self._count("malformed", exc)
            return
        self._count("other")
