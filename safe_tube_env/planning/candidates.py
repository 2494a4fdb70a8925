"""Candidate trajectories of the Frenet planner: the sampled targets, the lateral quintic
and longitudinal quartic profiles (compiled), the fused Frenet-to-Cartesian conversion with the
kinematic and road checks, and the ranking by cost.
"""

from __future__ import annotations

import numba
import numpy as np
from numpy.typing import NDArray

from safe_tube_env.planning.planner_config import (
    ACCELERATION,
    COLLISION,
    CURVATURE,
    OFF_ROAD,
    OK,
    SPEED,
    TOL,
    V_EPS,
    PlannerConfig,
)
from safe_tube_env.road.reference_line import Road

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]
IntArray = NDArray[np.int8]

__all__ = [
    "candidate_profiles",
    "cartesian_rows",
    "check_arrays",
    "evaluate_candidates",
    "linspace",
    "rank_candidates",
    "unique_sorted",
    "unique_sorted_list",
]


# ------------------------------------------------------------------------------- helper functions
def unique_sorted(values: FloatArray, tol: float) -> FloatArray:
    """Sorted values, each more than ``tol`` above the previous one kept.

    Parameters
    ----------
    values : ndarray, shape (n,)
    tol : float
        Smallest gap between kept values (same unit as ``values``).

    Returns
    -------
    ndarray, shape (k,)
    """
    v = np.sort(np.asarray(values, dtype=float))
    if v.size == 0:
        return v
    keep = np.concatenate(([True], np.diff(v) > tol))
    return v[keep]


def linspace(lo: float, hi: float, n: int) -> list[float]:
    """``np.linspace(lo, hi, n)`` (the same values) as a list of floats."""
    if n == 1:
        return [lo]
    step = (hi - lo) / (n - 1)
    if step == 0.0:
        return [lo + 0.0 * i for i in range(n)]
    out = [i * step + lo for i in range(n - 1)]
    out.append(hi)
    return out


def unique_sorted_list(values: list[float], tol: float) -> FloatArray:
    """:func:`unique_sorted` of a short list of floats."""
    v = sorted(values)
    out = v[:1]
    for i in range(1, len(v)):
        if v[i] - v[i - 1] > tol:
            out.append(v[i])
    return np.array(out, dtype=np.float64)


def check_arrays(
    cfg: PlannerConfig,
    road: Road,
    half_length: float,
    half_width: float,
    s_dot: FloatArray,
    d: FloatArray,
    v: FloatArray,
    a: FloatArray,
    kappa: FloatArray,
    dtheta: FloatArray,
    check_acceleration: bool = True,
) -> IntArray:
    """Kinematic and road rejection codes of trajectories (..., N + 1), ignoring ``t_0``."""
    sl = (..., slice(1, None))
    bad_speed = np.any((s_dot[sl] < -TOL) | (v[sl] > cfg.v_max + TOL), axis=-1)
    bad_acc = np.any((a[sl] < cfg.a_min - TOL) | (a[sl] > cfg.a_max + TOL), axis=-1)
    bad_acc &= check_acceleration
    bad_kappa = np.any(
        (np.abs(kappa[sl]) > cfg.kappa_max + TOL) & (v[sl] >= cfg.curvature_min_speed), axis=-1
    )
    ext = half_length * np.abs(np.sin(dtheta[sl])) + half_width * np.abs(np.cos(dtheta[sl]))
    lo = road.d_min + cfg.road_margin
    hi = road.d_max - cfg.road_margin
    off = np.any((d[sl] - ext < lo - TOL) | (d[sl] + ext > hi + TOL), axis=-1)
    reason = np.full(bad_speed.shape, OK, dtype=np.int8)
    for code, bad in ((OFF_ROAD, off), (CURVATURE, bad_kappa), (ACCELERATION, bad_acc)):
        reason[bad] = code
    reason[bad_speed] = SPEED
    return reason


@numba.njit(cache=True, nogil=True)
def evaluate_candidates(
    rx: FloatArray,
    ry: FloatArray,
    rth: FloatArray,
    rk: FloatArray,
    s_dot: FloatArray,
    s_ddot: FloatArray,
    d: FloatArray,
    d_dot: FloatArray,
    d_ddot: FloatArray,
    limits: FloatArray,
    half_length: float,
    half_width: float,
) -> tuple[FloatArray, FloatArray, FloatArray, IntArray]:
    """Fused Frenet -> Cartesian conversion and kinematic/road checks of all candidates.

    Same formulas as :func:`safe_tube_env.planning.frenet.frenet_to_cartesian_arrays` and the
    same checks, in the same priority, as :func:`check_arrays` (which the tests compare with).

    Parameters
    ----------
    rx, ry, rth, rk, s_dot, s_ddot : ndarray, shape (n_T, n_V, N + 1)
        Reference pose at ``s(t)`` and the longitudinal profiles.
    d, d_dot, d_ddot : ndarray, shape (n_T, n_D, N + 1)
        Lateral profiles.
    limits : ndarray, shape (8,)
        ``v_max, a_min, a_max, kappa_max, curvature_min_speed, d_lo, d_hi, tol``.
    half_length, half_width : float
        Half ego size, m.

    Returns
    -------
    x, y, theta : ndarray, shape (n_T * n_D * n_V, N + 1)
        Candidate poses (order ``T``, then ``d_T``, then ``v_T``).
    reason : ndarray of int8, shape (n_T * n_D * n_V,)
    """
    n_T, n_V, n_t = s_dot.shape
    n_D = d.shape[1]
    n_c = n_T * n_D * n_V
    v_max, a_min, a_max, k_max, k_speed, d_lo, d_hi, tol = (
        limits[0],
        limits[1],
        limits[2],
        limits[3],
        limits[4],
        limits[5],
        limits[6],
        limits[7],
    )
    x = np.empty((n_c, n_t))
    y = np.empty((n_c, n_t))
    theta = np.empty((n_c, n_t))
    reason = np.zeros(n_c, dtype=np.int8)
    # the reference's sine and cosine are shared by the n_D lateral profiles
    sin_r = np.sin(rth)
    cos_r = np.cos(rth)
    i = 0
    for it in range(n_T):
        for idd in range(n_D):
            for iv in range(n_V):
                code = OK  # the highest-priority failure so far; lower ones are not evaluated
                for k in range(n_t):
                    sr = sin_r[it, iv, k]
                    cr = cos_r[it, iv, k]
                    dd = d[it, idd, k]
                    x[i, k] = rx[it, iv, k] - dd * sr
                    y[i, k] = ry[it, iv, k] + dd * cr
                    kr = rk[it, iv, k]
                    sd = s_dot[it, iv, k]
                    one_kd = 1.0 - kr * dd
                    A = sd * one_kd
                    B = d_dot[it, idd, k]
                    dth = np.arctan2(B, A)
                    theta[i, k] = rth[it, iv, k] + dth
                    if k == 0 or code == SPEED:
                        continue
                    v = np.sqrt(A * A + B * B)
                    if sd < -tol or v > v_max + tol:
                        code = SPEED
                        continue
                    if code == ACCELERATION:
                        continue
                    ks = kr * sd
                    Pt = s_ddot[it, iv, k] * one_kd - 2.0 * ks * B
                    Pn = d_ddot[it, idd, k] + A * ks
                    if v > 1e-9:
                        a = (A * Pt + B * Pn) / v
                    else:
                        a = Pt
                    if a < a_min - tol or a > a_max + tol:
                        code = ACCELERATION
                        continue
                    if code == CURVATURE:
                        continue
                    if v >= k_speed and v > 1e-9:
                        kap = (A * Pn - B * Pt) / (v * v * v)
                        if abs(kap) > k_max + tol:
                            code = CURVATURE
                            continue
                    if code == OFF_ROAD:
                        continue
                    # |sin(dth)| = |B| / v, |cos(dth)| = |A| / v (dth = 0 for a standing car)
                    if v > 0.0:
                        ext = (half_length * abs(B) + half_width * abs(A)) / v
                    else:
                        ext = half_width
                    if dd - ext < d_lo - tol or dd + ext > d_hi + tol:
                        code = OFF_ROAD
                reason[i] = code
                i += 1
    return x, y, theta, reason


@numba.njit(cache=True, nogil=True)
def candidate_profiles(
    s0: float,
    s_dot0: float,
    s_ddot0: float,
    d0: float,
    d_dot0: float,
    d_ddot0: float,
    T: FloatArray,
    d_t: FloatArray,
    v_t: FloatArray,
    lat_basis: FloatArray,
    lon_basis: FloatArray,
    rest: FloatArray,
    lanes: FloatArray,
    weights: FloatArray,
) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
    """Lateral/longitudinal profiles and their Werling costs of all candidates, fused.

    The same formulas as :func:`~safe_tube_env.planning.polynomials.quintic_coefficients`,
    :func:`~safe_tube_env.planning.polynomials.quartic_coefficients` and
    :func:`~safe_tube_env.planning.polynomials.jerk_cost`, evaluated with the power bases.

    Parameters
    ----------
    s0, s_dot0, s_ddot0, d0, d_dot0, d_ddot0 : float
        Current Frenet state, m, m/s, m/s².
    T : ndarray, shape (n_T,)
        Terminal times, s.
    d_t, v_t : ndarray, shape (n_D,), (n_V,)
        Lateral targets (m) and target speeds (m/s).
    lat_basis : ndarray, shape (3, n_T, N + 1, 6)
        Quintic power bases (derivatives 0, 1, 2) at ``tau = min(t, T)``.
    lon_basis : ndarray, shape (3, n_T, N + 1, 5)
        Quartic power bases.
    rest : ndarray, shape (n_T, N + 1)
        ``t - tau``, s (constant speed after ``T``).
    lanes : ndarray, shape (n_lanes,)
        Lane centre offsets, m.
    weights : ndarray, shape (7,)
        ``k_j, k_t, k_d, k_lane, k_v, d_ref, v_ref``.

    Returns
    -------
    lat : ndarray, shape (3, n_T, n_D, N + 1)
        ``d, d_dot, d_ddot``.
    lon : ndarray, shape (3, n_T, n_V, N + 1)
        ``s, s_dot, s_ddot``.
    c_lat : ndarray, shape (n_T, n_D)
    c_lon : ndarray, shape (n_T, n_V)
    """
    k_j, k_t, k_d, k_lane, k_v, d_ref, v_ref = (
        weights[0],
        weights[1],
        weights[2],
        weights[3],
        weights[4],
        weights[5],
        weights[6],
    )
    n_T = T.shape[0]
    n_D = d_t.shape[0]
    n_V = v_t.shape[0]
    n_t = rest.shape[1]
    lat = np.empty((3, n_T, n_D, n_t))
    lon = np.empty((3, n_T, n_V, n_t))
    c_lat = np.empty((n_T, n_D))
    c_lon = np.empty((n_T, n_V))
    cq = np.empty(6)
    for it in range(n_T):
        tt = T[it]
        T2 = tt * tt
        T3 = tt * tt * tt
        Tp3 = tt**3.0
        Tp4 = tt**4.0
        Tp5 = tt**5.0
        # lateral quintics to (d_T, 0, 0)
        for j in range(n_D):
            r0 = d_t[j] - (d0 + d_dot0 * tt + 0.5 * d_ddot0 * T2)
            r1 = 0.0 - (d_dot0 + d_ddot0 * tt)
            r2 = 0.0 - d_ddot0
            cq[0] = d0
            cq[1] = d_dot0
            cq[2] = 0.5 * d_ddot0
            cq[3] = (10.0 * r0 - 4.0 * r1 * tt + 0.5 * r2 * T2) / T3
            cq[4] = (-15.0 * r0 + 7.0 * r1 * tt - r2 * T2) / (T3 * tt)
            cq[5] = (6.0 * r0 - 3.0 * r1 * tt + 0.5 * r2 * T2) / (T3 * T2)
            for r in range(3):
                for k in range(n_t):
                    even = 0.0  # two partial sums, as numpy's einsum (same rounding)
                    odd = 0.0
                    for c in range(0, 6, 2):
                        even += lat_basis[r, it, k, c] * cq[c]
                    for c in range(1, 6, 2):
                        odd += lat_basis[r, it, k, c] * cq[c]
                    lat[r, it, j, k] = even + odd
            a = 6.0 * cq[3]
            b = 24.0 * cq[4]
            g = 60.0 * cq[5]
            jerk = (
                a * a * tt
                + a * b * T2
                + (b * b + 2.0 * a * g) * Tp3 / 3.0
                + 0.5 * b * g * Tp4
                + g * g * Tp5 / 5.0
            )
            lane2 = np.inf
            for lane in lanes:
                lane2 = min(lane2, (d_t[j] - lane) ** 2)
            c_lat[it, j] = k_j * jerk + k_t * tt + k_d * (d_t[j] - d_ref) ** 2 + k_lane * lane2
        # longitudinal quartics to (v_T, 0), free end position
        for j in range(n_V):
            r1 = v_t[j] - (s_dot0 + s_ddot0 * tt)
            r2 = 0.0 - s_ddot0
            cq[0] = s0
            cq[1] = s_dot0
            cq[2] = 0.5 * s_ddot0
            cq[3] = (3.0 * r1 - r2 * tt) / (3.0 * tt * tt)
            cq[4] = (-2.0 * r1 + r2 * tt) / (4.0 * tt * tt * tt)
            for r in range(3):
                for k in range(n_t):
                    even = 0.0  # two partial sums, as numpy's einsum (same rounding)
                    odd = 0.0
                    for c in range(0, 5, 2):
                        even += lon_basis[r, it, k, c] * cq[c]
                    for c in range(1, 5, 2):
                        odd += lon_basis[r, it, k, c] * cq[c]
                    lon[r, it, j, k] = even + odd
            for k in range(n_t):
                lon[0, it, j, k] += v_t[j] * rest[it, k]
            a = 6.0 * cq[3]
            b = 24.0 * cq[4]
            g = 0.0
            jerk = (
                a * a * tt
                + a * b * T2
                + (b * b + 2.0 * a * g) * Tp3 / 3.0
                + 0.5 * b * g * Tp4
                + g * g * Tp5 / 5.0
            )
            c_lon[it, j] = k_j * jerk + k_t * tt + k_v * (v_ref - v_t[j]) ** 2
    return lat, lon, c_lat, c_lon


@numba.njit(cache=True, nogil=True)
def rank_candidates(
    reason: IntArray,
    collide: BoolArray,
    s_obs: FloatArray,
    c_lat: FloatArray,
    c_lon: FloatArray,
    factors: FloatArray,
    T: FloatArray,
    d_t: FloatArray,
    v_t: FloatArray,
) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray, int]:
    """Total costs, the candidate grid and the cheapest feasible candidate.

    Marks the colliding candidates in ``reason`` (in place, code ``COLLISION``).

    Parameters
    ----------
    reason : ndarray of int8, shape (n,)
        Kinematic/road rejection codes; updated in place.
    collide : ndarray of bool, shape (n,)
    s_obs : ndarray, shape (n,)
        Obstacle cost terms.
    c_lat, c_lon : ndarray, shape (n_T, n_D), (n_T, n_V)
        Lateral and longitudinal costs.
    factors : ndarray, shape (3,)
        ``k_lat, k_lon, k_obs``.
    T, d_t, v_t : ndarray, shape (n_T,), (n_D,), (n_V,)
        Sampling parameters.

    Returns
    -------
    cost : ndarray, shape (n,)
        Total cost, ``inf`` where rejected.
    grid_T, grid_d, grid_v : ndarray, shape (n,)
        Sampling parameters per candidate.
    best : int
        Index of the cheapest feasible candidate (the first of equal ones), ``-1`` if none.
    """
    k_lat, k_lon, k_obs = factors[0], factors[1], factors[2]
    n_T, n_D, n_V = T.shape[0], d_t.shape[0], v_t.shape[0]
    n = n_T * n_D * n_V
    cost = np.empty(n)
    grid_T = np.empty(n)
    grid_d = np.empty(n)
    grid_v = np.empty(n)
    best = -1
    best_cost = np.inf
    i = 0
    for it in range(n_T):
        for j in range(n_D):
            for iv in range(n_V):
                grid_T[i] = T[it]
                grid_d[i] = d_t[j]
                grid_v[i] = v_t[iv]
                if collide[i]:
                    reason[i] = COLLISION
                if reason[i] == OK:
                    c = k_lat * c_lat[it, j] + k_lon * c_lon[it, iv] + k_obs * s_obs[i]
                    cost[i] = c
                    if best < 0 or c < best_cost:
                        best = i
                        best_cost = c
                else:
                    cost[i] = np.inf
                i += 1
    return cost, grid_T, grid_d, grid_v, best


@numba.njit(cache=True, nogil=True)
def cartesian_rows(
    out: FloatArray,
    rx: FloatArray,
    ry: FloatArray,
    rth: FloatArray,
    rk: FloatArray,
    s_dot: FloatArray,
    s_ddot: FloatArray,
    d: FloatArray,
    d_dot: FloatArray,
    d_ddot: FloatArray,
) -> None:
    """:func:`~safe_tube_env.planning.frenet.frenet_to_cartesian_arrays` of one trajectory.

    Writes ``x, y, v, theta, kappa, a`` to the rows 1..6 of ``out`` (shape (13, N + 1), the row
    order of :data:`_PLAN_ROWS`); the inputs have shape (N + 1,).
    """
    for k in range(rx.shape[0]):
        sin_r = np.sin(rth[k])
        cos_r = np.cos(rth[k])
        dd = d[k]
        one_kd = 1.0 - rk[k] * dd
        A = s_dot[k] * one_kd
        B = d_dot[k]
        ks = rk[k] * s_dot[k]
        P_t = s_ddot[k] * one_kd - 2.0 * ks * B
        P_n = d_ddot[k] + A * ks
        v = np.hypot(A, B)
        out[1, k] = rx[k] - dd * sin_r
        out[2, k] = ry[k] + dd * cos_r
        out[3, k] = v
        out[4, k] = rth[k] + np.arctan2(B, A)
        if v > V_EPS:
            out[5, k] = (A * P_n - B * P_t) / v**3.0
            out[6, k] = (A * P_t + B * P_n) / v
        else:
            out[5, k] = 0.0
            out[6, k] = P_t
