"""The lane model of the obstacles: heading and yaw-rate bounds of a car matched to its lane
and the test of which cars drive beside the ego in another lane.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import ArrayLike, NDArray

from safe_tube_env.prediction.config import PredictionConfig
from safe_tube_env.road.reference_line import ReferenceLine

if TYPE_CHECKING:
    from safe_tube_env.perception import PerceivedObstacle

FloatArray = NDArray[np.float64]

__all__ = ["beside_in_other_lane", "lane_heading_bounds", "lane_yaw_rate_bounds"]


def _lane_window(lane: ReferenceLine, state: FloatArray, r: float) -> tuple[float, float, float]:
    """Arc length ``s0`` of a car's perceived position on its lane, ``|d0| + r`` and ``kappa_hi``.

    ``kappa_hi`` is the largest ``|kappa|`` of the lane's pieces meeting ``s0 -+ (2 r + 1 m)``:
    within ``r`` of the position (at lateral offset up to ``|d0| + r``) the arc length moves by at
    most ``r / (1 - kappa_hi (|d0| + r)) <= 2 r`` while ``kappa_hi (|d0| + r) <= 1/2``.
    """
    s_arr, d_arr = lane.to_frenet(np.asarray(state[:2], dtype=float))
    s0 = float(s_arr)
    reach = 2.0 * r + 1.0
    meet = (lane.segment_starts + lane.segment_lengths >= s0 - reach) & (
        lane.segment_starts <= s0 + reach
    )
    kappa = np.abs(lane.segment_curvatures[meet])
    return s0, abs(float(d_arr)) + r, float(kappa.max()) if kappa.size else 0.0


def lane_heading_bounds(
    obstacles: Sequence[PerceivedObstacle], config: PredictionConfig
) -> tuple[FloatArray, FloatArray]:
    """Per-obstacle initial heading intervals of the short-term stage, rad, two arrays (n,).

    The perceived ``theta -+ e_th`` (``e_th = state_uncertainty[3]``) for every car unless
    ``config.lane_heading_error`` ``eps`` is set; then, for a car with a lane, it is intersected
    with the lane's heading ``theta_l(s_p) -+ (eps + kappa_hi r_s)``. ``s_p`` is the arc length of
    the perceived position; the true position is within ``e_p`` (the position uncertainty's
    diagonal) of it, so at lateral offset ``|d| <= |d_p| + e_p`` its arc length is within
    ``r_s = e_p / (1 - kappa_hi (|d_p| + e_p))`` of ``s_p`` and the lane's heading there within
    ``kappa_hi r_s`` of ``theta_l(s_p)`` (``kappa_hi`` the largest ``|kappa|`` of the lane's
    pieces meeting ``s_p -+ (2 e_p + 1 m)``, which holds ``s_p -+ r_s`` since ``r_s <= 2 e_p``).
    The true heading is within ``eps`` of the lane's heading at the true position (the model),
    hence in the intersection. Where
    ``kappa_hi (|d_p| + e_p) > 1/2``, or the intersection is empty (the perception contradicts
    the model), the perceived interval is kept.
    """
    obs = list(obstacles)
    n = len(obs)
    e_th = float(config.state_uncertainty[3])
    theta = np.array([float(o.state[3]) for o in obs], dtype=float).reshape(n)
    lo, hi = theta - e_th, theta + e_th
    eps = config.lane_heading_error
    if eps is None:
        return lo, hi
    unc = config.state_uncertainty
    e_p = float(np.hypot(unc[0], unc[1]))
    for i, o in enumerate(obs):
        lane = o.lane
        if lane is None:
            continue
        # curvature near s0 (the window of 2 e_p + 1 m covers r_s while kappa d_abs <= 1/2)
        s0, d_abs, k_hi = _lane_window(lane, o.state, e_p)
        if k_hi * d_abs > 0.5:
            continue
        r_s = e_p / (1.0 - k_hi * d_abs)
        th_l = float(lane.evaluate(s0)[2])
        th_l = theta[i] + float(np.angle(np.exp(1j * (th_l - theta[i]))))  # nearest to theta
        half = float(eps) + k_hi * r_s
        new_lo, new_hi = max(lo[i], th_l - half), min(hi[i], th_l + half)
        if new_lo <= new_hi:
            lo[i], hi[i] = new_lo, new_hi
    return lo, hi


def lane_yaw_rate_bounds(
    obstacles: Sequence[PerceivedObstacle], horizon: float, config: PredictionConfig
) -> FloatArray:
    """Per-obstacle yaw-rate bounds of the short-term stage, rad/s, shape (n,).

    ``config.omega_max`` for every car unless ``config.lane_yaw_rate`` is set; then a car with a
    lane gets ``lane_yaw_rate + v_hi kappa_hi`` (see :class:`PredictionConfig`): ``v_hi =
    min(v_cap, v0_hi + a_max T)`` its largest speed within ``T = horizon``. Its centre travels at
    most ``r = v_hi T + e_p`` (``e_p`` the position uncertainty's diagonal), so its lateral
    offset stays within ``|d| + r`` and, while ``kappa (|d| + r) <= 1/2``, its lane arc length
    within ``s0 -+ (2 r + 1 m)`` (``ds_lane = ds / (1 - kappa d)``); ``kappa_hi`` is the largest
    ``|kappa| / (1 - |kappa| (|d| + r))`` of the lane's constant-curvature pieces meeting that
    window. A lane-following path there has yaw rate ``v kappa_path <= v_hi kappa_hi``. Where
    the window reaches ``kappa (|d| + r) > 1/2`` the car keeps ``omega_max``.
    """
    obs = list(obstacles)
    out = np.full(len(obs), float(config.omega_max))
    if config.lane_yaw_rate is None:
        return out
    unc = config.state_uncertainty
    e_p = float(np.hypot(unc[0], unc[1]))
    for i, o in enumerate(obs):
        lane = o.lane
        if lane is None:
            continue
        v0_hi = max(float(o.state[2]) + unc[2], 0.0)
        v_hi = min(max(config.v_max, v0_hi), v0_hi + max(config.a_max, 0.0) * horizon)
        r = v_hi * horizon + e_p
        _, d_abs, k_hi = _lane_window(lane, o.state, r)
        if k_hi * d_abs > 0.5:  # too near the centre of curvature for the bound above
            continue
        out[i] = float(config.lane_yaw_rate) + v_hi * k_hi / (1.0 - k_hi * d_abs)
    return out


# ------------------------------------------------------------------------- cars beside the ego
def beside_in_other_lane(
    obstacles: Sequence[PerceivedObstacle],
    ego: ArrayLike,
    ego_width: float,
    gap: float = 1.0,
) -> NDArray[np.bool_]:
    """Which cars drive the ego's way in another lane beside it, (n,) bool.

    Same way: headings within 45°. Beside: in the frame of the ego's heading ``ego[3]``, the
    lateral distance of the centres is at least ``(ego_width + width) / 2 + gap`` (m), i.e. the
    footprints are ``gap`` apart sideways whatever their longitudinal positions.
    """
    x = np.asarray(ego, dtype=float).reshape(4)
    n = len(obstacles)
    if n == 0:
        return np.zeros(0, dtype=bool)
    st = np.array([np.asarray(o.state, dtype=float) for o in obstacles]).reshape(n, 4)
    w = np.array([float(o.width) for o in obstacles])
    rel = st[:, :2] - x[:2]
    lat = -np.sin(x[3]) * rel[:, 0] + np.cos(x[3]) * rel[:, 1]
    same_way = np.cos(st[:, 3] - x[3]) > np.cos(np.pi / 4)
    return np.asarray(same_way & (np.abs(lat) >= 0.5 * (ego_width + w) + gap))
