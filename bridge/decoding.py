"""Decoding at the bus edge: bad payloads are dropped and counted, never raised.

:func:`bridge.messages.decode` raises :class:`~lfh_casadi.errors.ValidationError`
for bytes that are not a valid message. Code that receives from the bus uses
:class:`Decoder` (by key: the key selects the type and the size limit) or
:func:`safe_decode` (by type), which return ``None`` instead: a malformed
payload, one above the key's size limit, or one on a key that is not the
robot's is dropped and counted per key, and the first drop on a key logs a
warning.
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

from bridge.keys import Keys
from bridge.messages import Message, decode
from bridge.messages.base import _int

log = logging.getLogger(__name__)


def _as_buffer(payload: Any) -> bytes | bytearray | memoryview:
    if isinstance(payload, (bytes, bytearray, memoryview)):
        return payload
    to_bytes = getattr(payload, "to_bytes", None)  # zenoh.ZBytes
    return to_bytes() if callable(to_bytes) else bytes(payload)


def safe_decode(ros_type: str, payload: Any, max_bytes: int | None = None) -> Message | None:
    """Decode, or return ``None`` for a malformed or oversized payload (never raises).

    Parameters
    ----------
    ros_type
        ROS 2 type of the payload.
    payload
        ``bytes``, ``memoryview`` or ``zenoh.ZBytes``.
    max_bytes
        Largest accepted payload; ``None`` for no limit.
    """
    msg, _ = _try_decode(ros_type, payload, max_bytes)
    return msg


def _try_decode(ros_type: str, payload: Any, max_bytes: int | None) -> tuple[Any, str | None]:
    try:
        size = len(payload)
    except TypeError:
        return None, "malformed"
    if max_bytes is not None and size > max_bytes:
        return None, "oversized"
    try:
        return decode(ros_type, _as_buffer(payload)), None
    except Exception as exc:  # noqa: BLE001 - the bus edge: a bad payload is dropped, not fatal
        log.debug("dropped %s payload: %s", ros_type, exc)
        return None, "malformed"


@dataclass
class KeyCounts:
    """What a :class:`Decoder` did with the payloads of one key."""

    #: payloads decoded into a message
    decoded: int = 0
    #: payloads that were not a valid message of the key's type
    malformed: int = 0
    #: payloads larger than the key's limit (not parsed)
    oversized: int = 0
    #: payloads on a key that is not one of the robot's keys
    unknown: int = 0

    @property
    def dropped(self) -> int:
        """Payloads that were dropped, for any reason."""
        return self.malformed + self.oversized + self.unknown


class Decoder:
    """Decode payloads by key; drop and count bad ones instead of raising.

    Safe to call from several Zenoh callback threads.

    Parameters
    ----------
    keys
        The robot's keys; the key of a payload selects its type and limit.
    max_bytes
        Payload limits overriding :attr:`KeySpec.max_bytes`, by key name
        (``"image"``) or concrete key (``"lfh/r1/image/front"``).
    max_tracked_keys
        Distinct keys counted separately; further keys share the entry
        ``"<other>"`` (a flood of made-up keys cannot grow memory).
    """

    OTHER = "<other>"

    def __init__(self, keys: Keys, max_bytes: Mapping[str, int] | None = None,
                 max_tracked_keys: int = 1024) -> None:
        self.keys = keys
        self.max_bytes = dict(max_bytes or {})
        for k, v in self.max_bytes.items():
            _int(f"max_bytes[{k}]", v, 0, 2**63)
        self.max_tracked_keys = _int("max_tracked_keys", max_tracked_keys, 1, 2**31)
        self._counts: dict[str, KeyCounts] = {}
        #: (ROS type, payload limit) of the keys seen, at most max_tracked_keys of them
        self._specs: dict[str, tuple[str, int | None]] = {}
        self._warned: set[str] = set()
        self._lock = threading.Lock()

    def limit(self, key_expr: str) -> int | None:
        """Payload limit [bytes] for a key, or ``None`` if it is not a known key."""
        spec = self.keys.spec_for(key_expr)
        if spec is None:
            return None
        return self.max_bytes.get(str(key_expr), self.max_bytes.get(spec.name, spec.max_bytes))

    def route(self, key: str) -> tuple[str, int | None] | None:
        """``(ROS type, payload limit)`` of a received key, ``None`` if it is not one of ours.

        Remembered for up to ``max_tracked_keys`` keys (it runs for every 1 kHz payload).
        """
        hit = self._specs.get(key)
        if hit is None:
            spec = self.keys.spec_for(key)
            if spec is None:
                return None
            hit = (spec.ros_type, self.limit(key))
            if len(self._specs) < self.max_tracked_keys:
                self._specs[key] = hit
        return hit

    def decode(self, key_expr: Any, payload: Any) -> Message | None:
        """Return the message on ``key_expr``, or ``None`` (counted) if it is dropped.

        Parameters
        ----------
        key_expr
            The key the payload arrived on (``str`` or ``zenoh.KeyExpr``).
        payload
            ``bytes``, ``memoryview`` or ``zenoh.ZBytes``.
        """
        key = str(key_expr)
        hit = self.route(key)
        if hit is None:
            self._count(key, "unknown", "unknown")
            return None
        msg, reason = _try_decode(hit[0], payload, hit[1])
        self._count(key, reason or "decoded", reason)
        return msg

    def _count(self, key: str, what: str, reason: str | None) -> None:
        with self._lock:
            counts = self._counts.get(key)
            if counts is None:
                if len(self._counts) >= self.max_tracked_keys:
                    key = self.OTHER
                counts = self._counts.setdefault(key, KeyCounts())
            setattr(counts, what, getattr(counts, what) + 1)
            first = reason is not None and key not in self._warned
            if first:
                self._warned.add(key)
        if first:
            log.warning("dropping %s payloads on %s (counted; further drops logged at debug)",
                        what, key)
        elif reason is not None:
            log.debug("dropped %s payload on %s", what, key)

    def counts(self) -> dict[str, KeyCounts]:
        """Return a snapshot of the counts, by key."""
        with self._lock:
            return {k: KeyCounts(**vars(c)) for k, c in self._counts.items()}

    def dropped(self, key_expr: str | None = None) -> int:
        """Payloads dropped on one key, or on all keys."""
        with self._lock:
            if key_expr is not None:
                c = self._counts.get(str(key_expr))
                return c.dropped if c else 0
            return sum(c.dropped for c in self._counts.values())

    def counters(self) -> dict[str, int]:
        """Non-zero drop counts as ``{"dropped/<key>/<reason>": n}`` for :class:`Status`."""
        out = {}
        for key, c in self.counts().items():
            for reason in ("malformed", "oversized", "unknown"):
                n = getattr(c, reason)
                if n:
                    out[f"dropped/{key}/{reason}"] = n
        return out
