"""One daemon thread per peer: ``with peer:`` starts it, leaving the block stops it."""

from __future__ import annotations

import threading
from typing import Self


class ThreadedPeer:
    """Base of the peers served by one loop thread (``_run``) until :meth:`stop`.

    A subclass calls ``super().__init__(name)`` once its sockets exist, loops in
    ``_run`` while ``self._stop`` is not set, and closes what it opened in
    ``_close`` (called after the thread ended, or after 2 s).
    """

    def __init__(self, name: str) -> None:
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)

    def __enter__(self) -> Self:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def start(self) -> None:
        """Start the peer's thread."""
        self._thread.start()

    def stop(self) -> None:
        """Vanish: end the thread (waiting 2 s at the most), then close the sockets."""
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(2.0)
        self._close()

    def _run(self) -> None:
        raise NotImplementedError

    def _close(self) -> None:
        """Close what the peer opened (nothing here)."""
