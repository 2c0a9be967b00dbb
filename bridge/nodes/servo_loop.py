"""The haptic loop in the device process: the bus feeds a C servo, its records go to the bus.

The force a user feels is computed by the C servo
(:class:`lfh_casadi.loop.servo.Servo`, ``lfh_servo.h``) on the device's own
thread (the OpenHaptics scheduler, or a C timer thread: the runners of
:mod:`drivers.devices.servo_device`). This component is the servo's Python
side inside the device node's process (``lfh run touch|keyboard|stylus``
with ``--loop servo``, the default): it hands the servo its model from the
bus and publishes what the servo's ticks did.

Wire format
-----------
Subscribes (on its host node's session):

* ``state`` (``State``): ``Servo.set_state(pos, vel, stamp)``;
* ``constraints`` (``ConstraintArray``, in the loop's ``dim``):
  ``Servo.set_rows(rows, stamp)`` (more rows than a set holds: the closest
  kept, ``rows/truncated``);
* ``gains`` (``Gains``): hot reload with the ramp and the blinded A/B
  switch requests of :class:`bridge.nodes.loop_gains.LoopGains` (the same
  code as ``lfh run haptic``), and the ``gains_file`` it polls.

Publishes, from a drain thread that empties the servo's record ring every
``drain_period_s`` (5 ms), one message of each per servo tick:

* ``cmd_vel`` (``VelocityCommand``, ``frame_id``): the tick's ``x_vd`` (the
  operator's command, for the drone);
* ``force`` (``Force``, world frame): the tick's ``F`` (what the device
  rendered, before its device-frame map);
* ``sample`` (``Sample``, byte for byte the layout ``lfh run haptic``
  publishes, so ``lfh record``, ``lfh fit`` and ``lfh annotate`` read it
  unchanged): ``x_p`` the position the servo extrapolated to the tick,
  ``x_v``, ``x_vd``, ``u_ref``, the rows the QP took with their
  *propagated* ``h`` (``g``, ``H`` and groups as received), the gains of
  the tick (mid-ramp values while a ramp runs), ``k_f``, ``dt_ref``, ``F``,
  the status bits, ``seq``, ``f_max``; a sample re-solves to its force
  before the stale ramp (``Sample.status`` has ``WATCHDOG`` when the ramp
  scaled it). Samples go through a
  :class:`~bridge.nodes.queued.QueuedPublisher` (none dropped by the bus);
* ``status/<name>`` (``status/haptic``): rates (``step``: ticks published,
  ``state``, ``constraints``), counters (``steps``; the servo's
  ``servo/ticks``, ``servo/missed``, ``servo/overflows`` (records the ring
  dropped), ``servo/realtime``, ``servo/max_period_ms``; ``watchdog/*``,
  ``rows/*``, ``gains/*``, ``clock/*``) and the watchdog.

All three per-tick messages carry the tick's stamp. Times: bus stamps are
wall-clock ns (``time.time_ns()``); the servo's clock is ``CLOCK_MONOTONIC``
(``time.monotonic()``). A stamp ``s`` becomes ``s - (wall - monotonic)``
with the offset measured at start and again every status period; a zero
stamp, or one more than 50 ms in the future (another host's clock), is
replaced by the receive time (counted, ``clock/stamp_replaced``). A tick's
time ``t`` goes out as ``t + (wall - monotonic)``.

Failsafes live in the servo: stale state or rows ramp the force to zero on
the device thread, whatever this side does (a stalled drain thread loses
records, counted as ``servo/overflows``, never ticks).
"""

from __future__ import annotations

import dataclasses
import functools
import logging
import math
import threading
import time
from collections import OrderedDict
from collections.abc import Callable
from typing import Any, NamedTuple

import numpy as np

from bridge import cdr
from bridge import messages as M
from bridge.keys import Keys
from bridge.nodes.base import Counters, RateMeter
from bridge.nodes.haptic import HapticSettings, _Encoder
from bridge.nodes.loop_gains import LoopGains
from bridge.nodes.queued import QueuedPublisher
from lfh_casadi.constraints.rows import ConstraintSet
from lfh_casadi.errors import ValidationError
from lfh_casadi.loop.gains import GainsTable
from lfh_casadi.loop.law import LawSettings, closest_rows
from lfh_casadi.loop.servo import Servo, ServoSettings
from lfh_casadi.qp.status import Status

log = logging.getLogger(__name__)

#: a stamp further than this in the future is another clock's: the receive time is used [s]
FUTURE_STAMP_S = 0.05
#: rows sets kept to build samples from (a drain thread that fell behind still finds them:
#: 256 sets are 8 s of rows at 30 Hz)
_ROWS_KEPT = 256
#: the loop modes of the device nodes' ``--loop`` flag
LOOP_MODES = ("servo", "remote")


def servo_settings(haptic: HapticSettings, **device: Any) -> ServoSettings:
    """Return the servo settings of a ``[haptic]`` table (the law's fields) plus a device's.

    Parameters
    ----------
    haptic
        The loop's settings (``dim``, ``m_max``, ``k_f``, ``f_max``,
        ``dt_ref``, ``stale_s``, ``ramp_s``, ``default_gains``: the same
        fields ``lfh run haptic`` reads) and its ``propagate``, ``propagate_max_s``.
    **device
        Fields of :class:`~lfh_casadi.loop.servo.ServoSettings` beyond the
        law's (``force_scale``, ``device_max_force_n``, ``propagate``, ...).
    """
    law = {f.name: getattr(haptic, f.name) for f in dataclasses.fields(LawSettings)}
    for name in ("propagate", "propagate_max_s"):   # the rows' propagation, [haptic] too
        if hasattr(haptic, name):
            device.setdefault(name, getattr(haptic, name))
    return ServoSettings(**law, **device)


def gains_from_table(table: Any, source: str = "nominal") -> M.Gains:
    """:class:`~bridge.messages.Gains` from a rig's ``[gains]`` table ``{group: {k1=, k2=}}``.

    Raises
    ------
    ValidationError
        Naming the group whose gains are not numbers.
    """
    if not isinstance(table, dict) or not table:
        raise ValidationError("gains", "expected tables [gains] with GROUP = {k1 = .., k2 = ..}")
    k1, k2 = [], []
    for name, g in table.items():
        try:
            k1.append(float(g["k1"]))
            k2.append(float(g["k2"]))
        except (KeyError, TypeError, ValueError):
            raise ValidationError(f"gains.{name}", "needs numbers k1 and k2") from None
    return M.Gains(tuple(table), k1, k2, source)


def read_rig_loop(path: Any) -> tuple[HapticSettings, M.Gains]:
    """Return the ``[haptic]`` settings and the ``[gains]`` of a rig file (for a device node).

    Raises
    ------
    ValidationError
        If the file cannot be read or a setting is unusable (naming the field and the file).
    """
    from pathlib import Path

    from lfh_casadi.session.files import read_toml

    doc = read_toml(Path(path), "rig", "rig file")
    try:
        return HapticSettings.from_mapping(doc.get("haptic", {})), gains_from_table(
            doc.get("gains"))
    except ValidationError as exc:
        raise ValidationError(exc.field, str(exc).split(": ", 1)[-1], str(path)) from None


class _Rows(NamedTuple):
    """The rows of one sample (what the sample encoder reads of a ConstraintSet)."""

    h: np.ndarray
    grad: np.ndarray
    hess: np.ndarray
    group: np.ndarray


class _Used(NamedTuple):
    """The rows message of one sample (what the sample encoder reads of a ConstraintArray)."""

    constraints: _Rows
    stamp_ns: int
    frame_id: str


def servo_time(stamp_ns: int, rx: float, offset_ns: int) -> float | None:
    """Return a bus stamp [wall ns] on the servo's clock [s]; None if it cannot be used.

    ``offset_ns`` is wall minus servo clock; ``rx`` the receive time on the
    servo's clock. A zero stamp, or one more than :data:`FUTURE_STAMP_S` after
    ``rx``, is unusable (the caller takes ``rx`` and counts it).
    """
    t = (stamp_ns - offset_ns) * 1e-9
    if stamp_ns <= 0 or t > rx + FUTURE_STAMP_S:
        return None
    return t


class TickSamples:
    """The parts of a tick's ``Sample`` that come from its servo record (shared by both loops).

    Keeps the rows sets handed to the servo by id, so a record's rows
    (``rows_id``, each slot's ``index`` and propagated ``h``) become the
    sample's rows, and advances the loop's gains table with the records so
    the sample carries the gains of its tick.

    Parameters
    ----------
    loop_gains
        The loop's gains (its lock is held around :meth:`rows_and_gains`).
    dim, frame_id
        The loop's dimension and frame.
    """

    def __init__(self, loop_gains: LoopGains, dim: int, frame_id: str) -> None:
        self.loop_gains, self.dim, self.frame_id = loop_gains, dim, frame_id
        self._rows: OrderedDict[int, tuple[Any, ConstraintSet]] = OrderedDict()
        #: the Python table ramps once the ticks use the gains set of this id
        self.ramp_from_id = 0
        self.unknown_rows = 0
        self._last: tuple[Any, _Used] | None = None
        empty = ConstraintSet.empty(dim)
        self._empty = _Rows(empty.h, empty.grad, empty.hess, empty.group)

    def remember(self, rows_id: int, msg: Any, rows: ConstraintSet) -> None:
        """Keep the rows set ``rows_id`` (of message ``msg``) for the records that use it."""
        self._rows[rows_id] = (msg, rows)
        while len(self._rows) > _ROWS_KEPT:
            self._rows.popitem(last=False)

    def rows(self, rec: np.void) -> _Used:
        """Return the rows message of a record: the rows its QP took, ``h`` propagated."""
        n = int(rec["n_rows"])
        entry = self._rows.get(int(rec["rows_id"]))
        if entry is None and n:
            self.unknown_rows += 1   # the rows set was dropped from memory
        if entry is None or n == 0:
            stamp = entry[0].stamp_ns if entry is not None else 0
            return _Used(self._empty, stamp,
                         self.frame_id if entry is None else entry[0].frame_id)
        msg, rows = entry
        slots = rec["rows"][:n]
        key = (int(rec["rows_id"]), slots["index"].tobytes(), slots["h"].tobytes())
        if self._last is not None and self._last[0] == key:
            return self._last[1]    # the same rows as the last tick: the encoder's cache hits
        idx = slots["index"]
        used = _Used(_Rows(slots["h"].copy(), rows.grad[idx], rows.hess[idx],
                           rows.group[idx]), msg.stamp_ns, msg.frame_id)
        self._last = (key, used)
        return used

    def gains(self, rec: np.void, used: _Used) -> M.Gains:
        """Return the gains message of a tick: the table advanced to the tick."""
        lg = self.loop_gains
        table = lg.table
        if table.ramping and int(rec["gains_id"]) >= self.ramp_from_id:
            table.advance(float(rec["t"]))   # starts at the tick that first used the set
        if table.version != lg.version:
            lg.rebuild(ramp_tick=True)
        msg = lg.message
        n = int(rec["n_rows"])
        if table.ramping and n:
            # the servo's own per-row gains of this tick (exactly what the QP used)
            k1, k2 = msg.k1.copy(), msg.k2.copy()
            slots = rec["rows"][:n]
            k1[used.constraints.group] = slots["k1"]
            k2[used.constraints.group] = slots["k2"]
            out = object.__new__(M.Gains)
            for name, value in (("group_names", msg.group_names), ("k1", k1), ("k2", k2),
                                ("source", msg.source), ("stamp_ns", msg.stamp_ns)):
                object.__setattr__(out, name, value)
            msg = out
        return msg


def hand_rows(servo: Servo, msg: Any, loop_gains: LoopGains, lock: threading.Lock,
              samples: TickSamples, fault: Callable[..., None], m_max: int,
              stamp: float) -> None:
    """Hand a received ``ConstraintArray`` to the servo (the closest rows if too many).

    Rows past ``m_max`` are counted (``rows/truncated``: the servo's QP takes
    the closest); groups the table does not have get the default gains
    (``rows/unknown_group``), so the samples name them.
    """
    rows = msg.constraints
    if rows.m > m_max:
        fault("rows/truncated", f"{rows.m} rows; the QP takes the closest {m_max}")
    if rows.m > servo.max_rows:
        rows = closest_rows(rows, servo.max_rows)
    if rows.m and int(rows.group.max()) >= len(loop_gains.table):
        with lock:   # the samples name the default gains of these groups
            added = loop_gains.table.ensure(int(rows.group.max()))
            loop_gains.rebuild()
        fault("rows/unknown_group", f"groups {added} get the default gains")
    with lock:   # handed over and remembered at once: no tick's record names an unknown set
        rid = servo.set_rows(rows, stamp)
        samples.remember(rid, msg, rows)


class ServoLoop:
    """The servo's bus side inside a device node (see the module docstring).

    Parameters
    ----------
    keys
        The robot's keys.
    gains
        Nominal gains per group (index order = group index of the rows).
    settings
        The ``[haptic]`` settings: the law's fields must be those the servo
        was created with (:func:`servo_settings`); gains file, gains ramp,
        A/B sets and ``frame_id`` are read here.
    servo
        The servo (created by the caller; its runner ticks it).
    runner_stats
        Returns the runner's counters (``ticks``, ``missed``, ``realtime``,
        ...: :meth:`drivers.devices.servo_device.TimedServo.stats`) for the
        status; None: the servo's own tick count only.
    name
        Name on the status key (``status/<name>``).
    status_period_s, drain_period_s
        Period of the status message and of the drain thread [s].

    Raises
    ------
    ValidationError
        If the settings do not match the servo's or an A/B gains file is unusable.
    """

    def __init__(self, keys: Keys, gains: M.Gains, settings: HapticSettings, servo: Servo, *,
                 runner_stats: Callable[[], dict[str, float]] | None = None,
                 name: str = "haptic", status_period_s: float = 1.0,
                 drain_period_s: float = 0.005) -> None:
        ss = servo.settings
        for f in dataclasses.fields(LawSettings):
            if getattr(ss, f.name) != getattr(settings, f.name):
                raise ValidationError(f"haptic.{f.name}", f"the servo runs with "
                                      f"{getattr(ss, f.name)!r}, the settings say "
                                      f"{getattr(settings, f.name)!r}; build the servo with "
                                      f"servo_settings(settings)")
        self.keys, self.settings, self.servo, self.name = keys, settings, servo, name
        self.status_period_s, self.drain_period_s = float(status_period_s), float(drain_period_s)
        self._runner_stats = runner_stats
        self.counters = Counters()
        self._warned: set[str] = set()
        self._lock = threading.Lock()
        self._gains_id = 0          # id of the gains set last handed to the servo
        self.samples: TickSamples | None = None
        self.loop_gains = LoopGains(gains, settings, self._lock, self.fault, self.counters.add,
                                    on_change=self._push_gains, name=name)
        with self._lock:
            self._push_gains(self.loop_gains.table, 0.0)
        self.samples = TickSamples(self.loop_gains, servo.dim, settings.frame_id)
        self.samples.ramp_from_id = self._gains_id
        self._state_rx = self._cons_rx = -math.inf
        self._stale = {"state": False, "constraints": False}
        self.rates = {k: RateMeter() for k in ("step", "state", "constraints")}
        self._enc = _Encoder()
        self._offset_ns = 0
        self._measure_offset()
        self.t0 = time.monotonic()
        self.seq = 0
        self.last: np.void | None = None
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._pubs: dict[str, Any] = {}
        self._samples: QueuedPublisher | None = None
        self._zero = np.zeros(3)

    # ------------------------------------------------------------- events

    def fault(self, counter: str, message: str = "", exc_info: bool = False) -> None:
        """Count a fault; log the first of each kind at warning level."""
        self.counters.add(counter)
        if counter not in self._warned:
            self._warned.add(counter)
            log.warning("%s: %s %s (counted; further ones at debug level)", self.name, counter,
                        message, exc_info=exc_info)

    # ------------------------------------------------------------- lifecycle

    def attach(self, node: Any, session: Any) -> None:
        """Declare the loop's subscribers (through ``node.subscribe``) and publishers.

        Call from the host node's ``_declare``; then :meth:`start`.
        """
        import zenoh

        k = self.keys
        self._pubs = {
            "cmd_vel": session.declare_publisher(k.cmd_vel.key, express=True),
            "force": session.declare_publisher(k.force.key, express=True,
                                               priority=zenoh.Priority.REAL_TIME),
            "status": session.declare_publisher(k.status(self.name).key),
        }
        self._samples = QueuedPublisher(session, k.sample.key, self.counters.add, "sample")
        self._decoder = node.decoder
        node.subscribe(k.state.key, self._on_state, "state")
        node.subscribe(k.constraints.key, self._on_constraints, "constraints")
        node.subscribe(k.gains.key, self._on_gains, "gains")
        self.loop_gains.poll(time.monotonic(), force=True)

    def start(self) -> None:
        """Start the drain thread (after :meth:`attach`)."""
        if self._thread is not None:
            return
        self._stop.clear()
        self._thread = threading.Thread(target=self._drain_main, name=f"lfh-{self.name}-drain",
                                        daemon=True)
        self._thread.start()

    def close(self) -> None:
        """Stop the drain thread, publish what is left, a zero command and a last status.

        Call once the runner stopped ticking (the host's ``_finish``).
        """
        self._stop.set()
        if self._thread is not None:
            self._thread.join(2.0)
            self._thread = None
        if not self._pubs:
            return
        try:
            self.drain_once()
            self.send_stop()
            self.publish_status()
        except Exception:  # noqa: BLE001 - closing anyway
            log.exception("%s: error while closing", self.name)
        if self._samples is not None:
            self._samples.close()   # what the servo ticked before stop reaches the recorder
        self._pubs = {}

    def send_stop(self) -> None:
        """Publish a zero ``cmd_vel`` and a zero force now (a device fault, the exit)."""
        if not self._pubs:
            return
        t_ns = time.time_ns()
        frame = self.settings.frame_id
        self._pubs["cmd_vel"].put(cdr.pack_stamped_pair(t_ns, frame, (0.0, 0.0, 0.0),
                                                        (0.0, 0.0, 0.0)))
        self._pubs["force"].put(self._enc.force(self._zero, t_ns, frame))

    # ------------------------------------------------------------- clock

    def _measure_offset(self) -> None:
        self._offset_ns = time.time_ns() - time.monotonic_ns()

    def to_servo_time(self, stamp_ns: int, rx: float) -> float:
        """Return a bus stamp [wall ns] on the servo's clock [s] (see the module docstring)."""
        t = servo_time(stamp_ns, rx, self._offset_ns)
        if t is None:
            self.fault("clock/stamp_replaced", "a zero stamp, or one more than "
                                               f"{FUTURE_STAMP_S:g} s in the future (another "
                                               "host's clock?): the receive time is used")
            return rx
        return t

    def to_bus_stamp(self, t: float) -> int:
        """Return a servo time [s] as a bus stamp [wall ns]."""
        return int(round(t * 1e9)) + self._offset_ns

    # ------------------------------------------------------------- inputs

    def _on_state(self, sample: Any) -> None:
        msg = self._decoder.decode(sample.key_expr, sample.payload)
        if msg is None:
            return
        rx = time.monotonic()
        d = self.servo.dim
        self.servo.set_state(msg.pos_m[:d], msg.vel_m_s[:d], self.to_servo_time(msg.stamp_ns, rx))
        self._state_rx = rx
        self.rates["state"].tick()

    def _on_constraints(self, sample: Any) -> None:
        msg = self._decoder.decode(sample.key_expr, sample.payload)
        if msg is None:
            return
        if msg.dim != self.settings.dim:
            self.fault("rows/dim_mismatch", f"constraints in {msg.dim} dimensions, the loop "
                                            f"runs in {self.settings.dim}")
            return
        rx = time.monotonic()
        hand_rows(self.servo, msg, self.loop_gains, self._lock, self.samples, self.fault,
                  self.settings.m_max, self.to_servo_time(msg.stamp_ns, rx))
        self._cons_rx = rx
        self.rates["constraints"].tick()

    def _on_gains(self, sample: Any) -> None:
        msg = self._decoder.decode(sample.key_expr, sample.payload)
        if msg is not None:
            self.loop_gains.on_message(msg)

    def _push_gains(self, table: GainsTable, ramp_s: float) -> None:
        """Hand the table's target gains to the servo (called under ``_lock``)."""
        self._gains_id = self.servo.set_gains_table(table, ramp_s)
        if self.samples is not None:
            self.samples.ramp_from_id = self._gains_id

    # ------------------------------------------------------------- outputs

    def _drain_main(self) -> None:
        next_status = time.monotonic()
        while not self._stop.is_set():
            try:
                self.drain_once()
            except Exception:  # noqa: BLE001 - the thread must keep running
                self.fault("fault/drain", exc_info=True)
            now = time.monotonic()
            self.loop_gains.poll(now)
            if now >= next_status:
                self._measure_offset()
                self.publish_status()
                next_status = now + self.status_period_s
            self._stop.wait(self.drain_period_s)

    def drain_once(self) -> int:
        """Publish the records queued in the servo's ring; how many."""
        recs = self.servo.drain()
        for rec in recs:
            self._publish(rec)
        if len(recs):
            self.last = recs[-1]
        self._watch(time.monotonic())
        return len(recs)

    def _publish(self, rec: np.void) -> None:
        s = self.settings
        d = self.servo.dim
        stamp = self.to_bus_stamp(float(rec["t"]))
        x_vd = rec["x_vd"]
        force = rec["force"][:d].copy()
        frame = s.frame_id
        pubs = self._pubs
        try:
            pubs["cmd_vel"].put(cdr.pack_stamped_pair(
                stamp, frame, (float(x_vd[0]), float(x_vd[1]), float(x_vd[2])),
                (0.0, 0.0, 0.0)))
            pubs["force"].put(self._enc.force(force, stamp, frame))
        except Exception:  # noqa: BLE001
            self.fault("fault/publish", exc_info=True)
        with self._lock:
            used = self.samples.rows(rec)
            gains = self.samples.gains(rec, used)
        seq = self.seq
        self.seq += 1
        self.rates["step"].tick()
        if self._samples is not None:   # encoded on the sender thread
            self._samples.put(functools.partial(
                self._enc.sample, stamp, float(rec["t"]) - self.t0, rec["x_p"][:d].copy(),
                rec["x_v"][:d].copy(), x_vd[:d].copy(), rec["u_ref"][:d].copy(), used, gains,
                s.k_f, s.dt_ref, force, int(rec["status"]), seq, frame, s.f_max))

    # ------------------------------------------------------------- health

    def _watch(self, now: float) -> None:
        for key, rx in (("state", self._state_rx), ("constraints", self._cons_rx)):
            stale = now - rx > self.settings.stale_s
            if stale and not self._stale[key]:
                self.fault(f"watchdog/{key}_stale", "the servo ramps the force to zero")
            self._stale[key] = stale

    def health(self) -> tuple[dict[str, float], int, str]:
        """Rates, watchdog state and a one-line message."""
        now = time.monotonic()
        rates = {k: r.rate(now) for k, r in self.rates.items()}
        stale = [k for k, v in self._stale.items() if v]
        last = self.last
        scale = 0.0 if last is None else float(last["scale"])
        if last is None:
            return rates, M.WATCHDOG_WARN, "no servo tick yet"
        if stale and scale == 0.0:
            return rates, M.WATCHDOG_TRIPPED, f"stale {', '.join(stale)}: force is zero"
        if stale or scale < 1.0:
            message = f"stale {', '.join(stale)}: force ramping" if stale else "force ramping up"
            return rates, M.WATCHDOG_WARN, message
        if int(last["status"]) & Status.BAD_INPUT:
            return rates, M.WATCHDOG_WARN, "bad input (non-finite stylus or state): zero force"
        return rates, M.WATCHDOG_OK, f"running in the servo, gains {self.loop_gains.shown_source}"

    def stats(self) -> dict[str, int]:
        """Return the servo's counters for the status (``servo/*``)."""
        sv = self.servo
        try:
            out = {"servo/ticks": sv.ticks, "servo/overflows": sv.overflows}
        except ValidationError:   # the servo is closed: its last counters
            return dict(getattr(self, "_last_stats", {}))
        if self._runner_stats is not None:
            r = self._runner_stats()
            out.update({"servo/ticks": int(r.get("ticks", sv.ticks)),
                        "servo/missed": int(r.get("missed", 0)),
                        "servo/realtime": int(r.get("realtime", 0)),
                        "servo/max_period_ms": int(math.ceil(r.get("max_period_ms", 0.0)))})
        self._last_stats = out
        return out

    def status(self) -> M.Status:
        """Return the loop's :class:`~bridge.messages.Status`."""
        rates, watchdog, message = self.health()
        counters = {**self.counters.snapshot(), **self.stats(), "steps": self.seq}
        if self.samples.unknown_rows:
            counters["sample/rows_unknown"] = self.samples.unknown_rows
        return M.Status(self.name, rates, counters, watchdog, message, time.time_ns())

    def publish_status(self) -> None:
        """Publish :meth:`status` now."""
        pub = self._pubs.get("status")
        if pub is None:
            return
        try:
            pub.put(M.encode(self.status()))
        except Exception:  # noqa: BLE001 - status is best effort
            self.fault("fault/status", exc_info=True)
