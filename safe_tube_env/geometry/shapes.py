"""Vectorized 2-D shape helpers: car footprints, exact convex-polygon overlap and distance.

All functions broadcast over leading batch dimensions so that the planner can test thousands of
candidate footprints against occupancy polygons in one call. Polygons are ``(..., k, 2)`` vertex
arrays in counter-clockwise order (the overlap test does not depend on the orientation).

Pure numpy; imports no gymnasium.
"""

from __future__ import annotations

import numba as nb
import numpy as np
from numpy.typing import ArrayLike, NDArray

from safe_tube_env.geometry.kernels.separation import edges_separate

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]

__all__ = [
    "box_polygon",
    "distance_one_to_many",
    "polygon_distance",
    "polygon_distance_one_to_many",
    "polygons_overlap",
    "rectangle_corners",
]


def rectangle_corners(
    center: ArrayLike, heading: ArrayLike, length: ArrayLike, width: ArrayLike
) -> FloatArray:
    """Corners of oriented rectangles (car footprints), counter-clockwise.

    Parameters
    ----------
    center : array_like, shape (..., 2)
        Rectangle centers, m.
    heading : array_like, shape (...)
        Orientation of the long side, rad.
    length, width : array_like, shape (...)
        Side lengths, m.

    Returns
    -------
    ndarray, shape (..., 4, 2)
        Corners ``front-right, front-left, rear-left, rear-right`` (CCW).
    """
    center = np.asarray(center, dtype=float)
    heading = np.asarray(heading, dtype=float)
    half_l = 0.5 * np.asarray(length, dtype=float)
    half_w = 0.5 * np.asarray(width, dtype=float)
    c, s = np.cos(heading), np.sin(heading)
    signs_l = np.array([1.0, 1.0, -1.0, -1.0])
    signs_w = np.array([-1.0, 1.0, 1.0, -1.0])
    hl = half_l[..., None] * signs_l
    hw = half_w[..., None] * signs_w
    dx = hl * c[..., None] - hw * s[..., None]
    dy = hl * s[..., None] + hw * c[..., None]
    px = center[..., 0:1] + dx
    py = center[..., 1:2] + dy
    out = np.empty((*px.shape, 2))  # np.stack((px, py), axis=-1), without its overhead
    out[..., 0] = px
    out[..., 1] = py
    return out


def box_polygon(lo: ArrayLike, hi: ArrayLike) -> FloatArray:
    """Axis-aligned boxes as CCW polygons.

    Parameters
    ----------
    lo, hi : array_like, shape (..., 2)
        Lower-left and upper-right corners, m.

    Returns
    -------
    ndarray, shape (..., 4, 2)
    """
    lo = np.asarray(lo, dtype=float)
    hi = np.asarray(hi, dtype=float)
    lo, hi = np.broadcast_arrays(lo, hi)
    return np.stack(
        (
            lo,
            np.stack((hi[..., 0], lo[..., 1]), axis=-1),
            hi,
            np.stack((lo[..., 0], hi[..., 1]), axis=-1),
        ),
        axis=-2,
    )


def _broadcast_polygons(p: ArrayLike, q: ArrayLike) -> tuple[FloatArray, FloatArray]:
    """Broadcast the leading (batch) dimensions of two polygon arrays."""
    p = np.asarray(p, dtype=float)
    q = np.asarray(q, dtype=float)
    lead = np.broadcast_shapes(p.shape[:-2], q.shape[:-2])
    return np.broadcast_to(p, lead + p.shape[-2:]), np.broadcast_to(q, lead + q.shape[-2:])


def _edge_normals(poly: FloatArray) -> FloatArray:
    edges = np.roll(poly, -1, axis=-2) - poly
    return np.stack((-edges[..., 1], edges[..., 0]), axis=-1)


def polygons_overlap(p: ArrayLike, q: ArrayLike, margin: float = 0.0) -> BoolArray:
    """Exact overlap test of convex polygons by the separating-axis theorem.

    Two convex polygons are disjoint iff some edge normal of one of them separates their
    projections. Touching polygons (a gap of exactly ``margin``) count as overlapping.

    Parameters
    ----------
    p : array_like, shape (..., k, 2)
        Convex polygons.
    q : array_like, shape (..., m, 2)
        Convex polygons, broadcast against ``p`` on the leading dimensions.
    margin : float, optional
        Extra clearance, m: polygons closer than ``margin`` along every tested axis count as
        overlapping (a conservative inflation; 0 gives the exact test).

    Returns
    -------
    ndarray of bool, shape (...)
    """
    p, q = _broadcast_polygons(p, q)
    return _sat_overlap(p, q, margin)


def _sat_overlap(p: FloatArray, q: FloatArray, margin: float) -> BoolArray:
    """SAT on already broadcast polygon arrays."""
    axes = np.concatenate((_edge_normals(p), _edge_normals(q)), axis=-2)
    norms = np.linalg.norm(axes, axis=-1, keepdims=True)
    axes = axes / np.where(norms > 0.0, norms, 1.0)
    # projections: (..., n_axes, k)
    pp = np.einsum("...ad,...kd->...ak", axes, p)
    qq = np.einsum("...ad,...kd->...ak", axes, q)
    separated = (pp.max(axis=-1) + margin < qq.min(axis=-1)) | (
        qq.max(axis=-1) + margin < pp.min(axis=-1)
    )
    return ~np.any(separated, axis=-1)


def _point_segment_distance(pts: FloatArray, a: FloatArray, b: FloatArray) -> FloatArray:
    """Distance of points (..., n, 1, 2) to segments (..., 1, m, 2) from a to b."""
    ab = b - a
    denom = np.sum(ab * ab, axis=-1)
    t = np.sum((pts - a) * ab, axis=-1) / np.where(denom > 0.0, denom, 1.0)
    t = np.clip(t, 0.0, 1.0)
    closest = a + t[..., None] * ab
    return np.linalg.norm(pts - closest, axis=-1)


def polygon_distance(p: ArrayLike, q: ArrayLike) -> FloatArray:
    """Euclidean distance between convex polygons, 0 when they overlap.

    For disjoint convex polygons the distance is attained between a vertex of one and an edge of
    the other, so it is the minimum of all vertex-to-edge distances in both directions.

    Parameters
    ----------
    p : array_like, shape (..., k, 2)
    q : array_like, shape (..., m, 2)

    Returns
    -------
    ndarray, shape (...)
        Distance, m.
    """
    p, q = _broadcast_polygons(p, q)
    d_pq = _point_segment_distance(
        p[..., :, None, :], q[..., None, :, :], np.roll(q, -1, axis=-2)[..., None, :, :]
    ).min(axis=(-1, -2))
    d_qp = _point_segment_distance(
        q[..., :, None, :], p[..., None, :, :], np.roll(p, -1, axis=-2)[..., None, :, :]
    ).min(axis=(-1, -2))
    dist = np.minimum(d_pq, d_qp)
    return np.where(_sat_overlap(p, q, 0.0), 0.0, dist)


@nb.njit(cache=True)
def _seg_dist2(px: float, py: float, ax: float, ay: float, bx: float, by: float) -> float:
    ex, ey = bx - ax, by - ay
    den = ex * ex + ey * ey
    t = ((px - ax) * ex + (py - ay) * ey) / den if den > 0.0 else 0.0
    t = min(max(t, 0.0), 1.0)
    dx, dy = px - (ax + t * ex), py - (ay + t * ey)
    return dx * dx + dy * dy


@nb.njit(cache=True)
def distance_one_to_many(p: FloatArray, qs: FloatArray) -> FloatArray:
    """Compiled body of :func:`polygon_distance_one_to_many`, callable from compiled code.

    Parameters
    ----------
    p : ndarray, shape (k, 2)
        Convex polygon, m (float64).
    qs : ndarray, shape (n, m, 2)
        Convex polygons, m (float64).

    Returns
    -------
    ndarray, shape (n,)
        Distances, m (0 where the polygons overlap).
    """
    out = np.empty(qs.shape[0])
    k = p.shape[0]
    for n in range(qs.shape[0]):
        q = qs[n]
        m = q.shape[0]
        if not (edges_separate(p, q, 0.0) or edges_separate(q, p, 0.0)):
            out[n] = 0.0
            continue
        best = np.inf
        for i in range(k):
            for j in range(m):
                jj = (j + 1) % m
                best = min(best, _seg_dist2(p[i, 0], p[i, 1], q[j, 0], q[j, 1], q[jj, 0], q[jj, 1]))
        for j in range(m):
            for i in range(k):
                ii = (i + 1) % k
                best = min(best, _seg_dist2(q[j, 0], q[j, 1], p[i, 0], p[i, 1], p[ii, 0], p[ii, 1]))
        out[n] = np.sqrt(best)
    return out


def polygon_distance_one_to_many(p: ArrayLike, qs: ArrayLike) -> FloatArray:
    """Distances from one convex polygon to many, 0 where they overlap (compiled kernel).

    Same result as :func:`polygon_distance` (SAT for overlap, else the minimum vertex-to-edge
    distance), for the hot path of the environment step.

    Parameters
    ----------
    p : array_like, shape (k, 2)
    qs : array_like, shape (n, m, 2)

    Returns
    -------
    ndarray, shape (n,)
        Distance, m.
    """
    return distance_one_to_many(
        np.ascontiguousarray(p, dtype=np.float64), np.ascontiguousarray(qs, dtype=np.float64)
    )
