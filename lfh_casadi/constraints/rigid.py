"""Rigid poses in 2-D and 3-D: a rotation and a translation.

A :class:`RigidPose` maps coordinates of a *local* frame (an obstacle's, a
camera's) to the *world* frame::

    p_world = R @ p_local + t

``R`` is the local-to-world rotation (e.g. ``R_WC`` for a camera, the
orientation a motion-capture system reports for a rigid body) and ``t`` the
position of the local origin in the world.  Quaternions are unit quaternions,
scalar first (``w, x, y, z``) unless ``order="xyzw"`` is given (the NatNet /
ROS order).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np

from lfh_casadi.errors import ValidationError

#: Largest accepted ``||R^T R - I||_max`` for a rotation matrix given by the user.
ORTHONORMAL_TOL = 1e-6


def _as_rotation(rotation: object) -> np.ndarray:
    r = np.asarray(rotation, dtype=float)
    if r.ndim != 2 or r.shape[0] != r.shape[1] or r.shape[0] not in (2, 3):
        raise ValidationError(
            "rotation", f"expected a (2, 2) or (3, 3) matrix, got shape {r.shape}; "
            "pass the local-to-world rotation matrix")
    if not np.all(np.isfinite(r)):
        raise ValidationError("rotation", "contains NaN or inf; pass a finite rotation matrix")
    err = np.abs(r.T @ r - np.eye(r.shape[0])).max()
    if err > ORTHONORMAL_TOL:
        raise ValidationError(
            "rotation", f"is not orthonormal (max |R^T R - I| = {err:.3g}, "
            f"expected <= {ORTHONORMAL_TOL:g}); re-orthonormalize it or build it "
            "with RigidPose.from_quaternion / from_yaw")
    if np.linalg.det(r) <= 0:
        raise ValidationError(
            "rotation", "has determinant -1 (a reflection), expected a proper rotation "
            "(det +1); check the handedness of the source frame")
    # project onto SO(d) (polar factor) so later products stay exact
    u, _, vt = np.linalg.svd(r)
    return u @ vt


def quaternion_to_matrix(quat: object, order: Literal["wxyz", "xyzw"] = "wxyz") -> np.ndarray:
    """Rotation matrix of a quaternion.

    Parameters
    ----------
    quat
        (4,) quaternion; normalised here (it must be finite and non-zero).
    order
        ``"wxyz"`` (scalar first) or ``"xyzw"`` (scalar last).

    Returns
    -------
    numpy.ndarray
        (3, 3) rotation matrix.
    """
    q = np.asarray(quat, dtype=float).reshape(-1)
    if q.shape != (4,) or not np.all(np.isfinite(q)):
        raise ValidationError("quaternion", f"expected 4 finite numbers, got {quat!r}")
    if order == "xyzw":
        q = q[[3, 0, 1, 2]]
    elif order != "wxyz":
        raise ValidationError("order", f"expected 'wxyz' or 'xyzw', got {order!r}")
    norm = np.linalg.norm(q)
    if norm < 1e-9:
        raise ValidationError("quaternion", f"has norm {norm:.3g}; expected a unit quaternion")
    w, x, y, z = q / norm
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])


@dataclass(frozen=True, eq=False)   # array fields: identity equality
class RigidPose:
    """Local-to-world rigid transform ``p_world = rotation @ p_local + translation``.

    Attributes
    ----------
    rotation
        (d, d) proper rotation matrix, ``d`` in (2, 3); validated (orthonormal
        to :data:`ORTHONORMAL_TOL`, det +1) and projected onto SO(d).
    translation
        (d,) position of the local origin in the world [m].
    """

    rotation: np.ndarray
    translation: np.ndarray

    def __post_init__(self) -> None:
        r = _as_rotation(self.rotation)
        t = np.asarray(self.translation, dtype=float).reshape(-1)
        if t.shape != (r.shape[0],) or not np.all(np.isfinite(t)):
            raise ValidationError(
                "translation", f"expected {r.shape[0]} finite numbers (matching the "
                f"{r.shape[0]}-D rotation), got {self.translation!r}")
        r.setflags(write=False)
        t.setflags(write=False)
        object.__setattr__(self, "rotation", r)
        object.__setattr__(self, "translation", t)

    @property
    def d(self) -> int:
        """Spatial dimension (2 or 3)."""
        return int(self.translation.shape[0])

    @staticmethod
    def identity(d: int = 3) -> "RigidPose":
        """Return the identity pose in ``d`` dimensions."""
        if d not in (2, 3):
            raise ValidationError("d", f"expected 2 or 3, got {d!r}")
        return RigidPose(np.eye(d), np.zeros(d))

    @staticmethod
    def from_quaternion(quat: object, translation: object,
                        order: Literal["wxyz", "xyzw"] = "wxyz") -> "RigidPose":
        """3-D pose from a quaternion (see :func:`quaternion_to_matrix`) and a position [m]."""
        return RigidPose(quaternion_to_matrix(quat, order), np.asarray(translation, dtype=float))

    @staticmethod
    def from_yaw(yaw_rad: float, translation: object) -> "RigidPose":
        """Pose rotated by ``yaw_rad`` about z (2-D: about the plane normal).

        The dimension follows ``translation`` (2 or 3 numbers).
        """
        t = np.asarray(translation, dtype=float).reshape(-1)
        c, s = np.cos(yaw_rad), np.sin(yaw_rad)
        r2 = np.array([[c, -s], [s, c]])
        if t.shape == (2,):
            return RigidPose(r2, t)
        r3 = np.eye(3)
        r3[:2, :2] = r2
        return RigidPose(r3, t)

    def to_world(self, p_local: np.ndarray) -> np.ndarray:
        """Map points (n, d) or (d,) from the local frame to the world."""
        p = np.asarray(p_local, dtype=float)
        return p @ self.rotation.T + self.translation

    def to_local(self, p_world: np.ndarray) -> np.ndarray:
        """Map points (n, d) or (d,) from the world to the local frame."""
        p = np.asarray(p_world, dtype=float)
        return (p - self.translation) @ self.rotation

    def inverse(self) -> "RigidPose":
        """Return the world-to-local pose."""
        return RigidPose(self.rotation.T, -self.rotation.T @ self.translation)

    def compose(self, inner: "RigidPose") -> "RigidPose":
        """``self ∘ inner``: first ``inner`` (its local to ours), then ``self``."""
        if inner.d != self.d:
            raise ValidationError("inner", f"is {inner.d}-D, expected {self.d}-D like this pose")
        return RigidPose(self.rotation @ inner.rotation,
                         self.rotation @ inner.translation + self.translation)
