"""Compiled (numba, ``cache=True``) 2-D kernels: convex hulls, polygon distances, clipping, the
2-D maximum-volume inscribed ellipse (barrier Newton) and the whole IRIS loop.

Everything here works on plain float64 arrays; the public wrappers live in ``ellipsoid.py`` and
``iris.py``. First use compiles the kernels (a few seconds); later processes load them from the
numba cache.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any, TypeVar, cast

import numba as nb
import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]

# status codes of iris_kernel
OK = 0
MAX_ITER = 1
CONFLICT = 2
ERR_SEED_OUTSIDE_DOMAIN = -1
ERR_SEED_IN_OBSTACLE = -2
ERR_DOMAIN_UNBOUNDED = -3
ERR_DOMAIN_EMPTY = -4
ERR_DEGENERATE_REGION = -5

_F = TypeVar("_F", bound=Callable[..., Any])


def _jit(fn: _F) -> _F:
    """``numba.njit`` with this module's options, typed to keep ``fn``'s Python signature.

    numba's stubs type the result as a ``Dispatcher``; the cast tells type checkers that the
    compiled function is called exactly like the Python one.
    """
    return cast(_F, nb.njit(cache=True, nogil=True, fastmath=False, error_model="numpy")(fn))


@_jit
def _cross(ox: float, oy: float, ax: float, ay: float, bx: float, by: float) -> float:
    return (ax - ox) * (by - oy) - (ay - oy) * (bx - ox)


@_jit
def convex_hull(P: FloatArray) -> FloatArray:
    """CCW convex hull of (k, 2) points (Andrew's monotone chain); 1 or 2 rows if degenerate."""
    k = P.shape[0]
    S = P.copy()
    # insertion sort, lexicographic (x, y): obstacles have few vertices
    for i in range(1, k):
        x, y = S[i, 0], S[i, 1]
        j = i - 1
        while j >= 0 and (S[j, 0] > x or (S[j, 0] == x and S[j, 1] > y)):
            S[j + 1, 0] = S[j, 0]
            S[j + 1, 1] = S[j, 1]
            j -= 1
        S[j + 1, 0] = x
        S[j + 1, 1] = y
    # unique
    U = np.empty((k, 2))
    nu = 0
    for i in range(k):
        if nu == 0 or S[i, 0] != U[nu - 1, 0] or S[i, 1] != U[nu - 1, 1]:
            U[nu, 0] = S[i, 0]
            U[nu, 1] = S[i, 1]
            nu += 1
    if nu <= 2:
        return U[:nu].copy()
    H = np.empty((2 * nu, 2))
    h = 0
    for i in range(nu):
        while (
            h >= 2
            and _cross(H[h - 2, 0], H[h - 2, 1], H[h - 1, 0], H[h - 1, 1], U[i, 0], U[i, 1]) <= 0.0
        ):
            h -= 1
        H[h, 0] = U[i, 0]
        H[h, 1] = U[i, 1]
        h += 1
    lo = h + 1
    for i in range(nu - 2, -1, -1):
        while (
            h >= lo
            and _cross(H[h - 2, 0], H[h - 2, 1], H[h - 1, 0], H[h - 1, 1], U[i, 0], U[i, 1]) <= 0.0
        ):
            h -= 1
        H[h, 0] = U[i, 0]
        H[h, 1] = U[i, 1]
        h += 1
    h -= 1  # last point repeats the first
    if h < 3:
        # all collinear: the chain degenerates to the two extreme points
        out = np.empty((2, 2))
        out[0] = U[0]
        out[1] = U[nu - 1]
        return out
    return H[:h].copy()


@_jit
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


@_jit
def _segments_intersect(
    ax: float, ay: float, bx: float, by: float, cx: float, cy: float, dx: float, dy: float
) -> bool:
    d1 = _cross(cx, cy, dx, dy, ax, ay)
    d2 = _cross(cx, cy, dx, dy, bx, by)
    d3 = _cross(ax, ay, bx, by, cx, cy)
    d4 = _cross(ax, ay, bx, by, dx, dy)
    if ((d1 > 0 and d2 < 0) or (d1 < 0 and d2 > 0)) and (
        (d3 > 0 and d4 < 0) or (d3 < 0 and d4 > 0)
    ):
        return True
    return False


@_jit
def _inside_polygon(H: FloatArray, px: float, py: float) -> bool:
    """Closed point-in-convex-polygon test for a CCW polygon with >= 3 vertices."""
    h = H.shape[0]
    if h < 3:
        return False
    for i in range(h):
        j = (i + 1) % h
        if _cross(H[i, 0], H[i, 1], H[j, 0], H[j, 1], px, py) < 0.0:
            return False
    return True


@_jit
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


@_jit
def _origin_closest(Y: FloatArray) -> tuple[float, float, float]:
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


@_jit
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


@_jit
def polygon_area(V: FloatArray, nv: int) -> float:
    """Shoelace area of V[:nv] (CCW positive)."""
    s = 0.0
    for i in range(nv):
        j = (i + 1) % nv
        s += V[i, 0] * V[j, 1] - V[j, 0] * V[i, 1]
    return 0.5 * s


@_jit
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


@_jit
def _margin(P: FloatArray, O: FloatArray, u0: float, u1: float) -> tuple[float, float]:
    """(min_v u^T v over O - max_p u^T p over P, min_v u^T v over O)."""
    lo = np.inf
    for v in range(O.shape[0]):
        lo = min(lo, u0 * O[v, 0] + u1 * O[v, 1])
    hi = -np.inf
    for p in range(P.shape[0]):
        hi = max(hi, u0 * P[p, 0] + u1 * P[p, 1])
    return lo - hi, lo


@_jit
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


# ----------------------------------------------------------------------------- 2-D MVIE
@_jit
def _mvie_value(z: FloatArray, A: FloatArray, b: FloatArray, m: int, t: float) -> float:
    p, q, r, d1, d2 = z[0], z[1], z[2], z[3], z[4]
    D = p * r - q * q
    if p <= 0.0 or D <= 0.0:
        return np.inf
    f = -t * math.log(D)
    for i in range(m):
        a1 = A[i, 0]
        a2 = A[i, 1]
        sig = b[i] - a1 * d1 - a2 * d2
        if sig <= 0.0:
            return np.inf
        u1 = p * a1 + q * a2
        u2 = q * a1 + r * a2
        w = sig * sig - u1 * u1 - u2 * u2
        if w <= 0.0:
            return np.inf
        f -= math.log(w)
    return f


@_jit
def _mvie_newton_system(
    z: FloatArray, A: FloatArray, b: FloatArray, m: int, t: float, g: FloatArray, H: FloatArray
) -> None:
    p, q, r, d1, d2 = z[0], z[1], z[2], z[3], z[4]
    g[:] = 0.0
    H[:, :] = 0.0
    D = p * r - q * q
    gD0, gD1, gD2 = r, -2.0 * q, p
    g[0] -= t * gD0 / D
    g[1] -= t * gD1 / D
    g[2] -= t * gD2 / D
    iD2 = t / (D * D)
    H[0, 0] += iD2 * gD0 * gD0
    H[0, 1] += iD2 * gD0 * gD1
    H[0, 2] += iD2 * gD0 * gD2 - t / D
    H[1, 1] += iD2 * gD1 * gD1 + 2.0 * t / D
    H[1, 2] += iD2 * gD1 * gD2
    H[2, 2] += iD2 * gD2 * gD2
    gw = np.empty(5)
    for i in range(m):
        a1 = A[i, 0]
        a2 = A[i, 1]
        sig = b[i] - a1 * d1 - a2 * d2
        u1 = p * a1 + q * a2
        u2 = q * a1 + r * a2
        w = sig * sig - u1 * u1 - u2 * u2
        iw = 1.0 / w
        gw[0] = -2.0 * a1 * u1
        gw[1] = -2.0 * (a2 * u1 + a1 * u2)
        gw[2] = -2.0 * a2 * u2
        gw[3] = -2.0 * sig * a1
        gw[4] = -2.0 * sig * a2
        for k in range(5):
            g[k] -= gw[k] * iw
        iw2 = iw * iw
        for k in range(5):
            for l in range(k, 5):
                H[k, l] += gw[k] * gw[l] * iw2
        # - hess(w) / w, hess(w) = blockdiag(-2 J^T J, 2 a a^T)
        c = 2.0 * iw
        H[0, 0] += c * a1 * a1
        H[0, 1] += c * a1 * a2
        H[1, 1] += c * (a1 * a1 + a2 * a2)
        H[1, 2] += c * a1 * a2
        H[2, 2] += c * a2 * a2
        H[3, 3] -= c * a1 * a1
        H[3, 4] -= c * a1 * a2
        H[4, 4] -= c * a2 * a2
    for k in range(5):
        for l in range(k):
            H[k, l] = H[l, k]


@_jit
def _solve5(H: FloatArray, g: FloatArray, x: FloatArray) -> bool:
    """Solve H x = -g (5x5 SPD) by Cholesky; False if not positive definite."""
    L = np.zeros((5, 5))
    for i in range(5):
        for j in range(i + 1):
            s = H[i, j]
            for k in range(j):
                s -= L[i, k] * L[j, k]
            if i == j:
                if s <= 0.0:
                    return False
                L[i, i] = math.sqrt(s)
            else:
                L[i, j] = s / L[j, j]
    y = np.empty(5)
    for i in range(5):
        s = -g[i]
        for k in range(i):
            s -= L[i, k] * y[k]
        y[i] = s / L[i, i]
    for i in range(4, -1, -1):
        s = y[i]
        for k in range(i + 1, 5):
            s -= L[k, i] * x[k]
        x[i] = s / L[i, i]
    return True


@_jit
def mvie2d(
    A: FloatArray,
    b: FloatArray,
    m: int,
    z0: FloatArray,
    gap: float,
    max_newton: int,
    t0: float = 1.0,
    mu: float = 10.0,
) -> tuple[FloatArray, bool, int]:
    """Maximum-area ellipse {C u + d : |u| <= 1} inside {A[:m] x <= b[:m]} (2-D).

    Barrier method (Boyd & Vandenberghe §11.3; Vandenberghe, Boyd & Wu 1998 for max-det):
    minimize ``-t log det C - sum_i log((b_i - a_i^T d)^2 - ||C a_i||^2)`` (the self-concordant
    second-order-cone barrier of ``||C a_i|| <= b_i - a_i^T d``) over ``z = (C11, C12, C22, d)``
    by damped Newton, ``t <- mu t`` from ``t0`` until ``nu / t <= gap`` (``nu = 2 m``); intermediate
    centerings stop at Newton decrement ``lambda^2 <= 1e-3``, the last at ``2e-8``. A warm start
    near the optimum can begin at a large ``t0``. ``z0`` must be strictly feasible.
    Returns (z, ok, newton steps).
    """
    z = z0.copy()
    g = np.empty(5)
    H = np.empty((5, 5))
    dz = np.empty(5)
    zn = np.empty(5)
    nu = 2.0 * m
    t = t0
    if nu / t < gap:
        t = nu / gap
    steps = 0
    if not np.isfinite(_mvie_value(z, A, b, m, t)):
        return z, False, 0
    while True:
        last = nu / t <= gap
        lam_tol = 2e-8 if last else 1e-3
        for _ in range(60):
            _mvie_newton_system(z, A, b, m, t, g, H)
            if not _solve5(H, g, dz):
                return z, False, steps
            lam2 = 0.0
            for k in range(5):
                lam2 -= g[k] * dz[k]
            if lam2 <= lam_tol:
                break
            f0 = _mvie_value(z, A, b, m, t)
            s = 1.0
            while True:
                for k in range(5):
                    zn[k] = z[k] + s * dz[k]
                fn = _mvie_value(zn, A, b, m, t)
                if fn <= f0 - 0.25 * s * lam2:
                    break
                s *= 0.5
                if s < 1e-12:
                    break
            if s < 1e-12:
                break
            z[:] = zn
            steps += 1
            if steps >= max_newton:
                return z, True, steps
        if last:
            break
        t = min(t * mu, nu / gap)
    return z, True, steps


@_jit
def _interior_start(A: FloatArray, b: FloatArray, m: int, V: FloatArray, nv: int) -> FloatArray:
    """A strictly feasible MVIE start: a small disc at the vertex centroid of the polygon."""
    cx = 0.0
    cy = 0.0
    for i in range(nv):
        cx += V[i, 0]
        cy += V[i, 1]
    cx /= nv
    cy /= nv
    r = np.inf
    for i in range(m):
        nrm = math.sqrt(A[i, 0] ** 2 + A[i, 1] ** 2)
        r = min(r, (b[i] - A[i, 0] * cx - A[i, 1] * cy) / nrm)
    z = np.empty(5)
    z[0] = 0.5 * r
    z[1] = 0.0
    z[2] = 0.5 * r
    z[3] = cx
    z[4] = cy
    return z


@_jit
def _sqrtm2(a: float, b: float, c: float) -> tuple[float, float, float]:
    """Symmetric square root of the SPD matrix [[a, b], [b, c]] (closed form), as (p, q, r)."""
    sd = math.sqrt(max(a * c - b * b, 0.0))
    tt = math.sqrt(a + c + 2.0 * sd)
    return (a + sd) / tt, b / tt, (c + sd) / tt


@_jit
def mvie_polygon(A: FloatArray, b: FloatArray, gap: float) -> tuple[FloatArray, bool]:
    """MVIE of a bounded 2-D polytope with a non-empty interior; z = (C11, C12, C22, d1, d2).

    Solved in affinely normalized coordinates ``x = c + L y`` (``c`` the vertex centroid, ``L``
    the symmetric square root of the vertex covariance): the MVIE is affine-equivariant and the
    barrier gap on ``log det C`` is invariant, while thin polygons (aspect ratios of 10^3 and
    more) would make the 5 x 5 Newton systems ill-conditioned in the original coordinates.
    """
    V = halfplanes_polygon(A, b)
    nv = V.shape[0]
    m = A.shape[0]
    if nv < 3:
        return np.zeros(5), False
    cx = 0.0
    cy = 0.0
    for i in range(nv):
        cx += V[i, 0]
        cy += V[i, 1]
    cx /= nv
    cy /= nv
    sxx = 0.0
    sxy = 0.0
    syy = 0.0
    for i in range(nv):
        ux = V[i, 0] - cx
        uy = V[i, 1] - cy
        sxx += ux * ux
        sxy += ux * uy
        syy += uy * uy
    if not sxx * syy - sxy * sxy > 1e-300:
        return np.zeros(5), False
    l00, l01, l11 = _sqrtm2(sxx / nv, sxy / nv, syy / nv)
    detL = l00 * l11 - l01 * l01
    An = np.empty((m, 2))
    bn = np.empty(m)
    for i in range(m):
        a0 = A[i, 0] * l00 + A[i, 1] * l01
        a1 = A[i, 0] * l01 + A[i, 1] * l11
        nrm = math.sqrt(a0 * a0 + a1 * a1)
        if nrm == 0.0:
            return np.zeros(5), False
        An[i, 0] = a0 / nrm
        An[i, 1] = a1 / nrm
        bn[i] = (b[i] - A[i, 0] * cx - A[i, 1] * cy) / nrm
    Vn = np.empty((nv, 2))
    for i in range(nv):
        ux = V[i, 0] - cx
        uy = V[i, 1] - cy
        Vn[i, 0] = (l11 * ux - l01 * uy) / detL
        Vn[i, 1] = (-l01 * ux + l00 * uy) / detL
    z0 = _interior_start(An, bn, m, Vn, nv)
    if not z0[0] > 0.0:
        return z0, False
    zy, ok, _ = mvie2d(An, bn, m, z0, gap, 400, 1.0, 30.0)
    # back: {c + L (C_y u + d_y)} = {C_x u + d_x} with C_x = sqrtm(L C_y^2 L) (symmetric PD)
    p, q, r = zy[0], zy[1], zy[2]
    s00 = p * p + q * q  # C_y^2
    s01 = p * q + q * r
    s11 = q * q + r * r
    t00 = l00 * s00 + l01 * s01  # L C_y^2
    t01 = l00 * s01 + l01 * s11
    t10 = l01 * s00 + l11 * s01
    t11 = l01 * s01 + l11 * s11
    m00 = t00 * l00 + t01 * l01  # L C_y^2 L
    m01 = t00 * l01 + t01 * l11
    m11 = t10 * l01 + t11 * l11
    z = np.empty(5)
    z[0], z[1], z[2] = _sqrtm2(m00, m01, m11)
    z[3] = cx + l00 * zy[3] + l01 * zy[4]
    z[4] = cy + l01 * zy[3] + l11 * zy[4]
    return z, ok


# ----------------------------------------------------------------------------- IRIS
@_jit
def iris_kernel(
    RV: FloatArray,
    RS: NDArray[np.int64],
    Ad_in: FloatArray,
    bd_in: FloatArray,
    seed: FloatArray,
    req: FloatArray,
    max_iter: int,
    rel_tol: float,
    r0: float,
    warm: bool,
    C0: FloatArray,
    d0: FloatArray,
    gap: float,
) -> tuple[
    int,
    int,
    int,
    FloatArray,
    FloatArray,
    FloatArray,
    FloatArray,
    NDArray[np.bool_],
    FloatArray,
    float,
]:
    """The whole IRIS loop (Deits & Tedrake 2015, Alg. 1-2) in 2-D.

    Returns (status, iterations, n_required_kept, A, b, z_ellipse, vertices, conflicting mask,
    polygon-vertex info, area).
    """
    n_obs = RS.shape[0] - 1
    md = Ad_in.shape[0]
    nreq = req.shape[0]
    conflicting = np.zeros(n_obs, dtype=np.bool_)
    empty2 = np.zeros((0, 2))
    empty1 = np.zeros(0)
    z_out = np.zeros(5)
    # --- domain: normalized rows, polygon, boundedness
    Ad = np.empty((md, 2))
    bd = np.empty(md)
    for i in range(md):
        nrm = math.sqrt(Ad_in[i, 0] ** 2 + Ad_in[i, 1] ** 2)
        if nrm == 0.0:
            return ERR_DOMAIN_EMPTY, 0, 0, empty2, empty1, z_out, empty2, conflicting, empty2, 0.0
        Ad[i, 0] = Ad_in[i, 0] / nrm
        Ad[i, 1] = Ad_in[i, 1] / nrm
        bd[i] = bd_in[i] / nrm
    ang = np.empty(md)
    for i in range(md):
        ang[i] = math.atan2(Ad[i, 1], Ad[i, 0])
    ang = np.sort(ang)
    maxgap = ang[0] + 2.0 * math.pi - ang[md - 1] if md > 0 else 2.0 * math.pi
    for i in range(md - 1):
        maxgap = max(maxgap, ang[i + 1] - ang[i])
    if md < 3 or maxgap >= math.pi - 1e-12:
        return ERR_DOMAIN_UNBOUNDED, 0, 0, empty2, empty1, z_out, empty2, conflicting, empty2, 0.0
    DV = halfplanes_polygon(Ad, bd)
    ndv = DV.shape[0]
    if ndv < 3 or polygon_area(DV, ndv) <= 0.0:
        return ERR_DOMAIN_EMPTY, 0, 0, empty2, empty1, z_out, empty2, conflicting, empty2, 0.0
    scale = 1.0
    for i in range(ndv):
        scale = max(scale, abs(DV[i, 0]), abs(DV[i, 1]))
    tol = 1e-12 * scale
    sx, sy = seed[0], seed[1]
    for i in range(md):
        if Ad[i, 0] * sx + Ad[i, 1] * sy > bd[i] + 1e-9 * scale:
            return (
                ERR_SEED_OUTSIDE_DOMAIN,
                0,
                0,
                empty2,
                empty1,
                z_out,
                empty2,
                conflicting,
                empty2,
                0.0,
            )
    # --- obstacle hulls
    OS = np.zeros(n_obs + 1, dtype=np.int64)
    OV = np.empty((max(RV.shape[0], 1), 2))
    for k in range(n_obs):
        Hk = convex_hull(RV[RS[k] : RS[k + 1]])
        h = Hk.shape[0]
        OV[OS[k] : OS[k] + h] = Hk
        OS[k + 1] = OS[k] + h
    active = np.ones(n_obs, dtype=np.bool_)
    for k in range(n_obs):
        for i in range(md):
            allout = True
            for v in range(OS[k], OS[k + 1]):
                if Ad[i, 0] * OV[v, 0] + Ad[i, 1] * OV[v, 1] < bd[i]:
                    allout = False
                    break
            if allout:
                active[k] = False
                break
    # --- seed and required points
    Pts = np.empty((nreq + 1, 2))
    Pts[0, 0] = sx
    Pts[0, 1] = sy
    seedpt = Pts[:1].copy()
    dseed = np.inf
    for k in range(n_obs):
        if not active[k]:
            continue
        dk0, _, _ = polygon_closest_pair(OV[OS[k] : OS[k + 1]], seedpt)
        _, _, _, mg = separator(seedpt, OV[OS[k] : OS[k + 1]])
        if dk0 <= tol or mg <= tol:
            conflicting[k] = True
            return (
                ERR_SEED_IN_OBSTACLE,
                0,
                0,
                empty2,
                empty1,
                z_out,
                empty2,
                conflicting,
                empty2,
                0.0,
            )
        dseed = min(dseed, dk0)
    kept = 0
    status = OK
    for j in range(nreq):
        rx, ry = req[j, 0], req[j, 1]
        inside = True
        for i in range(md):
            if Ad[i, 0] * rx + Ad[i, 1] * ry > bd[i] + 1e-9 * scale:
                inside = False
        if not inside:
            status = CONFLICT
            break
        Pts[j + 1, 0] = rx
        Pts[j + 1, 1] = ry
        PH = convex_hull(Pts[: j + 2])
        clash = False
        for k in range(n_obs):
            if not active[k]:
                continue
            _, _, _, mg = separator(PH, OV[OS[k] : OS[k + 1]])
            if mg <= tol:
                conflicting[k] = True
                clash = True
        if clash:
            status = CONFLICT
            break
        kept = j + 1
    PH = convex_hull(Pts[: kept + 1])
    nP = kept + 1
    # --- initial ellipse
    C = np.zeros((2, 2))
    d = np.zeros(2)
    use_warm = False
    if warm:
        det0 = C0[0, 0] * C0[1, 1] - C0[0, 1] * C0[1, 0]
        if C0[0, 0] > 0.0 and det0 > 0.0 and abs(C0[0, 1] - C0[1, 0]) <= 1e-12 * abs(C0[0, 0]):
            iC00 = C0[1, 1] / det0
            iC01 = -C0[0, 1] / det0
            iC11 = C0[0, 0] / det0
            beta = 1.0
            Y = np.empty((OV.shape[0], 2))
            for k in range(n_obs):
                if not active[k]:
                    continue
                for v in range(OS[k], OS[k + 1]):
                    ux = OV[v, 0] - d0[0]
                    uy = OV[v, 1] - d0[1]
                    Y[v, 0] = iC00 * ux + iC01 * uy
                    Y[v, 1] = iC01 * ux + iC11 * uy
                dk, _, _ = _origin_closest(Y[OS[k] : OS[k + 1]])
                beta = min(beta, 0.99 * dk)
            if beta > 1e-6:
                use_warm = True
                C[0, 0] = beta * C0[0, 0]
                C[0, 1] = beta * C0[0, 1]
                C[1, 0] = beta * C0[0, 1]
                C[1, 1] = beta * C0[1, 1]
                d[0] = d0[0]
                d[1] = d0[1]
    if not use_warm:
        r = r0
        if 0.5 * dseed < r:
            r = 0.5 * dseed
        C[0, 0] = r
        C[1, 1] = r
        d[0] = sx
        d[1] = sy
    # --- buffers
    max_rows = md + n_obs
    A = np.empty((max_rows, 2))
    b = np.empty(max_rows)
    A[:md] = Ad
    b[:md] = bd
    nvmax = ndv + n_obs + 4
    Vb0 = np.empty((nvmax, 2))
    Vb1 = np.empty((nvmax, 2))
    best_area = -1.0
    best_A = np.empty((max_rows, 2))
    best_b = np.empty(max_rows)
    best_rows = 0
    best_V = np.empty((nvmax, 2))
    best_nv = 0
    best_z = np.zeros(5)
    dist = np.empty(n_obs)
    ystar = np.empty((n_obs, 2))
    excluded = np.zeros(n_obs, dtype=np.bool_)
    Y = np.empty((OV.shape[0], 2))
    det_prev = C[0, 0] * C[1, 1] - C[0, 1] * C[1, 0]
    iters = 0
    converged = False
    for it in range(max_iter):
        iters = it + 1
        det = C[0, 0] * C[1, 1] - C[0, 1] * C[1, 0]
        i00 = C[1, 1] / det
        i01 = -C[0, 1] / det
        i11 = C[0, 0] / det
        # (1) separating lines, obstacles by whitened distance
        for k in range(n_obs):
            if not active[k]:
                dist[k] = np.inf
                continue
            for v in range(OS[k], OS[k + 1]):
                ux = OV[v, 0] - d[0]
                uy = OV[v, 1] - d[1]
                Y[v, 0] = i00 * ux + i01 * uy
                Y[v, 1] = i01 * ux + i11 * uy
            dk, yx, yy = _origin_closest(Y[OS[k] : OS[k + 1]])
            dist[k] = dk
            ystar[k, 0] = yx
            ystar[k, 1] = yy
        order = np.argsort(dist)
        for k in range(n_obs):
            excluded[k] = not active[k]
        nr = md
        for oi in range(n_obs):
            k = order[oi]
            if excluded[k]:
                continue
            Ok = OV[OS[k] : OS[k + 1]]
            a0 = 0.0
            a1 = 0.0
            have = False
            if dist[k] > 1e-12:
                # tangent of the ellipse level set at the closest point: normal C^-T y*
                a0 = i00 * ystar[k, 0] + i01 * ystar[k, 1]
                a1 = i01 * ystar[k, 0] + i11 * ystar[k, 1]
                nrm = math.sqrt(a0 * a0 + a1 * a1)
                if nrm > 0.0:
                    a0 /= nrm
                    a1 /= nrm
                    have = True
            bb = 0.0
            if have:
                bb = np.inf
                for v in range(Ok.shape[0]):
                    bb = min(bb, a0 * Ok[v, 0] + a1 * Ok[v, 1])
                for p in range(nP):
                    if a0 * Pts[p, 0] + a1 * Pts[p, 1] > bb:
                        have = False
                        break
            if not have:
                # move the line: the (near) max-margin separator between the obstacle and
                # conv(seed ∪ kept required points), shifted to touch the obstacle; its margin is
                # > tol > 0 by the prefix selection above (same computation, same hull)
                a0, a1, bb, _ = separator(PH, Ok)
            A[nr, 0] = a0
            A[nr, 1] = a1
            b[nr] = bb
            nr += 1
            excluded[k] = True
            for j in range(n_obs):
                if excluded[j]:
                    continue
                allout = True
                for v in range(OS[j], OS[j + 1]):
                    if a0 * OV[v, 0] + a1 * OV[v, 1] < bb:
                        allout = False
                        break
                if allout:
                    excluded[j] = True
        # polygon of the region
        nv = ndv
        Vb0[:ndv] = DV
        for i in range(md, nr):
            nv = clip_halfplane(Vb0, nv, A[i, 0], A[i, 1], b[i], Vb1)
            Vb0, Vb1 = Vb1, Vb0
        area = polygon_area(Vb0, nv) if nv >= 3 else 0.0
        if area <= 1e-14 * scale * scale:
            if best_area < 0.0:
                return (
                    ERR_DEGENERATE_REGION,
                    iters,
                    kept,
                    empty2,
                    empty1,
                    z_out,
                    empty2,
                    conflicting,
                    empty2,
                    0.0,
                )
            break
        # (2) maximum-volume inscribed ellipse, warm-started from the current one when feasible
        z0 = np.empty(5)
        z0[0] = 0.98 * C[0, 0]
        z0[1] = 0.98 * C[0, 1]
        z0[2] = 0.98 * C[1, 1]
        z0[3] = d[0]
        z0[4] = d[1]
        t0 = 1e3  # warm start: the previous ellipse is close to the new optimum
        if not np.isfinite(_mvie_value(z0, A, b, nr, 1.0)):
            z0 = _interior_start(A, b, nr, Vb0, nv)
            t0 = 1.0
        z, ok, _ = mvie2d(A, b, nr, z0, gap, 300, t0, 30.0)
        if not ok:
            z = _interior_start(A, b, nr, Vb0, nv)
        if area > best_area:
            best_area = area
            best_rows = nr
            best_A[:nr] = A[:nr]
            best_b[:nr] = b[:nr]
            best_nv = nv
            best_V[:nv] = Vb0[:nv]
            best_z[:] = z
        C[0, 0] = z[0]
        C[0, 1] = z[1]
        C[1, 0] = z[1]
        C[1, 1] = z[2]
        d[0] = z[3]
        d[1] = z[4]
        det_new = z[0] * z[2] - z[1] * z[1]
        if (det_new - det_prev) / det_prev < rel_tol:
            converged = True
            break
        det_prev = det_new
    if status == OK and not converged:
        status = MAX_ITER
    # drop redundant rows: a row is needed iff it holds an edge (>= 2 polygon vertices on it)
    keep_A = np.empty((best_rows, 2))
    keep_b = np.empty(best_rows)
    nk = 0
    vt = 1e-9 * scale
    for i in range(best_rows):
        cnt = 0
        for v in range(best_nv):
            if abs(best_A[i, 0] * best_V[v, 0] + best_A[i, 1] * best_V[v, 1] - best_b[i]) <= vt:
                cnt += 1
        if cnt >= 2:
            dup = False
            for j in range(nk):
                if (
                    abs(keep_A[j, 0] - best_A[i, 0]) <= 1e-12
                    and abs(keep_A[j, 1] - best_A[i, 1]) <= 1e-12
                    and abs(keep_b[j] - best_b[i]) <= vt
                ):
                    dup = True
                    break
            if not dup:
                keep_A[nk] = best_A[i]
                keep_b[nk] = best_b[i]
                nk += 1
    return (
        status,
        iters,
        kept,
        keep_A[:nk].copy(),
        keep_b[:nk].copy(),
        best_z,
        best_V[:best_nv].copy(),
        conflicting,
        OV[: OS[n_obs]].copy(),
        best_area,
    )
