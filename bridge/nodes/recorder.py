"""The recorder as a bus node (``lfh record``).

Wire format
-----------
Subscribes ``lfh/<robot>/**`` and writes every payload of a known key, as
received (raw CDR, no decode), into a rosbag2 folder with MCAP storage
(:class:`bridge.recording.RecordingWriter`), camera frames included. The
log time of a message is its receive time (``time.time_ns()``). Publishes
``status/recorder``.

Payloads wait in a Zenoh FIFO channel (no Python on the network thread, so
a busy writer never stalls the link); one writer thread takes them, writes
them and closes the open MCAP chunk once it is ``flush_s`` old, so a killed
recorder loses at most about ``flush_s`` (0.1 s) of data. Payloads on keys
that are not the robot's and payloads above a key's size limit are dropped
and counted.
"""

from __future__ import annotations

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
    #: payloads the Zenoh channel holds for the writer (when full, the sender's
    #: congestion control applies)
    channel_capacity: int = 16384

    def __post_init__(self) -> None:
        if not isinstance(self.out, str) or not self.out:
            raise ValidationError("out", f"expected a folder name, got {self.out!r}")
        if not (isinstance(self.channel_capacity, int) and self.channel_capacity > 0):
            raise ValidationError("channel_capacity", f"expected an int > 0, "
                                                      f"got {self.channel_capacity!r}")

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
        super().__init__("recorder", keys, bus, period_s=0.05, status_period_s=status_period_s)
        self.settings = settings
        self.writer = RecordingWriter(path, settings.flush_s)
        self.path = self.writer.path
        self._sub: Any = None
        self._writer_thread: threading.Thread | None = None
        self._writer_stop = threading.Event()
        self.rate = RateMeter()
        self.written = 0
        self.per_key: dict[str, int] = {}

    @property
    def received(self) -> int:
        """Payloads taken from the subscriber (written or dropped)."""
        return self.rate.count

    def _declare(self, session: Any) -> None:
        import zenoh

        self.writer.open()
        # a Zenoh FIFO channel: the network thread never waits for Python's GIL
        self._sub = session.declare_subscriber(
            self.keys.all, zenoh.handlers.FifoChannel(self.settings.channel_capacity))
        self._writer_thread = threading.Thread(target=self._write_loop, name="lfh-recorder-io",
                                               daemon=True)
        self._writer_thread.start()

    def _write_loop(self) -> None:
        w, sub = self.writer, self._sub
        idle = 0.0005
        while True:
            try:
                sample = sub.try_recv()
            except Exception:  # noqa: BLE001 - the subscriber is gone: drain done
                sample = None
                self._writer_stop.set()
            if sample is None:
                try:
                    w.flush_due()
                except Exception:  # noqa: BLE001
                    self.fault("fault/flush", exc_info=True)
                if self._writer_stop.is_set():
                    return
                time.sleep(idle)
                continue
            self.rate.tick()
            try:
                self._write(sample)
            except Exception:  # noqa: BLE001 - one bad write must not end the recording
                self.fault("fault/write", str(sample.key_expr), exc_info=True)
            if w.flush_s and self.written % 64 == 0:
                w.flush_due()

    def _write(self, sample: Any) -> None:
        t_ns = time.time_ns()
        key = str(sample.key_expr)
        spec = self.keys.spec_for(key)
        if spec is None:
            self.fault("dropped/unknown_key", key)
            return
        data = sample.payload.to_bytes()
        limit = self.decoder.limit(key) or spec.max_bytes
        if len(data) > limit:
            self.fault(f"dropped/{key}/oversized", f"{len(data)} bytes > {limit}")
            return
        self.writer.write(key, spec.ros_type, t_ns, data)
        self.written += 1
        self.per_key[key] = self.per_key.get(key, 0) + 1

    def _finish(self) -> None:
        if self._sub is not None:
            self._writer_stop.set()  # drain what is queued, then end
            if self._writer_thread is not None:
                self._writer_thread.join(30.0)
            try:
                self._sub.undeclare()
            except Exception:  # noqa: BLE001
                pass
            self._sub = None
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
