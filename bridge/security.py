"""An authenticated bus beyond loopback: mutual TLS and Zenoh access control.

On one machine the bus stays on loopback and needs none of this
(:mod:`bridge.config`). A rig that spans machines listens on the network,
and then anyone who can reach the port could publish ``cmd_vel`` or
``gains``. So beyond loopback every link is TLS with a client certificate
on both sides (*mutual* TLS: a session without a certificate signed by the
rig's CA never completes the handshake), and every session enforces one
access-control policy: the host whose certificate's common name is ``H``
may publish only the keys of the nodes that run on ``H``
(:data:`NODE_PUBLISHES`), everyone may subscribe, and everything else is
denied.

The pieces, each a plain value:

- :class:`TlsFiles` -- the CA certificate and one host's certificate and key
  (``lfh certs RIG --out DIR`` makes them: :func:`write_rig_certs`);
- :func:`host_publications` -- the key expressions a host may publish;
- :func:`host_recording` -- the key expressions a host's recorder records;
- :func:`access_control` -- the ``access_control`` section of a Zenoh
  config for a rig's hosts;
- :func:`tls_section` -- the ``transport/link/tls`` section;
- :class:`BusSecurity` -- TLS files and the policy together, the value
  :class:`bridge.config.BusSettings` takes as ``security``.

Examples
--------
>>> hosts = {"operator": ("touch", "record"), "drone": ("tello", "record")}
>>> host_publications("r1", "operator", hosts["operator"])[:2]
('lfh/r1/cmd_vel', 'lfh/r1/gains')
>>> security = BusSecurity(TlsFiles("certs/ca.pem", "certs/operator.pem",
...                                 "certs/operator.key", check=False), "r1", hosts)
"""

from __future__ import annotations

import datetime as _dt
import ipaddress
import os
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from bridge.keys import FAMILIES, NAME_RE, Keys
from lfh_casadi.errors import ValidationError

#: What configures security, named in every refusal.
HOW_TO_CONFIGURE = ("a [security] table in the rig file (ca = \"certs/ca.pem\", certs = "
                    "\"certs\"; make them with `lfh certs RIG --out certs`), or the flags "
                    "--tls-ca/--tls-cert/--tls-key with --acl HOST=NODE,NODE (one per host)")

#: rig node -> (keys it publishes, relative to ``lfh/<robot>/``; names of its ``status/``).
#: Taken from what each node declares a publisher for (``KeySpec.publisher`` says the same
#: in words); ``*`` stands for one chunk (a camera, a body).
NODE_PUBLISHES: dict[str, tuple[tuple[str, ...], tuple[str, ...]]] = {
    # the haptic loop: force and samples, and the stop command it sends the drone on cmd_vel
    "haptic": (("force", "sample", "cmd_vel"), ("haptic",)),
    "sim": (("state", "constraints", "image/*"), ("sim",)),
    # the scripted stylus; with its servo loop ([stylus] loop = "servo") also the loop's keys
    "stylus": (("cmd_vel", "force", "sample"), ("stylus", "haptic")),
    # one recorder per host, each reporting as its own: status/recorder-<host>
    "record": ((), ("recorder-{host}",)),
    "foxglove": ((), ("foxglove",)),
    "mocap-state": (("state",), ("mocap-state",)),
    "sdf": (("constraints",), ("sdf",)),
    "fpv": (("constraints",), ("fpv",)),
    # drivers (drivers.registry.DRIVERS)
    "touch": (("cmd_vel", "gains"), ("device",)),
    "keyboard": (("cmd_vel", "gains"), ("device",)),
    "tello": (("state", "image/*"), ("tello",)),
    "mavlink": (("state",), ("mavlink",)),
    "airsim": (("state", "constraints", "image/*"), ("airsim",)),
    "mock": (("state",), ("mock",)),
    "natnet": (("pose/*",), ("mocap",)),
}

#: Endpoint protocols that never leave the machine.
LOCAL_PROTOCOLS = ("unixsock-stream", "unixpipe")

_ENDPOINT_ADDR_RE = re.compile(r"(?P<proto>[a-z][a-z0-9-]*)/(?P<addr>[^?#]+)")


# ------------------------------------------------------------------ endpoints


def endpoint_host(endpoint: str) -> str:
    """Return the address part of ``proto/host:port`` without port or brackets.

    >>> endpoint_host("tls/[::1]:7447"), endpoint_host("tcp/10.0.0.2:7447")
    ('::1', '10.0.0.2')
    """
    m = _ENDPOINT_ADDR_RE.match(endpoint)
    if m is None:
        raise ValidationError("endpoint", f"expected '<protocol>/<host>:<port>', got {endpoint!r}")
    addr = m.group("addr")
    if addr.startswith("["):
        return addr[1:addr.index("]")] if "]" in addr else addr[1:]
    return addr.rsplit(":", 1)[0] if ":" in addr else addr


def is_loopback(endpoint: str) -> bool:
    """Whether ``endpoint`` stays on this machine (127.0.0.0/8, ``::1``, ``localhost``, unix).

    ``0.0.0.0`` and ``[::]`` (every interface) are not loopback.
    """
    m = _ENDPOINT_ADDR_RE.match(endpoint)
    if m is None:
        return False
    if m.group("proto") in LOCAL_PROTOCOLS:
        return True
    host = endpoint_host(endpoint)
    if host.lower() == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:  # a host name: only the resolver knows, so not loopback
        return False


def tls_endpoint(endpoint: str) -> str:
    """Return ``endpoint`` with ``tcp/`` replaced by ``tls/`` (a ``tls/`` one unchanged).

    >>> tls_endpoint("tcp/10.0.0.2:7447")
    'tls/10.0.0.2:7447'
    """
    if endpoint.startswith("tcp/"):
        return "tls/" + endpoint[4:]
    if endpoint.startswith("tls/"):
        return endpoint
    raise ValidationError("endpoint", f"a secured bus speaks TLS over TCP; expected a tcp/ or "
                                      f"tls/ endpoint, got {endpoint!r}")


# ------------------------------------------------------------------ TLS files


@dataclass(frozen=True)
class TlsFiles:
    """One host's TLS material (PEM files).

    Attributes
    ----------
    ca
        The rig's CA certificate: peers must present a certificate it signed.
    cert
        This host's certificate (common name = host name), presented when
        listening and when connecting.
    key
        This host's private key (keep it mode 0600, on this host only).
    check
        Check when built that the three files exist and are readable.
    """

    ca: str | Path
    cert: str | Path
    key: str | Path
    check: bool = field(default=True, compare=False)

    def __post_init__(self) -> None:
        for name in ("ca", "cert", "key"):
            value = getattr(self, name)
            if not isinstance(value, (str, Path)) or not str(value):
                raise ValidationError(f"tls.{name}", f"expected a path to a PEM file, got "
                                                     f"{value!r}; {HOW_TO_CONFIGURE}")
            path = Path(value).expanduser()
            if self.check and not path.is_file():
                raise ValidationError(f"tls.{name}", f"no file {str(path)!r}; make a rig's "
                                                     f"certificates with `lfh certs RIG --out "
                                                     f"DIR`")
            object.__setattr__(self, name, path)

    @classmethod
    def for_host(cls, ca: str | Path, certs: str | Path, host: str,
                 check: bool = True) -> TlsFiles:
        """Return the files of ``host`` in folder ``certs``: ``<host>.pem`` and ``<host>.key``."""
        _check_host(host)
        return cls(ca, Path(certs) / f"{host}.pem", Path(certs) / f"{host}.key", check)


def tls_section(files: TlsFiles) -> dict[str, Any]:
    """Return Zenoh's ``transport/link/tls`` section for mutual TLS with ``files``.

    The same certificate is presented when listening and when connecting;
    ``enable_mtls`` makes a listener demand a client certificate signed by
    the CA, and a connecting session checks that the listener's certificate
    names the address it dialled (its subject alternative name).
    """
    return {
        "root_ca_certificate": str(files.ca),
        "listen_certificate": str(files.cert),
        "listen_private_key": str(files.key),
        "connect_certificate": str(files.cert),
        "connect_private_key": str(files.key),
        "enable_mtls": True,
        "verify_name_on_connect": True,
    }


# ------------------------------------------------------------------ access control


def _check_host(host: str) -> str:
    if not isinstance(host, str) or NAME_RE.fullmatch(host) is None:
        raise ValidationError("host", f"expected a host name of letters, digits, '_' or '-', "
                                      f"got {host!r}")
    return host


def host_publications(robot: str, host: str, nodes: Sequence[str]) -> tuple[str, ...]:
    """Key expressions ``host`` may publish: its nodes' keys and their ``status/<node>``.

    Parameters
    ----------
    robot
        Robot id (``lfh/<robot>/...``).
    host
        Host name (only used in error messages).
    nodes
        The rig nodes that run on the host (names of :data:`NODE_PUBLISHES`).

    Raises
    ------
    ValidationError
        If a node is not one :data:`NODE_PUBLISHES` knows.
    """
    prefix = Keys(robot).prefix
    out: list[str] = []
    for node in nodes:
        if node not in NODE_PUBLISHES:
            raise ValidationError(f"hosts.{host}.nodes", f"unknown node {node!r}; the access "
                                                         f"policy knows {sorted(NODE_PUBLISHES)}")
        suffixes, status = NODE_PUBLISHES[node]
        for s in (*suffixes, *(f"status/{n.format(host=host)}" for n in status)):
            key = f"{prefix}/{s}"
            if key not in out:
                out.append(key)
    return tuple(out)


def host_recording(robot: str, hosts: Mapping[str, Sequence[str]], host: str) -> tuple[str, ...]:
    """Key expressions a recorder on ``host`` records (``[record] scope = "host"``).

    Every key of the robot (a family as one expression, ``lfh/<robot>/image/*``)
    except those that only other hosts' nodes publish (:data:`NODE_PUBLISHES`):
    those hosts' recorders record them, and nothing pulls their streams across
    the link for this one. Keys no node of the rig publishes (``gains`` from a
    tool, ``replay``, the recorder's own ``clock_offsets``) and the ``status``
    family (every host's nodes, 1 Hz each) stay in every host's recording.

    Examples
    --------
    >>> hosts = {"operator": ("stylus", "record"), "drone": ("mavlink", "sdf", "record")}
    >>> [k.split("/", 2)[2] for k in host_recording("r1", hosts, "drone")]
    ['state', 'constraints', 'gains', 'replay', 'clock_offsets', 'image/*', 'pose/*', 'status/*']
    """
    hosts = _check_hosts(hosts)
    if host not in hosts:
        raise ValidationError("host", f"expected one of the hosts {sorted(hosts)}, got {host!r}")
    keys = Keys(robot)
    prefix = keys.prefix + "/"
    mine = {k[len(prefix):] for k in host_publications(robot, host, hosts[host])}
    theirs = {k[len(prefix):] for h, nodes in hosts.items() if h != host
              for k in host_publications(robot, h, nodes)}
    out = []
    for spec in keys.specs():
        suffix = spec.key[len(prefix):]
        if spec.name in FAMILIES:
            suffix = f"{spec.name}/*"
        if spec.name == "status" or suffix in mine or suffix not in theirs:
            out.append(prefix + suffix)
    return tuple(out)


def _check_hosts(hosts: Mapping[str, Sequence[str]]) -> dict[str, tuple[str, ...]]:
    if not isinstance(hosts, Mapping) or not hosts:
        raise ValidationError("hosts", f"expected host -> node names, e.g. "
                                       f"{{'operator': ['touch', 'record']}}, got {hosts!r}")
    out = {}
    for host, nodes in hosts.items():
        _check_host(host)
        if isinstance(nodes, str) or not all(isinstance(n, str) for n in nodes):
            raise ValidationError(f"hosts.{host}.nodes", f"expected a list of node names, got "
                                                         f"{nodes!r}")
        out[host] = tuple(nodes)
    return out


def access_control(robot: str, hosts: Mapping[str, Sequence[str]],
                   router: str | None = None, local: str | None = None) -> dict[str, Any]:
    """Return Zenoh's ``access_control`` section for a rig's hosts (default deny).

    A session whose peer presents a certificate with common name ``H`` (a
    key of ``hosts``) may, on that link: publish (``put``/``delete``) the
    keys of :func:`host_publications`; declare subscribers to, and be sent
    publications of, every key of the robot. Nothing else passes, in
    either direction: a link without a certificate name in ``hosts``
    carries nothing of the robot's, and publications on other keys from
    a known host are dropped where they enter.

    Parameters
    ----------
    robot
        Robot id.
    hosts
        Host name -> the rig nodes that run there.
    router
        The host that runs the Zenoh router, if any (a key of ``hosts``).
        A router forwards what others publish, so on a link to it a
        session sees every key arrive from the router's certificate: the
        router host may publish every key of the robot (the router
        itself enforces the policy on what enters it).
    local
        The host this session runs on, if known (a key of ``hosts``). Its
        own certificate on the other end of a link is its own host (a
        host's router forwarding the rig's traffic to the host's nodes,
        or a node of the same host), trusted like the router: what the
        host's sessions publish is checked where it leaves the host, by
        the session it connects to. So is a link over a Unix socket
        (:data:`LOCAL_PROTOCOLS`: a node and its host's router, which
        ``lfh up`` links through a socket in a folder only the rig's user
        may open); without ``local`` such a link carries nothing.
    """
    hosts = _check_hosts(hosts)
    if router is not None and router not in hosts:
        raise ValidationError("router", f"expected one of the hosts {sorted(hosts)}, got "
                                        f"{router!r}")
    if local is not None and local not in hosts:
        raise ValidationError("host", f"this host {local!r} is not one of the rig's hosts "
                                      f"{sorted(hosts)}; give it a [hosts.{local}] table or "
                                      f"use that host's certificate")
    everything = Keys(robot).all
    rules: list[dict[str, Any]] = [
        {"id": "subscribe", "messages": ["declare_subscriber"], "flows": ["ingress", "egress"],
         "permission": "allow", "key_exprs": [everything]},
        {"id": "deliver", "messages": ["put", "delete"], "flows": ["egress"],
         "permission": "allow", "key_exprs": [everything]},
        # the hosts' clock queries (lfh status's offsets; a wall-clock stamp, no command)
        {"id": "clock", "messages": ["declare_queryable", "query", "reply"],
         "flows": ["ingress", "egress"], "permission": "allow",
         "key_exprs": [f"{Keys(robot).prefix}/clock/*"]},
    ]
    subjects: list[dict[str, Any]] = []
    policies: list[dict[str, Any]] = []
    for host, nodes in hosts.items():
        trusted = host in (router, local)
        keys = (everything,) if trusted else host_publications(robot, host, nodes)
        rule_ids = ["subscribe", "deliver", "clock"]
        if keys:
            rules.append({"id": f"publish-{host}", "messages": ["put", "delete"],
                          "flows": ["ingress"], "permission": "allow", "key_exprs": list(keys)})
            rule_ids.append(f"publish-{host}")
        subjects.append({"id": f"host-{host}", "cert_common_names": [host]})
        policies.append({"id": f"policy-{host}", "rules": rule_ids,
                         "subjects": [f"host-{host}"]})
    if local is not None:   # this host's own processes, through a socket file
        rules.append({"id": "publish-local-socket", "messages": ["put", "delete"],
                      "flows": ["ingress"], "permission": "allow", "key_exprs": [everything]})
        subjects.append({"id": "local-socket", "link_protocols": list(LOCAL_PROTOCOLS)})
        policies.append({"id": "policy-local-socket",
                         "rules": ["subscribe", "deliver", "clock", "publish-local-socket"],
                         "subjects": ["local-socket"]})
    return {"enabled": True, "default_permission": "deny", "rules": rules,
            "subjects": subjects, "policies": policies}


@dataclass(frozen=True)
class BusSecurity:
    """Mutual TLS and the access policy of one host's bus sessions.

    Attributes
    ----------
    tls
        This host's TLS files.
    robot
        Robot id the policy covers.
    hosts
        Every host of the rig -> the nodes that run there (the same map on
        every host: each session enforces the whole policy on its links).
    router
        The host that runs the Zenoh router (see :func:`access_control`).
    host
        The host these sessions run on (see ``local`` in
        :func:`access_control`); by default the common name of
        ``tls.cert``.
    """

    tls: TlsFiles
    robot: str
    hosts: Mapping[str, Sequence[str]]
    router: str | None = None
    host: str | None = None

    def __post_init__(self) -> None:
        if not isinstance(self.tls, TlsFiles):
            raise ValidationError("tls", f"expected TlsFiles, got {self.tls!r}")
        Keys(self.robot)
        hosts = _check_hosts(self.hosts)
        host = self.host
        if host is None and Path(self.tls.cert).is_file():
            host = certificate_host(self.tls.cert)
        access_control(self.robot, hosts, self.router, host)  # raises on a bad node or host
        object.__setattr__(self, "hosts", hosts)
        object.__setattr__(self, "host", host)

    def zenoh_sections(self) -> dict[str, Any]:
        """Return ``{config path: value}`` for ``zenoh.Config.insert_json5``."""
        return {"transport/link/tls": tls_section(self.tls),
                "access_control": access_control(self.robot, self.hosts, self.router,
                                                 self.host)}


def certificate_host(cert: str | Path) -> str:
    """Return the common name of the certificate in PEM file ``cert`` (the host it names)."""
    from cryptography import x509
    from cryptography.x509.oid import NameOID

    try:
        names = x509.load_pem_x509_certificate(Path(cert).read_bytes()).subject \
            .get_attributes_for_oid(NameOID.COMMON_NAME)
    except (OSError, ValueError) as exc:
        raise ValidationError("tls.cert", f"{str(cert)!r} is not a PEM certificate ({exc}); "
                              f"make the rig's with `lfh certs RIG --out DIR`") from None
    if not names:
        raise ValidationError("tls.cert", f"{str(cert)!r} has no common name; the access "
                                          f"policy names hosts by it")
    return str(names[0].value)


def parse_acl_flags(values: Sequence[str]) -> dict[str, tuple[str, ...]]:
    """Return host -> nodes from ``--acl HOST=NODE,NODE`` values.

    >>> parse_acl_flags(["operator=touch,record", "drone=tello"])
    {'operator': ('touch', 'record'), 'drone': ('tello',)}
    """
    out: dict[str, tuple[str, ...]] = {}
    for v in values:
        host, sep, nodes = str(v).partition("=")
        if not sep or not host or host in out:
            raise ValidationError("--acl", f"expected HOST=NODE,NODE once per host, e.g. "
                                           f"operator=touch,record; got {v!r}")
        out[_check_host(host)] = tuple(n for n in nodes.split(",") if n)
    return out


# ------------------------------------------------------------------ certificates


def _write_private(path: Path, data: bytes) -> None:
    """Write ``data`` to ``path`` readable by its owner only (mode 0600, also when replacing)."""
    tmp = path.with_name(f".{path.name}.tmp")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    try:
        os.fchmod(fd, 0o600)
        os.write(fd, data)
    finally:
        os.close(fd)
    os.replace(tmp, path)


def _san(address: str) -> Any:
    from cryptography import x509

    try:
        return x509.IPAddress(ipaddress.ip_address(address))
    except ValueError:
        return x509.DNSName(address)


def write_rig_certs(hosts: Mapping[str, str], out: str | Path, *, force: bool = False,
                    days: int = 365, ca_name: str = "lfh rig CA") -> dict[str, Path]:
    """Make a CA and a certificate and key per host, for a lab without a PKI.

    Writes ``ca.pem`` and ``ca.key`` and, per host, ``<host>.pem`` (common
    name = the host name, subject alternative name = the address of its
    endpoint, for server and client authentication) and ``<host>.key``.
    Keys are ECDSA P-256, PEM (PKCS#8), mode 0600.

    Parameters
    ----------
    hosts
        Host name -> its endpoint (``tcp/10.0.0.2:7447``) or bare address.
    out
        Folder to write into (created if missing).
    force
        Replace existing files; without it nothing is written when any exists.
    days
        Validity of every certificate, from now.
    ca_name
        Common name of the CA.

    Returns
    -------
    dict
        File role (``"ca"``, ``"ca_key"``, ``"<host>"``, ``"<host>_key"``) -> path.

    Raises
    ------
    ValidationError
        On a bad host name or endpoint, a bad ``days``, or files that exist
        without ``force``.
    """
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes, serialization
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

    if isinstance(days, bool) or not isinstance(days, int) or days < 1:
        raise ValidationError("days", f"expected a whole number of days >= 1, got {days!r}")
    if not hosts:
        raise ValidationError("hosts", "the rig names no hosts; add [hosts.NAME] tables with "
                                       "an endpoint each")
    addresses = {}
    for host, endpoint in hosts.items():
        _check_host(host)
        if host == "ca":
            raise ValidationError("host", "'ca' names the CA's files; rename the host")
        addr = endpoint_host(endpoint) if "/" in str(endpoint) else str(endpoint)
        addresses[host] = addr.rsplit(":", 1)[0] if addr.count(":") == 1 else addr
    out = Path(out)
    files = {"ca": out / "ca.pem", "ca_key": out / "ca.key"}
    for host in hosts:
        files[host] = out / f"{host}.pem"
        files[f"{host}_key"] = out / f"{host}.key"
    existing = [str(p) for p in files.values() if p.exists()]
    if existing and not force:
        raise ValidationError("out", f"{', '.join(existing)} exist; pass --force to replace "
                                     f"them (certificates signed by the old CA stop working)")
    out.mkdir(parents=True, exist_ok=True)

    now = _dt.datetime.now(_dt.timezone.utc) - _dt.timedelta(minutes=5)
    until = now + _dt.timedelta(days=days)
    pem = serialization.Encoding.PEM

    def private_pem(key: Any) -> bytes:
        return key.private_bytes(pem, serialization.PrivateFormat.PKCS8,
                                 serialization.NoEncryption())

    ca_key = ec.generate_private_key(ec.SECP256R1())
    ca_subject = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, ca_name)])
    ca_ski = x509.SubjectKeyIdentifier.from_public_key(ca_key.public_key())
    ca_cert = (
        x509.CertificateBuilder().subject_name(ca_subject).issuer_name(ca_subject)
        .public_key(ca_key.public_key()).serial_number(x509.random_serial_number())
        .not_valid_before(now).not_valid_after(until)
        .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
        .add_extension(x509.KeyUsage(digital_signature=False, content_commitment=False,
                                     key_encipherment=False, data_encipherment=False,
                                     key_agreement=False, key_cert_sign=True, crl_sign=True,
                                     encipher_only=False, decipher_only=False), critical=True)
        .add_extension(ca_ski, critical=False)
        .sign(ca_key, hashes.SHA256())
    )
    _write_private(files["ca_key"], private_pem(ca_key))
    files["ca"].write_bytes(ca_cert.public_bytes(pem))
    for host, addr in addresses.items():
        key = ec.generate_private_key(ec.SECP256R1())
        cert = (
            x509.CertificateBuilder()
            .subject_name(x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, host)]))
            .issuer_name(ca_subject).public_key(key.public_key())
            .serial_number(x509.random_serial_number())
            .not_valid_before(now).not_valid_after(until)
            .add_extension(x509.SubjectAlternativeName([_san(addr)]), critical=False)
            .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
            .add_extension(x509.KeyUsage(digital_signature=True, content_commitment=False,
                                         key_encipherment=False, data_encipherment=False,
                                         key_agreement=False, key_cert_sign=False,
                                         crl_sign=False, encipher_only=False,
                                         decipher_only=False), critical=True)
            .add_extension(x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH,
                                                  ExtendedKeyUsageOID.CLIENT_AUTH]),
                           critical=False)
            .add_extension(x509.SubjectKeyIdentifier.from_public_key(key.public_key()),
                           critical=False)
            .add_extension(x509.AuthorityKeyIdentifier.from_issuer_subject_key_identifier(
                ca_ski), critical=False)
            .sign(ca_key, hashes.SHA256())
        )
        _write_private(files[f"{host}_key"], private_pem(key))
        files[host].write_bytes(cert.public_bytes(pem))
    return files


def markdown_table() -> str:
    """Return the node -> publishable keys table as Markdown (the one in docs/rig.md)."""
    lines = ["| node | may publish (under `lfh/<robot>/`) | and its status |", "|---|---|---|"]
    for node, (keys, status) in NODE_PUBLISHES.items():
        granted = ", ".join(f"`{k}`" for k in keys) or "—"
        names = ", ".join(f"`status/{s.replace('{host}', '<host>')}`" for s in status)
        lines.append(f"| `{node}` | {granted} | {names} |")
    return "\n".join(lines) + "\n"
