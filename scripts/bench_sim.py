"""Simulator speed: physics steps/s, rendered frames/s, and the haptic loop versus real time.

Prints, for the demo world: MuJoCo steps per second (no rendering), the SDF
and FPV scenarios' full haptic-loop steps per second (operator, constraint
rows, compiled CBF-QP force, physics; FPV renders depth+labels at the camera
rate), and RGB and depth+label frames per second at 96x72 and a larger size.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from drivers.sim.mujoco_sim import MujocoDroneSim, SimSettings
from drivers.sim.world import CameraSpec, default_world
from lfh_casadi.scripted.operator import ScriptedOperator, record_flight


def _rate(fn, n: int) -> float:
    fn()                                   # warm-up
    t0 = time.perf_counter()
    for _ in range(n):
        fn()
    return n / (time.perf_counter() - t0)


def main() -> None:
    """Run the benchmark and print a table."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=150, help="frames per render measurement")
    ap.add_argument("--seconds", type=float, default=10.0, help="simulated seconds per loop run")
    ap.add_argument("--large", default="320x240", help="larger image size WxH")
    args = ap.parse_args()
    world = default_world()
    lw, lh = (int(v) for v in args.large.split("x"))
    print(f"{'measurement':<52} {'rate':>10}  {'x real time':>11}")
    for dt, every in ((0.02, 2), (0.01, 4)):
        settings = SimSettings(dt=dt, physics_substeps=round(dt / 0.002), camera_every=every)
        for source in ("sdf", "fpv"):
            with MujocoDroneSim(world, source, settings) as sim:
                if source == "sdf":
                    sim.reset(0)
                    cmd = np.array([1.0, 0.2, 0.0])
                    r = _rate(lambda sim=sim, cmd=cmd: sim.step(cmd), 2000)
                    label = f"physics step only (dt {dt} s, {settings.physics_substeps} substeps)"
                    print(f"{label:<52} {r:8.0f}/s  {r * dt:10.1f}x")
                n = int(args.seconds / dt)
                theta = np.tile([[1.0, 2.0]], (len(world.group_names), 1))
                t0 = time.perf_counter()
                state = sim.reset(0)
                record_flight(sim, state, ScriptedOperator(world.waypoints), theta, n, dt=dt,
                              dt_ref=0.5, k_f=1.0, m_max=8, group_names=world.group_names)
                wall = time.perf_counter() - t0
                cam = f", camera {settings.camera_rate_hz:.0f} Hz" if source == "fpv" else ""
                label = f"haptic loop, {source.upper()} (dt {dt} s{cam})"
                print(f"{label:<52} {n / wall:8.0f}/s  {n * dt / wall:10.1f}x")
    for w, h in ((96, 72), (lw, lh)):
        settings = SimSettings(camera=CameraSpec(width=w, height=h))
        with MujocoDroneSim(world, "fpv", settings) as sim:
            sim.reset(0)
            r_rgb = _rate(lambda: sim.renderer.rgb(sim.data), args.frames)
            r_dl = _rate(lambda: sim.renderer.depth_and_geoms(sim.data), args.frames)
            r_fpv = _rate(lambda: sim._capture(), args.frames)
        rate = settings.camera_rate_hz
        print(f"{f'RGB frames {w}x{h}':<52} {r_rgb:8.0f}/s  {r_rgb / rate:10.1f}x")
        print(f"{f'depth+label frames {w}x{h} (one pass)':<52} {r_dl:8.0f}/s  {r_dl / rate:10.1f}x")
        label = f"depth+label frame + FPV rows {w}x{h}"
        print(f"{label:<52} {r_fpv:8.0f}/s  {r_fpv / rate:10.1f}x")
    print(f"(x real time of frames: versus a {SimSettings().camera_rate_hz:.0f} Hz camera)")


if __name__ == "__main__":
    main()
