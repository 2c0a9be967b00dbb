"""An external perception source: publish CBF constraint rows for a rig's haptic loop.

Subscribes ``lfh/<robot>/state`` (``nav_msgs/msg/Odometry``: the drone's
position x_p [m]) and publishes, at ``--rate`` Hz, one
``lfh_msgs/msg/ConstraintArray`` on ``lfh/<robot>/constraints`` with one row
per obstacle, computed at the latest position and stamped with that state's
stamp:

* ``--wall X Y Z NX NY NZ``: the plane through point p with normal n
  (pointing to the free side): ``h = n̂·(x_p − p) − d_safe``, ``grad = n̂``,
  ``hess = 0``;
* ``--sphere X Y Z R``: a ball of radius R around c:
  ``h = ‖x_p − c‖ − R − d_safe``, ``grad = e = (x_p − c)/‖x_p − c‖``,
  ``hess = (I − e eᵀ)/‖x_p − c‖``.

Every row belongs to ``--group`` (a group name of the loop, looked up in the
gains of one ``sample``, or an index). The haptic loop uses the latest
constraints message it received, whoever sent it: on a rig whose simulator
also publishes constraints (the bundled rig's ``[sim] constraints_hz``),
set that to 0 so this source is the only one (a warning says when another
source publishes on the key).

Run (a rig running, e.g. ``lfh up``)::

    python examples/publish_constraints.py --wall 0 0 1.8 0 0 -1 --group building
"""

from __future__ import annotations

import argparse
import collections
import sys
import threading
import time
from typing import Any

import common
import numpy as np


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    """Parse the command line."""
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    common.add_bus_arguments(p)
    p.add_argument("--wall", type=float, nargs=6, action="append", default=[],
                   metavar=("X", "Y", "Z", "NX", "NY", "NZ"),
                   help="a plane through (X, Y, Z) [m] whose normal (NX, NY, NZ) points to "
                        "the free side (repeatable)")
    p.add_argument("--sphere", type=float, nargs=4, action="append", default=[],
                   metavar=("X", "Y", "Z", "R"),
                   help="a ball of radius R [m] around (X, Y, Z) [m] (repeatable)")
    p.add_argument("--d-safe", type=float, default=0.0,
                   help="safety distance subtracted from every h [m] (default 0)")
    p.add_argument("--group", default="0",
                   help="the rows' group: a name the loop knows (e.g. building) or an index "
                        "(default 0)")
    p.add_argument("--dim", type=int, choices=(2, 3), default=3,
                   help="dimension of the rows; the loop's (default 3)")
    p.add_argument("--rate", type=float, default=30.0, help="messages per second (default 30)")
    p.add_argument("--seconds", type=float, default=0.0,
                   help="stop after this many seconds (default: Ctrl-C)")
    p.add_argument("--frame", default="world", help="frame of the rows (default world)")
    p.add_argument("--wait", type=float, default=10.0,
                   help="fail if no state (or, for a group name, no sample) arrives within "
                        "this many seconds (default 10)")
    args = p.parse_args(argv)
    if not args.wall and not args.sphere:
        p.error("give at least one obstacle: --wall X Y Z NX NY NZ or --sphere X Y Z R")
    for w in args.wall:
        if np.linalg.norm(w[3:3 + args.dim]) < 1e-9:
            p.error(f"--wall {' '.join(map(str, w))}: the normal is zero (in {args.dim} D)")
    for s in args.sphere:
        if s[3] <= 0:
            p.error(f"--sphere {' '.join(map(str, s))}: the radius must be > 0")
    if not args.rate > 0:
        p.error("--rate must be > 0")
    return args


def rows_at(x_p: np.ndarray, walls: list[list[float]], spheres: list[list[float]],
            d_safe: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Return ``(h (m,), grad (m, d), hess (m, d, d))`` of the obstacles at position ``x_p``."""
    d = len(x_p)
    h, grad, hess = [], [], []
    for w in walls:
        p, n = np.asarray(w[:d]), np.asarray(w[3:3 + d])
        n = n / np.linalg.norm(n)
        h.append(float(n @ (x_p - p)) - d_safe)
        grad.append(n)
        hess.append(np.zeros((d, d)))
    for s in spheres:
        c, r = np.asarray(s[:d]), s[3]
        v = x_p - c
        dist = max(float(np.linalg.norm(v)), 1e-6)
        e = v / dist
        h.append(dist - r - d_safe)
        grad.append(e)
        hess.append((np.eye(d) - np.outer(e, e)) / dist)
    return np.array(h), np.array(grad).reshape(-1, d), np.array(hess).reshape(-1, d, d)


class Latest:
    """The latest decoded message of a key (set by a Zenoh callback)."""

    def __init__(self, store: Any, msgtype: str) -> None:
        self.store, self.msgtype = store, msgtype
        self.msg: Any = None
        self.errors = 0
        self.last_error: Exception | None = None
        self._lock = threading.Lock()

    def on_sample(self, sample: Any) -> None:
        """Zenoh callback: decode and keep the message."""
        try:
            msg = self.store.deserialize_cdr(sample.payload.to_bytes(), self.msgtype)
        except Exception as exc:  # noqa: BLE001 - a bad payload is counted, not fatal
            self.errors += 1
            self.last_error = exc
            return
        with self._lock:
            self.msg = msg

    def get(self) -> Any:
        """Return the latest message (None before the first)."""
        with self._lock:
            return self.msg


def group_index(group: str, session: Any, store: Any, robot: str, endpoint: str,
                wait_s: float) -> int:
    """Return the index of ``group``: an integer as given, a name from the loop's gains.

    Raises
    ------
    common.ExampleError
        If no sample arrives, or the loop has no group of that name.
    """
    try:
        index = int(group)
    except ValueError:
        pass
    else:
        if index < 0:
            raise common.ExampleError(f"--group {group}: an index must be >= 0")
        return index
    latest = Latest(store, "lfh_msgs/msg/Sample")
    sub = session.declare_subscriber(common.key(robot, "sample"), latest.on_sample)
    try:
        if not common.wait_for(lambda: latest.get() is not None, wait_s):
            raise common.nothing_heard("sample", robot, endpoint, wait_s, latest.errors,
                                       latest.last_error)
    finally:
        sub.undeclare()
    names = list(latest.get().gains.group_names)
    if group not in names:
        raise common.ExampleError(f"--group {group}: the loop has no such group; it has "
                                  f"{', '.join(names)} (or give an index)")
    return names.index(group)


class ForeignRows:
    """Notices constraints on the key that this source did not send (another perception)."""

    def __init__(self) -> None:
        self._sent: collections.deque[bytes] = collections.deque(maxlen=64)
        self._lock = threading.Lock()
        self.count = 0

    def sent(self, data: bytes) -> None:
        """Remember a payload this source published."""
        with self._lock:
            self._sent.append(data)

    def on_sample(self, sample: Any) -> None:
        """Zenoh callback (the key's subscriber also hears this session's own puts)."""
        data = sample.payload.to_bytes()
        with self._lock:
            if data not in self._sent:
                self.count += 1


def constraint_message(store: Any, h: np.ndarray, grad: np.ndarray, hess: np.ndarray,
                       group: int, stamp: Any, frame: str) -> Any:
    """Return the ``lfh_msgs/msg/ConstraintArray`` of the rows (flat, row-major)."""
    T = store.types
    header = T["std_msgs/msg/Header"](stamp=stamp, frame_id=frame)
    d = grad.shape[1]
    return T["lfh_msgs/msg/ConstraintArray"](
        header=header, dim=d, h=np.ascontiguousarray(h, dtype=np.float64),
        grad=np.ascontiguousarray(grad, dtype=np.float64).ravel(),
        hess=np.ascontiguousarray(hess, dtype=np.float64).ravel(),
        group=np.full(len(h), group, dtype=np.int32))


def main(argv: list[str] | None = None) -> int:
    """Publish the obstacles' rows at the drone's position until stopped."""
    args = parse_args(argv)

    def body() -> int:
        store = common.load_typestore(args.msg_dir)
        with common.open_session(args.connect) as session:
            group = group_index(args.group, session, store, args.robot, args.connect,
                                args.wait)
            state = Latest(store, "nav_msgs/msg/Odometry")
            sub = session.declare_subscriber(common.key(args.robot, "state"), state.on_sample)
            cons_key = common.key(args.robot, "constraints")
            pub = session.declare_publisher(cons_key)
            foreign = ForeignRows()
            watch = session.declare_subscriber(cons_key, foreign.on_sample)
            warned = False
            if not common.wait_for(lambda: state.get() is not None, args.wait):
                raise common.nothing_heard("state", args.robot, args.connect, args.wait,
                                           state.errors, state.last_error)
            print(f"publishing {len(args.wall) + len(args.sphere)} rows of group {group} on "
                  f"{common.key(args.robot, 'constraints')} at {args.rate:g} Hz",
                  file=sys.stderr, flush=True)
            t_start = time.monotonic()
            t_next, n = t_start, 0
            h = np.zeros(0)
            try:
                while not args.seconds or time.monotonic() - t_start < args.seconds:
                    odom = state.get()
                    p = odom.pose.pose.position
                    x_p = np.array([p.x, p.y, p.z])[:args.dim]
                    h, grad, hess = rows_at(x_p, args.wall, args.sphere, args.d_safe)
                    msg = constraint_message(store, h, grad, hess, group, odom.header.stamp,
                                             args.frame)
                    data = bytes(store.serialize_cdr(msg, "lfh_msgs/msg/ConstraintArray"))
                    foreign.sent(data)
                    pub.put(data)
                    n += 1
                    if foreign.count and not warned:
                        warned = True
                        print(f"warning: another source publishes on {cons_key} too; the "
                              f"loop uses whichever rows came last. On the bundled rig, set "
                              f"[sim] constraints_hz = 0.0 in a copy of the rig file",
                              file=sys.stderr, flush=True)
                    t_next += 1.0 / args.rate
                    time.sleep(max(0.0, t_next - time.monotonic()))
            except KeyboardInterrupt:  # Ctrl-C: the normal way to stop
                pass
            for x in (sub, watch, pub):
                x.undeclare()
        print(f"published {n} constraint messages (last h: {np.round(h, 3).tolist()}); "
              f"{foreign.count} from another source", file=sys.stderr)
        return 0

    return common.run(body)


if __name__ == "__main__":
    sys.exit(main())
