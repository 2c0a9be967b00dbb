"""What every example shares: bus flags, the Zenoh session, the lfh message types.

Written with ``eclipse-zenoh`` and ``rosbags`` only, as another lab's tool
would be: nothing here imports lfh_casadi. The examples import it as
``import common`` (Python puts a script's folder first on ``sys.path``).

* :func:`add_bus_arguments`: ``--connect``, ``--robot``, ``--msg-dir``;
* :func:`open_session`: a Zenoh peer on loopback, connected to the rig
  (a clear :class:`ExampleError` when nobody listens there);
* :func:`load_typestore`: rosbags' ROS 2 types plus ``lfh_msgs`` read from
  the shipped ``.msg`` files;
* :data:`KEYS`: the key table of ``docs/bus.md`` (key under
  ``lfh/<robot>/`` -> ROS 2 type);
* :func:`run`: calls a ``main`` body and turns an :class:`ExampleError`
  into a one-line message and exit code 2.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import zenoh
from rosbags.typesys import Stores, get_types_from_msg, get_typestore

#: The bundled simulated rig (``lfh up``) listens here, for this robot.
DEFAULT_ENDPOINT = "tcp/127.0.0.1:7448"
DEFAULT_ROBOT = "sim1"
#: The ``.msg`` files of ``lfh_msgs`` in a clone of the repository.
DEFAULT_MSG_DIR = Path(__file__).resolve().parent.parent / "bridge" / "msg" / "lfh_msgs" / "msg"
LFH_MSGS = ("ConstraintArray", "Gains", "Sample", "Status")

#: Key (first name under ``lfh/<robot>/``) -> ROS 2 type, as in docs/bus.md.
KEYS = {
    "cmd_vel": "geometry_msgs/msg/TwistStamped",
    "state": "nav_msgs/msg/Odometry",
    "constraints": "lfh_msgs/msg/ConstraintArray",
    "force": "geometry_msgs/msg/WrenchStamped",
    "sample": "lfh_msgs/msg/Sample",
    "gains": "lfh_msgs/msg/Gains",
    "image": "sensor_msgs/msg/Image",       # image/<camera>
    "pose": "geometry_msgs/msg/PoseStamped",  # pose/<body>
    "status": "lfh_msgs/msg/Status",        # status/<node>
}

HOW_TO_START = ("start a rig first, e.g. the bundled simulated one: `lfh up` (robot sim1, "
                f"listening on {DEFAULT_ENDPOINT}), or pass --connect ENDPOINT of a running rig")


class ExampleError(Exception):
    """A problem the user can fix; :func:`run` prints it and exits with code 2."""


def add_bus_arguments(parser: argparse.ArgumentParser) -> None:
    """Add ``--connect``, ``--robot`` and ``--msg-dir`` to ``parser``."""
    g = parser.add_argument_group("bus")
    g.add_argument("--connect", default=DEFAULT_ENDPOINT, metavar="ENDPOINT",
                   help=f"Zenoh endpoint of the rig (default {DEFAULT_ENDPOINT}, the "
                        "bundled rig's)")
    g.add_argument("--robot", default=DEFAULT_ROBOT,
                   help=f"robot id: keys lfh/<robot>/... (default {DEFAULT_ROBOT})")
    g.add_argument("--msg-dir", type=Path, default=DEFAULT_MSG_DIR,
                   help="folder of the lfh_msgs .msg files (default: bridge/msg/lfh_msgs/msg "
                        "of this clone)")


def key(robot: str, name: str) -> str:
    """Return the key ``lfh/<robot>/<name>``."""
    return f"lfh/{robot}/{name}"


def ros_type(key_expr: str) -> str:
    """Return the ROS 2 type of a concrete key ``lfh/<robot>/<name>[/<sub>]``.

    Raises
    ------
    ExampleError
        If the key is not one of the table's.
    """
    parts = key_expr.split("/")
    if len(parts) < 3 or parts[0] != "lfh" or parts[2] not in KEYS:
        raise ExampleError(f"{key_expr!r} is not an lfh key; expected lfh/<robot>/<name> with "
                           f"<name> one of {', '.join(KEYS)}")
    return KEYS[parts[2]]


def load_typestore(msg_dir: Path) -> Any:
    """Return a rosbags typestore with the ROS 2 Jazzy types and ``lfh_msgs``.

    Raises
    ------
    ExampleError
        If a ``.msg`` file is missing or does not parse.
    """
    store = get_typestore(Stores.ROS2_JAZZY)
    types: dict[str, Any] = {}
    for name in LFH_MSGS:
        path = Path(msg_dir) / f"{name}.msg"
        try:
            text = path.read_text()
        except OSError as exc:
            raise ExampleError(f"--msg-dir: cannot read {path} ({exc.strerror}); pass the "
                               f"folder holding lfh_msgs' {name}.msg (bridge/msg/lfh_msgs/msg "
                               f"in the repository)") from exc
        try:
            types.update(get_types_from_msg(text, f"lfh_msgs/msg/{name}"))
        except Exception as exc:  # noqa: BLE001 - rosbags raises several kinds
            raise ExampleError(f"--msg-dir: {path} does not parse as a ROS 2 .msg: "
                               f"{exc}") from exc
    store.register(types)
    return store


def bus_config(endpoint: str, timeout_s: float = 3.0) -> zenoh.Config:
    """Return a Zenoh peer config: listen on loopback, connect to ``endpoint``, no multicast.

    Opening it fails (rather than waiting for the rig forever) when nobody
    listens on ``endpoint`` within ``timeout_s``.
    """
    if "/" not in endpoint:  # host:port
        endpoint = "tcp/" + endpoint
    cfg = zenoh.Config()
    cfg.insert_json5("mode", '"peer"')
    cfg.insert_json5("listen/endpoints", '["tcp/127.0.0.1:0"]')
    cfg.insert_json5("connect/endpoints", json.dumps([endpoint]))
    cfg.insert_json5("connect/exit_on_failure", "true")
    cfg.insert_json5("connect/timeout_ms", str(int(timeout_s * 1000)))
    cfg.insert_json5("scouting/multicast/enabled", "false")
    return cfg


@contextlib.contextmanager
def open_session(endpoint: str, timeout_s: float = 3.0) -> Iterator[zenoh.Session]:
    """Open a Zenoh session connected to the rig at ``endpoint``; close it on exit.

    Raises
    ------
    ExampleError
        If nothing answers at ``endpoint`` (with how to start a rig) or the
        endpoint is malformed.
    """
    try:
        cfg = bus_config(endpoint, timeout_s)
        session = zenoh.open(cfg)
    except zenoh.ZError as exc:
        why = str(exc).split(" at /")[0].split(". ")[0]  # zenoh's text ends in a source path
        raise ExampleError(f"--connect: nothing answered at {endpoint} within {timeout_s:g} s "
                           f"({why}); {HOW_TO_START}") from exc
    try:
        yield session
    finally:
        session.close()


def wait_for(predicate: Callable[[], Any], timeout_s: float, period_s: float = 0.02) -> bool:
    """Poll ``predicate`` until it is true or ``timeout_s`` passed; whether it became true."""
    deadline = time.monotonic() + timeout_s
    while not predicate():
        if time.monotonic() >= deadline:
            return False
        time.sleep(period_s)
    return True


def nothing_heard(what: str, robot: str, endpoint: str, timeout_s: float,
                  undecodable: int = 0, error: Exception | None = None) -> ExampleError:
    """Return the error of a key that stayed silent (wrong robot id, or the node is not running).

    With ``undecodable`` payloads that arrived but did not decode, say so instead:
    the rig's message definitions differ from the ``.msg`` files read.
    """
    if undecodable:
        return not_decodable(what, robot, undecodable, error)
    return ExampleError(f"nothing on {key(robot, what)} within {timeout_s:g} s (connected to "
                        f"{endpoint}); check --robot (the rig file's `robot`) and that the "
                        f"node publishing {what} runs (`lfh status --robot {robot} --connect "
                        f"{endpoint}`)")


def not_decodable(what: str, robot: str, count: int, error: Exception | None) -> ExampleError:
    """Return the error of payloads that arrived but did not decode as the key's type."""
    return ExampleError(f"{count} payloads on {key(robot, what)} did not decode as "
                        f"{KEYS[what]} (last: {error!r}); the rig's message definitions "
                        f"differ from the .msg files read: pass --msg-dir with the rig's "
                        f"bridge/msg/lfh_msgs/msg (the same version of the repository)")


def run(body: Callable[[], int]) -> int:
    """Call ``body``; an :class:`ExampleError` becomes ``error: ...`` on stderr and code 2."""
    try:
        return body()
    except ExampleError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130
