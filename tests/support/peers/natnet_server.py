"""A NatNet 3.x / 4.x server on loopback, unicast or multicast, standing in for Motive.

It speaks the packets :mod:`drivers.mocap.natnet` documents, packed here on their
own (struct formats written from the NatNet 3.x and 4.x bitstreams as the
NatNet SDK's ``NatNetClient.py`` reads them, not the client's code), so a test
exercises the real wire format:

* command port (UDP, ``127.0.0.1:<port>``): answers ``NAT_CONNECT`` (0) with
  ``NAT_SERVERINFO`` (1), ``NAT_REQUEST_MODELDEF`` (4) with ``NAT_MODELDEF``
  (5), counts ``NAT_KEEPALIVE`` (10), forgets the client on
  ``NAT_DISCONNECT`` (9);
* data: once a client connected, ``NAT_FRAMEOFDATA`` (7) at ``rate_hz`` to
  ``(client ip, data_port)``, with a marker set, "other" markers, the rigid
  bodies, an empty skeleton, one labeled marker, no force plates or devices,
  the timing tail and an end-of-data tag. **4.0** adds the precision
  timestamp to the tail and marker names to the rigid-body descriptions;
  **4.1** adds an ``int32`` byte size after every frame section count and
  after every model-definition type, and an assets section (one asset with
  a rigid body and a marker, which a client must skip);
* **multicast** (``multicast=True``): frames go to ``(group, data_port)``
  from a socket with ``IP_MULTICAST_IF`` 127.0.0.1, loop on and TTL 0 (they
  never leave the host), whether or not a client connected, as Motive does;
  ``NAT_SERVERINFO`` says so (is-multicast flag and group);
* clocks: a high-resolution clock of ``clock_hz`` ticks/s with its own
  origin; each frame's mid-exposure is ``latency_s`` before its transmit
  stamp, and the truth (the exposure on this host's wall clock) is logged
  in :attr:`NatNetServer.exposure_wall_ns` by frame number.

``pause()`` stops answering and streaming (a server that vanishes),
``send_raw()`` injects arbitrary datagrams on the data port, ``follow()``
makes a body's position a function of its frame's mid-exposure time (a
moving body seen exactly when the frame is exposed).

Run alone: ``python tests/support/peers/natnet_server.py --port 1510`` streams a
body circling the origin (``--version 4.1 --multicast`` for Motive 3's default).
"""

from __future__ import annotations

import argparse
import math
import select
import socket
import struct
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

from tests.support.peers.threaded import ThreadedPeer


@dataclass
class Body:
    """A rigid body the server streams (Motive frame: y up)."""

    id: int
    name: str
    pos_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    quat_xyzw: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 1.0)
    tracked: bool = True
    mean_error_m: float = 0.0002


def _cstr(s: str) -> bytes:
    return s.encode() + b"\0"


def _packet(msg_id: int, payload: bytes) -> bytes:
    return struct.pack("<HH", msg_id, len(payload)) + payload


class NatNetServer(ThreadedPeer):
    """See the module docstring.

    Parameters
    ----------
    bodies
        The rigid bodies to stream.
    port
        Command port on 127.0.0.1 (0: any free port, see :attr:`port`).
    data_port
        Where frames are sent on the client's address.
    rate_hz
        Frame rate.
    natnet_version
        Version announced in ``NAT_SERVERINFO`` and streamed (3.x, 4.0, 4.1).
    extra_model_types
        Add a force plate to ``NAT_MODELDEF``.
    multicast, group
        Stream to this multicast group instead of the client's address.
    latency_s
        Mid-exposure to transmit [s] (Motive's own latency).
    clock_hz
        High-resolution clock rate (``HighResClockFrequency``).
    announced_version
        Version ``NAT_SERVERINFO`` announces if not the streamed one (a Motive
        3 set to stream 3.1 still announces 4.x).
    """

    def __init__(self, bodies: list[Body], port: int = 0, data_port: int = 1511,
                 rate_hz: float = 120.0, natnet_version: tuple[int, int, int, int] = (3, 1, 0, 0),
                 extra_model_types: bool = False, multicast: bool = False,
                 group: str = "239.255.42.99", latency_s: float = 0.004,
                 clock_hz: int = 10_000_000,
                 announced_version: tuple[int, int, int, int] | None = None) -> None:
        self.bodies = {b.id: b for b in bodies}
        self.data_port = data_port
        self.rate_hz = rate_hz
        self.natnet_version = natnet_version
        self.announced_version = announced_version or natnet_version
        self.extra_model_types = extra_model_types
        self.multicast = multicast
        self.group = group
        self.latency_s = latency_s
        self.clock_hz = clock_hz
        self._clock_origin = time.monotonic() - 4321.0     # the server's clock: its own origin
        #: frame number -> its mid-exposure on this host's wall clock [ns]
        self.exposure_wall_ns: dict[int, int] = {}
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", port))
        self.port = self.sock.getsockname()[1]
        self.mcast = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.mcast.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_IF,
                              socket.inet_aton("127.0.0.1"))
        self.mcast.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_LOOP, 1)
        self.mcast.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_TTL, 0)
        self.client: tuple[str, int] | None = None
        self.frame_number = 0
        self.frames_sent = 0
        self.keepalives = 0
        self.connects = 0
        self.paused = False
        self._followers: dict[int, Callable[[float], tuple[float, float, float]]] = {}
        self._lock = threading.Lock()
        super().__init__("natnet-server")

    def _close(self) -> None:
        self.sock.close()
        self.mcast.close()

    @property
    def v41(self) -> bool:
        """Whether the stream has 4.1's section sizes."""
        return tuple(self.natnet_version[:2]) >= (4, 1)

    def _ticks(self, t_monotonic: float) -> int:
        return int((t_monotonic - self._clock_origin) * self.clock_hz)

    def _section(self, count: int, body: bytes) -> bytes:
        """A frame section: count, 4.1's byte size, items."""
        size = struct.pack("<i", len(body)) if self.v41 else b""
        return struct.pack("<i", count) + size + body

    def pause(self, paused: bool = True, forget_client: bool = True) -> None:
        """Stop (or resume) answering and streaming; a restart forgets the client."""
        self.paused = paused
        if paused and forget_client:
            self.client = None

    def set_body(self, rb_id: int, **kw: object) -> None:
        """Change fields of a streamed body (pos_m, quat_xyzw, tracked, ...)."""
        with self._lock:
            for k, v in kw.items():
                setattr(self.bodies[rb_id], k, v)

    def follow(self, rb_id: int,
               where: Callable[[float], tuple[float, float, float]] | None) -> None:
        """Stream body ``rb_id`` at ``where(t)``, ``t`` its frame's mid-exposure.

        ``t`` is ``time.monotonic``, the position Motive's frame; ``where`` None: the
        body is back at its fixed ``pos_m``.
        """
        with self._lock:
            if where is None:
                self._followers.pop(rb_id, None)
            else:
                self._followers[rb_id] = where

    def send_raw(self, data: bytes) -> None:
        """One datagram to the client's data port or the group (malformed-packet tests)."""
        if self.multicast:
            self.mcast.sendto(data, (self.group, self.data_port))
        elif self.client is not None:
            self.sock.sendto(data, (self.client[0], self.data_port))

    # -------------------------------------------------------------- packets

    def server_info(self) -> bytes:
        """The ``NAT_SERVERINFO`` packet."""
        sender = b"Motive".ljust(256, b"\0") + bytes((2, 2, 0, 0)) + bytes(self.announced_version)
        group = [int(b) for b in self.group.split(".")]
        extra = struct.pack("<QHB4B", self.clock_hz, self.data_port, 1 if self.multicast else 0,
                            *group)
        return _packet(1, sender + extra)

    def _model(self, kind: int, body: bytes) -> bytes:
        size = struct.pack("<i", len(body)) if self.v41 else b""
        return struct.pack("<i", kind) + size + body

    def model_defs(self) -> bytes:
        """The ``NAT_MODELDEF`` packet: a marker set and the rigid bodies."""
        items = [self._model(0, _cstr("all") + struct.pack("<i", 2) + _cstr("m1") + _cstr("m2"))]
        names = self.natnet_version[0] >= 4
        with self._lock:
            for b in self.bodies.values():
                markers = 3
                items.append(self._model(
                    1, _cstr(b.name) + struct.pack("<ii3f", b.id, -1, 0.0, 0.0, 0.0)
                    + struct.pack("<i", markers)
                    + struct.pack(f"<{3 * markers}f", *([0.01] * 3 * markers))
                    + struct.pack(f"<{markers}i", *range(markers))
                    + (b"".join(_cstr(f"{b.name}_m{i}") for i in range(markers)) if names
                       else b"")))
        if self.extra_model_types:        # a force plate: before 4.1 the client stops here
            items.append(self._model(3, b"\x01\x02\x03"))
        if self.extra_model_types and self.v41:   # ... and a body after it, found by sizes
            items.append(self._model(1, _cstr("late") + struct.pack("<ii3fi", 99, -1, 0, 0, 0,
                                                                     0)))
        return _packet(5, struct.pack("<i", len(items)) + b"".join(items))

    def frame(self) -> bytes:
        """The next ``NAT_FRAMEOFDATA`` packet."""
        self.frame_number += 1
        out = [struct.pack("<i", self.frame_number)]
        out.append(self._section(1, _cstr("all") + struct.pack("<i", 2)
                                 + struct.pack("<6f", 0.1, 0.2, 0.3, 0.4, 0.5, 0.6)))  # marker set
        out.append(self._section(1, struct.pack("<3f", 9.0, 9.0, 9.0)))        # other markers
        t_exposure = time.monotonic() - self.latency_s
        with self._lock:
            for rb_id, where in self._followers.items():
                self.bodies[rb_id].pos_m = where(t_exposure)
            bodies = list(self.bodies.values())
            out.append(self._section(len(bodies), b"".join(
                struct.pack("<i3f4ffh", b.id, *b.pos_m, *b.quat_xyzw, b.mean_error_m,
                            1 if b.tracked else 0) for b in bodies)))
        out.append(self._section(1, struct.pack("<ii", 77, 0)))               # empty skeleton
        if self.v41:                       # one asset: a rigid body and a marker (skipped)
            asset = (struct.pack("<ii", 500, 1)
                     + struct.pack("<i3f4ffh", 501, 7.0, 7.0, 7.0, 0, 0, 0, 1, 0.001, 1)
                     + struct.pack("<i", 1) + struct.pack("<i3ffhf", 502, 1, 2, 3, 0.01, 0, 0))
            out.append(self._section(1, asset))
        out.append(self._section(1, struct.pack("<i3ffhf", 5, 1.0, 2.0, 3.0, 0.014, 0,
                                                0.0001)))                     # labeled marker
        out.append(self._section(0, b""))                                     # force plates
        out.append(self._section(0, b""))                                     # devices
        now = time.monotonic()
        wall = time.time_ns()
        transmit = self._ticks(now)
        exposure = transmit - int(self.latency_s * self.clock_hz)
        received = exposure + int(0.5 * self.latency_s * self.clock_hz)
        self.exposure_wall_ns[self.frame_number] = wall - int(self.latency_s * 1e9)
        if len(self.exposure_wall_ns) > 5000:
            self.exposure_wall_ns.pop(min(self.exposure_wall_ns))
        out.append(struct.pack("<IIdQQQ", 0, 0, self.frame_number / self.rate_hz, exposure,
                               received, transmit))
        if self.natnet_version[0] >= 4:
            out.append(struct.pack("<II", int(wall // 1_000_000_000), 0))   # precision time
        out.append(struct.pack("<h", 0))                                      # params
        out.append(struct.pack("<i", 0))                                      # end of data
        return _packet(7, b"".join(out))

    # -------------------------------------------------------------- loop

    def _run(self) -> None:
        period = 1.0 / self.rate_hz
        next_frame = time.monotonic()
        while not self._stop.is_set():
            timeout = max(0.0, next_frame - time.monotonic())
            try:
                ready, _, _ = select.select([self.sock], [], [], timeout)
            except (OSError, ValueError):
                return
            if ready:
                try:
                    data, addr = self.sock.recvfrom(65536)
                except OSError:
                    continue
                if not self.paused:
                    self._command(data, addr)
            now = time.monotonic()
            if now >= next_frame:
                next_frame += period
                if next_frame < now:
                    next_frame = now + period
                if self.paused:
                    continue
                try:
                    if self.multicast:          # Motive multicasts whether or not anyone listens
                        self.mcast.sendto(self.frame(), (self.group, self.data_port))
                        self.frames_sent += 1
                    elif self.client is not None:
                        self.sock.sendto(self.frame(), (self.client[0], self.data_port))
                        self.frames_sent += 1
                except OSError:
                    pass

    def _command(self, data: bytes, addr: tuple[str, int]) -> None:
        if len(data) < 4:
            return
        msg_id, n = struct.unpack_from("<HH", data)
        if n != len(data) - 4:
            return
        if msg_id == 0:
            self.connects += 1
            self.client = addr
            self.sock.sendto(self.server_info(), addr)
        elif msg_id == 4:
            self.sock.sendto(self.model_defs(), addr)
        elif msg_id == 10:
            self.keepalives += 1
        elif msg_id == 9:
            self.client = None
        else:
            self.sock.sendto(_packet(100, b""), addr)


def main() -> None:
    """Stream one body circling the origin until Ctrl-C."""
    p = argparse.ArgumentParser(description="NatNet 3.x / 4.x test server on 127.0.0.1")
    p.add_argument("--port", type=int, default=1510)
    p.add_argument("--data-port", type=int, default=1511)
    p.add_argument("--version", default="3.1", help="NatNet version streamed (3.1, 4.0, 4.1)")
    p.add_argument("--multicast", action="store_true", help="stream to 239.255.42.99")
    args = p.parse_args()
    body = Body(1, "drone")
    major, minor = (int(v) for v in args.version.split("."))
    with NatNetServer([body], args.port, args.data_port, natnet_version=(major, minor, 0, 0),
                      multicast=args.multicast) as srv:
        print(f"natnet test server on 127.0.0.1:{srv.port}", flush=True)
        t0 = time.monotonic()
        try:
            while True:
                a = time.monotonic() - t0
                srv.set_body(1, pos_m=(math.cos(a), 1.0, math.sin(a)))
                time.sleep(0.01)
        except KeyboardInterrupt:
            pass


if __name__ == "__main__":
    main()
