"""Compiled kernels on convex polygons: closest pairs and distances, clipping by a
half-plane, areas, the polygon of a set of half-planes and the separating line of two polygons.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from safe_tube_env.geometry.kernels.hull import convex_hull, cross
from safe_tube_env.geometry.kernels.jit import jit

FloatArray = NDArray[np.float64]

__all__ = [
    "clip_halfplane",
    "halfplanes_polygon",
    "origin_closest",
    "polygon_area",
    "polygon_closest_pair",
    "separator",
]


@jit
def _point_seg(
    px: float, py: float, ax: float, ay: float, bx: float, by: float
) -> tuple[float, float, float]:
    """Squared distance from p to segment [a, b] and the closest point."""
    ex = bx - ax
    ey = by - ay
    L = ex * ex + ey * ey
    t = 0.0
    if L > 0.0:
        t = ((px - ax) * ex + (py - ay) * ey) / L
        if t < 0.0:
            t = 0.0
        elif t > 1.0:
            t = 1.0
    qx = ax + t * ex
    qy = ay + t * ey
    return (px - qx) ** 2 + (py - qy) ** 2, qx, qy


@jit
def _segments_intersect(
    ax: float, ay: float, bx: float, by: float, cx: float, cy: float, dx: float, dy: float
) -> bool:
    d1 = cross(cx, cy, dx, dy, ax, ay)
    d2 = cross(cx, cy, dx, dy, bx, by)
    d3 = cross(ax, ay, bx, by, cx, cy)
    d4 = cross(ax, ay, bx, by, dx, dy)
    if ((d1 > 0 and d2 < 0) or (d1 < 0 and d2 > 0)) and (
        (d3 > 0 and d4 < 0) or (d3 < 0 and d4 > 0)
    ):
        return True
    return False


@jit
def _inside_polygon(H: FloatArray, px: float, py: float) -> bool:
    """Closed point-in-convex-polygon test for a CCW polygon with >= 3 vertices."""
    h = H.shape[0]
    if h < 3:
        return False
    for i in range(h):
        j = (i + 1) % h
        if cross(H[i, 0], H[i, 1], H[j, 0], H[j, 1], px, py) < 0.0:
            return False
    return True


@jit
def polygon_closest_pair(H1: FloatArray, H2: FloatArray) -> tuple[float, FloatArray, FloatArray]:
    """Distance between two convex polygons (CCW hulls, points and segments allowed) and a pair
    of closest points; distance 0 when they intersect (then the points are meaningless)."""
    p1 = np.zeros(2)
    p2 = np.zeros(2)
    h1 = H1.shape[0]
    h2 = H2.shape[0]
    for i in range(h2):
        if _inside_polygon(H1, H2[i, 0], H2[i, 1]):
            return 0.0, p1, p2
    for i in range(h1):
        if _inside_polygon(H2, H1[i, 0], H1[i, 1]):
            return 0.0, p1, p2
    e1 = h1 if h1 >= 3 else 1
    e2 = h2 if h2 >= 3 else 1
    best = np.inf
    for i in range(e1):
        ax, ay = H1[i, 0], H1[i, 1]
        j = (i + 1) % h1
        bx, by = H1[j, 0], H1[j, 1]
        for k in range(e2):
            cx, cy = H2[k, 0], H2[k, 1]
            l = (k + 1) % h2
            dx, dy = H2[l, 0], H2[l, 1]
            if _segments_intersect(ax, ay, bx, by, cx, cy, dx, dy):
                return 0.0, p1, p2
            d, qx, qy = _point_seg(ax, ay, cx, cy, dx, dy)
            if d < best:
                best = d
                p1[0], p1[1], p2[0], p2[1] = ax, ay, qx, qy
            d, qx, qy = _point_seg(bx, by, cx, cy, dx, dy)
            if d < best:
                best = d
                p1[0], p1[1], p2[0], p2[1] = bx, by, qx, qy
            d, qx, qy = _point_seg(cx, cy, ax, ay, bx, by)
            if d < best:
                best = d
                p1[0], p1[1], p2[0], p2[1] = qx, qy, cx, cy
            d, qx, qy = _point_seg(dx, dy, ax, ay, bx, by)
            if d < best:
                best = d
                p1[0], p1[1], p2[0], p2[1] = qx, qy, dx, dy
    return math.sqrt(best), p1, p2


@jit
def origin_closest(Y: FloatArray) -> tuple[float, float, float]:
    """Closest point of conv(Y) (CCW hull rows) to the origin; distance 0 if the origin is in it."""
    h = Y.shape[0]
    if h >= 3 and _inside_polygon(Y, 0.0, 0.0):
        return 0.0, 0.0, 0.0
    best = np.inf
    bx = 0.0
    by = 0.0
    ne = h if h >= 3 else 1
    for i in range(ne):
        j = (i + 1) % h
        d, qx, qy = _point_seg(0.0, 0.0, Y[i, 0], Y[i, 1], Y[j, 0], Y[j, 1])
        if d < best:
            best = d
            bx = qx
            by = qy
    return math.sqrt(best), bx, by


@jit
def clip_halfplane(V: FloatArray, nv: int, a0: float, a1: float, b: float, out: FloatArray) -> int:
    """Sutherland–Hodgman: clip polygon V[:nv] (CCW) by {a^T x <= b} into out; returns count."""
    n = 0
    if nv == 0:
        return 0
    px = V[nv - 1, 0]
    py = V[nv - 1, 1]
    sp = a0 * px + a1 * py - b
    for i in range(nv):
        cx = V[i, 0]
        cy = V[i, 1]
        sc = a0 * cx + a1 * cy - b
        if sc <= 0.0:
            if sp > 0.0:
                t = sp / (sp - sc)
                out[n, 0] = px + t * (cx - px)
                out[n, 1] = py + t * (cy - py)
                n += 1
            out[n, 0] = cx
            out[n, 1] = cy
            n += 1
        elif sp <= 0.0:
            t = sp / (sp - sc)
            out[n, 0] = px + t * (cx - px)
            out[n, 1] = py + t * (cy - py)
            n += 1
        px, py, sp = cx, cy, sc
    return n


@jit
def polygon_area(V: FloatArray, nv: int) -> float:
    """Shoelace area of V[:nv] (CCW positive)."""
    s = 0.0
    for i in range(nv):
        j = (i + 1) % nv
        s += V[i, 0] * V[j, 1] - V[j, 0] * V[i, 1]
    return 0.5 * s


@jit
def halfplanes_polygon(A: FloatArray, b: FloatArray) -> FloatArray:
    """Vertices (CCW) of the bounded polygon {A x <= b} by pairwise line intersections (m^3)."""
    m = A.shape[0]
    P = np.empty((m * (m - 1) // 2 + 1, 2))
    k = 0
    scale = 1.0
    for i in range(m):
        scale = max(scale, abs(b[i]))
    for i in range(m):
        for j in range(i + 1, m):
            det = A[i, 0] * A[j, 1] - A[i, 1] * A[j, 0]
            if abs(det) <= 1e-12:
                continue
            x = (b[i] * A[j, 1] - b[j] * A[i, 1]) / det
            y = (A[i, 0] * b[j] - A[j, 0] * b[i]) / det
            ok = True
            for l in range(m):
                if A[l, 0] * x + A[l, 1] * y > b[l] + 1e-10 * scale:
                    ok = False
                    break
            if ok:
                P[k, 0] = x
                P[k, 1] = y
                k += 1
    if k == 0:
        return np.empty((0, 2))
    return convex_hull(P[:k])


@jit
def _margin(P: FloatArray, O: FloatArray, u0: float, u1: float) -> tuple[float, float]:
    """(min_v u^T v over O - max_p u^T p over P, min_v u^T v over O)."""
    lo = np.inf
    for v in range(O.shape[0]):
        lo = min(lo, u0 * O[v, 0] + u1 * O[v, 1])
    hi = -np.inf
    for p in range(P.shape[0]):
        hi = max(hi, u0 * P[p, 0] + u1 * P[p, 1])
    return lo - hi, lo


@jit
def separator(P: FloatArray, O: FloatArray) -> tuple[float, float, float, float]:
    """Line ``u^T x = b`` with P on ``u^T x < b`` and O on ``u^T x >= b`` (b = min over O).

    Candidates: the closest-pair direction (the max-margin direction, but inaccurate when the sets
    are nearly touching) and every edge normal of both hulls (by the separating-axis theorem one
    of them separates disjoint convex polygons; they are computed from long edges, so accurately).
    The margin of each candidate is evaluated on the vertices; the best is returned as
    (u0, u1, b, margin). margin <= 0 means no candidate separates (the hulls touch or overlap).
    """
    best = -np.inf
    bu0 = 1.0
    bu1 = 0.0
    bb = 0.0
    d, q1, q2 = polygon_closest_pair(P, O)
    if d > 0.0:
        u0 = (q2[0] - q1[0]) / d
        u1 = (q2[1] - q1[1]) / d
        mg, lo = _margin(P, O, u0, u1)
        if mg > best:
            best, bu0, bu1, bb = mg, u0, u1, lo
    for w in range(2):
        X = P if w == 0 else O
        h = X.shape[0]
        if h < 2:
            continue
        ne = h if h >= 3 else 1
        for i in range(ne):
            j = (i + 1) % h
            ex = X[j, 0] - X[i, 0]
            ey = X[j, 1] - X[i, 1]
            L = math.sqrt(ex * ex + ey * ey)
            if L == 0.0:
                continue
            for sgn in (1.0, -1.0):
                u0 = sgn * ey / L
                u1 = -sgn * ex / L
                mg, lo = _margin(P, O, u0, u1)
                if mg > best:
                    best, bu0, bu1, bb = mg, u0, u1, lo
    return bu0, bu1, bb, best
