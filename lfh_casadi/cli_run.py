"""``lfh run NODE``: run one bus node (haptic loop, simulator, scripted stylus).

Settings come from a rig file (``--rig``, default the bundled simulated rig
``lfh_casadi/data/sim-rig.toml``); the bus flags (``--listen``,
``--connect``, ...) say where the node listens and whom it connects to.
Ctrl-C (SIGINT) or SIGTERM stops the node cleanly.
"""

from __future__ import annotations

import argparse
import logging
import signal
import sys
import time
from pathlib import Path
from typing import Any

log = logging.getLogger(__name__)

#: nodes ``lfh run`` knows
NODES = ("haptic", "sim", "stylus")


def register(sub) -> None:
    """Add the ``run`` parser."""
    p = sub.add_parser("run", help="run one bus node (haptic, sim, stylus)",
                       description=__doc__.splitlines()[0])
    add_arguments(p)


def add_arguments(p: argparse.ArgumentParser) -> None:
    """The arguments of ``lfh run``."""
    from bridge.config import add_bus_arguments

    p.add_argument("node", choices=NODES, help="which node")
    add_node_arguments(p)
    p.add_argument("--gains", type=Path, metavar="FILE",
                   help="haptic: gains-*.toml to start from and hot-reload")
    add_bus_arguments(p)
    p.set_defaults(func=run)


def add_node_arguments(p: argparse.ArgumentParser) -> None:
    """``--rig``, ``--robot``, ``--seconds`` (shared by run and record)."""
    p.add_argument("--rig", type=Path, help="rig file (default: the bundled simulated rig)")
    p.add_argument("--robot", help="robot id (default: the rig's)")
    p.add_argument("--seconds", type=float, default=0.0,
                   help="stop after this many seconds (default: run until Ctrl-C)")


def load_rig_args(args: argparse.Namespace) -> Any:
    """The rig of ``--rig`` (or the bundled one) with ``--robot`` applied."""
    import dataclasses

    from bridge.nodes.rig import load_rig, sim_rig_path

    rig = load_rig(args.rig or sim_rig_path())
    if args.robot:
        from bridge.keys import Keys

        Keys(args.robot)
        rig = dataclasses.replace(rig, robot=args.robot)
    return rig


def build_node(name: str, rig: Any, bus: Any, gains_file: Path | None = None) -> Any:
    """The node object ``name`` of a rig."""
    import dataclasses

    if name == "haptic":
        from bridge.nodes.haptic import HapticLoop

        settings = rig.haptic
        gains = rig.gains
        if gains_file is not None:
            settings = dataclasses.replace(settings, gains_file=str(gains_file))
        return HapticLoop(rig.keys, gains, settings, bus)
    if name == "sim":
        from bridge.nodes.sim_node import SimNode, make_simulator

        return SimNode(rig.keys, make_simulator(rig.sim), rig.sim, bus)
    if name == "stylus":
        from bridge.nodes.sim_node import simulator_waypoints
        from bridge.nodes.stylus import StylusNode

        return StylusNode(rig.keys, simulator_waypoints(rig.sim), rig.stylus, bus)
    raise ValueError(name)


def serve(node: Any, seconds: float = 0.0) -> int:
    """Run a node until Ctrl-C / SIGTERM, ``seconds``, or its own end; print its last status."""
    def on_term(_sig: int, _frame: Any) -> None:
        raise KeyboardInterrupt

    old = signal.signal(signal.SIGTERM, on_term)
    t_end = time.monotonic() + seconds if seconds > 0 else float("inf")
    try:
        with node:
            print(f"lfh: {node.name} running on {node.keys.prefix}/ (Ctrl-C stops)",
                  file=sys.stderr, flush=True)
            try:
                while node.running and time.monotonic() < t_end:
                    node.wait(min(0.2, max(0.0, t_end - time.monotonic())))
            except KeyboardInterrupt:
                pass
            st = node.status()
    finally:
        signal.signal(signal.SIGTERM, old)
    faults = {k: v for k, v in st.counters.items() if v and not k.startswith("timing/")}
    print(f"lfh: {node.name} stopped; {st.message}; counters {faults}", file=sys.stderr,
          flush=True)
    return 0


def run(args: argparse.Namespace) -> int:
    """Run ``lfh run``."""
    from bridge.config import settings_from_args

    if args.node == "haptic":
        sys.setswitchinterval(2e-4)  # the cmd_vel callback waits less for the GIL
    rig = load_rig_args(args)
    node = build_node(args.node, rig, settings_from_args(args), args.gains)
    return serve(node, args.seconds)


def standalone(prog: str, add: Any, argv: list[str] | None = None) -> int:
    """Run one sub-command without importing the others (``lfh up`` children start faster)."""
    from .errors import LfhError

    parser = argparse.ArgumentParser(prog=prog, description=__doc__.splitlines()[0])
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    add(parser)
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.WARNING,
                        format="%(levelname)s %(name)s: %(message)s")
    try:
        return int(args.func(args) or 0)
    except LfhError as exc:
        print(f"{prog}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130


def main(argv: list[str] | None = None) -> int:
    """``python -m lfh_casadi.cli_run NODE ...`` (what ``lfh up`` starts)."""
    return standalone("lfh run", add_arguments, argv)


if __name__ == "__main__":
    sys.exit(main())
