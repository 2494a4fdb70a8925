"""Two-stage prediction of the other cars' occupancy (the paper's prediction module, DESIGN §5).

Stage 1, short term (default the first 0.5 s): a **sound** over-approximation of every obstacle's
reachable occupancy, one axis-aligned box per time step. Stage 2, long term (up to the planning
horizon): one nominal particle per obstacle (lane following or constant velocity) with its
footprint. Both are stored as 4-vertex convex polygons in one :class:`Occupancy`.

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
state plus/minus :attr:`PredictionConfig.state_uncertainty` (the sensor's stated accuracy).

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

The box of step ``k`` is the union over its sub-steps. The only looseness is the decoupling of the
centre bounds from the heading at which they are reached, and the sub-step discretization.

Long-term stage
---------------
One particle per obstacle: with a lane, it is projected onto the lane (Frenet ``s0, d0``) and moves
along it at its perceived speed keeping ``d0``, with the lane's heading; without a lane, it moves at
constant velocity. The polygon of step ``k`` is the footprint swept over ``[t_{k-1}, t_k]``: the
rectangle of width ``W`` and length ``L + |p(t_k) - p(t_{k-1})|`` centred at the chord midpoint,
along the chord (exact for straight motion). This stage is a nominal prediction, not a guarantee.

References: the paper's two-stage prediction (reachable sets for the short term, particles for the
long term); Althoff & Dolan (2014) for set-based occupancy prediction.

Pure numpy; imports no gymnasium.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import NDArray

from safe_tube_env.geometry.shapes import box_polygon, rectangle_corners

if TYPE_CHECKING:  # runtime import would be circular (perception -> planning -> prediction)
    from safe_tube_env.perception import PerceivedObstacle

FloatArray = NDArray[np.float64]

__all__ = [
    "Occupancy",
    "PredictionConfig",
    "footprint_extent",
    "interval_cos",
    "predict",
    "reachable_boxes",
    "sample_obstacle_model",
]

_TWO_PI = 2.0 * np.pi


@dataclass(frozen=True)
class PredictionConfig:
    """Parameters of the two-stage prediction.

    Parameters
    ----------
    short_term_horizon : float
        Length of the sound reachable-box stage, s (default 0.5). Steps whose end time is within it
        are short-term.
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
    a_lat_max : float
        Lateral-acceleration bound ``|v omega| <= a_lat_max``, m/s² (default ``inf``: off). It is
        sound but loose (the bound uses the slowest reachable speed, while the widest lateral
        spread needs the fastest), so prefer it only when a high ``omega_max`` is needed.
    substeps : int
        Integration sub-steps per prediction step (the bound is sound for any value; more is
        tighter).
    """

    short_term_horizon: float = 0.5
    state_uncertainty: tuple[float, float, float, float] = (0.2, 0.2, 0.2, 0.1)
    v_max: float = 40.0
    a_min: float = -8.0
    a_max: float = 4.0
    omega_max: float = 0.5
    a_lat_max: float = float("inf")
    substeps: int = 20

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
        if np.isnan(self.a_lat_max) or self.a_lat_max < 0.0:
            raise ValueError(f"a_lat_max must be >= 0 (inf allowed), got {self.a_lat_max!r}")
        if int(self.substeps) != self.substeps or self.substeps < 1:
            raise ValueError(f"substeps must be a positive integer, got {self.substeps!r}")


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


# -------------------------------------------------------------------------------- long-term stage
def _particle_positions(
    obstacle: PerceivedObstacle, times: FloatArray
) -> tuple[FloatArray, FloatArray]:
    """Nominal particle centre (len(times), 2) and heading (len(times),) of one obstacle."""
    px, py, v, th = (float(c) for c in np.asarray(obstacle.state, dtype=float))
    v = max(v, 0.0)
    lane = obstacle.lane
    if lane is None:
        pos = np.stack((px + v * np.cos(th) * times, py + v * np.sin(th) * times), axis=-1)
        return pos, np.full(times.shape, th)
    s0, d0 = lane.to_frenet(np.array([px, py]))
    _, _, th_lane, _ = lane.evaluate(s0)
    direction = 1.0 if np.cos(th - float(th_lane)) >= 0.0 else -1.0
    s = float(s0) + direction * v * times
    x, y, heading = lane.frenet_to_cartesian(s, np.full(times.shape, float(d0)))
    if direction < 0.0:
        heading = heading + np.pi
    return np.stack((x, y), axis=-1), heading


def _swept_rectangles(
    pos: FloatArray, heading: FloatArray, length: float, width: float
) -> FloatArray:
    """Rectangles covering the footprint translated from pos[k-1] to pos[k], shape (K, 4, 2)."""
    a, b = pos[:-1], pos[1:]
    chord = b - a
    dist = np.hypot(chord[:, 0], chord[:, 1])
    moving = dist > 1e-9
    chord_heading = np.arctan2(chord[:, 1], chord[:, 0])
    ang = np.where(moving, chord_heading, heading[1:])
    return rectangle_corners(0.5 * (a + b), ang, length + dist, np.full(dist.shape, width))


# --------------------------------------------------------------------------------------- results
@dataclass(frozen=True)
class Occupancy:
    """Predicted occupancy of all obstacles, per time step.

    Parameters
    ----------
    polygons : ndarray, shape (K, n_obs, 4, 2)
        Convex CCW quadrilaterals, m. Entry ``[k-1, i]`` bounds obstacle ``i`` over the closed
        interval ``[t_{k-1}, t_k]`` (``t_k = k dt``): axis-aligned reachable boxes for the first
        :attr:`short_term_steps` steps, swept particle footprints after.
    times : ndarray, shape (K,)
        End times ``t_k`` of the steps, s (relative to the perception time).
    dt : float
        Step length, s.
    short_term_steps : int
        Number of leading steps that are sound reachable boxes.
    """

    polygons: FloatArray
    times: FloatArray
    dt: float
    short_term_steps: int

    def __post_init__(self) -> None:
        poly = np.asarray(self.polygons, dtype=float)
        if poly.ndim != 4 or poly.shape[2:] != (4, 2):
            raise ValueError(f"polygons must have shape (K, n_obs, 4, 2), got {poly.shape}")
        times = np.asarray(self.times, dtype=float)
        if times.shape != (poly.shape[0],):
            raise ValueError(f"times must have shape ({poly.shape[0]},), got {times.shape}")
        if not 0 <= self.short_term_steps <= poly.shape[0]:
            raise ValueError(
                f"short_term_steps must be in [0, {poly.shape[0]}], got {self.short_term_steps}"
            )
        object.__setattr__(self, "polygons", poly)
        object.__setattr__(self, "times", times)

    @property
    def n_steps(self) -> int:
        """Number of steps ``K``."""
        return int(self.polygons.shape[0])

    @property
    def n_obstacles(self) -> int:
        """Number of obstacles."""
        return int(self.polygons.shape[1])

    def interval(self, k: int) -> tuple[float, float]:
        """The time interval ``[t_{k-1}, t_k]`` (s) covered by step ``k`` (1-based)."""
        self._check_step(k)
        return (k - 1) * self.dt, k * self.dt

    def _check_step(self, k: int) -> None:
        if not 1 <= k <= self.n_steps:
            raise ValueError(f"step k must be in 1..{self.n_steps}, got {k}")

    def at(self, k: int) -> FloatArray:
        """Polygons of step ``k`` (1-based), shape (n_obs, 4, 2), covering ``[t_{k-1}, t_k]``."""
        self._check_step(k)
        return self.polygons[k - 1]

    def union(self, t0: float, t1: float) -> FloatArray:
        """Polygons of every step whose interval meets ``[t0, t1]``.

        Parameters
        ----------
        t0, t1 : float
            Time window, s, relative to the perception time, ``t0 <= t1``.

        Returns
        -------
        ndarray, shape (m, 4, 2)
            Their union bounds every obstacle over ``[t0, t1] ∩ [0, t_K]``; ``m`` is
            ``n_obs`` times the number of such steps (0 when there is none).
        """
        if t1 < t0:
            raise ValueError(f"need t0 <= t1, got t0={t0!r}, t1={t1!r}")
        eps = 1e-9 * max(1.0, self.dt)
        start = self.times - self.dt
        mask = (start <= t1 + eps) & (self.times >= t0 - eps)
        return self.polygons[mask].reshape(-1, 4, 2)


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
        ``K`` steps; the first ``min(K, round(short_term_horizon / dt))`` are sound reachable
        boxes, the rest swept long-term particle footprints.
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
    polygons = np.zeros((n_steps, n, 4, 2))
    times = (dt * np.arange(1, n_steps + 1)).astype(np.float64)
    if n > 0 and n_steps > 0:
        states = np.stack([np.asarray(o.state, dtype=float).reshape(4) for o in obs])
        lengths = np.array([float(o.length) for o in obs])
        widths = np.array([float(o.width) for o in obs])
        if n_short > 0:
            lo, hi = reachable_boxes(states, lengths, widths, n_short, dt, cfg)
            polygons[:n_short] = box_polygon(lo, hi)
        if n_steps > n_short:
            t_long = (dt * np.arange(n_short, n_steps + 1)).astype(np.float64)
            for i, o in enumerate(obs):
                pos, heading = _particle_positions(o, t_long)
                polygons[n_short:, i] = _swept_rectangles(pos, heading, lengths[i], widths[i])
    return Occupancy(polygons=polygons, times=times, dt=float(dt), short_term_steps=n_short)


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
    """Monte-Carlo trajectories of the short-term obstacle model, to check :func:`reachable_boxes`.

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
