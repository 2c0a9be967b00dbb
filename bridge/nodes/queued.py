"""A publisher that sends from its own thread, so a slow bus never stalls the caller.

The haptic loop's samples are for the recorder: none may be lost, but the
``cmd_vel`` callback that makes them must not wait for the network either.
Zenoh's default congestion control drops a message when its transmission
queue is full (seen under CPU load as gaps of tens to hundreds of samples in
a recording); blocking inside the callback would delay the next force
instead.  :class:`QueuedPublisher` takes both out of the callback: the caller
enqueues a zero-argument callable that builds the payload (encoding happens
on the sender thread too), and the sender publishes with blocking congestion
control.  The queue is bounded: past ``max_queued`` items (10 s at 1 kHz by
default) new items are dropped and counted instead of growing memory.
"""

from __future__ import annotations

import logging
import queue
import threading
import time
from collections.abc import Callable
from typing import Any

log = logging.getLogger(__name__)

_STOP = object()


class QueuedPublisher:
    """Send payloads on ``key`` from a thread of its own (see the module docstring).

    Parameters
    ----------
    session
        An open Zenoh session.
    key
        The key expression to publish on.
    on_event
        Called with a counter name: ``"dropped/<name>/queue_full"`` when an
        item is refused, ``"fault/publish_<name>"`` when building or sending
        one raised.
    name
        Short name used in the counters and the thread name.
    max_queued
        Items waiting at most; beyond it :meth:`put` drops (and counts).
    period_s
        The sender wakes at most once per period and sends what queued up
        meanwhile (samples reach the bus at most this much later).
    """

    def __init__(self, session: Any, key: str, on_event: Callable[[str], None], name: str,
                 max_queued: int = 10_000, period_s: float = 0.005) -> None:
        import zenoh

        self._pub = session.declare_publisher(
            key, congestion_control=zenoh.CongestionControl.BLOCK)
        self._on_event = on_event
        self._name = name
        self._max = int(max_queued)
        self._period_s = float(period_s)
        self._queue: queue.SimpleQueue[Any] = queue.SimpleQueue()
        self._thread = threading.Thread(target=self._main, name=f"lfh-send-{name}", daemon=True)
        self._thread.start()

    def put(self, build: Callable[[], bytes]) -> bool:
        """Queue ``build`` (called on the sender thread); False if the queue was full."""
        if self._queue.qsize() >= self._max:
            self._on_event(f"dropped/{self._name}/queue_full")
            return False
        self._queue.put(build)
        return True

    def close(self, timeout_s: float = 2.0) -> None:
        """Send what is queued (bounded wait), then stop the thread and undeclare."""
        self._queue.put(_STOP)
        self._thread.join(timeout_s)
        if self._thread.is_alive():
            log.warning("%s sender: %d items still queued after %.1f s", self._name,
                        self._queue.qsize(), timeout_s)
            return
        try:
            self._pub.undeclare()
        except Exception:  # noqa: BLE001 - the session closes anyway
            pass

    def _main(self) -> None:
        while True:
            batch = [self._queue.get()]
            while True:  # what queued up meanwhile goes out in the same wake-up
                try:
                    batch.append(self._queue.get_nowait())
                except queue.Empty:
                    break
            for build in batch:
                if build is _STOP:
                    return
                try:
                    self._pub.put(build())
                except Exception:  # noqa: BLE001 - the sender must outlive one bad item
                    self._on_event(f"fault/publish_{self._name}")
                    log.debug("%s sender: an item failed", self._name, exc_info=True)
            # one wake-up per period, not per item: each wake-up of this thread takes the
            # GIL from the caller's (the 1 kHz callback's) thread
            time.sleep(self._period_s)
