"""Particles: the long-term stage's nominal particle per obstacle (along its lane or at
constant velocity, footprint swept over each step; compiled) and trajectories sampled from the
short-term obstacle model (for the soundness checks).
"""

from __future__ import annotations

import numba as nb
import numpy as np
from numpy.typing import NDArray

from safe_tube_env.prediction.config import PredictionConfig
from safe_tube_env.road.reference_line import evaluate_point, project_point

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]

__all__ = ["particle_kernel", "sample_obstacle_model"]


# ------------------------------------------------------------------------------- long-term stage
@nb.njit(cache=True, nogil=True)
def particle_kernel(
    states: FloatArray,
    lengths: FloatArray,
    widths: FloatArray,
    times: FloatArray,
    lane_first: IntArray,
    lane_count: IntArray,
    tables: FloatArray,
    splits: int,
    out: FloatArray,
) -> None:
    """Fill ``out`` (T - 1, n, splits, 4, 2) with the swept particle footprints.

    Obstacle ``o`` follows the lane whose ``ReferenceLine.segment_table`` is rows
    ``lane_first[o] .. + lane_count[o]`` of ``tables`` (the lanes' tables stacked;
    ``lane_count[o] = 0``: constant velocity) over ``times`` (T,), projected and evaluated by the
    reference line's own kernels (``to_frenet``, ``evaluate``, ``frenet_to_cartesian``).
    Step ``k`` is the rectangle of :func:`_swept_rectangles` between the centres at
    ``times[k - 1]`` and ``times[k]``, written on all ``splits`` slots.
    """
    n = states.shape[0]
    n_t = times.shape[0]
    px_t = np.empty(n_t)
    py_t = np.empty(n_t)
    hd_t = np.empty(n_t)
    for o in range(n):
        px, py, th = states[o, 0], states[o, 1], states[o, 3]
        v = max(states[o, 2], 0.0)
        first = lane_first[o]
        count = lane_count[o]
        if count == 0:  # constant velocity
            vx = v * np.cos(th)
            vy = v * np.sin(th)
            for t in range(n_t):
                px_t[t] = px + vx * times[t]
                py_t[t] = py + vy * times[t]
                hd_t[t] = th
        else:
            table = tables[first : first + count]
            s0, d0 = project_point(table, px, py)
            # lane heading at s0 and the direction of travel along the lane
            th_lane = evaluate_point(table, s0)[2]
            direction = 1.0 if np.cos(th - th_lane) >= 0.0 else -1.0
            speed = direction * v
            for t in range(n_t):
                x, y, hd, _ = evaluate_point(table, s0 + speed * times[t])
                px_t[t] = x - d0 * np.sin(hd)
                py_t[t] = y + d0 * np.cos(hd)
                hd_t[t] = hd + np.pi if direction < 0.0 else hd
        half_w = 0.5 * widths[o]
        for k in range(1, n_t):
            ax, ay, bx, by = px_t[k - 1], py_t[k - 1], px_t[k], py_t[k]
            cx = bx - ax
            cy = by - ay
            dist = np.hypot(cx, cy)
            ang = np.arctan2(cy, cx) if dist > 1e-9 else hd_t[k]
            mx = 0.5 * (ax + bx)
            my = 0.5 * (ay + by)
            half_l = 0.5 * (lengths[o] + dist)
            c = np.cos(ang)
            s_ = np.sin(ang)
            for q in range(4):
                hl = half_l if q < 2 else -half_l
                hw = -half_w if q == 0 or q == 3 else half_w
                x = mx + (hl * c - hw * s_)
                y = my + (hl * s_ + hw * c)
                for j in range(splits):
                    out[k - 1, o, j, q, 0] = x
                    out[k - 1, o, j, q, 1] = y


# ------------------------------------------------------------------------------------ validation
def sample_obstacle_model(
    state: FloatArray,
    n_traj: int,
    duration: float,
    config: PredictionConfig,
    rng: np.random.Generator,
    switch_dt: float = 0.02,
    fine_dt: float = 1e-3,
) -> tuple[FloatArray, FloatArray]:
    """Monte-Carlo trajectories of the short-term obstacle model, to check the short-term bounds.

    Used to validate :func:`reachable_boxes` and :func:`reachable_polygons` (tests, benchmark).

    Initial states are drawn in the uncertainty box around ``state`` (half of them at its
    vertices, where the extremes of the reachable set start); controls are piecewise constant,
    switching every ``switch_dt``, each value either at a bound or uniform in the admissible range
    (half of the trajectories keep one control for the whole duration, which reaches the
    extremes). The yaw rate obeys ``|omega| <= min(omega_max, a_lat_max / v)`` at the larger speed
    of each fine step, so every sample is admissible. Integration: exact speed, midpoint position.

    Parameters
    ----------
    state : ndarray, shape (4,)
        Perceived ``[p_x, p_y, v, theta]``.
    n_traj : int
        Number of trajectories.
    duration : float
        Simulated time, s.
    config : PredictionConfig
        Obstacle model and uncertainty box.
    rng : numpy.random.Generator
        Random source.
    switch_dt, fine_dt : float, optional
        Control switching period and integration step, s.

    Returns
    -------
    times : ndarray, shape (n_t,)
        Sample times ``0, fine_dt, ...``, s.
    states : ndarray, shape (n_traj, n_t, 4)
        Trajectories ``[p_x, p_y, v, theta]``.
    """
    unc = np.asarray(config.state_uncertainty)
    state = np.asarray(state, dtype=float).reshape(4)
    n_fine = round(duration / fine_dt)
    per_switch = max(1, round(switch_dt / fine_dt))
    n_switch = -(-n_fine // per_switch)
    vertex = rng.integers(0, 2, size=(n_traj, 4)) * 2.0 - 1.0
    uniform = rng.uniform(-1.0, 1.0, size=(n_traj, 4))
    use_vertex = rng.random(n_traj) < 0.5
    x0 = state + unc * np.where(use_vertex[:, None], vertex, uniform)
    x0[:, 2] = np.maximum(x0[:, 2], 0.0)
    v_cap = max(config.v_max, state[2] + unc[2])

    def controls(shape: tuple[int, ...]) -> FloatArray:
        u = rng.uniform(0.0, 1.0, size=shape)
        pick = rng.random(shape)
        return np.where(pick < 0.35, 0.0, np.where(pick < 0.7, 1.0, u))

    ua = controls((n_traj, n_switch))
    uw = controls((n_traj, n_switch))
    const = rng.random(n_traj) < 0.5
    ua[const] = ua[const, :1]
    uw[const] = uw[const, :1]
    acc = config.a_min + (config.a_max - config.a_min) * ua
    wfrac = 2.0 * uw - 1.0
    out = np.empty((n_traj, n_fine + 1, 4))
    out[:, 0] = x0
    px, py, v, th = (x0[:, i].copy() for i in range(4))
    for j in range(n_fine):
        a = acc[:, j // per_switch]
        v_new = np.clip(v + a * fine_dt, 0.0, np.maximum(v_cap, v))
        v_big = np.maximum(v, v_new)
        with np.errstate(divide="ignore"):
            lim = np.minimum(
                config.omega_max, np.where(v_big > 0.0, config.a_lat_max / v_big, np.inf)
            )
        w = wfrac[:, j // per_switch] * lim
        # distance with the exact (clipped) speed profile: piecewise linear in time
        dist = _travel(v, a, fine_dt, v_new)
        mid = th + 0.5 * w * fine_dt
        px = px + dist * np.cos(mid)
        py = py + dist * np.sin(mid)
        th = th + w * fine_dt
        v = v_new
        out[:, j + 1] = np.stack((px, py, v, th), axis=-1)
    return (fine_dt * np.arange(n_fine + 1)).astype(np.float64), out


def _travel(v: FloatArray, a: FloatArray, h: float, v_new: FloatArray) -> FloatArray:
    """Distance travelled in one fine step with speed ``v + a t`` clipped to the reached value."""
    free = v + a * h
    with np.errstate(divide="ignore", invalid="ignore"):
        t_sat = np.where(a != 0.0, (v_new - v) / a, h)
    t_sat = np.clip(np.nan_to_num(t_sat, nan=h), 0.0, h)
    clipped = np.abs(free - v_new) > 1e-12
    ramp = v * t_sat + 0.5 * a * t_sat**2 + v_new * (h - t_sat)
    return np.where(clipped, ramp, 0.5 * (v + v_new) * h)
