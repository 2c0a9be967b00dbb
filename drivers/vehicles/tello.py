r"""Tello SDK client over UDP: commands, ``rc`` velocity, state packets (no bus code).

Wire format (Tello SDK 1.3 / 2.0, plain ASCII over UDP)
------------------------------------------------------
* **Commands** go to the drone at ``192.168.10.1:8889`` from any local port;
  the drone answers each one to the sender's address: ``ok``, ``error ...``
  (``error Not joystick``, ``error Motor stop``, ...), or a value for a
  query (``battery?`` → ``87``). ``command`` enters SDK mode and must come
  first; the drone starts streaming state after it.
* **rc a b c d** sets the four stick channels, integers in ``-100..100``:
  ``a`` left(-)/right(+), ``b`` back(-)/forward(+), ``c`` down(-)/up(+),
  ``d`` yaw counter-clockwise(-)/clockwise(+). It gets no reply (some
  firmwares answer ``ok``; a stray reply is ignored). The drone keeps the last
  ``rc`` until a new one arrives; ``rc 0 0 0 0`` hovers.
* **State** packets arrive at 10 Hz on UDP port ``8890`` of the commanding
  host: ``key:value;`` pairs ending in ``\r\n``, e.g.
  ``pitch:0;roll:0;yaw:12;vgx:3;vgy:0;vgz:0;templ:60;temph:62;tof:10;h:0;
  bat:87;baro:41.37;time:0;agx:0.00;agy:0.00;agz:-1000.00;`` (SDK 2.0 adds
  ``mid;x;y;z;mpry`` for mission pads). Units: angles [deg], ``vg*`` [dm/s]
  (the SDK leaves this unit unstated), ``tof``/``h`` [cm], ``bat`` [%], ``baro`` [m], ``time`` [s]
  of motor run time, ``ag*`` [mg].

Address form
------------
``(ip, port)`` pairs, each configurable: ``remote=("192.168.10.1", 8889)``
(the drone), ``local=("0.0.0.0", 0)`` (our command socket; any free port,
the drone replies to it) and ``state=("0.0.0.0", 8890)`` (the drone sends
state to port 8890 of whatever host sent ``command``). Unlike the popular
Python Tello library, nothing is bound at import: each :class:`TelloClient`
owns its two sockets and its receive thread, so two clients (two drones,
or a driver next to a test peer on ``127.0.0.1``) run in one machine.

The packet formats and the frame mapping (:func:`~drivers.vehicles.tello_wire.parse_state`,
:func:`~drivers.vehicles.tello_wire.world_to_rc`,
:func:`~drivers.vehicles.tello_wire.tello_to_world`) are
:mod:`drivers.vehicles.tello_wire`.
"""

from __future__ import annotations

import logging
import math
import queue
import selectors
import socket
import threading
import time
from collections.abc import Callable

import numpy as np

from drivers.errors import CommandRejected, DriverTimeout
from drivers.vehicles.tello_wire import TelloState, parse_state
from lfh_casadi.errors import ValidationError

log = logging.getLogger(__name__)

#: Default addresses of a Tello on its own Wi-Fi.
TELLO_IP = "192.168.10.1"
COMMAND_PORT = 8889
STATE_PORT = 8890

#: Largest datagram read [bytes]; state packets are ~150 bytes.
MAX_DATAGRAM = 2048
#: Commands that move the drone and take seconds to answer.
MOTION_COMMANDS = ("takeoff", "land", "up", "down", "left", "right", "forward", "back",
                   "cw", "ccw", "flip", "go", "curve")


# ---------------------------------------------------------------- client


class TelloClient:
    """One Tello over UDP: owns a command socket, a state socket and a receive thread.

    Parameters
    ----------
    remote
        The drone's command address ``(ip, port)``.
    local
        Where our command socket binds; port 0 picks a free one.
    state
        Where the state socket binds (the drone sends to port 8890).
    reply_timeout_s
        Wait for the reply to a plain command or query [s].
    motion_timeout_s
        Wait for the reply to a motion command (``takeoff``, ``land``...) [s].
    retries
        Extra sends of a command that got no reply in time.
    on_state
        Called as ``on_state(state, t_monotonic)`` on the receive thread for
        every valid state packet (keep it short; it must not raise).

    Examples
    --------
    >>> with TelloClient(remote=("127.0.0.1", 9889)) as tello:   # doctest: +SKIP
    ...     tello.takeoff()
    ...     tello.rc(0, 20, 0, 0)
    """

    def __init__(self, remote: tuple[str, int] = (TELLO_IP, COMMAND_PORT),
                 local: tuple[str, int] = ("0.0.0.0", 0),
                 state: tuple[str, int] = ("0.0.0.0", STATE_PORT),
                 reply_timeout_s: float = 1.0, motion_timeout_s: float = 10.0,
                 retries: int = 2,
                 on_state: Callable[[TelloState, float], None] | None = None) -> None:
        self.remote = _address("remote", remote)
        self.local = _address("local", local, allow_zero=True)
        self.state_address = _address("state", state, allow_zero=True)
        for name, value in (("reply_timeout_s", reply_timeout_s),
                            ("motion_timeout_s", motion_timeout_s)):
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
                raise ValidationError(name, f"expected a positive number of seconds, "
                                            f"got {value!r}")
        if isinstance(retries, bool) or not isinstance(retries, int) or retries < 0:
            raise ValidationError("retries", f"expected an int >= 0, got {retries!r}")
        self.reply_timeout_s = float(reply_timeout_s)
        self.motion_timeout_s = float(motion_timeout_s)
        self.retries = retries
        self.on_state = on_state
        self.flying = False
        #: counters: state packets good/bad, stray replies, rc sent
        self.counts = {"state": 0, "state_bad": 0, "stray_replies": 0, "rc": 0}
        self._cmd_sock: socket.socket | None = None
        self._state_sock: socket.socket | None = None
        self._replies: queue.Queue[str] = queue.Queue()
        self._cmd_lock = threading.Lock()
        self._state_lock = threading.Lock()
        self._latest: tuple[TelloState, float] | None = None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._expecting = False

    def __repr__(self) -> str:
        return f"TelloClient(remote={self.remote}, local={self.local}, state={self.state_address})"

    # ------------------------------------------------------------ lifecycle

    def open(self) -> None:
        """Bind both sockets and start the receive thread."""
        if self._thread is not None:
            return
        cmd = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        st = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            cmd.bind(self.local)
            st.bind(self.state_address)
        except OSError as exc:
            cmd.close()
            st.close()
            raise OSError(exc.errno, f"cannot bind the Tello sockets (command {self.local}, "
                                     f"state {self.state_address}): {exc.strerror}; is another "
                                     f"Tello program running? pick other ports") from exc
        self._cmd_sock, self._state_sock = cmd, st
        self.local = cmd.getsockname()
        self.state_address = st.getsockname()
        self._stop.clear()
        self._thread = threading.Thread(target=self._receive, name="tello-rx", daemon=True)
        self._thread.start()

    def close(self, timeout_s: float = 1.0) -> None:
        """Stop the receive thread (bounded wait) and close the sockets."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout_s)
            if self._thread.is_alive():
                log.warning("tello receive thread did not stop within %.1f s", timeout_s)
            self._thread = None
        for sock in (self._cmd_sock, self._state_sock):
            if sock is not None:
                sock.close()
        self._cmd_sock = self._state_sock = None

    def __enter__(self) -> TelloClient:
        self.open()
        try:
            self.connect()
        except BaseException:
            self.close()
            raise
        return self

    def __exit__(self, *exc: object) -> None:
        try:
            if self.flying:
                self.safe_land()
        finally:
            self.close()

    # ------------------------------------------------------------ commands

    def send(self, command: str, timeout_s: float | None = None,
             retries: int | None = None) -> str:
        """Send a command and return the drone's reply.

        Parameters
        ----------
        command
            SDK command text, e.g. ``"takeoff"``, ``"speed 50"``, ``"battery?"``.
        timeout_s
            Wait per attempt [s]; by default ``motion_timeout_s`` for motion
            commands and ``reply_timeout_s`` otherwise.
        retries
            Extra attempts after a timeout (default :attr:`retries`).

        Raises
        ------
        DriverTimeout
            If no reply came after every attempt.
        CommandRejected
            If the reply starts with ``error`` (or is ``unknown command``).
        """
        sock = self._require_open()
        word = command.split(" ", 1)[0]
        if timeout_s is None:
            timeout_s = self.motion_timeout_s if word in MOTION_COMMANDS else self.reply_timeout_s
        retries = self.retries if retries is None else retries
        data = command.encode("ascii")
        with self._cmd_lock:
            self._drain()
            self._expecting = True
            try:
                for attempt in range(1, retries + 2):
                    sock.sendto(data, self.remote)
                    try:
                        reply = self._replies.get(timeout=timeout_s)
                    except queue.Empty:
                        log.debug("tello: no reply to %r (attempt %d)", command, attempt)
                        continue
                    low = reply.lower()
                    if low.startswith("error") or low.startswith("unknown command"):
                        raise CommandRejected(command, reply)
                    return reply
            finally:
                self._expecting = False
        raise DriverTimeout(f"reply to {command!r}", timeout_s * (retries + 1),
                            f"{self.remote[0]}:{self.remote[1]}", retries + 1)

    def connect(self) -> None:
        """Enter SDK mode (``command``); the drone then streams state."""
        self.send("command")

    def takeoff(self) -> None:
        """Take off (blocks until the drone answers, up to ``motion_timeout_s``)."""
        self.send("takeoff")
        self.flying = True

    def land(self) -> None:
        """Land (blocks until the drone answers)."""
        self.send("land")
        self.flying = False

    def safe_land(self) -> bool:
        """Hover, then land; log instead of raising. Whether the drone said ``ok``."""
        try:
            self.hover()
            self.land()
            return True
        except (DriverTimeout, CommandRejected, OSError) as exc:
            log.error("tello: landing failed: %s", exc)
            return False

    def emergency(self) -> None:
        """Stop the motors at once (the drone falls); no reply is awaited."""
        self._require_open().sendto(b"emergency", self.remote)
        self.flying = False

    def battery_pct(self) -> int:
        """Battery level [%] (the ``battery?`` query)."""
        reply = self.send("battery?")
        try:
            return int(float(reply))
        except ValueError:
            raise ValidationError("battery?", f"expected a number, got {reply!r}") from None

    def rc(self, a: int, b: int, c: int, d: int) -> None:
        """Send ``rc a b c d`` (right, forward, up, clockwise yaw; each -100..100).

        Raises
        ------
        ValidationError
            If a channel is not an int in ``-100..100``.
        """
        for name, v in zip("abcd", (a, b, c, d), strict=True):
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or not -100 <= v <= 100:
                raise ValidationError(f"rc.{name}", f"expected an int in [-100, 100], got {v!r}")
        self._require_open().sendto(f"rc {int(a)} {int(b)} {int(c)} {int(d)}".encode("ascii"),
                                    self.remote)
        self.counts["rc"] += 1

    def hover(self) -> None:
        """``rc 0 0 0 0``: stop and hold position."""
        self.rc(0, 0, 0, 0)

    # ------------------------------------------------------------ state

    @property
    def latest_state(self) -> tuple[TelloState, float] | None:
        """The newest valid state packet and its receive time (``time.monotonic``)."""
        with self._state_lock:
            return self._latest

    def state_age_s(self, now: float | None = None) -> float:
        """Seconds since the last valid state packet (``inf`` if none yet)."""
        latest = self.latest_state
        if latest is None:
            return math.inf
        return (time.monotonic() if now is None else now) - latest[1]

    # ------------------------------------------------------------ internals

    def _require_open(self) -> socket.socket:
        if self._cmd_sock is None:
            raise ValidationError("client", "the TelloClient is not open; use open() or 'with'")
        return self._cmd_sock

    def _drain(self) -> None:
        while True:
            try:
                self._replies.get_nowait()
            except queue.Empty:
                return

    def _receive(self) -> None:
        sel = selectors.DefaultSelector()
        cmd, st = self._cmd_sock, self._state_sock
        assert cmd is not None and st is not None  # set by open() before the thread starts
        sel.register(cmd, selectors.EVENT_READ, "cmd")
        sel.register(st, selectors.EVENT_READ, "state")
        try:
            while not self._stop.is_set():
                for key, _ in sel.select(timeout=0.1):
                    try:
                        data, _addr = key.fileobj.recvfrom(MAX_DATAGRAM)  # type: ignore[union-attr]
                    except OSError:
                        continue  # e.g. ICMP port unreachable after a send: not fatal
                    if key.data == "cmd":
                        self._on_reply(data)
                    else:
                        self._on_state(data)
        finally:
            sel.close()

    def _on_reply(self, data: bytes) -> None:
        reply = data.decode("ascii", errors="replace").strip()
        if self._expecting:
            self._replies.put(reply)
        else:
            self.counts["stray_replies"] += 1
            log.debug("tello: stray reply %r", reply)

    def _on_state(self, data: bytes) -> None:
        try:
            state = parse_state(data)
        except ValidationError as exc:
            self.counts["state_bad"] += 1
            if self.counts["state_bad"] == 1:
                log.warning("tello: dropping malformed state packets (%s); counted", exc)
            return
        now = time.monotonic()
        with self._state_lock:
            self._latest = (state, now)
        self.counts["state"] += 1
        if self.on_state is not None:
            try:
                self.on_state(state, now)
            except Exception:  # noqa: BLE001 - a callback must not kill the receive thread
                log.exception("tello: on_state callback failed")


def _address(name: str, value: tuple[str, int], allow_zero: bool = False) -> tuple[str, int]:
    try:
        ip, port = value
    except (TypeError, ValueError):
        raise ValidationError(name, f"expected an (ip, port) pair, got {value!r}") from None
    lo = 0 if allow_zero else 1
    if not isinstance(ip, str) or isinstance(port, bool) or not isinstance(port, int) or not (
            lo <= port <= 65535):
        raise ValidationError(name, f"expected (ip str, port int in [{lo}, 65535]), "
                                    f"got {value!r}")
    return ip, port
