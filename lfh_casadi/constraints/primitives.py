"""Analytic signed distances of obstacle primitives, with gradient and Hessian.

Each primitive maps points ``p`` (n, d) to the signed distance (n,), its
gradient (n, d) and Hessian (n, d, d) in the primitive's own frame (the
caller places it: see :mod:`lfh_casadi.constraints.sdf` for rigid poses).  Distances are
negative inside.  Where the distance is not twice differentiable (edges,
the centre of a sphere) the one-sided value of a neighbouring face is used.
Works for ``d = 2`` (circle, rectangle) and ``d = 3``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from lfh_casadi.errors import ValidationError


def _points(p: np.ndarray, d: int) -> np.ndarray:
    p = np.asarray(p, dtype=float)
    if p.ndim == 1:
        p = p[None, :]
    if p.ndim != 2 or p.shape[1] != d:
        raise ValidationError("p", f"expected points of shape (n, {d}), got {p.shape}")
    return p


@dataclass(frozen=True)
class Sphere:
    """Ball (disc when d = 2) of ``radius`` [m] centred at ``center``."""

    center: tuple[float, ...]
    radius: float

    def __post_init__(self) -> None:
        if not self.radius > 0:
            raise ValidationError("radius", f"must be > 0, got {self.radius!r}")

    def distance(self, p: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Signed distance, gradient and Hessian at points ``p`` (n, d)."""
        c = np.asarray(self.center, dtype=float)
        d = c.shape[0]
        p = _points(p, d)
        v = p - c
        r = np.linalg.norm(v, axis=1)
        safe = np.where(r > 1e-12, r, 1.0)
        n = v / safe[:, None]
        n[r <= 1e-12] = np.eye(d)[0]
        eye = np.eye(d)[None]
        hess = (eye - n[:, :, None] * n[:, None, :]) / safe[:, None, None]
        return r - self.radius, n, hess


@dataclass(frozen=True)
class Box:
    """Axis-aligned box centred at ``center`` with half extents ``half`` [m]."""

    center: tuple[float, ...]
    half: tuple[float, ...]

    def __post_init__(self) -> None:
        if len(self.center) != len(self.half) or min(self.half) <= 0:
            raise ValidationError("half", f"need {len(self.center)} positive half extents, "
                                          f"got {self.half!r}")

    def distance(self, p: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Signed distance, gradient and Hessian at points ``p`` (n, d)."""
        c = np.asarray(self.center, dtype=float)
        b = np.asarray(self.half, dtype=float)
        d = c.shape[0]
        p = _points(p, d)
        v = p - c
        q = np.abs(v) - b
        s = np.where(v >= 0, 1.0, -1.0)
        outside = np.maximum(q, 0.0)
        ro = np.linalg.norm(outside, axis=1)
        inside = ro <= 0
        dist = np.where(inside, q.max(axis=1), ro)
        grad = np.zeros_like(p)
        hess = np.zeros((p.shape[0], d, d))
        # outside: gradient along the clamped offset; curvature of the
        # nearest edge / corner (a sphere of radius ro in its free axes)
        out = ~inside
        if out.any():
            n = outside[out] / ro[out, None]
            grad[out] = n * s[out]
            free = (q[out] > 0).astype(float)            # axes where p is beyond the face
            gn = grad[out]
            proj = free[:, :, None] * np.eye(d)[None] - gn[:, :, None] * gn[:, None, :]
            multi = free.sum(axis=1) > 1
            hess_out = np.where(multi[:, None, None], proj / ro[out, None, None], 0.0)
            hess[out] = hess_out
        if inside.any():
            k = np.argmax(q[inside], axis=1)
            grad[np.flatnonzero(inside), k] = s[inside, k]
        return dist, grad, hess


@dataclass(frozen=True)
class Cylinder:
    """Vertical cylinder (axis z) of ``radius`` centred at ``center``, height ``2*half_height``.

    In 2-D it is the disc of ``radius`` (the height is ignored).
    """

    center: tuple[float, ...]
    radius: float
    half_height: float = np.inf

    def __post_init__(self) -> None:
        if not self.radius > 0 or not self.half_height > 0:
            raise ValidationError("radius", "radius and half_height must be > 0")

    def distance(self, p: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Signed distance, gradient and Hessian at points ``p`` (n, d)."""
        c = np.asarray(self.center, dtype=float)
        d = c.shape[0]
        if d == 2:
            return Sphere(tuple(c), self.radius).distance(p)
        p = _points(p, d)
        v = p - c
        rho = np.linalg.norm(v[:, :2], axis=1)
        safe = np.where(rho > 1e-12, rho, 1.0)
        nr = np.zeros((p.shape[0], 2))
        nr[:] = v[:, :2] / safe[:, None]
        nr[rho <= 1e-12] = (1.0, 0.0)
        qr, qz = rho - self.radius, np.abs(v[:, 2]) - self.half_height
        sz = np.where(v[:, 2] >= 0, 1.0, -1.0)
        n = p.shape[0]
        dist = np.empty(n)
        grad = np.zeros((n, 3))
        hess = np.zeros((n, 3, 3))
        side = (qr > 0) & (qz <= 0)
        cap = (qz > 0) & (qr <= 0)
        rim = (qr > 0) & (qz > 0)
        inside = (qr <= 0) & (qz <= 0)
        # side wall: distance to an infinite cylinder
        dist[side] = qr[side]
        grad[side, :2] = nr[side]
        t = np.zeros((n, 3, 3))
        t[:, :2, :2] = np.eye(2)[None] - nr[:, :, None] * nr[:, None, :]
        hess[side] = t[side] / safe[side, None, None]
        # caps
        dist[cap] = qz[cap]
        grad[cap, 2] = sz[cap]
        # rim: distance to the circle edge (a torus-like surface)
        if rim.any():
            rr = np.hypot(qr[rim], qz[rim])
            er = np.concatenate([nr[rim], np.zeros((rim.sum(), 1))], axis=1)
            ez = np.zeros((rim.sum(), 3))
            ez[:, 2] = sz[rim]
            gvec = (qr[rim, None] * er + qz[rim, None] * ez) / rr[:, None]
            dist[rim] = rr
            grad[rim] = gvec
            # Hessian of sqrt(qr^2 + qz^2) with qr = rho - R
            P = (er[:, :, None] * er[:, None, :] + ez[:, :, None] * ez[:, None, :]
                 - gvec[:, :, None] * gvec[:, None, :])
            Pe = np.zeros_like(P)
            Pe[:, :2, :2] = np.eye(2)[None] - nr[rim][:, :, None] * nr[rim][:, None, :]
            hess[rim] = P / rr[:, None, None] + (qr[rim] / (rr * safe[rim]))[:, None, None] * Pe
            hess[rim] = 0.5 * (hess[rim] + np.swapaxes(hess[rim], 1, 2))
        if inside.any():
            use_side = qr[inside] >= qz[inside]
            idx = np.flatnonzero(inside)
            dist[idx] = np.maximum(qr[idx], qz[idx])
            grad[idx[use_side], :2] = nr[idx[use_side]]
            # nearest to the side wall: rho - R, curved like the outside wall
            hess[idx[use_side]] = t[idx[use_side]] / safe[idx[use_side], None, None]
            grad[idx[~use_side], 2] = sz[idx[~use_side]]
        return dist, grad, hess


Primitive = Sphere | Box | Cylinder
