"""Two-stage prediction of the other cars' occupancy (the paper's prediction module, DESIGN §5).

Stage 1, short term (default the first 0.5 s): a **sound** over-approximation of every obstacle's
reachable occupancy, ``PredictionConfig.splits`` rectangles per obstacle and time step (one per
subset of the reachable headings, default 6; ``splits=1, frame="axis"`` is one axis-aligned box).
Stage 2, long term (up to the planning horizon): one nominal particle per obstacle (lane following
or constant velocity) with its footprint. Both are stored as 4-vertex convex polygons in one
:class:`Occupancy`, which also gives one convex hull per obstacle over a time window
(:meth:`Occupancy.obstacle_hulls`, for IRIS).

Time convention
---------------
Steps are ``k = 1..K`` with ``t_k = k dt`` (``t_0 = 0`` is the perception time). The polygon of
step ``k`` covers the whole closed interval ``[t_{k-1}, t_k]`` of continuous time: the union of the
polygons of the steps ``k0..k1`` bounds the obstacle over ``[t_{k0-1}, t_{k1}]``.

Obstacle model of the short-term stage
--------------------------------------
A unicycle for the footprint centre ``p``, with speed ``v``, heading ``theta``:

.. math::

    \\dot p = v (\\cos\\theta, \\sin\\theta), \\quad \\dot v = a, \\quad \\dot\\theta = \\omega,

with any measurable controls ``a(t) in [a_min, a_max]``, ``v(t) in [0, v_cap]`` (``v_cap =
max(v_max, v0_hi)``: the speed saturates, a car never reverses) and ``|omega(t)| <=
min(omega_max, a_lat_max / v(t))`` (yaw-rate bound and lateral-acceleration bound
``|v omega| <= a_lat_max``). It contains the kinematic bicycle with bounded steering (whose yaw rate
is ``v tan(delta) / L``) whenever ``omega_max >= v tan(delta_max) / L`` at the speeds concerned and
``a_lat_max`` bounds its lateral acceleration. The initial state is any point of the perceived
state plus/minus :attr:`PredictionConfig.state_uncertainty` (the sensor's stated accuracy); with
:attr:`PredictionConfig.lane_heading_error`, a car matched to a lane starts with a heading within
that bound of its lane's (:func:`lane_heading_bounds`).

Reachable-set bound (sound in continuous time)
----------------------------------------------
* Speed: the reachable speeds at time ``t`` are exactly
  ``V(t) = [max(0, v0_lo + a_min t), min(v_cap, v0_hi + a_max t)]`` (1-D and monotone).
* Heading: ``Th(t) = [theta0_lo - Omega(t), theta0_hi + Omega(t)]`` with
  ``Omega(t) = int_0^t min(omega_max, a_lat_max / v_lo(tau)) dtau`` (sound because
  ``v(tau) >= v_lo(tau)``; ``v_lo`` decreases, so the integrand increases and the right-endpoint
  rule over sub-steps bounds the integral from above).
* Position: over a sub-step ``[tau_j, tau_{j+1}]`` every velocity vector lies in
  ``{v (cos th, sin th) : v in V(tau_{j+1}) hull, th in Th(tau_{j+1})}`` (both intervals only
  widen with time). The exact extreme of ``v cos th`` (and ``v sin th``) over that product set is
  taken (exact interval cosine, linear in ``v``) and integrated, giving bounds on ``x(tau)`` for
  every ``tau`` in the sub-step (the min/max of the bounds at both ends, since they are affine in
  ``tau``).
* Footprint: the exact axis-aligned extent of the ``length x width`` rectangle over the heading
  interval, ``max_th (L/2 |cos th| + W/2 |sin th|)`` (and the same for ``y``), from the four
  phase-shifted cosines ``R cos(th - phi_s)``. It is added (Minkowski sum) to the centre bounds.

The box of step ``k`` is the union over its sub-steps (:func:`reachable_boxes`). Its looseness
is the decoupling of the centre bounds from the heading at which they are reached, and the
sub-step discretization.

Heading splits (the default occupancy, :func:`reachable_polygons`): the trajectories are
partitioned by their heading at the middle of each step into ``m`` equal heading sub-intervals;
for each subset the heading is also bounded backward and forward from that time (the yaw rate is
bounded), and the same exact interval bounds are taken in the subset's own frame (rotated by the
middle of its heading sub-interval), footprint included. Each subset gets a rectangle; the union
is sound, and each trajectory stays in its subset's rectangle over the whole step interval. Most
of the single box's excess is the spread of headings (a fan of rotated footprints inside one
axis-aligned box); the split follows the fan. Tightness at 0.5 s for a car at 10 m/s with the
default noise, union area over the area of the hull of 10^4 sampled trajectories' footprints
(``benchmarks/prediction_soundness.py``): single box 1.41 (0°) / 1.96 (45°), default 6 splits
about 1.11 / 1.13.

Long-term stage
---------------
One particle per obstacle: with a lane, it is projected onto the lane (Frenet ``s0, d0``) and moves
along it at its perceived speed keeping ``d0``, with the lane's heading; without a lane, it moves at
constant velocity. The polygon of step ``k`` is the footprint swept over ``[t_{k-1}, t_k]``: the
rectangle of width ``W`` and length ``L + |p(t_k) - p(t_{k-1})|`` centred at the chord midpoint,
along the chord (exact for straight motion). This stage is a nominal prediction, not a guarantee.

References: the paper's two-stage prediction (reachable sets for the short term, particles for the
long term); Althoff & Dolan (2014) for set-based occupancy prediction.

numpy, with the short-term bound and the hulls compiled by numba; imports no gymnasium.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, replace
from typing import TYPE_CHECKING, Literal

import numba as nb
import numpy as np
from numpy.typing import ArrayLike, NDArray

if TYPE_CHECKING:  # runtime import would be circular (perception -> planning -> prediction)
    from safe_tube_env.perception import PerceivedObstacle
    from safe_tube_env.planning.reference_line import ReferenceLine

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]

__all__ = [
    "Occupancy",
    "PredictionConfig",
    "beside_in_other_lane",
    "footprint_extent",
    "hold_in_lane",
    "interval_cos",
    "lane_heading_bounds",
    "predict",
    "reachable_boxes",
    "reachable_polygons",
    "sample_obstacle_model",
]

_TWO_PI = 2.0 * np.pi


@dataclass(frozen=True)
class PredictionConfig:
    """Parameters of the two-stage prediction.

    Parameters
    ----------
    short_term_horizon : float
        Length of the sound reachable-set stage, s (default 0.5). Steps whose end time is within
        it are short-term.
    state_uncertainty : tuple of 4 floats
        Halfwidths of the perceived-state uncertainty box on ``[p_x, p_y, v, theta]`` (m, m, m/s,
        rad): the sensor's stated accuracy. Default ``(0.2, 0.2, 0.2, 0.1)`` (paper noise).
    v_max : float
        Largest speed the obstacle model may reach, m/s.
    a_min, a_max : float
        Longitudinal acceleration bounds, m/s² (``a_min < 0 < a_max`` not required, but
        ``a_min <= a_max``).
    omega_max : float
        Yaw-rate bound, rad/s (default 0.5: a 10 m radius turn at 5 m/s, a lane change at speed).
    lane_yaw_rate : float or None
        Yaw-rate bound of a car matched to a lane, relative to the lane, rad/s (default
        ``None``: every car has ``omega_max``). With it, the short-term yaw-rate bound of a car
        with a lane is ``lane_yaw_rate + v_hi kappa_hi`` instead of ``omega_max``: ``v_hi`` the
        largest speed it reaches within the short-term horizon, ``kappa_hi`` the largest
        curvature of the path at its lateral offset (``|kappa| / (1 - |kappa| |d|)``) over the
        stretch of its lane it can reach. A lane-following car turns with its lane, and
        ``lane_yaw_rate`` bounds what it adds (a lane change, the lane-keeping correction).
        Cars without a lane keep ``omega_max``.
    lane_heading_error : float or None
        Bound of a lane-matched car's true heading relative to its lane's heading at its true
        position, rad (default ``None``: not used). With it, the initial heading interval of a
        car with a lane is the perceived ``theta -+ state_uncertainty[3]`` intersected with the
        lane's heading ``-+ (lane_heading_error + kappa_hi * r_s)`` at the perceived position
        (``r_s`` bounds the arc-length error that the position uncertainty causes, ``kappa_hi`` the
        largest curvature near it; see :func:`lane_heading_bounds`). It is a traffic-model
        assumption like ``lane_yaw_rate``: a car that is in its lane and not changing lanes.
        When the intersection is empty (the perception contradicts the model) the perceived
        interval is kept.
    a_lat_max : float
        Lateral-acceleration bound ``|v omega| <= a_lat_max``, m/s² (default ``inf``: off). It is
        sound but loose (the bound uses the slowest reachable speed, while the widest lateral
        spread needs the fastest), so prefer it only when a high ``omega_max`` is needed.
    substeps : int
        Integration sub-steps per prediction step (the bound is sound for any value; more is
        tighter).
    splits : int
        Number ``m`` of heading subsets per obstacle and short-term step (default 6): the
        trajectories are partitioned by their heading at the middle of the step and each subset
        gets its own sound rectangle, so each obstacle has ``m`` polygons per step (see
        :func:`reachable_polygons`). ``1`` is the single-box bound. The default is the smallest
        value meeting the tightness goal (union area / sampled hull <= 1.15 at 0.5 s for a car
        at 10 m/s, heading 0° and 45°, see ``benchmarks/results/prediction_soundness.md``).
    frame : {"heading", "axis"}
        Orientation of the short-term rectangles: ``"heading"`` (default) aligns each with the
        middle of its subset's heading range, ``"axis"`` gives axis-aligned boxes.
        ``splits=1, frame="axis"`` is the single axis-aligned box of :func:`reachable_boxes`.
    """

    short_term_horizon: float = 0.5
    state_uncertainty: tuple[float, float, float, float] = (0.2, 0.2, 0.2, 0.1)
    v_max: float = 40.0
    a_min: float = -8.0
    a_max: float = 4.0
    omega_max: float = 0.5
    lane_yaw_rate: float | None = None
    lane_heading_error: float | None = None
    a_lat_max: float = float("inf")
    substeps: int = 20
    splits: int = 6
    frame: Literal["heading", "axis"] = "heading"

    def __post_init__(self) -> None:
        if not np.isfinite(self.short_term_horizon) or self.short_term_horizon < 0.0:
            raise ValueError(
                "short_term_horizon must be a finite number >= 0 s, "
                f"got {self.short_term_horizon!r}"
            )
        unc = tuple(float(u) for u in self.state_uncertainty)
        if len(unc) != 4 or not all(np.isfinite(u) and u >= 0.0 for u in unc):
            raise ValueError(
                "state_uncertainty must be 4 finite halfwidths >= 0 on [p_x, p_y, v, theta], "
                f"got {self.state_uncertainty!r}"
            )
        object.__setattr__(self, "state_uncertainty", unc)
        if not np.isfinite(self.v_max) or self.v_max <= 0.0:
            raise ValueError(f"v_max must be positive and finite, got {self.v_max!r}")
        if not (np.isfinite(self.a_min) and np.isfinite(self.a_max)) or self.a_min > self.a_max:
            raise ValueError(
                f"need finite a_min <= a_max, got a_min={self.a_min!r}, a_max={self.a_max!r}"
            )
        if not np.isfinite(self.omega_max) or self.omega_max < 0.0:
            raise ValueError(f"omega_max must be finite and >= 0, got {self.omega_max!r}")
        if self.lane_yaw_rate is not None and (
            not np.isfinite(self.lane_yaw_rate) or self.lane_yaw_rate < 0.0
        ):
            raise ValueError(
                f"lane_yaw_rate must be None or finite and >= 0, got {self.lane_yaw_rate!r}"
            )
        if self.lane_heading_error is not None and (
            not np.isfinite(self.lane_heading_error) or self.lane_heading_error < 0.0
        ):
            raise ValueError(
                "lane_heading_error must be None or a finite angle >= 0 rad, "
                f"got {self.lane_heading_error!r}"
            )
        if np.isnan(self.a_lat_max) or self.a_lat_max < 0.0:
            raise ValueError(f"a_lat_max must be >= 0 (inf allowed), got {self.a_lat_max!r}")
        if int(self.substeps) != self.substeps or self.substeps < 1:
            raise ValueError(f"substeps must be a positive integer, got {self.substeps!r}")
        if isinstance(self.splits, bool) or int(self.splits) != self.splits or self.splits < 1:
            raise ValueError(f"splits must be a positive integer, got {self.splits!r}")
        object.__setattr__(self, "substeps", int(self.substeps))
        object.__setattr__(self, "splits", int(self.splits))
        if self.frame not in ("heading", "axis"):
            raise ValueError(f'frame must be "heading" or "axis", got {self.frame!r}')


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
def _split_polygons_kernel(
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
        _split_polygons_kernel(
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


def _lane_window(lane: ReferenceLine, state: FloatArray, r: float) -> tuple[float, float, float]:
    """Arc length ``s0`` of a car's perceived position on its lane, ``|d0| + r`` and ``kappa_hi``.

    ``kappa_hi`` is the largest ``|kappa|`` of the lane's pieces meeting ``s0 -+ (2 r + 1 m)``:
    within ``r`` of the position (at lateral offset up to ``|d0| + r``) the arc length moves by at
    most ``r / (1 - kappa_hi (|d0| + r)) <= 2 r`` while ``kappa_hi (|d0| + r) <= 1/2``.
    """
    s_arr, d_arr = lane.to_frenet(np.asarray(state[:2], dtype=float))
    s0 = float(s_arr)
    reach = 2.0 * r + 1.0
    meet = (lane._s0 + lane._len >= s0 - reach) & (lane._s0 <= s0 + reach)
    kappa = np.abs(lane._kappa[meet])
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


# ------------------------------------------------------------------------------- long-term stage
@nb.njit(cache=True, nogil=True)
def _particle_kernel(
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

    Obstacle ``o`` follows the lane whose ``ReferenceLine._table`` is rows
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
            s0, d0 = _project_point(table, px, py)
            # lane heading at s0 and the direction of travel along the lane
            th_lane = _evaluate_point(table, s0)[2]
            direction = 1.0 if np.cos(th - th_lane) >= 0.0 else -1.0
            speed = direction * v
            for t in range(n_t):
                x, y, hd, _ = _evaluate_point(table, s0 + speed * times[t])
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


# --------------------------------------------------------------------------------------- results
@dataclass(frozen=True)
class Occupancy:
    """Predicted occupancy of all obstacles, per time step, as a flat set of convex 4-gons.

    Parameters
    ----------
    polygons : ndarray, shape (K, n_polygons, 4, 2)
        Convex CCW quadrilaterals, m. Entry ``[k-1, p]`` bounds (part of) obstacle ``owner[p]``
        over the closed interval ``[t_{k-1}, t_k]`` (``t_k = k dt``); the union of the polygons
        of one obstacle and step bounds that obstacle over the interval. Short-term steps hold
        the sound reachable rectangles of :func:`reachable_polygons`; long-term steps the swept
        particle footprint, repeated on each of the obstacle's polygon slots.
    times : ndarray, shape (K,)
        End times ``t_k`` of the steps, s (relative to the perception time).
    dt : float
        Step length, s.
    short_term_steps : int
        Number of leading steps that are sound reachable sets.
    owner : ndarray of int, shape (n_polygons,), optional
        Obstacle index of each polygon, in ``0..n_obstacles-1``, each index used at least once.
        Default ``arange(n_polygons)`` (one polygon per obstacle).
    """

    polygons: FloatArray
    times: FloatArray
    dt: float
    short_term_steps: int
    owner: IntArray | None = None

    def __post_init__(self) -> None:
        poly = np.asarray(self.polygons, dtype=float)
        if poly.ndim != 4 or poly.shape[2:] != (4, 2):
            raise ValueError(f"polygons must have shape (K, n_polygons, 4, 2), got {poly.shape}")
        times = np.asarray(self.times, dtype=float)
        if times.shape != (poly.shape[0],):
            raise ValueError(f"times must have shape ({poly.shape[0]},), got {times.shape}")
        if not 0 <= self.short_term_steps <= poly.shape[0]:
            raise ValueError(
                f"short_term_steps must be in [0, {poly.shape[0]}], got {self.short_term_steps}"
            )
        n_poly = poly.shape[1]
        if self.owner is None:
            owner = np.arange(n_poly, dtype=np.int64)
        else:
            raw = np.asarray(self.owner)
            if raw.shape != (n_poly,) or (n_poly and raw.dtype.kind not in "iu"):
                raise ValueError(
                    f"owner must be an integer array of shape ({n_poly},), got {raw.shape} "
                    f"{raw.dtype}"
                )
            owner = raw.astype(np.int64)
            if n_poly and not _uses_every_index(owner):
                raise ValueError("owner must use every obstacle index 0..n_obstacles-1")
        object.__setattr__(self, "polygons", poly)
        object.__setattr__(self, "times", times)
        object.__setattr__(self, "owner", owner)

    @classmethod
    def _trusted(
        cls,
        polygons: FloatArray,
        times: FloatArray,
        dt: float,
        short_term_steps: int,
        owner: IntArray,
    ) -> Occupancy:
        """Construct without validation, from arrays already of the checked types and shapes
        (``polygons`` float64 (K, n_polygons, 4, 2), ``times`` float64 (K,), ``owner`` int64
        (n_polygons,) using every index): for :func:`predict` and :meth:`select`."""
        occ = object.__new__(cls)
        object.__setattr__(occ, "polygons", polygons)
        object.__setattr__(occ, "times", times)
        object.__setattr__(occ, "dt", dt)
        object.__setattr__(occ, "short_term_steps", short_term_steps)
        object.__setattr__(occ, "owner", owner)
        return occ

    @property
    def n_steps(self) -> int:
        """Number of steps ``K``."""
        return int(self.polygons.shape[0])

    @property
    def n_polygons(self) -> int:
        """Number of polygons per step (a multiple of :attr:`n_obstacles` from :func:`predict`)."""
        return int(self.polygons.shape[1])

    @property
    def n_obstacles(self) -> int:
        """Number of obstacles."""
        owner = self._owner
        return int(owner.max()) + 1 if owner.size else 0

    @property
    def _owner(self) -> IntArray:
        owner = self.owner
        assert owner is not None  # set in __post_init__
        return owner

    def interval(self, k: int) -> tuple[float, float]:
        """The time interval ``[t_{k-1}, t_k]`` (s) covered by step ``k`` (1-based)."""
        self._check_step(k)
        return (k - 1) * self.dt, k * self.dt

    def _check_step(self, k: int) -> None:
        if not 1 <= k <= self.n_steps:
            raise ValueError(f"step k must be in 1..{self.n_steps}, got {k}")

    def at(self, k: int) -> FloatArray:
        """Polygons of step ``k`` (1-based), shape (n_polygons, 4, 2), covering
        ``[t_{k-1}, t_k]``; their owners are :attr:`owner`."""
        self._check_step(k)
        return self.polygons[k - 1]

    def of_obstacle(self, i: int) -> FloatArray:
        """Polygons of obstacle ``i`` at every step, shape (K, n_i, 4, 2)."""
        if not 0 <= i < self.n_obstacles:
            raise ValueError(f"obstacle index must be in 0..{self.n_obstacles - 1}, got {i}")
        return self.polygons[:, self._owner == i]

    def select(self, obstacles: Sequence[int]) -> Occupancy:
        """The occupancy of a subset of the obstacles, renumbered ``0..len(obstacles)-1``.

        Parameters
        ----------
        obstacles : sequence of int
            Distinct obstacle indices to keep; new index ``r`` is ``obstacles[r]``.

        Returns
        -------
        Occupancy
            Same steps, only the polygons of the kept obstacles (the replacement of the former
            ``occupancy.polygons[:, keep]``).
        """
        keep = np.ascontiguousarray(np.asarray(obstacles, dtype=np.int64).reshape(-1))
        order = np.empty(self._owner.size, dtype=np.int64)
        mapped = np.empty(self._owner.size, dtype=np.int64)
        n_kept = _select_kernel(keep, self._owner, self.n_obstacles, order, mapped)
        if n_kept < 0:
            raise ValueError(
                f"obstacles must be distinct indices in 0..{self.n_obstacles - 1}, got {keep}"
            )
        return Occupancy._trusted(
            self.polygons[:, order[:n_kept]],
            self.times,
            self.dt,
            self.short_term_steps,
            mapped[:n_kept].copy(),
        )

    def union(self, t0: float, t1: float) -> FloatArray:
        """Polygons of every step whose interval meets ``[t0, t1]``.

        Parameters
        ----------
        t0, t1 : float
            Time window, s, relative to the perception time, ``t0 <= t1``.

        Returns
        -------
        ndarray, shape (q, 4, 2)
            Their union bounds every obstacle over ``[t0, t1] ∩ [0, t_K]``; ``q`` is
            ``n_polygons`` times the number of such steps (0 when there is none), step-major;
            their owners are :meth:`union_owner` ``(t0, t1)``.
        """
        return self.polygons[self._steps_meeting(t0, t1)].reshape(-1, 4, 2)

    def union_owner(self, t0: float, t1: float) -> IntArray:
        """Obstacle index of each polygon of :meth:`union` ``(t0, t1)``, shape (q,)."""
        n_meet = int(np.count_nonzero(self._steps_meeting(t0, t1)))
        return np.tile(self._owner, n_meet)

    def obstacle_hulls(self, t0: float, t1: float) -> list[FloatArray]:
        """One convex polygon per obstacle bounding it over a time window.

        Parameters
        ----------
        t0, t1 : float
            Time window, s, relative to the perception time, ``t0 <= t1``.

        Returns
        -------
        list of ndarray, shape (k_i, 2)
            Entry ``i``: the CCW vertices (no repeated or collinear ones) of the convex hull of
            all polygons of obstacle ``i`` in the steps whose interval meets ``[t0, t1]`` (those
            of :meth:`union`), m. It contains each of them, so it bounds obstacle ``i`` over
            ``[t0, t1] ∩ [0, t_K]`` with a single convex obstacle (for IRIS, whose cost grows with
            the number of obstacles), at the price of the area between the steps' polygons.
            ``k_i >= 3`` unless the polygons are degenerate (1 or 2 rows: a point or a segment);
            ``k_i = 0`` when no step meets the window.
        """
        steps = np.flatnonzero(self._steps_meeting(t0, t1))
        n_obs = self.n_obstacles
        verts, counts = _obstacle_hulls_kernel(
            np.ascontiguousarray(self.polygons), steps, self._owner, n_obs
        )
        ends = np.cumsum(counts)
        return [verts[e - c : e] for e, c in zip(ends.tolist(), counts.tolist(), strict=True)]

    def _steps_meeting(self, t0: float, t1: float) -> NDArray[np.bool_]:
        if t1 < t0:
            raise ValueError(f"need t0 <= t1, got t0={t0!r}, t1={t1!r}")
        eps = 1e-9 * max(1.0, self.dt)
        start = self.times - self.dt
        return (start <= t1 + eps) & (self.times >= t0 - eps)


@nb.njit(cache=True, nogil=True, inline="always")
def _cross(ox: float, oy: float, ax: float, ay: float, bx: float, by: float) -> float:
    """z-component of ``(a - o) x (b - o)`` for 2-vectors (> 0: ``o, a, b`` turn left)."""
    return (ax - ox) * (by - oy) - (ay - oy) * (bx - ox)


@nb.njit(cache=True, nogil=True)
def _hull_chain(pts: FloatArray) -> FloatArray:
    """Andrew's monotone chain on points sorted by ``(x, y)`` without duplicates, (p, 2), p >= 3.

    Returns the CCW hull vertices (collinear ones dropped), or the two extreme points when all
    points are collinear.
    """
    p = pts.shape[0]
    hull = np.empty((2 * p, 2))
    h = 0
    for i in range(p):  # lower chain, left to right
        x, y = pts[i, 0], pts[i, 1]
        while (
            h >= 2
            and _cross(hull[h - 2, 0], hull[h - 2, 1], hull[h - 1, 0], hull[h - 1, 1], x, y) <= 0.0
        ):
            h -= 1
        hull[h, 0] = x
        hull[h, 1] = y
        h += 1
    lower = h + 1
    for i in range(p - 2, -1, -1):  # upper chain, right to left
        x, y = pts[i, 0], pts[i, 1]
        while (
            h >= lower
            and _cross(hull[h - 2, 0], hull[h - 2, 1], hull[h - 1, 0], hull[h - 1, 1], x, y) <= 0.0
        ):
            h -= 1
        hull[h, 0] = x
        hull[h, 1] = y
        h += 1
    h -= 1  # the last point repeats the first
    if h < 3:
        out = np.empty((2, 2))
        out[0] = pts[0]
        out[1] = pts[p - 1]
        return out
    return hull[:h].copy()


@nb.njit(cache=True, nogil=True)
def _convex_hull(points: FloatArray) -> FloatArray:
    """CCW convex hull (k, 2) of points (p, 2): 0, 1 or 2 rows when degenerate.

    The points are sorted by ``(x, y)`` (by ``x``, then by ``y`` within runs of equal ``x``),
    exact duplicates dropped, then :func:`_hull_chain` (when at least 3 remain).
    """
    p = points.shape[0]
    if p == 0:
        return np.zeros((0, 2))
    order = np.argsort(points[:, 0])
    # runs of equal x: insertion sort by y
    start = 0
    while start < p:
        end = start + 1
        while end < p and points[order[end], 0] == points[order[start], 0]:
            end += 1
        for a in range(start + 1, end):
            idx = order[a]
            y = points[idx, 1]
            b = a - 1
            while b >= start and points[order[b], 1] > y:
                order[b + 1] = order[b]
                b -= 1
            order[b + 1] = idx
        start = end
    pts = np.empty((p, 2))
    u = 0
    for i in range(p):
        x = points[order[i], 0]
        y = points[order[i], 1]
        if u == 0 or x != pts[u - 1, 0] or y != pts[u - 1, 1]:
            pts[u, 0] = x
            pts[u, 1] = y
            u += 1
    if u <= 2:
        return pts[:u].copy()
    return _hull_chain(pts[:u])


@nb.njit(cache=True, nogil=True)
def _obstacle_hulls_kernel(
    polygons: FloatArray, steps: IntArray, owner: IntArray, n_obstacles: int
) -> tuple[FloatArray, IntArray]:
    """Convex hull of the vertices of each obstacle's polygons over the given steps.

    ``polygons`` (K, n_polygons, 4, 2), ``steps`` (s,) 0-based step indices, ``owner``
    (n_polygons,). Returns the hulls' vertices stacked, (sum k_i, 2), and their counts
    ``k_i`` (n_obstacles,).
    """
    n_poly = owner.shape[0]
    per_obs = np.zeros(n_obstacles, dtype=np.int64)
    for p in range(n_poly):
        per_obs[owner[p]] += 1
    hulls = []
    counts = np.zeros(n_obstacles, dtype=np.int64)
    for i in range(n_obstacles):
        pts = np.empty((steps.shape[0] * per_obs[i] * 4, 2))
        r = 0
        for s in steps:
            for p in range(n_poly):
                if owner[p] == i:
                    for q in range(4):
                        pts[r, 0] = polygons[s, p, q, 0]
                        pts[r, 1] = polygons[s, p, q, 1]
                        r += 1
        hull = _convex_hull(pts)
        hulls.append(hull)
        counts[i] = hull.shape[0]
    out = np.empty((int(counts.sum()), 2))
    r = 0
    for i in range(n_obstacles):
        out[r : r + counts[i]] = hulls[i]
        r += counts[i]
    return out, counts


@nb.njit(cache=True, nogil=True)
def _select_kernel(
    keep: IntArray, owner: IntArray, n_obstacles: int, order: IntArray, mapped: IntArray
) -> int:
    """Polygon columns of the kept obstacles for :meth:`Occupancy.select`.

    Fills ``order[:c]`` with the columns of ``keep[0]``, then ``keep[1]``, ... (ascending within
    an obstacle) and ``mapped[:c]`` with their new indices; returns ``c``, or -1 when ``keep``
    has a repeated or out-of-range index.
    """
    new_index = np.full(n_obstacles, -1, dtype=np.int64)
    for r in range(keep.shape[0]):
        i = keep[r]
        if i < 0 or i >= n_obstacles or new_index[i] >= 0:
            return -1
        new_index[i] = r
    c = 0
    for r in range(keep.shape[0]):
        i = keep[r]
        for p in range(owner.shape[0]):
            if owner[p] == i:
                order[c] = p
                mapped[c] = r
                c += 1
    return c


@nb.njit(cache=True, nogil=True)
def _uses_every_index(owner: IntArray) -> bool:
    """Whether the non-empty ``owner`` has no negative entry and uses every ``0..max``."""
    top = 0
    for i in owner:
        if i < 0:
            return False
        top = max(top, i)
    used = np.zeros(top + 1, dtype=np.bool_)
    for i in owner:
        used[i] = True
    return bool(used.all())


def predict(
    obstacles: Sequence[PerceivedObstacle],
    horizon: float = 4.0,
    dt: float = 0.1,
    config: PredictionConfig | None = None,
) -> Occupancy:
    """Two-stage occupancy prediction of perceived obstacles.

    Parameters
    ----------
    obstacles : sequence of PerceivedObstacle
        Perceived cars (state ``[p_x, p_y, v, theta]``, size, optional lane).
    horizon : float, optional
        Prediction horizon, s; ``K = round(horizon / dt)`` steps.
    dt : float, optional
        Step length, s.
    config : PredictionConfig, optional
        Obstacle model; default :class:`PredictionConfig()`.

    Returns
    -------
    Occupancy
        ``K`` steps and ``n_obstacles * config.splits`` polygons per step (obstacle ``i`` owns
        polygons ``i*m .. i*m + m - 1``); the first ``min(K, round(short_term_horizon / dt))``
        steps are the sound reachable rectangles of :func:`reachable_polygons`, the rest the
        swept long-term particle footprint (repeated on the obstacle's ``m`` slots).
    """
    cfg = PredictionConfig() if config is None else config
    if not np.isfinite(dt) or dt <= 0.0:
        raise ValueError(f"dt must be a positive number of seconds, got {dt!r}")
    if not np.isfinite(horizon) or horizon < 0.0:
        raise ValueError(f"horizon must be a finite number >= 0 s, got {horizon!r}")
    n_steps = round(horizon / dt + 1e-9)
    n_short = min(n_steps, int(np.floor(cfg.short_term_horizon / dt + 1e-9)))
    obs = list(obstacles)
    n = len(obs)
    m = cfg.splits
    polygons = np.empty((n_steps, n * m, 4, 2))  # every entry is written below
    owner = np.repeat(np.arange(n, dtype=np.int64), m)
    times = dt * np.arange(1, n_steps + 1, dtype=np.float64)
    if n > 0 and n_steps > 0:
        states = np.empty((n, 4))
        lengths = np.empty(n)
        widths = np.empty(n)
        lane_first = np.zeros(n, dtype=np.int64)
        lane_count = np.zeros(n, dtype=np.int64)
        tables: list[FloatArray] = []
        rows = 0
        first_row: dict[int, int] = {}  # id(lane) -> its first row in the stacked tables
        for i, o in enumerate(obs):
            states[i] = np.asarray(o.state, dtype=float).reshape(4)
            lengths[i] = float(o.length)
            widths[i] = float(o.width)
            if o.lane is not None:
                table = o.lane._table
                start = first_row.get(id(o.lane))
                if start is None:
                    first_row[id(o.lane)] = start = rows
                    tables.append(table)
                    rows += table.shape[0]
                lane_first[i] = start
                lane_count[i] = table.shape[0]
        chain = np.concatenate(tables) if tables else np.zeros((0, 9))  # writable copy
        if n_short > 0:
            th_lo, th_hi = lane_heading_bounds(obs, cfg)
            _split_polygons_kernel(
                states,
                lengths,
                widths,
                n_short,
                float(dt),
                cfg.substeps,
                m,
                cfg.frame == "heading",
                np.asarray(cfg.state_uncertainty, dtype=float),
                th_lo,
                th_hi,
                float(cfg.v_max),
                float(cfg.a_min),
                float(cfg.a_max),
                lane_yaw_rate_bounds(obs, n_short * dt, cfg),
                float(cfg.a_lat_max),
                polygons[:n_short].reshape(n_short, n, m, 4, 2),
            )
        if n_steps > n_short:
            t_long = (dt * np.arange(n_short, n_steps + 1)).astype(np.float64)
            _particle_kernel(
                states,
                lengths,
                widths,
                t_long,
                lane_first,
                lane_count,
                chain,
                m,
                polygons[n_short:].reshape(n_steps - n_short, n, m, 4, 2),
            )
    return Occupancy._trusted(polygons, times, float(dt), n_short, owner)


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


# The lane kernels of the long-term stage. Imported last: ``safe_tube_env.planning`` imports this
# module (``Occupancy``), so a top-level import would be circular; numba resolves the names when it
# compiles :func:`_particle_kernel`, at its first call.
from safe_tube_env.planning.reference_line import (  # noqa: E402
    _evaluate_point,
    _project_point,
)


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


def hold_in_lane(
    occupancy: Occupancy,
    obstacles: Sequence[PerceivedObstacle],
    which: ArrayLike,
    config: PredictionConfig | None = None,
) -> Occupancy:
    """The occupancy with the short-term sets of the ``which`` cars replaced by their particles.

    The planner's view of a car beside the ego in another lane: the long-term model of
    :func:`predict` (along its lane at its perceived speed, footprint swept over each step) from
    the first step on, instead of the sound reachable sets, which let it swerve across the lane
    marking within the short-term horizon. With those sets a car passing in the next lane left
    no candidate that moves (every one met the set), and a car standing at the start of the
    overtake waited until the passing car was gone. The sound sets stay for IRIS, the MPC and
    the backup check's other cars; keeping to its lane is the other car's duty (RSS's lateral
    responsibility). ``occupancy`` itself is not modified.

    Parameters
    ----------
    occupancy : Occupancy
        From :func:`predict` of ``obstacles`` with ``config``.
    obstacles : sequence of PerceivedObstacle
    which : array_like of bool, shape (n,)
        The cars to hold in their lanes (e.g. :func:`beside_in_other_lane`).
    config : PredictionConfig, optional
        The configuration ``occupancy`` was predicted with.
    """
    cfg = PredictionConfig() if config is None else config
    mask = np.asarray(which, dtype=bool).reshape(-1)
    if mask.shape[0] != len(obstacles):
        raise ValueError(f"which has {mask.shape[0]} entries for {len(obstacles)} obstacles")
    n_short = occupancy.short_term_steps
    idx = np.flatnonzero(mask)
    if idx.size == 0 or n_short == 0:
        return occupancy
    m = cfg.splits
    held = predict(
        [obstacles[int(i)] for i in idx],
        occupancy.n_steps * occupancy.dt,
        occupancy.dt,
        replace(cfg, short_term_horizon=0.0),
    )
    polygons = occupancy.polygons.copy()
    cols = (idx[:, None] * m + np.arange(m)[None, :]).reshape(-1)
    polygons[:n_short, cols] = held.polygons[:n_short]
    owner = occupancy.owner
    assert owner is not None  # set by Occupancy.__post_init__
    return Occupancy._trusted(polygons, occupancy.times, occupancy.dt, n_short, owner)
