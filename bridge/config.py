"""Zenoh session configuration for the lfh bus.

The defaults keep a rig on one machine and off the network: **peer** mode,
listening on ``tcp/127.0.0.1:0`` (loopback, a free port) and multicast
scouting **off**. Zenoh's own default for a peer listens on every interface
(``tcp/[::]:0``) and scouts by multicast, so we always set both.

Peers find each other through ``connect`` endpoints (one process listens on
a known port, the others connect to it; gossip then links them all).

Beyond loopback the bus is authenticated or it does not open: a session
that listens on, or connects to, an address other than loopback needs
``security=`` (:class:`bridge.security.BusSecurity`: mutual TLS with the
rig's CA and this host's certificate, and the access policy of the rig's
hosts); without it :class:`BusSettings` raises a
:class:`~lfh_casadi.errors.ValidationError` that says what to configure.
With it, every ``tcp/`` endpoint becomes ``tls/`` (loopback ones too, so
each link carries a certificate the policy can name). A rig that spans
machines then connects to a Zenoh router with ``router="tcp/<host>:7447"``
(or ``--router`` with ``--tls-ca/--tls-cert/--tls-key`` and ``--acl`` on
the command line). Loopback sessions are built exactly as before.

Examples
--------
>>> from bridge.config import bus_config, open_session
>>> with open_session(bus_config(listen=7448)) as session:   # doctest: +SKIP
...     session.put("lfh/r1/status/demo", b"...")
"""

from __future__ import annotations

import argparse
import contextlib
import json
import re
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

from bridge.security import (
    HOW_TO_CONFIGURE,
    LOCAL_PROTOCOLS,
    BusSecurity,
    TlsFiles,
    is_loopback,
    parse_acl_flags,
    tls_endpoint,
)
from lfh_casadi.errors import ValidationError

if TYPE_CHECKING:  # zenoh is imported only when a config is built
    import zenoh

#: Session modes Zenoh knows.
MODES = ("peer", "client", "router")
#: Default listen endpoint of a peer: loopback only, any free port.
LOOPBACK_ANY_PORT = "tcp/127.0.0.1:0"
#: Port a Zenoh router listens on by default.
ROUTER_PORT = 7447

_ENDPOINT_RE = re.compile(r"[a-z][a-z0-9-]*/[^\s]+")


def _endpoint(field: str, value: str) -> str:
    """Return an endpoint ``<protocol>/<address>``; ``host:port`` means ``tcp/host:port``."""
    if not isinstance(value, str) or not value:
        raise ValidationError(field, f"expected an endpoint such as 'tcp/127.0.0.1:7447', "
                                     f"got {value!r}")
    if "/" not in value and re.fullmatch(r"[^\s/]+:\d+", value):
        value = "tcp/" + value
    if _ENDPOINT_RE.fullmatch(value) is None:
        raise ValidationError(field, f"expected '<protocol>/<address>' such as "
                                     f"'tcp/127.0.0.1:7447', got {value!r}")
    return value


def _endpoints(field: str, values: Sequence[str] | str) -> tuple[str, ...]:
    if isinstance(values, str):
        values = (values,)
    return tuple(_endpoint(field, v) for v in values)


@dataclass(frozen=True)
class BusSettings:
    """Settings of one bus session (validated when built).

    Attributes
    ----------
    mode
        ``"peer"`` (default; no broker needed), ``"client"`` (through a
        router) or ``"router"``.
    listen
        Endpoints to listen on. ``None``: ``tcp/127.0.0.1:0`` for a peer,
        ``tcp/127.0.0.1:7447`` for a router, none for a client. An ``int``
        is a port on loopback (``tcp/127.0.0.1:<port>``).
    connect
        Endpoints to connect to (other peers or routers).
    router
        One router endpoint (``tcp/host:7447`` or ``host:7447``), added to
        ``connect``; the option for rigs spanning machines.
    scouting_multicast
        Zenoh multicast scouting (UDP 224.0.0.224:7446). Off by default; with
        it on, peers on the LAN find each other without endpoints.
    security
        Mutual TLS and access control (:class:`bridge.security.BusSecurity`);
        required when any endpoint is not on loopback. With it, ``tcp/``
        endpoints become ``tls/``.
    """

    mode: str = "peer"
    listen: Sequence[str] | int | None = None
    connect: Sequence[str] = ()
    router: str | None = None
    scouting_multicast: bool = False
    security: BusSecurity | None = None

    def __post_init__(self) -> None:
        if self.mode not in MODES:
            raise ValidationError("mode", f"expected one of {MODES}, got {self.mode!r}")
        if self.security is not None and not isinstance(self.security, BusSecurity):
            raise ValidationError("security", f"expected bridge.security.BusSecurity, got "
                                              f"{self.security!r}")
        listen = self.listen
        if listen is None:
            listen = {"peer": (LOOPBACK_ANY_PORT,),
                      "router": (f"tcp/127.0.0.1:{ROUTER_PORT}",),
                      "client": ()}[self.mode]
        elif isinstance(listen, int) and not isinstance(listen, bool):
            if not 0 <= listen <= 65535:
                raise ValidationError("listen", f"expected a port in [0, 65535], got {listen}")
            listen = (f"tcp/127.0.0.1:{listen}",)
        listen = _endpoints("listen", listen)
        if self.mode == "client" and listen:
            raise ValidationError("listen", "a client does not listen; use mode='peer' or "
                                            "drop the listen endpoints")
        connect = _endpoints("connect", self.connect)
        if self.router is not None:
            connect = connect + _secured("router", (_endpoint("router", self.router),),
                                         self.security)
        if not isinstance(self.scouting_multicast, bool):
            raise ValidationError("scouting_multicast",
                                  f"expected True or False, got {self.scouting_multicast!r}")
        if self.mode == "client" and not connect and not self.scouting_multicast:
            raise ValidationError("connect", "a client needs a router endpoint (router= or "
                                             "connect=) when multicast scouting is off")
        listen = _secured("listen", listen, self.security)
        connect = _secured("connect", connect, self.security)  # the router's: checked above
        object.__setattr__(self, "listen", listen)
        object.__setattr__(self, "connect", connect)

    def to_zenoh(self) -> zenoh.Config:
        """Return the ``zenoh.Config`` of these settings."""
        import zenoh

        cfg = zenoh.Config()
        cfg.insert_json5("mode", json.dumps(self.mode))
        cfg.insert_json5("listen/endpoints", json.dumps(list(self.listen)))
        cfg.insert_json5("connect/endpoints", json.dumps(list(self.connect)))
        cfg.insert_json5("scouting/multicast/enabled", json.dumps(self.scouting_multicast))
        if self.security is not None:
            for path, section in self.security.zenoh_sections().items():
                cfg.insert_json5(path, json.dumps(section))
        return cfg


def _secured(field: str, endpoints: tuple[str, ...],
             security: BusSecurity | None) -> tuple[str, ...]:
    """Refuse endpoints beyond loopback without ``security``; with it, ``tcp/`` -> ``tls/``."""
    verb = "listening on" if field == "listen" else "connecting to"
    if security is None:
        for ep in endpoints:
            if ep.startswith("tls/"):
                raise ValidationError(field, f"{ep!r} is a TLS endpoint but no TLS files are "
                                             f"given; configure {HOW_TO_CONFIGURE}")
            if not is_loopback(ep):
                raise ValidationError(field, f"{ep!r} is not a loopback address: {verb} the "
                                             f"network needs mutual TLS and access control, "
                                             f"so that no one else can publish on the bus; "
                                             f"configure {HOW_TO_CONFIGURE}")
        return endpoints
    out = []
    for ep in endpoints:
        if ep.split("/", 1)[0] in LOCAL_PROTOCOLS:
            out.append(ep)
            continue
        try:
            out.append(tls_endpoint(ep))
        except ValidationError as exc:
            raise ValidationError(field, str(exc).split(": ", 1)[-1]) from None
    return tuple(out)


def bus_config(mode: str = "peer", listen: Sequence[str] | int | None = None,
               connect: Sequence[str] = (), scouting_multicast: bool = False,
               router: str | None = None, security: BusSecurity | None = None) -> zenoh.Config:
    """Return a ``zenoh.Config`` for the bus; see :class:`BusSettings` for the parameters.

    With no arguments: a peer on ``tcp/127.0.0.1:0`` with multicast scouting off.
    """
    return BusSettings(mode, listen, connect, router, scouting_multicast, security).to_zenoh()


@contextlib.contextmanager
def open_session(cfg: zenoh.Config | BusSettings | None = None) -> Iterator[zenoh.Session]:
    """Open a Zenoh session and close it on exit.

    Parameters
    ----------
    cfg
        A ``zenoh.Config`` (e.g. from :func:`bus_config`), :class:`BusSettings`,
        or ``None`` for the defaults.

    Raises
    ------
    zenoh.ZError
        If the session cannot open (e.g. the listen port is taken).
    """
    import zenoh

    if cfg is None:
        cfg = BusSettings()
    if isinstance(cfg, BusSettings):
        cfg = cfg.to_zenoh()
    session = zenoh.open(cfg)
    try:
        yield session
    finally:
        session.close()


def add_bus_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the shared bus flags.

    ``--mode/--listen/--connect/--router/--scout``, and for a bus beyond
    loopback ``--tls-ca/--tls-cert/--tls-key`` (PEM files) with ``--acl
    HOST=NODE,NODE`` once per host of the rig and ``--acl-router HOST``.
    """
    group = parser.add_argument_group("bus (Zenoh)")
    group.add_argument("--mode", choices=MODES, default="peer", help="session mode (peer)")
    group.add_argument("--listen", action="append", metavar="ENDPOINT",
                       help=f"listen endpoint, repeatable (default {LOOPBACK_ANY_PORT})")
    group.add_argument("--connect", action="append", metavar="ENDPOINT", default=[],
                       help="endpoint to connect to, repeatable")
    group.add_argument("--router", metavar="ENDPOINT",
                       help="Zenoh router to connect to, e.g. tcp/192.168.1.10:7447")
    group.add_argument("--scout", action="store_true",
                       help="enable multicast scouting (off by default)")
    sec = parser.add_argument_group("bus security (required beyond loopback; lfh certs makes "
                                    "the files)")
    sec.add_argument("--tls-ca", metavar="PEM", help="the rig's CA certificate")
    sec.add_argument("--tls-cert", metavar="PEM", help="this host's certificate")
    sec.add_argument("--tls-key", metavar="KEY", help="this host's private key")
    sec.add_argument("--acl", action="append", metavar="HOST=NODE,NODE", default=[],
                     help="the nodes of one host of the rig (their keys are the only ones "
                          "it may publish), once per host")
    sec.add_argument("--acl-router", metavar="HOST", help="the host that runs the router")


def security_from_args(args: argparse.Namespace) -> BusSecurity | None:
    """Return the :class:`BusSecurity` of the security flags, or ``None`` when none is given.

    The robot of the policy is ``args.robot`` (the nodes' ``--robot``).

    Raises
    ------
    ValidationError
        If only some of the flags are given (naming the missing ones).
    """
    given = {"--tls-ca": getattr(args, "tls_ca", None),
             "--tls-cert": getattr(args, "tls_cert", None),
             "--tls-key": getattr(args, "tls_key", None),
             "--acl": getattr(args, "acl", None) or None}
    if not any(given.values()) and not getattr(args, "acl_router", None):
        return None
    missing = [flag for flag, value in given.items() if not value]
    if missing:
        raise ValidationError(missing[0], f"the bus security flags go together: also give "
                                          f"{', '.join(missing)} ({HOW_TO_CONFIGURE})")
    robot = getattr(args, "robot", None)
    if not robot:
        raise ValidationError("--robot", "the access policy covers one robot's keys: give "
                                         "--robot")
    return BusSecurity(TlsFiles(args.tls_ca, args.tls_cert, args.tls_key), robot,
                       parse_acl_flags(args.acl), getattr(args, "acl_router", None))


def security_args(security: BusSecurity) -> list[str]:
    """Return the flags that give ``security`` to a node's command line.

    The inverse of :func:`security_from_args`, without ``--robot``.
    """
    out = ["--tls-ca", str(security.tls.ca), "--tls-cert", str(security.tls.cert),
           "--tls-key", str(security.tls.key)]
    for host, nodes in security.hosts.items():
        out += ["--acl", f"{host}={','.join(nodes)}"]
    if security.router is not None:
        out += ["--acl-router", security.router]
    return out


def settings_from_args(args: argparse.Namespace) -> BusSettings:
    """Return the :class:`BusSettings` of flags added by :func:`add_bus_arguments`."""
    return BusSettings(mode=args.mode, listen=args.listen, connect=tuple(args.connect),
                       router=args.router, scouting_multicast=bool(args.scout),
                       security=security_from_args(args))
