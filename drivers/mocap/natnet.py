"""OptiTrack NatNet client: rigid-body poses from Motive over UDP, multicast or unicast.

The packets (NatNet **3.x and 4.x** bitstreams: ``NAT_CONNECT`` /
``NAT_SERVERINFO``, ``NAT_REQUEST_MODELDEF`` / ``NAT_MODELDEF``,
``NAT_FRAMEOFDATA``, ``NAT_KEEPALIVE``, ``NAT_DISCONNECT``) are decoded and
packed by :mod:`drivers.mocap.natnet_wire`, whose docstring states the wire
format. The version decoded is the one ``NAT_SERVERINFO`` announces.

Address form
------------
``server=(host, command_port)`` (default ``127.0.0.1:1510``),
``local_ip`` (our interface: both sockets bind it in unicast, and the
multicast group is joined on it) and ``data_port`` (default 1511).
Commands always go to the server's command port (unicast). Frames:

* **multicast** (Motive's default): the data socket binds
  ``(group, data_port)`` (``SO_REUSEADDR``, so several clients on one host
  share the stream) and joins the group (``IP_ADD_MEMBERSHIP``, default
  ``239.255.42.99``) on ``local_ip``; no keep-alives are needed;
* **unicast**: the data socket binds ``(local_ip, data_port)`` and
  ``NAT_KEEPALIVE`` goes out once a second.

``multicast=None`` (the default) follows the server: ``NAT_SERVERINFO``
says whether it multicasts, to which group and data port, and the data
socket is rebound after the connect. ``True`` / ``False`` insist, and a
server that streams the other way is a :class:`~drivers.errors.ProtocolError`
naming the fix.

Timestamps: each frame's mid-exposure is mapped to the host's wall clock
(:class:`~drivers.mocap.natnet_wire.HostClock`) and set as
``FrameOfData.exposure_host_ns``; :attr:`NatNetClient.latency_s` is the last
frame's receive time minus its exposure.

Units and frames: positions [m] and quaternions in Motive's frame as
streamed (y up by default); :mod:`drivers.mocap.node` converts them to the
bus world frame.
"""

from __future__ import annotations

import dataclasses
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
    MULTICAST_GROUP,
    NAT_CONNECT,
    NAT_DISCONNECT,
    NAT_FRAMEOFDATA,
    NAT_KEEPALIVE,
    NAT_MODELDEF,
    NAT_REQUEST_MODELDEF,
    NAT_SERVERINFO,
    FrameOfData,
    HostClock,
    ModelDefs,
    ServerInfo,
    check_version,
    pack_packet,
    pack_sender,
    parse_frame,
    parse_model_defs,
    parse_server_info,
    split_packet,
)
from lfh_casadi.errors import ValidationError

log = logging.getLogger(__name__)


# ---------------------------------------------------------------- client


class NatNetClient:
    """A NatNet 3.x / 4.x client owning its two UDP sockets and receiver thread.

    Parameters
    ----------
    server
        ``(host, command port)`` of Motive.
    local_ip
        Our interface: unicast sockets bind it, the multicast group is joined on it.
    data_port
        Port our data socket binds (Motive sends frames there).
    on_frame
        ``on_frame(frame, rx_monotonic_s)``, called on the receiver thread;
        ``frame.exposure_host_ns`` is its mid-exposure on the host's wall clock.
    keepalive_s
        ``NAT_KEEPALIVE`` period [s] (unicast).
    multicast
        ``None``: as the server's ``NAT_SERVERINFO`` says; ``True``: join
        ``multicast_group``; ``False``: unicast.
    multicast_group
        The group to join when ``multicast`` is ``True`` (Motive's default
        ``239.255.42.99``); with ``None`` the server's group is used.
    """

    def __init__(self, server: tuple[str, int] = ("127.0.0.1", COMMAND_PORT),
                 local_ip: str = "127.0.0.1", data_port: int = DATA_PORT,
                 on_frame: Callable[[FrameOfData, float], None] | None = None,
                 keepalive_s: float = 1.0, multicast: bool | None = None,
                 multicast_group: str = MULTICAST_GROUP) -> None:
        self.server = (str(server[0]), int(server[1]))
        self.local_ip = local_ip
        self.data_port = int(data_port)
        self.on_frame = on_frame
        self.keepalive_s = float(keepalive_s)
        self.multicast = multicast
        self.multicast_group = multicast_group
        #: the group the data socket has joined ("" in unicast)
        self.joined_group = ""
        self.server_info: ServerInfo | None = None
        #: ``(major, minor)`` of the bitstream being decoded (None before the connect)
        self.version: tuple[int, int] | None = None
        self.clock = HostClock()
        #: receive time minus mid-exposure of the last frame [s] (nan before one)
        self.latency_s = math.nan
        self.model_defs = ModelDefs()
        self.counts: dict[str, int] = {"frames": 0, "malformed": 0, "other": 0,
                                       "callback_errors": 0, "early": 0}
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
        try:
            cmd.bind((self.local_ip, 0))
            cmd.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
            group = self.multicast_group if self.multicast else ""
            data = self._data_socket(group, self.data_port)
        except OSError:
            cmd.close()
            raise
        self._cmd, self._data = cmd, data
        self.joined_group = group
        self._stop.clear()
        self._thread = threading.Thread(target=self._receive, name="lfh-natnet", daemon=True)
        self._thread.start()

    def _data_socket(self, group: str, port: int) -> socket.socket:
        """Open a data socket: unicast on ``local_ip``, or bound to ``group`` and joined."""
        data = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            data.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            data.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
            if not group:
                data.bind((self.local_ip, port))
                return data
            try:
                mreq = socket.inet_aton(group) + socket.inet_aton(self.local_ip)
            except OSError:
                raise ValidationError("multicast_group", f"expected IPv4 addresses, got group "
                                                         f"{group!r} on {self.local_ip!r}"
                                      ) from None
            data.bind((group, port))
            data.setsockopt(socket.IPPROTO_IP, socket.IP_ADD_MEMBERSHIP, mreq)
        except OSError as exc:
            data.close()
            where = f"{group}:{port} on {self.local_ip}" if group else f"{self.local_ip}:{port}"
            raise OSError(exc.errno, f"cannot open the NatNet data socket ({where}): "
                                     f"{exc.strerror}") from exc
        except BaseException:
            data.close()
            raise
        return data

    def _rebind(self, group: str, port: int) -> None:
        """Swap the data socket (the receiver picks the new one up within 50 ms)."""
        new = self._data_socket(group, port)
        old, self._data = self._data, new
        self.joined_group, self.data_port = group, port
        if old is not None:
            old.close()
        log.info("natnet: frames from %s", f"multicast {group}:{port} on {self.local_ip}"
                 if group else f"unicast {self.local_ip}:{port}")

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
        """``NAT_CONNECT`` -> ``NAT_SERVERINFO``: the version, clock and transport to use.

        Raises
        ------
        DriverTimeout
            If the server does not answer.
        ProtocolError
            If it streams a NatNet version other than 3.x / 4.x, or multicast
            when ``multicast=False`` was asked (or unicast when ``True``).
        """
        info = parse_server_info(self._request(NAT_CONNECT, pack_sender(), NAT_SERVERINFO,
                                               "NAT_SERVERINFO", timeout_s))
        try:
            version = check_version(info.natnet_version)
        except ProtocolError:
            raise ProtocolError("NAT_SERVERINFO", f"server {self.peer} streams NatNet "
                                f"{'.'.join(map(str, info.natnet_version))}, which this "
                                "client does not decode (3.x and 4.x); set Motive's bitstream "
                                "version to 4.1 or 3.1") from None
        if self.multicast is False and info.multicast:
            raise ProtocolError("NAT_SERVERINFO", f"server {self.peer} multicasts to "
                                f"{info.multicast_group}, but unicast was asked; drop "
                                "--unicast or set Motive's transmission type to unicast")
        if self.multicast is True and info.data_port and not info.multicast:   # 3.0+ fields
            raise ProtocolError("NAT_SERVERINFO", f"server {self.peer} streams unicast, but "
                                "multicast was asked; drop --multicast or set Motive's "
                                "transmission type to multicast")
        self.version = version
        self.clock = HostClock(info.clock_hz)
        self.server_info = info
        if self.multicast is None:
            group = info.multicast_group if info.multicast else ""
            port = info.data_port or self.data_port
            if (group, port) != (self.joined_group, self.data_port):
                self._rebind(group, port)
        log.info("natnet: connected to %s (%s %s, NatNet %s, %s)", self.peer, info.app_name,
                 ".".join(map(str, info.app_version)), ".".join(map(str, info.natnet_version)),
                 f"multicast {self.joined_group}" if self.joined_group else "unicast")
        return info

    def request_model_defs(self, timeout_s: float = 2.0) -> ModelDefs:
        """``NAT_REQUEST_MODELDEF`` -> :class:`ModelDefs` (also kept in :attr:`model_defs`)."""
        payload = self._request(NAT_REQUEST_MODELDEF, b"", NAT_MODELDEF, "NAT_MODELDEF",
                                timeout_s)
        first = self.version or (3, 1)
        try:
            defs = parse_model_defs(payload, first)
        except ProtocolError:                   # another bitstream than announced (see frames)
            for candidate in ((3, 1), (4, 1), (4, 0)):
                if candidate == first:
                    continue
                try:
                    defs = parse_model_defs(payload, candidate)
                except ProtocolError:
                    continue
                log.warning("natnet: model definitions decode as NatNet %d.%d, not the "
                            "announced %d.%d", *candidate, *first)
                break
            else:
                raise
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
        """Send one ``NAT_KEEPALIVE`` (unicast servers drop clients that stop)."""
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
        while not self._stop.is_set():
            now = time.monotonic()
            if now >= next_keepalive and self.server_info is not None and not self.joined_group:
                try:
                    self.keepalive()
                except OSError as exc:
                    self._count("send_errors", exc)
                next_keepalive = now + self.keepalive_s
            socks = [s for s in (self._cmd, self._data) if s is not None]
            try:
                ready, _, _ = select.select(socks, [], [], 0.05)
            except (OSError, ValueError):
                if self._stop.is_set() or self._cmd is None:
                    return                          # closed under us
                continue                            # the data socket was swapped
            for s in ready:
                try:
                    packet, _addr = s.recvfrom(MAX_PACKET)
                except OSError:
                    continue
                self._handle(packet, time.monotonic(), time.time_ns())

    def _other_version(self, payload: memoryview, failed: tuple[int, int]) -> FrameOfData | None:
        """Decode a frame that failed as ``failed`` with the other layouts; adopt the one that fits.

        Motive can stream another bitstream than the NatNet version its
        ``NAT_SERVERINFO`` announces (Motive 3 set to stream 3.1). A frame
        that decodes completely (every count, every 4.1 size and no trailing
        bytes) under another layout switches the decoder to it (counted,
        ``version_switch``, and logged once).
        """
        for candidate in ((3, 1), (4, 1), (4, 0)):
            if candidate == failed:
                continue
            try:
                frame = parse_frame(payload, candidate)
            except ProtocolError:
                continue
            self.version = candidate
            self._count("version_switch", ProtocolError(
                "NAT_FRAMEOFDATA", f"frames decode as NatNet {candidate[0]}.{candidate[1]}, "
                f"not the announced {failed[0]}.{failed[1]}; decoding them as "
                f"{candidate[0]}.{candidate[1]} from now on"))
            return frame
        return None

    def _handle(self, packet: bytes, rx: float, rx_wall_ns: int | None = None) -> None:
        try:
            msg_id, payload = split_packet(packet)
        except ProtocolError as exc:
            self._count("malformed", exc)
            return
        if msg_id == NAT_FRAMEOFDATA:
            version = self.version
            if version is None:                     # before NAT_SERVERINFO: layout unknown
                self.counts["early"] += 1
                return
            try:
                frame = parse_frame(payload, version)
            except ProtocolError as exc:
                frame = self._other_version(payload, version)
                if frame is None:
                    self._count("malformed", exc)
                    return
            wall_ns = time.time_ns() if rx_wall_ns is None else rx_wall_ns
            self.clock.update(frame, wall_ns * 1e-9)
            exposure_ns = int(round(self.clock.exposure_s(frame, wall_ns * 1e-9) * 1e9))
            exposure_ns = min(exposure_ns, wall_ns)     # never after its own reception
            self.latency_s = (wall_ns - exposure_ns) * 1e-9
            frame = dataclasses.replace(frame, exposure_host_ns=exposure_ns)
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
                info = parse_server_info(payload)
                self.version = check_version(info.natnet_version)
                if info.clock_hz != self.clock.clock_hz:
                    self.clock = HostClock(info.clock_hz)
                self.server_info = info
                self.counts["reconnects"] = self.counts.get("reconnects", 0) + 1
            except ProtocolError as exc:
                self._count("malformed", exc)
            return
        self._count("other")
