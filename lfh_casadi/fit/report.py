"""Writing a fit's outputs: metrics.json, gains-*.toml, report.md, forces.png.

A joint fit adds a per-flight table to ``report.md``; a cross-validation adds
its table and ``cross_validation.png``.  :func:`eval_table` and
:func:`write_eval` are ``lfh eval``'s outputs.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from lfh_casadi.fit.pipeline import FitReport
from lfh_casadi.qp import forces as forces_mod
from lfh_casadi.session.files import save_gains

LABELS = {"nominal": "Nominal CBF", "global": "Global", "grouped": "Grouped",
          "topk": "Top-K grouped", "topk-semantic": "Top-K semantic-weighted",
          "topk-gp": "Top-K GP-weighted"}


def table(report: FitReport) -> str:
    """Return the result table as Markdown."""
    lines = ["| Method | Mean Error | MSE | MSE reduction vs nominal | fit [s] |",
             "|---|---:|---:|---:|---:|"]
    for name, v in report.variants.items():
        label = LABELS.get(name, name) + ("" if name == "nominal" else f" ({v.method})")
        lines.append(f"| {label} | {v.mean_error:.4f} | {v.mse:.4f} | "
                     f"{v.mse_reduction_pct:.1f} % | {v.fit_seconds:.2f} |")
    return "\n".join(lines)


def flights_table(report: FitReport) -> str:
    """Return the per-flight MSE reduction of every variant as Markdown."""
    names = [f.name for f in report.joined.flights] if report.joined else []
    lines = ["| Method | " + " | ".join(f"{n} MSE (reduction)" for n in names) + " |",
             "|---|" + "---:|" * len(names)]
    for name, v in report.variants.items():
        cells = [f"{v.flights[n]['mse']:.4f} ({v.flights[n]['mse_reduction_pct']:.1f} %)"
                 for n in names]
        lines.append(f"| {LABELS.get(name, name)} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def cv_table(cv: dict) -> str:
    """Return the leave-one-flight-out results as Markdown."""
    lines = ["| Held-out flight | Method | own reduction | held-out reduction | kept |",
             "|---|---|---:|---:|---:|"]
    for flight, per in cv["flights"].items():
        for v, r in per.items():
            kept = "n/a" if r["kept_pct"] is None else f"{r['kept_pct']:.0f} %"
            lines.append(f"| {flight} | {LABELS.get(v, v)} | {r['own_mse_reduction_pct']:.1f} % "
                         f"| {r['heldout_mse_reduction_pct']:.1f} % | {kept} |")
    return "\n".join(lines)


def plot_cross_validation(cv: dict, path: Path) -> Path:
    """Bars per held-out flight: its own fit's MSE reduction beside the held-out one's."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    flights = list(cv["flights"])
    variants = list(next(iter(cv["flights"].values()), {}))
    fig, axes = plt.subplots(1, max(len(variants), 1), figsize=(3.2 * max(len(variants), 1) + 1,
                                                               3.6), squeeze=False, sharey=True)
    x = np.arange(len(flights))
    for ax, v in zip(axes[0], variants, strict=False):
        own = [cv["flights"][f][v]["own_mse_reduction_pct"] for f in flights]
        held = [cv["flights"][f][v]["heldout_mse_reduction_pct"] for f in flights]
        ax.bar(x - 0.2, own, 0.4, color="0.6", label="own fit")
        ax.bar(x + 0.2, held, 0.4, color="tab:blue", label="fitted on the others")
        ax.axhline(0, color="k", lw=0.6)
        ax.set_xticks(x, flights, rotation=30, ha="right", fontsize=8)
        ax.set_title(LABELS.get(v, v), fontsize=9)
    axes[0][0].set_ylabel("MSE reduction vs nominal [%]")
    axes[0][0].legend(fontsize=8, loc="best", framealpha=0.8)
    fig.suptitle("Leave-one-flight-out: held-out flight's MSE reduction")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return Path(path)


def eval_table(doc: dict) -> str:
    """Return ``lfh eval``'s table (its ``metrics.json`` document) as Markdown."""
    lines = ["| Session | informative | nominal MSE | MSE | Mean Error | MSE reduction |",
             "|---|---:|---:|---:|---:|---:|"]
    for name, r in doc["sessions"].items():
        lines.append(f"| {name} | {r['n_informative']} | {r['nominal_mse']:.4f} | "
                     f"{r['mse']:.4f} | {r['mean_error']:.4f} | {r['mse_reduction_pct']:.1f} % |")
    return "\n".join(lines)


def write_eval(doc: dict, out: Path) -> Path:
    """Write ``lfh eval``'s ``metrics.json`` into the folder ``out``."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    path = out / "metrics.json"
    path.write_text(json.dumps(doc, indent=2))
    return path


def best_variant(report: FitReport) -> str:
    """Return the learned variant with the lowest MSE."""
    learned = {k: v for k, v in report.variants.items() if k != "nominal"} or report.variants
    return min(learned, key=lambda k: learned[k].mse)


def plot_forces(report: FitReport, path: Path, variant: str | None = None) -> Path:
    """Nominal, desired and learned force over time: components, magnitude, errors."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    s, p = report.session, report.problem
    variant = variant or best_variant(report)
    learned = forces_mod.solve(s, report.variants[variant].theta).force
    f0, fw, t = p.f0, p.f_wish, s.t
    d = s.d
    fig, axes = plt.subplots(d + 2, 1, figsize=(10, 2.0 * (d + 2)), sharex=True)
    names = "xyz"
    for c in range(d):
        ax = axes[c]
        ax.plot(t, f0[:, c], color="0.55", lw=1, label="nominal")
        ax.plot(t, fw[:, c], color="tab:orange", lw=1.4, label="desired")
        ax.plot(t, learned[:, c], color="tab:blue", lw=1, ls="--", label=f"learned ({variant})")
        ax.set_ylabel(f"F{names[c]} [N]")
    ax = axes[d]
    ax.plot(t, np.linalg.norm(f0, axis=1), color="0.55", lw=1)
    ax.plot(t, np.linalg.norm(fw, axis=1), color="tab:orange", lw=1.4)
    ax.plot(t, np.linalg.norm(learned, axis=1), color="tab:blue", lw=1, ls="--")
    ann = s.annotations
    if ann is not None and ann.m:
        at = np.interp(ann.t, t, np.linalg.norm(fw, axis=1))
        ax.plot(ann.t, at, "k^", ms=5, label="edits")
        ax.legend(loc="upper right", fontsize=8)
    ax.set_ylabel("|F| [N]")
    ax = axes[d + 1]
    ax.plot(t, np.linalg.norm(f0 - fw, axis=1), color="0.55", lw=1, label="nominal")
    ax.plot(t, np.linalg.norm(learned - fw, axis=1), color="tab:blue", lw=1, label="learned")
    ax.set_ylabel("|F - F_wish| [N]")
    ax.set_xlabel("t [s]")
    axes[0].legend(loc="upper right", fontsize=8, ncol=3)
    fig.suptitle(f"Force preference matching ({LABELS.get(variant, variant)})")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return Path(path)


def write_outputs(report: FitReport, out: Path) -> dict[str, Path]:
    """Write every output file of ``lfh fit`` into the folder ``out``."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    files = {}
    files["metrics"] = out / "metrics.json"
    files["metrics"].write_text(json.dumps(report.to_json(), indent=2))
    for name, v in report.variants.items():
        files[f"gains-{name}"] = save_gains(out / f"gains-{name}.toml", report.session.group_names,
                                            v.theta, variant=name, method=v.method,
                                            source=report.session.source)
    md = ["# lfh fit report", "",
          f"Session: `{report.session.source}`; {report.session.n} samples, "
          f"{report.problem.idx.size} informative"
          + (f", {report.problem.n_excluded} excluded (infeasible nominal QP)"
             if report.problem.n_excluded else "")
          + (f", {report.problem.n_saturated} with the nominal force clipped at "
             f"f_max = {report.session.f_max:g} N" if report.problem.n_saturated else "")
          + ".", "", table(report), "", "![forces](forces.png)", ""]
    if report.joined is not None and len(report.joined.flights) > 1:
        md[4:4] = [f"Joint fit of {len(report.joined.flights)} flights "
                   f"(--flight-weight {report.flight_weight}); per flight, on its own edits:",
                   "", flights_table(report), ""]
    if report.cross_validation is not None:
        md += ["## Leave-one-flight-out", "", cv_table(report.cross_validation), "",
               "![cross-validation](cross_validation.png)", ""]
        files["cross_validation"] = plot_cross_validation(report.cross_validation,
                                                          out / "cross_validation.png")
    files["report"] = out / "report.md"
    files["report"].write_text("\n".join(md))
    files["forces"] = plot_forces(report, out / "forces.png")
    return files
