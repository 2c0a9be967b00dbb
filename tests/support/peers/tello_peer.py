"""A Tello-protocol UDP peer: answers SDK commands and streams state at 10 Hz.

It speaks the real wire format (see :mod:`drivers.vehicles.tello`) on loopback: ASCII
commands on its command port, replies to the sender's address (``ok``,
``error ...``, ``unknown command: ...``, a number for ``battery?``), no reply
to ``rc``, and ``key:value;`` state strings at ``state_rate_hz`` to port
``state_port`` of whoever sent ``command``. It "flies": stick values set a
body velocity (stick 100 = ``full_scale_m_s``), integrated with the yaw;
``vgx, vgy, vgz`` are reported in dm/s in the takeoff frame (x forward,
y right, z down) and ``yaw`` clockwise, as the driver assumes.

Everything a test checks is logged with ``time.monotonic`` stamps:
:attr:`TelloPeer.commands` (every datagram) and :attr:`TelloPeer.rc_log`.

:meth:`TelloPeer.vanish` makes the drone drop off the link as a Tello out of
WiFi range does: no reply, no state packet, no ICMP error (its socket stays
open); it hovers where it is. What the client sends meanwhile is logged in
:attr:`TelloPeer.unheard`, not acted on; :meth:`TelloPeer.reappear` ends it.
"""

from __future__ import annotations

import math
import selectors
import socket
import threading
import time

from tests.support.peers.threaded import ThreadedPeer


class TelloPeer(ThreadedPeer):
    """One simulated Tello on ``127.0.0.1`` (its own sockets and thread).

    Parameters
    ----------
    command_port
        Port the peer receives commands on (0: any free one, see :attr:`address`).
    state_port
        Port of the client that state packets go to.
    state_rate_hz
        State packet rate.
    takeoff_s
        Delay of the ``ok`` to ``takeoff`` and ``land`` [s].
    full_scale_m_s
        Speed of stick 100 [m/s].
    ignore
        Commands (first word) the peer never answers (simulated lost replies).
    drop_first
        Number of first datagrams of each command word that are dropped.
    """

    def __init__(self, command_port: int = 0, state_port: int = 8890,
                 state_rate_hz: float = 10.0, takeoff_s: float = 0.1,
                 full_scale_m_s: float = 1.0, ignore: tuple[str, ...] = (),
                 drop_first: int = 0, battery_pct: int = 87) -> None:
        self.state_port = state_port
        self.state_period_s = 1.0 / state_rate_hz
        self.takeoff_s = takeoff_s
        self.full_scale_m_s = full_scale_m_s
        self.ignore = set(ignore)
        self.drop_first = drop_first
        self.battery_pct = battery_pct
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", command_port))
        self.address = self.sock.getsockname()
        self.out = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.commands: list[tuple[float, str]] = []
        self.rc_log: list[tuple[float, tuple[int, int, int, int]]] = []
        self.sdk_mode = False
        self.flying = False
        self.landed_at: float | None = None
        self.rc = (0, 0, 0, 0)
        self.pos_m = [0.0, 0.0, 0.0]   # takeoff frame x forward, y right, z down
        self.vel_m_s = [0.0, 0.0, 0.0]
        self.yaw_deg = 0.0
        #: (time.monotonic, position, velocity) after each integration step
        self._kinematics = (time.monotonic(), (0.0, 0.0, 0.0), (0.0, 0.0, 0.0))
        self.extra_packets: list[bytes] = []   # sent once, before the next state packet
        #: datagrams that arrived while vanished (``time.monotonic``, text), never acted on
        self.unheard: list[tuple[float, str]] = []
        self.vanished = False
        self._client: tuple[str, int] | None = None
        self._pending: list[tuple[float, str, tuple[str, int]]] = []
        self._seen: dict[str, int] = {}
        self._lock = threading.Lock()
        super().__init__("tello-peer")

    def _close(self) -> None:
        self.sock.close()
        self.out.close()

    def words(self) -> list[str]:
        """First word of every received command, in order."""
        with self._lock:
            return [c.split(" ", 1)[0] for _, c in self.commands]

    def vanish(self) -> None:
        """Drop off the link: silent from now on, hovering (see the module docstring)."""
        with self._lock:
            self.vanished = True
            self.rc = (0, 0, 0, 0)
            self._pending.clear()

    def reappear(self) -> None:
        """Come back on the link: answer commands and stream state again."""
        with self._lock:
            self.vanished = False

    def pos_at(self, t: float) -> tuple[float, float, float]:
        """The position (takeoff frame) at ``time.monotonic`` ``t``.

        The last integrated position carried at that step's velocity: exact between
        two ``rc`` commands.
        """
        t0, p, v = self._kinematics
        dt = t - t0
        return (p[0] + v[0] * dt, p[1] + v[1] * dt, p[2] + v[2] * dt)

    def heard_after(self, t: float) -> list[str]:
        """First word of every datagram received after ``t``, vanished or not."""
        with self._lock:
            return [c.split(" ", 1)[0] for ti, c in self.commands + self.unheard if ti > t]

    # ------------------------------------------------------------ internals

    def _run(self) -> None:
        sel = selectors.DefaultSelector()
        sel.register(self.sock, selectors.EVENT_READ)
        last = time.monotonic()
        next_state = last
        try:
            while not self._stop.is_set():
                for _ in sel.select(timeout=0.005):
                    try:
                        data, addr = self.sock.recvfrom(2048)
                    except OSError:
                        continue
                    self._on_command(data.decode("ascii", errors="replace").strip(), addr)
                now = time.monotonic()
                self._integrate(now - last)
                last = now
                self._kinematics = (now, tuple(self.pos_m), tuple(self.vel_m_s))
                for item in [p for p in self._pending if p[0] <= now]:
                    self._pending.remove(item)
                    self.sock.sendto(item[1].encode(), item[2])
                if now >= next_state:
                    next_state = now + self.state_period_s
                    self._send_state()
        finally:
            sel.close()

    def _reply(self, text: str, addr: tuple[str, int], delay_s: float = 0.0) -> None:
        self._pending.append((time.monotonic() + delay_s, text, addr))

    def _on_command(self, text: str, addr: tuple[str, int]) -> None:
        now = time.monotonic()
        word, _, rest = text.partition(" ")
        with self._lock:
            if self.vanished:
                self.unheard.append((now, text))
                return
            self.commands.append((now, text))
            n = self._seen.get(word, 0)
            self._seen[word] = n + 1
        if n < self.drop_first or word in self.ignore:
            return
        if word == "command":
            self.sdk_mode = True
            self._client = (addr[0], self.state_port)
            self._reply("ok", addr)
            return
        if not self.sdk_mode:
            return   # a Tello ignores everything before "command"
        if word == "rc":
            parts = rest.split()
            try:
                sticks = tuple(int(p) for p in parts)
            except ValueError:
                sticks = ()
            if len(sticks) != 4 or any(not -100 <= s <= 100 for s in sticks):
                self._reply("error", addr)
                return
            with self._lock:
                self.rc = sticks  # type: ignore[assignment]
                self.rc_log.append((now, self.rc))
            return
        if word == "takeoff":
            if self.flying:
                self._reply("error", addr, self.takeoff_s)
                return
            self.flying = True
            self.pos_m[2] = -0.8
            self._reply("ok", addr, self.takeoff_s)
        elif word == "land":
            if not self.flying:
                self._reply("error Not joystick", addr)   # what a landed Tello says
                return
            self.flying = False
            self.landed_at = now
            self.rc = (0, 0, 0, 0)
            self.pos_m[2] = 0.0
            self._reply("ok", addr, self.takeoff_s)
        elif word == "emergency":
            self.flying = False
            self.pos_m[2] = 0.0
            self._reply("ok", addr)
        elif word == "battery?":
            self._reply(str(self.battery_pct), addr)
        elif word in ("speed", "streamon", "streamoff"):
            self._reply("ok", addr)
        else:
            self._reply(f"unknown command: {word}", addr)

    def _integrate(self, dt: float) -> None:
        if not self.flying:
            self.vel_m_s = [0.0, 0.0, 0.0]
            return
        a, b, c, d = self.rc
        fs = self.full_scale_m_s
        right, forward, up = a / 100 * fs, b / 100 * fs, c / 100 * fs
        self.yaw_deg += d / 100 * 100.0 * dt   # stick 100 = 100 deg/s clockwise
        yaw = math.radians(self.yaw_deg)       # clockwise about down
        vx = math.cos(yaw) * forward - math.sin(yaw) * right
        vy = math.sin(yaw) * forward + math.cos(yaw) * right
        self.vel_m_s = [vx, vy, -up]
        for i in range(3):
            self.pos_m[i] += self.vel_m_s[i] * dt

    def _send_state(self) -> None:
        if self._client is None or self.vanished:
            return
        for extra in self.extra_packets:
            self.out.sendto(extra, self._client)
        self.extra_packets = []
        vx, vy, vz = (round(v * 10) for v in self.vel_m_s)   # dm/s
        yaw = (self.yaw_deg + 180.0) % 360.0 - 180.0
        h = round(-self.pos_m[2] * 100)
        text = (f"mid:-1;x:0;y:0;z:0;mpry:0,0,0;pitch:0;roll:0;yaw:{round(yaw)};"
                f"vgx:{vx};vgy:{vy};vgz:{vz};templ:60;temph:62;tof:{max(h, 10)};h:{h};"
                f"bat:{self.battery_pct};baro:41.37;time:0;agx:0.00;agy:0.00;agz:-1000.00;\r\n")
        try:
            self.out.sendto(text.encode("ascii"), self._client)
        except OSError:
            pass
