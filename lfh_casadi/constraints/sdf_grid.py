r"""The signed distance grid of one obstacle: values, gradients and Hessians by interpolation.

An :class:`SdfGrid` holds signed distances (negative inside)
sampled on a regular, isotropic grid in the obstacle's own frame, built once
from an analytic primitive (:mod:`lfh_casadi.constraints.primitives`), from any distance
function, or from an occupancy grid by a signed Euclidean distance transform.

At construction the grid also gets its finite-difference derivatives,

* gradient: central differences ``(f[i+1] - f[i-1]) / 2h`` (second-order
  one-sided differences on the border nodes);
* Hessian: the compact second difference ``(f[i+1] - 2 f[i] + f[i-1]) / h^2``
  on the diagonal and central differences of the central gradient off the
  diagonal (one-sided second-order formulas on the border nodes),

and a query evaluates value, gradient and Hessian by multilinear (bi- or
trilinear) interpolation of those node fields.  The interpolated gradient is
therefore *not* the exact derivative of the interpolated value; both are
second-order accurate where the distance is smooth.

Error bounds (``h`` = grid spacing, ``rho`` = radius of curvature of the
level set; measured by ``tests/lfh_casadi/constraints/test_sdf.py`` for a sphere with ``R/h = 10``
at ``rho`` in ``[R/2, 2R]``): where the distance is smooth (outside a convex
obstacle, away from the medial axis inside it) all three are ``O(h^2)``:
``|value error| <= (d - 1) h^2 / (8 rho)``, ``|gradient error| <= 0.6 h^2 /
rho^2`` and ``||Hessian error||_2 <= 1.5 h^2 / rho^3``.  Across a kink of the
distance (the medial axis inside, the face/edge borders of a box where the
Hessian jumps) the value error stays below ``h/2`` but the Hessian error is
``O(1/rho)`` within two cells of the kink.

Grid layout: array axis ``k`` is coordinate ``k`` of the obstacle frame
(``values[i, j, k]`` is the distance at ``origin + spacing * (i, j, k)``; "ij"
indexing, not image rows/columns).  Works for ``d = 2`` and ``d = 3``.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from itertools import product

import numpy as np
from scipy import ndimage

from lfh_casadi.constraints.primitives import Box, Cylinder, Sphere
from lfh_casadi.errors import ValidationError

#: Largest number of grid nodes one :class:`SdfGrid` may hold (each node stores
#: ``1 + d + d(d+1)/2`` float64 fields: 80 bytes in 3-D).
MAX_NODES = 20_000_000

#: Relative tolerance (in cells) for a point on the border of the grid domain.
_EDGE_TOL = 1e-9


def _second_difference(f: np.ndarray, h: float, axis: int) -> np.ndarray:
    """d2f/dx_axis^2: compact central stencil inside, one-sided 2nd order on the border."""
    f = np.moveaxis(f, axis, 0)
    out = np.empty_like(f)
    out[1:-1] = (f[2:] - 2.0 * f[1:-1] + f[:-2]) / h**2
    out[0] = (2.0 * f[0] - 5.0 * f[1] + 4.0 * f[2] - f[3]) / h**2
    out[-1] = (2.0 * f[-1] - 5.0 * f[-2] + 4.0 * f[-3] - f[-4]) / h**2
    return np.moveaxis(out, 0, axis)


def _primitive_bounds(primitive: object) -> tuple[np.ndarray, np.ndarray]:
    """Axis-aligned bounds of a primitive in its own frame."""
    if isinstance(primitive, Sphere):
        c = np.asarray(primitive.center, dtype=float)
        return c - primitive.radius, c + primitive.radius
    if isinstance(primitive, Box):
        c = np.asarray(primitive.center, dtype=float)
        b = np.asarray(primitive.half, dtype=float)
        return c - b, c + b
    if isinstance(primitive, Cylinder):
        c = np.asarray(primitive.center, dtype=float)
        if c.shape[0] == 2:
            return c - primitive.radius, c + primitive.radius
        if not np.isfinite(primitive.half_height):
            raise ValidationError(
                "primitive", "is a 3-D Cylinder of infinite height, which no finite grid "
                "covers; give it a finite half_height or pass bounds=(lower, upper)")
        e = np.array([primitive.radius, primitive.radius, primitive.half_height])
        return c - e, c + e
    raise ValidationError(
        "primitive", f"got {type(primitive).__name__}, expected Sphere, Box or Cylinder; "
        "for another shape pass bounds=(lower, upper) or use SdfGrid.from_function")


@dataclass(frozen=True)
class _GridIndex:
    """Index arithmetic of a grid shape, precomputed for fast queries."""

    top: np.ndarray          # (d,) last node index per axis
    strides: np.ndarray      # (d,) flat (C order) stride of each axis
    corner_bits: np.ndarray  # (2^d, d) bool: corner offsets of a cell
    corner_flat: np.ndarray  # (2^d,) flat offsets of the cell corners
    iu: np.ndarray           # upper-triangle row indices of a d x d matrix
    ju: np.ndarray           # upper-triangle column indices
    origin: tuple[float, ...]          # grid origin, as Python floats
    top_list: tuple[int, ...]          # ``top`` as Python ints
    stride_list: tuple[int, ...]       # ``strides`` as Python ints
    corner_tuples: tuple[tuple[int, ...], ...]   # ``corner_bits`` as Python tuples
    hess_take: np.ndarray    # (d, d) field channel of each Hessian entry

    @staticmethod
    def of(shape: tuple[int, ...], origin: np.ndarray) -> "_GridIndex":
        d = len(shape)
        shp = np.asarray(shape, dtype=np.int64)
        strides = np.ones(d, dtype=np.int64)
        for k in range(d - 2, -1, -1):
            strides[k] = strides[k + 1] * shp[k + 1]
        bits = np.array(list(product((0, 1), repeat=d)), dtype=np.int64)
        iu, ju = np.triu_indices(d)
        take = np.empty((d, d), dtype=np.int64)
        take[iu, ju] = 1 + d + np.arange(iu.size)
        take[ju, iu] = 1 + d + np.arange(iu.size)
        return _GridIndex(shp - 1, strides, bits.astype(bool), bits @ strides, iu, ju,
                          tuple(float(o) for o in origin), tuple(int(n) - 1 for n in shp),
                          tuple(int(x) for x in strides),
                          tuple(tuple(int(b) for b in row) for row in bits), take)


@dataclass(frozen=True, eq=False, repr=False)   # arrays: identity equality, short repr
class SdfGrid:
    """Signed distances on a regular isotropic grid in an obstacle's own frame.

    Attributes
    ----------
    values
        (n0, n1) or (n0, n1, n2) signed distances [m] at the nodes, negative
        inside the obstacle; at least 4 nodes per axis.
    origin
        (d,) position of node ``(0, ..., 0)`` in the obstacle frame [m].
    spacing
        Distance between neighbouring nodes along every axis [m], > 0.
    """

    values: np.ndarray
    origin: np.ndarray
    spacing: float
    _fields: np.ndarray = field(init=False, repr=False, compare=False)
    _boundary_min: float = field(init=False, repr=False, compare=False)
    _index: "_GridIndex" = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        v = np.asarray(self.values, dtype=float)
        if v.ndim not in (2, 3):
            raise ValidationError("values", f"expected a 2-D or 3-D array, got shape {v.shape}")
        if min(v.shape) < 4:
            raise ValidationError(
                "values", f"has shape {v.shape}, expected at least 4 nodes per axis "
                "(finite differences need them); use a finer spacing or larger bounds")
        if v.size > MAX_NODES:
            raise ValidationError(
                "values", f"has {v.size} nodes, more than MAX_NODES = {MAX_NODES}; "
                "use a coarser spacing or a tighter margin")
        if not np.all(np.isfinite(v)):
            raise ValidationError("values", "contains NaN or inf; every node needs a distance")
        d = v.ndim
        origin = np.asarray(self.origin, dtype=float).reshape(-1)
        if origin.shape != (d,) or not np.all(np.isfinite(origin)):
            raise ValidationError("origin", f"expected {d} finite numbers, got {self.origin!r}")
        h = float(self.spacing)
        if not (math.isfinite(h) and h > 0):
            raise ValidationError("spacing", f"must be a finite number > 0, got {self.spacing!r}")
        grads = [np.gradient(v, h, axis=k, edge_order=2) for k in range(d)]
        iu, ju = np.triu_indices(d)
        hess = []
        for a, b in zip(iu, ju, strict=True):
            if a == b:
                hess.append(_second_difference(v, h, int(a)))
            else:
                hab = np.gradient(grads[a], h, axis=int(b), edge_order=2)
                hba = np.gradient(grads[b], h, axis=int(a), edge_order=2)
                hess.append(0.5 * (hab + hba))
        fields = np.stack([v, *grads, *hess], axis=-1).reshape(v.size, -1)
        faces = [np.take(v, idx, axis=k) for k in range(d) for idx in (0, -1)]
        v.setflags(write=False)
        origin.setflags(write=False)
        fields.setflags(write=False)
        object.__setattr__(self, "values", v)
        object.__setattr__(self, "origin", origin)
        object.__setattr__(self, "spacing", h)
        object.__setattr__(self, "_fields", np.ascontiguousarray(fields))
        object.__setattr__(self, "_boundary_min", float(min(f.min() for f in faces)))
        object.__setattr__(self, "_index", _GridIndex.of(v.shape, origin))

    # ----------------------------------------------------------------- builders
    @staticmethod
    def from_function(distance: Callable[[np.ndarray], np.ndarray], lower: Iterable[float],
                      upper: Iterable[float], spacing: float) -> "SdfGrid":
        """Sample a signed distance function on a grid covering ``[lower, upper]``.

        Parameters
        ----------
        distance
            Maps points (n, d) in the obstacle frame to signed distances (n,) [m].
        lower, upper
            (d,) corners of the box to cover [m]; the grid starts at ``lower`` and
            ends at or just beyond ``upper``.
        spacing
            Node spacing [m].
        """
        lo = np.asarray(lower, dtype=float).reshape(-1)
        hi = np.asarray(upper, dtype=float).reshape(-1)
        if lo.shape != hi.shape or lo.shape[0] not in (2, 3) or not np.all(hi > lo):
            raise ValidationError(
                "upper", f"expected lower < upper, both of length 2 or 3, got {lo} and {hi}")
        if not (math.isfinite(spacing) and spacing > 0):
            raise ValidationError("spacing", f"must be a finite number > 0, got {spacing!r}")
        shape = np.maximum(np.ceil((hi - lo) / spacing - 1e-9).astype(int) + 1, 4)
        if int(np.prod(shape)) > MAX_NODES:
            raise ValidationError(
                "spacing", f"{spacing!r} m gives a {tuple(shape)} grid, more than MAX_NODES = "
                f"{MAX_NODES}; use a coarser spacing or smaller bounds")
        axes = [lo[k] + spacing * np.arange(shape[k]) for k in range(lo.shape[0])]
        pts = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, lo.shape[0])
        vals = np.asarray(distance(pts), dtype=float).reshape(-1)
        if vals.shape != (pts.shape[0],):
            raise ValidationError(
                "distance", f"returned {vals.shape} values for {pts.shape[0]} points; it must "
                "return one signed distance per point")
        return SdfGrid(vals.reshape(tuple(shape)), lo, spacing)

    @staticmethod
    def from_primitive(primitive: Sphere | Box | Cylinder, spacing: float, margin: float,
                       bounds: tuple[Iterable[float], Iterable[float]] | None = None,
                       ) -> "SdfGrid":
        """Grid of an analytic primitive, covering its bounds plus ``margin``.

        Parameters
        ----------
        primitive
            A :mod:`lfh_casadi.constraints.primitives` shape (in the obstacle frame).
        spacing
            Node spacing [m].
        margin
            Free space kept around the primitive's bounds [m]; must be at least
            the activation distance of the scene that will use the grid.
        bounds
            ``(lower, upper)`` to cover instead of the primitive's own bounds.
        """
        if not (math.isfinite(margin) and margin >= 0):
            raise ValidationError("margin", f"must be a finite number >= 0, got {margin!r}")
        lo, hi = _primitive_bounds(primitive) if bounds is None else (
            np.asarray(bounds[0], dtype=float), np.asarray(bounds[1], dtype=float))
        return SdfGrid.from_function(lambda p: primitive.distance(p)[0],
                                     lo - margin, hi + margin, spacing)

    @staticmethod
    def from_occupancy(occupied: np.ndarray, spacing: float,
                       origin: Iterable[float] | None = None,
                       smoothing_cells: float = 0.0) -> "SdfGrid":
        r"""Signed Euclidean distance transform of an occupancy grid.

        Cell ``(i, j[, k])`` is a cube of side ``spacing`` centred at
        ``origin + spacing * (i, j[, k])``; the nodes of the result are the
        cell centres.  With ``d_out`` the distance from a free centre to the
        nearest occupied centre and ``d_in`` the distance from an occupied
        centre to the nearest free centre
        (:func:`scipy.ndimage.distance_transform_edt`), the signed distance is

        .. math::

            s = (d_{out} - h/2)\,[\text{free}] - (d_{in} - h/2)\,[\text{occupied}]

        i.e. outside minus inside distance, each shortened by the half cell
        ``h/2`` that separates a cell centre from the cell face, so that the
        zero level passes through the faces between free and occupied cells
        (exactly along the axes).  Relative to the union of occupied cubes the
        error is in ``[0, (sqrt(d) - 1) h/2]``; relative to a smooth shape whose
        voxelisation the grid is, about ``sqrt(d) h/2`` more.  Space outside the
        array counts as free.

        Parameters
        ----------
        occupied
            (n0, n1[, n2]) boolean array, ``True`` = inside the obstacle; needs at
            least one occupied and one free cell.
        spacing
            Cell size [m].
        origin
            Centre of cell ``(0, ..., 0)`` in the obstacle frame [m]; default 0.
        smoothing_cells
            Standard deviation [cells] of a Gaussian filter applied to the signed
            distances (``0`` = none).  The transform of a voxelised shape is a
            staircase at the scale of one cell, so its finite-difference
            derivatives are noisy (measured for a sphere of radius ``16 h``:
            gradient direction error up to 20-30 degrees within ``3 h`` of the
            surface, Hessian error ``O(1/h)``).  With ``1.5`` the gradient error
            drops to about 8 degrees and the Hessian error to about ``1.5/R``,
            at the cost of a value error of about ``0.6 h`` near the surface and
            up to ``2 h`` at kinks (the medial axis).
        """
        occ = np.asarray(occupied)
        if occ.dtype != bool:
            raise ValidationError(
                "occupied", f"has dtype {occ.dtype}, expected bool; pass e.g. grid > 0.5")
        if occ.ndim not in (2, 3):
            raise ValidationError("occupied", f"expected a 2-D or 3-D array, got {occ.shape}")
        if not occ.any() or occ.all():
            raise ValidationError(
                "occupied", "needs at least one occupied and one free cell, got "
                f"{int(occ.sum())} occupied of {occ.size}")
        if not (math.isfinite(spacing) and spacing > 0):
            raise ValidationError("spacing", f"must be a finite number > 0, got {spacing!r}")
        if not (math.isfinite(smoothing_cells) and smoothing_cells >= 0):
            raise ValidationError(
                "smoothing_cells", f"must be a finite number >= 0, got {smoothing_cells!r}")
        d_out = ndimage.distance_transform_edt(~occ, sampling=spacing)
        d_in = ndimage.distance_transform_edt(occ, sampling=spacing)
        half = 0.5 * spacing
        sdf = np.where(occ, -(d_in - half), d_out - half)
        if smoothing_cells > 0:
            sdf = ndimage.gaussian_filter(sdf, smoothing_cells, mode="nearest")
        org = np.zeros(occ.ndim) if origin is None else np.asarray(origin, dtype=float)
        return SdfGrid(sdf, org, spacing)

    def __repr__(self) -> str:
        return (f"SdfGrid(shape={self.shape}, spacing={self.spacing:g}, "
                f"origin={self.origin.tolist()}, boundary_min={self._boundary_min:.3g})")

    # ------------------------------------------------------------------ queries
    @property
    def d(self) -> int:
        """Spatial dimension (2 or 3)."""
        return int(self.values.ndim)

    @property
    def shape(self) -> tuple[int, ...]:
        """Number of nodes along each axis."""
        return tuple(int(n) for n in self.values.shape)

    @property
    def upper(self) -> np.ndarray:
        """(d,) position of the last node [m]."""
        return self.origin + self.spacing * (np.asarray(self.shape) - 1)

    @property
    def boundary_min(self) -> float:
        """Smallest signed distance on the border of the grid [m].

        Every point outside the grid domain is at least this far from the
        obstacle (the segment to its nearest obstacle point crosses the border).
        """
        return self._boundary_min

    def _local_points(self, p: np.ndarray) -> np.ndarray:
        p = np.asarray(p, dtype=float)
        if p.ndim == 1:
            p = p[None, :]
        if p.ndim != 2 or p.shape[1] != self.d:
            raise ValidationError(
                "p", f"expected points of shape (n, {self.d}) for this {self.d}-D grid, "
                f"got {p.shape}")
        return p

    def contains(self, p: np.ndarray) -> np.ndarray:
        """(n,) bool: which points (n, d) in the obstacle frame lie in the grid domain."""
        s = (self._local_points(p) - self.origin) / self.spacing
        top = np.asarray(self.shape) - 1
        return np.all((s >= -_EDGE_TOL) & (s <= top + _EDGE_TOL), axis=1)

    def evaluate(self, p: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Interpolated signed distance, gradient and Hessian in the obstacle frame.

        Parameters
        ----------
        p
            (n, d) or (d,) points in the obstacle frame [m].

        Returns
        -------
        value, grad, hess
            (n,) [m], (n, d) [1] and (n, d, d) [1/m]; NaN for points outside
            the grid domain (see :meth:`contains` and :attr:`boundary_min`).
        """
        p = self._local_points(p)
        if p.shape[0] == 1:
            return self._evaluate_one(p[0])
        ix = self._index
        d = self.d
        s = (p - self.origin) * (1.0 / self.spacing)
        inside = ((s >= -_EDGE_TOL) & (s <= ix.top + _EDGE_TOL)).all(axis=1)
        s[~np.isfinite(s)] = 0.0
        i0 = np.minimum(np.maximum(np.floor(s).astype(np.int64), 0), ix.top - 1)
        t = np.minimum(np.maximum(s - i0, 0.0), 1.0)
        flat = (i0 @ ix.strides)[:, None] + ix.corner_flat[None, :]            # (n, 2^d)
        w = np.where(ix.corner_bits[None], t[:, None, :], 1.0 - t[:, None, :]).prod(axis=2)
        out = np.einsum("nc,ncf->nf", w, self._fields[flat])
        out[~inside] = np.nan
        value = out[:, 0]
        grad = out[:, 1:1 + d]
        hess = np.empty((p.shape[0], d, d))
        hess[:, ix.iu, ix.ju] = out[:, 1 + d:]
        hess[:, ix.ju, ix.iu] = out[:, 1 + d:]
        return value, grad, hess


    def _evaluate_one(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """:meth:`evaluate` for one point, with scalar index arithmetic (tens of us)."""
        ix = self._index
        d = self.d
        inv = 1.0 / self.spacing
        base = 0
        tt = []
        for qk, ok, top, stride in zip(q.tolist(), ix.origin, ix.top_list, ix.stride_list,
                                       strict=True):
            sk = (qk - ok) * inv
            if not (-_EDGE_TOL <= sk <= top + _EDGE_TOL):   # also False for NaN
                nan = np.full((1, d), np.nan)
                return np.full(1, np.nan), nan, np.full((1, d, d), np.nan)
            ik = min(max(int(math.floor(sk)), 0), top - 1)
            tt.append(min(max(sk - ik, 0.0), 1.0))
            base += ik * stride
        w = []
        for bits in ix.corner_tuples:
            wc = 1.0
            for bk, tk in zip(bits, tt, strict=True):
                wc *= tk if bk else 1.0 - tk
            w.append(wc)
        out = np.dot(w, self._fields[base + ix.corner_flat])
        return out[:1], out[None, 1:1 + d], out[ix.hess_take][None]
