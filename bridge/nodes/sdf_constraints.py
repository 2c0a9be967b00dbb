"""CBF rows from a world file of SDF obstacles (``lfh run sdf``).

Wire format
-----------
Subscribes ``lfh/<robot>/state`` (the drone's position) and
``lfh/<robot>/pose/<body>`` for every body the world file binds an obstacle
to; publishes ``lfh/<robot>/constraints`` (``ConstraintArray``: ``h = sdf -
d_safe``, gradient, Hessian and group of every obstacle within
``activation_distance``, stamped with the state's stamp) at ``rate_hz``, and
``lfh/<robot>/status/sdf``.

Scene
-----
The world file (:mod:`lfh_casadi.constraints.world`; read here, relative
occupancy ``file`` names from the world file's folder) gives labelled
obstacles, fixed or carried by a mocap rigid body. Each grid is computed
once at start; a body's pose only moves its obstacles' grids. Group names
are those of the rig's ``[gains]`` (the row's group index is the name's
position there).

Failsafes
---------
* **state stale** (none for ``state_stale_s``): no rows are published, so
  the haptic loop's own watchdog ramps the force to zero; TRIPPED.
* poses are taken at each update (the latest per body, from a one-slot
  ring; ``rates`` counts the poses applied, not those streamed).
* **a body never seen**: its obstacles yield no rows; WARN naming them.
* **a body gone quiet** (no pose for ``body_stale_s``): its obstacles stay
  where they were last seen; WARN naming the body.
* messages in another frame than the world file's ``frame_id`` are dropped
  (``dropped/<what>/frame``).
"""

from __future__ import annotations

import math
import threading
import time
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from bridge import messages as M
from bridge.config import BusSettings
from bridge.keys import Keys
from bridge.nodes.base import Node, RateMeter
from lfh_casadi.constraints.sdf import SdfSceneSettings
from lfh_casadi.constraints.world import World, WorldScene, parse_world
from lfh_casadi.errors import ValidationError
from lfh_casadi.session.files import read_toml


@dataclass(frozen=True)
class SdfNodeSettings:
    """Settings of the SDF constraint node (the ``[sdf]`` table of a rig file)."""

    #: world file (relative paths: from the rig file's folder)
    world: str = "world-example.toml"
    #: rate of the constraint rows [Hz] (30-100 Hz suits the haptic loop)
    rate_hz: float = 50.0
    #: clearance [m]: ``h = sdf - d_safe``
    d_safe: float = 0.3
    #: an obstacle yields a row while its distance is at most this [m]
    activation_distance: float = 1.5
    #: no state for this long: no rows [s]
    state_stale_s: float = 0.1
    #: a body with no pose for this long is reported [s]
    body_stale_s: float = 0.5

    def __post_init__(self) -> None:
        if not isinstance(self.world, str) or not self.world:
            raise ValidationError("world", f"expected a world file name, got {self.world!r}")
        if isinstance(self.rate_hz, bool) or not isinstance(self.rate_hz, (int, float)) \
                or not 1.0 <= self.rate_hz <= 1000.0:
            raise ValidationError("rate_hz", f"expected a rate in [1, 1000] Hz (30-100 suits "
                                             f"the haptic loop), got {self.rate_hz!r}")
        from lfh_casadi.checks import require_positive

        require_positive(self, "state_stale_s", "body_stale_s")
        SdfSceneSettings(self.d_safe, self.activation_distance)

    @property
    def scene(self) -> SdfSceneSettings:
        """The rows' clearance and activation distance."""
        return SdfSceneSettings(self.d_safe, self.activation_distance)

    @classmethod
    def from_mapping(cls, table: dict[str, Any]) -> SdfNodeSettings:
        """Read the settings from a TOML table; unknown keys raise naming them."""
        from bridge.nodes.haptic import _from_mapping

        try:
            return _from_mapping(cls, table, "sdf")
        except ValidationError as exc:
            if exc.field.startswith("sdf."):
                raise
            raise ValidationError(f"sdf.{exc.field}", str(exc).split(": ", 1)[-1]) from None


def load_world(path: str | Path, groups: Sequence[str]) -> World:
    """Read a world file; occupancy ``file`` names are relative to its folder."""
    path = Path(path)
    doc = read_toml(path, "world", "world file")

    def load_array(name: str) -> np.ndarray:
        return np.load(path.parent / name, allow_pickle=False)

    return parse_world(doc, groups, load_array, str(path))


class PoseTails:
    """Read many ``Pose`` payloads of one frame at once (the SDF node's mocap fast path).

    A ``Pose`` (``PoseStamped``) in frame ``frame_id`` encoded canonically
    (as :func:`bridge.messages.encode` and ``rosbags`` write it) always has
    the same length and the same bytes but for the stamp (bytes 4-12) and
    the seven ``float64`` of the pose, which end it: position ``x, y, z``,
    quaternion ``x, y, z, w``. The template is taken from an encoded
    ``Pose``, so this class knows no layout of its own. :meth:`read`
    applies the checks of the message (finite numbers, a quaternion of
    norm 1 within 1e-3, a valid stamp) to all rows at once.

    Parameters
    ----------
    frame_id
        The frame the payloads must be in.
    """

    #: bytes of the seven float64 that end a canonical ``Pose``
    TAIL = 56

    def __init__(self, frame_id: str) -> None:
        t = M.encode(M.Pose(np.zeros(3), frame_id=frame_id))
        self.size = len(t)
        self.head = t[:4]
        self.frame = t[12:-self.TAIL]

    def matches(self, raw: bytes) -> bool:
        """Whether ``raw`` has the layout of a canonical ``Pose`` in the frame."""
        return (len(raw) == self.size and raw[:4] == self.head
                and raw[12:-self.TAIL] == self.frame)

    def read(self, raws: Sequence[bytes]) -> tuple[np.ndarray, np.ndarray]:
        """Return ``(pose7, ok)`` of payloads that :meth:`matches`.

        ``pose7`` (n, 7) holds position and quaternion (x, y, z, w); ``ok``
        (n,) whether each passes the message's checks (the others are for
        the decoder to refuse).
        """
        buf = np.frombuffer(b"".join(raws), dtype=np.uint8).reshape(len(raws), self.size)
        pose7 = np.ascontiguousarray(buf[:, -self.TAIL:]).view("<f8").astype(float, copy=False)
        stamp = np.ascontiguousarray(buf[:, 4:12]).view("<u4")
        norm = np.sqrt(np.sum(pose7[:, 3:] ** 2, axis=1))
        ok = (np.isfinite(pose7).all(axis=1) & (np.abs(norm - 1.0) <= 1e-3)
              & (stamp[:, 0] < 2**31) & (stamp[:, 1] < 1_000_000_000))
        return pose7, ok


class SdfConstraintNode(Node):
    """World-file obstacles + poses + state -> ``constraints`` (see the module docstring).

    Parameters
    ----------
    keys
        The robot's keys.
    world
        The parsed world (:func:`load_world`); its grids are computed here.
    settings
        Rate, clearance, timeouts.
    bus
        Bus session settings.
    name
        Node name (``status/<name>``).
    """

    def __init__(self, keys: Keys, world: World, settings: SdfNodeSettings = SdfNodeSettings(),
                 bus: BusSettings | None = None, name: str = "sdf") -> None:
        super().__init__(name, keys, bus, period_s=1.0 / settings.rate_hz)
        self.settings = settings
        self.world = world
        self.scene: WorldScene = world.build(settings.scene)
        self._lock = threading.Lock()
        self._x_p: np.ndarray | None = None
        self._state_stamp = 0
        self._state_rx = -math.inf
        self._body_rx: dict[str, float] = {}
        self._rings: list[tuple[str, Any]] = []
        self._tails = PoseTails(world.frame_id)
        #: the pose bytes (position, quaternion) each body sent last
        self._last_tail: dict[str, bytes] = {}
        self._next_tick = 0.0
        self.rates = {"constraints": RateMeter(), "state": RateMeter(), "pose": RateMeter()}
        #: seconds per update: the new body poses applied, the rows computed (last 4096)
        self.update_times_s: deque[float] = deque(maxlen=4096)
        #: the same updates' CPU time in this thread [s] (the rest: preemption, the GIL)
        self.update_cpu_s: deque[float] = deque(maxlen=4096)
        self.published = 0
        self.last_rows: tuple[Any, tuple[str, ...]] | None = None

    def _declare(self, session: Any) -> None:
        self._pub = session.declare_publisher(self.keys.constraints.key)
        self.subscribe(self.keys.state.key, self._on_state, "state")
        import zenoh

        # the poses stream at the mocap rate per body: a one-slot ring per body, drained
        # at each update, instead of a Python callback per pose competing for the GIL
        for body in self.world.bodies:
            sub = session.declare_subscriber(self.keys.pose(body).key,
                                             zenoh.handlers.RingChannel(1))
            self._subs.append(sub)  # undeclared by Node.stop
            self._rings.append((body, sub))

    def _on_state(self, sample: Any) -> None:
        msg = self.decode_in_frame(sample, self.world.frame_id, "state")
        if msg is not None:
            with self._lock:
                self._x_p, self._state_stamp = msg.pos_m, msg.stamp_ns
                self._state_rx = time.monotonic()
            self.rates["state"].tick()

    def _drain_poses(self) -> None:
        """Apply the latest pose of every body that sent one since the last update.

        The poses are applied together (:meth:`WorldScene.set_body_poses`); a
        body whose pose bytes are those it last sent is not moved again.
        Payloads in the canonical layout of a ``Pose`` in the world's frame
        are read by :class:`PoseTails` (one array read for all of them);
        any other payload goes through the decoder, which checks, counts
        and drops it as for any node.
        """
        now = time.monotonic()
        fast: list[tuple[str, bytes, Any]] = []
        slow: list[tuple[str, Any]] = []
        for body, sub in self._rings:
            try:
                sample = sub.try_recv()
            except Exception:  # noqa: BLE001 - the subscriber is gone (stopping)
                sample = None
            if sample is None:
                continue
            raw = sample.payload.to_bytes()
            if self._tails.matches(raw):
                fast.append((body, raw, sample))
            else:
                slow.append((body, sample))
        bodies: list[str] = []
        quat: list[np.ndarray] = []
        pos: list[np.ndarray] = []
        taken = 0
        if fast:
            pose7, ok = self._tails.read([raw for _, raw, _ in fast])
            for (body, raw, sample), good, p7 in zip(fast, ok.tolist(), pose7, strict=True):
                if not good:                  # a non-finite number, a bad stamp or norm
                    slow.append((body, sample))
                    continue
                self._body_rx[body] = now
                taken += 1
                tail = raw[-PoseTails.TAIL:]
                if self._last_tail.get(body) == tail:
                    continue                  # the same pose again: nothing moves
                self._last_tail[body] = tail
                bodies.append(body)
                quat.append(p7[3:])
                pos.append(p7[:3])
        for body, sample in slow:
            msg = self.decode_in_frame(sample, self.world.frame_id, "pose")
            if msg is None:
                continue
            self._body_rx[body] = now
            taken += 1
            self._last_tail.pop(body, None)
            bodies.append(body)
            quat.append(msg.quat_xyzw)
            pos.append(msg.pos_m)
        self.rates["pose"].tick(taken)
        if bodies:
            self.scene.set_body_poses(bodies, np.array(quat), np.array(pos))

    def _next_delay(self, now: float) -> float:
        return self._next_tick - now

    def _periodic(self, now: float) -> None:
        if self._next_tick == 0.0:
            self._next_tick = now
        if now < self._next_tick:
            return
        self._next_tick += self.period_s
        if self._next_tick < now - 0.1:
            self._next_tick = now + self.period_s
            self.counters.add("overrun")
        with self._lock:
            t0, c0 = time.perf_counter(), time.thread_time()
            self._drain_poses()
            if self._x_p is None or now - self._state_rx > self.settings.state_stale_s:
                return
            rows, names = self.scene.rows(self._x_p[:3])
            dt, cpu = time.perf_counter() - t0, time.thread_time() - c0
            stamp = self._state_stamp
        self.update_times_s.append(dt)
        self.update_cpu_s.append(cpu)
        dim = rows.d
        if dim != 3:  # pragma: no cover - world files are 3-D
            return
        self._pub.put(M.encode(M.ConstraintArray(rows, stamp, self.world.frame_id)))
        self.last_rows = (rows, names)
        self.published += 1
        self.rates["constraints"].tick()

    def health(self) -> tuple[dict[str, float], int, str]:
        """Rates; TRIPPED without a fresh state, WARN for bodies unseen or quiet."""
        rates = {f"{k}_hz": r.rate() for k, r in self.rates.items()}
        now = time.monotonic()
        with self._lock:
            state_age = now - self._state_rx
            unplaced = self.scene.unplaced
            quiet = sorted(b for b, t in self._body_rx.items()
                           if now - t > self.settings.body_stale_s)
        times = sorted(self.update_times_s)
        p99 = 1e3 * times[int(0.99 * (len(times) - 1))] if times else 0.0
        if state_age > self.settings.state_stale_s:
            return rates, M.WATCHDOG_TRIPPED, "no fresh state: no rows published"
        if unplaced or quiet:
            parts = [f"no pose yet for {', '.join(unplaced)}"] if unplaced else []
            parts += [f"bodies quiet: {', '.join(quiet)}"] if quiet else []
            return rates, M.WATCHDOG_WARN, "; ".join(parts)
        return rates, M.WATCHDOG_OK, (f"{len(self.world.obstacles)} obstacles, update p99 "
                                      f"{p99:.2f} ms")
