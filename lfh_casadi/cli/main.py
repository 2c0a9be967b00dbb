"""The ``lfh`` command line: one sub-command per stage of the method.

Sub-commands live in their own modules; each exposes
``register(subparsers) -> None`` that adds its parser and sets
``func=callable(args) -> int``.  The table below is the one place they are
listed; a module whose optional dependencies are missing still shows up in
``lfh --help`` and explains which extra to install when run.
"""

from __future__ import annotations

import argparse
import importlib
import sys

from lfh_casadi.cli.common import run_parsed

#: sub-command name -> module that registers it
COMMANDS: dict[str, str] = {
    "fit": "lfh_casadi.cli.fit",
    "eval": "lfh_casadi.cli.eval",
    "demo": "lfh_casadi.cli.demo",
    "codegen": "lfh_casadi.cli.codegen",
    "annotate": "lfh_casadi.cli.annotate",
    "run": "lfh_casadi.cli.run",
    "record": "lfh_casadi.cli.record",
    "up": "lfh_casadi.cli.up",
    "status": "lfh_casadi.cli.status",
    "study": "lfh_casadi.cli.study",
    "certs": "lfh_casadi.cli.certs",
}


def build_parser() -> argparse.ArgumentParser:
    """Return the ``lfh`` argument parser with every sub-command registered."""
    parser = argparse.ArgumentParser(prog="lfh", description=__doc__.splitlines()[0])
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, module in COMMANDS.items():
        try:
            importlib.import_module(module).register(sub)
        except ImportError as exc:  # optional dependency missing
            p = sub.add_parser(name, help=f"(unavailable: {exc})")
            p.set_defaults(func=lambda _a, exc=exc, name=name: _missing(name, exc))
    return parser


def _missing(name: str, exc: ImportError) -> int:
    print(f"lfh {name}: a dependency is missing ({exc}); "
          f"install the project's extras, e.g. pip install -e '.[bus]'", file=sys.stderr)
    return 2


def main(argv: list[str] | None = None) -> int:
    """Entry point of the ``lfh`` console script."""
    argv = sys.argv[1:] if argv is None else list(argv)
    head = 1 if argv[:1] in (["-v"], ["--verbose"]) else 0
    if argv[head:head + 1] == ["run"]:  # a driver parses its own arguments (lfh run tello -h)
        from lfh_casadi.cli.run import dispatch_driver

        code = dispatch_driver(argv[head + 1:head + 2] + argv[:head] + argv[head + 2:])
        if code is not None:
            return code
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    return run_parsed(f"lfh {args.command}", args)


if __name__ == "__main__":
    sys.exit(main())
