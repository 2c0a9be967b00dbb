"""Benchmark of the haptic tick: the C servo in the HD scheduler vs the Python callback + bus loop.

Both paths run against the stand-in HD library (``tests/support/peers/fake_hd.c``,
compiled here), whose scheduler thread runs at 1 kHz at real-time priority
(``SCHED_FIFO``) when the process may use it, as the real one runs, and logs
every tick by its own clock: when it started and ended, the stylus it handed
out, the force it was given. The stylus jumps between the neutral point (no
command, no force) and 25 mm towards a wall (0.95 N back) every 0.1 s.

* ``servo``: :class:`drivers.devices.servo_device.ServoHapticsDevice`, the C
  servo scheduled with ``hdScheduleAsynchronous``; a Python thread of the
  device process feeds it a state (100 Hz) and the wall (30 Hz).
* ``bus_path``: today's path, as ``lfh run touch`` + ``lfh run haptic`` run:
  :class:`drivers.devices.haptic.OpenHapticsDevice` (a Python ctypes servo
  callback) in a :class:`drivers.devices.node.DeviceNode` that publishes
  ``cmd_vel`` over Zenoh on 127.0.0.1 to a
  :class:`bridge.nodes.haptic.HapticLoop` in another process, which answers
  with ``force``; this script publishes the state and the wall to it.

* ``scheduler_only`` (a reference row): the fake scheduler with no
  callback, i.e. what the scheduler's timing allows any 1 kHz callback.
* ``scheduler_sleep`` (a reference row): the same, sleeping through the
  whole period: what this machine's timer wake-ups allow a thread that
  sleeps until each deadline.

The stand-in scheduler sleeps until ``--spin-us`` (500 us) before each tick
and busy-waits the rest, as a scheduler paced by its device does not
depend on how fast an idle CPU wakes up: on this virtual machine a thread
asleep through the period wakes up to ~1 ms late on some ticks (the
hypervisor halts the idle vCPU), which the ``scheduler_sleep`` row shows.

Conditions: ``idle``; ``cpu_load`` (two CPU-bound processes on this machine);
``gil_held`` (a Python thread of the device process holds the GIL:
``sys.setswitchinterval(0.5)`` and a busy loop). ``stale_s`` is 5 s in both
paths so that a feeder starved by the GIL (each of its ctypes calls waits for
the GIL again, up to 0.5 s) does not zero the force; the stale ramp itself is
tested in tests/drivers/devices/test_servo_device.py.

Measured from the fake scheduler's log:

* ``tick_us``: duration of the servo callback (HD frame, stylus, force;
  for the servo path also the whole ``lfh_servo_tick``; for today's path
  also the wait for the GIL); ``servo_compute_us``: the C servo's own
  ``tick_ns`` (servo path only);
* ``period_jitter_us``: ``|period - 1 ms|`` of the scheduler's ticks;
* ``missed_ticks``: ticks the scheduler could not start on time
  (``round(period / 1 ms) - 1`` for each period > 1.5 ms); ``ticks``;
* ``stylus_to_force_ms``: from the first tick that read the stylus past
  the band (a step towards the wall) to the first force set that answers it
  (``|F|`` past half of its 0.95 N; steps back are not used, since a
  watchdog's zero force would answer them too); ``unanswered`` steps got no
  answer before the next step towards the wall.

Usage::

    python scripts/bench_servo.py [--seconds 8] [--spin-us 500] [--json FILE]

Targets: tick p99 <= 15 us in every condition; 0 missed ticks (over 20 s)
in ``idle`` and ``gil_held``; stylus-to-force <= 1 ms. The machine may be
shared: the load average is printed.
"""

from __future__ import annotations

import argparse
import ctypes
import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
FAKE_HD_C = ROOT / "tests" / "support" / "peers" / "fake_hd.c"
ROBOT = "bench"
CONDITIONS = ("idle", "cpu_load", "gil_held")
PATHS = ("servo", "bus_path")
#: the fake scheduler alone (no callback): what this machine's timer wake-ups allow
BASELINE = "scheduler_only"
#: the same with the scheduler sleeping through the whole period (no busy tail)
SLEEP_BASELINE = "scheduler_sleep"
BASELINES = (BASELINE, SLEEP_BASELINE)
#: the stand-in scheduler's default busy tail before each tick [us] (--spin-us)
SPIN_US = 500.0
STALE_S = 5.0
STYLUS_A = (0.0, 0.0, 0.0)        # neutral: no command, no force
STYLUS_B = (0.0, 0.0, -30.0)      # 25 mm past the dead band, towards the wall
HALF_PERIOD_S = 0.1
FORCE_B_N = 0.95                  # k_f (u_ref - k1 h) = 1 * (0.5 / 0.5 - 0.05)
LOG_FIELDS = 12
PERIOD_S = 1e-3
#: this device process's busy tail [s] (set by --spin-us before the device runs)
_SPIN_S = [SPIN_US * 1e-6]


# ---------------------------------------------------------------- the device process


def _fake(path: Path, capacity: int) -> ctypes.CDLL:
    fake = ctypes.CDLL(str(path))
    fake.fake_hd_set_spin.argtypes = [ctypes.c_double]
    fake.fake_hd_set_spin(_SPIN_S[0])
    d3 = ctypes.c_double * 3
    fake.fake_hd_square.argtypes = [d3, d3, ctypes.c_double]
    fake.fake_hd_set_realtime.argtypes = [ctypes.c_int]
    fake.fake_hd_log_start.argtypes = [ctypes.c_long]
    fake.fake_hd_log_read.argtypes = [ctypes.c_void_p, ctypes.c_long]
    fake.fake_hd_log_read.restype = ctypes.c_long
    fake.fake_hd_set_realtime(80)
    if fake.fake_hd_log_start(capacity) != 0:
        raise RuntimeError("fake_hd_log_start failed")
    fake.fake_hd_square(d3(*STYLUS_A), d3(*STYLUS_B), HALF_PERIOD_S)
    return fake


def _hold_gil(until: float) -> threading.Thread:
    """Start a thread that holds the GIL until ``until`` (switch interval 0.5 s meanwhile)."""
    def spin() -> None:
        while time.monotonic() < until:
            pass

    sys.setswitchinterval(0.5)
    t = threading.Thread(target=spin, daemon=True)
    t.start()
    return t


def _wall() -> Any:
    from lfh_casadi.constraints.rows import ConstraintSet

    return ConstraintSet(np.array([0.05]), np.array([[-1.0, 0.0, 0.0]]), np.zeros((1, 3, 3)),
                         np.array([0]))


def _measure(cond: str, seconds: float) -> tuple[float, float]:
    """Wait out ``seconds`` (holding the GIL in a thread for ``gil_held``); the window."""
    t0 = time.monotonic()
    t1 = t0 + seconds
    if cond == "gil_held":
        _hold_gil(t1).join()
        sys.setswitchinterval(0.005)
    else:
        time.sleep(seconds)
    return t0, time.monotonic()


def device_servo(fake_path: Path, cond: str, seconds: float) -> dict[str, Any]:
    """Run the C servo in the fake HD scheduler; return the log, its window, the tick times."""
    from drivers.devices.servo_device import ServoHapticsDevice
    from lfh_casadi.loop.servo import Servo, ServoSettings
    from lfh_casadi.loop.stylus import StylusMapping

    fake = _fake(fake_path, int((seconds + 10) * 1000))
    settings = ServoSettings(dim=3, m_max=16, stale_s=STALE_S, ring_capacity=1 << 16)
    servo = Servo(settings, StylusMapping())
    wall, stop = _wall(), threading.Event()
    zero = np.zeros(3)

    def feed() -> None:
        k = 0
        while not stop.is_set():
            now = time.monotonic()
            servo.set_state(zero, zero, now)
            if k % 3 == 0:
                servo.set_rows(wall, now, zero)
            k += 1
            stop.wait(0.01)

    feeder = threading.Thread(target=feed, daemon=True)
    feeder.start()
    with ServoHapticsDevice(servo, fake_path) as dev:
        time.sleep(1.0)
        servo.drain()
        t0, t1 = _measure(cond, seconds)
        rec = servo.drain()
        compute = rec["tick_ns"][(rec["t"] >= t0) & (rec["t"] <= t1)] * 1e-3
        realtime = dev.runner_stats().realtime
    stop.set()
    feeder.join()
    servo.close()
    return {"log": _log(fake), "window": (t0, t1), "servo_compute_us": compute,
            "realtime": realtime, "fake_realtime": fake.fake_hd_realtime()}


def device_baseline(fake_path: Path, cond: str, seconds: float) -> dict[str, Any]:
    """Run the fake HD scheduler with no callback: the machine's own timer wake-ups."""
    fake = _fake(fake_path, int((seconds + 10) * 1000))
    fake.hdInitDevice.argtypes = [ctypes.c_char_p]
    fake.hdDisableDevice.argtypes = [ctypes.c_uint]
    h = fake.hdInitDevice(None)
    fake.hdStartScheduler()
    try:
        time.sleep(0.5)
        t0, t1 = _measure(cond, seconds)
    finally:
        fake.hdStopScheduler()
        fake.hdDisableDevice(h)
    return {"log": _log(fake), "window": (t0, t1), "servo_compute_us": None,
            "realtime": None, "fake_realtime": fake.fake_hd_realtime()}


def device_bus(fake_path: Path, cond: str, seconds: float, endpoint: str) -> dict[str, Any]:
    """Today's device node: the Python servo callback, cmd_vel out and force in over Zenoh."""
    from bridge import messages as M
    from bridge.config import BusSettings
    from bridge.keys import Keys
    from drivers.devices.haptic import OpenHapticsDevice
    from drivers.devices.node import DeviceNode, DeviceNodeSettings

    M.warm_up()
    fake = _fake(fake_path, int((seconds + 10) * 1000))
    dev = OpenHapticsDevice(fake_path, max_force_n=3.0, force_timeout_s=0.05)
    node = DeviceNode(Keys(ROBOT), dev, DeviceNodeSettings(rate_hz=1000.0),
                      BusSettings(connect=[endpoint]))
    node.start()
    try:
        time.sleep(2.0)  # routes settle, the loop answers
        t0, t1 = _measure(cond, seconds)
    finally:
        node.stop()
    return {"log": _log(fake), "window": (t0, t1), "servo_compute_us": None,
            "realtime": None, "fake_realtime": fake.fake_hd_realtime()}


def _log(fake: ctypes.CDLL) -> np.ndarray:
    out = np.zeros((1 << 20, LOG_FIELDS))
    n = fake.fake_hd_log_read(out.ctypes.data, out.shape[0])
    return out[:n].copy()


# ---------------------------------------------------------------- analysis


def _pct(x: np.ndarray, q: float) -> float | None:
    return float(np.percentile(x, q)) if x.size else None


def analyse(log: np.ndarray, window: tuple[float, float],
            compute_us: np.ndarray | None) -> dict[str, Any]:
    """Return the metrics of one run from the fake scheduler's log (see the module docstring)."""
    t0, t1 = window
    w = log[(log[:, 0] >= t0) & (log[:, 0] <= t1)]
    start, end = w[:, 0], w[:, 1]
    tick_us = (end - start) * 1e6
    periods = np.diff(start)
    missed = int(sum(max(0, int(round(p / PERIOD_S)) - 1) for p in periods if p > 1.5 * PERIOD_S))
    # stylus steps: the first tick that read the new position, the first force that answers it
    pos_t, pos_z, f_t = w[:, 2], w[:, 5], w[:, 6]
    f_norm = np.linalg.norm(w[:, 7:10], axis=1)
    read = np.isfinite(pos_t)
    idx = np.flatnonzero(read)
    # only the steps towards the wall: a zero force can also come from a watchdog
    steps = [i for a, i in zip(idx[:-1], idx[1:], strict=True)
             if pos_z[i] != pos_z[a] and pos_z[i] == STYLUS_B[2]]
    lat, unanswered = [], 0
    for k, i in enumerate(steps):
        stop = steps[k + 1] if k + 1 < len(steps) else len(w)
        j = np.flatnonzero(np.isfinite(f_t[i:stop]) & (f_norm[i:stop] > FORCE_B_N / 2))
        if j.size:
            lat.append((f_t[i + j[0]] - pos_t[i]) * 1e3)
        else:
            unanswered += 1
    lat_a = np.array(lat)
    out: dict[str, Any] = {
        "tick_us": {"p50": _pct(tick_us, 50), "p99": _pct(tick_us, 99),
                    "max": float(tick_us.max()) if tick_us.size else None},
        "period_jitter_us": {"p99": _pct(np.abs(periods - PERIOD_S) * 1e6, 99)},
        "missed_ticks": missed,
        "ticks": int(len(w)),
        "stylus_to_force_ms": {"p50": _pct(lat_a, 50), "p99": _pct(lat_a, 99),
                               "steps": len(steps), "unanswered": unanswered},
        "seconds": t1 - t0,
    }
    if compute_us is not None:
        out["servo_compute_us"] = {"p50": _pct(compute_us, 50), "p99": _pct(compute_us, 99),
                                   "max": float(compute_us.max()) if compute_us.size else None}
    return out


# ---------------------------------------------------------------- the bus side


def haptic_loop(endpoint: str) -> int:
    """Run the bus haptic loop (the node of ``lfh run haptic``) until SIGINT."""
    from bridge import messages as M
    from bridge.config import BusSettings
    from bridge.keys import Keys
    from bridge.nodes.haptic import HapticLoop, HapticSettings

    gains = M.Gains(["wall"], np.array([1.0]), np.array([2.0]), "nominal", 0)
    loop = HapticLoop(Keys(ROBOT), gains, HapticSettings(stale_s=STALE_S),
                      BusSettings(listen=[endpoint]))
    stop = threading.Event()
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    loop.start()
    stop.wait()
    loop.stop()
    return 0


class Source:
    """The bus loop's feeder (in the benchmark's process): a still drone and the wall."""

    def __init__(self, endpoint: str) -> None:
        from bridge import messages as M
        from bridge.config import BusSettings, open_session
        from bridge.keys import Keys

        self._stop = threading.Event()
        keys = Keys(ROBOT)
        wall = _wall()

        def run() -> None:
            with open_session(BusSettings(connect=[endpoint])) as s:
                state = s.declare_publisher(keys.state.key)
                cons = s.declare_publisher(keys.constraints.key)
                k = 0
                while not self._stop.is_set():
                    now = time.time_ns()
                    state.put(M.encode(M.State([0.0, 0.0, 0.0], [0.0, 0.0, 0.0],
                                               stamp_ns=now)))
                    if k % 3 == 0:
                        cons.put(M.encode(M.ConstraintArray(wall, now)))
                    k += 1
                    self._stop.wait(0.01)

        self._thread = threading.Thread(target=run, daemon=True)
        self._thread.start()

    def stop(self) -> None:
        """Stop publishing."""
        self._stop.set()
        self._thread.join(10)


def _stop(proc: subprocess.Popen, timeout_s: float = 15.0) -> None:
    if proc.poll() is None:
        proc.send_signal(signal.SIGINT)
    try:
        proc.wait(timeout_s)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()


def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


# ---------------------------------------------------------------- the benchmark


def run_one(path: str, cond: str, seconds: float, fake: Path, tmp: Path,
            spin_us: float = SPIN_US) -> dict[str, Any]:
    """One (path, condition): its device process, and for the bus path the loop and source."""
    py, env = sys.executable, {**os.environ, "PYTHONUNBUFFERED": "1"}
    hogs = []
    if cond == "cpu_load":
        hogs = [subprocess.Popen([py, "-c", "while True: pass"]) for _ in range(2)]
    loop = source = None
    endpoint = f"tcp/127.0.0.1:{_free_port()}"
    try:
        if path == "bus_path":
            loop = subprocess.Popen([py, __file__, "--role", "haptic", "--endpoint", endpoint],
                                    env=env, start_new_session=True)
            from lfh_casadi.cli.up import wait_for_port

            if not wait_for_port(endpoint, 60):
                raise RuntimeError("the haptic loop did not start")
            source = Source(endpoint)
        out = tmp / f"{path}-{cond}.npz"
        subprocess.run([py, __file__, "--role", "device", "--path", path, "--cond", cond,
                        "--seconds", str(seconds), "--fake", str(fake), "--endpoint", endpoint,
                        "--out", str(out),
                        "--spin-us", str(0.0 if path == SLEEP_BASELINE else spin_us)],
                       env=env, check=True, timeout=seconds + 120)
    finally:
        if source is not None:
            source.stop()
        if loop is not None:
            _stop(loop)
        for h in hogs:
            h.kill()
            h.wait()
    data = np.load(out, allow_pickle=False)
    compute = data["servo_compute_us"] if data["servo_compute_us"].size else None
    res = analyse(data["log"], tuple(data["window"]), compute)
    res["scheduler_realtime"] = bool(data["fake_realtime"] == 1)
    return res


def _fmt(v: float | None, nd: int = 1) -> str:
    return "-" if v is None else f"{v:.{nd}f}"


def table(result: dict[str, Any]) -> str:
    """Return the side-by-side table with the targets."""
    rows = [f"{'path':14} {'condition':9} {'tick p50/p99/max us':>26} {'compute p99':>11} "
            f"{'jitter p99 us':>13} {'missed/ticks':>13} {'stylus->force p50/p99 ms':>25}  "
            "targets"]
    for path in (*PATHS, *BASELINES):
        for cond in CONDITIONS:
            r = result[path].get(cond)
            if r is None:
                continue
            t, s = r["tick_us"], r["stylus_to_force_ms"]
            ok_tick = t["p99"] is not None and t["p99"] <= 15.0
            ok_miss = cond == "cpu_load" or r["missed_ticks"] == 0
            ok_lat = s["p99"] is not None and s["p99"] <= 1.0 and s["unanswered"] == 0
            checks = (("tick", ok_tick), ("missed", ok_miss), ("latency", ok_lat))
            if path in BASELINES:
                checks = (("missed", ok_miss),)
            marks = " ".join(f"{n}:{'ok' if ok else 'MISS'}" for n, ok in checks)
            un = f" ({s['unanswered']} unanswered)" if s["unanswered"] else ""
            comp = r.get("servo_compute_us", {}).get("p99")
            rows.append(f"{path:14} {cond:9} {_fmt(t['p50']):>8}/{_fmt(t['p99']):>9}/"
                        f"{_fmt(t['max'], 0):>7} {_fmt(comp):>11} "
                        f"{_fmt(r['period_jitter_us']['p99']):>13} "
                        f"{r['missed_ticks']:>6}/{r['ticks']:<6} "
                        f"{_fmt(s['p50'], 3):>12}/{_fmt(s['p99'], 3):<12}  {marks}{un}")
    return "\n".join(rows)


def main(argv: list[str] | None = None) -> int:
    """Run the benchmark (or one of its roles)."""
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seconds", type=float, default=8.0,
                   help="measured seconds per path and condition (8; the targets speak of 20)")
    p.add_argument("--json", type=Path, help="write the result as JSON here")
    p.add_argument("--conditions", default=",".join(CONDITIONS),
                   help=f"comma-separated subset of {','.join(CONDITIONS)}")
    p.add_argument("--role", choices=["bench", "device", "haptic"], default="bench",
                   help=argparse.SUPPRESS)
    p.add_argument("--spin-us", type=float, default=SPIN_US,
                   help="the stand-in scheduler sleeps until this long before each tick and "
                        f"busy-waits the rest (default {SPIN_US:g}; 0: sleeps the whole period; "
                        f"the {SLEEP_BASELINE} row always uses 0)")
    p.add_argument("--path", choices=(*PATHS, *BASELINES), help=argparse.SUPPRESS)
    p.add_argument("--cond", choices=CONDITIONS, help=argparse.SUPPRESS)
    p.add_argument("--fake", type=Path, help=argparse.SUPPRESS)
    p.add_argument("--endpoint", help=argparse.SUPPRESS)
    p.add_argument("--out", type=Path, help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.role == "haptic":
        return haptic_loop(args.endpoint)
    if args.role == "device":
        _SPIN_S[0] = args.spin_us * 1e-6
        if args.path == "servo":
            d = device_servo(args.fake, args.cond, args.seconds)
        elif args.path in BASELINES:
            d = device_baseline(args.fake, args.cond, args.seconds)
        else:
            d = device_bus(args.fake, args.cond, args.seconds, args.endpoint)
        comp = d["servo_compute_us"]
        np.savez(args.out, log=d["log"], window=np.array(d["window"]),
                 servo_compute_us=np.zeros(0) if comp is None else comp,
                 fake_realtime=np.array(d["fake_realtime"]))
        return 0

    conds = [c for c in args.conditions.split(",") if c]
    bad = [c for c in conds if c not in CONDITIONS]
    if bad:
        p.error(f"--conditions: unknown {bad}; expected a subset of {','.join(CONDITIONS)}")
    if not (0.0 <= args.spin_us < 1000.0):
        p.error(f"--spin-us: expected 0 <= spin < 1000 us (one period), got {args.spin_us}")
    if not (args.seconds > 0):
        p.error(f"--seconds: expected a duration > 0, got {args.seconds}")
    cc = shutil.which("cc") or shutil.which("gcc")
    if cc is None:
        print("bench_servo: needs a C compiler (cc or gcc) for the stand-in HD library",
              file=sys.stderr)
        return 1
    from lfh_casadi.qp import backend_c

    backend_c.build_cached(3, 16)  # built once, before any timing
    result: dict[str, Any] = {"servo": {}, "bus_path": {}, BASELINE: {}, SLEEP_BASELINE: {}}
    load0 = os.getloadavg()
    with tempfile.TemporaryDirectory(prefix="lfh-bench-servo-") as tmp:
        tmp_p = Path(tmp)
        fake = tmp_p / "libfakehd.so"
        subprocess.run([cc, "-shared", "-fPIC", "-O2", "-pthread", "-o", str(fake),
                        str(FAKE_HD_C), "-lm"], check=True)
        for cond in conds:
            for path in (*PATHS, *BASELINES):
                print(f"bench_servo: {path} / {cond} ({args.seconds:g} s) ...", file=sys.stderr)
                result[path][cond] = run_one(path, cond, args.seconds, fake, tmp_p,
                                             args.spin_us)
    load1 = os.getloadavg()
    result["machine"] = {"cpus": os.cpu_count(),
                         "loadavg_1m_start_end": [round(load0[0], 2), round(load1[0], 2)],
                         "seconds_per_run": args.seconds, "stale_s": STALE_S,
                         "scheduler_spin_us": args.spin_us}
    print(table(result))
    print(f"load average (1 min) {load0[0]:.2f} -> {load1[0]:.2f} on {os.cpu_count()} CPUs; "
          f"scheduler SCHED_FIFO: "
          f"{all(r.get('scheduler_realtime') for p_ in PATHS for r in result[p_].values())}; "
          f"{BASELINE}: the fake scheduler with no callback; {SLEEP_BASELINE}: the same "
          f"sleeping through each period (the machine's own timer wake-ups); the others "
          f"busy-wait the last {args.spin_us:g} us before each tick; "
          "tick = the servo callback's duration (incl. the GIL wait on today's path); "
          "compute = the C servo's own tick_ns")
    if args.json:
        args.json.write_text(json.dumps(result, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
