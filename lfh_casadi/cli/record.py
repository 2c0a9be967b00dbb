"""``lfh record``: record every ``lfh/<robot>/**`` message into a rosbag2 folder (MCAP)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path


def register(sub) -> None:
    """Add the ``record`` parser."""
    p = sub.add_parser("record", help="record the bus into a rosbag2 folder (MCAP)",
                       description=__doc__.splitlines()[0] + " Opens in Foxglove and "
                       "ros2 bag; lfh fit reads it, even if the recorder was killed.")
    add_arguments(p)


def add_arguments(p) -> None:
    """Add the arguments of ``lfh record``."""
    from bridge.config import add_bus_arguments
    from lfh_casadi.cli.run import add_node_arguments

    p.add_argument("out", nargs="?", type=Path,
                   help="rosbag2 folder to create (default: the rig's [record] out)")
    p.add_argument("--flush", type=float, metavar="S",
                   help="close the open MCAP chunk once it is this old [s] (default 0.1)")
    add_node_arguments(p)
    add_bus_arguments(p)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """Run ``lfh record``."""
    import dataclasses

    from bridge.config import settings_from_args
    from bridge.nodes.recorder import Recorder
    from bridge.nodes.serve import serve
    from lfh_casadi.cli.run import load_rig_args

    rig = load_rig_args(args)
    settings = rig.record
    if args.flush is not None:
        settings = dataclasses.replace(settings, flush_s=args.flush)
    out = args.out or settings.path_for(rig.robot)
    node = Recorder(rig.keys, out, settings, settings_from_args(args))
    code = serve(node, args.seconds)
    print(f"lfh record: {node.written} messages in {node.path}", file=sys.stderr)
    return code


def main(argv: list[str] | None = None) -> int:
    """``python -m lfh_casadi.cli.record ...`` (what ``lfh up`` starts)."""
    from lfh_casadi.cli.run import standalone

    return standalone("lfh record", add_arguments, argv)


if __name__ == "__main__":
    sys.exit(main())
