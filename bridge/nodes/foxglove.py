"""The live view as a bus node (``lfh run foxglove``): the rig over the Foxglove WebSocket protocol.

Wire format
-----------
Subscribes ``state``, ``constraints``, ``force``, ``sample``, ``gains``,
``replay``, ``image/*``, ``pose/*`` and ``status/*`` of one robot; serves the scene of
:mod:`bridge.nodes.foxglove_scene` (its topic table) with the official
``foxglove-sdk`` WebSocket server on ``host:port`` (``127.0.0.1:8765`` by
default; Foxglove: *Open connection* -> ``ws://127.0.0.1:8765``, then load
``lfh_casadi/data/foxglove-layout.json``). Publishes ``status/foxglove``.

Cost to the rig
---------------
The node runs as its own process and never answers anything on the bus.
Every subscription uses a Zenoh ring channel (the newest few payloads are
kept, older ones are overwritten): the Zenoh network thread never waits for
this process's Python, and nothing is decoded as it arrives. The node's
thread wakes at the display rate (``rate_hz``, 30 Hz), drains the rings,
decodes only what it draws (the newest force and state, the newest sample
at most ``sample_hz`` times a second, the state the rows were computed at,
the newest frame of each camera at most ``image_hz`` times a second) and
hands one frame to the SDK, whose server sends it from its own threads (a
slow client loses its oldest messages, never slows the node). The haptic
loop's only extra work is Zenoh sending ``force`` and ``sample`` to one
more peer; ``scripts/bench_foxglove.py`` measures it.
"""

from __future__ import annotations

import logging
import struct
import time
from collections import deque
from collections.abc import Iterable, Mapping, Sequence
from typing import Any

from bridge import messages as M
from bridge.config import BusSettings
from bridge.keys import Keys
from bridge.nodes.base import Node, RateMeter
from bridge.nodes.foxglove_scene import (
    FoxgloveSettings,
    SceneObstacle,
    ScenePublisher,
    SceneState,
    foxglove_module,
)
from lfh_casadi.errors import ValidationError

log = logging.getLogger(__name__)

__all__ = ["FoxgloveNode", "FoxgloveSettings", "SceneObstacle"]

#: ring size per subscription: the states keep a history for the rows' positions; force
#: and sample keep a few, so a newer one in another frame cannot push out the newest valid
_RINGS = {"state": 32, "constraints": 4, "force": 8, "sample": 8, "gains": 8,
          "replay": 8, "image": 8, "pose": 64, "status": 32}


class _Subscriptions:
    """Counts the WebSocket clients' channel subscriptions (a ``foxglove.ServerListener``)."""

    def __init__(self) -> None:
        self.active = 0
        self.total = 0

    def on_subscribe(self, client: Any, channel: Any) -> None:
        self.active += 1
        self.total += 1

    def on_unsubscribe(self, client: Any, channel: Any) -> None:
        self.active = max(0, self.active - 1)


def _frame_of(sample: Any) -> str | None:
    """Return the ``header.frame_id`` of a CDR payload with a std_msgs Header (None: unreadable)."""
    try:
        data = sample.payload.to_bytes()
        (n,) = struct.unpack_from("<I", data, 12)
        return data[16:16 + n - 1].decode("utf-8") if 0 < n <= len(data) - 16 else None
    except (struct.error, UnicodeDecodeError, AttributeError):
        return None


class FoxgloveNode(Node):
    """The live-view node (see the module docstring).

    Parameters
    ----------
    keys
        The robot's keys.
    settings
        Server address, display rate, arrow scales (default :class:`FoxgloveSettings`).
    bus
        Session settings.
    obstacles
        The world's obstacles, if the caller knows them (``lfh run foxglove``
        passes the rig's simulated world); the bus carries none.
    palette
        RGBA per group name.
    group_names
        Group order of the rows until a ``gains`` message says otherwise
        (the rig's ``[gains]``).
    """

    def __init__(self, keys: Keys, settings: FoxgloveSettings | None = None,
                 bus: BusSettings | None = None, obstacles: Iterable[SceneObstacle] = (),
                 palette: Mapping[str, Sequence[float]] | None = None,
                 group_names: Sequence[str] = (), status_period_s: float = 1.0) -> None:
        settings = settings if settings is not None else FoxgloveSettings()
        super().__init__("foxglove", keys, bus, period_s=1.0 / settings.rate_hz,
                         status_period_s=status_period_s)
        self.settings = settings
        self.obstacles = tuple(obstacles)
        self.palette = dict(palette or {})
        self.scene = SceneState(group_names)
        self.server: Any = None
        self.publisher: ScenePublisher | None = None
        self.listener = _Subscriptions()
        self._rings: list[tuple[str, Any]] = []
        self._states: deque[Any] = deque(maxlen=_RINGS["state"])
        self._pending_sample: Any = None
        self._images: dict[str, Any] = {}
        self._next_sample = 0.0
        self.rates = {"frames": RateMeter(), "messages_in": RateMeter(),
                      "messages_out": RateMeter()}
        self.port = 0

    def _declare(self, session: Any) -> None:
        import zenoh

        fg = foxglove_module()
        k = self.keys
        context = fg.Context()
        host, port = self.settings.host, self.settings.port
        try:
            self.server = fg.start_server(name=f"lfh {k.robot}", host=host, port=port,
                                          context=context, server_listener=self.listener)
        except RuntimeError as exc:  # the SDK's FoxgloveError: bind failed, bad address
            raise ValidationError("port", f"cannot serve on {host}:{port} ({exc}); pick "
                                          f"another port with --port (0: a free one) or "
                                          f"host with --host") from None
        try:
            self.port = int(self.server.port)
            self.publisher = ScenePublisher(context, self.settings, self.obstacles, self.palette)
            # rows before states: a row's state is published before it, so it is in the
            # state ring by the time the rows are drained
            keys = {"constraints": k.constraints.key, "state": k.state.key,
                    "force": k.force.key, "sample": k.sample.key, "gains": k.gains.key,
                    "replay": k.replay.key,
                    "image": k.family("image"), "pose": k.family("pose"),
                    "status": k.family("status")}
            for name, key in keys.items():
                sub = session.declare_subscriber(key, zenoh.handlers.RingChannel(_RINGS[name]))
                self._subs.append(sub)  # undeclared by Node.stop
                self._rings.append((name, sub))
        except BaseException:
            self.server.stop()
            self.server = None
            raise
        log.info("foxglove: serving %s on ws://%s:%d", k.prefix, self.settings.host, self.port)

    @property
    def url(self) -> str:
        """The WebSocket address clients connect to."""
        return f"ws://{self.settings.host}:{self.port}"

    def _drain(self, now: float, stamp_ns: int) -> int:
        """Take everything the rings hold; decode only what the frame draws.

        The newest force, the newest sample (at most ``sample_hz``: a sample
        decodes in milliseconds), the newest state and, when new rows came,
        the state with the rows' stamp (read from the payload's header
        without decoding the others), the newest frame of each camera when
        images are due; every message of the slow keys.
        """
        n = 0
        states: list[Any] = []
        new_rows = False
        for name, sub in self._rings:
            latest = None
            while True:
                try:
                    s = sub.try_recv()
                except Exception:  # noqa: BLE001 - the subscriber is gone (stopping)
                    s = None
                if s is None:
                    break
                n += 1
                if name in ("force", "sample", "replay"):
                    # the newest in the view's frame (read from the header, not decoded):
                    # a newer one in another frame must not hide it
                    if _frame_of(s) == self.settings.frame_id:
                        latest = s
                    else:
                        self.fault("dropped/frame", f"{s.key_expr}: another frame, expected "
                                                    f"{self.settings.frame_id!r}")
                elif name == "state":
                    states.append(s)
                    self._states.append(s)
                elif name == "image":
                    self._images[str(s.key_expr)] = s
                else:
                    new_rows |= name == "constraints"
                    self._ingest(s)
            if latest is not None:
                if name == "sample":
                    self._pending_sample = latest
                else:
                    self._ingest(latest)
        if self._pending_sample is not None and now >= self._next_sample:
            self._next_sample = now + 1.0 / self.settings.sample_hz
            self._ingest(self._pending_sample)
            self._pending_sample = None
        if new_rows and self.scene.constraints is not None:
            at = self._state_at(self.scene.constraints.stamp_ns)
            if at is not None:  # the rows were computed there: ingest it, then the rows again
                self._ingest(at)
                self.scene.ingest(self.keys.constraints.key, self.scene.constraints)
        if states:
            self._ingest(states[-1])
        if self._images and self.publisher is not None and self.publisher.images_due(stamp_ns):
            for s in self._images.values():
                self._ingest(s)
            self._images.clear()
        return n

    def _state_at(self, stamp_ns: int) -> Any:
        """Return the newest kept state payload stamped at or before ``stamp_ns`` (header only)."""
        for s in reversed(self._states):
            try:
                sec, nsec = struct.unpack_from("<iI", s.payload.to_bytes(), 4)
            except struct.error:
                continue
            if sec * 1_000_000_000 + nsec <= stamp_ns:
                return s
        return None

    def _ingest(self, sample: Any) -> None:
        msg = self.decoder.decode(sample.key_expr, sample.payload)
        if msg is None:
            return
        if getattr(msg, "frame_id", self.settings.frame_id) != self.settings.frame_id and \
                not isinstance(msg, (M.Image, M.Status, M.Gains)):
            self.fault("dropped/frame", f"{sample.key_expr}: frame {msg.frame_id!r}, expected "
                                        f"{self.settings.frame_id!r}")
            return
        self.scene.ingest(str(sample.key_expr), msg)

    def _periodic(self, now: float) -> None:
        if self.publisher is None:
            return
        stamp_ns = time.time_ns()
        n = self._drain(now, stamp_ns)
        self.rates["messages_in"].tick(n)
        sent = self.publisher.publish(self.scene, stamp_ns)
        self.rates["messages_out"].tick(sent)
        self.rates["frames"].tick()

    def _finish(self) -> None:
        if self.server is not None:
            try:
                self.server.stop()
            except Exception:  # noqa: BLE001 - stopping anyway
                log.warning("foxglove: the server did not stop cleanly", exc_info=True)
            self.server = None

    def health(self) -> tuple[dict[str, float], int, str]:
        """Frame and message rates, and the clients' subscriptions."""
        rates = {k: r.rate() for k, r in self.rates.items()}
        self.counters_extra = {"subscriptions": self.listener.active,
                               "subscriptions_total": self.listener.total}
        return rates, M.WATCHDOG_OK, (f"serving {self.url}, {self.listener.active} "
                                      f"channel subscriptions")

    def status(self) -> M.Status:
        """Status with the subscription counters."""
        st = super().status()
        counters = {**st.counters, **getattr(self, "counters_extra", {})}
        return M.Status(st.node, st.rates_hz, counters, st.watchdog, st.message, st.stamp_ns)
