"""Convex hulls of 2-D points (Andrew's monotone chain, compiled) and the orientation test."""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from safe_tube_env.geometry.kernels.jit import jit

FloatArray = NDArray[np.float64]

__all__ = ["convex_hull", "cross"]


@jit
def cross(ox: float, oy: float, ax: float, ay: float, bx: float, by: float) -> float:
    return (ax - ox) * (by - oy) - (ay - oy) * (bx - ox)


@jit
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
            and cross(H[h - 2, 0], H[h - 2, 1], H[h - 1, 0], H[h - 1, 1], U[i, 0], U[i, 1]) <= 0.0
        ):
            h -= 1
        H[h, 0] = U[i, 0]
        H[h, 1] = U[i, 1]
        h += 1
    lo = h + 1
    for i in range(nu - 2, -1, -1):
        while (
            h >= lo
            and cross(H[h - 2, 0], H[h - 2, 1], H[h - 1, 0], H[h - 1, 1], U[i, 0], U[i, 1]) <= 0.0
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
