"""The sound short-term stage: exact interval cosines, the footprint's extent over a
heading interval, and the reachable boxes and heading-split rectangles of the obstacle model
(compiled sub-step bounds), all in continuous time.
"""

from __future__ import annotations

import numba as nb
import numpy as np
from numpy.typing import ArrayLike, NDArray

from safe_tube_env.prediction.config import PredictionConfig

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]

__all__ = [
    "footprint_extent",
    "interval_cos",
    "reachable_boxes",
    "reachable_polygons",
    "split_polygons_kernel",
]


_TWO_PI = 2.0 * np.pi


# ---------------------------------------------------------------------------------- interval math
def interval_cos(lo: FloatArray, hi: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Exact range of ``cos`` over intervals ``[lo, hi]``.

    Parameters
    ----------
    lo, hi : ndarray, shape (...)
        Interval ends, rad, ``lo <= hi``.

    Returns
    -------
    cmin, cmax : ndarray, shape (...)
        ``min`` and ``max`` of ``cos`` over each interval.
    """
    lo = np.asarray(lo, dtype=float)
    hi = np.asarray(hi, dtype=float)
    clo, chi = np.cos(lo), np.cos(hi)
    # a multiple of 2 pi inside -> max 1; an odd multiple of pi inside -> min -1
    has_max = _TWO_PI * np.ceil(lo / _TWO_PI) <= hi
    has_min = np.pi + _TWO_PI * np.ceil((lo - np.pi) / _TWO_PI) <= hi
    cmax = np.where(has_max, 1.0, np.maximum(clo, chi))
    cmin = np.where(has_min, -1.0, np.minimum(clo, chi))
    return cmin, cmax


def footprint_extent(
    theta_lo: FloatArray, theta_hi: FloatArray, length: FloatArray, width: FloatArray
) -> tuple[FloatArray, FloatArray]:
    """Exact axis-aligned half-extents of a rectangle rotating over a heading interval.

    ``hx = max_th (L/2 |cos th| + W/2 |sin th|)`` and ``hy = max_th (L/2 |sin th| + W/2 |cos th|)``
    over ``th in [theta_lo, theta_hi]``: each is the maximum of four phase-shifted cosines
    ``R cos(th - phi_s)``, ``R = hypot(L/2, W/2)``, evaluated exactly with :func:`interval_cos`.

    Parameters
    ----------
    theta_lo, theta_hi : ndarray, shape (...)
        Heading interval, rad.
    length, width : ndarray, shape (...)
        Rectangle size, m (broadcast).

    Returns
    -------
    hx, hy : ndarray, shape (...)
        Half-extents along x and y, m: the rectangle centred at ``c`` with any heading in the
        interval lies in ``[c_x - hx, c_x + hx] x [c_y - hy, c_y + hy]``.
    """
    a = 0.5 * np.asarray(length, dtype=float)
    b = 0.5 * np.asarray(width, dtype=float)
    r = np.hypot(a, b)
    lo = np.asarray(theta_lo, dtype=float)[..., None]
    hi = np.asarray(theta_hi, dtype=float)[..., None]
    s1 = np.array([1.0, 1.0, -1.0, -1.0])
    s2 = np.array([1.0, -1.0, 1.0, -1.0])
    a_, b_ = np.asarray(a)[..., None], np.asarray(b)[..., None]
    # x offset of a corner: s1 a cos th + s2 b sin th = R cos(th - phi), phi = atan2(s2 b, s1 a)
    phi_x = np.arctan2(s2 * b_, s1 * a_)
    # y offset of a corner: s1 a sin th + s2 b cos th = R cos(th - phi), phi = atan2(s1 a, s2 b)
    phi_y = np.arctan2(s1 * a_, s2 * b_)
    _, cx = interval_cos(lo - phi_x, hi - phi_x)
    _, cy = interval_cos(lo - phi_y, hi - phi_y)
    return r * cx.max(axis=-1), r * cy.max(axis=-1)


# ------------------------------------------------------------------------------- short-term stage
def reachable_boxes(
    states: FloatArray,
    lengths: FloatArray,
    widths: FloatArray,
    n_steps: int,
    dt: float,
    config: PredictionConfig,
) -> tuple[FloatArray, FloatArray]:
    """Sound axis-aligned occupancy boxes of the obstacle model, one per step interval.

    Parameters
    ----------
    states : ndarray, shape (n, 4)
        Perceived ``[p_x, p_y, v, theta]`` (m, m, m/s, rad).
    lengths, widths : ndarray, shape (n,)
        Footprint sizes, m.
    n_steps : int
        Number of steps ``K``; step ``k`` covers ``[(k-1) dt, k dt]``.
    dt : float
        Step length, s.
    config : PredictionConfig
        Obstacle model and uncertainty.

    Returns
    -------
    lo, hi : ndarray, shape (K, n, 2)
        Box corners, m: every footprint point of every admissible trajectory at every time of
        ``[t_{k-1}, t_k]`` lies in ``[lo[k-1], hi[k-1]]``.
    """
    states = np.asarray(states, dtype=float).reshape(-1, 4)
    n = states.shape[0]
    if n == 0 or n_steps == 0:
        return np.zeros((n_steps, n, 2)), np.zeros((n_steps, n, 2))
    m = int(config.substeps)
    h = dt / m
    unc = np.asarray(config.state_uncertainty)
    px, py, v, th = states.T
    x_lo, x_hi = px - unc[0], px + unc[0]
    y_lo, y_hi = py - unc[1], py + unc[1]
    v0_lo = np.maximum(v - unc[2], 0.0)
    v0_hi = np.maximum(v + unc[2], 0.0)
    v_cap = np.maximum(config.v_max, v0_hi)
    th0_lo, th0_hi = th - unc[3], th + unc[3]

    tau = h * np.arange(1, n_steps * m + 1)  # sub-step end times, shape (J,)
    v_lo = np.maximum(v0_lo[:, None] + config.a_min * tau, 0.0)  # (n, J), decreasing
    v_hi = np.minimum(v0_hi[:, None] + config.a_max * tau, v_cap[:, None])  # increasing
    v_lo = np.minimum(v_lo, v0_lo[:, None])  # a_min > 0 would not lower the speed
    v_hi = np.maximum(v_hi, v0_hi[:, None])
    v_lo = np.minimum(v_lo, v_cap[:, None])
    with np.errstate(divide="ignore", invalid="ignore"):
        omega = np.minimum(config.omega_max, np.where(v_lo > 0.0, config.a_lat_max / v_lo, np.inf))
    spread = np.cumsum(omega * h, axis=1)  # Omega(tau_{j+1}) upper bound
    t_lo = th0_lo[:, None] - spread
    t_hi = th0_hi[:, None] + spread

    cmin, cmax = interval_cos(t_lo, t_hi)
    smin, smax = interval_cos(t_lo - 0.5 * np.pi, t_hi - 0.5 * np.pi)
    # exact extremes of v cos th, v sin th over [v_lo, v_hi] x [t_lo, t_hi] (linear in v)
    vx_min = np.where(cmin >= 0.0, v_lo * cmin, v_hi * cmin)
    vx_max = np.where(cmax >= 0.0, v_hi * cmax, v_lo * cmax)
    vy_min = np.where(smin >= 0.0, v_lo * smin, v_hi * smin)
    vy_max = np.where(smax >= 0.0, v_hi * smax, v_lo * smax)

    def bounds(
        start_lo: FloatArray, start_hi: FloatArray, rmin: FloatArray, rmax: FloatArray
    ) -> tuple[FloatArray, FloatArray]:
        zero = np.zeros((n, 1))
        lo_end = start_lo[:, None] + np.concatenate((zero, np.cumsum(rmin * h, axis=1)), axis=1)
        hi_end = start_hi[:, None] + np.concatenate((zero, np.cumsum(rmax * h, axis=1)), axis=1)
        # bounds are affine inside a sub-step: the extreme over it is at one of its ends
        return (
            np.minimum(lo_end[:, :-1], lo_end[:, 1:]),
            np.maximum(hi_end[:, :-1], hi_end[:, 1:]),
        )

    cx_lo, cx_hi = bounds(x_lo, x_hi, vx_min, vx_max)
    cy_lo, cy_hi = bounds(y_lo, y_hi, vy_min, vy_max)
    hx, hy = footprint_extent(t_lo, t_hi, lengths[:, None], widths[:, None])
    bx_lo = (cx_lo - hx).reshape(n, n_steps, m).min(axis=2)
    bx_hi = (cx_hi + hx).reshape(n, n_steps, m).max(axis=2)
    by_lo = (cy_lo - hy).reshape(n, n_steps, m).min(axis=2)
    by_hi = (cy_hi + hy).reshape(n, n_steps, m).max(axis=2)
    lo = np.stack((bx_lo, by_lo), axis=-1).transpose(1, 0, 2)
    hi = np.stack((bx_hi, by_hi), axis=-1).transpose(1, 0, 2)
    return lo, hi


# ---------------------------------------------------------------- split, oriented short-term stage
_INV_PI = 1.0 / np.pi
_INV_TWO_PI = 0.5 / np.pi
_HALF_PI = 0.5 * np.pi


@nb.njit(cache=True, nogil=True, inline="always")
def _hits(gamma: float, period: float, inv_period: float, lo: float, hi: float) -> bool:
    """Whether ``[lo, hi]`` contains a point ``gamma + n period`` (``n`` integer)."""
    return gamma + period * np.ceil((lo - gamma) * inv_period) <= hi


@nb.njit(cache=True, nogil=True, inline="always")
def _substep_bounds(
    f_lo: float,
    f_hi: float,
    cf_lo: float,
    sf_lo: float,
    cf_hi: float,
    sf_hi: float,
    back: float,
    c_back: float,
    s_back: float,
    vl: float,
    vh: float,
    phi: float,
    c1: float,
    s1: float,
    ra: float,
    rb: float,
    c_ra: float,
    s_ra: float,
    c_rb: float,
    s_rb: float,
    fa: float,
    fb: float,
    r_fp: float,
    beta: float,
    footprint: bool,
) -> tuple[float, float, float, float, float, float]:
    """Bounds of one sub-step ``[tau_{i-1}, tau_i]`` for one heading subset (frame ``phi``).

    The relative heading window ``[al, ah]`` is the forward bound ``[f_lo, f_hi] - phi`` cut
    by the subset ``[ra, rb]`` widened by the backward slack ``back``; cosines and sines of its
    ends come from those of the bounds by the angle-addition formulas. Returns the exact ranges
    ``[r1lo, r1hi]``, ``[r2lo, r2hi]`` of ``v cos(alpha)``, ``v sin(alpha)`` (m/s) over
    ``v in [vl, vh]`` and the window, and, when ``footprint``, the exact footprint half-extents
    ``e1``, ``e2`` along the frame axes over the window (m; 0 otherwise).
    """
    al = f_lo - phi
    if al >= ra - back:
        cl = cf_lo * c1 + sf_lo * s1
        sl = sf_lo * c1 - cf_lo * s1
    else:
        al = ra - back
        cl = c_ra * c_back + s_ra * s_back
        sl = s_ra * c_back - c_ra * s_back
    ah = f_hi - phi
    if ah <= rb + back:
        ch = cf_hi * c1 + sf_hi * s1
        sh = sf_hi * c1 - cf_hi * s1
    else:
        ah = rb + back
        ch = c_rb * c_back - s_rb * s_back
        sh = s_rb * c_back + c_rb * s_back
    # exact ranges of cos and sin over [al, ah]
    cmax = 1.0 if _hits(0.0, _TWO_PI, _INV_TWO_PI, al, ah) else max(cl, ch)
    cmin = -1.0 if _hits(np.pi, _TWO_PI, _INV_TWO_PI, al, ah) else min(cl, ch)
    smax = 1.0 if _hits(_HALF_PI, _TWO_PI, _INV_TWO_PI, al, ah) else max(sl, sh)
    smin = -1.0 if _hits(-_HALF_PI, _TWO_PI, _INV_TWO_PI, al, ah) else min(sl, sh)
    # exact ranges of v cos(alpha), v sin(alpha) (linear in v, 0 <= vl <= vh)
    r1lo = vl * cmin if cmin >= 0.0 else vh * cmin
    r1hi = vh * cmax if cmax >= 0.0 else vl * cmax
    r2lo = vl * smin if smin >= 0.0 else vh * smin
    r2hi = vh * smax if smax >= 0.0 else vl * smax
    e1 = 0.0
    e2 = 0.0
    if footprint:
        # footprint half-extents along e1 (fa|cos| + fb|sin|, peaks at +-beta + n pi) and e2
        # (fa|sin| + fb|cos|, peaks at pi/2 +- beta + n pi)
        acl, ach, asl, ash = abs(cl), abs(ch), abs(sl), abs(sh)
        if _hits(beta, np.pi, _INV_PI, al, ah) | _hits(-beta, np.pi, _INV_PI, al, ah):
            e1 = r_fp
        else:
            e1 = max(fa * acl + fb * asl, fa * ach + fb * ash)
        if _hits(_HALF_PI - beta, np.pi, _INV_PI, al, ah) | _hits(
            _HALF_PI + beta, np.pi, _INV_PI, al, ah
        ):
            e2 = r_fp
        else:
            e2 = max(fa * asl + fb * acl, fa * ash + fb * ach)
    return r1lo, r1hi, r2lo, r2hi, e1, e2


@nb.njit(cache=True, nogil=True)
def split_polygons_kernel(
    states: FloatArray,
    lengths: FloatArray,
    widths: FloatArray,
    n_steps: int,
    dt: float,
    substeps: int,
    splits: int,
    heading_frame: bool,
    unc: FloatArray,
    th_lo0: FloatArray,
    th_hi0: FloatArray,
    v_max: float,
    a_min: float,
    a_max: float,
    omega: FloatArray,
    a_lat_max: float,
    out: FloatArray,
) -> None:
    """Fill ``out`` (K, n, splits, 4, 2) with the sound split reachable rectangles.

    ``omega`` (n,) is each obstacle's yaw-rate bound, rad/s; ``th_lo0``, ``th_hi0`` (n,) its
    initial heading interval, rad (``unc[3]`` is not used).

    Scalar loop of the bound of :func:`reachable_polygons`. Index ``i`` runs over sub-steps
    ``[tau_{i-1}, tau_i]``, ``tau_i = i h``. Per sub-step, the heading window of a subset
    relative to its frame angle ``phi`` is ``[al, ah]``; its end points are either the forward
    bound ``theta0 -+ Omega(tau_i)`` or the backward bound from the partition time, and their
    cosines and sines come from tables by the angle-addition formulas (no trigonometric call in
    the innermost loop).
    """
    n = states.shape[0]
    h = dt / substeps
    n_sub = n_steps * substeps
    v_lo = np.empty(n_sub + 1)
    v_hi = np.empty(n_sub + 1)
    spread = np.zeros(n_sub + 1)  # spread[i] >= int_0^{tau_i} omega_bound
    f_lo = np.empty(n_sub + 1)  # forward heading bounds at tau_i
    f_hi = np.empty(n_sub + 1)
    cf_lo = np.empty(n_sub + 1)
    sf_lo = np.empty(n_sub + 1)
    cf_hi = np.empty(n_sub + 1)
    sf_hi = np.empty(n_sub + 1)
    c_spread = np.ones(n_sub + 1)  # cos and sin of spread (spread[0] = 0)
    s_spread = np.zeros(n_sub + 1)
    back = np.empty(n_sub + 1)  # backward heading slack from the partition time
    c_back = np.empty(n_sub + 1)
    s_back = np.empty(n_sub + 1)
    r1lo = np.empty(n_sub + 1)  # velocity-component ranges of each sub-step, m/s
    r1hi = np.empty(n_sub + 1)
    r2lo = np.empty(n_sub + 1)
    r2hi = np.empty(n_sub + 1)
    e1s = np.empty(n_sub + 1)  # footprint half-extents of each sub-step, m
    e2s = np.empty(n_sub + 1)
    for o in range(n):
        px, py, v = states[o, 0], states[o, 1], states[o, 2]
        fa = 0.5 * lengths[o]
        fb = 0.5 * widths[o]
        r_fp = np.hypot(fa, fb)
        beta = np.arctan2(fb, fa)
        v0_lo = max(v - unc[2], 0.0)
        v0_hi = max(v + unc[2], 0.0)
        v_cap = max(v_max, v0_hi)
        th0_lo = th_lo0[o]
        th0_hi = th_hi0[o]
        # without the lateral-acceleration bound and with the previous obstacle's yaw-rate
        # bound, the spread and its cosine and sine are those of the previous obstacle
        same_spread = o > 0 and not a_lat_max < np.inf and omega[o] == omega[o - 1]
        for i in range(1, n_sub + 1):
            tau = h * i
            lo_i = min(max(v0_lo + a_min * tau, 0.0), v0_lo, v_cap)
            v_lo[i] = lo_i
            v_hi[i] = max(min(v0_hi + a_max * tau, v_cap), v0_hi)
            if not same_spread:
                w = omega[o]
                if lo_i > 0.0:
                    w = min(w, a_lat_max / lo_i)
                spread[i] = spread[i - 1] + w * h
                c_spread[i] = np.cos(spread[i])
                s_spread[i] = np.sin(spread[i])
        # forward heading bounds and their cosines and sines (angle-addition formulas)
        c_lo0 = np.cos(th0_lo)
        s_lo0 = np.sin(th0_lo)
        c_hi0 = np.cos(th0_hi)
        s_hi0 = np.sin(th0_hi)
        for i in range(1, n_sub + 1):
            f_lo[i] = th0_lo - spread[i]
            f_hi[i] = th0_hi + spread[i]
            cf_lo[i] = c_lo0 * c_spread[i] + s_lo0 * s_spread[i]
            sf_lo[i] = s_lo0 * c_spread[i] - c_lo0 * s_spread[i]
            cf_hi[i] = c_hi0 * c_spread[i] - s_hi0 * s_spread[i]
            sf_hi[i] = s_hi0 * c_spread[i] + c_hi0 * s_spread[i]
        for k in range(1, n_steps + 1):
            jk = k * substeps
            first = jk - substeps + 1  # first sub-step inside step k
            jp = jk - substeps + (substeps + 1) // 2  # partition time t_p = tau_jp (mid-step)
            t_lo_p = th0_lo - spread[jp]
            t_hi_p = th0_hi + spread[jp]
            width_p = (t_hi_p - t_lo_p) / splits
            c_p = c_spread[jp]
            s_p = s_spread[jp]
            for i in range(1, jk + 1):
                # |theta(s) - theta(t_p)| <= back[i] for every s in [tau_{i-1}, tau_i]; its
                # cosine and sine by the angle-subtraction formulas
                if i <= jp:
                    back[i] = spread[jp] - spread[i - 1]
                    c_back[i] = c_p * c_spread[i - 1] + s_p * s_spread[i - 1]
                    s_back[i] = s_p * c_spread[i - 1] - c_p * s_spread[i - 1]
                else:
                    back[i] = spread[i] - spread[jp]
                    c_back[i] = c_spread[i] * c_p + s_spread[i] * s_p
                    s_back[i] = s_spread[i] * c_p - c_spread[i] * s_p
            for j in range(splits):
                # subset j: trajectories whose heading at t_p lies in [sa, sb]
                sa = t_lo_p + j * width_p
                sb = t_lo_p + (j + 1) * width_p if j < splits - 1 else t_hi_p
                phi = 0.5 * (sa + sb) if heading_frame else 0.0
                c1 = np.cos(phi)
                s1 = np.sin(phi)
                ra = sa - phi
                rb = sb - phi
                c_ra = np.cos(ra)
                s_ra = np.sin(ra)
                c_rb = np.cos(rb)
                s_rb = np.sin(rb)
                # initial position box projected on e1 = (c1, s1) and e2 = (-s1, c1)
                p1 = c1 * px + s1 * py
                u1 = unc[0] * abs(c1) + unc[1] * abs(s1)
                p2 = -s1 * px + c1 * py
                u2 = unc[0] * abs(s1) + unc[1] * abs(c1)
                lo1, hi1, lo2, hi2 = p1 - u1, p1 + u1, p2 - u2, p2 + u2
                # per sub-step velocity-component ranges (and footprint extents inside step k):
                # independent across sub-steps, so computed in branch-free loops, then summed
                for i in range(1, first):
                    r1lo[i], r1hi[i], r2lo[i], r2hi[i], _, _ = _substep_bounds(
                        f_lo[i], f_hi[i], cf_lo[i], sf_lo[i], cf_hi[i], sf_hi[i],
                        back[i], c_back[i], s_back[i], v_lo[i], v_hi[i],
                        phi, c1, s1, ra, rb, c_ra, s_ra, c_rb, s_rb,
                        fa, fb, r_fp, beta, False,
                    )  # fmt: skip
                for i in range(first, jk + 1):
                    r1lo[i], r1hi[i], r2lo[i], r2hi[i], e1s[i], e2s[i] = _substep_bounds(
                        f_lo[i], f_hi[i], cf_lo[i], sf_lo[i], cf_hi[i], sf_hi[i],
                        back[i], c_back[i], s_back[i], v_lo[i], v_hi[i],
                        phi, c1, s1, ra, rb, c_ra, s_ra, c_rb, s_rb,
                        fa, fb, r_fp, beta, True,
                    )  # fmt: skip
                for i in range(1, first):
                    lo1 = lo1 + r1lo[i] * h
                    hi1 = hi1 + r1hi[i] * h
                    lo2 = lo2 + r2lo[i] * h
                    hi2 = hi2 + r2hi[i] * h
                back_lo = np.inf
                front = -np.inf
                right = np.inf
                left = -np.inf
                for i in range(first, jk + 1):
                    n1lo = lo1 + r1lo[i] * h
                    n1hi = hi1 + r1hi[i] * h
                    n2lo = lo2 + r2lo[i] * h
                    n2hi = hi2 + r2hi[i] * h
                    # centre bounds are affine in time inside a sub-step: extremes at its ends
                    back_lo = min(back_lo, min(lo1, n1lo) - e1s[i])
                    front = max(front, max(hi1, n1hi) + e1s[i])
                    right = min(right, min(lo2, n2lo) - e2s[i])
                    left = max(left, max(hi2, n2hi) + e2s[i])
                    lo1, hi1, lo2, hi2 = n1lo, n1hi, n2lo, n2hi
                # CCW: (back, right), (front, right), (front, left), (back, left) in (e1, e2)
                for q in range(4):
                    u = back_lo if q == 0 or q == 3 else front
                    w = right if q < 2 else left
                    out[k - 1, o, j, q, 0] = c1 * u - s1 * w
                    out[k - 1, o, j, q, 1] = s1 * u + c1 * w


def reachable_polygons(
    states: ArrayLike,
    lengths: ArrayLike,
    widths: ArrayLike,
    n_steps: int,
    dt: float,
    config: PredictionConfig,
    omega: ArrayLike | None = None,
    heading: tuple[ArrayLike, ArrayLike] | None = None,
) -> tuple[FloatArray, IntArray]:
    """Sound occupancy of the obstacle model as ``m = config.splits`` rectangles per step.

    The trajectories of one obstacle are partitioned, separately for every step ``k``, by their
    heading at the partition time ``t_p``, the sub-step boundary at the middle of
    ``[t_{k-1}, t_k]`` (``tau_{jp}``, ``jp = (k-1) S + ceil(S/2)``, ``S`` =
    :attr:`~PredictionConfig.substeps`): the reachable heading interval
    ``Th(t_p) = [theta0_lo - Omega(t_p), theta0_hi + Omega(t_p)]`` is cut into ``m`` equal
    sub-intervals ``[a_j, b_j]``. For the trajectories of subset ``j`` the heading at any time
    ``s`` is known both forward, ``theta(s) in Th(s)``, and from ``t_p``,
    ``|theta(s) - theta(t_p)| <= |int_s^{t_p} omega_bound|``, so over the sub-step
    ``[tau_{i-1}, tau_i]``

    .. math::

        \\theta \\in [\\max(\\theta^-(\\tau_i), a_j - B_i),\\;
                      \\min(\\theta^+(\\tau_i), b_j + B_i)],
        \\quad B_i = \\begin{cases} \\Omega(t_p) - \\Omega(\\tau_{i-1}) & \\tau_i \\le t_p \\\\
                                   \\Omega(\\tau_i) - \\Omega(t_p) & \\text{otherwise} \\end{cases}

    (``Omega`` the right-endpoint sum of the yaw-rate bound, an upper bound of its integral over
    any union of sub-steps since the bound does not decrease with time). Partitioning at the
    middle of the step rather than at its end halves the heading slack ``B`` over the step's own
    interval, which is where the rectangle is measured. The centre is then bounded exactly as in
    :func:`reachable_boxes`, but in the subset's frame (axes ``e1 = (cos phi, sin phi)``,
    ``e2 = (-sin phi, cos phi)``, ``phi = (a_j + b_j) / 2`` for ``frame="heading"``, 0 for
    ``"axis"``): the velocity components ``v cos(theta - phi)``, ``v sin(theta - phi)`` by exact
    interval extremes over the speed interval ``V(tau_i)`` and the heading window, the initial
    position box by its projection, the footprint by its exact half-extents along ``e1`` and
    ``e2`` over the heading window (``L/2 |cos alpha| + W/2 |sin alpha|`` and
    ``L/2 |sin alpha| + W/2 |cos alpha|``, ``alpha = theta - phi``). Rectangle ``j`` therefore
    contains the **whole footprint** of every trajectory of subset ``j`` at every time of
    ``[t_{k-1}, t_k]``, and every trajectory belongs to some subset: the union of the ``m``
    rectangles is sound, and each trajectory lies in one of them over the whole step interval
    (checkable by its corners, by convexity). ``splits=1, frame="axis"`` reproduces
    :func:`reachable_boxes` (to rounding).

    Parameters
    ----------
    states : ndarray, shape (n, 4)
        Perceived ``[p_x, p_y, v, theta]`` (m, m, m/s, rad).
    lengths, widths : ndarray, shape (n,)
        Footprint sizes, m (scalars broadcast).
    n_steps : int
        Number of steps ``K``; step ``k`` covers ``[(k-1) dt, k dt]``.
    dt : float
        Step length, s.
    config : PredictionConfig
        Obstacle model, uncertainty, :attr:`~PredictionConfig.splits`,
        :attr:`~PredictionConfig.frame` and :attr:`~PredictionConfig.substeps`.
    omega : array_like, shape (n,), optional
        Per-obstacle yaw-rate bounds, rad/s (default ``config.omega_max`` for all; see
        :func:`lane_yaw_rate_bounds`).
    heading : tuple of two array_like, shape (n,), optional
        Per-obstacle initial heading intervals ``(lo, hi)``, rad (default ``theta -+
        state_uncertainty[3]``; see :func:`lane_heading_bounds`).

    Returns
    -------
    polygons : ndarray, shape (K, n * m, 4, 2)
        CCW rectangles, m; polygon ``i * m + j`` is subset ``j`` of obstacle ``i`` (heading at
        ``t_p`` in the ``j``-th sub-interval of the reachable range, ascending). Vertex order in
        the subset frame: back-right, front-right, front-left, back-left.
    owner : ndarray of int64, shape (n * m,)
        Obstacle index of each polygon (``repeat(arange(n), m)``).
    """
    states = np.ascontiguousarray(np.asarray(states, dtype=float).reshape(-1, 4))
    n = states.shape[0]
    m = config.splits
    out = np.zeros((n_steps, n, m, 4, 2))
    w = np.full(n, float(config.omega_max))
    if omega is not None:
        w = np.ascontiguousarray(np.broadcast_to(np.asarray(omega, dtype=float), (n,)))
        if not np.all(np.isfinite(w)) or np.any(w < 0.0):
            raise ValueError(f"omega must be finite yaw-rate bounds >= 0, got {omega!r}")
    if heading is None:
        th_lo = states[:, 3] - config.state_uncertainty[3]
        th_hi = states[:, 3] + config.state_uncertainty[3]
    else:
        th_lo = np.ascontiguousarray(np.broadcast_to(np.asarray(heading[0], dtype=float), (n,)))
        th_hi = np.ascontiguousarray(np.broadcast_to(np.asarray(heading[1], dtype=float), (n,)))
        if not (np.all(np.isfinite(th_lo)) and np.all(np.isfinite(th_hi))) or np.any(th_lo > th_hi):
            raise ValueError(f"heading must be finite intervals with lo <= hi, got {heading!r}")
    if n > 0 and n_steps > 0:
        split_polygons_kernel(
            states,
            np.ascontiguousarray(np.broadcast_to(np.asarray(lengths, dtype=float), (n,))),
            np.ascontiguousarray(np.broadcast_to(np.asarray(widths, dtype=float), (n,))),
            int(n_steps),
            float(dt),
            config.substeps,
            m,
            config.frame == "heading",
            np.asarray(config.state_uncertainty, dtype=float),
            np.ascontiguousarray(th_lo),
            np.ascontiguousarray(th_hi),
            float(config.v_max),
            float(config.a_min),
            float(config.a_max),
            w,
            float(config.a_lat_max),
            out,
        )
    owner = np.repeat(np.arange(n, dtype=np.int64), m)
    return out.reshape(n_steps, n * m, 4, 2), owner
