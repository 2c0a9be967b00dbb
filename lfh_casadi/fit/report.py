"""Writing a fit's outputs: metrics.json, gains-*.toml, report.md, forces.png."""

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
          + ".", "", table(report), "", "![forces](forces.png)", ""]
    files["report"] = out / "report.md"
    files["report"].write_text("\n".join(md))
    files["forces"] = plot_forces(report, out / "forces.png")
    return files
