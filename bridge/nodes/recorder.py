"""The recorder as a bus node (``lfh record``).

Wire format
-----------
Subscribes ``lfh/<robot>/**`` and writes every payload of a known key, as
received (raw CDR, no decode), into a rosbag2 folder with MCAP storage
(:class:`bridge.recording.RecordingWriter`), camera frames included. The
log time of a message is its receive time (``time.time_ns()``). Publishes
``status/recorder``.

Zenoh callbacks only enqueue; one writer thread writes and closes the open
MCAP chunk once it is ``flush_s`` old, so a killed recorder loses at most
about ``flush_s`` (0.1 s) of data. Payloads on keys that are not the robot's
and payloads above a key's size limit are dropped and counted, as is
anything that would grow the queue beyond ``max_queue_bytes``.
"""

from __future__ import annotations

import collections
import logging
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from lfh_casadi.errors import ValidationError

from .. import messages as M
from ..config import BusSettings
from ..keys import Keys
from ..recording import DEFAULT_FLUSH_S, RecordingWriter
from .base import Node, RateMeter

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class RecorderSettings:
    """Settings of the recorder (the ``[record]`` table of a rig file)."""

    #: rosbag2 folder to create; ``{robot}`` and ``{time}`` (YYYYmmdd-HHMMSS) are filled in
    out: str = "lfh-{robot}-{time}"
    #: close the open MCAP chunk once it is this old [s]
    flush_s: float = DEFAULT_FLUSH_S
    #: payload bytes waiting for the writer before new ones are dropped
    max_queue_bytes: int = 512 * 2**20

    def __post_init__(self) -> None:
        if not isinstance(self.out, str) or not self.out:
            raise ValidationError("out", f"expected a folder name, got {self.out!r}")
        if not (isinstance(self.max_queue_bytes, int) and self.max_queue_bytes > 0):
            raise ValidationError("max_queue_bytes", f"expected an int > 0, "
                                                     f"got {self.max_queue_bytes!r}")

    def path_for(self, robot: str) -> Path:
        """The folder for ``robot`` now."""
        return Path(self.out.format(robot=robot, time=time.strftime("%Y%m%d-%H%M%S")))

    @classmethod
    def from_mapping(cls, table: dict[str, Any]) -> RecorderSettings:
        """Settings from a TOML table; unknown keys raise naming them."""
        from .haptic import _from_mapping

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
        Flush age and queue limit (``out`` is not used: ``path`` is).
    bus
        Session settings.
    """

    def __init__(self, keys: Keys, path: str | Path,
                 settings: RecorderSettings = RecorderSettings(),
                 bus: BusSettings | None = None, status_period_s: float = 1.0) -> None:
        super().__init__("recorder", keys, bus, period_s=0.02, status_period_s=status_period_s)
        self.settings = settings
        self.writer = RecordingWriter(path, settings.flush_s)
        self.path = self.writer.path
        self._queue: collections.deque[tuple[str, str, int, bytes]] = collections.deque()
        self._queued_bytes = 0
        self._cv = threading.Condition()
        self._writer_thread: threading.Thread | None = None
        self._writer_stop = False
        self.rate = RateMeter()
        self.received = 0
        self.written = 0
        self.per_key: dict[str, int] = {}

    def _declare(self, session: Any) -> None:
        self.writer.open()
        self._writer_thread = threading.Thread(target=self._write_loop, name="lfh-recorder-io",
                                               daemon=True)
        self._writer_thread.start()
        self.subscribe(self.keys.all, self._on_sample, "all")

    def _on_sample(self, sample: Any) -> None:
        t_ns = time.time_ns()
        key = str(sample.key_expr)
        limit = self.decoder.limit(key)
        if limit is None:
            if key.startswith(self.keys.prefix + "/status/"):
                self.fault("dropped/bad_status_key", key)
            else:
                self.fault("dropped/unknown_key", key)
            return
        data = sample.payload.to_bytes()
        if len(data) > limit:
            self.fault(f"dropped/{key}/oversized", f"{len(data)} bytes > {limit}")
            return
        spec = self.keys.spec_for(key)
        with self._cv:
            if self._queued_bytes + len(data) > self.settings.max_queue_bytes:
                self.fault("dropped/queue_full", key)
                return
            self._queue.append((key, spec.ros_type, t_ns, data))  # type: ignore[union-attr]
            self._queued_bytes += len(data)
            self.received += 1
            self.per_key[key] = self.per_key.get(key, 0) + 1
            self._cv.notify()
        self.rate.tick()

    def _write_loop(self) -> None:
        w = self.writer
        while True:
            with self._cv:
                if not self._queue and not self._writer_stop:
                    self._cv.wait(timeout=w.flush_s / 2)
                batch = list(self._queue)
                self._queue.clear()
                self._queued_bytes = 0
                stop = self._writer_stop
            for key, ros_type, t_ns, data in batch:
                try:
                    w.write(key, ros_type, t_ns, data)
                    self.written += 1
                except Exception:  # noqa: BLE001 - one bad write must not end the recording
                    self.fault("fault/write", key, exc_info=True)
            try:
                w.flush_due()
            except Exception:  # noqa: BLE001
                self.fault("fault/flush", exc_info=True)
            if stop and not batch:
                return

    def _finish(self) -> None:
        with self._cv:
            self._writer_stop = True
            self._cv.notify()
        if self._writer_thread is not None:
            self._writer_thread.join(10.0)
        self.writer.close()
        log.info("%s: wrote %d messages to %s", self.name, self.written, self.path)

    def health(self) -> tuple[dict[str, float], int, str]:
        """Receive rate, backlog and the output folder."""
        with self._cv:
            backlog = len(self._queue)
        self.counters_extra = {"received": self.received, "written": self.written,
                               "backlog": backlog, "chunks": self.writer.chunks_flushed}
        watchdog = M.WATCHDOG_WARN if backlog > 10_000 else M.WATCHDOG_OK
        return {"messages": self.rate.rate()}, watchdog, f"recording to {self.path}"

    def status(self) -> M.Status:
        """Status with message counters (``received``, ``written``, ``backlog``)."""
        st = super().status()
        counters = {**st.counters, **getattr(self, "counters_extra", {})}
        return M.Status(st.node, st.rates_hz, counters, st.watchdog, st.message, st.stamp_ns)
