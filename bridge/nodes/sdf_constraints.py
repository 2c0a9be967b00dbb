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
from lfh_casadi.constraints.world import World, WorldScene, body_pose, parse_world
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
        self._next_tick = 0.0
        self.rates = {"constraints": RateMeter(), "state": RateMeter(), "pose": RateMeter()}
        #: seconds per update: the new body poses applied, the rows computed (last 4096)
        self.update_times_s: deque[float] = deque(maxlen=4096)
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
        """Apply the latest pose of every body that sent one since the last update."""
        for body, sub in self._rings:
            try:
                sample = sub.try_recv()
            except Exception:  # noqa: BLE001 - the subscriber is gone (stopping)
                sample = None
            if sample is None:
                continue
            msg = self.decode_in_frame(sample, self.world.frame_id, "pose")
            if msg is None:
                continue
            self.scene.set_body_pose(body, body_pose(msg.quat_xyzw, msg.pos_m))
            self._body_rx[body] = time.monotonic()
            self.rates["pose"].tick()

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
            t0 = time.perf_counter()
            self._drain_poses()
            if self._x_p is None or now - self._state_rx > self.settings.state_stale_s:
                return
            rows, names = self.scene.rows(self._x_p[:3])
            dt = time.perf_counter() - t0
            stamp = self._state_stamp
        self.update_times_s.append(dt)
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
