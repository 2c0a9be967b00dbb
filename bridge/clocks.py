"""The clocks of a rig's hosts, measured over the bus.

Each host's router answers queries on ``lfh/<robot>/clock/<host>``
(``lfh up --host``) with a :class:`~bridge.messages.Status` stamped with its
wall clock. :func:`measure_clocks` asks every host a few times and keeps,
per host, the exchange with the shortest round trip: with query time ``t0``,
the host's stamp ``t_h`` and receive time ``t1``, the offset is
``t_h - (t0 + t1) / 2`` (NTP-style; its error is at most half the round
trip). ``lfh status`` prints them, and the recorder writes them into its
recording (``clock_offsets``).
"""

from __future__ import annotations

import time
from typing import Any


def clock_offset(t0_ns: int, t_host_ns: int, t1_ns: int) -> tuple[int, int]:
    """Return ``(offset_ns, rtt_ns)`` of one exchange (NTP-style, symmetric paths assumed).

    ``t0_ns`` / ``t1_ns``: this host's clock when the query left and the reply
    arrived; ``t_host_ns``: the other host's clock when it answered.
    """
    return t_host_ns - (t0_ns + t1_ns) // 2, t1_ns - t0_ns


def measure_clocks(session: Any, keys: Any, rounds: int = 8, timeout_s: float = 1.0,
                   clock: Any = time.time_ns,
                   replies: dict[str, Any] | None = None) -> dict[str, tuple[int, int]]:
    """Clock offset of every host that answers on ``lfh/<robot>/clock/*``.

    ``replies``, when given, receives each host's last reply (a
    :class:`~bridge.messages.Status`; a secured router's carries what it
    refused, :mod:`bridge.audit`).

    Returns
    -------
    dict
        ``{host: (offset_ns, rtt_ns)}`` of each host's exchange with the
        shortest round trip (the offset's error is at most half of it).
    """
    from bridge import decoding as D
    from bridge import messages as M

    best: dict[str, tuple[int, int]] = {}
    for _ in range(max(0, int(rounds))):
        t0 = clock()
        for reply in session.get(f"{keys.prefix}/clock/*", timeout=timeout_s):
            t1 = clock()
            ok = getattr(reply, "ok", None)
            if ok is None:
                continue
            st = D.safe_decode("lfh_msgs/msg/Status", ok.payload.to_bytes())
            if not isinstance(st, M.Status):
                continue
            if replies is not None:
                replies[st.node] = st
            offset, rtt = clock_offset(t0, st.stamp_ns, t1)
            if st.node not in best or rtt < best[st.node][1]:
                best[st.node] = (offset, rtt)
    return best
