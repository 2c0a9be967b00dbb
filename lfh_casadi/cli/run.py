"""``lfh run NAME``: run one bus node (a rig node or a drone driver).

Rig nodes (haptic loop, simulator, scripted stylus, live view, mocap state,
SDF constraints) take their settings from
a rig file (``--rig``, default the bundled simulated rig
``lfh_casadi/data/sim-rig.toml``). Drivers (``drivers.registry.DRIVERS``:
tello, mavlink, touch, ...) take their own arguments after the name: ``lfh
run tello --help``. The bus flags (``--listen``, ``--connect``, ...) say
where the node listens and whom it connects to. Ctrl-C (SIGINT) or SIGTERM
stops the node cleanly.
"""

from __future__ import annotations

import argparse
import logging
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

log = logging.getLogger(__name__)

#: nodes ``lfh run`` knows
NODES = ("haptic", "sim", "stylus", "foxglove", "mocap-state", "sdf", "fpv")


def register(sub) -> None:
    """Add the ``run`` parser."""
    p = sub.add_parser("run", help="run one bus node (haptic, sim, stylus, foxglove, "
                                   "mocap-state, sdf, fpv) or a drone driver (tello, mavlink, ...)",
                       description=__doc__.splitlines()[0])
    add_arguments(p)


def drivers_epilog() -> str:
    """Return the drivers ``lfh run`` starts, for ``lfh run --help``."""
    from drivers.registry import DRIVERS, EXTRAS

    lines = ["drivers (their own arguments follow the name; lfh run NAME --help):"]
    lines += [f"  {n:<10} extra [{EXTRAS.get(n, 'bus')}]" for n in DRIVERS]
    return "\n".join(lines)


def add_arguments(p: argparse.ArgumentParser) -> None:
    """Add the arguments of ``lfh run`` (the rig nodes' ones; drivers parse their own)."""
    from bridge.config import add_bus_arguments
    from drivers.registry import DRIVERS

    p.formatter_class = argparse.RawDescriptionHelpFormatter
    p.epilog = drivers_epilog()
    p.add_argument("node", choices=NODES + tuple(DRIVERS), metavar="NAME",
                   help=f"rig node ({', '.join(NODES)}) or driver ({', '.join(DRIVERS)})")
    add_node_arguments(p)
    p.add_argument("--gains", type=Path, metavar="FILE",
                   help="haptic, stylus: gains-*.toml to start from and hot-reload")
    p.add_argument("--loop", choices=("servo", "remote"),
                   help="stylus: the haptic loop in this process's C servo (servo) or in "
                        "lfh run haptic elsewhere (remote) (default: the rig's [stylus] loop)")
    add_foxglove_arguments(p)
    add_bus_arguments(p)
    p.set_defaults(func=run)


def dispatch_driver(argv: Sequence[str]) -> int | None:
    """Run the driver ``argv[0]`` with the rest of ``argv``; ``None`` if it names no driver.

    ``argv`` is what follows ``run``. ``None`` (a rig node, an option such as
    ``--help``, nothing) leaves the parsing to ``lfh run``'s own parser.

    Returns
    -------
    int or None
        The driver's exit code; 2 for an unknown name (the message lists
        every rig node and driver) or a missing optional dependency (the
        message names the extra to install); 130 on Ctrl-C before the driver
        took over the signals.
    """
    from drivers import registry
    from drivers.errors import MissingExtra
    from lfh_casadi.errors import LfhError

    if not argv or argv[0].startswith("-") or argv[0] in NODES:
        return None
    name, rest = argv[0], list(argv[1:])
    if name not in registry.DRIVERS:
        print(f"lfh run: error: unknown node or driver {name!r}; rig nodes: "
              f"{', '.join(NODES)}; drivers: "
              + ", ".join(f"{n} [{registry.EXTRAS.get(n, 'bus')}]" for n in registry.DRIVERS),
              file=sys.stderr)
        return 2
    try:
        return int(registry.run(name, rest) or 0)
    except ModuleNotFoundError as exc:  # a lazily imported dependency, at start
        missing = (exc.name or "").split(".")[0]
        if missing in ("drivers", "bridge", "lfh_casadi"):
            raise  # our own code, not an extra
        extra = "bus" if missing in ("zenoh", "rosbags") else registry.EXTRAS.get(name, "bus")
        print(f"lfh run {name}: error: {MissingExtra(missing or str(exc), extra)}",
              file=sys.stderr)
        return 2
    except LfhError as exc:  # MissingExtra at import, or an error the driver does not catch
        print(f"lfh run {name}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130


def add_node_arguments(p: argparse.ArgumentParser) -> None:
    """``--rig``, ``--robot``, ``--seconds`` (shared by run and record)."""
    p.add_argument("--rig", type=Path, help="rig file (default: the bundled simulated rig)")
    p.add_argument("--robot", help="robot id (default: the rig's)")
    p.add_argument("--seconds", type=float, default=0.0,
                   help="stop after this many seconds (default: run until Ctrl-C)")


def add_foxglove_arguments(p: argparse.ArgumentParser) -> None:
    """Add the live view's flags (``lfh run foxglove``; see ``docs/foxglove.md``)."""
    g = p.add_argument_group("foxglove (the live view; extra [viz])")
    g.add_argument("--host", help="address the WebSocket server binds (127.0.0.1)")
    g.add_argument("--port", type=int, help="WebSocket port (8765; 0: a free one)")
    g.add_argument("--rate-hz", type=float, help="display rate [Hz] (30)")
    g.add_argument("--scene-from", type=Path, metavar="RECORDING",
                   help="no live view: write the scene topics of a recording to --out and exit")
    g.add_argument("--out", type=Path, metavar="FILE.mcap", help="with --scene-from: the file")


def foxglove_node(rig: Any, bus: Any, args: argparse.Namespace | None = None) -> Any:
    """Return the live-view node of a rig, its simulated world drawn.

    With ``args.scene_from`` set, return the keyword arguments of
    :func:`bridge.nodes.foxglove_scene.write_scene_mcap` instead.
    """
    import dataclasses

    from bridge.nodes.foxglove_scene import (
        FoxgloveSettings,
        SceneObstacle,
        foxglove_module,
        obstacles_of_world,
    )
    from drivers.sim.world import GROUP_RGBA

    foxglove_module()  # fails here, naming the extra, when foxglove-sdk is missing
    over = {k: v for k, v in (("host", getattr(args, "host", None)),
                              ("port", getattr(args, "port", None)),
                              ("rate_hz", getattr(args, "rate_hz", None))) if v is not None}
    settings = dataclasses.replace(getattr(rig, "foxglove", FoxgloveSettings()), **over)
    if "sim" not in rig.nodes:
        obstacles: list[Any] = []
    elif rig.sim.simulator == "synthetic":
        from lfh_casadi.scripted.synthetic import make_world

        obstacles = obstacles_of_world(make_world(rig.sim.seed))
    else:
        from drivers.frames import matrix_to_quat_xyzw
        from drivers.sim.world import default_world

        world = default_world()
        obstacles = [SceneObstacle.from_shape(o.name, world.group_of(o), o.shape,
                                              o.pose.translation,
                                              matrix_to_quat_xyzw(o.pose.rotation))
                     for o in world.obstacles]
    kw = {"settings": settings, "obstacles": obstacles, "palette": GROUP_RGBA,
          "group_names": rig.gains.group_names}
    if args is not None and args.scene_from is not None:
        return kw
    from bridge.nodes.foxglove import FoxgloveNode

    return FoxgloveNode(rig.keys, bus=bus, **kw)


def run_foxglove(args: argparse.Namespace, rig: Any, bus: Any) -> int:
    """``lfh run foxglove``: the live view, or with ``--scene-from`` the recording converter."""
    from bridge.nodes.serve import serve
    from lfh_casadi.errors import ValidationError

    try:
        made = foxglove_node(rig, bus, args)
    except ModuleNotFoundError as exc:
        if exc.name != "foxglove":
            raise
        print(f"lfh run foxglove: error: {exc}", file=sys.stderr)
        return 2
    if args.scene_from is None:
        return serve(made, args.seconds)
    from bridge.nodes.foxglove_scene import write_scene_mcap

    if args.out is None:
        raise ValidationError("out", "--scene-from needs --out FILE.mcap (a new file)")
    info = write_scene_mcap(args.scene_from, args.out, rig.keys if args.robot else None, **made)
    print(f"lfh run foxglove: {info['frames']} frames, {info['messages_written']} messages "
          f"in {args.out}", file=sys.stderr)
    return 0


def load_rig_args(args: argparse.Namespace) -> Any:
    """Return the rig of ``--rig`` (or the bundled one) with ``--robot`` applied."""
    import dataclasses

    from lfh_casadi.cli.rig import load_rig, sim_rig_path

    rig = load_rig(args.rig or sim_rig_path())
    if args.robot:
        from bridge.keys import Keys

        Keys(args.robot)
        rig = dataclasses.replace(rig, robot=args.robot)
    return rig


def build_node(name: str, rig: Any, bus: Any, gains_file: Path | None = None) -> Any:
    """Return the node object ``name`` of a rig."""
    import dataclasses

    if name == "haptic":
        from bridge.nodes.haptic import HapticLoop

        settings = rig.haptic
        gains = rig.gains
        if gains_file is not None:
            settings = dataclasses.replace(settings, gains_file=str(gains_file))
        return HapticLoop(rig.keys, gains, settings, bus)
    if name == "sim":
        from drivers.sim.node import SimNode, make_simulator

        return SimNode(rig.keys, make_simulator(rig.sim), rig.sim, bus)
    if name == "stylus":
        from bridge.nodes.stylus import StylusNode
        from drivers.devices.servo_device import TimedServo
        from drivers.sim.node import simulator_waypoints

        settings = rig.haptic
        if gains_file is not None:
            settings = dataclasses.replace(settings, gains_file=str(gains_file))
        return StylusNode(rig.keys, simulator_waypoints(rig.sim), rig.stylus, bus,
                          haptic=settings, gains=rig.gains, runner=TimedServo)
    if name == "foxglove":
        return foxglove_node(rig, bus)
    if name == "mocap-state":
        from bridge.nodes.mocap_state import MocapStateNode

        return MocapStateNode(rig.keys, rig.mocap_state, bus)
    if name == "sdf":
        from bridge.nodes.sdf_constraints import SdfConstraintNode, load_world

        world = load_world(rig.world_path, rig.gains.group_names)
        return SdfConstraintNode(rig.keys, world, rig.sdf, bus)
    if name == "fpv":
        from bridge.nodes.fpv_constraints import FpvConstraintNode

        return FpvConstraintNode(rig.keys, rig.fpv, rig.gains.group_names, bus)
    raise ValueError(name)


def run(args: argparse.Namespace) -> int:
    """Run ``lfh run``."""
    from bridge.config import settings_from_args
    from bridge.nodes.serve import serve
    from lfh_casadi.errors import ValidationError

    if args.node not in NODES:  # a driver name after rig options: drivers parse their own
        raise ValidationError("node", f"{args.node!r} is a driver: give its name first, "
                                      f"then its own arguments (lfh run {args.node} --help)")
    if args.node == "haptic":
        sys.setswitchinterval(2e-4)  # the cmd_vel callback waits less for the GIL
    rig = load_rig_args(args)
    if getattr(args, "loop", None) and args.node == "stylus":
        import dataclasses

        rig = dataclasses.replace(rig, stylus=dataclasses.replace(rig.stylus, loop=args.loop))
    if args.node == "foxglove":
        return run_foxglove(args, rig, settings_from_args(args))
    node = build_node(args.node, rig, settings_from_args(args), args.gains)
    return serve(node, args.seconds)


def standalone(prog: str, add: Any, argv: list[str] | None = None) -> int:
    """Run one sub-command without importing the others (``lfh up`` children start faster)."""
    from lfh_casadi.cli.common import run_parsed

    parser = argparse.ArgumentParser(prog=prog, description=__doc__.splitlines()[0])
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    add(parser)
    return run_parsed(prog, parser.parse_args(argv))


def main(argv: list[str] | None = None) -> int:
    """``python -m lfh_casadi.cli.run NAME ...`` (what ``lfh up`` starts): a driver or a node."""
    argv = sys.argv[1:] if argv is None else list(argv)
    code = dispatch_driver(argv)
    return code if code is not None else standalone("lfh run", add_arguments, argv)


if __name__ == "__main__":
    sys.exit(main())
