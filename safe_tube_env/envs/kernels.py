"""Compiled kernels of the environment's hot path (numba): contacts, Frenet terms, observation.

One env step needs, for the *true* ego footprint, the exact distance to every other car and the
off-road test of its corners, and, for the reward and the observation, Frenet coordinates of the
true and the perceived ego on the reference line. Done with the vectorized numpy helpers this is a
few dozen small array operations (tens of microseconds of interpreter overhead); these kernels do
the same arithmetic in one call each:

* :func:`frenet_project` and :func:`reference_heading` reproduce
  :meth:`ReferenceLine.to_frenet` and :meth:`ReferenceLine.evaluate` on the line's internal
  segment chain (``tests/test_env.py`` checks them against the numpy methods);
* :func:`ego_contacts` builds the ego footprint like :func:`rectangle_corners` and measures it
  with the exact SAT/vertex-edge distance of :func:`polygon_distance_one_to_many`;
* :func:`car_features` fills the per-car block of the observation.
"""

from __future__ import annotations

import math

import numba as nb
import numpy as np
from numpy.typing import NDArray

from safe_tube_env.dynamics import sinc_scalar
from safe_tube_env.geometry.shapes import distance_one_to_many
from safe_tube_env.road.reference_line import ReferenceLine

FloatArray = NDArray[np.float64]

__all__ = [
    "car_features",
    "ego_contacts",
    "frenet_project",
    "reference_arrays",
    "reference_heading",
]


def reference_arrays(ref: ReferenceLine) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
    """The segment chain of ``ref`` (straight extensions included) as contiguous arrays.

    Returns
    -------
    pose0 : ndarray, shape (m, 3)
        Start pose ``[x, y, theta]`` of every segment (m, m, rad).
    kappa : ndarray, shape (m,)
        Curvatures, 1/m.
    length : ndarray, shape (m,)
        Segment lengths, m.
    s0 : ndarray, shape (m,)
        Arc length at each segment start, m.
    """
    return (
        np.ascontiguousarray(ref.segment_poses, dtype=np.float64),
        np.ascontiguousarray(ref.segment_curvatures, dtype=np.float64),
        np.ascontiguousarray(ref.segment_lengths, dtype=np.float64),
        np.ascontiguousarray(ref.segment_starts, dtype=np.float64),
    )


@nb.njit(cache=True)
def frenet_project(
    pose0: FloatArray, kappa: FloatArray, length: FloatArray, s0: FloatArray, x: float, y: float
) -> tuple[float, float]:
    """Frenet ``(s, d)`` of the point ``(x, y)`` (m): :meth:`ReferenceLine.to_frenet`.

    The closest point over all segments (the first and last are unbounded straight tangents).
    """
    m = kappa.shape[0]
    best = math.inf
    s_out = 0.0
    d_out = 0.0
    for i in range(m):
        x0, y0, th0 = pose0[i, 0], pose0[i, 1], pose0[i, 2]
        k = kappa[i]
        c0, sn0 = math.cos(th0), math.sin(th0)
        if k == 0.0:
            sig = (x - x0) * c0 + (y - y0) * sn0
            d = -(x - x0) * sn0 + (y - y0) * c0
        else:
            ux0, uy0 = sn0 / k, -c0 / k
            ux, uy = x - (x0 - ux0), y - (y0 - uy0)
            ang = math.atan2(ux0 * uy - uy0 * ux, ux0 * ux + uy0 * uy)
            sig = ang / k
            d = 1.0 / k - math.copysign(1.0, k) * math.hypot(ux, uy)
        lo = -math.inf if i == 0 else 0.0
        hi = math.inf if i == m - 1 else length[i]
        sig_c = min(max(sig, lo), hi)
        sq = min(max(sig_c, -1e9), 1e9)
        half = 0.5 * k * sq
        r = sq * sinc_scalar(half)
        qx = x0 + r * math.cos(th0 + half)
        qy = y0 + r * math.sin(th0 + half)
        dist2 = (x - qx) ** 2 + (y - qy) ** 2
        if dist2 < best:
            best = dist2
            s_out = s0[i] + sig_c
            d_out = d
    return s_out, d_out


@nb.njit(cache=True)
def reference_heading(
    pose0: FloatArray, kappa: FloatArray, s0: FloatArray, s: float
) -> tuple[float, float]:
    """Heading (rad, unwrapped) and curvature (1/m) of the line at arc length ``s``."""
    i = int(np.searchsorted(s0, s, side="right")) - 1
    i = min(max(i, 0), s0.shape[0] - 1)
    return pose0[i, 2] + kappa[i] * (s - s0[i]), kappa[i]


@nb.njit(cache=True)
def ego_contacts(
    x: FloatArray,
    x_perc: FloatArray,
    ego_length: float,
    ego_width: float,
    states: FloatArray,
    sizes: FloatArray,
    pose0: FloatArray,
    kappa: FloatArray,
    length: FloatArray,
    s0: FloatArray,
    d_min: float,
    d_max: float,
) -> FloatArray:
    """Contacts of the true ego footprint and the Frenet terms of the step.

    Parameters
    ----------
    x, x_perc : ndarray, shape (4,)
        True and perceived ego states ``[p_x, p_y, v, theta]``.
    ego_length, ego_width : float
        Ego footprint, m.
    states : ndarray, shape (n, 4)
        True states of the other cars.
    sizes : ndarray, shape (n, 2)
        Their ``[length, width]``, m.
    pose0, kappa, length, s0 : ndarray
        The reference line (:func:`reference_arrays`).
    d_min, d_max : float
        Drivable band, Frenet offsets, m.

    Returns
    -------
    ndarray, shape (10,)
        ``collision`` (1/0), ``min_gap`` (m, inf without cars), ``offroad`` (1/0: a corner of the
        true footprint outside the band), true ``s``, ``d``, ``theta_ref(s)``, perceived ``d``,
        ``theta_ref``, ``kappa(s)`` and ``kappa(s + 20 m)``.
    """
    out = np.empty(10)
    c, sn = math.cos(x[3]), math.sin(x[3])
    hl, hw = 0.5 * ego_length, 0.5 * ego_width
    ego = np.empty((4, 2))
    sl = (1.0, 1.0, -1.0, -1.0)
    sw = (-1.0, 1.0, 1.0, -1.0)
    for j in range(4):
        ego[j, 0] = x[0] + (hl * sl[j] * c - hw * sw[j] * sn)
        ego[j, 1] = x[1] + (hl * sl[j] * sn + hw * sw[j] * c)
    n = states.shape[0]
    if n > 0:
        cars = np.empty((n, 4, 2))
        for i in range(n):
            ci, si = math.cos(states[i, 3]), math.sin(states[i, 3])
            hli, hwi = 0.5 * sizes[i, 0], 0.5 * sizes[i, 1]
            for j in range(4):
                cars[i, j, 0] = states[i, 0] + (hli * sl[j] * ci - hwi * sw[j] * si)
                cars[i, j, 1] = states[i, 1] + (hli * sl[j] * si + hwi * sw[j] * ci)
        gaps = distance_one_to_many(ego, cars)
        out[0] = 1.0 if np.any(gaps <= 0.0) else 0.0
        out[1] = gaps.min()
    else:
        out[0] = 0.0
        out[1] = math.inf
    offroad = 0.0
    for j in range(4):
        _, d = frenet_project(pose0, kappa, length, s0, ego[j, 0], ego[j, 1])
        if d < d_min or d > d_max:
            offroad = 1.0
    out[2] = offroad
    s, d = frenet_project(pose0, kappa, length, s0, x[0], x[1])
    sp, dp = frenet_project(pose0, kappa, length, s0, x_perc[0], x_perc[1])
    out[3] = s
    out[4] = d
    out[5] = reference_heading(pose0, kappa, s0, s)[0]
    out[6] = dp
    th_p, k_p = reference_heading(pose0, kappa, s0, sp)
    out[7] = th_p
    out[8] = k_p
    out[9] = reference_heading(pose0, kappa, s0, sp + 20.0)[1]
    return out


@nb.njit(cache=True)
def car_features(ego: FloatArray, cars: FloatArray, k_max: int) -> FloatArray:
    """Observation block of the ``k_max`` nearest perceived cars, nearest first.

    Parameters
    ----------
    ego : ndarray, shape (4,)
        Perceived ego state.
    cars : ndarray, shape (m, 4)
        Perceived states of the cars in sensor range.
    k_max : int
        Number of slots.

    Returns
    -------
    ndarray, shape (k_max, 7)
        Per slot: present (1, padding 0), relative position forward and left in the ego frame
        ``/ 50 m``, relative velocity forward and left ``/ 20 m/s``, cos and sin of the relative
        heading (see the table in :mod:`safe_tube_env.envs.safe_tube_env`).
    """
    out = np.zeros((k_max, 7))
    m = cars.shape[0]
    if m == 0 or k_max == 0:
        return out
    dist = np.empty(m)
    for i in range(m):
        dist[i] = math.hypot(cars[i, 0] - ego[0], cars[i, 1] - ego[1])
    order = np.argsort(dist, kind="mergesort")
    c, sn = math.cos(ego[3]), math.sin(ego[3])
    v = ego[2]
    for j in range(min(k_max, m)):
        i = order[j]
        rx, ry = cars[i, 0] - ego[0], cars[i, 1] - ego[1]
        dvx = cars[i, 2] * math.cos(cars[i, 3]) - v * c
        dvy = cars[i, 2] * math.sin(cars[i, 3]) - v * sn
        out[j, 0] = 1.0
        out[j, 1] = (c * rx + sn * ry) / 50.0
        out[j, 2] = (-sn * rx + c * ry) / 50.0
        out[j, 3] = (c * dvx + sn * dvy) / 20.0
        out[j, 4] = (-sn * dvx + c * dvy) / 20.0
        out[j, 5] = math.cos(cars[i, 3] - ego[3])
        out[j, 6] = math.sin(cars[i, 3] - ego[3])
    return out
