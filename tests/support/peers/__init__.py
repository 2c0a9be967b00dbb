"""Protocol peers for the driver tests (real wire formats on 127.0.0.1) and helpers."""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from typing import Any

from tests.support.net import free_port, wait_until
from tests.support.peers.threaded import ThreadedPeer

__all__ = ["Collector", "Publisher", "ThreadedPeer", "free_port", "wait_until"]


class Publisher(ThreadedPeer):
    """Publish a payload on a Zenoh key at a fixed rate from a thread until stopped."""

    def __init__(self, session: Any, key: str, payload: Callable[[], bytes],
                 rate_hz: float = 50.0) -> None:
        self.pub = session.declare_publisher(key)
        self.payload = payload
        self.period_s = 1.0 / rate_hz
        self.last_t = -1.0
        self.count = 0
        super().__init__(f"publish {key}")

    def stop(self) -> float:
        """Stop publishing; the ``time.monotonic`` of the last put."""
        super().stop()
        return self.last_t

    def _run(self) -> None:
        while not self._stop.is_set():
            self.pub.put(self.payload())
            self.last_t = time.monotonic()
            self.count += 1
            self._stop.wait(self.period_s)


class Collector:
    """Keep every sample of a Zenoh key, decoded, with its receive time."""

    def __init__(self, session: Any, key: str, decode: Callable[[bytes], Any]) -> None:
        self.items: list[tuple[float, Any]] = []
        self._lock = threading.Lock()
        self.decode = decode
        self.sub = session.declare_subscriber(key, self._on)

    def _on(self, sample: Any) -> None:
        msg = self.decode(sample.payload.to_bytes())
        with self._lock:
            self.items.append((time.monotonic(), msg))

    def last(self) -> Any:
        """Newest message, or ``None``."""
        with self._lock:
            return self.items[-1][1] if self.items else None

    def since(self, t: float) -> list[Any]:
        """Messages received after ``t``."""
        with self._lock:
            return [m for ti, m in self.items if ti > t]
