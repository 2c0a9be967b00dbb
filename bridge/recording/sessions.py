"""Recordings to sessions: the haptic-loop samples of a recording as a Session.

:func:`load_session` builds a :class:`~lfh_casadi.session.model.Session` from
the ``lfh/<robot>/sample`` messages of a recording (intact or truncated,
read by :func:`bridge.recording.reader.read_messages`); ``lfh fit RECORDING``
uses it through :data:`lfh_casadi.cli.inputs.READERS`. Which samples are kept
is the documented rule of ``docs/rig.md`` (:func:`session_from_samples`).
"""

from __future__ import annotations

import logging
from collections.abc import Iterable
from pathlib import Path

import numpy as np

from bridge import decoding as D
from bridge import messages as M
from bridge.errors import RecordingError
from bridge.recording.reader import ReadReport, read_messages
from lfh_casadi.errors import ValidationError
from lfh_casadi.qp.status import Status
from lfh_casadi.session.model import DEFAULT_THETA_BOUNDS, Session

log = logging.getLogger(__name__)


def samples(path: str | Path, robot: str | None = None,
            report: ReadReport | None = None) -> tuple[list[M.Sample], int]:
    """Return the decoded ``sample`` messages of one robot, and how many were malformed.

    Parameters
    ----------
    robot
        Robot id; default: the only robot with samples in the recording.
    """
    report = ReadReport() if report is None else report
    by_robot: dict[str, list[bytes]] = {}
    for msg in read_messages(path, report):
        parts = msg.key.split("/")
        if len(parts) == 3 and parts[0] == "lfh" and parts[2] == "sample":
            by_robot.setdefault(parts[1], []).append(msg.data)
    if robot is None:
        if len(by_robot) > 1:
            raise ValidationError("robot", f"the recording holds samples of {sorted(by_robot)}; "
                                           "choose one (robot=NAME)", str(path))
        robot = next(iter(by_robot), None)
    raw = by_robot.get(robot or "", [])
    out, bad = [], 0
    for data in raw:
        smp = D.safe_decode(M.Sample.ros_type, data)
        if smp is None:
            bad += 1
        else:
            out.append(smp)
    return out, bad


def session_from_samples(items: Iterable[M.Sample], source: str | None = None,
                         theta_bounds: tuple[float, float] = DEFAULT_THETA_BOUNDS) -> Session:
    """Build a session from haptic-loop samples (the documented rule of docs/rig.md).

    Left out: samples with ``BAD_INPUT`` or the watchdog bit (their force was
    not the QP's), with non-finite inputs, and with a loop time ``t`` that does
    not increase. Group names are the longest gains list seen (groups are only
    ever appended); ``theta0`` holds the gains of each group's first sample
    (a warning says when gains changed during the flight); ``k_f``,
    ``dt_ref`` and ``f_max`` (the loop's force limit; None in recordings made
    before samples carried it) are those of the first sample. Rows are padded to the largest
    row count (``group = -1`` in unused slots).
    """
    kept: list[M.Sample] = []
    last_t = -np.inf
    for s in items:
        if s.status & (Status.BAD_INPUT | Status.WATCHDOG):
            continue
        if not (np.isfinite(s.x_p).all() and np.isfinite(s.x_v).all()
                and np.isfinite(s.x_vd).all() and np.isfinite(s.u_ref).all()):
            continue
        if not s.t > last_t:
            continue
        last_t = s.t
        kept.append(s)
    if not kept:
        raise RecordingError("sample", "no usable haptic-loop samples (lfh/<robot>/sample) "
                                       "in the recording; record a flight with the haptic "
                                       "loop running (lfh up, lfh record)", source)
    first = kept[0]
    d = first.dim
    kept = [s for s in kept if s.dim == d]
    names: tuple[str, ...] = ()
    theta: dict[str, tuple[float, float]] = {}
    changed = False
    for s in kept:
        g = s.gains.group_names
        if len(g) > len(names):
            if g[:len(names)] != names:
                raise RecordingError("gains", f"group names changed during the flight "
                                              f"({names} -> {g}); groups may only be appended: "
                                              "record one flight per constraint set", source)
            names = g
        for name, k in s.gains.as_dict().items():
            if name not in theta:
                theta[name] = k
            elif theta[name] != k:
                changed = True
    if changed:
        log.warning("%s: gains changed during the flight; theta0 = each group's first gains",
                    source)
    n = len(kept)
    m = max(max(s.constraints.constraints.m for s in kept), 1)
    arr = {k: np.zeros((n, d)) for k in ("x_p", "x_v", "x_vd", "u_ref")}
    h = np.zeros((n, m))
    grad = np.zeros((n, m, d))
    hess = np.zeros((n, m, d, d))
    group = -np.ones((n, m), dtype=np.int64)
    t = np.zeros(n)
    for j, s in enumerate(kept):
        t[j] = s.t
        for name in ("x_p", "x_v", "x_vd", "u_ref"):
            arr[name][j] = getattr(s, name)
        rows = s.constraints.constraints
        r = rows.m
        h[j, :r], grad[j, :r], hess[j, :r], group[j, :r] = rows.h, rows.grad, rows.hess, rows.group
    theta0 = np.array([theta[g] for g in names], dtype=float).reshape(len(names), 2)
    return Session(t=t, h=h, grad_h=grad, hess_h=hess, group=group, group_names=names,
                   theta0=theta0, k_f=first.k_f, theta_bounds=theta_bounds,
                   dt_ref=first.dt_ref, f_max=first.f_max, source=source, **arr)


def load_session(path: str | Path, robot: str | None = None) -> Session:
    """Return the session of a recording (``.mcap`` file or rosbag2 folder), cut or not."""
    report = ReadReport()
    items, bad = samples(path, robot, report)
    if report.truncated:
        log.warning("%s: the recording is truncated (killed recorder?); read %d messages up "
                    "to the cut", path, report.messages)
    if bad:
        log.warning("%s: %d malformed sample payloads skipped", path, bad)
    return session_from_samples(items, source=str(path))
