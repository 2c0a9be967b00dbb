"""Sessions: one recorded flight, everything needed to re-solve its CBF-QPs.

A :class:`Session` holds ``N`` samples with their constraint rows padded to
``m`` slots (``group = -1`` marks an unused slot), the group names, nominal
gains ``theta0`` per group, the force gain ``k_f`` and, optionally, the user's
sparse edits (:class:`Annotations`).  Two file formats read into it:

* the **plain-array .npz layout** (see :func:`load_npz` and the README), which
  other tools can write with numpy alone;
* the project's own **.lfhs** format (:func:`save` / :func:`load`): a zip
  holding ``session.json`` (format name and version, units, group names,
  gains, scalars, annotations) and one ``.npy`` per array, with constraint
  rows stored ragged (``row_ptr``) instead of padded.

Every loader validates shapes, finiteness, group ids, increasing times,
``rho >= 0`` and ``r > 0`` and raises :class:`~lfh_casadi.errors.ValidationError`
naming the key.
"""

from __future__ import annotations

import io
import json
import zipfile
import zlib
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from lfh_casadi.errors import ValidationError

FORMAT_NAME = "lfh-session"
FORMAT_VERSION = 1
#: Ω used when a session gives no ``theta_bounds``.
DEFAULT_THETA_BOUNDS = (0.05, 50.0)
#: GP observation noise variance used when none is given.
DEFAULT_GP_NOISE = 1e-4
#: GP length scale [s] used when none is given.
DEFAULT_GP_LENGTH_SCALE = 0.5


@dataclass(frozen=True)
class Annotations:
    """The user's sparse force edits.

    Attributes
    ----------
    t
        (M,) times [s] of the edits.
    rho
        (M,) force scale at each edit (``>= 0``; 1 keeps the nominal force).
    length_scale
        GP length scale ``r`` [s]: how far an edit spreads in time.
    noise
        GP observation noise variance.
    """

    t: np.ndarray
    rho: np.ndarray
    length_scale: float = DEFAULT_GP_LENGTH_SCALE
    noise: float = DEFAULT_GP_NOISE

    def __post_init__(self) -> None:
        t = np.asarray(self.t, dtype=float).reshape(-1)
        rho = np.asarray(self.rho, dtype=float).reshape(-1)
        if t.shape != rho.shape:
            raise ValidationError("annot_rho", f"expected {t.shape[0]} values to match annot_t, "
                                               f"got {rho.shape[0]}")
        if not np.all(np.isfinite(t)):
            raise ValidationError("annot_t", "edit times must be finite")
        if not np.all(np.isfinite(rho)) or np.any(rho < 0):
            raise ValidationError("annot_rho",
                                  f"force scales must be finite and >= 0, got {rho.tolist()}")
        if not (np.isfinite(self.length_scale) and self.length_scale > 0):
            raise ValidationError("gp_length_scale", f"must be > 0 [s], got {self.length_scale!r}")
        if not (np.isfinite(self.noise) and self.noise >= 0):
            raise ValidationError("gp_noise", f"must be >= 0, got {self.noise!r}")
        order = np.argsort(t, kind="stable")
        object.__setattr__(self, "t", t[order])
        object.__setattr__(self, "rho", rho[order])
        object.__setattr__(self, "length_scale", float(self.length_scale))
        object.__setattr__(self, "noise", float(self.noise))

    @property
    def m(self) -> int:
        """Number of edits."""
        return int(self.t.shape[0])


@dataclass(frozen=True, eq=False)
class Session:
    """One recorded flight (see the module docstring).

    Attributes
    ----------
    t
        (N,) sample times [s], strictly increasing.
    x_p, x_v, x_vd, u_ref
        (N, d) position [m], velocity [m/s], commanded velocity [m/s] and
        reference acceleration [m/s^2].  ``u_ref`` is authoritative.
    h
        (N, m) barrier values [m] (0 in unused slots).
    grad_h
        (N, m, d) barrier gradients.
    hess_h
        (N, m, d, d) barrier Hessians [1/m].
    group
        (N, m) group index of each slot, ``-1`` = unused.
    group_names
        (G,) names of the groups.
    theta0
        (G, 2) nominal ``(k1, k2)`` per group.
    k_f
        force gain [N per m/s^2].
    theta_bounds
        admissible ``(k_min, k_max)`` of every gain (Ω).
    dt_ref
        the time constant ``Δt`` of ``u_ref`` [s], if known.
    f_max
        the force limit ``|F| <= f_max`` [N] the loop applied, if known
        (``None``: files written before it was recorded; then the offline
        forces are not clipped). :func:`lfh_casadi.qp.forces.solve` clips
        like the loop did, so replays, the editor and the fit see the force
        the operator felt.
    annotations
        the user's edits, if any.
    """

    t: np.ndarray
    x_p: np.ndarray
    x_v: np.ndarray
    x_vd: np.ndarray
    u_ref: np.ndarray
    h: np.ndarray
    grad_h: np.ndarray
    hess_h: np.ndarray
    group: np.ndarray
    group_names: tuple[str, ...]
    theta0: np.ndarray
    k_f: float
    theta_bounds: tuple[float, float] = DEFAULT_THETA_BOUNDS
    dt_ref: float | None = None
    annotations: Annotations | None = None
    f_max: float | None = None
    source: str | None = field(default=None, compare=False)

    def __post_init__(self) -> None:
        _validate(self)

    @property
    def n(self) -> int:
        """Number of samples N."""
        return int(self.t.shape[0])

    @property
    def d(self) -> int:
        """Spatial dimension."""
        return int(self.x_v.shape[1])

    @property
    def m(self) -> int:
        """Number of constraint slots per sample."""
        return int(self.h.shape[1])

    @property
    def n_groups(self) -> int:
        """Number of groups G."""
        return len(self.group_names)

    @property
    def used(self) -> np.ndarray:
        """(N, m) bool: the slot holds a constraint."""
        return self.group >= 0

    def with_annotations(self, annotations: Annotations | None) -> "Session":
        """Return a copy with other annotations."""
        return replace(self, annotations=annotations)

    def subset(self, idx: np.ndarray) -> "Session":
        """Return a session with the samples ``idx`` only (times stay as recorded)."""
        idx = np.asarray(idx)
        return replace(
            self, t=self.t[idx], x_p=self.x_p[idx], x_v=self.x_v[idx], x_vd=self.x_vd[idx],
            u_ref=self.u_ref[idx], h=self.h[idx], grad_h=self.grad_h[idx],
            hess_h=self.hess_h[idx], group=self.group[idx])


def _arr(value, name: str, source: str | None, dtype=float) -> np.ndarray:
    try:
        a = np.asarray(value, dtype=dtype)
    except (TypeError, ValueError) as exc:
        raise ValidationError(name, f"cannot be read as {np.dtype(dtype).name} array ({exc})",
                              source) from None
    return a


def _validate(s: Session) -> None:
    src = s.source
    t = _arr(s.t, "t", src)
    if t.ndim != 1 or t.shape[0] < 1:
        raise ValidationError("t", f"expected shape (N,) with N >= 1, got {t.shape}", src)
    n = t.shape[0]
    if not np.all(np.isfinite(t)):
        raise ValidationError("t", "sample times must be finite", src)
    if n > 1 and np.any(np.diff(t) <= 0):
        k = int(np.flatnonzero(np.diff(t) <= 0)[0])
        raise ValidationError("t", f"sample times must increase strictly; "
                                   f"t[{k}]={t[k]} >= t[{k+1}]={t[k+1]}", src)
    vecs = {}
    d = None
    for name in ("x_p", "x_v", "x_vd", "u_ref"):
        a = _arr(getattr(s, name), name, src)
        if (a.ndim != 2 or a.shape[0] != n or a.shape[1] not in (2, 3)
                or (d is not None and a.shape[1] != d)):
            want = f"({n}, {d})" if d else f"({n}, d) with d in (2, 3)"
            raise ValidationError(name, f"expected shape {want}, got {a.shape}", src)
        d = a.shape[1]
        if not np.all(np.isfinite(a)):
            j = int(np.flatnonzero(~np.isfinite(a).all(axis=1))[0])
            raise ValidationError(name, f"non-finite value at sample {j}", src)
        vecs[name] = a
    group = _arr(s.group, "group", src, dtype=float)
    if group.ndim != 2 or group.shape[0] != n:
        raise ValidationError("group", f"expected shape ({n}, m), got {group.shape}", src)
    if not np.all(np.isfinite(group)) or np.any(group != np.round(group)):
        raise ValidationError("group", "group ids must be integers (-1 = unused slot)", src)
    group = group.astype(np.int64)
    m = group.shape[1]
    h = _arr(s.h, "h", src)
    grad = _arr(s.grad_h, "grad_h", src)
    hess = _arr(s.hess_h, "hess_h", src)
    for name, a, shape in (("h", h, (n, m)), ("grad_h", grad, (n, m, d)),
                           ("hess_h", hess, (n, m, d, d))):
        if a.shape != shape:
            raise ValidationError(name, f"expected shape {shape}, got {a.shape}", src)
    names = tuple(str(x) for x in np.asarray(s.group_names, dtype=object).reshape(-1))
    g_count = len(names)
    if g_count == 0 and m > 0 and np.any(group >= 0):
        raise ValidationError("group_names",
                              "no group names given but constraint slots are used", src)
    if len(set(names)) != g_count:
        raise ValidationError("group_names", f"names must be unique, got {list(names)}", src)
    if np.any(group < -1) or np.any(group >= g_count):
        bad = group[(group < -1) | (group >= g_count)][0]
        raise ValidationError("group",
                              f"group id {bad} out of range; expected -1 or 0..{g_count - 1}", src)
    used = group >= 0
    for name, a in (("h", h), ("grad_h", grad), ("hess_h", hess)):
        flat = a.reshape(n, m, -1)
        bad = used & ~np.isfinite(flat).all(axis=2)
        if bad.any():
            j, i = (int(v[0]) for v in np.nonzero(bad))
            raise ValidationError(name, f"non-finite value at sample {j}, slot {i}", src)
    # unused slots are zeroed so they can never leak into a solve
    h = np.where(used, h, 0.0)
    grad = np.where(used[..., None], grad, 0.0)
    hess = np.where(used[..., None, None], hess, 0.0)
    theta0 = _arr(s.theta0, "theta0", src)
    if theta0.shape != (g_count, 2):
        raise ValidationError("theta0", f"expected shape ({g_count}, 2) (k1, k2 per group), "
                                        f"got {theta0.shape}", src)
    if not np.all(np.isfinite(theta0)) or np.any(theta0 <= 0):
        raise ValidationError("theta0", "nominal gains must be finite and > 0", src)
    try:
        k_f = float(s.k_f)
    except (TypeError, ValueError):
        raise ValidationError("k_f", f"expected a number, got {s.k_f!r}", src) from None
    if not (np.isfinite(k_f) and k_f > 0):
        raise ValidationError("k_f", f"force gain must be finite and > 0, got {k_f!r}", src)
    bounds = _arr(s.theta_bounds, "theta_bounds", src).reshape(-1)
    if bounds.shape != (2,):
        raise ValidationError("theta_bounds",
                              f"expected [k_min, k_max], got {s.theta_bounds!r}", src)
    lo, hi = (float(v) for v in bounds)
    if not (np.isfinite(lo) and np.isfinite(hi) and 0 < lo < hi):
        raise ValidationError("theta_bounds",
                              f"expected 0 < k_min < k_max, got {s.theta_bounds!r}", src)
    dt_ref = None if s.dt_ref is None else float(s.dt_ref)
    if dt_ref is not None and not (np.isfinite(dt_ref) and dt_ref > 0):
        raise ValidationError("dt_ref", f"must be > 0 [s], got {dt_ref!r}", src)
    f_max = None if s.f_max is None else float(s.f_max)
    if f_max is not None and not (np.isfinite(f_max) and f_max > 0):
        raise ValidationError("f_max", f"the force limit must be finite and > 0 [N] (or absent: "
                                       f"not clipped), got {f_max!r}", src)
    for k, v in vecs.items():
        object.__setattr__(s, k, v)
    for k, v in (("t", t), ("h", h), ("grad_h", grad), ("hess_h", hess), ("group", group),
                 ("group_names", names), ("theta0", theta0), ("k_f", k_f),
                 ("theta_bounds", (lo, hi)), ("dt_ref", dt_ref), ("f_max", f_max)):
        object.__setattr__(s, k, v)


# ----------------------------------------------------------------- npz layout

_NPZ_REQUIRED = ("t", "x_p", "x_v", "x_vd", "u_ref", "h", "grad_h", "hess_h", "group",
                 "group_names", "theta0", "k_f")


def from_arrays(arrays: dict, source: str | None = None) -> Session:
    """Build a session from the plain-array layout (a dict of arrays).

    Unknown keys are ignored.  See the README for the table of keys.
    """
    missing = [k for k in _NPZ_REQUIRED if k not in arrays]
    if missing:
        raise ValidationError(missing[0], f"required key missing (also missing: {missing[1:]})"
                              if len(missing) > 1 else "required key missing", source)
    annotations = None
    if "annot_t" in arrays or "annot_rho" in arrays:
        if "annot_t" not in arrays or "annot_rho" not in arrays:
            raise ValidationError("annot_t", "annot_t and annot_rho must be given together", source)
        try:
            annotations = Annotations(
                arrays["annot_t"], arrays["annot_rho"],
                length_scale=float(arrays.get("gp_length_scale", DEFAULT_GP_LENGTH_SCALE)),
                noise=float(arrays.get("gp_noise", DEFAULT_GP_NOISE)))
        except ValidationError as exc:
            raise ValidationError(exc.field, str(exc).split(": ", 1)[-1], source) from None
    bounds = arrays.get("theta_bounds", DEFAULT_THETA_BOUNDS)
    bounds = np.asarray(bounds, dtype=float).reshape(-1)
    if bounds.shape != (2,):
        raise ValidationError("theta_bounds",
                              f"expected shape (2,) [k_min, k_max], got {bounds.shape}", source)
    dt_ref = arrays.get("dt_ref")
    f_max = arrays.get("f_max")
    return Session(
        t=arrays["t"], x_p=arrays["x_p"], x_v=arrays["x_v"], x_vd=arrays["x_vd"],
        u_ref=arrays["u_ref"], h=arrays["h"], grad_h=arrays["grad_h"], hess_h=arrays["hess_h"],
        group=arrays["group"],
        group_names=tuple(np.asarray(arrays["group_names"]).reshape(-1).tolist()),
        theta0=arrays["theta0"],
        k_f=np.asarray(arrays["k_f"]).reshape(-1)[0] if np.size(arrays["k_f"]) == 1
        else arrays["k_f"],
        theta_bounds=(bounds[0], bounds[1]),
        dt_ref=None if dt_ref is None else float(np.asarray(dt_ref).reshape(-1)[0]),
        f_max=None if f_max is None else float(np.asarray(f_max).reshape(-1)[0]),
        annotations=annotations, source=source)


def load_npz(path: str | Path) -> Session:
    """Read the plain-array ``.npz`` layout (no pickle)."""
    path = Path(path)
    try:
        with np.load(path, allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
    except FileNotFoundError:
        raise ValidationError("path", "file not found", str(path)) from None
    except (ValueError, OSError, EOFError, zlib.error, zipfile.BadZipFile) as exc:
        raise ValidationError("path", f"not a readable .npz file ({exc})", str(path)) from None
    return from_arrays(arrays, source=str(path))


def to_arrays(s: Session) -> dict[str, np.ndarray]:
    """Return the plain-array layout of ``s`` (what :func:`save_npz` writes)."""
    out = {
        "t": s.t, "x_p": s.x_p, "x_v": s.x_v, "x_vd": s.x_vd, "u_ref": s.u_ref,
        "h": s.h, "grad_h": s.grad_h, "hess_h": s.hess_h, "group": s.group,
        "group_names": np.asarray(s.group_names, dtype=str), "theta0": s.theta0,
        "k_f": np.asarray(s.k_f), "theta_bounds": np.asarray(s.theta_bounds),
    }
    if s.dt_ref is not None:
        out["dt_ref"] = np.asarray(s.dt_ref)
    if s.f_max is not None:
        out["f_max"] = np.asarray(s.f_max)
    if s.annotations is not None:
        a = s.annotations
        out.update(annot_t=a.t, annot_rho=a.rho, gp_length_scale=np.asarray(a.length_scale),
                   gp_noise=np.asarray(a.noise))
    return out


def save_npz(s: Session, path: str | Path) -> Path:
    """Write ``s`` in the plain-array ``.npz`` layout."""
    path = Path(path)
    np.savez_compressed(path, **to_arrays(s))
    return path


# ------------------------------------------------------------- .lfhs format

def save(s: Session, path: str | Path) -> Path:
    """Write ``s`` in the project's own ``.lfhs`` format (atomic rename)."""
    path = Path(path)
    used = s.used
    row_ptr = np.concatenate([[0], np.cumsum(used.sum(axis=1))]).astype(np.int64)
    arrays = {
        "t": s.t, "x_p": s.x_p, "x_v": s.x_v, "x_vd": s.x_vd, "u_ref": s.u_ref,
        "row_ptr": row_ptr, "h": s.h[used], "grad_h": s.grad_h[used],
        "hess_h": s.hess_h[used], "group": s.group[used].astype(np.int32),
    }
    meta = {
        "format": FORMAT_NAME, "version": FORMAT_VERSION,
        "units": {"t": "s", "x_p": "m", "x_v": "m/s", "x_vd": "m/s", "u_ref": "m/s^2",
                  "h": "m", "k_f": "N/(m/s^2)", "f_max": "N"},
        "n_samples": s.n, "dim": s.d, "group_names": list(s.group_names),
        "theta0": s.theta0.tolist(), "k_f": s.k_f, "theta_bounds": list(s.theta_bounds),
        "dt_ref": s.dt_ref, "f_max": s.f_max, "annotations": None,
    }
    if s.annotations is not None:
        a = s.annotations
        meta["annotations"] = {"t": a.t.tolist(), "rho": a.rho.tolist(),
                               "length_scale": a.length_scale, "noise": a.noise}
    tmp = path.with_name(path.name + ".tmp")
    with zipfile.ZipFile(tmp, "w", compression=zipfile.ZIP_DEFLATED) as z:
        z.writestr("session.json", json.dumps(meta, indent=1))
        for k, v in arrays.items():
            buf = io.BytesIO()
            np.save(buf, np.ascontiguousarray(v), allow_pickle=False)
            z.writestr(f"{k}.npy", buf.getvalue())
    tmp.replace(path)
    return path


def load(path: str | Path) -> Session:
    """Read a session from ``.lfhs`` or the plain-array ``.npz`` layout (by content)."""
    path = Path(path)
    if not path.exists():
        raise ValidationError("path", "file not found", str(path))
    try:
        with zipfile.ZipFile(path) as z:
            names = set(z.namelist())
            if "session.json" not in names:
                is_lfhs = False
            else:
                is_lfhs = True
                meta = json.loads(z.read("session.json"))
                arrays = {n[:-4]: np.load(io.BytesIO(z.read(n)), allow_pickle=False)
                          for n in names if n.endswith(".npy")}
    except zipfile.BadZipFile:
        raise ValidationError("path", "not a session file (.lfhs or .npz); "
                              "convert recordings with lfh fit RECORDING", str(path)) from None
    except (ValueError, OSError, EOFError, zlib.error) as exc:  # JSONDecodeError is a ValueError
        raise ValidationError("path", f"corrupt session file ({exc})", str(path)) from None
    if not is_lfhs:
        return load_npz(path)
    return _from_lfhs(meta, arrays, str(path))


def _from_lfhs(meta: dict, arrays: dict, source: str) -> Session:
    if not isinstance(meta, dict):
        raise ValidationError("format",
                              f"session.json must hold an object, got {type(meta).__name__}",
                              source)
    if meta.get("format") != FORMAT_NAME:
        raise ValidationError("format",
                              f"expected {FORMAT_NAME!r}, got {meta.get('format')!r}", source)
    if meta.get("version") != FORMAT_VERSION:
        raise ValidationError("version", f"this lfh_casadi reads version {FORMAT_VERSION}, "
                              f"got {meta.get('version')!r}; upgrade lfh_casadi", source)
    for k in ("t", "x_p", "x_v", "x_vd", "u_ref", "row_ptr", "h", "grad_h", "hess_h", "group"):
        if k not in arrays:
            raise ValidationError(k, "array missing from the session file", source)
    n = arrays["t"].shape[0]
    row_ptr = arrays["row_ptr"].astype(np.int64)
    if row_ptr.shape != (n + 1,) or row_ptr[0] != 0 or np.any(np.diff(row_ptr) < 0):
        raise ValidationError("row_ptr", f"expected {n + 1} non-decreasing offsets from 0", source)
    r = int(row_ptr[-1])
    d = int(meta.get("dim", arrays["x_v"].shape[-1]))
    for k, shape in (("h", (r,)), ("grad_h", (r, d)), ("hess_h", (r, d, d)), ("group", (r,))):
        if arrays[k].shape != shape:
            raise ValidationError(k, f"expected shape {shape}, got {arrays[k].shape}", source)
    counts = np.diff(row_ptr)
    m = max(1, int(counts.max(initial=0)))
    slot = np.arange(r) - np.repeat(row_ptr[:-1], counts)
    sample = np.repeat(np.arange(n), counts)
    h = np.zeros((n, m))
    grad = np.zeros((n, m, d))
    hess = np.zeros((n, m, d, d))
    group = -np.ones((n, m), dtype=np.int64)
    h[sample, slot] = arrays["h"]
    grad[sample, slot] = arrays["grad_h"]
    hess[sample, slot] = arrays["hess_h"]
    group[sample, slot] = arrays["group"]
    ann = meta.get("annotations")
    annotations = None
    if ann:
        try:
            annotations = Annotations(ann["t"], ann["rho"],
                                      float(ann.get("length_scale", DEFAULT_GP_LENGTH_SCALE)),
                                      float(ann.get("noise", DEFAULT_GP_NOISE)))
        except ValidationError as exc:
            raise ValidationError(exc.field, str(exc).split(": ", 1)[-1], source) from None
        except (KeyError, TypeError, ValueError, AttributeError) as exc:
            raise ValidationError("annotations", f"expected {{t: [...], rho: [...]}} ({exc!r})",
                                  source) from None
    return Session(
        t=arrays["t"], x_p=arrays["x_p"], x_v=arrays["x_v"], x_vd=arrays["x_vd"],
        u_ref=arrays["u_ref"], h=h, grad_h=grad, hess_h=hess, group=group,
        group_names=tuple(meta.get("group_names", [])), theta0=np.asarray(meta.get("theta0")),
        k_f=meta.get("k_f"), theta_bounds=tuple(meta.get("theta_bounds", DEFAULT_THETA_BOUNDS)),
        dt_ref=meta.get("dt_ref"), f_max=meta.get("f_max"), annotations=annotations,
        source=source)
