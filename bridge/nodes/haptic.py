"""The haptic loop as a bus node (``lfh run haptic``).

Wire format
-----------
Subscribes ``cmd_vel`` (device rate, >= 1 kHz), ``state``, ``constraints``
and ``gains``; publishes ``force`` and ``sample`` once per received
``cmd_vel``, and ``status/haptic``. Every step (decode, CBF-QP, force
encoding) runs in the ``cmd_vel`` callback and publishes the force there; the
sample is encoded and published by a sender thread with blocking congestion
control (:class:`~bridge.nodes.queued.QueuedPublisher`), so the step never
waits for the bus and no sample is dropped by a full transmission queue (a
full sender queue, 10 s of samples, is counted as
``dropped/sample/queue_full``). The force's and the
sample's ``stamp_ns`` are the ``cmd_vel`` stamp the step answers (a
receiver matches them and measures the latency); ``Sample.t`` is the loop
time since start.

This is the remote loop, the fallback for split hosts (device on one host,
the loop on another); a rig on one host runs the loop in the device process
(:mod:`bridge.nodes.servo_loop`).

Math
----
The one control law, in C: each received ``cmd_vel`` is one tick of a
:class:`lfh_casadi.loop.servo.Servo` (``Servo.tick``, the C code the device
servo threads run), its stylus input ``x_vd`` itself
(:func:`lfh_casadi.loop.stylus.direct_mapping`): ``u_ref = (x_vd - x_v) /
dt_ref``, the rows propagated to the tick with the latest state (``h + g^T
(x^_p(t) - x_p(t_r))``; ``propagate = false`` holds them), the ``m_max``
rows of smallest ``h``, per-row gains from each row's group,
``F = k_f (u_cbf - u_ref)`` with ``|F| <= f_max``, the stale ramp. State
and rows go to the servo with their bus stamps on its clock (as
:class:`~bridge.nodes.servo_loop.ServoLoop` converts them); the tick's time
is the receive time of the ``cmd_vel``. The sample carries the rows the QP
took (``h`` propagated), the gains of the tick and ``x_p`` extrapolated to it.

Safety rules
------------
* A step never raises and never publishes a non-finite force or one above
  ``f_max``: any failure gives ``F = 0`` and a counted fault.
* **stale inputs**: when the last ``state`` or ``constraints`` is older than
  ``stale_s`` (its stamp; default 0.1 s), or none was received, the force
  ramps to zero over ``ramp_s`` (and back up when they are fresh again); the
  sample then carries ``Status.WATCHDOG`` (the servo's ramp).
* **device lost**: no ``cmd_vel`` for ``device_timeout_s`` -> a zero force and
  a stop command (zero ``cmd_vel``, which the drone driver executes; it is
  not delivered to this node's own subscriber), repeated every
  ``stop_repeat_s`` while the device is silent.
* Faults are counted on the status key (``fault/*``, ``watchdog/*``,
  ``rows/*``, ``gains/*``, ``dropped/<key>/<reason>``).

Gains hot reload: a ``Gains`` message, or a change of ``gains_file`` (a
``gains-*.toml`` from ``lfh fit``, polled twice a second), replaces the gains
of the groups it names; an update naming an unknown group is rejected whole
(:class:`lfh_casadi.loop.gains.GainsTable`). With ``gains_ramp_s > 0`` the
new gains are reached by a linear ramp over that time, so the force has no
step (default 0.2 s; 0: at once); each sample carries the gains of its tick (source
``"<source> (ramping)"`` during the ramp).

Blinded A/B
-----------
With ``gains_a_file`` and ``gains_b_file`` set, the loop holds two gain
sets (each the nominal gains overlaid with its file, read at start) and
flies ``ab_start`` first. A ``Gains`` message on ``gains`` whose source is
``switch:A``, ``switch:B`` or ``switch:toggle`` (its groups and gains are
ignored: :func:`switch_request` builds one; the device node sends
``switch:toggle`` on button 1 with ``--ab-button``) ramps to that set. The
label is in the samples only, as the nested gains' source ``ab:A`` /
``ab:B`` (``ab:A (ramping)`` during the ramp; ``lfh study unblind``
reads it back); the force, the only key the device node subscribes to,
carries no label, and the status message says ``gains blinded``.
"""

from __future__ import annotations

import functools
import logging
import math
import struct
import threading
import time
from dataclasses import dataclass, fields
from typing import Any

import numpy as np

from bridge import cdr
from bridge import messages as M
from bridge.config import BusSettings
from bridge.keys import Keys
from bridge.nodes.base import Node, RateMeter
from bridge.nodes.loop_gains import AB_LABELS, AB_PREFIX, SWITCH_PREFIX, LoopGains
from bridge.nodes.queued import QueuedPublisher
from lfh_casadi.checks import require_positive
from lfh_casadi.errors import ValidationError
from lfh_casadi.loop.law import LawSettings
from lfh_casadi.qp.status import Status

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class HapticSettings(LawSettings):
    """Settings of the haptic loop (the ``[haptic]`` table of a rig file).

    The law's fields (``dim``, ``m_max``, ``k_f``, ``f_max``, ``dt_ref``,
    ``stale_s``, ``ramp_s``, ``default_gains``) are those of
    :class:`lfh_casadi.loop.law.LawSettings`; the node adds its device
    watchdog, the gains file it watches and the frame it publishes in.
    """

    #: no cmd_vel for this long -> zero force and a stop command [s]
    device_timeout_s: float = 0.05
    #: period of the repeated stop command while the device is silent [s]
    stop_repeat_s: float = 0.1
    #: gains-*.toml to watch and hot-reload (None: none)
    gains_file: str | None = None
    #: time a gains update ramps from the old gains to the new [s] (0: at once)
    gains_ramp_s: float = 0.2
    #: gains-*.toml of the blinded set A (with gains_b_file; None: no A/B)
    gains_a_file: str | None = None
    #: gains-*.toml of the blinded set B
    gains_b_file: str | None = None
    #: the set flown first ("A" or "B")
    ab_start: str = "A"
    #: frame of the published force
    frame_id: str = "world"
    #: propagate each row to the tick with the latest state (lfh_servo.h; False: hold them)
    propagate: bool = True
    #: longest extrapolation of a state's position with its velocity [s]
    propagate_max_s: float = 0.1

    def __post_init__(self) -> None:
        """Check every field (see :meth:`LawSettings.__post_init__`)."""
        super().__post_init__()
        require_positive(self, "device_timeout_s", "stop_repeat_s")
        r = self.gains_ramp_s
        if not (isinstance(r, (int, float)) and math.isfinite(r) and 0 <= r <= 60):
            raise ValidationError("gains_ramp_s", f"expected a time in [0, 60] s (0: at once), "
                                                  f"got {r!r}")
        if (self.gains_a_file is None) != (self.gains_b_file is None):
            raise ValidationError("gains_b_file" if self.gains_b_file is None else "gains_a_file",
                                  "set both gains_a_file and gains_b_file (or neither)")
        if self.gains_a_file is not None and self.gains_file is not None:
            raise ValidationError("gains_file", "a watched gains_file would override the "
                                                "blinded A/B sets; set one or the other")
        if self.ab_start not in AB_LABELS:
            raise ValidationError("ab_start", f"expected one of {AB_LABELS}, "
                                              f"got {self.ab_start!r}")

    @classmethod
    def from_mapping(cls, table: dict[str, Any]) -> HapticSettings:
        """Read the settings from a TOML table; unknown keys raise naming them."""
        return _from_mapping(cls, table, "haptic")


def switch_request(target: str = "toggle", stamp_ns: int = 0) -> M.Gains:
    """Return the ``Gains`` message asking the loop to switch to set ``target``.

    Parameters
    ----------
    target
        ``"A"``, ``"B"`` or ``"toggle"`` (the other set; says neither label).

    Raises
    ------
    ValidationError
        If ``target`` is none of them.
    """
    if target not in (*AB_LABELS, "toggle"):
        raise ValidationError("target", f"expected A, B or toggle, got {target!r}")
    return M.Gains(("switch",), [1.0], [1.0], SWITCH_PREFIX + target, stamp_ns)


def ab_label(source: str) -> str | None:
    """Return the blinded set (``"A"``/``"B"``) a sample's gains source names, else None."""
    if not source.startswith(AB_PREFIX):
        return None
    label = source[len(AB_PREFIX):].split(" ", 1)[0]
    return label if label in AB_LABELS else None


def _from_mapping(cls: type, table: dict[str, Any], where: str) -> Any:
    known = {f.name for f in fields(cls)}
    unknown = sorted(set(table) - known)
    if unknown:
        raise ValidationError(f"{where}.{unknown[0]}", f"unknown setting; expected one of "
                                                       f"{sorted(known)}")
    table = dict(table)
    for name in ("gains_file", "gains_a_file", "gains_b_file"):
        if table.get(name) == "":
            table[name] = None
    if "default_gains" in table:
        table["default_gains"] = tuple(table["default_gains"])
    return cls(**table)


def _padded(n: int) -> cdr.Writer:
    """Return a CDR writer holding ``n`` zero bytes (to align as at body offset ``n``)."""
    w = cdr.Writer()
    for _ in range(n):
        w.u8(0)
    return w


class _Encoder:
    """CDR bytes of the loop's force and sample, without re-validating its own numbers.

    Byte for byte what ``bridge.messages.encode`` gives for the same
    :class:`~bridge.messages.Force` / :class:`~bridge.messages.Sample`
    (``tests/bridge/nodes/test_haptic.py`` checks it), written with :mod:`bridge.cdr`
    at a fraction of the cost: the loop's outputs are finite and bounded by
    construction, and the nested constraint rows and gains, which change at
    the constraint rate, are encoded once per message pair, not per step.
    """

    def __init__(self) -> None:
        #: (constraints, gains, bytes of the two nested fields)
        self._nested: tuple[Any, Any, bytes] | None = None
        #: (constraints, bytes of the rows field): kept while a gains ramp changes the gains
        self._rows: tuple[Any, bytes] | None = None
        #: ((pad, stamp, names), bytes of the gains' header and names): kept through a ramp
        self._gains_head: tuple[Any, bytes] | None = None
        #: ((frame_id, d, nested length mod 8), head Struct, tail Struct)
        self._structs: tuple[Any, Any, Any] | None = None

    def nested(self, cons: M.ConstraintArray, gains: M.Gains) -> bytes:
        """Bytes of the sample's constraints and gains fields (they start 8-aligned)."""
        hit = self._nested
        if hit is not None and hit[0] is cons and hit[1] is gains:
            return hit[2]
        rows = self._rows
        if rows is None or rows[0] is not cons:
            w = cdr.Writer()
            c = cons.constraints
            cdr.write_rows(w, cons.stamp_ns, cons.frame_id, c.h, c.grad, c.hess, c.group)
            rows = self._rows = (cons, w.getvalue()[4:])
        # the gains follow the rows; CDR aligns to at most 8 bytes, so a writer started
        # with (offset mod 8) zeros aligns as the full message would. A ramp changes only
        # k1, k2 and the source: the header and the names are written once per ramp.
        pad = len(rows[1]) % 8
        key = (pad, gains.stamp_ns, gains.group_names)
        head = self._gains_head
        if head is None or head[0] != key:
            w = _padded(pad)
            w.header(gains.stamp_ns, "")
            w.strings(list(gains.group_names))
            head = self._gains_head = (key, w.getvalue()[4 + pad:])
        pad2 = (pad + len(head[1])) % 8
        w = _padded(pad2)
        k1, k2 = gains.k1, gains.k2
        w.seq(cdr.f64_bytes(k1), len(k1), 8)
        w.seq(cdr.f64_bytes(k2), len(k2), 8)
        w.string(gains.source)
        data = rows[1] + head[1] + w.getvalue()[4 + pad2:]
        self._nested = (cons, gains, data)
        return data

    @staticmethod
    def force(f: np.ndarray, stamp_ns: int, frame_id: str) -> bytes:
        """CDR of ``Force(f, stamp_ns=stamp_ns, frame_id=frame_id)`` (f: d finite values)."""
        z = float(f[2]) if f.shape[0] == 3 else 0.0
        return cdr.pack_stamped_pair(stamp_ns, frame_id, (float(f[0]), float(f[1]), z),
                                     (0.0, 0.0, 0.0))

    def _layout(self, frame_id: str, d: int, nested_len: int) -> tuple[Any, Any]:
        """Structs of the sample's fields before and after the nested rows and gains.

        With the frame and ``d`` fixed every field sits at a fixed offset: the
        header, ``t`` and the four d-vectors (each a count, 4 pad bytes, d
        doubles) before; ``k_f``, ``dt_ref``, the force, status, seq and
        ``f_max`` after.
        """
        key = (frame_id, d, nested_len % 8)
        if self._structs is None or self._structs[0] != key:
            n1 = len(frame_id.encode("utf-8")) + 1
            p1 = -(12 + n1) % 8
            vec = f"I4x{d}d"
            head = struct.Struct(f"<4siII{n1}s{p1}xd" + vec * 4)
            end = head.size - 4 + nested_len  # body offset after the nested fields
            tail = struct.Struct(f"<{-end % 8}x2d{vec}I4xQd")
            self._structs = (key, head, tail)
        return self._structs[1], self._structs[2]

    def sample(self, stamp_ns: int, t: float, x_p: np.ndarray, x_v: np.ndarray,
               x_vd: np.ndarray, u_ref: np.ndarray, cons: M.ConstraintArray, gains: M.Gains,
               k_f: float, dt_ref: float, force: np.ndarray, status: int, seq: int,
               frame_id: str, f_max: float | None = None) -> bytes:
        """CDR of the corresponding :class:`~bridge.messages.Sample`."""
        d = force.shape[0]
        nested = self.nested(cons, gains)  # after the head's doubles: 8-aligned
        head, tail = self._layout(frame_id, d, len(nested))
        sec, nanosec = divmod(stamp_ns, 1_000_000_000)
        raw = frame_id.encode("utf-8") + b"\x00"
        return (head.pack(cdr.CDR_LE, sec, nanosec, len(raw), raw, t, d, *x_p.tolist(), d,
                          *x_v.tolist(), d, *x_vd.tolist(), d, *u_ref.tolist())
                + nested + tail.pack(k_f, dt_ref, d, *force.tolist(), status, seq,
                                     math.nan if f_max is None else f_max))


_BAD_INPUT = int(Status.BAD_INPUT)
_BAD = _BAD_INPUT | int(Status.SOLVER_FAILED)


class HapticLoop(Node):
    """The haptic-loop node (see the module docstring).

    Parameters
    ----------
    keys
        The robot's keys.
    gains
        Nominal gains per group (index order = group index of the rows).
    settings
        Loop settings.
    bus
        Session settings.
    library
        The servo's library (default: the cached build for ``(dim, m_max)``).
    """

    def __init__(self, keys: Keys, gains: M.Gains, settings: HapticSettings = HapticSettings(),
                 bus: BusSettings | None = None, library: Any = None,
                 status_period_s: float = 1.0) -> None:
        super().__init__("haptic", keys, bus, period_s=0.005, status_period_s=status_period_s)
        self.settings = settings
        self._lock = threading.Lock()
        #: the gains table, its hot reload and the blinded A/B sets
        from bridge.nodes.servo_loop import TickSamples, servo_settings
        from lfh_casadi.loop.servo import Servo
        from lfh_casadi.loop.stylus import direct_mapping

        #: the one law: a C servo ticked once per cmd_vel (ring of one: the last record)
        self.servo = Servo(servo_settings(settings, ring_capacity=1),
                           direct_mapping(settings.dim), library=library)
        self._gains_id = 0
        self.samples: Any = None
        self.loop_gains = LoopGains(gains, settings, self._lock, self.fault, self.counters.add,
                                    on_change=self._push_gains, name=self.name)
        self.samples = TickSamples(self.loop_gains, settings.dim, settings.frame_id)
        self._push_gains(self.loop_gains.table, 0.0)
        self._offset_ns = time.time_ns() - time.monotonic_ns()
        self._scale = 0.0
        self._stale = {"state": False, "constraints": False}
        self._x_vd = np.zeros(3)
        d = settings.dim
        self._state_rx = -math.inf
        self._cons_rx = -math.inf
        self._last_cmd_rx: float | None = None
        self._device_lost = True
        self._next_stop = 0.0
        self.seq = 0
        self.t0 = time.monotonic()
        self.rates = {k: RateMeter() for k in ("step", "cmd_vel", "state", "constraints")}
        self._step_us: list[float] = []
        self.last_force = np.zeros(d)
        self._enc = _Encoder()

    # -------------------------------------------------------------- setup

    def _declare(self, session: Any) -> None:
        import zenoh

        k = self.keys
        self._force_pub = session.declare_publisher(k.force.key, express=True,
                                                    priority=zenoh.Priority.REAL_TIME)
        # for the recorder: none may be lost, and the step must not wait for the bus
        self._samples = QueuedPublisher(session, k.sample.key, self.counters.add, "sample")
        # the stop command goes to the drone driver, never back to this node
        self._stop_pub = session.declare_publisher(
            k.cmd_vel.key, express=True, allowed_destination=zenoh.Locality.REMOTE)
        self.subscribe(k.cmd_vel.key, self._on_cmd, "cmd_vel", remote_only=True)
        self.subscribe(k.state.key, self._on_state, "state")
        self.subscribe(k.constraints.key, self._on_constraints, "constraints")
        self.subscribe(k.gains.key, self._on_gains, "gains")
        self.loop_gains.poll(time.monotonic(), force=True)

    def _finish(self) -> None:
        self._samples.close()  # what the loop stepped before stop reaches the recorder

    def close(self) -> None:
        """Free the servo (after :meth:`stop`); idempotent."""
        self.servo.close()

    # -------------------------------------------------------------- inputs

    def _on_state(self, sample: Any) -> None:
        msg = self.decoder.decode(sample.key_expr, sample.payload)
        if msg is None:
            return
        rx = time.monotonic()
        d = self.settings.dim
        self.servo.set_state(msg.pos_m[:d], msg.vel_m_s[:d], self._servo_time(msg.stamp_ns, rx))
        with self._lock:
            self._state_rx = rx
            self.rates["state"].tick()

    def _on_constraints(self, sample: Any) -> None:
        msg = self.decoder.decode(sample.key_expr, sample.payload)
        if msg is None:
            return
        if msg.dim != self.settings.dim:
            self.fault("rows/dim_mismatch", f"constraints in {msg.dim} dimensions, the loop "
                                            f"runs in {self.settings.dim}")
            return
        from bridge.nodes.servo_loop import hand_rows

        rx = time.monotonic()
        hand_rows(self.servo, msg, self.loop_gains, self._lock, self.samples, self.fault,
                  self.settings.m_max, self._servo_time(msg.stamp_ns, rx))
        with self._lock:
            self._cons_rx = rx
            self.rates["constraints"].tick()

    def _servo_time(self, stamp_ns: int, rx: float) -> float:
        """Return a bus stamp on the servo's clock (as :meth:`ServoLoop.to_servo_time`)."""
        from bridge.nodes.servo_loop import servo_time

        t = servo_time(stamp_ns, rx, self._offset_ns)
        if t is None:
            self.counters.add("clock/stamp_replaced")
            return rx
        return t

    def _push_gains(self, table: Any, ramp_s: float) -> None:
        """Hand the table's target gains to the servo (under ``_lock``)."""
        self._gains_id = self.servo.set_gains_table(table, ramp_s)
        if self.samples is not None:
            self.samples.ramp_from_id = self._gains_id

    def _on_gains(self, sample: Any) -> None:
        msg = self.decoder.decode(sample.key_expr, sample.payload)
        if msg is not None:
            self.loop_gains.on_message(msg)

    @property
    def ab_sets(self) -> dict[str, dict[str, tuple[float, float]]]:
        """The blinded sets ``{label: {group: (k1, k2)}}`` (empty: no A/B)."""
        return self.loop_gains.ab_sets

    def switch(self, target: str) -> bool:
        """Ramp to the blinded set ``target`` (see :meth:`LoopGains.switch`)."""
        return self.loop_gains.switch(target)

    def apply_gains(self, gains: dict[str, tuple[float, float]], source: str) -> bool:
        """Ramp to ``gains`` for the groups they name; whether they were accepted."""
        return self.loop_gains.apply(gains, source)

    def gains(self) -> M.Gains:
        """Return the gains in use."""
        with self._lock:
            return self.loop_gains.message

    # -------------------------------------------------------------- the step

    def _on_cmd(self, sample: Any) -> None:
        msg = self.decoder.decode(sample.key_expr, sample.payload)
        if msg is None:
            return
        t_start = time.perf_counter()
        now = time.monotonic()
        with self._lock:
            self.rates["cmd_vel"].tick()
            self._last_cmd_rx = now
            if self._device_lost and self.seq > 0:
                self.counters.add("watchdog/device_recovered")
            self._device_lost = False
            try:
                force, smp = self._step(msg, now)
            except Exception:  # noqa: BLE001 - the loop must never crash
                self.fault("fault/step", exc_info=True)
                force, smp = np.zeros(self.settings.dim), None
            self.last_force = force
            seq = self.seq
            self.seq += 1
            self.rates["step"].tick()
        try:
            self._force_pub.put(self._enc.force(force, msg.stamp_ns, self.settings.frame_id))
        except Exception:  # noqa: BLE001
            self.fault("fault/publish_force", exc_info=True)
        if smp is not None:
            self._samples.put(functools.partial(smp, seq))
        self._step_us.append((time.perf_counter() - t_start) * 1e6)

    def _step(self, cmd: M.VelocityCommand, now: float) -> tuple[np.ndarray, Any]:
        s = self.settings
        d = s.dim
        self._x_vd[:d] = cmd.vel_m_s[:d]
        self.servo.tick(now, self._x_vd)
        rec = self.servo.last(copy=False)     # read before the next tick (under _lock)
        status = int(rec["status"])
        if status & _BAD:
            self.counters.add("fault/bad_input" if status & _BAD_INPUT else "fault/solver_failed")
        self._scale = float(rec["scale"])
        used = self.samples.rows(rec)
        gains = self.samples.gains(rec, used)
        force = rec["force"][:d].copy()
        t = now - self.t0
        x_p, x_v, x_vd, u_ref = (rec[k][:d].copy() for k in ("x_p", "x_v", "x_vd", "u_ref"))

        def sample(seq: int) -> bytes:
            return self._enc.sample(cmd.stamp_ns, t, x_p, x_v, x_vd, u_ref, used, gains, s.k_f,
                                    s.dt_ref, force, status, seq, s.frame_id, s.f_max)

        return force, sample

    # -------------------------------------------------------------- watchdog thread

    def _periodic(self, now: float) -> None:
        s = self.settings
        for key, rx in (("state", self._state_rx), ("constraints", self._cons_rx)):
            stale = now - rx > s.stale_s
            if stale and not self._stale[key]:
                self.fault(f"watchdog/{key}_stale", "the servo ramps the force to zero")
            self._stale[key] = stale
        with self._lock:
            last = self._last_cmd_rx
            silent = last is None or now - last > s.device_timeout_s
            newly = silent and not self._device_lost
            if newly:
                self._device_lost = True
                self.fault("watchdog/device_lost", "zero force and a stop command")
            send = silent and (newly or now >= self._next_stop)
            if send:
                self._next_stop = now + s.stop_repeat_s
                self.last_force = np.zeros(s.dim)
        if send:
            t_ns = time.time_ns()
            try:
                self._force_pub.put(M.encode(M.Force(np.zeros(3), stamp_ns=t_ns,
                                                     frame_id=s.frame_id)))
                self._stop_pub.put(M.encode(M.VelocityCommand(np.zeros(3), stamp_ns=t_ns,
                                                              frame_id=s.frame_id)))
                self.counters.add("watchdog/stop_commands")
            except Exception:  # noqa: BLE001
                self.fault("fault/publish_stop", exc_info=True)
        self.loop_gains.poll(now)

    def health(self) -> tuple[dict[str, float], int, str]:
        """Rates, watchdog state and a one-line message."""
        now = time.monotonic()
        with self._lock:
            rates = {k: r.rate(now) for k, r in self.rates.items()}
            lost, scale = self._device_lost, self._scale
            ages = {"state": now - self._state_rx, "constraints": now - self._cons_rx}
            times, self._step_us = self._step_us, []
        if times:
            # nearest-rank percentiles of a sorted list: np.percentile's first call
            # imports for about 14 ms, which would stall the 1 kHz callback
            times.sort()
            n = len(times)
            self.counters_timing = {"timing/step_us_p50": int(times[(n - 1) // 2]),
                                    "timing/step_us_p99": int(times[min(n - 1, (99 * n) // 100)]),
                                    "timing/step_us_max": int(times[-1])}
        stale = [k for k, a in ages.items() if a > self.settings.stale_s]
        if lost:
            watchdog, message = M.WATCHDOG_TRIPPED, "no device input: zero force, stop sent"
        elif stale and scale == 0.0:
            watchdog, message = M.WATCHDOG_TRIPPED, f"stale {', '.join(stale)}: force is zero"
        elif stale or scale < 1.0:
            watchdog = M.WATCHDOG_WARN
            message = f"stale {', '.join(stale)}: force ramping" if stale else "force ramping up"
        else:
            watchdog, message = M.WATCHDOG_OK, f"running, gains {self.loop_gains.shown_source}"
        return rates, watchdog, message

    def status(self) -> M.Status:
        """Status with the step-time percentiles as counters (``timing/step_us_*``)."""
        st = super().status()
        timing = getattr(self, "counters_timing", {})
        counters = {**st.counters, **timing, "steps": self.seq}
        return M.Status(st.node, st.rates_hz, counters, st.watchdog, st.message, st.stamp_ns)
