"""Rig files: which nodes run, for which robot, with which gains and endpoints.

A rig file is TOML (``lfh_casadi/data/sim-rig.toml`` is the bundled
simulated rig)::

    format = "lfh-rig"
    version = 1
    robot = "sim1"                    # robot id: keys lfh/sim1/...
    endpoint = "tcp/127.0.0.1:7448"   # the first node listens here, the others connect
    nodes = ["haptic", "sim", "stylus", "record"]   # started in this order

    [gains]                           # nominal gains; table order = group index
    person = { k1 = 1.0, k2 = 2.0 }
    tree = { k1 = 1.0, k2 = 2.0 }

    [haptic]                          # bridge.nodes.haptic.HapticSettings
    k_f = 1.0
    [sim]                             # drivers.sim.node.SimSettings
    [stylus]                          # bridge.nodes.stylus.StylusSettings
    [record]                          # bridge.nodes.recorder.RecorderSettings
    [foxglove]                        # bridge.nodes.foxglove_scene.FoxgloveSettings

The live view (``lfh run foxglove``, docs/foxglove.md) is started only when
``nodes`` names it (``"foxglove"``, after the others). So are the mocap
nodes (docs/rig.md, "Motion capture"): ``"mocap-state"`` (the drone's state
from its rigid-body pose; a ``[mocap-state]`` table,
``bridge.nodes.mocap_state.MocapStateSettings``) and ``"sdf"`` (constraint
rows of a world file's obstacles; an ``[sdf]`` table,
``bridge.nodes.sdf_constraints.SdfNodeSettings``, whose ``world`` path is
relative to the rig file).

A rig may also start drone drivers (``drivers.registry.DRIVERS``): list
the driver's name in ``nodes`` and give its own arguments (``lfh run NAME
--help``) in a ``[drivers.NAME]`` table (optional; no table = no
arguments)::

    nodes = ["haptic", "stylus", "mavlink", "record"]

    [drivers.mavlink]
    args = ["--address", "udpin:127.0.0.1:14540"]

``lfh up`` adds ``--robot`` (the rig's ``robot``) and ``--listen`` /
``--connect`` (the rig's ``endpoint``) itself, so ``args`` may not hold
them.

Unknown keys raise :class:`~lfh_casadi.errors.ValidationError` naming them.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from bridge import messages as M
from bridge.config import _endpoint
from bridge.keys import Keys
from bridge.nodes.foxglove_scene import FoxgloveSettings
from bridge.nodes.haptic import HapticSettings
from bridge.nodes.mocap_state import MocapStateSettings
from bridge.nodes.recorder import RecorderSettings
from bridge.nodes.sdf_constraints import SdfNodeSettings
from bridge.nodes.stylus import StylusSettings
from drivers.sim.node import SimSettings
from lfh_casadi.errors import ValidationError
from lfh_casadi.session.files import read_toml

#: Nodes a rig can run, in the order ``lfh up`` starts them by default.
NODE_NAMES = ("haptic", "sim", "stylus", "record")
#: Nodes a rig runs only when its ``nodes`` names them.
OPTIONAL_NODE_NAMES = ("foxglove", "mocap-state", "sdf")

#: Driver arguments ``lfh up`` sets itself (from the rig's robot and endpoint).
DRIVER_FLAGS_SET_BY_UP = ("--robot", "--listen", "--connect")


def sim_rig_path() -> Path:
    """Path of the bundled simulated rig (``lfh_casadi/data/sim-rig.toml``)."""
    from importlib.resources import files

    return Path(str(files("lfh_casadi") / "data" / "sim-rig.toml"))


@dataclass(frozen=True)
class DriverSettings:
    """How ``lfh up`` starts one drone driver of a rig (a ``[drivers.NAME]`` table)."""

    #: the driver's own arguments (``lfh run NAME --help``), after ``--robot`` and the bus
    #: flags ``lfh up`` sets; e.g. ``["--address", "udpin:127.0.0.1:14540"]``
    args: tuple[str, ...] = ()


@dataclass(frozen=True)
class Rig:
    """A parsed rig file (see the module docstring)."""

    #: robot id
    robot: str
    #: the endpoint the first node listens on and the others connect to
    endpoint: str
    #: nodes to start, in order
    nodes: tuple[str, ...]
    #: nominal gains per group
    gains: M.Gains
    haptic: HapticSettings = field(default_factory=HapticSettings)
    sim: SimSettings = field(default_factory=SimSettings)
    stylus: StylusSettings = field(default_factory=StylusSettings)
    record: RecorderSettings = field(default_factory=RecorderSettings)
    foxglove: FoxgloveSettings = field(default_factory=FoxgloveSettings)
    #: the drivers among ``nodes``, with their arguments
    drivers: dict[str, DriverSettings] = field(default_factory=dict)
    #: file the rig was read from
    path: Path | None = None
    mocap_state: MocapStateSettings = field(default_factory=MocapStateSettings)
    sdf: SdfNodeSettings = field(default_factory=SdfNodeSettings)

    @property
    def keys(self) -> Keys:
        """The robot's keys."""
        return Keys(self.robot)

    @property
    def world_path(self) -> Path:
        """The SDF node's world file (``[sdf] world``, relative to the rig file)."""
        world = Path(self.sdf.world)
        if world.is_absolute() or self.path is None:
            return world
        return Path(self.path).parent / world


def gains_from_table(table: Any, source: str = "nominal") -> M.Gains:
    """:class:`~bridge.messages.Gains` from ``{group: {k1=, k2=}}`` (table order)."""
    if not isinstance(table, dict) or not table:
        raise ValidationError("gains", "expected tables [gains] with GROUP = {k1 = .., k2 = ..}")
    k1, k2 = [], []
    for name, g in table.items():
        try:
            k1.append(float(g["k1"]))
            k2.append(float(g["k2"]))
        except (KeyError, TypeError, ValueError):
            raise ValidationError(f"gains.{name}", "needs numbers k1 and k2") from None
    return M.Gains(tuple(table), k1, k2, source)


def drivers_from_table(table: Any, nodes: tuple[str, ...]) -> dict[str, DriverSettings]:
    """Return the :class:`DriverSettings` of every driver in ``nodes`` (``[drivers]`` table)."""
    from drivers.registry import DRIVERS

    if not isinstance(table, dict):
        raise ValidationError("drivers", f"expected tables [drivers.NAME] with args = [...], "
                                         f"got {table!r}")
    for name, t in table.items():
        where = f"drivers.{name}"
        if name not in DRIVERS:
            raise ValidationError(where, f"unknown driver; expected one of {sorted(DRIVERS)}")
        if name not in nodes:
            raise ValidationError(where, f"{name!r} is not in nodes {list(nodes)}; add it "
                                         f"there or remove the table")
        if not isinstance(t, dict):
            raise ValidationError(where, f"expected a table with args = [...], got {t!r}")
        unknown = sorted(set(t) - {"args"})
        if unknown:
            raise ValidationError(f"{where}.{unknown[0]}", "unknown key; expected 'args'")
        args = t.get("args", [])
        if not isinstance(args, list) or not all(isinstance(a, str) for a in args):
            raise ValidationError(f"{where}.args", f"expected a list of strings such as "
                                                   f"['--address', 'udpin:127.0.0.1:14540'], "
                                                   f"got {args!r}")
        for a in args:
            if a.split("=", 1)[0] in DRIVER_FLAGS_SET_BY_UP:
                raise ValidationError(f"{where}.args", f"{a!r}: lfh up sets --robot (the "
                                                       f"rig's robot) and --listen/--connect "
                                                       f"(its endpoint) itself; remove it")
    return {n: DriverSettings(tuple(table.get(n, {}).get("args", ()))) for n in nodes
            if n in DRIVERS}


def parse_rig(doc: dict[str, Any], path: Path | None = None) -> Rig:
    """Return a :class:`Rig` from a parsed TOML document."""
    src = str(path) if path else None
    try:
        if doc.get("format", "lfh-rig") != "lfh-rig":
            raise ValidationError("format", f"expected 'lfh-rig', got {doc.get('format')!r}")
        if doc.get("version", 1) != 1:
            raise ValidationError("version", f"this lfh reads version 1, got {doc['version']!r}")
        from drivers.registry import DRIVERS

        known = {"format", "version", "robot", "endpoint", "nodes", "gains", "drivers",
                 *NODE_NAMES, *OPTIONAL_NODE_NAMES}
        unknown = sorted(set(doc) - known)
        if unknown:
            raise ValidationError(unknown[0], f"unknown key; expected one of {sorted(known)}")
        robot = doc.get("robot", "sim1")
        Keys(robot)
        endpoint = _endpoint("endpoint", doc.get("endpoint", "tcp/127.0.0.1:7448"))
        nodes = tuple(doc.get("nodes", NODE_NAMES))
        rig_nodes = NODE_NAMES + OPTIONAL_NODE_NAMES
        bad = [n for n in nodes if n not in rig_nodes and n not in DRIVERS]
        if bad or len(set(nodes)) != len(nodes):
            raise ValidationError("nodes", f"expected distinct names of rig nodes {rig_nodes} "
                                           f"or drivers {tuple(DRIVERS)}, got {list(nodes)}")
        return Rig(robot, endpoint, nodes, gains_from_table(doc.get("gains")),
                   HapticSettings.from_mapping(doc.get("haptic", {})),
                   SimSettings.from_mapping(doc.get("sim", {})),
                   StylusSettings.from_mapping(doc.get("stylus", {})),
                   RecorderSettings.from_mapping(doc.get("record", {})),
                   FoxgloveSettings.from_mapping(doc.get("foxglove", {})),
                   drivers_from_table(doc.get("drivers", {}), nodes), path,
                   mocap_state=MocapStateSettings.from_mapping(doc.get("mocap-state", {})),
                   sdf=SdfNodeSettings.from_mapping(doc.get("sdf", {})))
    except ValidationError as exc:
        if exc.source or not src:
            raise
        raise ValidationError(exc.field, str(exc).split(": ", 1)[-1], src) from None
    except TypeError as exc:  # a setting of the wrong type reaching a dataclass
        raise ValidationError("rig", f"bad setting ({exc})", src) from None


def load_rig(path: str | Path) -> Rig:
    """Read a rig file."""
    path = Path(path)
    return parse_rig(read_toml(path, "path", "rig file"), path)
