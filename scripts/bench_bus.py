"""Benchmark of the bus at 1 kHz: haptic loop, recorder and a command source as processes.

Starts ``lfh run haptic`` (listening on a loopback port), ``lfh record`` and a
commanded-velocity source (this script with ``--role source``), all separate
processes on 127.0.0.1. The source publishes ``cmd_vel`` at ``--rate`` Hz
(stamped with the wall clock at sending), a state at 100 Hz and two
constraint rows at 30 Hz (a wall the drone flies at, so the QP is active),
and timestamps every ``force`` it receives. Reported:

* ``latency_us``: force receive time minus the stamp of the ``cmd_vel`` it
  answers (the loop copies the stamp), p50 / p99 / max;
* ``force_lost``: commands sent without a force back;
* ``recorder_lost``: loop steps (the loop's last status) without their
  sample in the recording.

Usage::

    python scripts/bench_bus.py [--seconds 60] [--rate 1000] [--json FILE]

JSON: ``{"rate_hz": ..., "latency_us": {"p50": ..., "p99": ..., "max": ...},
"force_lost": n, "recorder_lost": n, ...}``. Targets: p99 <= 1000 us, nothing
lost. On a shared machine latency is noisy: the load average is reported.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

ROBOT = "bench"


def free_port() -> int:
    """Return a loopback TCP port that was free a moment ago."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def source(endpoint: str, seconds: float, rate_hz: float, out: Path) -> int:
    """Run the command source: publish cmd_vel/state/constraints, time the forces."""
    import zenoh

    from bridge import messages as M
    from bridge.config import BusSettings, open_session
    from bridge.keys import Keys
    from lfh_casadi.constraints.rows import ConstraintSet

    sys.setswitchinterval(2e-4)
    M.warm_up()
    keys = Keys(ROBOT)
    rx: list[tuple[int, int]] = []
    lock = threading.Lock()

    def on_force(sample: zenoh.Sample) -> None:
        t = time.time_ns()
        f = M.decode_force(sample.payload.to_bytes())
        with lock:
            rx.append((f.stamp_ns, t))

    rows = ConstraintSet(np.array([0.3, 0.8]), np.array([[-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]]),
                         np.zeros((2, 3, 3)), np.array([0, 1]))
    sent: list[int] = []
    with open_session(BusSettings(connect=[endpoint])) as s:
        sub = s.declare_subscriber(keys.force.key, on_force)
        cmd = s.declare_publisher(keys.cmd_vel.key, express=True)
        state = s.declare_publisher(keys.state.key)
        cons = s.declare_publisher(keys.constraints.key)
        time.sleep(1.0)  # routes settle
        period = 1.0 / rate_hz
        t0 = time.monotonic()
        t_next = t0
        j = 0
        while time.monotonic() - t0 < seconds:
            now_ns = time.time_ns()
            if j % max(1, int(rate_hz / 100)) == 0:
                state.put(M.encode(M.State([0.0, 0.0, 1.0], [0.8, 0.2, 0.0], stamp_ns=now_ns)))
            if j % max(1, int(rate_hz / 30)) == 0:
                cons.put(M.encode(M.ConstraintArray(rows, now_ns)))
            stamp = time.time_ns()
            cmd.put(M.encode(M.VelocityCommand([1.5, 0.5, 0.0], stamp_ns=stamp)))
            sent.append(stamp)
            j += 1
            t_next += period
            delay = t_next - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            elif delay < -0.1:
                t_next = time.monotonic()
        elapsed = time.monotonic() - t0
        time.sleep(0.5)  # the last forces come back
        sub.undeclare()
    with lock:
        got = dict(rx)
    lat = np.array([(got[t] - t) * 1e-3 for t in sent if t in got])
    per_s = int(round(rate_hz))
    by_second = [np.array([(got[t] - t) * 1e-3 for t in sent[i:i + per_s] if t in got])
                 for i in range(0, len(sent), per_s)]
    out.write_text(json.dumps({
        "p99_us_per_second": [round(float(np.percentile(x, 99))) if x.size else None
                              for x in by_second],
        "sent": len(sent), "elapsed_s": elapsed, "received": len(lat),
        "latency_us": {"p50": float(np.percentile(lat, 50)) if lat.size else None,
                       "p99": float(np.percentile(lat, 99)) if lat.size else None,
                       "max": float(lat.max()) if lat.size else None}}))
    return 0


def recording_counts(path: Path) -> tuple[int, int, int | None, list[dict[str, int]]]:
    """Return unique sample seqs, first seq, the loop's last 'steps' counter, its step timings."""
    from bridge import messages as M
    from bridge import recording as R

    seqs: set[int] = set()
    steps = None
    timing = []
    for m in R.read_messages(path):
        if m.key.endswith("/sample"):
            seqs.add(M.decode_sample(m.data).seq)
        elif m.key.endswith("/status/haptic"):
            c = M.decode_status(m.data).counters
            steps = c.get("steps", steps)
            if "timing/step_us_p99" in c:
                timing.append({k.split("/")[-1]: v for k, v in c.items()
                               if k.startswith("timing/")})
    return len(seqs), (min(seqs) if seqs else -1), steps, timing


def stop(proc: subprocess.Popen, timeout_s: float = 15.0) -> int:
    """SIGINT a child, wait, kill if needed."""
    if proc.poll() is None:
        proc.send_signal(signal.SIGINT)
    try:
        return proc.wait(timeout_s)
    except subprocess.TimeoutExpired:
        proc.kill()
        return proc.wait()


def main(argv: list[str] | None = None) -> int:
    """Run the benchmark (or, with ``--role source``, the command source)."""
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seconds", type=float, default=60.0, help="measured duration (60 s)")
    p.add_argument("--rate", type=float, default=1000.0, help="command rate [Hz] (1000)")
    p.add_argument("--json", type=Path, help="write the result as JSON here")
    p.add_argument("--role", choices=["bench", "source"], default="bench", help=argparse.SUPPRESS)
    p.add_argument("--endpoint", help=argparse.SUPPRESS)
    p.add_argument("--out", type=Path, help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.role == "source":
        return source(args.endpoint, args.seconds, args.rate, args.out)

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    py = sys.executable
    with tempfile.TemporaryDirectory(prefix="lfh-bench-") as tmp:
        tmp_p = Path(tmp)
        rec_path = tmp_p / "bench-rec"
        env = {**os.environ, "PYTHONUNBUFFERED": "1"}
        haptic = subprocess.Popen([py, "-m", "lfh_casadi.cli.run", "haptic", "--robot", ROBOT,
                                   "--listen", endpoint], env=env, start_new_session=True)
        from lfh_casadi.cli.up import wait_for_port

        if not wait_for_port(endpoint, 60):
            stop(haptic)
            print("bench_bus: the haptic loop did not start", file=sys.stderr)
            return 1
        recorder = subprocess.Popen([py, "-m", "lfh_casadi.cli.record", str(rec_path),
                                     "--robot", ROBOT, "--connect", endpoint], env=env,
                                    start_new_session=True)
        t_end = time.monotonic() + 30
        while not rec_path.exists() and time.monotonic() < t_end:
            time.sleep(0.1)
        time.sleep(1.0)
        res_file = tmp_p / "source.json"
        load0 = os.getloadavg()
        src = subprocess.run([py, __file__, "--role", "source", "--endpoint", endpoint,
                              "--seconds", str(args.seconds), "--rate", str(args.rate),
                              "--out", str(res_file)], env=env,
                             timeout=args.seconds + 120)
        load1 = os.getloadavg()
        stop(haptic)
        time.sleep(0.5)
        stop(recorder)
        if src.returncode != 0 or not res_file.exists():
            print("bench_bus: the source failed", file=sys.stderr)
            return 1
        res = json.loads(res_file.read_text())
        recorded, first_seq, steps, timing = recording_counts(rec_path)
    steps = steps if steps is not None else recorded
    result = {
        "rate_hz": res["sent"] / res["elapsed_s"],
        "latency_us": res["latency_us"],
        "latency_p99_us_per_second": res["p99_us_per_second"],
        "force_lost": res["sent"] - res["received"],
        "recorder_lost": steps - recorded,
        "seconds": res["elapsed_s"],
        "commands_sent": res["sent"],
        "loop_steps": steps,
        "samples_recorded": recorded,
        "first_recorded_seq": first_seq,
        "loop_step_us_per_second": timing,
        "loadavg_1m_start_end": [round(load0[0], 2), round(load1[0], 2)],
        "cpus": os.cpu_count(),
        "targets": {"p99_us": 1000, "lost": 0},
    }
    text = json.dumps(result, indent=1)
    print(text)
    if args.json:
        args.json.write_text(text + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
