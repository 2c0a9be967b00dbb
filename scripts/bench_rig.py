"""The mocap rig's bus nodes: pose -> state latency and velocity error; constraint-node rate.

Everything runs in this process over Zenoh on 127.0.0.1 (each node in its
own session, as ``lfh up`` runs them, the poses and states on a session of
the bench's own).

* **mocap-state** (:class:`bridge.nodes.mocap_state.MocapStateNode`): the
  drone flies a circle (radius 1 m, ``--speed`` m/s); its poses are
  "captured" with Gaussian noise (``--noise`` m per axis) and published at
  the mocap rate, each 3 ms after its capture stamp. Reported: the node's
  own latency, from the pose's arrival in its callback to the state handed
  to Zenoh (``node_ms``, target p99 <= 2 ms), the bus latency from the
  bench's pose ``put`` to the state's arrival at the bench (``bus_ms``;
  NaN when states were dropped, ``dropped``: poses without a state beyond
  the warm-up, so that no pose can be matched to its state), and the RMS
  velocity error against the circle's analytic velocity (the truth), in
  percent of the speed (``vel_rms_pct``, target <= 5 % at 120 Hz and
  0.2 mm), after a 0.5 s warm-up; at 120 and 240 Hz and ``--speed``, and at
  120 Hz and 0.3 m/s (``met``: both targets).
* the filter alone (:class:`lfh_casadi.estimation.mocap.MocapFilter`, no
  bus) over more rates and speeds: ``vel_rms_pct`` against the 5 % target
  at every one of them.
* **sdf** (:class:`bridge.nodes.sdf_constraints.SdfConstraintNode`) for 1,
  10 and 50 obstacles (spheres, boxes and cylinders; every second one
  carried by a mocap body whose pose streams at 120 Hz), all within the
  activation distance of the drone (every obstacle yields a row: the worst
  case; the state and poses come from another process, as from the mocap
  nodes of a rig): the rows' rate at the bench (``rate_hz``, set
  ``--sdf-rate``), the time of one update, the bodies' new poses read and
  applied and the rows computed (``update_ms`` p50/p99, target <= 5 ms at
  50 obstacles; ``met``), the CPU time the node's thread spent in it
  (``cpu_ms``: the rest of the wall-clock time is preemption and the GIL)
  and the grids' build time at start; then the same update without the bus
  (``scene``: the node's own steps on the encoded poses), to tell the
  computation from the process's other work (its Zenoh threads, the GIL).
* **video** (the Tello's H.264 stream, ``scripts/bench_video.py``'s own
  functions, loaded from that file): decode frames/s at 960x720 (scale 1
  and 0.5; target >= 30 frames/s) and end-to-end frame latency, the
  datagrams sent over UDP at 30 frames/s to the node's video feed and the
  ``Image`` received by another Zenoh session. ``--no-video`` leaves it out
  (PyAV missing: the rows say so).

Usage::

    python scripts/bench_rig.py [--seconds 5] [--no-video] [--json FILE]
"""

from __future__ import annotations

import argparse
import json
import socket
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

NS = 1_000_000_000
#: velocity RMS error target [% of the speed] (issue: at 120 Hz and 0.2 mm; held at every row)
VEL_TARGET_PCT = 5.0
#: mocap-state node latency target, p99 [ms]
STATE_TARGET_MS = 2.0
#: SDF update target at 50 obstacles, p99 [ms]
SDF_TARGET_MS = 5.0


def circle(t: float, speed: float) -> tuple[np.ndarray, np.ndarray]:
    """Position and velocity on a circle of radius 1 m around (0, 0, 1)."""
    return (np.array([np.cos(speed * t), np.sin(speed * t), 1.0]),
            np.array([-speed * np.sin(speed * t), speed * np.cos(speed * t), 0.0]))


def free_tcp_port() -> int:
    """Return a TCP port on 127.0.0.1 that was free a moment ago."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def pct(values: list[float], q: float) -> float:
    """Return the ``q``-th percentile (NaN for no values)."""
    return float(np.percentile(values, q)) if values else float("nan")


def bench_mocap_state(rate_hz: float, speed: float, noise_m: float, seconds: float,
                      port: int) -> dict[str, Any]:
    """One mocap-state run over the bus."""
    from bridge import messages as M
    from bridge.config import BusSettings, open_session
    from bridge.keys import Keys
    from bridge.nodes.mocap_state import MocapStateNode, MocapStateSettings, settings_replace

    keys = Keys("bench")
    settings = settings_replace(MocapStateSettings(mocap_rate_hz=rate_hz), pos_noise_m=noise_m)
    node = MocapStateNode(keys, settings, BusSettings(listen=port))
    sent: dict[int, int] = {}            # capture stamp -> time.perf_counter_ns() at put
    arrivals: list[tuple[int, M.State]] = []
    rng = np.random.default_rng(0)
    with node, open_session(BusSettings(connect=(f"tcp/127.0.0.1:{port}",))) as s:
        s.declare_subscriber(keys.state.key, lambda x: arrivals.append(
            (time.perf_counter_ns(), M.decode_state(x.payload.to_bytes()))))
        pub = s.declare_publisher(keys.pose("drone").key, express=True)
        time.sleep(0.3)
        t0 = time.time_ns()
        next_t = time.monotonic()
        poses: list[int] = []
        while time.monotonic() - next_t < seconds:
            target = next_t + len(poses) / rate_hz
            time.sleep(max(0.0, target - time.monotonic()))
            stamp = time.time_ns() - 3_000_000
            p, _ = circle((stamp - t0) / NS, speed)
            msg = M.encode(M.Pose(p + rng.normal(0.0, noise_m, 3), stamp_ns=stamp))
            sent[stamp] = time.perf_counter_ns()
            pub.put(msg)
            poses.append(stamp)
        time.sleep(0.2)
    node_ms = [1e3 * x for x in node.latencies_s]
    # the n-th state answers the n-th pose after the warm-up, unless states were dropped
    # (a tracking loss on a loaded machine): then no pose can be matched to its state
    f = settings.filter
    # (the warm-up: warmup_poses spanning warmup_s; one pose more when the stamps jitter)
    warmup = max(f.warmup_poses, int(np.ceil(f.warmup_s * rate_hz - 1e-9)) + 1)
    offset = len(poses) - len(arrivals)
    dropped = max(0, offset - warmup)
    bus_ms = [] if dropped else [(rx - sent[poses[i + offset]]) / 1e6
                                 for i, (rx, _) in enumerate(arrivals)
                                 if 0 <= i + offset < len(poses)]
    errs = [float(np.linalg.norm(st.vel_m_s - circle((st.stamp_ns - t0) / NS, speed)[1]))
            for _, st in arrivals if (st.stamp_ns - t0) / NS > 0.5]
    rms = 100 * float(np.sqrt(np.mean(np.square(errs)))) / speed
    return {"rate_hz": rate_hz, "speed_m_s": speed, "noise_mm": 1e3 * noise_m,
            "poses": len(poses), "states": len(arrivals), "dropped": dropped,
            "node_ms_p50": pct(node_ms, 50), "node_ms_p99": pct(node_ms, 99),
            "bus_ms_p50": pct(bus_ms, 50), "bus_ms_p99": pct(bus_ms, 99),
            "vel_rms_pct": rms,
            "met": "yes" if (pct(node_ms, 99) <= STATE_TARGET_MS
                             and rms <= VEL_TARGET_PCT) else "NO"}


def bench_filter(rate_hz: float, speed: float, noise_m: float, seconds: float = 20.0
                 ) -> dict[str, Any]:
    """Run the filter alone on the same flight (no bus, exact sample times)."""
    from lfh_casadi.estimation.mocap import MocapFilter, MocapFilterSettings

    f = MocapFilter(MocapFilterSettings(pos_noise_m=noise_m))
    rng = np.random.default_rng(1)
    errs = []
    for k in range(int(seconds * rate_hz)):
        t = k / rate_hz
        p, v = circle(t, speed)
        f.update(p + rng.normal(0.0, noise_m, 3), int(t * NS))
        e = f.estimate(int(t * NS))
        if e is not None and t > 0.5:
            errs.append(float(np.linalg.norm(e.vel_m_s - v)))
    rms_pct = 100 * float(np.sqrt(np.mean(np.square(errs)))) / speed
    return {"rate_hz": rate_hz, "speed_m_s": speed, "noise_mm": 1e3 * noise_m,
            "vel_rms_pct": rms_pct, "target_pct": VEL_TARGET_PCT,
            "met": "yes" if rms_pct <= VEL_TARGET_PCT else "NO"}


def world_doc(n: int) -> dict[str, Any]:
    """``n`` obstacles around the drone at (0, 0, 1), all within 1.2 m of it."""
    obstacles = []
    for i in range(n):
        a = 2 * np.pi * i / max(n, 1)
        pos = [float(1.0 * np.cos(a)), float(1.0 * np.sin(a)), 1.0]
        kind = ("sphere", "box", "cylinder")[i % 3]
        o: dict[str, Any] = {"name": f"ob{i}", "group": ("person", "tree", "building")[i % 3],
                             "shape": kind}
        if kind == "sphere":
            o["radius"] = 0.2
        elif kind == "box":
            o["half"] = [0.15, 0.15, 0.3]
        else:
            o.update(radius=0.15, half_height=0.4)
        if i % 2:
            o["body"] = f"body{i}"
        else:
            o["position"] = pos
        obstacles.append(o)
    return {"spacing": 0.05, "obstacles": obstacles}


def mocap_process(port: int, n: int, stop: Any) -> None:
    """In its own process, as a mocap node would be: the state and the bodies' poses at 120 Hz."""
    from bridge import messages as M
    from bridge.config import BusSettings, open_session
    from bridge.keys import Keys

    keys = Keys("bench")
    bodies = [o["body"] for o in world_doc(n)["obstacles"] if "body" in o]
    with open_session(BusSettings(connect=(f"tcp/127.0.0.1:{port}",))) as s:
        state_pub = s.declare_publisher(keys.state.key)
        pubs = {b: s.declare_publisher(keys.pose(b).key) for b in bodies}
        k = 0
        t_start = time.monotonic()
        while not stop.is_set():
            k += 1
            time.sleep(max(0.0, t_start + k / 120.0 - time.monotonic()))
            now = time.time_ns()
            state_pub.put(M.encode(M.State(np.array([0.0, 0.0, 1.0]), np.zeros(3),
                                           stamp_ns=now)))
            for body, pub in pubs.items():
                a = 2 * np.pi * int(body[4:]) / n + 0.05 * np.sin(k / 120.0)
                pub.put(M.encode(M.Pose(np.array([np.cos(a), np.sin(a), 1.0]), stamp_ns=now)))


def bench_sdf(n: int, rate_hz: float, seconds: float, port: int) -> dict[str, Any]:
    """One SDF constraint node with ``n`` obstacles over the bus."""
    from bridge import messages as M
    from bridge.config import BusSettings, open_session
    from bridge.keys import Keys
    from bridge.nodes.sdf_constraints import SdfConstraintNode, SdfNodeSettings
    from lfh_casadi.constraints.world import parse_world

    keys = Keys("bench")
    doc = world_doc(n)
    world = parse_world(doc, ("person", "tree", "building"))
    settings = SdfNodeSettings(rate_hz=rate_hz, d_safe=0.1, activation_distance=1.2)
    t_build = time.perf_counter()
    node = SdfConstraintNode(keys, world, settings, BusSettings(listen=port))
    build_s = time.perf_counter() - t_build
    got: list[tuple[float, int]] = []
    last: list[bytes] = []
    with node, open_session(BusSettings(connect=(f"tcp/127.0.0.1:{port}",))) as s:
        # count here, decode the last one only: the bench shares the node's process and GIL
        s.declare_subscriber(keys.constraints.key, lambda x: (
            got.append((time.monotonic(), 0)), last.append(x.payload.to_bytes())))
        import multiprocessing as mp

        ctx = mp.get_context("spawn")
        stop = ctx.Event()
        proc = ctx.Process(target=mocap_process, args=(port, n, stop), daemon=True)
        proc.start()
        wait_for = time.monotonic() + 20.0
        while not got and time.monotonic() < wait_for:
            time.sleep(0.05)
        time.sleep(0.5)
        node.update_times_s.clear()
        node.update_cpu_s.clear()
        n0, t0 = len(got), time.monotonic()
        time.sleep(seconds)
        n1, t1 = len(got), time.monotonic()
        stop.set()
        proc.join(5.0)
    upd = [1e3 * x for x in node.update_times_s]
    cpu = [1e3 * x for x in node.update_cpu_s]
    m = M.decode(keys.constraints.ros_type, last[-1]).constraints.m if last else 0
    p99 = pct(upd, 99)
    return {"obstacles": n, "rows": m, "set_rate_hz": rate_hz,
            "rate_hz": (n1 - n0) / (t1 - t0), "update_ms_p50": pct(upd, 50),
            "update_ms_p99": p99, "update_ms_max": max(upd) if upd else float("nan"),
            "cpu_ms_p50": pct(cpu, 50), "cpu_ms_p99": pct(cpu, 99),
            "build_s": build_s,
            "target_ms_p99": SDF_TARGET_MS if n == 50 else "-",
            "met": ("yes" if p99 <= SDF_TARGET_MS else "NO") if n == 50 else "-"}


def bench_scene(n: int, repeat: int = 200) -> dict[str, Any]:
    """Time the same update without the bus: every body's pose read and applied, the rows.

    The node's own steps (:class:`bridge.nodes.sdf_constraints.PoseTails` on the
    pose payloads, ``WorldScene.set_body_poses``, ``WorldScene.rows``); the
    payloads are encoded outside the timed section, as the bus delivers them.
    """
    from bridge import messages as M
    from bridge.nodes.sdf_constraints import PoseTails
    from lfh_casadi.constraints.sdf import SdfSceneSettings
    from lfh_casadi.constraints.world import parse_world

    doc = world_doc(n)
    scene = parse_world(doc, ("person", "tree", "building")).build(SdfSceneSettings(0.1, 1.2))
    bodies = [o["body"] for o in doc["obstacles"] if "body" in o]
    tails = PoseTails("world")
    x = np.array([0.0, 0.0, 1.0])
    times = []
    for k in range(repeat):
        raws = []
        for b in bodies:
            a = 2 * np.pi * int(b[4:]) / n + 0.05 * np.sin(k / 120.0)
            raws.append(M.encode(M.Pose(np.array([np.cos(a), np.sin(a), 1.0]))))
        t0 = time.perf_counter()
        if raws:
            pose7, _ = tails.read(raws)
            scene.set_body_poses(bodies, pose7[:, 3:], pose7[:, :3])
        rows, _ = scene.rows(x)
        times.append(1e3 * (time.perf_counter() - t0))
    return {"obstacles": n, "rows": rows.m, "update_ms_p50": pct(times, 50),
            "update_ms_p99": pct(times, 99)}


def table(rows: list[dict[str, Any]], title: str) -> str:
    """Return ``rows`` as an aligned text table."""
    cols = list(rows[0])
    cells = [[f"{r[c]:.3g}" if isinstance(r[c], float) else str(r[c]) for c in cols]
             for r in rows]
    width = [max(len(c), *(len(x[i]) for x in cells)) for i, c in enumerate(cols)]
    lines = [title, "  ".join(c.rjust(w) for c, w in zip(cols, width, strict=True))]
    lines += ["  ".join(x.rjust(w) for x, w in zip(r, width, strict=True)) for r in cells]
    return "\n".join(lines)


def bench_video_module() -> Any:
    """Return ``scripts/bench_video.py`` as a module (its functions, not a copy)."""
    import importlib.util

    path = Path(__file__).with_name("bench_video.py")
    spec = importlib.util.spec_from_file_location("bench_video", path)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def bench_video(seconds: float, frames: int = 90, fps: float = 30.0,
                size: tuple[int, int] = (960, 720)) -> list[dict[str, Any]]:
    """Decode rate and end-to-end frame latency of the Tello video (bench_video's rows)."""
    try:
        bv = bench_video_module()
    except ModuleNotFoundError as exc:   # PyAV (the tello extra's av) missing
        return [{"what": f"video skipped: {exc.name} is not installed"}]
    clip = bv.clip_frames(frames, size[0], size[1])
    units = [bv.datagrams(u) for u in bv.encode_clip(clip, int(round(fps)))]
    rows = []
    for what, scale in (("decode", 1.0), ("decode", 0.5)):
        rows.append({"what": what, "scale": scale, **bv.decode_run(units, scale, False)})
    rows.append({"what": "end-to-end", "scale": 1.0,
                 **bv.end_to_end(units, fps, seconds, 1.0)})
    return [{"what": r["what"], "size": f"{size[0]}x{size[1]}", "scale": r["scale"],
             "frames": r["frames"], "frames_s": round(r["fps"], 1),
             "p50_ms": round(r["p50_ms"], 2), "p99_ms": round(r["p99_ms"], 2),
             "max_ms": round(r["max_ms"], 2), "errors": r["errors"]} for r in rows]


def main(argv: list[str] | None = None) -> int:
    """Run the benchmarks, print the tables, optionally write them as JSON."""
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seconds", type=float, default=5.0, help="seconds per bus run (5)")
    p.add_argument("--noise", type=float, default=0.0002, help="pose noise [m] (0.0002)")
    p.add_argument("--speed", type=float, default=1.0, help="drone speed [m/s] (1.0)")
    p.add_argument("--sdf-rate", type=float, default=100.0, help="sdf rate_hz (100)")
    p.add_argument("--no-video", action="store_true", help="leave the video rows out")
    p.add_argument("--json", type=Path, metavar="FILE", help="also write the results here")
    args = p.parse_args(argv)
    state = [bench_mocap_state(r, v, args.noise, args.seconds, free_tcp_port())
             for r, v in ((120.0, args.speed), (240.0, args.speed), (120.0, 0.3))]
    filt = [bench_filter(r, v, args.noise) for r in (120.0, 240.0) for v in (0.3, 1.0, 2.0)]
    sdf = [bench_sdf(n, args.sdf_rate, args.seconds, free_tcp_port()) for n in (1, 10, 50)]
    scene = [bench_scene(n) for n in (1, 10, 50)]
    print(table(state, "mocap pose -> state over the bus (targets: node_ms_p99 <= 2, "
                       "vel_rms_pct <= 5 at 120 Hz, 0.2 mm)"))
    print()
    print(table(filt, "the filter alone, 20 s circles (target: vel_rms_pct <= 5 at every "
                      "speed and rate)"))
    print()
    print(table(sdf, "sdf constraint node (target: update_ms_p99 <= 5 at 50 obstacles)"))
    print()
    print(table(scene, "the same update without the bus (poses read and applied, rows "
                       "computed)"))
    video = [] if args.no_video else bench_video(args.seconds)
    if video:
        print()
        print(table(video, "Tello video, 960x720 H.264 (target: decode frames_s >= 30 at "
                           "scale 1)"))
    if args.json:
        args.json.write_text(json.dumps({"mocap_state": state, "filter": filt, "sdf": sdf,
                                         "scene": scene, "video": video},
                                        indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
