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
relative to the rig file); likewise ``"fpv"`` (rows from a camera's depth
and label images; an ``[fpv]`` table,
``bridge.nodes.fpv_constraints.FpvNodeSettings``).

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

A rig that spans machines names its hosts instead of ``endpoint`` and
``nodes`` (docs/rig.md, "Rigs on several hosts")::

    router = "drone"                  # the host whose lfh up runs the rig's Zenoh router
    [hosts.operator]
    endpoint = "tcp/10.0.0.1:7448"    # this host's router listens here
    nodes = ["touch", "record"]
    [hosts.drone]
    endpoint = "tcp/10.0.0.2:7447"
    nodes = ["mavlink", "sdf", "record"]
    [security]                        # files of the bus's TLS, relative to the rig file
    ca = "certs/ca.pem"
    certs = "certs"                   # <certs>/<host>.pem and <host>.key
    audit = true                      # routers count refusals (lfh status shows them)

Every node runs on exactly one host, except ``record`` (one recorder per
host may run). ``lfh up RIG --host NAME`` starts one host's part.

``[supervise]`` (any rig) says what ``lfh up`` does when a node ends on
its own: ``NODE = "restart"`` or ``"stop"`` (the rig); defaults in
:data:`DEFAULT_RESTART`, limits ``max_restarts`` within ``restart_window_s``.

Unknown keys raise :class:`~lfh_casadi.errors.ValidationError` naming them.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from bridge import messages as M
from bridge.config import _endpoint
from bridge.keys import NAME_RE, Keys
from bridge.nodes.foxglove_scene import FoxgloveSettings
from bridge.nodes.fpv_constraints import FpvNodeSettings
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
OPTIONAL_NODE_NAMES = ("foxglove", "mocap-state", "sdf", "fpv")

#: Driver arguments ``lfh up`` sets itself (from the rig's robot and endpoint).
DRIVER_FLAGS_SET_BY_UP = ("--robot", "--listen", "--connect")


#: Supervision policies of ``[supervise]``.
POLICIES = ("restart", "stop")
#: Nodes ``lfh up`` restarts by default when they end on their own (the others stop the
#: rig): the recorder (into a new folder), the live view and a host's router. A lost
#: vehicle driver, device, simulator or constraint source stops the rig.
DEFAULT_RESTART = ("record", "foxglove", "router")
#: Nodes that may run on several hosts of one rig.
MULTI_HOST_NODES = ("record",)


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
class Host:
    """One host of a rig that spans machines (a ``[hosts.NAME]`` table)."""

    #: host name (a key chunk: letters, digits, ``_``, ``-``), as ``lfh up --host`` takes it
    name: str
    #: where this host's router listens and the other hosts reach it, ``tcp/ADDR:PORT``
    endpoint: str
    #: the nodes ``lfh up --host NAME`` starts there, in order
    nodes: tuple[str, ...] = ()


@dataclass(frozen=True)
class SecurityFiles:
    """The ``[security]`` table: certificate files of the bus's TLS (paths resolved)."""

    #: the rig's certificate authority (PEM)
    ca: Path
    #: folder holding ``<host>.pem`` and ``<host>.key`` of every host
    certs: Path
    #: the hosts' routers count what they refuse (:mod:`bridge.audit`; costs one
    #: Zenoh trace line per forwarded message)
    audit: bool = True

    def cert(self, host: str) -> Path:
        """Certificate of ``host`` (``<certs>/<host>.pem``)."""
        return self.certs / f"{host}.pem"

    def key(self, host: str) -> Path:
        """Private key of ``host`` (``<certs>/<host>.key``)."""
        return self.certs / f"{host}.key"


@dataclass(frozen=True)
class Supervision:
    """The ``[supervise]`` table: what ``lfh up`` does when a node ends on its own."""

    #: per-node policy, ``"restart"`` or ``"stop"``; unlisted nodes: :data:`DEFAULT_RESTART`
    policies: dict[str, str] = field(default_factory=dict)
    #: restarts of one node allowed within ``restart_window_s``; one more stops the rig
    max_restarts: int = 5
    #: the window of ``max_restarts`` [s]
    restart_window_s: float = 60.0

    def policy(self, node: str) -> str:
        """Return ``"restart"`` or ``"stop"`` for ``node``."""
        return self.policies.get(node, "restart" if node in DEFAULT_RESTART else "stop")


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
    fpv: FpvNodeSettings = field(default_factory=FpvNodeSettings)
    #: hosts of a rig that spans machines, by name (empty: one host)
    hosts: dict[str, Host] = field(default_factory=dict)
    #: the host that runs the rig's Zenoh router (``None`` without hosts)
    router: str | None = None
    #: TLS files (``[security]``), or ``None``
    security: SecurityFiles | None = None
    supervise: Supervision = field(default_factory=Supervision)

    def host(self, name: str) -> Host:
        """Return the host ``name``; a :class:`ValidationError` lists the rig's hosts."""
        if not self.hosts:
            raise ValidationError("host", f"the rig names no [hosts]; run lfh up without "
                                          f"--host (got {name!r})")
        if name not in self.hosts:
            raise ValidationError("host", f"unknown host {name!r}; the rig's hosts are "
                                          f"{sorted(self.hosts)}")
        return self.hosts[name]

    def bus_security(self, host: str) -> Any:
        """Return ``host``'s :class:`bridge.security.BusSecurity` (``None`` without ``[security]``).

        Its TLS files are ``[security] ca`` and ``<certs>/<host>.pem|.key``; the
        access policy covers every host's nodes, the router host as ``router``.
        """
        if self.security is None:
            return None
        from bridge.security import BusSecurity, TlsFiles

        self.host(host)
        return BusSecurity(TlsFiles.for_host(self.security.ca, self.security.certs, host),
                           self.robot, {h.name: h.nodes for h in self.hosts.values()},
                           self.router)

    def recorded_keys(self, host: str | None) -> tuple[str, ...] | None:
        """Key expressions ``host``'s recorder records; ``None``: every key of the robot.

        ``[record] scope = "host"`` (the default) on a rig with hosts: the keys of
        :func:`bridge.security.host_recording`; ``"rig"``, one host or no
        ``host``: everything.
        """
        if host is None or not self.hosts or self.record.scope == "rig":
            return None
        from bridge.security import host_recording

        self.host(host)
        return host_recording(self.robot, {h.name: h.nodes for h in self.hosts.values()}, host)

    def hosts_of(self, node: str) -> tuple[str, ...]:
        """Return the hosts that run ``node`` (empty for a single-host rig)."""
        return tuple(h.name for h in self.hosts.values() if node in h.nodes)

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
    from bridge.nodes.servo_loop import gains_from_table as from_table

    return from_table(table, source)   # one reader, shared with the device nodes' --rig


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


def _node_list(field_name: str, value: Any) -> tuple[str, ...]:
    """Validate a list of node names (rig nodes or drivers, each once)."""
    from drivers.registry import DRIVERS

    rig_nodes = NODE_NAMES + OPTIONAL_NODE_NAMES
    if not isinstance(value, list) or not all(isinstance(n, str) for n in value):
        raise ValidationError(field_name, f"expected a list of node names, got {value!r}")
    nodes = tuple(value)
    bad = [n for n in nodes if n not in rig_nodes and n not in DRIVERS]
    if bad or len(set(nodes)) != len(nodes):
        raise ValidationError(field_name, f"expected distinct names of rig nodes {rig_nodes} "
                                          f"or drivers {tuple(DRIVERS)}, got {list(nodes)}"
                                          + (f" ({bad[0]!r} is unknown)" if bad else ""))
    return nodes


def hosts_from_doc(doc: dict[str, Any]) -> tuple[dict[str, Host], str]:
    """Return the ``[hosts]`` of a rig document and its ``router`` host."""
    table = doc["hosts"]
    if not isinstance(table, dict) or not table:
        raise ValidationError("hosts", "expected tables [hosts.NAME] with endpoint = "
                                       "'tcp/ADDR:PORT' and nodes = [...]")
    for key in ("nodes", "endpoint"):
        if key in doc:
            raise ValidationError(key, f"a rig with [hosts] gives {key} per host "
                                       f"([hosts.NAME] {key} = ...); remove the top-level one")
    hosts: dict[str, Host] = {}
    where: dict[str, str] = {}
    for name, t in table.items():
        f = f"hosts.{name}"
        if NAME_RE.fullmatch(name) is None:
            raise ValidationError(f, "a host name is letters, digits, '_' or '-'")
        if not isinstance(t, dict):
            raise ValidationError(f, f"expected a table with endpoint and nodes, got {t!r}")
        unknown = sorted(set(t) - {"endpoint", "nodes"})
        if unknown:
            raise ValidationError(f"{f}.{unknown[0]}", "unknown key; expected endpoint, nodes")
        if "endpoint" not in t:
            raise ValidationError(f"{f}.endpoint", "missing: where this host's router "
                                                   "listens, e.g. 'tcp/10.0.0.2:7447'")
        endpoint = _endpoint(f"{f}.endpoint", t["endpoint"])
        nodes = _node_list(f"{f}.nodes", t.get("nodes", []))
        for n in nodes:
            if n in where and n not in MULTI_HOST_NODES:
                raise ValidationError(f"{f}.nodes", f"{n!r} also runs on host {where[n]!r}; "
                                                    f"every node runs on one host (only "
                                                    f"{list(MULTI_HOST_NODES)} may run on "
                                                    f"several)")
            where.setdefault(n, name)
        hosts[name] = Host(name, endpoint, nodes)
    eps = [h.endpoint for h in hosts.values()]
    if len(set(eps)) != len(eps):
        raise ValidationError("hosts", f"two hosts share an endpoint: {eps}")
    router = doc.get("router")
    if router not in hosts:
        raise ValidationError("router", f"expected the name of the host that runs the Zenoh "
                                        f"router, one of {sorted(hosts)}, got {router!r}")
    return hosts, router


def security_from_table(table: Any, path: Path | None) -> SecurityFiles:
    """Return the ``[security]`` files, relative to the rig file's folder."""
    if not isinstance(table, dict):
        raise ValidationError("security", f"expected a table with ca and certs, got {table!r}")
    unknown = sorted(set(table) - {"ca", "certs", "audit"})
    if unknown:
        raise ValidationError(f"security.{unknown[0]}", "unknown key; expected ca, certs, "
                                                        "audit")
    audit = table.get("audit", True)
    if not isinstance(audit, bool):
        raise ValidationError("security.audit", f"expected true (the routers count what they "
                                                f"refuse) or false, got {audit!r}")
    base = Path(path).parent if path is not None else Path(".")
    out = []
    for key, example in (("ca", "certs/ca.pem"), ("certs", "certs")):
        v = table.get(key)
        if not isinstance(v, str) or not v:
            raise ValidationError(f"security.{key}", f"expected a path such as {example!r}, "
                                                     f"got {v!r}")
        out.append(Path(v) if Path(v).is_absolute() else base / v)
    return SecurityFiles(*out, audit=audit)


def supervision_from_table(table: Any, nodes: tuple[str, ...]) -> Supervision:
    """Return the ``[supervise]`` policies of ``nodes`` (and of ``router``)."""
    if not isinstance(table, dict):
        raise ValidationError("supervise", f"expected a table NODE = 'restart' | 'stop', "
                                           f"got {table!r}")
    limits = {"max_restarts": 5, "restart_window_s": 60.0}
    policies = {}
    for name, v in table.items():
        f = f"supervise.{name}"
        if name in limits:
            ok = (isinstance(v, (int, float)) and not isinstance(v, bool) and v > 0
                  and (name != "max_restarts" or isinstance(v, int)))
            if not ok:
                raise ValidationError(f, f"expected a positive {'integer' if name == 'max_restarts' else 'number'}, got {v!r}")  # noqa: E501
            limits[name] = v
            continue
        if name not in nodes and name != "router":
            raise ValidationError(f, f"{name!r} is not a node of this rig {list(nodes)} "
                                     f"(nor 'router', max_restarts, restart_window_s)")
        if v not in POLICIES:
            raise ValidationError(f, f"expected one of {POLICIES}, got {v!r}")
        policies[name] = v
    return Supervision(policies, int(limits["max_restarts"]), float(limits["restart_window_s"]))


def parse_rig(doc: dict[str, Any], path: Path | None = None) -> Rig:
    """Return a :class:`Rig` from a parsed TOML document."""
    src = str(path) if path else None
    try:
        if doc.get("format", "lfh-rig") != "lfh-rig":
            raise ValidationError("format", f"expected 'lfh-rig', got {doc.get('format')!r}")
        if doc.get("version", 1) != 1:
            raise ValidationError("version", f"this lfh reads version 1, got {doc['version']!r}")
        known = {"format", "version", "robot", "endpoint", "nodes", "gains", "drivers",
                 "router", "hosts", "security", "supervise",
                 *NODE_NAMES, *OPTIONAL_NODE_NAMES}
        unknown = sorted(set(doc) - known)
        if unknown:
            raise ValidationError(unknown[0], f"unknown key; expected one of {sorted(known)}")
        robot = doc.get("robot", "sim1")
        Keys(robot)
        hosts: dict[str, Host] = {}
        router = None
        if "hosts" in doc:
            hosts, router = hosts_from_doc(doc)
            endpoint = hosts[router].endpoint
            nodes = tuple(dict.fromkeys(n for h in hosts.values() for n in h.nodes))
        else:
            if "router" in doc:
                raise ValidationError("router", "names the router host of [hosts]; this rig "
                                                "has none (add [hosts.NAME] or remove it)")
            endpoint = _endpoint("endpoint", doc.get("endpoint", "tcp/127.0.0.1:7448"))
            nodes = _node_list("nodes", doc.get("nodes", list(NODE_NAMES)))
        security = (security_from_table(doc["security"], path) if "security" in doc
                    else None)
        supervise = supervision_from_table(doc.get("supervise", {}), nodes)
        return Rig(robot, endpoint, nodes, gains_from_table(doc.get("gains")),
                   HapticSettings.from_mapping(doc.get("haptic", {})),
                   SimSettings.from_mapping(doc.get("sim", {})),
                   StylusSettings.from_mapping(doc.get("stylus", {})),
                   RecorderSettings.from_mapping(doc.get("record", {})),
                   FoxgloveSettings.from_mapping(doc.get("foxglove", {})),
                   drivers_from_table(doc.get("drivers", {}), nodes), path,
                   mocap_state=MocapStateSettings.from_mapping(doc.get("mocap-state", {})),
                   sdf=SdfNodeSettings.from_mapping(doc.get("sdf", {})),
                   fpv=FpvNodeSettings.from_mapping(doc.get("fpv", {})),
                   hosts=hosts, router=router, security=security, supervise=supervise)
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
