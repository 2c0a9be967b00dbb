"""What the live view costs the rig: the sim rig with and without ``lfh run foxglove`` attached.

Starts the bundled simulated rig (``lfh up``: simulator, scripted stylus
with the servo loop at 1 kHz, recorder; own loopback port and robot id) and
alternates windows of ``--seconds`` without the viewer and with it: ``lfh run
foxglove`` as its own process plus a WebSocket client (``websockets``, the
Foxglove protocol) subscribed to every channel it advertises, as Foxglove
would be. Off and on windows alternate (``--rounds`` of each), so slow drifts
of a shared machine's load fall on both. Per window:

* ``step_hz``: the haptic loop's steps per second (``status/haptic`` rate
  ``step``, one force per step), mean over the window;
* ``step_p99_us``: the loop step's p99 [µs] (``status/haptic`` counter
  ``timing/step_us_p99`` of the remote loop), median over the window; nan
  for the servo loop, whose ticks are counted instead:
* ``servo_missed``: ticks the servo's timer missed in the window
  (``status/haptic`` counter ``servo/missed``; nan for the remote loop);
* ``recorded_samples_hz``: ``sample`` messages in the recording whose log
  time falls in the window, per second;
* ``samples_missing``: samples lost before the recorder (``status/recorder``
  counter ``samples/missing``, increase over the window);
* ``viewer_frames_hz`` / ``client_msgs_hz``: the viewer's frame rate and the
  messages the client received per second (on windows only);
* ``viewer_cpu_pct``: CPU time the viewer process used over the window, in
  percent of one CPU (what it takes from the rig on a shared machine).

Usage::

    python scripts/bench_foxglove.py [--seconds 10] [--rounds 2] [--json FILE]

Prints one table (mean of each kind of window) and the ratio on/off. Target:
ratios within a few percent of 1 and no sample missing with the viewer on.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import socket
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
ROBOT = "fxbench"


def free_port() -> int:
    """Return a TCP port on 127.0.0.1 that was free a moment ago."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def lfh(*args: str) -> list[str]:
    """Return the command line of ``lfh ARGS`` with this interpreter."""
    return [sys.executable, "-m", "lfh_casadi.cli.main", *args]


class StatusLog:
    """Every ``status/*`` message of the robot, with its receive time."""

    def __init__(self, endpoint: str) -> None:
        from bridge.config import BusSettings, open_session
        from bridge.keys import Keys

        self.items: list[tuple[int, object]] = []
        self._lock = threading.Lock()
        self._cm = open_session(BusSettings(connect=(endpoint,)).to_zenoh())
        self._session = self._cm.__enter__()
        self._sub = self._session.declare_subscriber(Keys(ROBOT).family("status"), self._on)

    def _on(self, sample: object) -> None:
        from bridge import messages as M

        msg = M.decode(M.Status.ros_type, sample.payload.to_bytes())
        with self._lock:
            self.items.append((time.time_ns(), msg))

    def window(self, node: str, t0: int, t1: int) -> list:
        """Status messages of ``node`` received in ``[t0, t1)``."""
        with self._lock:
            return [m for t, m in self.items if t0 <= t < t1 and m.node == node]

    def close(self) -> None:
        """Close the session."""
        self._sub.undeclare()
        self._cm.__exit__(None, None, None)


class Client:
    """A Foxglove WebSocket client subscribed to every advertised channel, counting messages."""

    def __init__(self, port: int) -> None:
        self.port = port
        self.messages = 0
        self.channels = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=lambda: asyncio.run(self._main()), daemon=True)

    async def _main(self) -> None:
        import websockets

        async with websockets.connect(f"ws://127.0.0.1:{self.port}",
                                      subprotocols=["foxglove.sdk.v1"], max_size=None) as ws:
            while not self._stop.is_set():
                try:
                    frame = await asyncio.wait_for(ws.recv(), 0.2)
                except asyncio.TimeoutError:
                    continue
                if isinstance(frame, str):
                    msg = json.loads(frame)
                    if msg["op"] == "advertise":
                        subs = [{"id": c["id"], "channelId": c["id"]} for c in msg["channels"]]
                        self.channels += len(subs)
                        await ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))
                else:
                    self.messages += 1

    def start(self) -> None:
        """Connect and subscribe (in a thread)."""
        self._thread.start()

    def stop(self) -> None:
        """Disconnect."""
        self._stop.set()
        self._thread.join(5)


def cpu_seconds(pid: int) -> float:
    """Return the CPU time (user + system) a process has used so far [s] (Linux /proc)."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except OSError:
        return float("nan")
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def wait_port(port: int, timeout_s: float) -> bool:
    """Whether 127.0.0.1:port accepts a TCP connection within ``timeout_s``."""
    t_end = time.monotonic() + timeout_s
    while time.monotonic() < t_end:
        try:
            with socket.create_connection(("127.0.0.1", port), timeout=0.2):
                return True
        except OSError:
            time.sleep(0.2)
    return False


def stop(proc: subprocess.Popen) -> None:
    """SIGINT, then wait (bounded), then kill."""
    if proc.poll() is None:
        proc.send_signal(2)
    try:
        proc.wait(30)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait(5)


def measure(status: StatusLog, t0: int, t1: int) -> dict:
    """Haptic and recorder numbers of one window from their status messages."""
    hap = status.window("haptic", t0, t1)
    rec = status.window("recorder", t0, t1)
    fox = status.window("foxglove", t0, t1)
    steps = [m.rates_hz.get("step", 0.0) for m in hap[1:]]  # the first rate spans the edge
    p99 = [m.counters["timing/step_us_p99"] for m in hap if "timing/step_us_p99" in m.counters]
    missed = [m.counters["servo/missed"] for m in hap if "servo/missed" in m.counters]
    missing = [m.counters.get("samples/missing", 0) for m in rec]
    return {"step_hz": statistics.fmean(steps) if steps else float("nan"),
            "step_p99_us": statistics.median(p99) if p99 else float("nan"),
            "servo_missed": (missed[-1] - missed[0]) if len(missed) > 1 else float("nan"),
            "samples_missing": (missing[-1] - missing[0]) if len(missing) > 1 else 0,
            "viewer_frames_hz": statistics.fmean([m.rates_hz.get("frames", 0.0)
                                                  for m in fox[1:]]) if len(fox) > 1 else 0.0}


def recorded_rate(recording: Path, windows: list[tuple[int, int]]) -> list[float]:
    """Return the samples per second in the recording's log times, per window."""
    from bridge.keys import Keys
    from bridge.recording.reader import read_messages

    topic = "/" + Keys(ROBOT).sample.key
    counts = [0] * len(windows)
    for m in read_messages(recording, topics=[topic]):
        for i, (t0, t1) in enumerate(windows):
            if t0 <= m.log_time_ns < t1:
                counts[i] += 1
    return [c / ((t1 - t0) / 1e9) for c, (t0, t1) in zip(counts, windows, strict=True)]


def main() -> int:
    """Run the benchmark; print the table."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=10.0, help="length of each window [s]")
    ap.add_argument("--rounds", type=int, default=2, help="windows of each kind (off, on)")
    ap.add_argument("--json", type=Path, help="also write the numbers here")
    args = ap.parse_args()
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    tmp = Path(tempfile.mkdtemp(prefix="lfh-bench-foxglove-"))
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    text = (ROOT / "lfh_casadi" / "data" / "sim-rig.toml").read_text()
    text = text.replace('robot = "sim1"', f'robot = "{ROBOT}"')
    text = text.replace('endpoint = "tcp/127.0.0.1:7448"', f'endpoint = "{endpoint}"')
    rig = tmp / "rig.toml"
    rig.write_text(text)
    out = tmp / "flight"
    up = subprocess.Popen(lfh("up", str(rig), "--out", str(out)), cwd=tmp, env=env,
                          stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    windows: list[tuple[str, int, int, dict]] = []
    try:
        if not wait_port(port, 60):
            print("bench_foxglove: the rig did not start", file=sys.stderr)
            return 1
        status = StatusLog(endpoint)
        time.sleep(6.0)  # every node up, the loop at rate
        for r in range(args.rounds):
            t0 = time.time_ns()
            time.sleep(args.seconds)
            windows.append(("off", t0, time.time_ns(), {}))
            ws_port = free_port()
            viewer = subprocess.Popen(lfh("run", "foxglove", "--rig", str(rig), "--connect",
                                          endpoint, "--port", str(ws_port)), cwd=tmp, env=env,
                                      stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
            try:
                if not wait_port(ws_port, 90):
                    print("bench_foxglove: the viewer did not start", file=sys.stderr)
                    return 1
                client = Client(ws_port)
                client.start()
                time.sleep(3.0)  # subscribed, frames flowing
                t0, n0, c0 = time.time_ns(), client.messages, cpu_seconds(viewer.pid)
                time.sleep(args.seconds)
                t1, n1, c1 = time.time_ns(), client.messages, cpu_seconds(viewer.pid)
                dt = (t1 - t0) / 1e9
                windows.append(("on", t0, t1, {"client_msgs_hz": (n1 - n0) / dt,
                                               "viewer_cpu_pct": 100 * (c1 - c0) / dt,
                                               "client_channels": client.channels}))
                client.stop()
            finally:
                stop(viewer)
            time.sleep(2.0)
            print(f"bench_foxglove: round {r + 1}/{args.rounds} done", file=sys.stderr)
        rows = [dict(kind=k, **measure(status, t0, t1), **extra) for k, t0, t1, extra in windows]
        status.close()
    finally:
        stop(up)
    rates = recorded_rate(out, [(w[1], w[2]) for w in windows])
    for row, rate in zip(rows, rates, strict=True):
        row["recorded_samples_hz"] = rate
    cols = ("step_hz", "step_p99_us", "servo_missed", "recorded_samples_hz", "samples_missing",
            "viewer_frames_hz", "client_msgs_hz", "viewer_cpu_pct")
    mean = {k: {c: statistics.fmean([r.get(c, 0.0) for r in rows if r["kind"] == k])
                for c in cols} for k in ("off", "on")}
    load = os.getloadavg()[0]
    print(f"\nlive view cost on the sim rig ({args.rounds} x {args.seconds:g} s windows each, "
          f"load average {load:.1f}, {os.cpu_count()} CPUs)\n")
    print("| | " + " | ".join(cols) + " |")
    print("|---|" + "---:|" * len(cols))
    for k in ("off", "on"):
        print(f"| viewer {k} | " + " | ".join(f"{mean[k][c]:.1f}" for c in cols) + " |")
    ratio = {c: (mean["on"][c] / mean["off"][c] if mean["off"][c] else float("nan"))
             for c in ("step_hz", "step_p99_us", "recorded_samples_hz")}
    print("| on / off | " + " | ".join(f"{ratio[c]:.3f}" if c in ratio else "" for c in cols)
          + " |")
    print("\nper window:")
    for r in rows:
        print("  " + ", ".join(f"{k}={v:.1f}" if isinstance(v, float) else f"{k}={v}"
                               for k, v in r.items()))
    if args.json:
        args.json.write_text(json.dumps({"windows": rows, "mean": mean, "ratio": ratio,
                                         "load_average": load}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
