"""Convex hulls of 2-D points (Andrew's monotone chain, compiled) and the orientation test."""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from safe_tube_env.geometry.kernels.jit import jit

FloatArray = NDArray[np.float64]

__all__ = ["convex_hull", "cross"]


@jit
def cross(ox: float, oy: float, ax: float, ay: float, bx: float, by: float) -> float:
    """z-component of ``(a - o) x (b - o)`` for 2-vectors (> 0: ``o, a, b`` turn left)."""
    return (ax - ox) * (by - oy) - (ay - oy) * (bx - ox)


@jit
def _monotone_chain(pts: FloatArray) -> FloatArray:
    """Andrew's monotone chain on points sorted by ``(x, y)`` without duplicates, (p, 2), p >= 3.

    Returns the CCW hull vertices (collinear ones dropped), or the two extreme points when all
    points are collinear.
    """
    p = pts.shape[0]
    hull = np.empty((2 * p, 2))
    h = 0
    for i in range(p):  # lower chain, left to right
        x, y = pts[i, 0], pts[i, 1]
        while (
            h >= 2
            and cross(hull[h - 2, 0], hull[h - 2, 1], hull[h - 1, 0], hull[h - 1, 1], x, y) <= 0.0
        ):
            h -= 1
        hull[h, 0] = x
        hull[h, 1] = y
        h += 1
    lower = h + 1
    for i in range(p - 2, -1, -1):  # upper chain, right to left
        x, y = pts[i, 0], pts[i, 1]
        while (
            h >= lower
            and cross(hull[h - 2, 0], hull[h - 2, 1], hull[h - 1, 0], hull[h - 1, 1], x, y) <= 0.0
        ):
            h -= 1
        hull[h, 0] = x
        hull[h, 1] = y
        h += 1
    h -= 1  # the last point repeats the first
    if h < 3:
        out = np.empty((2, 2))
        out[0] = pts[0]
        out[1] = pts[p - 1]
        return out
    return hull[:h].copy()


@jit
def convex_hull(points: FloatArray) -> FloatArray:
    """CCW convex hull (k, 2) of points (p, 2): 0, 1 or 2 rows when degenerate.

    The points are sorted by ``(x, y)`` (by ``x``, then by ``y`` within runs of equal ``x``),
    exact duplicates dropped, then :func:`_monotone_chain` (when at least 3 remain).
    """
    p = points.shape[0]
    if p == 0:
        return np.zeros((0, 2))
    order = np.argsort(points[:, 0])
    # runs of equal x: insertion sort by y
    start = 0
    while start < p:
        end = start + 1
        while end < p and points[order[end], 0] == points[order[start], 0]:
            end += 1
        for a in range(start + 1, end):
            idx = order[a]
            y = points[idx, 1]
            b = a - 1
            while b >= start and points[order[b], 1] > y:
                order[b + 1] = order[b]
                b -= 1
            order[b + 1] = idx
        start = end
    pts = np.empty((p, 2))
    u = 0
    for i in range(p):
        x = points[order[i], 0]
        y = points[order[i], 1]
        if u == 0 or x != pts[u - 1, 0] or y != pts[u - 1, 1]:
            pts[u, 0] = x
            pts[u, 1] = y
            u += 1
    if u <= 2:
        return pts[:u].copy()
    return _monotone_chain(pts[:u])
