"""Edits and ``lfh fit`` on a recorded flight, for the end-to-end tests."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np

from lfh_casadi.qp.forces import solve
from lfh_casadi.session.files import save_annotations
from lfh_casadi.session.model import Annotations, Session
from tests.support import REPO_ROOT


def edits_at_force_peaks(session: Session, rho: tuple[float, ...], min_gap_s: float = 0.3,
                         length_scale: float = 0.3) -> Annotations:
    """Return edits ``rho`` at the largest nominal forces, at least ``min_gap_s`` apart.

    Parameters
    ----------
    session : Session
        The recorded flight; its forces are re-solved at its own nominal gains.
    rho : tuple of float
        The force scale of each edit, the first at the earliest picked instant.
    min_gap_s : float
        Smallest time between two edits [s].
    length_scale : float
        How far each edit spreads [s].

    Returns
    -------
    Annotations
        One edit per ``rho`` (fewer if the flight has fewer separate peaks).
    """
    f0 = np.linalg.norm(solve(session, session.theta0).force, axis=1)
    assert f0.max() > 0.1, "the flight never came near an obstacle"
    picked: list[int] = []
    for j in np.argsort(-f0):
        if f0[j] <= 0.0:
            break
        if all(abs(session.t[j] - session.t[k]) > min_gap_s for k in picked):
            picked.append(int(j))
        if len(picked) == len(rho):
            break
    picked.sort()
    return Annotations(session.t[picked], np.asarray(rho, dtype=float)[:len(picked)],
                       length_scale)


def lfh_fit(recording: Path, edits: Annotations, out: Path, variant: str = "global",
            method: str = "diffqp", timeout_s: float = 100.0) -> dict:
    """Run ``lfh fit`` on a recording with ``edits``; return its ``metrics.json`` document.

    Parameters
    ----------
    recording : Path
        The recorder's output folder (or any session file ``lfh fit`` reads).
    edits : Annotations
        Written to ``out.parent / "edits.toml"`` and passed with ``--annotations``.
    out : Path
        ``lfh fit --out``.
    variant, method : str
        ``--variant`` and ``--method``.
    timeout_s : float
        How long the fit may take.

    Returns
    -------
    dict
        ``metrics.json`` (``{"variants": {"nominal": ..., variant: ...}, ...}``), with the
        fit's stdout under ``"stdout"``.
    """
    ann = Path(out).parent / "edits.toml"
    save_annotations(edits, ann)
    fit = subprocess.run([sys.executable, "-m", "lfh_casadi.cli.main", "fit", str(recording),
                          "--annotations", str(ann), "--variant", variant, "--method", method,
                          "--out", str(out), "--quiet"],
                         capture_output=True, text=True, timeout=timeout_s, cwd=REPO_ROOT)
    assert fit.returncode == 0, fit.stderr
    doc = json.loads((Path(out) / "metrics.json").read_text())
    doc["stdout"] = fit.stdout
    return doc


def assert_the_fit_reduced_the_mse(metrics: dict, variant: str = "global") -> None:
    """Assert ``variant`` matches the edits better than the nominal gains (exact re-solve)."""
    v = metrics["variants"]
    learned, nominal = v[variant], v["nominal"]
    assert learned["mse_reduction_pct"] > 0, (learned, nominal)
    assert learned["mse"] < nominal["mse"], (learned["mse"], nominal["mse"])
    assert learned["gains"] != nominal["gains"], learned["gains"]
