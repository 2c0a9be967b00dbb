"""Push CBF gains to a rig's haptic loop and confirm that it flies them.

Publishes one ``lfh_msgs/msg/Gains`` on ``lfh/<robot>/gains`` (the loop
hot-reloads it; groups it does not name keep their gains) and watches
``lfh/<robot>/sample``: every sample carries the gains its step used, so the
gains are applied once a sample shows them. Until then the message is sent
again every ``--repeat`` seconds (a put made before the loop's subscription
reached this session is not delivered). The group names are checked first
against the gains of one sample: the loop rejects an update naming a group
it does not have.

Run (a rig running, e.g. ``lfh up``)::

    python examples/push_gains.py --set person=2.5,3.0 --set tree=0.5,1.0
"""

from __future__ import annotations

import argparse
import math
import sys
import threading
import time
from typing import Any

import common
import numpy as np


def gain_pair(text: str) -> tuple[str, float, float]:
    """Parse ``GROUP=K1,K2`` (both finite and > 0)."""
    name, sep, values = text.partition("=")
    try:
        k1, k2 = (float(v) for v in values.split(","))
    except ValueError:
        k1 = k2 = math.nan
    if not sep or not name or not (math.isfinite(k1) and math.isfinite(k2)):
        raise argparse.ArgumentTypeError(f"expected GROUP=K1,K2 such as person=2.5,3.0, "
                                         f"got {text!r}")
    if k1 <= 0 or k2 <= 0:
        raise argparse.ArgumentTypeError(f"{text}: k1 [1/s^2] and k2 [1/s] must be > 0")
    return name, k1, k2


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    """Parse the command line."""
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    common.add_bus_arguments(p)
    p.add_argument("--set", type=gain_pair, action="append", required=True,
                   metavar="GROUP=K1,K2", dest="gains",
                   help="gains of one group: k1 [1/s^2], k2 [1/s] (repeatable)")
    p.add_argument("--source", default="push_gains",
                   help="the message's source field (default push_gains; the loop's "
                        "samples echo it)")
    p.add_argument("--timeout", type=float, default=15.0,
                   help="fail if no sample shows the gains within this many seconds "
                        "(default 15)")
    p.add_argument("--repeat", type=float, default=0.5,
                   help="send again every this many seconds until applied (default 0.5)")
    p.add_argument("--no-confirm", action="store_true",
                   help="publish once and exit without watching the samples")
    args = p.parse_args(argv)
    names = [g[0] for g in args.gains]
    if len(set(names)) != len(names):
        p.error(f"--set names a group twice: {names}")
    return args


class SampleGains:
    """The gains of the latest ``sample`` (set by a Zenoh callback)."""

    def __init__(self, store: Any) -> None:
        self.store = store
        self._gains: Any = None
        self.errors = 0
        self.last_error: Exception | None = None
        self._lock = threading.Lock()

    def on_sample(self, sample: Any) -> None:
        """Zenoh callback: keep the sample's gains."""
        try:
            msg = self.store.deserialize_cdr(sample.payload.to_bytes(), "lfh_msgs/msg/Sample")
        except Exception as exc:  # noqa: BLE001 - a bad payload is counted and skipped
            self.errors += 1
            self.last_error = exc
            return
        with self._lock:
            self._gains = msg.gains

    def get(self) -> Any:
        """Return the latest sample's ``lfh_msgs/msg/Gains`` (None before the first)."""
        with self._lock:
            return self._gains


def shows(gains: Any, wanted: list[tuple[str, float, float]], rel: float = 1e-9) -> bool:
    """Whether the sample's ``gains`` hold every wanted ``(group, k1, k2)``."""
    if gains is None:
        return False
    names = list(gains.group_names)
    for name, k1, k2 in wanted:
        if name not in names:
            return False
        i = names.index(name)
        if not (math.isclose(gains.k1[i], k1, rel_tol=rel)
                and math.isclose(gains.k2[i], k2, rel_tol=rel)):
            return False
    return True


def gains_message(store: Any, wanted: list[tuple[str, float, float]], source: str) -> bytes:
    """Return the CDR bytes of the ``lfh_msgs/msg/Gains`` message."""
    T = store.types
    sec, nanosec = divmod(time.time_ns(), 1_000_000_000)
    header = T["std_msgs/msg/Header"](stamp=T["builtin_interfaces/msg/Time"](sec=sec,
                                                                            nanosec=nanosec),
                                      frame_id="")
    msg = T["lfh_msgs/msg/Gains"](header=header, group_names=[g[0] for g in wanted],
                                  k1=np.array([g[1] for g in wanted], dtype=np.float64),
                                  k2=np.array([g[2] for g in wanted], dtype=np.float64),
                                  source=source)
    return bytes(store.serialize_cdr(msg, "lfh_msgs/msg/Gains"))


def main(argv: list[str] | None = None) -> int:
    """Publish the gains; unless ``--no-confirm``, wait until a sample shows them."""
    args = parse_args(argv)
    wanted = args.gains

    def body() -> int:
        store = common.load_typestore(args.msg_dir)
        data = gains_message(store, wanted, args.source)
        gains_key = common.key(args.robot, "gains")
        with common.open_session(args.connect) as session:
            pub = session.declare_publisher(gains_key)
            if args.no_confirm:
                time.sleep(0.5)  # let the loop's subscription reach this session
                pub.put(data)
                print(f"published {wanted} on {gains_key}", file=sys.stderr)
                return 0
            seen = SampleGains(store)
            sub = session.declare_subscriber(common.key(args.robot, "sample"), seen.on_sample)
            t0 = time.monotonic()
            if not common.wait_for(lambda: seen.get() is not None, args.timeout):
                raise common.nothing_heard("sample", args.robot, args.connect, args.timeout,
                                           seen.errors, seen.last_error)
            known = list(seen.get().group_names)
            unknown = [g[0] for g in wanted if g[0] not in known]
            if unknown:
                raise common.ExampleError(f"--set: the loop has no group {', '.join(unknown)}; "
                                          f"it has {', '.join(known)}")
            t_next = 0.0
            while not shows(seen.get(), wanted):
                now = time.monotonic()
                if now - t0 > args.timeout:
                    g = seen.get()
                    flown = {n: (float(a), float(b))
                             for n, a, b in zip(g.group_names, g.k1, g.k2, strict=True)}
                    raise common.ExampleError(
                        f"the loop did not apply the gains within {args.timeout:g} s (its "
                        f"samples show {flown}, source "
                        f"{g.source!r}); see `lfh status --robot {args.robot}` for gains/* "
                        f"faults")
                if now >= t_next:
                    pub.put(data)
                    t_next = now + args.repeat
                time.sleep(0.01)
            sub.undeclare()
            g = seen.get()
        print(f"applied after {time.monotonic() - t0:.2f} s: the samples show "
              + ", ".join(f"{n} k1={k1:g} k2={k2:g}" for n, k1, k2 in wanted)
              + f" (source {g.source!r})")
        return 0

    return common.run(body)


if __name__ == "__main__":
    sys.exit(main())
