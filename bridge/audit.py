"""What a secured router refused, counted from Zenoh's own log events.

Zenoh 1.10 enforces mutual TLS and access control but keeps no count of what
it refused: it only logs each refusal, a ``TRACE`` event of
``zenoh::net::routing::interceptor::access_control`` per denied message
(``<zid> on <subject> is unauthorized to Put (ingress) on lfh/r1/cmd_vel``),
an ``INFO`` of the same target per link whose certificate names no host of
the policy (``... did not match any configured ACL subject``: all its
messages are then dropped, and not logged one by one), and a ``WARN`` of
``zenoh_link_tls`` per refused TLS handshake (a client without a
certificate of the rig's CA). :class:`AccessAudit` turns Zenoh's
log on for exactly those targets, reads it from the process's standard
output (where Zenoh writes it) through a pipe, and counts:

* ``acl/denied`` and ``acl/denied/<action>`` (``put``, ``declare_subscriber``,
  ``query``, ...: the action in snake case), the denied messages of hosts
  the policy names (a host publishing another host's keys);
* ``acl/unknown_subject``, links of a certificate of the rig's CA for a host
  the policy does not name (every message of theirs is dropped);
* ``tls/refused``, the refused TLS handshakes (a link, not a message).

Lines that are not refusals at ``WARN`` or above are passed on to standard
error, the rest (Zenoh's trace of every *allowed* message) is dropped by a
byte search, unparsed. The cost is Zenoh formatting and writing one trace
line per message the router forwards (a few per cent of a core at the rig's
1 kHz streams); the reader drains the pipe every ``poll_s`` (50 ms) rather
than waking per line, so that it does not take the CPU from the router's
threads on the message path (waking per line cost the routed ``cmd_vel``
about 0.3 ms at p99 on a 2-core machine).

One per process (Zenoh's logger can be installed once), before the first
``zenoh.open``. ``lfh up --host`` runs one in each secured host's router and
puts its counters into the router's clock replies, which ``lfh status``
prints per host.
"""

from __future__ import annotations

import os
import re
import sys
import threading
import time
from collections.abc import Callable
from typing import IO

#: Zenoh's log filter: refusals only (plus every warning and error)
LOG_FILTER = ("warn,zenoh::net::routing::interceptor::access_control=trace,"
              "zenoh_link_tls=warn")

_ANSI = re.compile(r"\x1b\[[0-9;]*m")
_DENIED = re.compile(r"zenoh::net::routing::interceptor::access_control: .* is unauthorized "
                     r"to (?P<action>[A-Za-z /]+?)(?: \((?:ingress|egress)\))?(?: on |$)")
_UNKNOWN = re.compile(r"zenoh::net::routing::interceptor::access_control: (?P<zid>\S+) did not "
                      r"match any configured ACL subject")
_TLS = re.compile(r"zenoh_link_tls::\S+: (?P<why>.*(?:certificate|Certificate|alert|handshake"
                  r"|TLS|tls).*)")
_LEVEL = re.compile(r"\b(TRACE|DEBUG|INFO|WARN|ERROR)\b")
#: in every line of an allowed message, in none of a refusal
_ALLOWED = b" is authorized to "


def refusal(line: str) -> tuple[str, str] | None:
    """Return ``(counter, detail)`` for a log line that records a refusal, else ``None``.

    >>> refusal("... TRACE rx-0 zenoh::net::routing::interceptor::access_control: 9f on "
    ...         "Interface(lo)+Transport(Tcp)+9f is unauthorized to Put (ingress) on lfh/r1/gains")
    ('acl/denied/put', 'lfh/r1/gains')
    >>> refusal("... INFO acc-0 zenoh::net::routing::interceptor::access_control: 8f21 did "
    ...         "not match any configured ACL subject. Default permission `Deny` will be applied")
    ('acl/unknown_subject', '8f21')
    >>> refusal("... WARN acc-0 zenoh_link_tls::unicast: received fatal alert: BadCertificate")
    ('tls/refused', 'received fatal alert: BadCertificate')
    >>> refusal("... TRACE rx-0 zenoh::net::routing::interceptor::access_control: 9f on "
    ...         "x is authorized to Put (ingress) on lfh/r1/state") is None
    True
    """
    line = _ANSI.sub("", line).rstrip("\n")
    m = _DENIED.search(line)
    if m is not None:
        action = "_".join(m["action"].replace("/", " ").lower().split())
        return f"acl/denied/{action}", line[m.end():].strip()
    m = _UNKNOWN.search(line)
    if m is not None:
        return "acl/unknown_subject", m["zid"]
    m = _TLS.search(line)
    if m is not None:
        return "tls/refused", m["why"].split(". Hint:")[0].strip()
    return None


class AccessAudit:
    """Counts a router's refusals from Zenoh's log (see the module docstring).

    Parameters
    ----------
    forward
        Where log lines at ``WARN`` or above that are not refusals go
        (default: this process's standard error).
    on_refusal
        Called with ``(counter, detail)`` for each refusal (from the reader
        thread), e.g. to log the first of each kind.
    poll_s
        The reader thread's pause between reads of the log pipe [s]: counts
        lag by up to this, and the pipe holds what Zenoh writes meanwhile.
    """

    def __init__(self, forward: IO[str] | None = None,
                 on_refusal: Callable[[str, str], None] | None = None,
                 poll_s: float = 0.05) -> None:
        if not 0.0 <= poll_s <= 1.0:
            raise ValueError(f"poll_s: expected 0 to 1 s, got {poll_s!r}")
        self._forward = forward
        self._on_refusal = on_refusal
        self._poll_s = float(poll_s)
        self._lock = threading.Lock()
        self._counts: dict[str, int] = {}
        self._thread: threading.Thread | None = None

    def start(self) -> AccessAudit:
        """Send Zenoh's log to a pipe this object reads (before the first ``zenoh.open``).

        The process's file descriptor 1 becomes the pipe's write end, and
        Python's ``sys.stdout`` becomes ``sys.stderr`` (the router prints there).
        The write end is non-blocking with a 1 MiB buffer: if the reader ever
        falls that far behind, Zenoh's log lines are lost (and with them
        counts), but the router's threads never wait on the audit.
        """
        import fcntl

        import zenoh

        if self._thread is not None:
            return self
        sys.stdout.flush()
        read_fd, write_fd = os.pipe()
        try:
            fcntl.fcntl(write_fd, fcntl.F_SETPIPE_SZ, 1 << 20)
        except (AttributeError, OSError):   # an older kernel's limit: the default 64 KiB
            pass
        os.dup2(write_fd, 1)
        os.close(write_fd)
        os.set_blocking(1, False)
        sys.stdout = sys.stderr
        self._thread = threading.Thread(target=self._read, args=(read_fd,),
                                        name="lfh-access-audit", daemon=True)
        self._thread.start()
        os.environ["RUST_LOG"] = LOG_FILTER
        zenoh.init_log_from_env_or("warn")
        return self

    def counters(self) -> dict[str, int]:
        """Return the refusal counts so far (every counter of the module docstring)."""
        with self._lock:
            out = dict(self._counts)
        for name in ("acl/denied", "acl/unknown_subject", "tls/refused"):
            out.setdefault(name, 0)
        return out

    def feed(self, line: str) -> None:
        """Count one log line (the reader thread calls this; a test may too)."""
        hit = refusal(line)
        if hit is None:
            level = _LEVEL.search(_ANSI.sub("", line))
            if level is None or level.group(1) in ("WARN", "ERROR"):
                out = self._forward if self._forward is not None else sys.stderr
                out.write(_ANSI.sub("", line))
                out.flush()
            return
        counter, detail = hit
        with self._lock:
            self._counts[counter] = self._counts.get(counter, 0) + 1
            if counter.startswith("acl/denied/"):
                self._counts["acl/denied"] = self._counts.get("acl/denied", 0) + 1
        if self._on_refusal is not None:
            self._on_refusal(counter, detail)

    def feed_bytes(self, data: bytes) -> bytes:
        """Count the complete lines of ``data``; return its unfinished last line.

        The reader thread calls this with each chunk it reads. A line that
        records an *allowed* message (most of them, one per message the router
        forwards) is dropped by one byte search, before any decoding.
        """
        *lines, rest = data.split(b"\n")
        for raw in lines:
            if _ALLOWED in raw:
                continue
            try:
                self.feed(raw.decode("utf-8", "replace") + "\n")
            except Exception:  # noqa: BLE001 - the audit must never stop the router
                pass
        return rest

    def _read(self, fd: int) -> None:
        # one read per poll_s, not one wake-up per line: the router's threads share
        # the CPU with this one, and Zenoh writes a line per forwarded message
        rest = b""
        while True:
            try:
                chunk = os.read(fd, 1 << 20)
            except OSError:
                return
            if not chunk:
                if rest:
                    self.feed_bytes(rest + b"\n")
                return
            rest = self.feed_bytes(rest + chunk)
            if len(rest) > 1 << 16:   # no newline in 64 KiB: not a log line, drop it
                rest = b""
            time.sleep(self._poll_s)
