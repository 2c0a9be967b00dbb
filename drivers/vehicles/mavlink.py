"""MAVLink 2 client for PX4 and ArduPilot: offboard velocity setpoints, state, heartbeats.

Wire format
-----------
MAVLink 2 frames (``0xFD`` magic; the ``ardupilotmega`` dialect, a superset
of ``common``) through :mod:`pymavlink` (the ``mavlink`` extra:
``pip install -e '.[mavlink]'``), optionally signed (MAVLink 2 signing,
SHA-256 keyed, one 32-byte secret key). Sent:

* ``HEARTBEAT`` at ``heartbeat_rate_hz`` (1 Hz) from its own thread, as an
  onboard controller (``MAV_TYPE_ONBOARD_CONTROLLER``, autopilot invalid);
* ``SET_POSITION_TARGET_LOCAL_NED`` at ``setpoint_rate_hz`` (>= 20 Hz; PX4
  leaves offboard below 2 Hz, ArduPilot GUIDED times out after 3 s) from
  another thread, in ``MAV_FRAME_LOCAL_NED`` with ``type_mask`` =
  :data:`VELOCITY_YAW_RATE_MASK` (use vx, vy, vz and yaw rate; ignore
  position, acceleration and yaw);
* ``COMMAND_LONG`` only when asked (arm/disarm, ``MAV_CMD_DO_SET_MODE``,
  ``MAV_CMD_NAV_LAND``, ``MAV_CMD_SET_MESSAGE_INTERVAL``), waiting for its
  ``COMMAND_ACK``. :meth:`MavlinkClient.request_message_rates` asks for the
  telemetry rates the loop needs (an autopilot streams ``LOCAL_POSITION_NED``
  at whatever its stream settings say, e.g. 10 Hz on ArduPilot, which a
  haptic loop calls stale); a refusal or a missing ack is returned, not raised.

Ids and signing
---------------
Our ``source_system`` / ``source_component`` default to 1 / 191
(``MAV_COMP_ID_ONBOARD_COMPUTER``): a companion computer of vehicle 1, as
MAVLink recommends (same system id as its autopilot) and as mavros and
MAVSDK do. Not 255: that is the usual ground station's id, and ArduPilot's
GCS failsafe watches the heartbeats of ``SYSID_MYGCS`` (255 by default),
so a driver beating as 255 keeps that failsafe from seeing a lost ground
station. With a signing key, frames that fail verification are counted
(``bad_signature``: signed with another key; ``unsigned_rejected``: not
signed); no heartbeat within the wait then raises :class:`SigningFailed`
naming the signature instead of the addresses. Without a key, a vehicle
whose frames are signed is noted (``signed_rx``): it likely drops ours.

Read: ``HEARTBEAT`` (autopilot, type, armed, mode; its age is the link
watchdog), ``LOCAL_POSITION_NED`` (position and velocity, NED),
``ATTITUDE`` (roll, pitch, yaw and rates, FRD body in NED) and ``ODOMETRY``
(position, quaternion, velocity in ``MAV_FRAME_LOCAL_NED`` or
``MAV_FRAME_BODY_FRD``), ``COMMAND_ACK``.

Address form
------------
pymavlink connection strings: ``udpin:127.0.0.1:14540`` (listen; the
vehicle sends to us, as PX4 SITL does to 14540 for offboard APIs),
``udpout:127.0.0.1:14580`` (we send first and receive on the same socket),
``udp:`` (= ``udpin``), ``tcp:HOST:PORT``, ``tcpin:HOST:PORT``, or a serial
device (``/dev/ttyACM0``, with ``baud``).

Frames
------
The bus world frame is ENU-like (x east, y north, z up); MAVLink local is
NED (x north, y east, z down) with an FRD body. The client speaks NED;
:func:`~drivers.vehicles.mavlink_wire.world_to_ned` (its own inverse) and
:func:`~drivers.vehicles.mavlink_wire.ned_frd_to_world_flu` are the whole
mapping, with the decoded messages, in :mod:`drivers.vehicles.mavlink_wire`.

No module-level state: each :class:`MavlinkClient` owns its connection and
three threads (receive, heartbeat, setpoints), and MAVLink 2 is chosen per
connection, without pymavlink's ``MAVLINK20`` environment variable.
"""

from __future__ import annotations

import logging
import math
import queue
import re
import threading
import time
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

from drivers.errors import CommandRejected, DriverTimeout
from drivers.vehicles.mavlink_wire import (
    VELOCITY_YAW_RATE_MASK,
    Heartbeat,
    MavlinkState,
    decode_heartbeat,
    load_pymavlink,
    merge_state,
)
from lfh_casadi.errors import ValidationError

log = logging.getLogger(__name__)

#: the least setpoint rate we accept [Hz]
MIN_SETPOINT_RATE_HZ = 20.0

_ADDRESS_RE = re.compile(r"(udpin|udpout|udp|tcp|tcpin):[^:\s]+:\d{1,5}")

#: telemetry the loop needs and the rates asked for by default [Hz]
DEFAULT_MESSAGE_RATES_HZ: tuple[tuple[str, float], ...] = (("LOCAL_POSITION_NED", 50.0),
                                                           ("ATTITUDE", 50.0))
#: the usual ground station's system id (not a good id for this driver)
GCS_SYSTEM_ID = 255


class SigningFailed(DriverTimeout):
    """No heartbeat came through because the vehicle's frames failed MAVLink 2 signing.

    Parameters
    ----------
    timeout_s
        How long was waited [s].
    peer
        The connection string.
    bad_signature
        Frames signed with another key.
    unsigned
        Unsigned frames rejected (the vehicle does not sign).
    """

    def __init__(self, timeout_s: float, peer: str, bad_signature: int, unsigned: int) -> None:
        super().__init__("HEARTBEAT", timeout_s, peer)
        self.bad_signature = bad_signature
        self.unsigned = unsigned
        if bad_signature:
            why = (f"{bad_signature} frames from {peer} were signed with another key: the "
                   "signing key does not match the vehicle's; check --signing-key")
        else:
            why = (f"{unsigned} unsigned frames from {peer} were rejected: the vehicle does "
                   "not sign its messages; set up signing on it or drop --signing-key")
        self.args = (f"no valid HEARTBEAT within {timeout_s:.2f} s: MAVLink 2 signing failed; "
                     f"{why}",)


def _check_id(name: str, value: object) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or not 1 <= value <= 255:
        raise ValidationError(name, f"expected an int in 1..255, got {value!r}")
    return value


# ---------------------------------------------------------------- client


class MavlinkClient:
    """One MAVLink 2 vehicle link (see the module docstring).

    Parameters
    ----------
    address
        pymavlink connection string, e.g. ``"udpin:127.0.0.1:14540"``.
    setpoint_rate_hz
        Velocity setpoint rate, >= 20 Hz.
    heartbeat_rate_hz
        Our heartbeat rate.
    command_timeout_s
        A setpoint older than this (no :meth:`set_velocity_ned` since) is
        replaced by zero velocity: a hold. ``None`` keeps the last one.
    heartbeat_timeout_s
        Vehicle heartbeat age after which :attr:`link_ok` is false.
    source_system, source_component
        Our ids, 1..255 (1 and 191 = ``MAV_COMP_ID_ONBOARD_COMPUTER`` by
        default: a companion computer of vehicle 1; see the module docstring
        for why not 255).
    target_system, target_component
        The vehicle's ids; ``None``: taken from its first heartbeat.
    signing_key
        32-byte MAVLink 2 secret key (:func:`load_signing_key`); sign every
        message and reject unsigned or badly signed ones.
    link_id
        MAVLink 2 signing link id (0..255).
    baud
        Baud rate of a serial device.
    on_state
        Called as ``on_state(state)`` on the receive thread after every
        ``LOCAL_POSITION_NED`` or ``ODOMETRY`` (keep it short).
    """

    def __init__(self, address: str = "udpin:127.0.0.1:14540",
                 setpoint_rate_hz: float = 50.0, heartbeat_rate_hz: float = 1.0,
                 command_timeout_s: float | None = 0.5, heartbeat_timeout_s: float = 3.0,
                 source_system: int = 1, source_component: int = 191,
                 target_system: int | None = None, target_component: int | None = None,
                 signing_key: bytes | None = None, link_id: int = 0, baud: int = 57600,
                 on_state: Callable[[MavlinkState], None] | None = None) -> None:
        if not isinstance(address, str) or not (
                _ADDRESS_RE.fullmatch(address) or address.startswith(("/dev/", "COM"))):
            raise ValidationError("address", f"expected udpin:HOST:PORT, udpout:HOST:PORT, "
                                             f"tcp:HOST:PORT or a serial device, got {address!r}")
        if not (isinstance(setpoint_rate_hz, (int, float)) and math.isfinite(setpoint_rate_hz)
                and MIN_SETPOINT_RATE_HZ <= setpoint_rate_hz <= 1000.0):
            raise ValidationError("setpoint_rate_hz", f"expected {MIN_SETPOINT_RATE_HZ:g}..1000 "
                                                      f"Hz, got {setpoint_rate_hz!r}")
        for name, v in (("heartbeat_rate_hz", heartbeat_rate_hz),
                        ("heartbeat_timeout_s", heartbeat_timeout_s),
                        ("command_timeout_s", 1.0 if command_timeout_s is None
                         else command_timeout_s)):
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not (
                    math.isfinite(v) and v > 0):
                raise ValidationError(name, f"expected a positive number, got {v!r}")
        if signing_key is not None and (not isinstance(signing_key, bytes)
                                        or len(signing_key) != 32):
            raise ValidationError("signing_key", "expected 32 bytes (see load_signing_key)")
        if not 0 <= link_id <= 255:
            raise ValidationError("link_id", f"expected 0..255, got {link_id}")
        self.address = address
        self.setpoint_period_s = 1.0 / float(setpoint_rate_hz)
        self.heartbeat_period_s = 1.0 / float(heartbeat_rate_hz)
        self.command_timeout_s = command_timeout_s
        self.heartbeat_timeout_s = float(heartbeat_timeout_s)
        self.source_system = _check_id("source_system", source_system)
        self.source_component = _check_id("source_component", source_component)
        if source_system == GCS_SYSTEM_ID:
            log.warning("mavlink: source system %d is the usual ground station's id; on "
                        "ArduPilot our heartbeats can hide a lost ground station from its "
                        "GCS failsafe", GCS_SYSTEM_ID)
        self.target_system = target_system
        self.target_component = target_component
        self.signing_key = signing_key
        self.link_id = link_id
        self.baud = baud
        self.on_state = on_state
        #: counters: messages sent / received by kind, bad data
        self.counts: dict[str, int] = {"setpoints": 0, "heartbeats_sent": 0, "heartbeats": 0,
                                       "bad_data": 0, "state": 0, "holds": 0,
                                       "bad_signature": 0, "unsigned_rejected": 0,
                                       "signed_rx": 0}
        self._conn: Any = None
        self._mav2: Any = None
        self._send_lock = threading.Lock()
        self._lock = threading.Lock()
        self._acks: queue.Queue[Any] = queue.Queue()
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self._t0 = time.monotonic()
        self._setpoint = (np.zeros(3), 0.0)
        self._setpoint_t = -math.inf
        self.holding = True
        self._state: MavlinkState | None = None
        self._heartbeat: Heartbeat | None = None
        self._heartbeat_event = threading.Event()

    def __repr__(self) -> str:
        return f"MavlinkClient({self.address!r})"

    # ------------------------------------------------------------ lifecycle

    def open(self) -> None:
        """Open the connection (MAVLink 2, signed if a key is set) and start the threads."""
        if self._conn is not None:
            return
        mavutil, mav2 = load_pymavlink()
        self._mav2 = mav2
        conn = mavutil.mavlink_connection(self.address, baud=self.baud,
                                          source_system=self.source_system,
                                          source_component=self.source_component,
                                          autoreconnect=False)
        # MAVLink 2 on this connection only (pymavlink's own switch is a process-wide
        # environment variable): a v2 encoder/parser, and no auto-detection.
        conn.mav = mav2.MAVLink(conn, srcSystem=self.source_system,
                                srcComponent=self.source_component)
        conn.mav.robust_parsing = True
        conn.WIRE_PROTOCOL_VERSION = "2.0"
        conn.first_byte = False
        if self.signing_key is not None:
            conn.setup_signing(self.signing_key, sign_outgoing=True,
                               allow_unsigned_callback=_reject_unsigned, link_id=self.link_id)
        self._conn = conn
        self._stop.clear()
        self._t0 = time.monotonic()
        for name, target in (("rx", self._receive), ("heartbeat", self._heartbeats),
                             ("setpoints", self._setpoints)):
            t = threading.Thread(target=target, name=f"mavlink-{name}", daemon=True)
            t.start()
            self._threads.append(t)

    def close(self, hold_s: float = 0.0, timeout_s: float = 1.0) -> None:
        """Hold (zero velocity) for ``hold_s``, stop the threads (bounded), close the link."""
        if self._conn is None:
            return
        if hold_s > 0:
            self.hold()
            self._stop.wait(hold_s)
        self._stop.set()
        for t in self._threads:
            t.join(timeout_s)
            if t.is_alive():
                log.warning("mavlink: thread %s did not stop within %.1f s", t.name, timeout_s)
        self._threads.clear()
        try:
            self._conn.close()
        except OSError:
            pass
        self._conn = None

    def __enter__(self) -> MavlinkClient:
        self.open()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close(hold_s=0.2)

    # ------------------------------------------------------------ setpoints

    def set_velocity_ned(self, vel_ned_m_s: np.ndarray, yaw_rate_rad_s: float = 0.0) -> None:
        """Stream this velocity (NED [m/s]) and yaw rate (about down [rad/s]) from now on.

        Raises
        ------
        ValidationError
            If a value is not finite.
        """
        v = np.asarray(vel_ned_m_s, dtype=float).reshape(3)
        if not (np.all(np.isfinite(v)) and math.isfinite(yaw_rate_rad_s)):
            raise ValidationError("vel_ned_m_s", f"expected finite values, got {v}, "
                                                 f"{yaw_rate_rad_s}")
        with self._lock:
            self._setpoint = (v.copy(), float(yaw_rate_rad_s))
            self._setpoint_t = time.monotonic()

    def hold(self) -> None:
        """Stream zero velocity (hold position) until the next :meth:`set_velocity_ned`."""
        with self._lock:
            self._setpoint = (np.zeros(3), 0.0)
            self._setpoint_t = -math.inf

    def setpoint(self) -> tuple[np.ndarray, float, bool]:
        """``(vel_ned_m_s, yaw_rate_rad_s, holding)`` that the stream sends now."""
        with self._lock:
            v, r = self._setpoint
            age = time.monotonic() - self._setpoint_t
        if math.isinf(age) or (self.command_timeout_s is not None
                               and age > self.command_timeout_s):
            return np.zeros(3), 0.0, True
        return v.copy(), r, False

    # ------------------------------------------------------------ vehicle

    @property
    def state(self) -> MavlinkState | None:
        """The vehicle's newest state, or ``None`` before any arrived."""
        with self._lock:
            return self._state

    @property
    def heartbeat(self) -> Heartbeat | None:
        """The vehicle's last heartbeat, or ``None`` before one arrived."""
        with self._lock:
            return self._heartbeat

    def heartbeat_age_s(self) -> float:
        """Seconds since the vehicle's last heartbeat (``inf`` before one)."""
        hb = self.heartbeat
        return math.inf if hb is None else time.monotonic() - hb.t_monotonic

    @property
    def link_ok(self) -> bool:
        """Whether a vehicle heartbeat arrived within ``heartbeat_timeout_s``."""
        return self.heartbeat_age_s() <= self.heartbeat_timeout_s

    def wait_heartbeat(self, timeout_s: float = 5.0) -> Heartbeat:
        """Block until the vehicle's first heartbeat.

        Raises
        ------
        SigningFailed
            If none arrives within ``timeout_s`` and the vehicle's frames
            failed signature verification (a wrong key, or an unsigned vehicle).
        DriverTimeout
            If none arrives within ``timeout_s`` otherwise.
        """
        if not self._heartbeat_event.wait(timeout_s):
            self._count_signing()
            bad, unsigned = self.counts["bad_signature"], self.counts["unsigned_rejected"]
            if bad or unsigned:
                raise SigningFailed(timeout_s, self.address, bad, unsigned)
            raise DriverTimeout("HEARTBEAT", timeout_s, self.address)
        hb = self.heartbeat
        assert hb is not None  # the event is set only after the heartbeat is stored
        return hb

    def command_long(self, command: int, params: tuple[float, ...] = (),
                     timeout_s: float = 3.0, retries: int = 2) -> int:
        """Send ``COMMAND_LONG`` and wait for its ``COMMAND_ACK``; the ``MAV_RESULT``.

        Raises
        ------
        DriverTimeout
            If no ack arrived after every attempt.
        CommandRejected
            If the result is neither ``MAV_RESULT_ACCEPTED`` nor in progress.
        """
        mav2 = self._mav2
        name = mav2.enums["MAV_CMD"][command].name if command in mav2.enums["MAV_CMD"] else \
            str(command)
        p = list(params) + [0.0] * (7 - len(params))
        target = self._target()
        while not self._acks.empty():
            self._acks.get_nowait()
        for confirmation in range(retries + 1):
            self._send(lambda m, c=confirmation: m.command_long_send(
                target[0], target[1], command, c, *p))
            deadline = time.monotonic() + timeout_s
            while (left := deadline - time.monotonic()) > 0:
                try:
                    ack = self._acks.get(timeout=left)
                except queue.Empty:
                    break
                if ack.command != command:
                    continue
                if ack.result == mav2.MAV_RESULT_IN_PROGRESS:
                    deadline = time.monotonic() + timeout_s
                    continue
                if ack.result != mav2.MAV_RESULT_ACCEPTED:
                    result = mav2.enums["MAV_RESULT"][ack.result].name \
                        if ack.result in mav2.enums["MAV_RESULT"] else str(ack.result)
                    raise CommandRejected(name, result)
                return int(ack.result)
        raise DriverTimeout(f"COMMAND_ACK for {name}", timeout_s * (retries + 1),
                            self.address, retries + 1)

    def request_message_rates(self, rates_hz: Sequence[tuple[str, float]],
                              timeout_s: float = 1.0, retries: int = 1) -> list[str]:
        """Ask the vehicle to stream messages at these rates (``MAV_CMD_SET_MESSAGE_INTERVAL``).

        Parameters
        ----------
        rates_hz
            ``(message name, rate [Hz])`` pairs, e.g. ``("LOCAL_POSITION_NED", 50.0)``;
            rate 0 leaves that message at the autopilot's own rate.
        timeout_s, retries
            Wait per attempt for the ``COMMAND_ACK`` and extra attempts.

        Returns
        -------
        list of str
            One line per refused or unanswered request, e.g.
            ``"ODOMETRY at 100 Hz: MAV_RESULT_DENIED"`` (empty: all accepted).

        Raises
        ------
        ValidationError
            If a name is not a MAVLink message or a rate is negative.
        """
        mav2 = self._mav2 if self._mav2 is not None else load_pymavlink()[1]
        problems = []
        for name, rate in _message_rates(rates_hz, mav2):
            if rate == 0:
                continue
            msg_id = getattr(mav2, f"MAVLINK_MSG_ID_{name}")
            try:
                self.command_long(mav2.MAV_CMD_SET_MESSAGE_INTERVAL,
                                  (float(msg_id), 1e6 / rate), timeout_s, retries)
                log.info("mavlink: %s at %g Hz requested and accepted", name, rate)
            except CommandRejected as exc:
                problems.append(f"{name} at {rate:g} Hz: {exc.reply}")
            except DriverTimeout:
                problems.append(f"{name} at {rate:g} Hz: no COMMAND_ACK")
        for line in problems:
            log.warning("mavlink: telemetry rate not set: %s", line)
        return problems

    def arm(self, timeout_s: float = 3.0) -> None:
        """Arm the motors (``MAV_CMD_COMPONENT_ARM_DISARM``, param1 = 1)."""
        self.command_long(self._mav2.MAV_CMD_COMPONENT_ARM_DISARM, (1.0,), timeout_s)

    def disarm(self, timeout_s: float = 3.0) -> None:
        """Disarm the motors."""
        self.command_long(self._mav2.MAV_CMD_COMPONENT_ARM_DISARM, (0.0,), timeout_s)

    def land(self, timeout_s: float = 3.0) -> None:
        """Land where the vehicle is (``MAV_CMD_NAV_LAND``)."""
        self.command_long(self._mav2.MAV_CMD_NAV_LAND, (), timeout_s)

    def mode_params(self, mode: str) -> tuple[float, float, float]:
        """``MAV_CMD_DO_SET_MODE`` params 1-3 of a mode name for this vehicle's autopilot.

        PX4: ``OFFBOARD``, ``POSCTL``, ``LAND``...; ArduPilot: ``GUIDED``,
        ``LOITER``, ``LAND``... (the mode tables of pymavlink).

        Raises
        ------
        ValidationError
            If no heartbeat has told the autopilot yet, or the name is unknown.
        """
        mavutil, mav2 = load_pymavlink()
        hb = self.heartbeat
        if hb is None:
            raise ValidationError("mode", "the vehicle's autopilot is not known yet; wait for "
                                          "its heartbeat first")
        if hb.autopilot == mav2.MAV_AUTOPILOT_PX4:
            table = mavutil.px4_map
            if mode not in table:
                raise ValidationError("mode", f"unknown PX4 mode {mode!r}; known: {sorted(table)}")
            base, main, sub = table[mode]
            return float(base), float(main), float(sub)
        table = mavutil.mode_mapping_byname(hb.vehicle_type) or {}
        if mode not in table:
            raise ValidationError("mode", f"unknown mode {mode!r} for MAV_TYPE {hb.vehicle_type}; "
                                          f"known: {sorted(table)}")
        return float(mav2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED), float(table[mode]), 0.0

    def set_mode(self, mode: str, timeout_s: float = 3.0) -> None:
        """Switch the flight mode (``MAV_CMD_DO_SET_MODE``), e.g. ``"OFFBOARD"``, ``"GUIDED"``."""
        self.command_long(self._mav2.MAV_CMD_DO_SET_MODE, self.mode_params(mode), timeout_s)

    # ------------------------------------------------------------ threads

    def _target(self) -> tuple[int, int]:
        hb = self.heartbeat
        sys_id = self.target_system if self.target_system is not None else (
            hb.system if hb else 1)
        comp = self.target_component if self.target_component is not None else (
            hb.component if hb else 1)
        return sys_id, comp

    def _send(self, fn: Callable[[Any], None]) -> None:
        conn = self._conn
        if conn is None:
            raise ValidationError("client", "the MavlinkClient is not open; use open() or 'with'")
        with self._send_lock:
            fn(conn.mav)

    def _time_boot_ms(self) -> int:
        return int((time.monotonic() - self._t0) * 1000) & 0xFFFFFFFF

    def _heartbeats(self) -> None:
        mav2 = self._mav2
        next_t = time.monotonic()
        while not self._stop.is_set():
            try:
                self._send(lambda m: m.heartbeat_send(
                    mav2.MAV_TYPE_ONBOARD_CONTROLLER, mav2.MAV_AUTOPILOT_INVALID, 0, 0,
                    mav2.MAV_STATE_ACTIVE))
                self.counts["heartbeats_sent"] += 1
            except Exception:  # noqa: BLE001 - keep beating; the link may come back
                log.debug("mavlink: heartbeat send failed", exc_info=True)
            next_t += self.heartbeat_period_s
            self._stop.wait(max(0.0, next_t - time.monotonic()))

    def _setpoints(self) -> None:
        mav2 = self._mav2
        next_t = time.monotonic()
        while not self._stop.is_set():
            v, r, holding = self.setpoint()
            if holding and not self.holding:
                self.counts["holds"] += 1
                log.info("mavlink: no fresh setpoint: holding (zero velocity)")
            self.holding = holding
            target = self._target()
            args = (self._time_boot_ms(), target[0], target[1], mav2.MAV_FRAME_LOCAL_NED,
                    VELOCITY_YAW_RATE_MASK, 0.0, 0.0, 0.0, float(v[0]), float(v[1]),
                    float(v[2]), 0.0, 0.0, 0.0, 0.0, float(r))
            try:
                self._send(lambda m, a=args: m.set_position_target_local_ned_send(*a))
                self.counts["setpoints"] += 1
            except Exception:  # noqa: BLE001 - keep streaming
                log.debug("mavlink: setpoint send failed", exc_info=True)
            next_t += self.setpoint_period_s
            now = time.monotonic()
            if next_t < now - 0.1:   # fell far behind (suspended): do not burst
                next_t = now
            self._stop.wait(max(0.0, next_t - now))

    def _receive(self) -> None:
        conn = self._conn
        while not self._stop.is_set():
            try:
                msg = conn.recv_match(blocking=True, timeout=0.05)
            except Exception:  # noqa: BLE001 - a bad datagram or a closing socket
                if self._stop.is_set():
                    return
                self.counts["bad_data"] += 1
                continue
            if msg is None:
                continue
            try:
                self._on_message(msg)
            except Exception:  # noqa: BLE001 - one bad message must not end the thread
                self.counts["bad_data"] += 1
                log.debug("mavlink: failed to handle %s", msg.get_type(), exc_info=True)

    def _on_message(self, msg: Any) -> None:
        kind = msg.get_type()
        if kind == "BAD_DATA":
            self.counts["bad_data"] += 1
            if "signature" in str(getattr(msg, "reason", "")):
                self._count_signing()
            return
        conn = self._conn
        if self.signing_key is None and conn is not None and \
                conn.mav.signing.sig_count > self.counts["signed_rx"]:
            self._note_signed_rx(conn.mav.signing.sig_count)
        src = msg.get_srcSystem()
        if self.target_system is not None and src != self.target_system:
            return
        now = time.monotonic()
        if kind == "HEARTBEAT":
            self._on_heartbeat(msg, now)
        elif kind == "COMMAND_ACK":
            self._acks.put(msg)
        elif kind in ("LOCAL_POSITION_NED", "ATTITUDE", "ODOMETRY"):
            self._on_state_message(kind, msg, now)

    def _count_signing(self) -> None:
        conn = self._conn
        if conn is None or self.signing_key is None:
            return
        sig = conn.mav.signing
        # a bad signature is counted in badsig_count and, through the callback, reject_count
        self.counts["bad_signature"] = sig.badsig_count
        self.counts["unsigned_rejected"] = max(0, sig.reject_count - sig.badsig_count)

    def _note_signed_rx(self, count: int) -> None:
        first = self.counts["signed_rx"] == 0
        self.counts["signed_rx"] = count
        if first:
            log.warning("mavlink: the vehicle signs its messages (MAVLink 2 signing) but no "
                        "signing key is set: it will likely drop our unsigned setpoints; "
                        "pass its key (--signing-key)")

    def _on_heartbeat(self, msg: Any, now: float) -> None:
        hb = decode_heartbeat(msg, now)
        if hb is None:
            return   # a ground station or companion computer, not the vehicle
        with self._lock:
            self._heartbeat = hb
        self.counts["heartbeats"] += 1
        self._heartbeat_event.set()

    def _on_state_message(self, kind: str, msg: Any, now: float) -> None:
        with self._lock:
            try:
                state = merge_state(self._state, kind, msg, now)
            except ValidationError:
                self.counts["bad_data"] += 1
                return
            if state is None:
                return
            self._state = state
        self.counts["state"] += 1
        if kind != "ATTITUDE" and self.on_state is not None:
            try:
                self.on_state(state)
            except Exception:  # noqa: BLE001 - the callback must not end the receive thread
                log.exception("mavlink: on_state callback failed")


def _reject_unsigned(mav: Any, msg_id: int) -> bool:
    """Accept no unsigned frame (a pymavlink callback; so the rejections are counted)."""
    return False


def _message_rates(rates_hz: Sequence[tuple[str, float]], mav2: Any) -> list[tuple[str, float]]:
    out = []
    for item in rates_hz:
        try:
            name, rate = item
        except (TypeError, ValueError):
            raise ValidationError("message_rates_hz", f"expected (message name, Hz) pairs, "
                                                      f"got {item!r}") from None
        name = str(name).upper()
        if not hasattr(mav2, f"MAVLINK_MSG_ID_{name}"):
            raise ValidationError("message_rates_hz", f"unknown MAVLink message {name!r}; "
                                                      "e.g. LOCAL_POSITION_NED, ATTITUDE, "
                                                      "ODOMETRY")
        if isinstance(rate, bool) or not isinstance(rate, (int, float)) or not (
                math.isfinite(rate) and 0 <= rate <= 1000):
            raise ValidationError("message_rates_hz", f"expected a rate in 0..1000 Hz for "
                                                      f"{name}, got {rate!r}")
        out.append((name, float(rate)))
    return out
