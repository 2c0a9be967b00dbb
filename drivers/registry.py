"""The table of drone drivers ``lfh run NAME`` can start, and their runner.

Each entry maps a name to ``"module:function"``, a ``main(argv) -> int``
with its own argparse parser that shares the bus flags of
:func:`bridge.config.add_bus_arguments`. Modules are imported only when a
driver is started, so a missing optional dependency only matters for the
driver that needs it; :func:`load` then names the extra to install.

>>> sorted(DRIVERS)
['airsim', 'keyboard', 'mavlink', 'natnet', 'tello', 'touch']
"""

from __future__ import annotations

import importlib
import logging
import signal
import sys
import threading
import time
from collections.abc import Callable, Sequence
from typing import Any

from lfh_casadi.errors import ValidationError

from .errors import MissingExtra

log = logging.getLogger(__name__)

#: driver name -> "module:main"
DRIVERS: dict[str, str] = {
    "tello": "drivers.tello_node:main",
    "mavlink": "drivers.mavlink_node:main",
    "touch": "drivers.haptic_node:main",
    "keyboard": "drivers.haptic_node:main_keyboard",
    "natnet": "drivers.natnet_node:main",
    "airsim": "drivers.airsim_node:main",
}

#: driver name -> setup.cfg extra it needs (``pip install -e '.[extra]'``), besides ``bus``
EXTRAS: dict[str, str] = {
    "tello": "bus",
    "mavlink": "mavlink",
    "touch": "bus",
    "keyboard": "bus",
    "natnet": "bus",
    "airsim": "airsim",
}


def load(name: str) -> Callable[[Sequence[str] | None], int]:
    """The ``main(argv)`` of driver ``name``.

    Raises
    ------
    ValidationError
        If ``name`` is not a known driver (the message lists them).
    MissingExtra
        If the driver's optional dependency is not installed.
    """
    if name not in DRIVERS:
        raise ValidationError("driver", f"unknown driver {name!r}; known: {sorted(DRIVERS)} "
                                        f"(extras: {EXTRAS})")
    module_name, func = DRIVERS[name].split(":")
    try:
        module = importlib.import_module(module_name)
    except MissingExtra:
        raise
    except ImportError as exc:
        raise MissingExtra(exc.name or str(exc), EXTRAS.get(name, "bus")) from exc
    return getattr(module, func)


def run(name: str, argv: Sequence[str] | None = None) -> int:
    """Run driver ``name`` with ``argv``; its exit code."""
    return load(name)(argv)


def serve_node(node: Any, seconds: float = 0.0) -> int:
    """Run a bus node until Ctrl-C / SIGTERM, ``seconds`` or its own end; 0 when clean.

    The node's ``stop`` (with its failsafe: land / hold) runs on every way out,
    and further Ctrl-C / SIGTERM are ignored while it runs (it is bounded).
    """
    def on_signal(_sig: int, _frame: Any) -> None:
        raise KeyboardInterrupt

    def while_stopping(_sig: int, _frame: Any) -> None:
        print(f"lfh: {node.name} is stopping (bounded), please wait", file=sys.stderr,
              flush=True)

    in_main = threading.current_thread() is threading.main_thread()
    old = {}
    if in_main:
        old = {sig: signal.signal(sig, on_signal) for sig in (signal.SIGTERM, signal.SIGINT)}
    t_end = time.monotonic() + seconds if seconds > 0 else float("inf")
    try:
        try:
            node.start()
        except KeyboardInterrupt:
            print(f"lfh: {node.name} interrupted while starting", file=sys.stderr, flush=True)
            return 0
        print(f"lfh: {node.name} running on {node.keys.prefix}/ (Ctrl-C stops)",
              file=sys.stderr, flush=True)
        try:
            while node.running and time.monotonic() < t_end:
                node.wait(min(0.2, max(0.0, t_end - time.monotonic())))
        except KeyboardInterrupt:
            pass
        finally:
            if in_main:
                for sig in old:
                    signal.signal(sig, while_stopping)
            st = node.status()
            node.stop()
    finally:
        for sig, handler in old.items():
            signal.signal(sig, handler)
    print(f"lfh: {node.name} stopped; {st.message}", file=sys.stderr, flush=True)
    return 0
