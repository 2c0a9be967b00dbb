"""Benchmark of the gain fit: seconds, peak memory and quality against a dense search.

For seeded synthetic sessions (analytic spheres, boxes and cylinders in four
groups, a scripted operator, a hidden preferred theta per group that
produces the edits) of about 360, 3 600 and 36 000 samples, it fits each
variant with each method in a fresh process (so the peak resident memory is
that fit's own) and prints a table:

* ``fit s``     - wall time of the fit (bilevel: screening, Ipopt, polish);
* ``fit_seconds`` - wall time of the problem build and the fit together (what
  ``metrics.json`` reports as ``fit_seconds``; the QP library is loaded
  before, process start excluded);
* ``peak MiB``  - peak resident memory of the process that ran the fit;
* ``loss``      - the exact objective at the result (weighted MSE + λ‖Θ−Θ0‖²);
* ``MSE``       - unweighted MSE on the informative samples (the metric);
* ``search``    - the exact objective of the best Θ a derivative-free search
  found (random points in log-Ω, then Powell and Nelder–Mead from the
  best three, all in log coordinates);
* ``vs search`` - (loss − search) / search in percent: ≤ 1 % is the target.

Targets: bilevel ``fit_seconds`` ≤ 0.25 s for topk at about 360 informative
samples (N = 800 here: 373 informative) and ≤ 5 s per variant at N = 20 000
(every variant runs up to ``--all-variants-up-to``); N ≈ 36 000: ≤ 60 s and
≤ 4 GiB; bilevel within 1 % of the search and never worse than DiffQP.  A
second table checks these targets.  Sessions are cached in ``--cache``
(default ``.bench-cache/``).

With ``--cross-flight`` it also fits leave-one-flight-out on three seeded
flights of one hidden preference (600 samples each, top-K and grouped) and
prints, per held-out flight, its own fit's MSE reduction, the reduction the
gains fitted on the other two keep on it, ``kept`` = held-out / own (target
≥ 80 %), and ``theta*``: the reduction of the hidden preference itself on
that flight (how well the flight's edits express it).  Two preferences:
``reachable`` (:data:`lfh_casadi.scripted.synthetic.REACHABLE_PREFERENCE`,
the target's), and ``beyond-edits`` (``BEYOND_EDITS_PREFERENCE``: forces
up to 7.7x the nominal and in another direction, which no edit of the
nominal force can ask for; reported, not a target: there each flight's own
fit follows its edits' spread, not the preference).

Run: ``.venv/bin/python scripts/bench_fit.py [--sizes 360 800 3600 20000 36000] [--cross-flight]``
(``--sizes`` with no value: the cross-flight table only).
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import resource
import sys
import time
from pathlib import Path

import numpy as np


def _session(n: int, seed: int, cache: Path):
    from lfh_casadi.scripted.synthetic import make_session
    from lfh_casadi.session import model as session_mod

    cache.mkdir(parents=True, exist_ok=True)
    path = cache / f"synthetic-n{n}-s{seed}.lfhs"
    if not path.exists():
        s, _ = make_session(n, seed=seed)
        session_mod.save(s, path)
    return session_mod.load(path)


def _fit_job(args: tuple) -> dict:
    n, seed, cache, variant, method = args
    from lfh_casadi.fit import bilevel as fit_mod
    from lfh_casadi.fit.problem import build_problem, metrics
    from lfh_casadi.qp import forces

    s = _session(n, seed, Path(cache))
    # compile / load the QP library (forces and sensitivities) before timing
    forces.solve(s, s.theta0, sensitivities=True, idx=np.arange(min(s.n, 1)))
    t_build = time.perf_counter()
    prob = build_problem(s, variant)
    t0 = time.perf_counter()
    res = (fit_mod.fit_bilevel if method == "bilevel" else fit_mod.fit_diffqp)(prob)
    t1 = time.perf_counter()
    secs, fit_seconds = t1 - t0, t1 - t_build
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    return {"n": s.n, "n_inf": int(prob.idx.size), "variant": variant, "method": method,
            "seconds": secs, "fit_seconds": fit_seconds, "peak_mib": peak, "loss": res.loss,
            "mse": metrics(prob, res.theta)["mse"], "nominal_loss": prob.loss(prob.x0()),
            "x": res.x.tolist()}


def _search_job(args: tuple) -> dict:
    """Search the exact objective without derivatives (random points, Powell, Nelder-Mead)."""
    n, seed, cache, variant, evals, extra = args
    import scipy.optimize

    from lfh_casadi.fit.problem import build_problem

    s = _session(n, seed, Path(cache))
    prob = build_problem(s, variant)
    lo, hi = prob.bounds
    dim = 2 * prob.n_pairs
    rng = np.random.default_rng(123)
    n_rand = max(8, evals // 3)
    pts = np.exp(rng.uniform(np.log(lo), np.log(hi), size=(n_rand, dim)))
    pts = np.vstack([prob.x0()[None], pts] + [np.asarray(e)[None] for e in extra])
    vals = np.array([prob.loss(p) for p in pts])
    best_x, best_v = pts[np.argmin(vals)], float(vals.min())
    budget = evals - n_rand
    starts = [pts[i] for i in np.argsort(vals)[:3]]

    def f(z):
        return prob.loss(np.clip(np.exp(z), lo, hi))

    zb = (np.log(lo), np.log(hi))
    for x0 in starts:
        for method in ("Powell", "Nelder-Mead"):
            r = scipy.optimize.minimize(f, np.log(np.clip(x0, lo, hi)), method=method,
                                        bounds=[zb] * dim,
                                        options={"maxfev": max(20, budget // (2 * len(starts))),
                                                 "xtol": 1e-7, "ftol": 1e-12} if method == "Powell"
                                        else {"maxfev": max(20, budget // (2 * len(starts))),
                                              "xatol": 1e-7, "fatol": 1e-12})
            if r.fun < best_v:
                best_v, best_x = float(r.fun), np.clip(np.exp(r.x), lo, hi)
            x0 = np.clip(np.exp(r.x), lo, hi)
    return {"n": s.n, "variant": variant, "search_loss": best_v, "search_x": best_x.tolist()}


def _targets(rows: list[dict]) -> None:
    """Print the fit-time targets against the measured bilevel ``fit_seconds``."""
    bil = [r for r in rows if r["method"] == "bilevel"]
    checks = []
    topk = [r for r in bil if r["variant"] == "topk" and r["n"] <= 4000]
    if topk:
        r = min(topk, key=lambda r: abs(r["n_inf"] - 360))
        checks.append((f"topk, n_inf={r['n_inf']} (~360)", r, 0.25))
    for r in bil:
        if r["n"] == 20000:
            checks.append((f"{r['variant']}, N=20000", r, 5.0))
    if not checks:
        return
    print()
    hdr = f"{'target':<30} {'fit_seconds':>11} {'limit s':>8} {'vs search':>9} {'':>4}"
    print(hdr)
    print("-" * len(hdr))
    for name, r, limit in checks:
        ok = r["fit_seconds"] <= limit and r["vs_search_pct"] <= 1.0
        print(f"{name:<30} {r['fit_seconds']:>11.3f} {limit:>8.2f} "
              f"{r['vs_search_pct']:>8.2f}% {'ok' if ok else 'MISS':>4}")


def _cross_flight_job(args: tuple) -> list[dict]:
    """Leave-one-flight-out on three flights of the named hidden preference."""
    name, seeds, n = args
    from lfh_casadi.fit import pipeline
    from lfh_casadi.fit.flights import Flight
    from lfh_casadi.scripted import synthetic

    theta_star = {"reachable": synthetic.REACHABLE_PREFERENCE,
                  "beyond-edits": synthetic.BEYOND_EDITS_PREFERENCE}[name]
    sessions = synthetic.flights_of_one_preference(theta_star, seeds, n)
    flights = [Flight(f"seed{s}", x) for s, x in zip(seeds, sessions, strict=True)]
    t0 = time.perf_counter()
    cv = pipeline.cross_validate(flights, ["grouped", "topk"])
    secs = time.perf_counter() - t0
    rows = []
    for f in flights:
        star = pipeline.score(f.session, theta_star)["mse_reduction_pct"]
        for v, r in cv["flights"][f.name].items():
            rows.append({"preference": name, "held_out": f.name, "variant": v,
                         "own_pct": r["own_mse_reduction_pct"],
                         "heldout_pct": r["heldout_mse_reduction_pct"], "kept_pct": r["kept_pct"],
                         "theta_star_pct": star, "seconds": secs})
    return rows


def _cross_flight(seeds: list[int], n: int) -> list[dict]:
    """Print the cross-flight table (see the module docstring); its rows."""
    ctx = mp.get_context("spawn")
    rows = []
    for name in ("reachable", "beyond-edits"):
        with ctx.Pool(1) as pool:
            rows += pool.apply(_cross_flight_job, ((name, seeds, n),))
    hdr = (f"{'preference':<13} {'held out':<8} {'variant':<8} {'own':>7} {'held-out':>9} "
           f"{'kept':>7} {'theta*':>9} {'target':>7}")
    print()
    print(f"cross-flight: fitted on two flights of {n} samples, scored on the third")
    print(hdr)
    print("-" * len(hdr))
    for r in rows:
        kept = r["kept_pct"]
        target = ("" if r["preference"] != "reachable"
                  else "ok" if kept is not None and kept >= 80.0 else "MISS")
        print(f"{r['preference']:<13} {r['held_out']:<8} {r['variant']:<8} {r['own_pct']:>6.1f}% "
              f"{r['heldout_pct']:>8.1f}% "
              f"{'n/a' if kept is None else f'{kept:.0f}%':>7} {r['theta_star_pct']:>8.1f}% "
              f"{target:>7}")
    return rows


def main() -> int:
    """Run the benchmark and print the table."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", type=int, nargs="*", default=[360, 800, 3600, 20000, 36000])
    ap.add_argument("--variants", nargs="+",
                    default=["global", "topk", "grouped", "topk-semantic", "topk-gp"])
    ap.add_argument("--methods", nargs="+", default=["bilevel", "diffqp"])
    ap.add_argument("--search-evals", type=int, default=3000,
                    help="exact-loss evaluations of the derivative-free search (N <= 4000)")
    ap.add_argument("--large-search-evals", type=int, default=400,
                    help="the same for larger sessions (each evaluation solves every QP)")
    ap.add_argument("--large-variants", nargs="+", default=["global", "topk"],
                    help="variants run for N > --all-variants-up-to")
    ap.add_argument("--all-variants-up-to", type=int, default=20000,
                    help="sessions up to this N run every one of --variants")
    ap.add_argument("--seed", type=int, default=7)
    ap.add_argument("--cache", type=Path, default=Path(".bench-cache"))
    ap.add_argument("--json", type=Path)
    ap.add_argument("--cross-flight", action="store_true",
                    help="also the leave-one-flight-out table (three flights of one preference)")
    ap.add_argument("--cross-flight-seeds", type=int, nargs=3, default=[1, 2, 3])
    ap.add_argument("--cross-flight-samples", type=int, default=600)
    args = ap.parse_args()

    ctx = mp.get_context("spawn")
    rows = []
    for n in args.sizes:
        print(f"[bench_fit] N={n}: generating / loading the session", file=sys.stderr, flush=True)
        with ctx.Pool(1) as pool:
            pool.apply(_session, (n, args.seed, args.cache))
        variants = args.variants if n <= args.all_variants_up_to else args.large_variants
        for variant in variants:
            fits = []
            for method in args.methods:
                with ctx.Pool(1, maxtasksperchild=1) as pool:
                    job = (n, args.seed, str(args.cache), variant, method)
                    fits.append(pool.apply(_fit_job, (job,)))
                print(f"[bench_fit] N={n} {variant} {method}: {fits[-1]['seconds']:.2f} s",
                      file=sys.stderr, flush=True)
            evals = args.search_evals if n <= 4000 else args.large_search_evals
            with ctx.Pool(1) as pool:
                job = (n, args.seed, str(args.cache), variant, evals, [])
                srch = pool.apply(_search_job, (job,))
            for f in fits:
                f["search_loss"] = srch["search_loss"]
                f["vs_search_pct"] = (100.0 * (f["loss"] - srch["search_loss"])
                                      / max(srch["search_loss"], 1e-300))
                rows.append(f)
    if not rows:
        cross = (_cross_flight(args.cross_flight_seeds, args.cross_flight_samples)
                 if args.cross_flight else [])
        if args.json:
            args.json.write_text(json.dumps({"rows": rows, "cross_flight": cross}, indent=1))
        return 0
    hdr = (f"{'N':>6} {'n_inf':>6} {'variant':<14} {'method':<8} {'fit s':>7} {'fit_seconds':>11} "
           f"{'peak MiB':>9} "
           f"{'nominal':>10} {'loss':>10} {'MSE':>10} {'search':>10} {'vs search':>9}")
    print(hdr)
    print("-" * len(hdr))
    for r in rows:
        print(f"{r['n']:>6} {r['n_inf']:>6} {r['variant']:<14} {r['method']:<8} "
              f"{r['seconds']:>7.2f} {r['fit_seconds']:>11.3f} {r['peak_mib']:>9.0f} "
              f"{r['nominal_loss']:>10.5f} "
              f"{r['loss']:>10.5f} {r['mse']:>10.5f} {r['search_loss']:>10.5f} "
              f"{r['vs_search_pct']:>8.2f}%")
    _targets(rows)
    cross = (_cross_flight(args.cross_flight_seeds, args.cross_flight_samples)
             if args.cross_flight else [])
    if args.json:
        args.json.write_text(json.dumps({"rows": rows, "cross_flight": cross}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
