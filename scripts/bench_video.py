"""Tello video: H.264 decode rate and end-to-end frame latency (UDP in, ``Image`` on the bus out).

A clip of ``--frames`` frames at ``--width`` x ``--height`` (default the
Tello's 960x720) is encoded once with PyAV's ``libx264``
(:mod:`drivers.vehicles.tello_video_clip`: a panning random texture, x264's
constant quality 18, an IDR frame a second; its bit rate at 30 frames/s is
printed), cut into the Tello's 1460-byte datagrams. Rows:

* ``decode``: :class:`~drivers.vehicles.tello_video.H264Decoder` fed every
  datagram, unpaced, to RGB arrays (``scale`` 1 and 0.5): frames decoded
  per second of wall time and per-frame time (the datagrams that complete a
  frame: parse, decode, colour conversion);
* ``decode+encode``: the same plus the ``Image`` CDR encode the node does
  per frame (what one frame costs the node's receive thread);
* ``end-to-end``: the datagrams sent over UDP on 127.0.0.1 at ``--fps``
  (paced as the drone sends, for ``--seconds``) to a
  :class:`~drivers.vehicles.tello_video.TelloVideoFeed` (the node's video
  part: receiver thread, decode, ``Image``, Zenoh put) and a subscriber in
  another Zenoh session: the latency from the sender's last datagram of a
  frame to the subscriber's receipt of that frame's ``Image`` (p50, p99,
  max), and frames received per second.

Usage::

    python scripts/bench_video.py [--frames 90] [--seconds 5] [--fps 30] [--json FILE]

Target (issue 15): ``decode`` at 960x720 ≥ 30 frames/s on this machine.
"""

from __future__ import annotations

import argparse
import json
import socket
import sys
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

from bridge import messages as M
from bridge.config import BusSettings, open_session
from bridge.keys import Keys
from bridge.nodes.base import Node
from drivers.vehicles.tello_video import H264Decoder, TelloVideoFeed, TelloVideoSettings
from drivers.vehicles.tello_video_clip import clip_frames, datagrams, encode_clip

TARGET_FPS = 30.0


def free_port(kind: int = socket.SOCK_DGRAM) -> int:
    """Return a free port on 127.0.0.1."""
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def decode_run(units: list[list[bytes]], scale: float, encode: bool) -> dict[str, float]:
    """Decode every datagram once, unpaced; frames/s and per-frame times [ms]."""
    dec = H264Decoder(scale=scale)
    per_frame = []
    n = 0
    t_all = time.perf_counter()
    for unit in units:
        t0 = time.perf_counter()
        got = []
        for d in unit:
            got += dec.feed(d)
        if encode:
            for px in got:
                M.encode(M.Image.from_array(px, "rgb8", time.time_ns(), "tello_camera"))
        per_frame.append(time.perf_counter() - t0)
        n += len(got)
    wall = time.perf_counter() - t_all
    ms = np.array(per_frame) * 1e3
    return {"frames": n, "fps": n / wall, "p50_ms": float(np.percentile(ms, 50)),
            "p99_ms": float(np.percentile(ms, 99)), "max_ms": float(ms.max()),
            "errors": dec.decode_errors}


class _BenchNode(Node):
    """The smallest node a :class:`TelloVideoFeed` runs in (keys, counters, rates)."""

    def __init__(self, keys: Keys, bus: BusSettings) -> None:
        super().__init__("tello", keys, bus)
        self.rates: dict[str, Any] = {}


class _NoDrone:
    """Answers ``streamon`` as the drone does."""

    def send(self, command: str, retries: int | None = None) -> str:
        return "ok"


def end_to_end(units: list[list[bytes]], fps: float, seconds: float,
               scale: float) -> dict[str, float]:
    """Send the clip paced over UDP to a feed; latency to a subscriber's receipt [ms]."""
    zport = free_port(socket.SOCK_STREAM)
    vport = free_port()
    keys = Keys("bench")
    node = _BenchNode(keys, BusSettings(listen=zport))
    feed = TelloVideoFeed(node, _NoDrone(),  # type: ignore[arg-type]
                          TelloVideoSettings(address=("127.0.0.1", vport), scale=scale))
    got: list[float] = []
    lock = threading.Lock()

    def on_image(sample: Any) -> None:
        t = time.monotonic()
        M.decode_image(sample.payload.to_bytes())
        with lock:
            got.append(t)

    sent: list[float] = []
    with open_session(BusSettings(connect=[f"tcp/127.0.0.1:{zport}"])) as sub_session:
        node.start()
        try:
            feed.start(node.session)
            sub = sub_session.declare_subscriber(keys.image("rgb").key, on_image)
            time.sleep(0.5)        # the subscription reaches the publisher
            out = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            n = int(seconds * fps)
            t_next = time.monotonic()
            for k in range(n):
                for d in units[k % len(units)]:
                    out.sendto(d, ("127.0.0.1", vport))
                sent.append(time.monotonic())
                t_next += 1.0 / fps
                time.sleep(max(0.0, t_next - time.monotonic()))
            time.sleep(0.5)
            out.close()
            sub.undeclare()
        finally:
            feed.stop()
            node.stop()
    with lock:
        recv = list(got)
    if len(recv) != len(sent):   # the k-th image is the k-th frame only without losses
        return {"frames": len(recv), "sent": len(sent), "fps": len(recv) / seconds,
                "p50_ms": float("nan"), "p99_ms": float("nan"), "max_ms": float("nan"),
                "errors": float(len(sent) - len(recv))}
    lat = (np.array(recv) - np.array(sent)) * 1e3
    span = recv[-1] - recv[0]
    return {"frames": len(recv), "sent": len(sent),
            "fps": (len(recv) - 1) / span if span > 0 else 0.0,
            "p50_ms": float(np.percentile(lat, 50)), "p99_ms": float(np.percentile(lat, 99)),
            "max_ms": float(lat.max()), "errors": 0.0}


def main(argv: list[str] | None = None) -> int:
    """Run the benchmark and print the table."""
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--width", type=int, default=960, help="frame width (960, the Tello's)")
    p.add_argument("--height", type=int, default=720, help="frame height (720)")
    p.add_argument("--frames", type=int, default=90, help="frames in the clip (90: 3 s)")
    p.add_argument("--fps", type=float, default=30.0, help="stream rate end to end (30)")
    p.add_argument("--seconds", type=float, default=5.0, help="end-to-end run [s] (5)")
    p.add_argument("--json", type=Path, default=None, help="also write the rows here")
    args = p.parse_args(argv)
    M.warm_up()     # the codecs' first-use cost, as a node pays it at its start
    t0 = time.perf_counter()
    frames = clip_frames(args.frames, args.width, args.height)
    units = [datagrams(u) for u in encode_clip(frames, int(round(args.fps)))]
    enc_s = time.perf_counter() - t0
    nbytes = sum(len(d) for u in units for d in u)
    mbit_s = nbytes * 8 / (len(units) / args.fps) / 1e6
    size = f"{args.width}x{args.height}"
    print(f"clip: {len(units)} frames {size}, {nbytes / len(units) / 1e3:.1f} kB/frame, "
          f"{mbit_s:.1f} Mbit/s at {args.fps:g} frames/s, "
          f"{sum(len(u) for u in units) / len(units):.1f} datagrams/frame "
          f"(encoded in {enc_s:.1f} s)")
    rows = []
    for what, scale, encode in (("decode", 1.0, False), ("decode", 0.5, False),
                                ("decode+encode", 1.0, True)):
        rows.append({"what": what, "scale": scale, **decode_run(units, scale, encode)})
    for scale in (1.0, 0.5):
        rows.append({"what": "end-to-end", "scale": scale,
                     **end_to_end(units, args.fps, args.seconds, scale)})
    head = ("what", "scale", "frames", "frames_s", "p50_ms", "p99_ms", "max_ms", "errors")
    print("  ".join(f"{h:>13}" for h in head))
    for r in rows:
        cells = (r["what"], f"{r['scale']:g}", f"{r['frames']:.0f}", f"{r['fps']:.1f}",
                 f"{r['p50_ms']:.1f}", f"{r['p99_ms']:.1f}", f"{r['max_ms']:.1f}",
                 f"{r['errors']:.0f}")
        print("  ".join(f"{c:>13}" for c in cells))
    full = rows[0]["fps"]
    verdict = "meets" if full >= TARGET_FPS else "misses"
    print(f"target: decode >= {TARGET_FPS:g} frames/s at {size}: {full:.1f} ({verdict} it)")
    if args.json is not None:
        args.json.write_text(json.dumps({"clip": {"size": size, "frames": len(units),
                                                  "mbit_s": mbit_s},
                                         "rows": rows}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
