"""The stylus as a velocity command, and the force back on the stylus.

Frames
------
Stylus positions are in the **device frame** of OpenHaptics: origin at the
centre of the calibrated workspace, x to the operator's right, y up, z
towards the operator (right-handed), millimetres. ``x_vd`` and forces on the
bus are in the world frame.

:func:`stylus_to_velocity` is the one place where a stylus position becomes
``x_vd``: displacement from a neutral point, a radial dead band, an axis map
to the world frame, a scale and a speed limit. :func:`force_to_device` is the
inverse path for the force.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from lfh_casadi.checks import finite_number
from lfh_casadi.errors import ValidationError


def axis_matrix(axis_map: Sequence[str]) -> np.ndarray:
    """Return the signed permutation ``M`` with ``v_world = M @ v_device``.

    Parameters
    ----------
    axis_map
        For each world axis (x, y, z) the device axis it reads, with a sign:
        ``("-z", "-x", "y")`` (the default of :class:`StylusMapping`) means
        world x = -device z (push the stylus away from you: forward), world
        y = -device x (left), world z = device y (up).

    Raises
    ------
    ValidationError
        If an entry is not ``[+-]x|y|z`` or a device axis is used twice.
    """
    if isinstance(axis_map, str):
        axis_map = [a.strip() for a in axis_map.split(",")]
    entries = list(axis_map)
    if len(entries) != 3:
        raise ValidationError("axis_map", f"expected 3 entries (world x, y, z), got {axis_map!r}")
    m = np.zeros((3, 3))
    for i, entry in enumerate(entries):
        s = str(entry).strip().lower()
        sign = -1.0 if s.startswith("-") else 1.0
        axis = s.lstrip("+-")
        if axis not in ("x", "y", "z") or len(s) - len(axis) > 1:
            raise ValidationError("axis_map", f"entry {entry!r}: expected one of x, y, z with "
                                              "an optional sign, e.g. '-z'")
        m[i, "xyz".index(axis)] = sign
    if not np.allclose(np.abs(m).sum(axis=0), 1.0):
        raise ValidationError("axis_map", f"expected each device axis once, got {axis_map!r}")
    return m


@dataclass(frozen=True)
class StylusMapping:
    """How a stylus position [mm] becomes ``x_vd`` [m/s] (see :func:`stylus_to_velocity`).

    Attributes
    ----------
    neutral_mm
        (3,) stylus position of zero command, device frame [mm].
    scale_m_s_per_mm
        Commanded speed per millimetre past the dead band [(m/s)/mm], > 0.
    dead_band_mm
        Radius of the dead band around ``neutral_mm`` [mm], >= 0.
    max_speed_m_s
        Limit on ``|x_vd|`` [m/s], > 0.
    axis_map
        World axis <- signed device axis (see :func:`axis_matrix`).
    dim
        2: world z of ``x_vd`` is set to 0 (a planar rig); 3: full 3-D.
    """

    neutral_mm: tuple[float, float, float] = (0.0, 0.0, 0.0)
    scale_m_s_per_mm: float = 0.02
    dead_band_mm: float = 5.0
    max_speed_m_s: float = 2.0
    axis_map: tuple[str, str, str] = ("-z", "-x", "y")
    dim: int = 3
    matrix: np.ndarray = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        neutral = np.asarray(self.neutral_mm, dtype=float).reshape(-1)
        if neutral.shape != (3,) or not np.isfinite(neutral).all():
            raise ValidationError("neutral_mm", f"expected 3 finite numbers [mm], "
                                                f"got {self.neutral_mm!r}")
        object.__setattr__(self, "neutral_mm", tuple(float(v) for v in neutral))
        finite_number("scale_m_s_per_mm", self.scale_m_s_per_mm, 0.0, lo_open=True)
        finite_number("dead_band_mm", self.dead_band_mm, 0.0)
        finite_number("max_speed_m_s", self.max_speed_m_s, 0.0, lo_open=True)
        if self.dim not in (2, 3):
            raise ValidationError("dim", f"expected 2 or 3, got {self.dim!r}")
        m = axis_matrix(self.axis_map)
        m.setflags(write=False)
        object.__setattr__(self, "axis_map", tuple(str(a).strip() for a in (
            self.axis_map.split(",") if isinstance(self.axis_map, str) else self.axis_map)))
        object.__setattr__(self, "matrix", m)

    def with_neutral(self, neutral_mm: Sequence[float]) -> StylusMapping:
        """Return the same mapping around another neutral point (re-centring)."""
        return StylusMapping(tuple(neutral_mm), self.scale_m_s_per_mm,  # type: ignore[arg-type]
                             self.dead_band_mm, self.max_speed_m_s, self.axis_map, self.dim)


def direct_mapping(dim: int = 3) -> StylusMapping:
    """Return the servo's stylus map for a caller that has ``x_vd`` already.

    World axes, no dead band, no offset, ``1 mm -> 1 m/s`` (limit 1000 m/s):
    the stylus position handed to the servo [mm] is ``x_vd`` [m/s] (the
    scripted operator, the remote loop's received ``cmd_vel``).
    """
    return StylusMapping((0.0, 0.0, 0.0), 1.0, 0.0, 1e3, ("x", "y", "z"), dim)


def stylus_to_velocity(pos_mm: Sequence[float] | np.ndarray, mapping: StylusMapping) -> np.ndarray:
    r"""Return ``x_vd`` [m/s, world] of a stylus position [mm, device frame].

    .. math::

        d = p - p_0,\quad
        d' = d\,\frac{\max(0, |d| - r_{db})}{|d|},\quad
        x_{vd} = \mathrm{sat}_{v_{max}}\!\left(s\, M d'\right)

    The dead band is radial and the output continuous at its edge; the
    speed limit keeps the direction. A non-finite position gives zero.

    Parameters
    ----------
    pos_mm
        (3,) stylus position in the device frame [mm].
    mapping
        Neutral point, dead band, axis map, scale and speed limit.

    Returns
    -------
    numpy.ndarray
        (3,) commanded velocity in the world frame [m/s] (``z = 0`` if ``dim == 2``).
    """
    p = np.asarray(pos_mm, dtype=float).reshape(-1)
    if p.shape != (3,) or not np.isfinite(p).all():
        return np.zeros(3)
    d = p - np.asarray(mapping.neutral_mm)
    r = float(np.linalg.norm(d))
    if r <= mapping.dead_band_mm or r == 0.0:
        return np.zeros(3)
    d *= (r - mapping.dead_band_mm) / r
    v = mapping.scale_m_s_per_mm * (mapping.matrix @ d)
    if mapping.dim == 2:
        v[2] = 0.0
    speed = float(np.linalg.norm(v))
    if speed > mapping.max_speed_m_s:
        v *= mapping.max_speed_m_s / speed
    return v


def force_to_device(force_world_n: Sequence[float] | np.ndarray, mapping: StylusMapping,
                    force_scale: float = 1.0) -> np.ndarray:
    """Return a world-frame force [N] in the device frame (``M^T F``), times ``force_scale``.

    A 2-vector is a planar force (z = 0). Non-finite input gives zero; the
    clamp to the device's largest force is the device's job.
    """
    f = np.asarray(force_world_n, dtype=float).reshape(-1)
    if f.shape == (2,):
        f = np.append(f, 0.0)
    if f.shape != (3,) or not np.isfinite(f).all():
        return np.zeros(3)
    return force_scale * (mapping.matrix.T @ f)
