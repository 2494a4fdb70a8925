"""Tube-set utilities of the tube MPC: the inner zonotope of the initial constraint, the
membership test of an error in the tube, the outward rounding of the cache keys (geometric and
uniform grids) and the disturbance box of any accepted ``W``.
"""

from __future__ import annotations

import math

import numba
import numpy as np
from numpy.typing import ArrayLike, NDArray

from safe_tube_env.control.lqr import heading_frame
from safe_tube_env.control.mpc.config import N_X, DisturbanceLike
from safe_tube_env.geometry import Zonotope

FloatArray = NDArray[np.float64]

__all__ = [
    "box_of",
    "error_in_tube",
    "geometric_round",
    "inner_zonotope",
    "round_kernel",
    "wrap_angle",
]


def inner_zonotope(Z: Zonotope, max_generators: int, block: int) -> tuple[FloatArray, bool]:
    """Generators of an inner zonotope ``c + G' ξ ⊆ Z`` with at most ``max_generators`` columns.

    ``Z``'s generators are taken as consecutive blocks of ``block`` columns (the Raković sum
    ``[G_W, A G_W, A² G_W, ...]``); for each of the ``block`` disturbance directions the sequence
    ``A^i g_j`` is cut into ``q = max_generators // block`` runs of about equal total norm and each
    run is replaced by its sign-aligned sum. Fixing ``ξ_i = ±ξ_r`` within a run describes a subset
    of ``Z``. If ``Z`` already has ``<= max_generators`` generators it is returned exactly; if the
    block structure does not fit, the ``max_generators`` longest generators are kept (also a
    subset).

    Returns
    -------
    G : ndarray, shape (n, m')
    exact : bool
        Whether ``G`` is ``Z``'s generator matrix.
    """
    G = Z.generators
    m = G.shape[1]
    if m <= max_generators:
        return np.array(G), True
    q = max_generators // block if block > 0 else 0
    if q < 1 or m % block != 0:
        keep = np.argsort(-np.linalg.norm(G, axis=0))[:max_generators]
        return np.array(G[:, np.sort(keep)]), False
    s = m // block
    blocks = G.reshape(G.shape[0], s, block)  # [:, i, j] = A^i g_j
    out = np.zeros((G.shape[0], block, q))
    norms = np.linalg.norm(blocks, axis=0)  # (s, block)
    cums = np.cumsum(norms, axis=0)  # sequential along each column, as per column
    runs = np.arange(q + 1)
    for j in range(block):
        cum = cums[:, j]
        total = cum[-1]
        if total <= 0.0:
            continue
        run = np.minimum((q * (cum - 0.5 * norms[:, j]) / total).astype(int), q - 1)
        # cum - norms / 2 never decreases, so each run is a contiguous range of the A^i g_j
        ends = np.searchsorted(run, runs).tolist()
        Bj = blocks[:, :, j]
        for r in range(q):
            if ends[r + 1] <= ends[r]:
                continue
            # the run's columns in the layout of blocks[:, run == r, j] (Fortran order), so that
            # the products below are the same BLAS calls on the same memory
            sel = Bj[:, ends[r] : ends[r + 1]].copy(order="F")
            ref = sel[:, 0]
            sign = np.where(ref @ sel >= 0.0, 1.0, -1.0)
            out[:, j, r] = sel @ sign
    Gi = out.reshape(G.shape[0], block * q)
    Gi = Gi[:, np.linalg.norm(Gi, axis=0) > 0.0]
    return Gi, False


def error_in_tube(
    x_true: ArrayLike,
    xbar: ArrayLike,
    Z: Zonotope,
    theta_ref: float | None = None,
    tol: float = 1e-7,
) -> bool:
    """Whether ``x_true - xbar`` lies in the tube cross-section (exact LP membership).

    Parameters
    ----------
    x_true, xbar : array_like, shape (4,)
        State and nominal state.
    Z : Zonotope
        Tube set: in the heading frame of ``theta_ref`` (``MPCSolution.Z_local``) when
        ``theta_ref`` is given, else in the global frame (``MPCSolution.Z``).
    theta_ref : float, optional
        Reference heading of the frame of ``Z``, rad.
    tol : float
        Relative slack on the zonotope's ``ξ`` scale.
    """
    e = np.asarray(x_true, dtype=float) - np.asarray(xbar, dtype=float)
    if theta_ref is not None:
        e = heading_frame(theta_ref) @ e
    return bool(Z.contains(e, tol=tol))


def wrap_angle(angle: FloatArray | float) -> FloatArray:
    """Angles wrapped to ``[-pi, pi)``.

    Parameters
    ----------
    angle : ndarray or float, shape (...)
        Angles, rad.

    Returns
    -------
    ndarray, shape (...)
        Wrapped angles, rad.
    """
    return np.asarray(np.mod(np.asarray(angle) + np.pi, 2.0 * np.pi) - np.pi)


def geometric_round(
    v: FloatArray, q0: FloatArray, ratio: float, up: bool
) -> tuple[NDArray[np.int64], FloatArray]:
    """Round ``v`` to the grid ``{0, ±q0 ratio^k : k >= 0}``, up (``>= v``) or down (``<= v``).

    Returns the integer codes (``0`` for 0, ``±(k + 1)`` for ``±q0 ratio^k``) and the values.
    """
    vv = np.ascontiguousarray(v, dtype=np.float64).reshape(-1)
    qq = np.ascontiguousarray(np.broadcast_to(q0, vv.shape), dtype=np.float64)
    codes = np.empty(vv.shape[0], dtype=np.int64)
    vals = np.empty(vv.shape[0])
    round_kernel(vv, qq, float(ratio), up, codes, vals)
    return codes.reshape(np.shape(v)), vals.reshape(np.shape(v))


@numba.njit(cache=True, nogil=True)
def round_kernel(
    v: FloatArray,
    q0: FloatArray,
    ratio: float,
    up: bool,
    codes: NDArray[np.int64],
    vals: FloatArray,
) -> None:
    """Outward rounding of ``v`` (shape (n,)) into ``codes``/``vals``.

    ``ratio > 0``: the geometric grid of :func:`geometric_round`; ``ratio <= 0``: the uniform grid
    ``q0 Z`` (``ceil`` up, ``floor`` down; the code is the integer multiple).
    """
    for i in range(v.shape[0]):
        x = v[i]
        q = q0[i]
        if ratio <= 0.0:
            kq = math.ceil(x / q) if up else math.floor(x / q)
            codes[i] = np.int64(kq)
            vals[i] = codes[i] * q
            continue
        sign = 1.0 if x > 0.0 else (-1.0 if x < 0.0 else 0.0)
        mag = abs(x)
        # rounding a positive value up (or a negative one down) grows the magnitude, else shrinks
        grow = (sign > 0.0) == up
        e = math.log(max(mag, 1e-300) / q) / math.log(ratio)
        e_grow = max(math.ceil(e - 1e-9), 0.0)
        e_shrink = math.floor(e + 1e-9)
        k = e_grow if grow else e_shrink
        code = 0 if (mag == 0.0 or (not grow and e_shrink < 0.0)) else np.int64(k + 1.0)
        if code == 0 and ((up and sign > 0.0) or (not up and sign < 0.0)):
            code = 1  # up: values in (-q0, 0] round up to 0, (0, q0] to q0 (mirrored down)
        val = q * ratio ** (code - 1.0) if code > 0 else 0.0
        if sign < 0.0:
            vals[i] = val * -1.0
            codes[i] = -code
        else:
            vals[i] = val * 1.0
            codes[i] = code


@numba.njit(cache=True, nogil=True)
def _box_status(lo: FloatArray, hi: FloatArray) -> int:
    """``0``: a valid box; ``1``: some ``lo <= hi`` fails (or NaN); ``2``: not finite."""
    for i in range(lo.shape[0]):
        if not lo[i] <= hi[i]:
            return 1
    for i in range(lo.shape[0]):
        if not (math.isfinite(lo[i]) and math.isfinite(hi[i])):
            return 2
    return 0


def box_of(W: DisturbanceLike) -> tuple[FloatArray, FloatArray]:
    """The box ``[lo, hi]`` of a disturbance bound (a zonotope's box hull).

    Parameters
    ----------
    W : BoxBound, Zonotope or tuple of two array_like
        Disturbance on ``[p_x, p_y, v, theta]`` per step (m, m, m/s, rad).

    Returns
    -------
    lo, hi : ndarray, shape (4,)

    Raises
    ------
    ValueError
        If the box is not of shape (4,), has ``lo > hi`` somewhere, or is not finite.
    """
    if isinstance(W, Zonotope):
        return W.box_hull()
    if isinstance(W, tuple):
        lo, hi = (np.asarray(v, dtype=float).reshape(-1) for v in W)
    else:
        lo = np.asarray(W.lo, dtype=float).reshape(-1)
        hi = np.asarray(W.hi, dtype=float).reshape(-1)
    status = 1 if lo.shape != (N_X,) or hi.shape != (N_X,) else _box_status(lo, hi)
    if status == 1:
        raise ValueError(f"W must be a box with lo <= hi of shape (4,), got {lo}, {hi}")
    if status == 2:
        raise ValueError("W must be finite")
    return lo, hi
