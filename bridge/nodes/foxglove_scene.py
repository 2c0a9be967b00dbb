"""The Foxglove scene of a rig: bus messages in, Foxglove messages out.

Shared by the live viewer (:mod:`bridge.nodes.foxglove`, ``lfh run
foxglove``) and the recording converter (:func:`write_scene_mcap`), so a
recording opened in Foxglove shows the view the live rig showed. Needs the
``foxglove-sdk`` package (extra ``viz``); it is imported when a scene is built.

Topics (Foxglove well-known schemas, protobuf, unless noted)
-----------------------------------------------------------
==========================  ============================  ====================================
topic                       schema                        what
==========================  ============================  ====================================
``/tf``                     ``foxglove.FrameTransforms``  ``world`` -> ``base_link`` (the
                                                          drone, from ``state``) and
                                                          ``world`` -> ``<body>`` (mocap)
``/lfh/scene/drone``        ``foxglove.SceneUpdate``      the drone (sphere), its velocity,
                                                          the force F, ``u_ref`` and
                                                          ``u_cbf`` as arrows at x_p
``/lfh/scene/constraints``  ``foxglove.SceneUpdate``      the active constraint rows
                                                          (below), coloured by group
``/lfh/scene/obstacles``    ``foxglove.SceneUpdate``      the world's obstacles by group
                                                          (when the viewer knows the world)
``/lfh/force``              JSON (JSON schema)            F [N], its norm, ``u_ref``,
                                                          ``u_cbf`` [m/s²], QP status, seq
``/lfh/watchdog``           JSON (JSON schema)            each node's watchdog and message
``/lfh/replay``             JSON (JSON schema)            while ``lfh annotate --replay``
                                                          plays: the editor's scale
                                                          ``rho_hat``, ``|F0|`` and the
                                                          played ``|rho_hat F0|`` [N]
``/lfh/image/<camera>``     ``foxglove.RawImage``         camera frames as sent (``32FC1``
                                                          depth, ``mono8``/``16UC1``, ``rgb8``)
==========================  ============================  ====================================

Arrows: an ``ArrowPrimitive`` points along its pose's +x; its length
(shaft + head) is the vector's norm times a scale
(:class:`FoxgloveSettings`: ``force_scale_m_per_n``, ``accel_scale_m_per_m_s2``,
``velocity_scale_s``); a zero vector has no arrow. ``u_cbf = u_ref + F / k_f``
(the sample's ``k_f``), as the haptic loop computes ``F = k_f (u_cbf - u_ref)``.

Constraint rows: the bus carries a row's ``h``, ``g``, ``H`` and group, not
the obstacle it came from. Each row is drawn at its boundary point
``b = x_p - h g / |g|²`` (where the row's linearization at the drone's
position ``x_p`` when the rows were computed reaches ``h = 0``: the edge of
the safe set, i.e. the obstacle surface pushed out by ``d_safe``), as an
arrow of length ``row_arrow_m`` along ``g`` (the direction the row pushes
the drone) and a line from ``x_p`` to ``b``, both in the group's colour. The
rows are those of the latest ``constraints`` message; ``x_p`` is the
drone's state with the rows' stamp (or the nearest earlier one).

Obstacles are drawn only from geometry handed to the scene
(:class:`SceneObstacle`; ``lfh run foxglove`` passes the simulated world
of the rig): the bus itself carries no obstacle shapes.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from bridge import messages as M
from bridge.keys import Keys
from lfh_casadi.constraints.rigid import quaternion_to_matrix
from lfh_casadi.errors import ValidationError

#: Foxglove topics of the scene (``/lfh/image/<camera>`` per camera besides).
TOPIC_TF = "/tf"
TOPIC_DRONE = "/lfh/scene/drone"
TOPIC_CONSTRAINTS = "/lfh/scene/constraints"
TOPIC_OBSTACLES = "/lfh/scene/obstacles"
TOPIC_FORCE = "/lfh/force"
TOPIC_WATCHDOG = "/lfh/watchdog"
TOPIC_REPLAY = "/lfh/replay"
IMAGE_TOPIC_PREFIX = "/lfh/image/"

#: Colours of groups not named in the palette handed to the scene (cycled).
FALLBACK_RGBA: tuple[tuple[float, float, float, float], ...] = (
    (0.89, 0.10, 0.11, 1.0), (0.22, 0.49, 0.72, 1.0), (0.30, 0.69, 0.29, 1.0),
    (0.60, 0.31, 0.64, 1.0), (1.00, 0.50, 0.00, 1.0), (0.65, 0.34, 0.16, 1.0),
)

#: Arrow colours of the drone entity.
RGBA_FORCE = (0.90, 0.10, 0.10, 1.0)
RGBA_U_REF = (0.20, 0.45, 1.00, 1.0)
RGBA_U_CBF = (0.10, 0.80, 0.30, 1.0)
RGBA_VELOCITY = (0.95, 0.95, 0.95, 1.0)
RGBA_DRONE = (0.15, 0.15, 0.15, 1.0)


def foxglove_module() -> Any:
    """Import and return ``foxglove`` (the ``foxglove-sdk`` package), or raise naming the extra."""
    try:
        import foxglove
        import foxglove.messages  # noqa: F401
    except ModuleNotFoundError as exc:
        if (exc.name or "").split(".")[0] != "foxglove":
            raise
        raise ModuleNotFoundError(
            "the live view needs the 'foxglove-sdk' package, which is not installed; install "
            "it with: pip install -e '.[viz]'", name="foxglove") from None
    return foxglove


@dataclass(frozen=True)
class FoxgloveSettings:
    """Settings of the Foxglove view (the ``[foxglove]`` table of a rig file)."""

    #: address the WebSocket server binds (loopback by default; ``0.0.0.0`` exposes it)
    host: str = "127.0.0.1"
    #: WebSocket port (Foxglove's default 8765; 0 picks a free one)
    port: int = 8765
    #: display rate [Hz]: the scene is rebuilt and sent at most this often
    rate_hz: float = 30.0
    #: camera frames are sent at most this often [Hz] (each is a full raw image)
    image_hz: float = 10.0
    #: the loop's sample (u_ref, u_cbf) is decoded and drawn at most this often [Hz]
    #: (a sample decodes in milliseconds; the force arrow follows ``force`` at ``rate_hz``)
    sample_hz: float = 10.0
    #: obstacles are re-sent this often [Hz] (a client that connects later gets them)
    obstacles_hz: float = 1.0
    #: arrow length per newton of force [m/N]
    force_scale_m_per_n: float = 0.5
    #: arrow length per m/s² of u_ref / u_cbf [m per m/s²]
    accel_scale_m_per_m_s2: float = 0.25
    #: arrow length per m/s of velocity [s]
    velocity_scale_s: float = 0.5
    #: length of a constraint row's normal arrow [m]
    row_arrow_m: float = 0.4
    #: radius of the drone's sphere [m]
    drone_radius_m: float = 0.15
    #: world frame (the frame of state and constraints)
    frame_id: str = "world"
    #: frame of the drone's body in ``/tf``
    body_frame_id: str = "base_link"

    def __post_init__(self) -> None:
        if not isinstance(self.host, str) or not self.host:
            raise ValidationError("host", f"expected an address such as '127.0.0.1', "
                                          f"got {self.host!r}")
        if not (isinstance(self.port, int) and not isinstance(self.port, bool)
                and 0 <= self.port <= 65535):
            raise ValidationError("port", f"expected a TCP port in [0, 65535], got {self.port!r}")
        if not (isinstance(self.rate_hz, (int, float)) and 0.5 <= self.rate_hz <= 240):
            raise ValidationError("rate_hz", f"expected a display rate in [0.5, 240] Hz, "
                                             f"got {self.rate_hz!r}")
        if not (isinstance(self.sample_hz, (int, float)) and 0.5 <= self.sample_hz <= 240):
            raise ValidationError("sample_hz", f"expected a rate in [0.5, 240] Hz, "
                                               f"got {self.sample_hz!r}")
        for name in ("image_hz", "obstacles_hz"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and 0 <= v <= 240):
                raise ValidationError(name, f"expected a rate in [0, 240] Hz (0: never), "
                                            f"got {v!r}")
        for name in ("force_scale_m_per_n", "accel_scale_m_per_m_s2", "velocity_scale_s",
                     "row_arrow_m", "drone_radius_m"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValidationError(name, f"expected a finite number > 0, got {v!r}")

    @classmethod
    def from_mapping(cls, table: dict[str, Any]) -> FoxgloveSettings:
        """Read the settings from a TOML table; unknown keys raise naming them."""
        from bridge.nodes.haptic import _from_mapping

        return _from_mapping(cls, table, "foxglove")


# ---------------------------------------------------------------- obstacles


@dataclass(frozen=True)
class SceneObstacle:
    """One obstacle as the scene draws it (world frame).

    Attributes
    ----------
    name
        Entity id suffix (``obstacle/<name>``).
    group
        Group index (the gains' group order), for the colour.
    kind
        ``"sphere"``, ``"box"`` or ``"cylinder"`` (vertical axis, z in its own frame).
    center_m
        (3,) centre in the world [m].
    size_m
        (3,) full extents along the obstacle's own axes [m] (a sphere: its diameter thrice).
    quat_xyzw
        (4,) orientation of the obstacle's axes in the world.
    """

    name: str
    group: int
    kind: str
    center_m: tuple[float, float, float]
    size_m: tuple[float, float, float]
    quat_xyzw: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 1.0)

    def __post_init__(self) -> None:
        if self.kind not in ("sphere", "box", "cylinder"):
            raise ValidationError("kind", f"obstacle {self.name!r}: expected 'sphere', 'box' "
                                          f"or 'cylinder', got {self.kind!r}")

    @classmethod
    def from_shape(cls, name: str, group: int, shape: Any,
                   translation: Sequence[float] = (0.0, 0.0, 0.0),
                   quat_xyzw: Sequence[float] = (0.0, 0.0, 0.0, 1.0),
                   max_height_m: float = 20.0) -> SceneObstacle:
        """Return the obstacle of a :mod:`lfh_casadi.constraints.primitives` shape.

        Parameters
        ----------
        name, group
            Name and group index.
        shape
            ``Sphere``, ``Box`` or ``Cylinder`` in the obstacle's own frame
            (2-D shapes are placed at z = 0).
        translation, quat_xyzw
            Obstacle-to-world pose (identity by default).
        max_height_m
            Height drawn for an infinite cylinder [m].
        """
        from lfh_casadi.constraints.primitives import Box, Cylinder, Sphere

        c = np.zeros(3)
        c[:len(shape.center)] = shape.center
        q = np.asarray(quat_xyzw, dtype=float)
        center = np.asarray(translation, dtype=float) + quaternion_to_matrix(q, "xyzw") @ c
        if isinstance(shape, Sphere):
            kind, size = "sphere", np.full(3, 2.0 * shape.radius)
        elif isinstance(shape, Box):
            half = np.zeros(3)
            half[:len(shape.half)] = shape.half
            if len(shape.half) == 2:
                half[2] = 0.05
            kind, size = "box", 2.0 * half
        elif isinstance(shape, Cylinder):
            hh = shape.half_height if math.isfinite(shape.half_height) else max_height_m / 2
            kind, size = "cylinder", np.array([2 * shape.radius, 2 * shape.radius, 2 * hh])
        else:
            raise ValidationError("shape", f"obstacle {name!r}: expected a Sphere, Box or "
                                           f"Cylinder, got {type(shape).__name__}")
        return cls(name, int(group), kind, tuple(center.tolist()), tuple(size.tolist()),
                   tuple(q.tolist()))


def obstacles_of_world(world: Any) -> list[SceneObstacle]:
    """Obstacles of a :class:`lfh_casadi.scripted.synthetic.World` (the analytic simulator's)."""
    return [SceneObstacle.from_shape(o.name, o.group, o.shape) for o in world.obstacles]


def group_colors(group_names: Sequence[str],
                 palette: Mapping[str, Sequence[float]] | None = None) -> list[tuple[float, ...]]:
    """RGBA per group: ``palette[name]`` when named, else the fallback colours in turn."""
    palette = palette or {}
    out = []
    for i, name in enumerate(group_names):
        rgba = palette.get(name, FALLBACK_RGBA[i % len(FALLBACK_RGBA)])
        out.append(tuple(float(v) for v in rgba))
    return out


# ---------------------------------------------------------------- geometry helpers


def arrow_quat_xyzw(direction: np.ndarray) -> tuple[float, float, float, float]:
    """Return the unit quaternion (x, y, z, w) turning +x onto ``direction`` (non-zero)."""
    x, y, z = (float(v) for v in direction)
    n = math.sqrt(x * x + y * y + z * z)
    x, y, z = x / n, y / n, z / n
    if x < -1.0 + 1e-9:  # opposite to +x: half a turn about z
        return (0.0, 0.0, 1.0, 0.0)
    qy, qz, qw = -z, y, 1.0 + x
    m = math.sqrt(qy * qy + qz * qz + qw * qw)
    return (0.0, qy / m, qz / m, qw / m)


def boundary_points(rows: Any, x_p: np.ndarray) -> np.ndarray:
    """Return the (m, 3) boundary point ``x_p - h g / |g|²`` of each row (NaN where ``g = 0``)."""
    d = rows.d
    g = np.asarray(rows.grad, dtype=float).reshape(-1, d)
    h = np.asarray(rows.h, dtype=float).reshape(-1)
    n2 = (g * g).sum(axis=1)
    ok = n2 > 1e-18
    out = np.full((len(h), 3), np.nan)
    out[:, :d][ok] = np.asarray(x_p, dtype=float)[:d] - (h[ok] / n2[ok])[:, None] * g[ok]
    out[ok, d:] = 0.0
    return out


def _vec3(v: np.ndarray) -> np.ndarray:
    out = np.zeros(3)
    a = np.asarray(v, dtype=float).reshape(-1)[:3]
    out[:len(a)] = a
    return out


# ---------------------------------------------------------------- the scene


class SceneState:
    """The latest bus messages the scene is drawn from (one robot).

    Feed it decoded messages with :meth:`ingest`; :class:`ScenePublisher`
    reads it. ``changed`` flags say what arrived since the last frame.
    """

    def __init__(self, group_names: Sequence[str] = (), state_history: int = 64) -> None:
        self.group_names: tuple[str, ...] = tuple(group_names)
        self.state: M.State | None = None
        self.states: deque[M.State] = deque(maxlen=state_history)
        self.sample: M.Sample | None = None
        self.force: M.Force | None = None
        self.replay: M.Replay | None = None
        self.constraints: M.ConstraintArray | None = None
        self.rows_x_p: np.ndarray | None = None
        self.statuses: dict[str, M.Status] = {}
        self.images: dict[str, M.Image] = {}
        self.poses: dict[str, M.Pose] = {}
        self.new_images: set[str] = set()
        self.changed: set[str] = set()
        self.messages = 0

    def ingest(self, key: str, msg: Any) -> None:
        """Take one decoded message that arrived on ``key``."""
        self.messages += 1
        if isinstance(msg, M.Sample):
            self.sample = msg
            self.changed.add("force")
        elif isinstance(msg, M.Force):
            self.force = msg
            self.changed.add("force")
        elif isinstance(msg, M.Replay):
            self.replay = msg
            self.changed.add("replay")
        elif isinstance(msg, M.State):
            self.state = msg
            self.states.append(msg)
            self.changed.add("state")
        elif isinstance(msg, M.ConstraintArray):
            self.constraints = msg
            self.rows_x_p = self._x_p_at(msg.stamp_ns)
            self.changed.add("constraints")
        elif isinstance(msg, M.Gains):
            if not msg.source.startswith("switch:") and msg.group_names:
                self.group_names = tuple(msg.group_names)
        elif isinstance(msg, M.Status):
            self.statuses[msg.node] = msg
            self.changed.add("watchdog")
        elif isinstance(msg, M.Image):
            camera = key.rsplit("/", 1)[-1]
            self.images[camera] = msg
            self.new_images.add(camera)
        elif isinstance(msg, M.Pose):
            self.poses[key.rsplit("/", 1)[-1]] = msg
            self.changed.add("state")

    def _x_p_at(self, stamp_ns: int) -> np.ndarray | None:
        """Position of the newest state stamped at or before ``stamp_ns`` (else the oldest)."""
        best = None
        for st in self.states:
            if st.stamp_ns <= stamp_ns:
                best = st
        if best is None and self.states:
            best = self.states[0]
        return None if best is None else best.pos_m.copy()


class ScenePublisher:
    """The scene's Foxglove channels in one ``foxglove.Context``, and what goes on them.

    Parameters
    ----------
    context
        A ``foxglove.Context`` (its sinks: a WebSocket server, an MCAP writer).
    settings
        Scales, rates and frames.
    obstacles
        The world's obstacles (none: ``/lfh/scene/obstacles`` stays empty).
    palette
        RGBA per group name (e.g. ``drivers.sim.world.GROUP_RGBA``).
    """

    def __init__(self, context: Any, settings: FoxgloveSettings = FoxgloveSettings(),
                 obstacles: Iterable[SceneObstacle] = (),
                 palette: Mapping[str, Sequence[float]] | None = None) -> None:
        fg = foxglove_module()
        from foxglove import channels as C

        self.fg = fg
        self.fm = fg.messages
        self.context = context
        self.settings = settings
        self.obstacles = tuple(obstacles)
        self.palette = dict(palette or {})
        self.tf = C.FrameTransformsChannel(TOPIC_TF, context=context)
        self.drone = C.SceneUpdateChannel(TOPIC_DRONE, context=context)
        self.rows = C.SceneUpdateChannel(TOPIC_CONSTRAINTS, context=context)
        self.obstacle_channel = C.SceneUpdateChannel(TOPIC_OBSTACLES, context=context)
        self.force = fg.Channel(TOPIC_FORCE, schema=FORCE_SCHEMA, context=context)
        self.watchdog = fg.Channel(TOPIC_WATCHDOG, schema=WATCHDOG_SCHEMA, context=context)
        self.replay = fg.Channel(TOPIC_REPLAY, schema=REPLAY_SCHEMA, context=context)
        self.images: dict[str, Any] = {}
        self._group_names: tuple[str, ...] = ()
        self._next_obstacles_ns = 0
        self._next_image_ns = 0
        self.frames = 0

    # ----------------------------------------------------------- primitives

    def _ts(self, stamp_ns: int) -> Any:
        return self.fm.Timestamp(int(stamp_ns // 1_000_000_000), int(stamp_ns % 1_000_000_000))

    def _color(self, rgba: Sequence[float]) -> Any:
        r, g, b, a = (float(x) for x in rgba)
        return self.fm.Color(r=r, g=g, b=b, a=a)

    def _pose(self, p: Sequence[float], q: Sequence[float] = (0.0, 0.0, 0.0, 1.0)) -> Any:
        fm = self.fm
        return fm.Pose(position=fm.Vector3(x=float(p[0]), y=float(p[1]), z=float(p[2])),
                       orientation=fm.Quaternion(x=float(q[0]), y=float(q[1]), z=float(q[2]),
                                                 w=float(q[3])))

    def arrow(self, origin: np.ndarray, vector: np.ndarray, scale: float,
              rgba: Sequence[float]) -> Any | None:
        """Arrow from ``origin`` along ``vector``, length ``scale * |vector|`` (None if zero)."""
        v = _vec3(vector)
        length = math.sqrt(float(v @ v)) * scale
        if not math.isfinite(length) or length < 1e-6:
            return None
        head = min(0.3 * length, 0.12)
        return self.fm.ArrowPrimitive(pose=self._pose(origin, arrow_quat_xyzw(v)),
                                      shaft_length=length - head, shaft_diameter=0.03,
                                      head_length=head, head_diameter=0.08,
                                      color=self._color(rgba))

    def group_rgba(self, group: int) -> tuple[float, ...]:
        """Colour of a group index (the current group names)."""
        names = list(self._group_names)
        if 0 <= group < len(names):
            return group_colors(names, self.palette)[group]
        return FALLBACK_RGBA[group % len(FALLBACK_RGBA)]

    # ----------------------------------------------------------- builders

    def drone_update(self, state: SceneState, stamp_ns: int) -> Any:
        """SceneUpdate of the drone: sphere, velocity, F, u_ref, u_cbf (world frame)."""
        fm, s = self.fm, self.settings
        st, smp = state.state, state.sample
        x_p = st.pos_m if st is not None else (_vec3(smp.x_p) if smp is not None else None)
        if x_p is None:
            return fm.SceneUpdate()
        meta = []
        arrows = []
        d = 2.0 * s.drone_radius_m
        spheres = [fm.SpherePrimitive(pose=self._pose(x_p), size=fm.Vector3(x=d, y=d, z=d),
                                      color=self._color(RGBA_DRONE))]
        if st is not None:
            arrows.append(("velocity", self.arrow(x_p, st.vel_m_s, s.velocity_scale_s,
                                                  RGBA_VELOCITY)))
        force = self.current_force(state)
        if force is not None:
            f_n, f_stamp = force
            arrows.append(("force", self.arrow(x_p, f_n, s.force_scale_m_per_n, RGBA_FORCE)))
            meta += [fm.KeyValuePair(key="force_n", value=" ".join(f"{v:.9g}" for v in f_n)),
                     fm.KeyValuePair(key="force_stamp_ns", value=str(f_stamp))]
        if smp is not None:
            u_ref = _vec3(smp.u_ref)
            u_cbf = u_ref + _vec3(smp.force_n) / smp.k_f
            arrows.append(("u_ref", self.arrow(x_p, u_ref, s.accel_scale_m_per_m_s2, RGBA_U_REF)))
            arrows.append(("u_cbf", self.arrow(x_p, u_cbf, s.accel_scale_m_per_m_s2, RGBA_U_CBF)))
        kept = [(name, a) for name, a in arrows if a is not None]
        meta.append(fm.KeyValuePair(key="arrows", value=",".join(n for n, _ in kept)))
        entity = fm.SceneEntity(timestamp=self._ts(stamp_ns), frame_id=s.frame_id, id="drone",
                                metadata=meta, spheres=spheres, arrows=[a for _, a in kept])
        return fm.SceneUpdate(entities=[entity])

    @staticmethod
    def current_force(state: SceneState) -> tuple[np.ndarray, int] | None:
        """Return the newest force on the bus, ``(F [N] (3,), stamp_ns)`` (force or sample)."""
        f, smp = state.force, state.sample
        if f is not None and (smp is None or f.stamp_ns >= smp.stamp_ns):
            return _vec3(f.force_n), f.stamp_ns
        if smp is not None:
            return _vec3(smp.force_n), smp.stamp_ns
        return None

    def constraints_update(self, state: SceneState, stamp_ns: int) -> Any:
        """SceneUpdate of the latest rows: boundary point, normal arrow, line from x_p."""
        fm, s = self.fm, self.settings
        cons, x_p = state.constraints, state.rows_x_p
        if cons is None or x_p is None:
            return fm.SceneUpdate()
        rows = cons.constraints
        pts = boundary_points(rows, x_p)
        g = np.asarray(rows.grad, dtype=float).reshape(-1, rows.d)
        groups = np.asarray(rows.group).reshape(-1)
        arrows, lines, meta = [], [], []
        for i in range(len(pts)):
            if not np.all(np.isfinite(pts[i])):
                continue
            rgba = self.group_rgba(int(groups[i]))
            gi = _vec3(g[i])
            a = self.arrow(pts[i], gi / np.linalg.norm(gi), s.row_arrow_m, rgba)
            if a is not None:
                arrows.append(a)
            lines.append(fm.LinePrimitive(
                type=fm.LinePrimitiveLineType.LineList, thickness=0.02,
                points=[fm.Point3(x=float(x_p[0]), y=float(x_p[1]), z=float(x_p[2])),
                        fm.Point3(x=float(pts[i][0]), y=float(pts[i][1]), z=float(pts[i][2]))],
                color=self._color((*rgba[:3], 0.6))))
            meta.append(fm.KeyValuePair(key=f"row{i}", value=f"group={int(groups[i])} "
                                        f"h={float(np.reshape(rows.h, -1)[i]):.6g}"))
        entity = fm.SceneEntity(timestamp=self._ts(stamp_ns), frame_id=s.frame_id,
                                id="constraints", metadata=meta, arrows=arrows, lines=lines)
        return fm.SceneUpdate(entities=[entity])

    def obstacles_update(self, stamp_ns: int) -> Any:
        """SceneUpdate of the obstacles, one entity ``obstacle/<name>`` each."""
        fm, s = self.fm, self.settings
        entities = []
        for ob in self.obstacles:
            kw: dict[str, Any] = {}
            size = fm.Vector3(x=ob.size_m[0], y=ob.size_m[1], z=ob.size_m[2])
            pose = self._pose(ob.center_m, ob.quat_xyzw)
            color = self._color((*self.group_rgba(ob.group)[:3], 0.8))
            if ob.kind == "sphere":
                kw["spheres"] = [fm.SpherePrimitive(pose=pose, size=size, color=color)]
            elif ob.kind == "box":
                kw["cubes"] = [fm.CubePrimitive(pose=pose, size=size, color=color)]
            else:
                kw["cylinders"] = [fm.CylinderPrimitive(pose=pose, size=size, bottom_scale=1.0,
                                                        top_scale=1.0, color=color)]
            group = (self._group_names[ob.group] if 0 <= ob.group < len(self._group_names)
                     else str(ob.group))
            entities.append(fm.SceneEntity(
                timestamp=self._ts(stamp_ns), frame_id=s.frame_id, id=f"obstacle/{ob.name}",
                metadata=[fm.KeyValuePair(key="group", value=group)], **kw))
        return fm.SceneUpdate(entities=entities)

    def transforms(self, state: SceneState, stamp_ns: int) -> Any:
        """FrameTransforms: world -> base_link and world -> every mocap body."""
        fm, s = self.fm, self.settings
        out = []

        def tf(child: str, p: np.ndarray, q: np.ndarray, t_ns: int) -> Any:
            return fm.FrameTransform(
                timestamp=self._ts(t_ns), parent_frame_id=s.frame_id, child_frame_id=child,
                translation=fm.Vector3(x=float(p[0]), y=float(p[1]), z=float(p[2])),
                rotation=fm.Quaternion(x=float(q[0]), y=float(q[1]), z=float(q[2]),
                                       w=float(q[3])))

        if state.state is not None:
            out.append(tf(s.body_frame_id, state.state.pos_m, state.state.quat_xyzw, stamp_ns))
        for body, pose in sorted(state.poses.items()):
            out.append(tf(body, pose.pos_m, pose.quat_xyzw, pose.stamp_ns or stamp_ns))
        return fm.FrameTransforms(transforms=out)

    def force_json(self, state: SceneState, stamp_ns: int) -> dict[str, Any] | None:
        """Return the ``/lfh/force`` message (:data:`FORCE_SCHEMA`); None before any force."""
        force = self.current_force(state)
        if force is None:
            return None
        f_n, f_stamp = force
        msg: dict[str, Any] = {"timestamp": _json_ts(stamp_ns), "stamp_ns": int(f_stamp),
                               "force_n": _json_vec(f_n), "norm_n": float(np.linalg.norm(f_n))}
        smp = state.sample
        if smp is not None:
            u_ref = _vec3(smp.u_ref)
            u_cbf = u_ref + _vec3(smp.force_n) / smp.k_f
            msg.update(u_ref=_json_vec(u_ref), u_cbf=_json_vec(u_cbf), status=int(smp.status),
                       seq=int(smp.seq), sample_stamp_ns=int(smp.stamp_ns))
        return msg

    def watchdog_json(self, state: SceneState, stamp_ns: int) -> dict[str, Any]:
        """Return the ``/lfh/watchdog`` message (:data:`WATCHDOG_SCHEMA`)."""
        nodes = {n: {"watchdog": int(st.watchdog), "message": st.message,
                     "rates_hz": {k: float(v) for k, v in st.rates_hz.items()}}
                 for n, st in sorted(state.statuses.items())}
        return {"timestamp": _json_ts(stamp_ns),
                "worst": max((v["watchdog"] for v in nodes.values()), default=0),
                "nodes": nodes}

    @staticmethod
    def replay_json(replay: M.Replay, stamp_ns: int) -> dict[str, Any]:
        """Return the ``/lfh/replay`` message (:data:`REPLAY_SCHEMA`) of a replayed sample."""
        return {"timestamp": _json_ts(stamp_ns), "stamp_ns": int(replay.stamp_ns),
                "t": float(replay.t), "rho_hat": float(replay.rho_hat),
                "norm0_n": float(np.linalg.norm(replay.force0_n)),
                "norm_n": float(np.linalg.norm(replay.force_n))}

    def raw_image(self, img: M.Image) -> Any:
        """RawImage of a bus image (bytes and encoding unchanged)."""
        return self.fm.RawImage(timestamp=self._ts(img.stamp_ns), frame_id=img.frame_id,
                                width=int(img.width), height=int(img.height),
                                encoding=img.encoding, step=int(img.step),
                                data=np.asarray(img.data).tobytes())

    # ----------------------------------------------------------- one frame

    def images_due(self, stamp_ns: int) -> bool:
        """Whether a frame at ``stamp_ns`` sends camera images (at most ``image_hz``)."""
        return self.settings.image_hz > 0 and stamp_ns >= self._next_image_ns

    def publish(self, state: SceneState, stamp_ns: int, force_all: bool = False) -> int:
        """Send one frame of what changed since the last one; the number of messages sent.

        ``stamp_ns`` is the frame's time: the log time of every message
        (the bus clock, ``time.time_ns()`` live; the recording's log time
        when converting).
        """
        s = self.settings
        self._group_names = state.group_names
        changed = set(state.changed) if not force_all else {"state", "force", "constraints",
                                                              "watchdog"}
        state.changed.clear()
        sent = 0

        def log(ch: Any, msg: Any) -> None:
            nonlocal sent
            ch.log(msg, log_time=int(stamp_ns))
            sent += 1

        if changed & {"state", "force"}:
            log(self.tf, self.transforms(state, stamp_ns))
            log(self.drone, self.drone_update(state, stamp_ns))
        if "force" in changed:
            fj = self.force_json(state, stamp_ns)
            if fj is not None:
                log(self.force, fj)
        if "constraints" in changed:
            log(self.rows, self.constraints_update(state, stamp_ns))
        if "watchdog" in changed:
            log(self.watchdog, self.watchdog_json(state, stamp_ns))
        if "replay" in changed and state.replay is not None:
            log(self.replay, self.replay_json(state.replay, stamp_ns))
        if self.obstacles and s.obstacles_hz > 0 and stamp_ns >= self._next_obstacles_ns:
            self._next_obstacles_ns = stamp_ns + int(1e9 / s.obstacles_hz)
            log(self.obstacle_channel, self.obstacles_update(stamp_ns))
        if state.new_images and self.images_due(stamp_ns):
            self._next_image_ns = stamp_ns + int(1e9 / s.image_hz)
            for camera in sorted(state.new_images):
                ch = self.images.get(camera)
                if ch is None:
                    from foxglove import channels as C

                    ch = C.RawImageChannel(IMAGE_TOPIC_PREFIX + camera, context=self.context)
                    self.images[camera] = ch
                log(ch, self.raw_image(state.images[camera]))
            state.new_images.clear()
        self.frames += 1
        return sent


def _json_ts(stamp_ns: int) -> dict[str, int]:
    return {"sec": int(stamp_ns // 1_000_000_000), "nsec": int(stamp_ns % 1_000_000_000)}


def _json_vec(v: np.ndarray) -> dict[str, float]:
    return {"x": float(v[0]), "y": float(v[1]), "z": float(v[2])}


_VEC = {"type": "object", "properties": {a: {"type": "number"} for a in "xyz"},
        "required": ["x", "y", "z"]}
_TS = {"type": "object", "properties": {"sec": {"type": "integer"}, "nsec": {"type": "integer"}},
       "required": ["sec", "nsec"]}

#: JSON schema of ``/lfh/force``.
FORCE_SCHEMA: dict[str, Any] = {
    "title": "lfh.Force", "type": "object",
    "properties": {
        "timestamp": _TS,
        "stamp_ns": {"type": "integer", "description": "stamp of the force on the bus [ns]"},
        "force_n": {**_VEC, "description": "haptic force F [N], world frame"},
        "norm_n": {"type": "number", "description": "|F| [N]"},
        "u_ref": {**_VEC, "description": "reference acceleration [m/s^2]"},
        "u_cbf": {**_VEC, "description": "safe acceleration u_ref + F/k_f [m/s^2]"},
        "status": {"type": "integer", "description": "QP status bits of the sample"},
        "seq": {"type": "integer", "description": "sample sequence number"},
        "sample_stamp_ns": {"type": "integer", "description": "stamp of the sample that gave "
                                                              "u_ref and u_cbf [ns]"},
    },
    "required": ["timestamp", "stamp_ns", "force_n", "norm_n"],
}

#: JSON schema of ``/lfh/watchdog``.
WATCHDOG_SCHEMA: dict[str, Any] = {
    "title": "lfh.Watchdog", "type": "object",
    "properties": {
        "timestamp": _TS,
        "worst": {"type": "integer", "description": "largest watchdog state (0 ok, 1 warn, "
                                                    "2 tripped)"},
        "nodes": {"type": "object", "additionalProperties": {
            "type": "object",
            "properties": {"watchdog": {"type": "integer"}, "message": {"type": "string"},
                           "rates_hz": {"type": "object",
                                        "additionalProperties": {"type": "number"}}},
            "required": ["watchdog", "message"]}},
    },
    "required": ["timestamp", "worst", "nodes"],
}

#: JSON schema of ``/lfh/replay``.
REPLAY_SCHEMA: dict[str, Any] = {
    "title": "lfh.Replay", "type": "object",
    "properties": {
        "timestamp": _TS,
        "stamp_ns": {"type": "integer", "description": "the replayed sample's time [ns], "
                                                       "as on the force key"},
        "t": {"type": "number", "description": "the replayed sample's time [s]"},
        "rho_hat": {"type": "number", "description": "the editor's scale at t"},
        "norm0_n": {"type": "number", "description": "|F0|, the recorded force [N]"},
        "norm_n": {"type": "number", "description": "|rho_hat F0|, the played force [N]"},
    },
    "required": ["timestamp", "stamp_ns", "t", "rho_hat", "norm0_n", "norm_n"],
}


# ---------------------------------------------------------------- recordings


def write_scene_mcap(recording: str | Path, out: str | Path, keys: Keys | None = None,
                     settings: FoxgloveSettings = FoxgloveSettings(),
                     obstacles: Iterable[SceneObstacle] = (),
                     palette: Mapping[str, Sequence[float]] | None = None,
                     group_names: Sequence[str] = ()) -> dict[str, int]:
    """Write the scene topics of a recording into a new MCAP file (``foxglove-sdk``'s writer).

    The recording's messages are fed to the scene in log-time order and a
    frame is written every ``1 / settings.rate_hz`` of log time, as the live
    viewer does; each message's log time is the frame's. Open the output in
    Foxglove (with the recording itself, or alone) and load
    ``lfh_casadi/data/foxglove-layout.json``.

    Parameters
    ----------
    recording
        A rosbag2 folder (or ``.mcap``) written by ``lfh record``.
    out
        The ``.mcap`` file to create (must not exist).
    keys
        The robot's keys; default: the robot of the first ``lfh/<robot>/`` topic.
    settings, obstacles, palette, group_names
        As for the live viewer.

    Returns
    -------
    dict
        ``{"messages_read", "frames", "messages_written"}``.

    Raises
    ------
    ValidationError
        ``out`` exists, or the recording holds no ``lfh/<robot>/`` message.
    """
    from bridge.decoding import Decoder
    from bridge.recording.reader import read_messages

    out = Path(out)
    if out.exists():
        raise ValidationError("out", f"{out} exists; give a new file name")
    fg = foxglove_module()
    state = SceneState(group_names)
    context = fg.Context()
    period_ns = int(1e9 / settings.rate_hz)
    written = frames = read = 0
    decoder = None if keys is None else Decoder(keys)
    # the recorder writes in receive order, which is log-time order: no sort needed
    with fg.open_mcap(out, context=context):
        pub = ScenePublisher(context, settings, obstacles, palette)
        next_ns = None
        for m in read_messages(recording):
            read += 1
            if decoder is None:
                if not m.key.startswith("lfh/"):
                    continue
                decoder = Decoder(Keys(m.key.split("/")[1]))
            if next_ns is None:
                next_ns = m.log_time_ns
            while m.log_time_ns >= next_ns:
                if state.messages:
                    written += pub.publish(state, next_ns)
                    frames += 1
                next_ns += period_ns
            msg = decoder.decode(m.key, m.data)
            if msg is not None:
                state.ingest(m.key, msg)
        if next_ns is not None and state.messages:
            written += pub.publish(state, next_ns)
            frames += 1
    if not state.messages:
        out.unlink(missing_ok=True)
        raise ValidationError("recording", f"{recording}: no lfh/<robot>/ message to draw")
    return {"messages_read": read, "frames": frames, "messages_written": written}
