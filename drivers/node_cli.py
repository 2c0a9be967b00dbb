"""The command line shared by the driver nodes (``lfh run <driver>``).

Each driver's ``build_parser`` starts from :func:`driver_parser` (``--robot``),
adds its own flags, and ends with :func:`finish_parser` (``--seconds``,
``-v/--verbose`` and the bus flags of :func:`bridge.config.add_bus_arguments`).
Its ``main`` hands the parsed flags to :func:`run_driver`, which sets up
logging, builds the node and serves it until Ctrl-C / SIGTERM.

Exit codes: 0 on a clean stop (see :func:`bridge.nodes.serve.serve`), 2 when
building or serving the node raises one of the driver's startup errors.
"""

from __future__ import annotations

import argparse
import logging
import sys
from collections.abc import Callable
from typing import Any

from bridge.config import BusSettings

LOG_FORMAT = "%(asctime)s %(name)s %(levelname)s %(message)s"
"""The log line format of every driver node."""

Reporter = Callable[[Exception], None]
"""Tells the user about a startup error (before the exit code 2)."""


def driver_parser(prog: str, doc: str | None, robot_default: str) -> argparse.ArgumentParser:
    """Start a driver's parser with ``--robot``; end it with :func:`finish_parser`.

    Parameters
    ----------
    prog
        The command as typed, e.g. ``"lfh run tello"``.
    doc
        The driver module's docstring; its first line is the description.
    robot_default
        The robot id used without ``--robot``.
    """
    p = argparse.ArgumentParser(prog=prog,
                                description=doc.splitlines()[0] if doc else None)
    p.add_argument("--robot", default=robot_default,
                   help=f"robot id (default {robot_default})")
    return p


def add_run_arguments(p: argparse.ArgumentParser) -> None:
    """Add ``--seconds`` and ``-v/--verbose``."""
    p.add_argument("--seconds", type=float, default=0.0,
                   help="stop after this many seconds (default: until Ctrl-C)")
    p.add_argument("-v", "--verbose", action="store_true", help="debug logging")


def finish_parser(p: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """Add ``--seconds``, ``-v/--verbose`` and the bus flags; return ``p``."""
    from bridge.config import add_bus_arguments

    add_run_arguments(p)
    add_bus_arguments(p)
    return p


def host_port(text: str) -> tuple[str, int]:
    """Parse ``"HOST:PORT"`` into ``(host, port)``, port 0..65535 (0: any; argparse type)."""
    return _host_port(text, 0)


def server_address(text: str) -> tuple[str, int]:
    """Parse a server's ``"HOST:PORT"`` into ``(host, port)``, port 1..65535 (argparse type)."""
    return _host_port(text, 1)


def _host_port(text: str, lowest: int) -> tuple[str, int]:
    host, sep, port = text.rpartition(":")
    if not sep or not host or not port.isdigit() or not lowest <= int(port) <= 65535:
        raise argparse.ArgumentTypeError(f"expected HOST:PORT (port {lowest}..65535) such as "
                                         f"127.0.0.1:8889, got {text!r}")
    return host, int(port)


def to_stderr(prog: str) -> Reporter:
    """Return a reporter printing ``"<prog>: <error>"`` to stderr."""
    def report(exc: Exception) -> None:
        print(f"{prog}: {exc}", file=sys.stderr, flush=True)

    return report


def run_driver(args: argparse.Namespace,
               build_node: Callable[[argparse.Namespace, BusSettings], Any],
               errors: tuple[type[Exception], ...], report: Reporter) -> int:
    """Set up logging, build the node and serve it; the process exit code.

    Parameters
    ----------
    args
        Flags parsed by a :func:`driver_parser` / :func:`finish_parser` parser.
    build_node
        ``(args, bus_settings) -> node``: the driver's node, not started.
    errors
        The driver's startup errors: raised while building or serving, they
        are passed to ``report`` and give the exit code 2.
    report
        How such an error is shown, e.g. :func:`to_stderr` or a logger call.

    Returns
    -------
    int
        0 on a clean stop, 2 on one of ``errors``.
    """
    from bridge.config import settings_from_args
    from bridge.nodes.serve import serve

    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.INFO,
                        format=LOG_FORMAT)
    try:
        node = build_node(args, settings_from_args(args))
        return serve(node, args.seconds)
    except errors as exc:
        report(exc)
        return 2
