"""A bus subscriber written only with eclipse-zenoh and rosbags (no project code).

Reads the key table of the README (key, ROS 2 type), registers the lfh_msgs
types from the shipped ``.msg`` files, subscribes ``lfh/<robot>/**`` for a
while and decodes every payload with rosbags' CDR deserializer. Prints one
JSON object: per table row, how many payloads arrived and decoded, and one
decoded field as evidence.

Usage: python bus_independent_subscriber.py README MSG_DIR ROBOT ENDPOINT SECONDS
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

    def on_sample(sample: zenoh.Sample) -> None:
        key = str(sample.key_expr)
        for pat, row, typ in patterns:
            if pat.match(key):
                break
        else:
            return
        data = sample.payload.to_bytes()
        with lock:
            st = stats[row]
            st["received"] += 1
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
    print("subscribed", flush=True)
    time.sleep(float(seconds))
    sub.undeclare()
    session.close()
    with lock:
        print(json.dumps(stats))
    return 0


if __name__ == "__main__":
    sys.exit(main())
