#!/usr/bin/env python3
"""Per-solve time of the CBF-QP force for m in {1, 4, 8, 16} used rows (d = 3).

Backends (the same random problems for each):

* ``generated_c`` -- the generated library, each call timed inside a C loop
  (``lfh_force_eval_batch`` with ``clock_gettime`` around every call);
* ``generated_c_python`` -- the same library, one ``solve()`` per Python call;
* ``generated_c_py_step`` -- the same library, ``step(x_v, u_ref)`` with the
  rows kept by ``set_rows`` (renewed every 33 steps: constraints at 30 Hz in
  a 1 kHz loop);
* ``casadi_interpreted`` -- the interpreted CasADi Function, one call each;
* ``osqp`` -- OSQP's Python API, set up once per m and warm-started
  (``update`` + ``solve`` timed; eps 1e-8, no polishing);
* ``daqp`` -- daqp's Python API, if installed (``daqp.solve`` timed).

Usage: ``scripts/bench_qp.py [--json FILE] [--samples N]``.  The JSON is
``{"backends": {NAME: {"m": {"16": {"median_us": ..., "p99_us": ...}}}}}``.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

from lfh_casadi.qp.binding import CompiledForce, ForceSolver, load
from lfh_casadi.qp.cbf_qp import force_function

D, M_MAX = 3, 16
MS = (1, 4, 8, 16)
#: targets of project issue 3 on the reference machine [us]
TARGETS = {"generated_c": {"median_us": 2.0, "p99_us": 10.0},
           "generated_c_python": {"median_us": 10.0}}


def problems(m: int, n: int, seed: int) -> dict:
    """``n`` random problems with ``m`` used rows (padded to M_MAX slots)."""
    rng = np.random.default_rng(seed)
    g = rng.normal(size=(n, M_MAX, D))
    H = 0.05 * rng.normal(size=(n, M_MAX, D, D))
    H = 0.5 * (H + H.transpose(0, 1, 3, 2))
    mask = np.zeros((n, M_MAX), dtype=bool)
    mask[:, :m] = True
    return dict(x_v=rng.normal(size=(n, D)), u_ref=3 * rng.normal(size=(n, D)),
                h=rng.uniform(0.0, 1.5, (n, M_MAX)), g=g, H=H,
                k1=rng.uniform(1, 10, (n, M_MAX)), k2=rng.uniform(1, 5, (n, M_MAX)),
                mask=mask, k_f=np.full(n, 0.5), f_max=np.full(n, 1e6))


def rows_B(p: dict, i: int, m: int) -> tuple[np.ndarray, np.ndarray]:
    """Rows ``-g u <= B`` of problem ``i`` (used rows only)."""
    g, xv = p["g"][i, :m], p["x_v"][i]
    B = (np.einsum("i,mij,j->m", xv, p["H"][i, :m], xv) + p["k2"][i, :m] * (g @ xv)
         + p["k1"][i, :m] * p["h"][i, :m])
    return -g, B


def stats(ns: np.ndarray) -> dict:
    """Median, p99 [us] and count of times ``ns`` [ns]."""
    us = np.asarray(ns, dtype=float) / 1e3
    return {"median_us": float(np.median(us)), "p99_us": float(np.percentile(us, 99)),
            "samples": int(us.size)}


def bench_c(solver: CompiledForce, p: dict, m: int) -> dict:
    """Time each call inside the C loop (``lfh_force_eval_batch``, timed)."""
    solver.solve_batch(**{k: v[:200] for k, v in p.items()}, timed=True)  # warm up
    r = solver.solve_batch(**p, timed=True)
    return stats(r.elapsed_ns)


def bench_binding(solver: ForceSolver, p: dict, m: int, n: int) -> dict:
    """Time one ``solve()`` per Python call."""
    ts = np.empty(n)
    clock = time.perf_counter_ns
    for i in range(n):
        x_v, u_ref, h, g, H = (p[k][i] for k in ("x_v", "u_ref", "h", "g", "H"))
        k1, k2 = p["k1"][i, :m], p["k2"][i, :m]
        h, g, H = h[:m], g[:m], H[:m]
        t0 = clock()
        solver.solve(x_v, u_ref, h, g, H, k1=k1, k2=k2, k_f=0.5, f_max=1e6)
        ts[i] = clock() - t0
    return stats(ts[n // 10:])


def bench_binding_step(solver: ForceSolver, p: dict, m: int, n: int, hold: int = 33) -> dict:
    """Time ``step(x_v, u_ref)`` with rows kept by ``set_rows``.

    New rows every ``hold`` steps, as for constraints at 30 Hz in a 1 kHz
    loop; only the steps are timed.
    """
    ts = np.empty(n)
    clock = time.perf_counter_ns
    for i in range(n):
        if i % hold == 0:
            j = i
            solver.set_rows(p["h"][j, :m], p["g"][j, :m], p["H"][j, :m], k1=p["k1"][j, :m],
                            k2=p["k2"][j, :m], k_f=0.5, f_max=1e6)
        x_v, u_ref = p["x_v"][i], p["u_ref"][i]
        t0 = clock()
        solver.step(x_v, u_ref)
        ts[i] = clock() - t0
    return stats(ts[n // 10:])


def bench_casadi(p: dict, m: int, n: int) -> dict:
    """Time one call of the interpreted CasADi Function."""
    fn = force_function(D, M_MAX)
    ts = np.empty(n)
    for i in range(n):
        args = (p["x_v"][i], p["u_ref"][i], p["h"][i], p["g"][i],
                p["H"][i].reshape(M_MAX, D * D), p["k1"][i], p["k2"][i],
                p["mask"][i].astype(float), 0.5)
        t0 = time.perf_counter_ns()
        fn(*args)
        ts[i] = time.perf_counter_ns() - t0
    return stats(ts[n // 10:])


def bench_osqp(p: dict, m: int, n: int) -> dict | None:
    """Time OSQP's warm-started update and solve (None if OSQP is not installed)."""
    try:
        import osqp
        import scipy.sparse as sp
    except ImportError:
        return None
    A0, B0 = rows_B(p, 0, m)
    A = sp.csc_matrix(np.ones((m, D)))  # dense pattern, values set per problem
    A.data[:] = A0.flatten(order="F")
    solver = osqp.OSQP()
    solver.setup(sp.eye(D, format="csc"), -p["u_ref"][0], A, np.full(m, -np.inf), B0,
                 verbose=False, eps_abs=1e-8, eps_rel=1e-8, polishing=False, warm_starting=True)
    ts = np.empty(n)
    for i in range(n):
        Ai, Bi = rows_B(p, i, m)
        q = -p["u_ref"][i]
        t0 = time.perf_counter_ns()
        solver.update(q=q, Ax=Ai.flatten(order="F"), u=Bi)
        solver.solve()
        ts[i] = time.perf_counter_ns() - t0
    return stats(ts[n // 10:])


def bench_daqp(p: dict, m: int, n: int) -> dict | None:
    """Time ``daqp.solve`` (None if daqp's Python API is not installed)."""
    try:
        import daqp
    except ImportError:
        return None
    Hm = np.eye(D)
    sense = np.zeros(m, dtype=np.int32)
    lo = np.full(m, -1e30)
    ts = np.empty(n)
    for i in range(n):
        Ai, Bi = rows_B(p, i, m)
        f = -p["u_ref"][i]
        Ai = np.ascontiguousarray(Ai)
        t0 = time.perf_counter_ns()
        daqp.solve(Hm, f, Ai, Bi, lo, sense)
        ts[i] = time.perf_counter_ns() - t0
    return stats(ts[n // 10:])


def main(argv: list[str] | None = None) -> int:
    """Run the benchmark and print the table (see the module docstring)."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", type=Path, help="write the results to this file")
    ap.add_argument("--samples", type=int, default=20000,
                    help="problems per m for the C loop (Python backends use fewer)")
    args = ap.parse_args(argv)

    solver: ForceSolver = load(D, M_MAX)
    generated = solver.backend == "generated_c"
    results: dict[str, dict] = {}

    def put(name: str, m: int, s: dict | None) -> None:
        if s is not None:
            results.setdefault(name, {"m": {}})["m"][str(m)] = s

    n_py = max(200, args.samples // 4)
    for m in MS:
        p = problems(m, args.samples, seed=m)
        if generated:
            put("generated_c", m, bench_c(solver, p, m))
        put("generated_c_python" if generated else "casadi_fallback",
            m, bench_binding(solver, p, m, n_py))
        if generated:
            put("generated_c_py_step", m, bench_binding_step(solver, p, m, n_py))
        put("casadi_interpreted", m, bench_casadi(p, m, max(200, n_py // 10)))
        put("osqp", m, bench_osqp(p, m, max(200, n_py // 2)))
        put("daqp", m, bench_daqp(p, m, max(200, n_py // 2)))

    print(f"per-solve time [us], d = {D}, library {solver.name} ({solver.backend})")
    print(f"{'backend':<22}" + "".join(f"{'m=' + str(m):>20}" for m in MS))
    print(f"{'':<22}" + "".join(f"{'median / p99':>20}" for _ in MS))
    for name, res in results.items():
        cells = []
        for m in MS:
            s = res["m"].get(str(m))
            cells.append(f"{s['median_us']:9.2f} / {s['p99_us']:7.2f}" if s else f"{'-':>20}")
        print(f"{name:<22}" + "".join(f"{c:>20}" for c in cells))
    print("targets (m = 16): " + "; ".join(
        f"{b} {k.replace('_us', '')} <= {v} us: "
        + ("met" if results.get(b, {}).get("m", {}).get("16", {}).get(k, np.inf) <= v
           else "NOT met")
        for b, t in TARGETS.items() for k, v in t.items()))
    if args.json:
        args.json.write_text(json.dumps({"backends": results, "d": D, "m_max": M_MAX},
                                        indent=2))
        print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
