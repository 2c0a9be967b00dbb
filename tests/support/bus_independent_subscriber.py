"""A bus subscriber written only with eclipse-zenoh and rosbags (no project code).

Reads the key table of the README (key, ROS 2 type), registers the lfh_msgs
types from the shipped ``.msg`` files, subscribes ``lfh/<robot>/**`` and
decodes every payload with rosbags' CDR deserializer. Prints one JSON object:
per table row, how many payloads arrived and decoded, when the first and last
arrived (``first_s``, ``last_s``: seconds since the subscriber was declared),
and one decoded field as evidence.

Stdout protocol: ``subscribed <zenoh id>`` once the subscriber is declared
(a publisher's session is linked to this one when that id is among its
``info.peers_zid()``), then the JSON line last.

How long it listens is condition-based: a Zenoh peer hears a publisher only
once their sessions are linked (gossip discovery, connect, declarations),
which on a loaded machine takes seconds, and it differs per publisher. So it
listens until every row of the table has arrived, then SECONDS more (the
counts of the streams cover SECONDS of full traffic), and stops at
MAX_SECONDS after being declared whatever happened (the missing rows then
show ``received == 0``).

Usage: python bus_independent_subscriber.py README MSG_DIR ROBOT ENDPOINT SECONDS [MAX_SECONDS]
"""

from __future__ import annotations

import json
import re
import sys
import threading
import time
from pathlib import Path

import zenoh
from rosbags.typesys import Stores, get_types_from_msg, get_typestore


def table_rows(readme: str) -> list[tuple[str, str]]:
    """(key pattern, ROS 2 type) of every row of the README's key table."""
    rows = re.findall(r"^\| `(lfh/<robot>/[^`]+)` \| ([\w/]+) \|", readme, re.M)
    return [(k, t) for k, t in rows]


def main() -> int:
    readme, msg_dir, robot, endpoint, seconds = sys.argv[1:6]
    seconds = float(seconds)
    max_seconds = float(sys.argv[6]) if len(sys.argv) > 6 else 20.0
    rows = table_rows(Path(readme).read_text())
    store = get_typestore(Stores.ROS2_JAZZY)
    types = {}
    for name in ("ConstraintArray", "Gains", "Sample", "Status"):
        text = (Path(msg_dir) / f"{name}.msg").read_text()
        types.update(get_types_from_msg(text, f"lfh_msgs/msg/{name}"))
    store.register(types)
    patterns = [(re.compile("^" + re.escape(k.replace("<robot>", robot))
                            .replace(re.escape("<camera>"), "[^/]+")
                            .replace(re.escape("<body>"), "[^/]+")
                            .replace(re.escape("<node>"), "[^/]+") + "$"), k, t)
                for k, t in rows]
    stats = {k: {"type": t, "received": 0, "decoded": 0, "errors": 0, "example": None}
             for k, t in rows}
    lock = threading.Lock()
    t_declared = time.monotonic()  # reset once the subscriber is declared
    missing = {k for k, _ in rows}
    all_seen = threading.Event()

    def on_sample(sample: zenoh.Sample) -> None:
        key = str(sample.key_expr)
        hit = next(((row, typ) for pat, row, typ in patterns if pat.match(key)), None)
        if hit is None:
            return
        row, typ = hit
        data = sample.payload.to_bytes()
        with lock:
            st = stats[row]
            st["received"] += 1
            t = round(time.monotonic() - t_declared, 3)
            st.setdefault("first_s", t)
            st["last_s"] = t
            missing.discard(row)
            if not missing:
                all_seen.set()
            try:
                msg = store.deserialize_cdr(data, typ)
            except Exception as exc:  # noqa: BLE001
                st["errors"] += 1
                st["last_error"] = repr(exc)
                return
            st["decoded"] += 1
            if st["example"] is None:
                st["example"] = {"key": key, "stamp_sec": int(msg.header.stamp.sec),
                                 "fields": sorted(f for f in vars(msg) if not f.startswith("_"))}

    cfg = zenoh.Config()
    cfg.insert_json5("mode", '"peer"')
    cfg.insert_json5("listen/endpoints", '["tcp/127.0.0.1:0"]')
    cfg.insert_json5("connect/endpoints", json.dumps([endpoint]))
    cfg.insert_json5("scouting/multicast/enabled", "false")
    session = zenoh.open(cfg)
    sub = session.declare_subscriber(f"lfh/{robot}/**", on_sample)
    t_declared = time.monotonic()
    print(f"subscribed {session.info.zid()}", flush=True)
    deadline = t_declared + max_seconds
    if all_seen.wait(max_seconds):
        time.sleep(max(0.0, min(seconds, deadline - time.monotonic())))
    sub.undeclare()
    session.close()
    with lock:
        print(json.dumps(stats))
    return 0


if __name__ == "__main__":
    sys.exit(main())
