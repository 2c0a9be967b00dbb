"""Small human-readable files: annotations (edits) and gains, both TOML.

Annotations (``lfh annotate`` writes them, ``lfh fit --annotations`` reads)::

    format = "lfh-annotations"
    version = 1
    length_scale = 0.3      # GP length scale r [s]
    noise = 0.0001          # GP observation noise variance
    [[edit]]
    t = 12.35               # time of the edit [s]
    rho = 1.8               # force scale at that instant (>= 0)

Gains (``lfh fit`` writes ``gains-VARIANT.toml``; the haptic loop loads it)::

    format = "lfh-gains"
    version = 1
    variant = "topk"
    method = "bilevel"
    [gains.person]
    k1 = 2.4                # clearance gain [1/s^2]
    k2 = 3.1                # approach-rate gain [1/s]
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

from lfh_casadi.errors import ValidationError
from lfh_casadi.session.model import DEFAULT_GP_LENGTH_SCALE, DEFAULT_GP_NOISE, Annotations

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib
import tomli_w


def read_toml(path: str | Path, field: str = "path", what: str = "file") -> dict:
    """Return the TOML document at ``path``.

    Raises
    ------
    ValidationError
        ``field`` named, with the path: "<what> not found" or "not valid TOML (...)".
    """
    path = Path(path)
    try:
        with open(path, "rb") as fh:
            return tomllib.load(fh)
    except FileNotFoundError:
        raise ValidationError(field, f"{what} not found", str(path)) from None
    except tomllib.TOMLDecodeError as exc:
        raise ValidationError(field, f"not valid TOML ({exc})", str(path)) from None


def _atomic_write(path: Path, text: str) -> Path:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(text)
    tmp.replace(path)
    return path


def save_annotations(ann: Annotations, path: str | Path) -> Path:
    """Write edits and GP settings to a TOML file (atomic rename)."""
    doc = {"format": "lfh-annotations", "version": 1, "length_scale": ann.length_scale,
           "noise": ann.noise,
           "edit": [{"t": float(t), "rho": float(r)} for t, r in zip(ann.t, ann.rho, strict=True)]}
    return _atomic_write(Path(path), tomli_w.dumps(doc))


def load_annotations(path: str | Path) -> Annotations:
    """Read an annotations TOML file; errors name the field."""
    path = Path(path)
    doc = read_toml(path)
    if doc.get("format", "lfh-annotations") != "lfh-annotations":
        raise ValidationError("format",
                              f"expected 'lfh-annotations', got {doc.get('format')!r}", str(path))
    edits = doc.get("edit", [])
    if not isinstance(edits, list):
        raise ValidationError("edit",
                              "expected an array of tables [[edit]] with t and rho", str(path))
    t, rho = [], []
    for k, e in enumerate(edits):
        if not isinstance(e, dict) or "t" not in e or "rho" not in e:
            raise ValidationError(f"edit[{k}]", "each [[edit]] needs t (s) and rho", str(path))
        try:
            t.append(float(e["t"]))
            rho.append(float(e["rho"]))
        except (TypeError, ValueError):
            raise ValidationError(f"edit[{k}]",
                                  f"t and rho must be numbers, got {e!r}", str(path)) from None
    try:
        return Annotations(np.array(t), np.array(rho),
                           float(doc.get("length_scale", DEFAULT_GP_LENGTH_SCALE)),
                           float(doc.get("noise", DEFAULT_GP_NOISE)))
    except ValidationError as exc:
        raise ValidationError(exc.field, str(exc).split(": ", 1)[-1], str(path)) from None
    except (TypeError, ValueError) as exc:
        raise ValidationError("length_scale", f"must be a number ({exc})", str(path)) from None


def save_gains(path: str | Path, group_names, theta: np.ndarray, **meta) -> Path:
    """Write per-group gains (G, 2) with metadata (variant, method, ...)."""
    theta = np.asarray(theta, dtype=float)
    doc = {"format": "lfh-gains", "version": 1, **{k: v for k, v in meta.items() if v is not None},
           "gains": {str(g): {"k1": float(k[0]), "k2": float(k[1])}
                     for g, k in zip(group_names, theta, strict=True)}}
    return _atomic_write(Path(path), tomli_w.dumps(doc))


def load_gains(path: str | Path) -> dict[str, tuple[float, float]]:
    """Read a gains TOML file: ``{group: (k1, k2)}``; gains must be finite and > 0."""
    path = Path(path)
    doc = read_toml(path)
    if doc.get("format", "lfh-gains") != "lfh-gains":
        raise ValidationError("format",
                              f"expected 'lfh-gains', got {doc.get('format')!r}", str(path))
    gains = doc.get("gains")
    if not isinstance(gains, dict) or not gains:
        raise ValidationError("gains", "expected tables [gains.GROUP] with k1 and k2", str(path))
    out = {}
    for name, g in gains.items():
        try:
            k1, k2 = float(g["k1"]), float(g["k2"])
        except (KeyError, TypeError, ValueError):
            raise ValidationError(f"gains.{name}", "needs numbers k1 and k2", str(path)) from None
        if not (np.isfinite(k1) and np.isfinite(k2) and k1 > 0 and k2 > 0):
            raise ValidationError(f"gains.{name}",
                                  f"k1, k2 must be finite and > 0, got {k1}, {k2}", str(path))
        out[name] = (k1, k2)
    return out
