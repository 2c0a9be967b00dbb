"""What every bus node shares: its Zenoh session, a housekeeping thread, status.

A node is one object that owns its Zenoh session, its subscribers and
publishers and its thread; ``with Node(...) as node:`` starts it and stops it
(bounded waits). Subclasses declare their keys in :meth:`Node._declare`, do
periodic work in :meth:`Node._periodic` (on the node's thread) and describe
their health in :meth:`Node.health`; the base publishes a
:class:`~bridge.messages.Status` on ``status/<node>`` every
``status_period_s`` and a last one on stop.

Every subscriber callback runs through :meth:`Node._guard`: an exception is
logged once per callback and counted (``fault/callback/<name>``), never
raised into Zenoh.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from typing import Any

from bridge import decoding as D
from bridge import messages as M
from bridge.config import BusSettings
from bridge.keys import Keys

log = logging.getLogger(__name__)


class Counters:
    """Named monotone counters, safe to bump from several threads."""

    def __init__(self) -> None:
        self._values: dict[str, int] = {}
        self._lock = threading.Lock()

    def add(self, name: str, n: int = 1) -> None:
        """Add ``n`` to counter ``name``."""
        with self._lock:
            self._values[name] = self._values.get(name, 0) + n

    def get(self, name: str) -> int:
        """Return the current value of ``name`` (0 if never bumped)."""
        with self._lock:
            return self._values.get(name, 0)

    def snapshot(self) -> dict[str, int]:
        """Return a copy of every counter."""
        with self._lock:
            return dict(self._values)


class RateMeter:
    """Event rate [Hz] over the interval between two :meth:`rate` calls."""

    def __init__(self) -> None:
        self.count = 0
        self._last_count = 0
        self._last_t = time.monotonic()

    def tick(self, n: int = 1) -> None:
        """Count ``n`` events (callers hold their own lock if they need one)."""
        self.count += n

    def rate(self, now: float | None = None) -> float:
        """Events per second since the previous call."""
        now = time.monotonic() if now is None else now
        dt = now - self._last_t
        n = self.count - self._last_count
        self._last_t, self._last_count = now, self.count
        return n / dt if dt > 0 else 0.0


class Node:
    """Base of the bus nodes (see the module docstring).

    Parameters
    ----------
    name
        Node name, the ``<node>`` of ``status/<node>``.
    keys
        The robot's keys.
    bus
        Session settings (peer on loopback, multicast scouting off by default).
    period_s
        Period of :meth:`_periodic` on the node's thread [s].
    status_period_s
        Period of the status message [s].
    """

    def __init__(self, name: str, keys: Keys, bus: BusSettings | None = None,
                 period_s: float = 0.01, status_period_s: float = 1.0) -> None:
        self.name = name
        self.keys = keys
        self.bus = bus if bus is not None else BusSettings()
        self.period_s = float(period_s)
        self.status_period_s = float(status_period_s)
        self.counters = Counters()
        self.decoder = D.Decoder(keys)
        self.session: Any = None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._subs: list[Any] = []
        self._status_pub: Any = None
        self._warned: set[str] = set()
        self.started_at = 0.0

    # -------------------------------------------------------------- lifecycle

    def __enter__(self) -> Node:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def start(self) -> None:
        """Open the session, declare keys, start the thread."""
        import zenoh

        M.warm_up()  # the codecs' first-use cost is paid here, not by the first messages
        self.session = zenoh.open(self.bus.to_zenoh())
        try:
            self._status_pub = self.session.declare_publisher(self.keys.status(self.name).key)
            self._declare(self.session)
        except BaseException:
            self.session.close()
            self.session = None
            raise
        self.started_at = time.monotonic()
        self._stop.clear()
        self._thread = threading.Thread(target=self._thread_main, name=f"lfh-{self.name}",
                                        daemon=True)
        self._thread.start()

    def stop(self, timeout_s: float = 2.0) -> None:
        """Stop the thread (bounded wait), publish a last status, close the session."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout_s)
            if self._thread.is_alive():
                log.warning("%s: thread did not stop within %.1f s", self.name, timeout_s)
            self._thread = None
        if self.session is not None:
            for sub in self._subs:
                try:
                    sub.undeclare()
                except Exception:  # noqa: BLE001 - closing anyway
                    pass
            self._subs.clear()
            try:
                self._finish()
            except Exception:  # noqa: BLE001
                log.exception("%s: error while finishing", self.name)
            self.publish_status()
            self.session.close()
            self.session = None

    def wait(self, timeout_s: float | None = None) -> bool:
        """Block until :meth:`stop` is requested (or ``timeout_s``); whether it was."""
        return self._stop.wait(timeout_s)

    def request_stop(self) -> None:
        """Ask the node's thread to end (returns at once; :meth:`stop` cleans up)."""
        self._stop.set()

    @property
    def running(self) -> bool:
        """Whether the node's thread is alive."""
        return self._thread is not None and self._thread.is_alive()

    # -------------------------------------------------------------- helpers

    def subscribe(self, key: str, callback: Callable[[Any], None], name: str,
                  remote_only: bool = False) -> None:
        """Subscribe ``callback(sample)`` to ``key``, guarded and counted."""
        import zenoh

        kw = {"allowed_origin": zenoh.Locality.REMOTE} if remote_only else {}
        self._subs.append(self.session.declare_subscriber(key, self._guard(callback, name), **kw))

    def _guard(self, fn: Callable[[Any], None], name: str) -> Callable[[Any], None]:
        def guarded(sample: Any) -> None:
            if self._stop.is_set():  # stopping: the session may already be closed
                return
            try:
                fn(sample)
            except Exception:  # noqa: BLE001 - a callback must never raise into Zenoh
                if not self._stop.is_set():
                    self.fault(f"fault/callback/{name}", exc_info=True)
        return guarded

    def decode_in_frame(self, sample: Any, frame_id: str, what: str) -> Any:
        """Decode a received sample; ``None`` (counted) if malformed or not in ``frame_id``.

        A message in another frame is dropped and counted as
        ``dropped/<what>/frame``: nodes never convert frames silently.
        """
        msg = self.decoder.decode(sample.key_expr, sample.payload)
        if msg is None:
            return None
        if msg.frame_id != frame_id:
            self.fault(f"dropped/{what}/frame", f"frame {msg.frame_id!r}, expected {frame_id!r}")
            return None
        return msg

    def fault(self, counter: str, message: str = "", exc_info: bool = False) -> None:
        """Count a fault; log the first of each kind at warning level.

        Publishing faults while the node stops (the session closing under an
        in-flight callback) are not faults and are ignored.
        """
        if self._stop.is_set() and counter.startswith("fault/publish"):
            return
        self.counters.add(counter)
        if counter not in self._warned:
            self._warned.add(counter)
            log.warning("%s: %s %s (counted; further ones at debug level)", self.name, counter,
                        message, exc_info=exc_info)
        else:
            log.debug("%s: %s %s", self.name, counter, message)

    def status(self) -> M.Status:
        """Return the node's current :class:`~bridge.messages.Status`."""
        rates, watchdog, message = self.health()
        counters = {**self.counters.snapshot(), **self.decoder.counters()}
        return M.Status(self.name, rates, counters, watchdog, message, time.time_ns())

    def publish_status(self) -> None:
        """Publish :meth:`status` now."""
        if self._status_pub is None:
            return
        try:
            self._status_pub.put(M.encode(self.status()))
        except Exception:  # noqa: BLE001 - status is best effort
            self.fault("fault/status", exc_info=True)

    def _thread_main(self) -> None:
        next_status = time.monotonic()
        while not self._stop.is_set():
            now = time.monotonic()
            try:
                self._periodic(now)
            except Exception:  # noqa: BLE001 - the thread must keep running
                self.fault("fault/periodic", exc_info=True)
            if now >= next_status:
                self.publish_status()
                next_status = now + self.status_period_s
            delay = self._next_delay(time.monotonic())
            if delay > 0:
                self._stop.wait(delay)

    def _next_delay(self, now: float) -> float:
        return self.period_s

    # -------------------------------------------------------------- for subclasses

    def _declare(self, session: Any) -> None:
        """Declare publishers and subscribers (called by :meth:`start`)."""

    def _periodic(self, now: float) -> None:
        """Periodic work on the node's thread (every ``period_s``)."""

    def _finish(self) -> None:
        """Last work before the session closes (called by :meth:`stop`)."""

    def health(self) -> tuple[dict[str, float], int, str]:
        """``(rates_hz, watchdog, message)`` for the status."""
        return {}, M.WATCHDOG_OK, ""
