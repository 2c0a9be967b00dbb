"""``lfh record``: record every ``lfh/<robot>/**`` message into a rosbag2 folder (MCAP).

``lfh record --recover DIR`` rebuilds the MCAP summary, footer and
``metadata.yaml`` of a recording cut by a kill, so rosbags, ``mcap`` and
``ros2 bag`` open it (:func:`bridge.recording.recover`).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path


def register(sub) -> None:
    """Add the ``record`` parser."""
    p = sub.add_parser("record", help="record the bus into a rosbag2 folder (MCAP)",
                       description=__doc__.splitlines()[0] + " Opens in Foxglove and "
                       "ros2 bag; lfh fit reads it, even if the recorder was killed; "
                       "--recover DIR makes a killed recorder's folder whole for any reader.")
    add_arguments(p)


def add_arguments(p) -> None:
    """Add the arguments of ``lfh record``."""
    from bridge.config import add_bus_arguments
    from bridge.recording.writer import COMPRESSIONS, DEFAULT_COMPRESSION
    from lfh_casadi.cli.run import add_node_arguments

    p.add_argument("out", nargs="?", type=Path,
                   help="rosbag2 folder to create (default: the rig's [record] out)")
    p.add_argument("--flush", type=float, metavar="S",
                   help="close the open MCAP chunk once it is this old [s] (default 0.1)")
    p.add_argument("--compression", choices=COMPRESSIONS,
                   help=f"chunk compression (default: the rig's [record] compression, "
                        f"{DEFAULT_COMPRESSION})")
    p.add_argument("--recover", type=Path, metavar="DIR",
                   help="do not record: rebuild the summary, footer and metadata.yaml of the "
                        "recording DIR cut by a kill (the cut file is kept as <name>.mcap.cut); "
                        "a clean recording is left as it is")
    p.add_argument("--host", metavar="NAME",
                   help="on a rig with [hosts]: record as this host's recorder (with [record] "
                        "scope = \"host\", not the keys only other hosts publish)")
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

    if args.recover is not None:
        return recover(args)
    rig = load_rig_args(args)
    settings = rig.record
    if args.flush is not None:
        settings = dataclasses.replace(settings, flush_s=args.flush)
    if args.compression is not None:
        settings = dataclasses.replace(settings, compression=args.compression)
    out = args.out or settings.path_for(rig.robot)
    from lfh_casadi.cli.status import status_name

    host = args.host if rig.hosts else None
    node = Recorder(rig.keys, out, settings, settings_from_args(args),
                    subscribe=rig.recorded_keys(host), name=status_name("record", host))
    code = serve(node, args.seconds)
    print(f"lfh record: {node.written} messages in {node.path}", file=sys.stderr)
    return code


def recover(args: argparse.Namespace) -> int:
    """Run ``lfh record --recover DIR`` (0: recovered or nothing to do)."""
    from bridge.recording.recover import recover as rebuild

    if args.out is not None:
        print(f"lfh record: --recover DIR takes no output folder (got {args.out}); "
              "the recording is rebuilt in place", file=sys.stderr)
        return 2
    report = rebuild(args.recover, args.compression)
    print(f"lfh record: {report.summary()}", file=sys.stderr)
    return 0


def main(argv: list[str] | None = None) -> int:
    """``python -m lfh_casadi.cli.record ...`` (what ``lfh up`` starts)."""
    from lfh_casadi.cli.run import standalone

    return standalone("lfh record", add_arguments, argv)


if __name__ == "__main__":
    sys.exit(main())
