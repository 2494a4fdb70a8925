"""Compiled (numba) kernels of the sliding-window GP: kernel vectors, triangular solves and
the rank-one Cholesky updates (append a point; drop the oldest by Givens rotations), with the
whitened targets carried along. ``U[j]`` holds the transposed (upper) Cholesky factor of output
``j``'s kernel matrix, ``K_j = U_j^T U_j``, in C order.
"""

from __future__ import annotations

import math

import numba as nb
import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]

__all__ = ["append_point", "predict_points", "remove_first", "solve_points"]


# ---------------------------------------------------------------------------------------------
# Numba kernels.  U[j] holds the transposed (upper) Cholesky factor of output j's kernel matrix,
# K_j = U_j^T U_j, in C order so that a column of L = U^T is a contiguous row of U.  Only the
# upper triangle of the leading n x n block is meaningful.
# ---------------------------------------------------------------------------------------------


@nb.njit(cache=True, error_model="numpy")
def _kernel_vector(
    X: FloatArray, n: int, xq: FloatArray, inv_ls2: FloatArray, sf2: float, out: FloatArray
) -> None:  # pragma: no cover - compiled
    d = X.shape[1]
    for i in range(n):
        s = 0.0
        for c in range(d):
            diff = X[i, c] - xq[c]
            s += inv_ls2[c] * diff * diff
        out[i] = sf2 * math.exp(-0.5 * s)


# The two inner loops below are separate functions on 1-D slices: LLVM vectorizes them there
# (about 3x faster than the same loop inlined on 2-D indices, where it cannot rule out aliasing).


@nb.njit(cache=True, error_model="numpy")
def _axpy_neg(y: FloatArray, x: FloatArray, a: float) -> None:  # pragma: no cover - compiled
    for t in range(y.shape[0]):
        y[t] -= a * x[t]


@nb.njit(cache=True, error_model="numpy")
def _rotate(
    dst: FloatArray, src: FloatArray, w: FloatArray, cs: float, sn: float
) -> None:  # pragma: no cover - compiled
    for i in range(dst.shape[0]):
        u = src[i]
        xi = w[i]
        dst[i] = cs * u + sn * xi
        w[i] = cs * xi - sn * u


@nb.njit(cache=True, error_model="numpy")
def _forward_solve(U: FloatArray, n: int, w: FloatArray) -> None:  # pragma: no cover - compiled
    # Solves L w = w in place with L = U^T (column-oriented forward substitution).
    for i in range(n):
        wi = w[i] / U[i, i]
        w[i] = wi
        _axpy_neg(w[i + 1 : n], U[i, i + 1 : n], wi)


@nb.njit(cache=True, error_model="numpy")
def solve_points(
    U: FloatArray,
    z: FloatArray,
    X: FloatArray,
    n: int,
    xq: FloatArray,
    inv_ls2: FloatArray,
    sf2: FloatArray,
    sn2: FloatArray,
    V: FloatArray,
    mu: FloatArray,
    var: FloatArray,
) -> None:  # pragma: no cover - compiled
    """Prediction at one input xq for every output j (R&W Alg. 2.1, lines 4-6).

    ``V[j, :n] = L_j^{-1} k_j(X, xq)``, ``mu[j] = V[j] . z[j]`` and the observation variance
    ``var[j] = k_j(xq, xq) - |V[j]|^2 + sn2[j]``.
    """
    for j in range(U.shape[0]):
        w = V[j]
        _kernel_vector(X, n, xq, inv_ls2[j], sf2[j], w)
        _forward_solve(U[j], n, w)
        ll = 0.0
        s = 0.0
        for i in range(n):
            ll += w[i] * w[i]
            s += w[i] * z[j, i]
        mu[j] = s
        var[j] = max(sf2[j] - ll, 0.0) + sn2[j]


@nb.njit(cache=True, error_model="numpy")
def append_point(
    U: FloatArray,
    z: FloatArray,
    X: FloatArray,
    Y: FloatArray,
    n: int,
    xf: FloatArray,
    y: FloatArray,
    sf2: FloatArray,
    sn2: FloatArray,
    V: FloatArray,
    mu: FloatArray,
    var: FloatArray,
) -> None:  # pragma: no cover - compiled
    """Rank-one extension of every factor by the point (xf, y); O(m n) given the solves.

    ``V``, ``mu``, ``var`` must hold the prediction at ``xf`` from the first ``n`` points
    (:func:`solve_points`): the new row of ``L_j`` is ``[V[j, :n], sqrt(sf2 + sn2 - |V[j]|^2)]``.
    """
    m = U.shape[0]
    for j in range(m):
        ll = 0.0
        for i in range(n):
            ll += V[j, i] * V[j, i]
        # The Schur complement of K + sn2 I is >= sn2 in exact arithmetic.
        diag = math.sqrt(max(sf2[j] + sn2[j] - ll, sn2[j]))
        for i in range(n):
            U[j, i, n] = V[j, i]
        U[j, n, n] = diag
        z[j, n] = (y[j] - mu[j]) / diag
    for c in range(X.shape[1]):
        X[n, c] = xf[c]
    for j in range(m):
        Y[n, j] = y[j]


@nb.njit(cache=True, error_model="numpy")
def remove_first(
    U: FloatArray, z: FloatArray, X: FloatArray, Y: FloatArray, n: int, work: FloatArray
) -> None:  # pragma: no cover - compiled
    """Drops the oldest of n points from every factor; O(m n^2).

    With K = [[k11, k21^T], [k21, K22]] and L = [[l11, 0], [l21, L22]], the factor of K22 is
    L22' with L22' L22'^T = L22 L22^T + l21 l21^T: a rank-one update, done by Givens rotations
    that zero the column l21 against the columns of L22.  The result is written shifted by one
    row and column, in place (row k of U is written from row k + 1, which is read first).  The
    same rotations applied to (z2, z1) give z' = L22'^{-1} y2.
    """
    m = U.shape[0]
    for j in range(m):
        Uj = U[j]
        for i in range(n - 1):
            work[i] = Uj[0, i + 1]
        zx = z[j, 0]
        for k in range(n - 1):
            a = Uj[k + 1, k + 1]
            b = work[k]
            r = math.hypot(a, b)
            cs = a / r
            sn = b / r
            Uj[k, k] = r
            _rotate(Uj[k, k + 1 : n - 1], Uj[k + 1, k + 2 : n], work[k + 1 : n - 1], cs, sn)
            zk = z[j, k + 1]
            z[j, k] = cs * zk + sn * zx
            zx = cs * zx - sn * zk
    for i in range(n - 1):
        for c in range(X.shape[1]):
            X[i, c] = X[i + 1, c]
        for j in range(m):
            Y[i, j] = Y[i + 1, j]


@nb.njit(cache=True, error_model="numpy")
def predict_points(
    U: FloatArray,
    z: FloatArray,
    X: FloatArray,
    n: int,
    Xq: FloatArray,
    inv_ls2: FloatArray,
    sf2: FloatArray,
    sn2: FloatArray,
    mu: FloatArray,
    var: FloatArray,
) -> None:  # pragma: no cover - compiled
    """Predictive mean and observation variance at the rows of Xq, shapes (k, m)."""
    V = np.empty((U.shape[0], max(n, 1)))
    for q in range(Xq.shape[0]):
        solve_points(U, z, X, n, Xq[q], inv_ls2, sf2, sn2, V, mu[q], var[q])
