"""``lfh certs RIG --out DIR``: a CA and a certificate per host, for a rig's mutual TLS.

For a lab without a PKI: reads the hosts of a rig file (``[hosts.NAME]``
tables with an ``endpoint`` each) and writes, into ``DIR``:

- ``ca.pem`` / ``ca.key`` -- the rig's certificate authority;
- ``<host>.pem`` / ``<host>.key`` per host -- common name = the host name
  (the access policy names hosts by it), subject alternative name = the
  address of the host's endpoint (what a connecting session checks).

Keys are written mode 0600. Existing files are kept unless ``--force``.
Point the rig's ``[security]`` table at the folder (``ca = "DIR/ca.pem"``,
``certs = "DIR"``), copy ``ca.pem`` and each host's own pair to that host,
and keep ``ca.key`` off the rig (it signs new hosts). See docs/rig.md,
"Security and threat model".
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path
from typing import Any


def register(sub) -> None:
    """Add the ``certs`` parser."""
    p = sub.add_parser("certs", help="make a rig's CA and per-host TLS certificates",
                       description=__doc__.splitlines()[0])
    p.add_argument("rig", help="rig file with [hosts.NAME] tables (endpoint = ...)")
    p.add_argument("--out", required=True, metavar="DIR", help="folder to write the files to")
    p.add_argument("--force", action="store_true", help="replace existing files")
    p.add_argument("--days", type=int, default=365, help="validity in days (365)")
    p.set_defaults(func=run)


def host_endpoints(doc: dict[str, Any], source: str | None = None) -> dict[str, str]:
    """Return host name -> endpoint from a rig document's ``[hosts.NAME]`` tables.

    Raises
    ------
    ValidationError
        If the rig has no hosts or a host has no valid ``endpoint``.
    """
    from bridge.config import _endpoint
    from lfh_casadi.errors import ValidationError

    hosts = doc.get("hosts")
    if not isinstance(hosts, dict) or not hosts:
        raise ValidationError("hosts", "the rig names no hosts; add a [hosts.NAME] table with "
                                       "endpoint = \"tcp/ADDRESS:PORT\" per machine", source)
    out = {}
    for name, table in hosts.items():
        if not isinstance(table, dict) or "endpoint" not in table:
            raise ValidationError(f"hosts.{name}.endpoint", "missing; give the address the "
                                                            "host is reached at, e.g. "
                                                            "\"tcp/10.0.0.2:7447\"", source)
        try:
            out[name] = _endpoint(f"hosts.{name}.endpoint", table["endpoint"])
        except ValidationError as exc:
            raise ValidationError(exc.field, str(exc).split(": ", 1)[-1], source) from None
    return out


def run(args: argparse.Namespace) -> int:
    """Write the CA and the hosts' certificates; print what was written."""
    from bridge.security import write_rig_certs
    from lfh_casadi.session.files import read_toml

    path = Path(args.rig)
    hosts = host_endpoints(read_toml(path, "rig", "rig file"), str(path))
    files = write_rig_certs(hosts, args.out, force=args.force, days=args.days)
    for role, file in files.items():
        print(f"{role:>16}  {file}")
    rel = Path(os.path.relpath(Path(args.out).resolve(), path.resolve().parent)).as_posix()
    print(f"rig file: [security] ca = \"{rel}/ca.pem\", certs = \"{rel}\"; "
          f"keep {files['ca_key']} off the rig's hosts")
    return 0
