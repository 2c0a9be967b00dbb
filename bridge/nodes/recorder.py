"""The recorder as a bus node (``lfh record``).

Wire format
-----------
Subscribes ``lfh/<robot>/**`` (or a host's keys, below) and writes every
payload of a known key, as received (raw CDR, no re-encode), into a rosbag2
folder with MCAP storage
(:class:`bridge.recording.RecordingWriter`, chunks compressed with
``compression``), camera frames included. The log time of a message is its
receive time (``time.time_ns()``). Publishes ``status/recorder`` (on a rig with
hosts ``status/recorder-<host>``, one per host).

Only payloads that decode as their key's type are written (any client can
put bytes on the bus, and a standard reader's decode loop stops at the
first one that does not decode): the others are dropped and counted,
``dropped/<key>/undecodable`` in the status. The check is the CDR parser
of the type's schema (:func:`bridge.recording.decodes_as`: about 40 µs per
sample, 4 % of a core at 1 kHz; ``scripts/bench_record.py``).

Payloads wait in a Zenoh FIFO channel (no Python on the network thread, so
a busy writer never stalls the link); a writer thread blocks on it, writes
each payload and closes the open MCAP chunk once it is ``flush_s`` old, so a
killed recorder loses at most about ``flush_s`` (0.1 s) of data. The node's
thread wakes the writer every ``period_s`` with a session-local marker put
(an attachment holding a per-process token, never sent to the bus, never
written) so the chunk is closed on time when the bus is quiet. On stop the
subscribers are undeclared and each writer thread drains its channel
before it ends. A blocking receive, rather than polling the channel, keeps
the recorder from adding latency to the 1 kHz loop it records. Payloads on
keys that are not the robot's and payloads above a key's size limit are
dropped and counted.

What it subscribes: ``lfh/<robot>/**``, or on a rig with hosts (``lfh up
--host``, ``[record] scope = "host"``, the default) one subscriber per key
of the robot except the keys only *other* hosts' nodes publish
(:func:`bridge.security.host_recording`), each with its own channel and
writer thread, one write at a time. A host's recorder then pulls nothing
across the link between hosts that the host's own nodes do not: the
operator's 1 kHz ``sample`` and ``force`` stay on the operator's host, and
the drone host's recorder does not ask for them (on a lossy link between
hosts, TCP's throughput is far below what 1 kHz streams need). Every key is
in some host's recording; ``scope = "rig"`` makes every recorder record
everything, as on one host.

Samples lost before the recorder (by the sender's Zenoh queue, whose
congestion control drops what does not fit) show as gaps in their ``seq``
(the last 8 bytes of a ``lfh_msgs/Sample``): the status counts the gaps
(``samples/gaps``) and the samples missing in them (``samples/missing``);
every payload the recorder receives is written (``received == written``
unless something was dropped and counted above). A recording cut by a kill
is made whole again by ``lfh record --recover DIR``
(:func:`bridge.recording.recover`).

Clocks: on a rig across hosts (each host's router answers clock queries,
``lfh up --host``) the recorder measures every host's clock offset to its
own clock (:func:`bridge.clocks.measure_clocks`) one second after it starts
and then every ``clock_period_s``, and writes each measurement into its own
recording as a ``lfh_msgs/msg/ClockOffsets`` on ``lfh/<robot>/clock_offsets``
(handed to the writer thread as a session-local put, never sent to the
bus; a payload on that key from the bus is dropped and counted as
``dropped/<key>/not_local``). A stamp ``t`` from host ``h`` is ``t -
offset_ns[h]`` on the recording's clock. With no host answering, nothing
is written (``clock/unanswered`` counts the rounds).
"""

from __future__ import annotations

import logging
import math
import secrets
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from bridge import messages as M
from bridge.config import BusSettings
from bridge.keys import Keys
from bridge.nodes.base import Node, RateMeter
from bridge.recording import COMPRESSIONS, DEFAULT_COMPRESSION, DEFAULT_FLUSH_S, RecordingWriter
from lfh_casadi.errors import ValidationError

log = logging.getLogger(__name__)

#: what a host's recorder records (:attr:`RecorderSettings.scope`)
SCOPES = ("host", "rig")


@dataclass(frozen=True)
class RecorderSettings:
    """Settings of the recorder (the ``[record]`` table of a rig file)."""

    #: rosbag2 folder to create; ``{robot}`` and ``{time}`` (YYYYmmdd-HHMMSS) are filled in
    out: str = "lfh-{robot}-{time}"
    #: close the open MCAP chunk once it is this old [s]
    flush_s: float = DEFAULT_FLUSH_S
    #: payloads the Zenoh channel holds for the writer (when full, the sender's
    #: congestion control applies)
    channel_capacity: int = 16384
    #: chunk compression: ``"lz4"``, ``"zstd"`` or ``"none"``
    compression: str = DEFAULT_COMPRESSION
    #: measure the hosts' clock offsets this often [s] (0: never)
    clock_period_s: float = 10.0
    #: on a rig with hosts, what a host's recorder records: ``"host"``, every key
    #: except those only other hosts publish (their own recorders record them, and
    #: their streams never cross the link for it); ``"rig"``, every key
    scope: str = "host"

    def __post_init__(self) -> None:
        if self.compression not in COMPRESSIONS:
            raise ValidationError("compression", f"expected one of {', '.join(COMPRESSIONS)}, "
                                                 f"got {self.compression!r}")
        if not (isinstance(self.clock_period_s, (int, float))
                and math.isfinite(self.clock_period_s) and self.clock_period_s >= 0):
            raise ValidationError("clock_period_s", f"expected a period >= 0 s (0: never), "
                                                    f"got {self.clock_period_s!r}")
        if self.scope not in SCOPES:
            raise ValidationError("scope", f"expected one of {', '.join(SCOPES)}, "
                                           f"got {self.scope!r}")
        if not isinstance(self.out, str) or not self.out:
            raise ValidationError("out", f"expected a folder name, got {self.out!r}")
        if not (isinstance(self.channel_capacity, int) and self.channel_capacity > 0):
            raise ValidationError("channel_capacity", f"expected an int > 0, "
                                                      f"got {self.channel_capacity!r}")

    def path_for(self, robot: str) -> Path:
        """Return the folder for ``robot`` now."""
        return Path(self.out.format(robot=robot, time=time.strftime("%Y%m%d-%H%M%S")))

    @classmethod
    def from_mapping(cls, table: dict[str, Any]) -> RecorderSettings:
        """Read the settings from a TOML table; unknown keys raise naming them."""
        from bridge.nodes.haptic import _from_mapping

        return _from_mapping(cls, table, "record")


class Recorder(Node):
    """The recorder node (see the module docstring).

    Parameters
    ----------
    keys
        The robot's keys (everything under ``lfh/<robot>/`` is recorded).
    path
        The rosbag2 folder to create.
    settings
        Flush age, queue limit and compression (``out`` is not used: ``path`` is).
    bus
        Session settings.
    subscribe
        The key expressions to record, each its own subscriber (default: one,
        ``lfh/<robot>/**``); :func:`bridge.security.host_recording` gives a
        host's. They must cover ``status/<name>`` and ``clock_offsets``
        (where the recorder's own flush and clock markers arrive).
    name
        The name it reports under (``status/<name>``): ``recorder``, and
        ``recorder-<host>`` for a host's recorder on a rig with hosts.
    """

    def __init__(self, keys: Keys, path: str | Path,
                 settings: RecorderSettings = RecorderSettings(),
                 bus: BusSettings | None = None, status_period_s: float = 1.0,
                 subscribe: tuple[str, ...] | None = None, name: str = "recorder") -> None:
        super().__init__(name, keys, bus, period_s=0.025, status_period_s=status_period_s)
        self.settings = settings
        self.subscribe = (keys.all,) if subscribe is None else tuple(subscribe)
        if not self.subscribe:
            raise ValidationError("subscribe", "expected at least one key expression")
        self.writer = RecordingWriter(path, settings.flush_s, settings.compression)
        self.path = self.writer.path
        self._subs: list[Any] = []
        self._writer_threads: list[threading.Thread] = []
        #: one payload at a time into the writer (one reader thread per subscriber)
        self._write_lock = threading.Lock()
        #: marks this process's own flush and clock puts (a peer cannot forge them)
        self._token = b"lfh-recorder:" + secrets.token_hex(16).encode()
        self.rate = RateMeter()
        self.written = 0
        self.per_key: dict[str, int] = {}
        #: samples missing between the ``seq`` of consecutive received samples
        self.samples_missing = 0
        self._last_seq: int | None = None
        self._clock_thread: threading.Thread | None = None
        self._clock_stop = threading.Event()
        #: clock measurements written (each a ClockOffsets of the hosts that answered)
        self.clock_records = 0

    @property
    def received(self) -> int:
        """Payloads taken from the subscriber (written or dropped)."""
        return self.rate.count

    def _declare(self, session: Any) -> None:
        import zenoh

        self.writer.open()
        # Zenoh FIFO channels: the network thread never waits for Python's GIL
        for expr in self.subscribe:
            sub = session.declare_subscriber(
                expr, zenoh.handlers.FifoChannel(self.settings.channel_capacity))
            self._subs.append(sub)
            thread = threading.Thread(target=self._write_loop, args=(sub.handler,),
                                      name="lfh-recorder-io", daemon=True)
            self._writer_threads.append(thread)
            thread.start()
        if self.settings.clock_period_s > 0:
            self._clock_thread = threading.Thread(target=self._clock_loop,
                                                  name="lfh-recorder-clock", daemon=True)
            self._clock_thread.start()

    def _marker(self, what: bytes, key: str | None = None, payload: bytes = b"") -> None:
        """Put a marker to this session only: flush (``b"flush"``) or clock offsets."""
        import zenoh

        self.session.put(key or self.keys.status(self.name).key, payload,
                         attachment=self._token + what,
                         allowed_destination=zenoh.Locality.SESSION_LOCAL)

    def _clock_loop(self) -> None:
        """Measure the hosts' clocks after 1 s and every ``clock_period_s``; hand them on."""
        from bridge.clocks import measure_clocks

        wait = 1.0
        while not self._clock_stop.wait(wait):
            wait = self.settings.clock_period_s
            try:
                offsets = measure_clocks(self.session, self.keys, rounds=4, timeout_s=0.5)
                if not offsets:
                    self.counters.add("clock/unanswered")
                    continue
                msg = M.ClockOffsets(offsets, time.time_ns())
                self._marker(b"clock", self.keys.clock_offsets.key, M.encode(msg))
            except Exception:  # noqa: BLE001 - a failed measurement must not stop recording
                if self._clock_stop.is_set():
                    return
                self.fault("fault/clock", exc_info=True)

    def _periodic(self, now: float) -> None:
        if self.settings.flush_s:
            self._marker(b"flush")

    def _write_loop(self, channel: Any) -> None:
        """Write what one subscriber's channel holds, until it is undeclared and drained."""
        while True:
            try:
                sample = channel.recv()
            except Exception:  # noqa: BLE001 - undeclared, and everything in it written
                return
            with self._write_lock:
                self._handle(sample)

    def _handle(self, sample: Any) -> None:
        w, token = self.writer, self._token
        att = sample.attachment
        if att is not None and (mark := att.to_bytes()).startswith(token):
            if mark == token + b"clock":
                self._write_local(sample)
                return
            try:
                w.flush_due()
            except Exception:  # noqa: BLE001
                self.fault("fault/flush", exc_info=True)
            return
        self.rate.tick()
        try:
            self._write(sample)
        except Exception:  # noqa: BLE001 - one bad write must not end the recording
            self.fault("fault/write", str(sample.key_expr), exc_info=True)
        if w.flush_s and self.written % 64 == 0:
            w.flush_due()

    def _write_local(self, sample: Any) -> None:
        """Write this recorder's own clock measurement (a session-local put)."""
        key, data = str(sample.key_expr), sample.payload.to_bytes()
        try:
            if self.writer.write(key, self.keys.clock_offsets.ros_type, time.time_ns(), data):
                self.clock_records += 1
                self.per_key[key] = self.per_key.get(key, 0) + 1
        except Exception:  # noqa: BLE001
            self.fault("fault/write", key, exc_info=True)

    def _write(self, sample: Any) -> None:
        t_ns = time.time_ns()
        key = str(sample.key_expr)
        if key == self.keys.clock_offsets.key:
            self.fault(f"dropped/{key}/not_local", "clock offsets on the bus: only the "
                                                   "recorder's own measurements are written")
            return
        route = self.decoder.route(key)
        if route is None:
            self.fault("dropped/unknown_key", key)
            return
        data = sample.payload.to_bytes()
        limit = route[1]
        if limit is not None and len(data) > limit:
            self.fault(f"dropped/{key}/oversized", f"{len(data)} bytes > {limit}")
            return
        if not self.writer.write(key, route[0], t_ns, data):
            self.fault(f"dropped/{key}/undecodable", f"{len(data)} bytes that are not a "
                                                     f"CDR {route[0]}")
            return
        self.written += 1
        self.per_key[key] = self.per_key.get(key, 0) + 1
        if key == self.keys.sample.key and len(data) >= 20:
            # seq is the uint64 before the last field (f_max, a float64): both 8-aligned
            self._check_seq(int.from_bytes(data[-16:-8], "little"))

    def _check_seq(self, seq: int) -> None:
        """Count the samples missing before ``seq`` (a smaller seq: the loop restarted)."""
        last, self._last_seq = self._last_seq, seq
        if last is not None and seq > last + 1:
            missing = seq - last - 1
            self.samples_missing += missing
            self.counters.add("samples/missing", missing)
            self.fault("samples/gaps", f"seq {last} -> {seq}: {missing} samples lost before "
                                       "the recorder (the sender's queue drops under load)")

    def _finish(self) -> None:
        self._clock_stop.set()
        if self._clock_thread is not None:
            self._clock_thread.join(5.0)
        for sub in self._subs:   # each reader drains its channel, then ends
            try:
                sub.undeclare()
            except Exception:  # noqa: BLE001
                log.warning("%s: could not undeclare a subscriber", self.name)
        for thread in self._writer_threads:
            thread.join(30.0)
        self._subs, self._writer_threads = [], []
        self.writer.close()
        log.info("%s: wrote %d messages to %s", self.name, self.written, self.path)

    def health(self) -> tuple[dict[str, float], int, str]:
        """Receive rate and the output folder."""
        self.counters_extra = {"received": self.received, "written": self.written,
                               "chunks": self.writer.chunks_flushed}
        watchdog = M.WATCHDOG_OK
        return {"messages": self.rate.rate()}, watchdog, f"recording to {self.path}"

    def status(self) -> M.Status:
        """Status with message counters (``received``, ``written``, ``chunks``)."""
        st = super().status()
        counters = {**st.counters, **getattr(self, "counters_extra", {})}
        return M.Status(st.node, st.rates_hz, counters, st.watchdog, st.message, st.stamp_ns)
