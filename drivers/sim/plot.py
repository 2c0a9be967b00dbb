"""Top-view figures of simulated flights: obstacles, trajectories, velocity and force arrows."""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path

import numpy as np

from drivers.sim.world import GROUP_RGBA, WorldSpec
from lfh_casadi.qp import forces as forces_mod
from lfh_casadi.session.model import Session

#: arrow lengths in the top view: metres per (m/s) and per N
VEL_SCALE_M_PER_M_S = 0.5
FORCE_SCALE_M_PER_N = 1.2


def draw_world(ax, world: WorldSpec) -> None:
    """Obstacle footprints (filled with the group colour) and their names."""
    from matplotlib.patches import Circle, Polygon

    for o in world.obstacles:
        fp = o.footprint()
        rgba = GROUP_RGBA.get(o.group, (0.7, 0.3, 0.7, 1.0))
        if fp["kind"] == "circle":
            patch = Circle(fp["xy"], fp["r"], fc=rgba, ec="k", lw=0.6, alpha=0.85, zorder=2)
            centre = fp["xy"]
        else:
            patch = Polygon(fp["xy"], closed=True, fc=rgba, ec="k", lw=0.6, alpha=0.85, zorder=2)
            centre = fp["xy"].mean(axis=0)
        ax.add_patch(patch)
        ax.annotate(o.name, centre, xytext=(0, 0), textcoords="offset points", ha="center",
                    va="center", fontsize=7.5, weight="bold", zorder=6,
                    bbox=dict(boxstyle="round,pad=0.15", fc="white", ec="none", alpha=0.75))


def draw_flight(ax, world: WorldSpec, session: Session, every_s: float = 0.5,
                edits: bool = False) -> None:
    """Trajectory, start, velocity (green) and force (red) arrows of one recorded flight."""
    force = forces_mod.solve(session, session.theta0).force
    xy = session.x_p[:, :2]
    ax.plot(xy[:, 0], xy[:, 1], color="k", lw=1.0, zorder=3)
    ax.plot(*xy[0], marker="*", color="tab:blue", ms=14, zorder=7, ls="none")
    dt = float(np.median(np.diff(session.t)))
    step = max(1, int(round(every_s / dt)))
    idx = np.arange(0, session.n, step)
    v = session.x_v[idx, :2] * VEL_SCALE_M_PER_M_S
    ax.quiver(xy[idx, 0], xy[idx, 1], v[:, 0], v[:, 1], angles="xy", scale_units="xy", scale=1,
              color="tab:green", width=0.0025, zorder=4)
    # force arrows where there is a force, at a finer spacing
    fidx = np.arange(0, session.n, max(1, step // 2))
    fmag = np.linalg.norm(force[fidx], axis=1)
    fidx = fidx[fmag > 0.03]
    f = force[fidx, :2] * FORCE_SCALE_M_PER_N
    ax.quiver(xy[fidx, 0], xy[fidx, 1], f[:, 0], f[:, 1], angles="xy", scale_units="xy", scale=1,
              color="tab:red", width=0.004, zorder=5)
    ann = session.annotations
    if edits and ann is not None and ann.m:
        j = np.clip(np.searchsorted(session.t, ann.t), 0, session.n - 1)
        ax.plot(xy[j, 0], xy[j, 1], "k^", ms=6, zorder=8, ls="none")
        for jj, rho in zip(j, ann.rho, strict=True):
            ax.annotate(f"x{rho:.2f}", xy[jj], xytext=(4, 4), textcoords="offset points",
                        fontsize=7, zorder=8, color="k")


def before_after(world: WorldSpec, nominal: Session, learned: Session, path: Path,
                 group_bars: Mapping[str, Mapping[str, float]] | None = None,
                 preference: Mapping[str, str] | None = None, title: str = "") -> Path:
    """Two top views (nominal flight with its edits, flight with learned gains) and per-group bars.

    Parameters
    ----------
    world
        The obstacles to draw.
    nominal, learned
        The two recorded flights (each session's ``theta0`` is the gains it flew).
    group_bars
        ``{series label: {group: value}}`` for the right-hand bar chart (e.g. force
        impulse per group of each flight), drawn relative to the first series;
        omitted when None.
    preference
        ``{group: what the edits asked}`` written under the bars.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.lines import Line2D

    ncol = 3 if group_bars else 2
    widths = [1, 1, 0.62][:ncol]
    fig, axes = plt.subplots(1, ncol, figsize=(7.2 * ncol - (2.6 if ncol == 3 else 0), 6.4),
                             gridspec_kw={"width_ratios": widths})
    lo = np.minimum(nominal.x_p[:, :2].min(0), learned.x_p[:, :2].min(0)) - 2.5
    hi = np.maximum(nominal.x_p[:, :2].max(0), learned.x_p[:, :2].max(0)) + 2.5
    for ax, s, name in ((axes[0], nominal, "before: nominal gains (with the edits)"),
                        (axes[1], learned, "after: learned gains")):
        draw_world(ax, world)
        draw_flight(ax, world, s, edits=s is nominal)
        ax.set_xlim(lo[0], hi[0])
        ax.set_ylim(lo[1], hi[1])
        ax.set_aspect("equal")
        ax.set_xlabel("x [m]")
        ax.set_ylabel("y [m]")
        ax.set_title(name, fontsize=11)
        ax.grid(alpha=0.25)
    handles = [Line2D([], [], color="k", lw=1, label="trajectory"),
               Line2D([], [], marker="*", color="tab:blue", ls="none", ms=10, label="start"),
               Line2D([], [], color="tab:green", lw=2,
                      label=f"velocity ({VEL_SCALE_M_PER_M_S} m per m/s)"),
               Line2D([], [], color="tab:red", lw=2,
                      label=f"force ({FORCE_SCALE_M_PER_N} m per N)"),
               Line2D([], [], marker="^", color="k", ls="none", label="edit (x force scale)")]
    axes[0].legend(handles=handles, loc="center", fontsize=7.5, framealpha=0.9)
    if group_bars:
        ax = axes[2]
        groups = list(world.group_names)
        series = list(group_bars)
        base = group_bars[series[0]]
        w = 0.8 / len(series)
        colours = ["0.55", "tab:orange", "tab:blue", "tab:purple"]
        top = 1.0
        for k, label in enumerate(series):
            vals = np.array([group_bars[label].get(g, 0.0) / base[g] if base.get(g, 0.0) > 0
                             else np.nan for g in groups])
            x = np.arange(len(groups)) + (k - (len(series) - 1) / 2) * w
            ax.bar(x, vals, w, label=label, color=colours[k % len(colours)])
            for xi, vi in zip(x, vals, strict=True):
                if np.isfinite(vi):
                    ax.text(xi, vi + 0.03, f"{vi:.2f}", ha="center", va="bottom", fontsize=6.5,
                            rotation=90)
            top = max(top, float(np.nanmax(vals, initial=1.0)))
        ax.axhline(1.0, color="k", lw=0.8, ls=":")
        ax.set_ylim(0, top * 1.25)
        ticks = [f"{g}\n({preference[g]})" if preference and g in preference else g for g in groups]
        ax.set_xticks(np.arange(len(groups)), ticks)
        for t, g in zip(ax.get_xticklabels(), groups, strict=True):
            t.set_color(np.array(GROUP_RGBA.get(g, (0, 0, 0, 1))[:3]) * 0.8)
            t.set_fontweight("bold")
        ax.set_ylabel(f"force impulse per group / {series[0]}")
        ax.set_title("force per obstacle group, relative to the nominal flight", fontsize=10)
        ax.legend(fontsize=7.5, loc="upper right")
        ax.grid(axis="y", alpha=0.25)
    if title:
        fig.suptitle(title, fontsize=12)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return Path(path)
