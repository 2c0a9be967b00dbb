"""What a recording costs per compression: write rate, CPU per message, file size.

Writes the traffic of a flight through :class:`bridge.recording.RecordingWriter`
as the recorder's writer thread does (decode check, chunks closed every
``flush_s`` of traffic, then the summary), once per chunk compression, plus
one run without the decode check to show its share. The traffic is ``lfh_msgs/Sample``
messages (``--rows`` constraint rows each, random numbers, so compression is
not flattered by repeats) and, with ``--frames-hz``, 640x480 ``rgb8`` camera
frames (a rendered scene: smooth gradients plus noise).

Columns:

* ``write_msgs_s``: messages written per second of wall time, unpaced (the
  most the writer thread could take);
* ``cpu_us_msg``: process CPU time per message [µs] (check, write, compression);
* ``core_pct_1khz``: that CPU at the flight's rates (1 kHz of samples plus the
  frames), in percent of one core: what the recorder takes from the rig;
* ``mb_per_min``: file size per minute of flight [MB];
* ``ratio``: file size relative to ``none``;
* ``recover_s_min``: ``lfh record --recover`` of that file cut 100 bytes
  before its end, seconds per minute of flight (it reads, checks and
  rewrites every message).

Usage::

    python scripts/bench_record.py [--seconds 20] [--rows 8] [--frames-hz 0] [--repeat 3]

Prints one table (best of ``--repeat`` runs per row, in alternation so a
shared machine's load falls on every row).
"""

from __future__ import annotations

import argparse
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from bridge import messages as M
from bridge import recording as R
from lfh_casadi.constraints.rows import ConstraintSet

SAMPLE_HZ = 1000.0


def samples(n: int, rows: int, seed: int = 0) -> list[bytes]:
    """``n`` distinct encoded samples with ``rows`` constraint rows (random, seeded)."""
    rng = np.random.default_rng(seed)
    gains = M.Gains(("person", "tree"), [1.0, 0.5], [2.0, 1.5], "nominal")
    out = []
    for j in range(n):
        g = rng.normal(size=(rows, 3))
        cs = ConstraintSet(rng.uniform(0.1, 5.0, rows), g, np.zeros((rows, 3, 3)),
                           np.arange(rows) % 2)
        v = rng.normal(size=(5, 3))
        out.append(M.encode(M.Sample(1_000_000 + j, j * 1e-3, v[0], v[1], v[2], v[3],
                                     M.ConstraintArray(cs), gains, 1.0, 0.5, v[4], 0, j,
                                     f_max=8.0)))
    return out


def frame(seed: int) -> bytes:
    """Return an encoded 640x480 rgb8 frame: gradients plus a little noise (a rendered scene)."""
    rng = np.random.default_rng(seed)
    y, x = np.mgrid[0:480, 0:640]
    img = np.stack([(x * 255 // 640), (y * 255 // 480), ((x + y) % 256)], -1)
    img = np.clip(img + rng.integers(-4, 5, img.shape), 0, 255).astype(np.uint8)
    return M.encode(M.Image.from_array(img, "rgb8"))


def run(folder: Path, compression: str, check: bool, payloads: list[bytes],
        frames: list[bytes], seconds: float, frames_hz: float) -> dict[str, float]:
    """Write ``seconds`` of traffic; return the row of the table."""
    n = int(seconds * SAMPLE_HZ)
    every = int(SAMPLE_HZ / frames_hz) if frames_hz else 0
    flush_every = int(R.DEFAULT_FLUSH_S * SAMPLE_HZ)
    sample_type, image_type = M.Sample.ros_type, M.Image.ros_type
    t0_ns = time.time_ns()
    wall, cpu = time.perf_counter(), time.process_time()
    with R.RecordingWriter(folder, compression=compression, check=check) as w:
        for j in range(n):
            t_ns = t0_ns + j * 1_000_000
            w.write("lfh/r1/sample", sample_type, t_ns, payloads[j % len(payloads)])
            if every and j % every == 0:
                w.write("lfh/r1/image/front", image_type, t_ns, frames[(j // every) % len(frames)])
            if j % flush_every == flush_every - 1:
                w.flush()
    wall, cpu = time.perf_counter() - wall, time.process_time() - cpu
    size = w.mcap_path.stat().st_size
    msgs = w.messages
    with open(w.mcap_path, "r+b") as f:       # as a kill leaves it: no summary, no footer
        f.truncate(size - 100)
    (folder / "metadata.yaml").unlink()
    t_rec = time.perf_counter()
    report = R.recover(folder)
    t_rec = time.perf_counter() - t_rec
    assert report.needed and report.messages > 0
    return {"write_msgs_s": msgs / wall, "cpu_us_msg": cpu / msgs * 1e6,
            "core_pct_1khz": cpu / seconds * 100.0,
            "mb_per_min": size / seconds * 60 / 1e6, "size": size,
            "recover_s_min": t_rec / seconds * 60}


def main(argv: list[str] | None = None) -> int:
    """Run the benchmark and print the table."""
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seconds", type=float, default=20.0, help="flight time per run [s] (20)")
    p.add_argument("--rows", type=int, default=8, help="constraint rows per sample (8)")
    p.add_argument("--frames-hz", type=float, default=0.0,
                   help="camera frames per second mixed in (0: samples only)")
    p.add_argument("--repeat", type=int, default=3, help="runs per row; the best is shown (3)")
    args = p.parse_args(argv)
    payloads = samples(3000, args.rows)
    frames = [frame(s) for s in range(4)] if args.frames_hz else []
    rows = [(c, True) for c in R.COMPRESSIONS] + [("none", False)]
    best: dict[tuple[str, bool], dict[str, float]] = {}
    tmp = Path(tempfile.mkdtemp(prefix="lfh-bench-record-"))
    try:
        for rep in range(args.repeat):
            for comp, check in rows:
                folder = tmp / f"{comp}-{int(check)}-{rep}"
                got = run(folder, comp, check, payloads, frames, args.seconds, args.frames_hz)
                shutil.rmtree(folder)
                old = best.get((comp, check))
                if old is None or got["cpu_us_msg"] < old["cpu_us_msg"]:
                    best[(comp, check)] = got
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    print(f"{args.seconds:g} s of 1 kHz samples ({len(payloads[0])} bytes, {args.rows} rows)"
          + (f" + {args.frames_hz:g} Hz 640x480 rgb8 frames" if args.frames_hz else "")
          + f", best of {args.repeat}")
    head = ("compression", "check", "write_msgs_s", "cpu_us_msg", "core_pct_1khz",
            "mb_per_min", "ratio", "recover_s_min")
    print("  ".join(f"{h:>13}" for h in head))
    base = best[("none", True)]["size"]
    for comp, check in rows:
        r = best[(comp, check)]
        cells = (comp, "on" if check else "off", f"{r['write_msgs_s']:.0f}",
                 f"{r['cpu_us_msg']:.1f}", f"{r['core_pct_1khz']:.1f}",
                 f"{r['mb_per_min']:.1f}", f"{r['size'] / base:.2f}",
                 f"{r['recover_s_min']:.1f}")
        print("  ".join(f"{c:>13}" for c in cells))
    return 0


if __name__ == "__main__":
    sys.exit(main())
