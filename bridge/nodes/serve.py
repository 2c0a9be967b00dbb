"""Run one bus node in the foreground until Ctrl-C, SIGTERM, a time limit or its own end.

Shared by the rig nodes (``lfh run haptic|sim|stylus``, ``lfh record``) and
the drone drivers (``lfh run tello``, ...). It imports nothing but the
standard library, so both can use it without an import cycle and ``lfh up``
children start fast.
"""

from __future__ import annotations

import gc
import logging
import signal
import sys
import threading
import time
from typing import Any

log = logging.getLogger(__name__)


def serve(node: Any, seconds: float = 0.0) -> int:
    """Run ``node`` until Ctrl-C / SIGTERM, ``seconds`` or its own end; 0 when clean.

    Parameters
    ----------
    node
        A started-on-demand bus node: ``start()``, ``stop()``, ``wait(timeout_s)``,
        ``running``, ``status()``, ``name`` and ``keys`` (a
        :class:`~bridge.nodes.base.Node`).
    seconds
        Stop after this long [s]; 0 runs until a signal or the node's end.

    Returns
    -------
    int
        0: the node stopped cleanly, or was interrupted while starting (its
        ``start`` cleans up after itself).

    Notes
    -----
    In the main thread SIGINT and SIGTERM both end the wait. The node's
    ``stop`` (with a driver's failsafe: hover, hold, land) runs on every way
    out once the node has started, and further Ctrl-C / SIGTERM are ignored,
    with a message, while it runs (it is bounded). The previous handlers are
    restored at the end. The last line printed holds the node's status
    message and its non-zero counters (the ``timing/*`` ones left out).
    """
    def on_signal(_sig: int, _frame: Any) -> None:
        raise KeyboardInterrupt

    def while_stopping(_sig: int, _frame: Any) -> None:
        print(f"lfh: {node.name} is stopping (bounded), please wait", file=sys.stderr,
              flush=True)

    in_main = threading.current_thread() is threading.main_thread()
    old: dict[int, Any] = {}
    if in_main:
        old = {sig: signal.signal(sig, on_signal) for sig in (signal.SIGTERM, signal.SIGINT)}
    t_end = time.monotonic() + seconds if seconds > 0 else float("inf")
    try:
        try:
            node.start()
        except KeyboardInterrupt:
            print(f"lfh: {node.name} interrupted while starting", file=sys.stderr, flush=True)
            return 0
        # what starting allocated (modules, solver, session) leaves the collector's
        # view: its full collections then stay short inside the 1 kHz callbacks
        gc.freeze()
        try:
            print(f"lfh: {node.name} running on {node.keys.prefix}/ (Ctrl-C stops)",
                  file=sys.stderr, flush=True)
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
            try:   # the final counters: a recorder has drained and written everything by now
                st = node.status()
            except Exception:  # noqa: BLE001 - a node that cannot report once stopped
                log.debug("%s: no status after stop; printing the last one", node.name)
    finally:
        for sig, handler in old.items():
            signal.signal(sig, handler)
    faults = {k: v for k, v in st.counters.items() if v and not k.startswith("timing/")}
    print(f"lfh: {node.name} stopped; {st.message}; counters {faults}", file=sys.stderr,
          flush=True)
    return 0
