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

Run: ``.venv/bin/python scripts/bench_fit.py [--sizes 360 800 3600 20000 36000]``.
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


def main() -> int:
    """Run the benchmark and print the table."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[360, 800, 3600, 20000, 36000])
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
    if args.json:
        args.json.write_text(json.dumps({"rows": rows}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
