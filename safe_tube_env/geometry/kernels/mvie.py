"""The 2-D maximum-volume inscribed ellipse of a polygon (log-barrier Newton method,
compiled).
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from safe_tube_env.geometry.kernels.jit import jit
from safe_tube_env.geometry.kernels.polygon import halfplanes_polygon

FloatArray = NDArray[np.float64]

__all__ = ["interior_start", "mvie2d", "mvie_polygon", "mvie_value"]


# ----------------------------------------------------------------------------- 2-D MVIE
@jit
def mvie_value(z: FloatArray, A: FloatArray, b: FloatArray, m: int, t: float) -> float:
    """Barrier objective of :func:`mvie2d` at ``z`` (``inf`` outside the domain).

    Parameters
    ----------
    z : ndarray, shape (5,)
        ``[p, q, r, d1, d2]``: the ellipse ``{C u + d}`` with ``C = [[p, q], [q, r]]``.
    A, b : ndarray, shapes (>= m, 2), (>= m,)
        Half-planes ``A x <= b`` (the first ``m`` rows are used).
    m : int
        Number of half-planes.
    t : float
        Barrier weight of the log-determinant.

    Returns
    -------
    float
    """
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


@jit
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


@jit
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


@jit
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
    """Maximum-area ellipse ``{C u + d : |u| <= 1}`` inside ``{A[:m] x <= b[:m]}`` (2-D).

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
    if not np.isfinite(mvie_value(z, A, b, m, t)):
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
            f0 = mvie_value(z, A, b, m, t)
            s = 1.0
            while True:
                for k in range(5):
                    zn[k] = z[k] + s * dz[k]
                fn = mvie_value(zn, A, b, m, t)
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


@jit
def interior_start(A: FloatArray, b: FloatArray, m: int, V: FloatArray, nv: int) -> FloatArray:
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


@jit
def _sqrtm2(a: float, b: float, c: float) -> tuple[float, float, float]:
    """Symmetric square root of the SPD matrix [[a, b], [b, c]] (closed form), as (p, q, r)."""
    sd = math.sqrt(max(a * c - b * b, 0.0))
    tt = math.sqrt(a + c + 2.0 * sd)
    return (a + sd) / tt, b / tt, (c + sd) / tt


@jit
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
    z0 = interior_start(An, bn, m, Vn, nv)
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
