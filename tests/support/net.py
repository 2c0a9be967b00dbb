"""Network helpers for the tests: free loopback ports, Zenoh endpoints, polling.

Everything binds 127.0.0.1 only.
"""

from __future__ import annotations

import socket
import time
from collections.abc import Callable
from typing import Any

LOOPBACK = "127.0.0.1"


def free_port(kind: int = socket.SOCK_DGRAM) -> int:
    """Return a port on 127.0.0.1 that was free a moment ago.

    Parameters
    ----------
    kind : int
        ``socket.SOCK_DGRAM`` (UDP, the default the vehicle peers use) or
        ``socket.SOCK_STREAM`` (TCP).

    Returns
    -------
    int
        The port number.
    """
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind((LOOPBACK, 0))
        return s.getsockname()[1]


def free_tcp_port() -> int:
    """Return a TCP port on 127.0.0.1 that was free a moment ago."""
    return free_port(socket.SOCK_STREAM)


def free_udp_port() -> int:
    """Return a UDP port on 127.0.0.1 that was free a moment ago."""
    return free_port(socket.SOCK_DGRAM)


def loopback_endpoint(port: int | None = None) -> str:
    """Return a Zenoh TCP endpoint on 127.0.0.1 (on a free port unless ``port`` is given)."""
    return f"tcp/{LOOPBACK}:{free_tcp_port() if port is None else port}"


def wait_until(predicate: Callable[[], Any], timeout_s: float = 3.0, period_s: float = 0.005,
               *, each: Callable[[], Any] | None = None) -> bool:
    """Poll ``predicate`` until it is true or ``timeout_s`` passed.

    Parameters
    ----------
    predicate : callable
        Checked every ``period_s`` seconds, and once more at the deadline.
    timeout_s : float
        How long to wait at the most.
    period_s : float
        Sleep between two checks.
    each : callable, optional
        Called before every check (e.g. to publish again while waiting).

    Returns
    -------
    bool
        Whether ``predicate`` became true.
    """
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if each is not None:
            each()
        if predicate():
            return True
        time.sleep(period_s)
    return bool(predicate())
