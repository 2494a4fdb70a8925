"""Sampling-based Frenet-frame trajectory planner (Werling et al. 2010), fully vectorized.

Candidates are the product of terminal times ``T`` (3–4 s), lateral targets ``d_T`` (lane centres
of the road and offsets sampled across it, plus the current offset) and longitudinal target speeds
``v_T`` (from 0, i.e. stopping, to above the reference speed):

* lateral movement: a quintic ``d(t)`` from the current ``(d, d_dot, d_ddot)`` to ``(d_T, 0, 0)``;
* longitudinal velocity keeping: a quartic ``s(t)`` from ``(s, s_dot, s_ddot)`` to ``s_dot = v_T``,
  ``s_ddot = 0``, with a free end position;
* after ``T`` the terminal state is held (``d = d_T``, ``s_dot = v_T``) up to the horizon
  ``max(T)``, so all candidates share the time grid ``t_k = k dt``, ``k = 0..N``.

The polynomials (the formulas of :mod:`safe_tube_env.planning.polynomials`) are evaluated with
precomputed power bases in one compiled pass, lateral and longitudinal profiles are combined per
candidate, and the Cartesian states follow in closed form (the formulas of
:mod:`safe_tube_env.planning.frenet`). There is no per-candidate Python loop;
the collision check is one compiled (numba) pass with bounding-circle prefilters (per obstacle,
then per polygon; the copies of a long-term footprint on an obstacle's heading-split slots are
checked once) and exact SAT on the close pairs.

Cost (Werling et al. 2010, with the paper's obstacle term):

.. math::

    C = k_{lat} C_{lat} + k_{lon} C_{lon} + k_{obs} s_{obs}, \\quad
    C_{lat} = k_j J_d + k_t T + k_d (d_T - d_{ref})^2 + k_{lane} \\min_i (d_T - d_i)^2, \\quad
    C_{lon} = k_j J_s + k_t T + k_v (v_{ref} - \\dot s_T)^2,

with ``J = int_0^T (third derivative)^2 dt`` in closed form, ``d_i`` the lane centres (the
``k_lane`` term is our addition to Werling's cost: it makes a lane change end at a lane centre
rather than at the smallest offset that clears the obstacle; ``k_lane = 0`` gives Werling's), and
``s_obs = sum_k 1 / max(dist_k, dist_floor)``, ``dist_k`` the distance from the ego centre at
``t_k`` to the nearest occupancy-polygon centroid of step ``k`` (centre distance: cheap, and the
exact overlap test handles safety).

Rejection (first failing check, in this order, see :data:`REJECTION_REASONS`): speed
(``s_dot < 0`` i.e. reversing, or ``v > v_max``), acceleration outside ``[a_min, a_max]``,
curvature ``|kappa| > kappa_max`` (checked where ``v >= curvature_min_speed``; the curvature of a
standing car is undefined), off road (a footprint corner leaves ``[d_min, d_max]``; the footprint's
lateral extent is taken in the Frenet frame as ``d ± (L/2 |sin dtheta| + W/2 cos dtheta)``, exact on
straights, within ``L² kappa_r / 8`` on arcs), collision (the footprint at ``t_k``, ``k >= 1``,
overlaps an occupancy polygon of step ``k`` or ``k + 1``, i.e. of a step interval containing
``t_k``). States at ``t_0`` (the current state) are not checked.

If every candidate is rejected, :meth:`FrenetPlanner.plan` returns the **emergency braking-in-lane
trajectory** of :func:`emergency_stop_plan` with ``feasible=False`` and ``emergency=True`` (and all
candidates with their reasons).

Pure numpy + numba; imports no gymnasium.

The configuration and result types are in :mod:`~safe_tube_env.planning.planner_config`, the
candidate generation in :mod:`~safe_tube_env.planning.candidates`, the collision kernels in
:mod:`~safe_tube_env.planning.collision`; this module holds :class:`FrenetPlanner`, the emergency
braking plan and :func:`first_conflict_steps`.
"""

from __future__ import annotations

from dataclasses import replace

import numba
import numpy as np
from numpy.typing import NDArray

from safe_tube_env.planning.candidates import (
    candidate_profiles,
    cartesian_rows,
    evaluate_candidates,
    linspace,
    rank_candidates,
    unique_sorted_list,
)
from safe_tube_env.planning.collision import (
    EMPTY_OCCUPANCY,
    OccupancyArrays,
    OccupancyCache,
    collision_and_clearance,
    occupancy_arrays,
)
from safe_tube_env.planning.following import Leaders, too_close
from safe_tube_env.planning.frenet import FrenetState
from safe_tube_env.planning.planner_config import (
    COLLISION,
    CURVATURE,
    FOLLOWING,
    OFF_ROAD,
    OK,
    SPEED,
    TOL,
    Candidates,
    Plan,
    PlannerConfig,
    make_plan,
)
from safe_tube_env.planning.planner_config import REJECTION_REASONS as REJECTION_REASONS
from safe_tube_env.planning.polynomials import power_basis
from safe_tube_env.prediction import Occupancy
from safe_tube_env.road.reference_line import Road

FloatArray = NDArray[np.float64]

__all__ = ["FrenetPlanner", "emergency_stop_plan", "first_conflict_steps"]


@numba.njit(cache=True, nogil=True)
def _stop_profiles(
    dt: float,
    n_t: int,
    s0: float,
    v0: float,
    brake: float,
    d0: float,
    d_dot0: float,
    d_ddot0: float,
    s_ddot0: float,
    d_lane: float,
    lateral: bool,
    cruise_time: float = 0.0,
    cruise_accel: float = 0.0,
    v_cap: float = np.inf,
    lateral_length: float = 0.0,
) -> FloatArray:
    """Time grid and Frenet profiles of :func:`emergency_stop_plan`.

    Parameters
    ----------
    dt : float
        Time step, s.
    n_t : int
        Number of grid points ``N + 1``.
    s0, v0 : float
        Current arc length (m) and speed ``max(s_dot, 0)`` (m/s).
    brake : float
        Deceleration ``a_min`` (< 0), m/s².
    d0, d_dot0, d_ddot0, s_ddot0 : float
        Current lateral state and longitudinal acceleration.
    d_lane : float
        Lane centre the lateral quintic ends at, m.
    lateral : bool
        Move to ``d_lane`` (else hold ``d0``).
    cruise_time : float
        Duration of the keep-speed phase before the braking, s (0: brake at once).
    cruise_accel : float
        Acceleration during that phase, m/s² (``>= 0``; 0 keeps the speed).
    v_cap : float
        Speed at which the acceleration of the phase stops, m/s.
    lateral_length : float
        Arc length over which the lateral quintic reaches ``d_lane``, m (``<= 0``: the
        stopping distance from ``v0``).

    Returns
    -------
    ndarray, shape (13, N + 1)
        Rows as in :data:`_PLAN_ROWS`; ``t`` and the Frenet rows (7..12) are filled.
    """
    out = np.zeros((13, n_t))
    tc0 = max(cruise_time, 0.0)
    # the phase before the braking: accelerate at cruise_accel for t_acc <= tc0 s (until v_cap),
    # then keep the speed v1 it reached; the braking starts from v1 at tc0
    t_acc = 0.0
    if cruise_accel > 0.0 and v_cap > v0:
        t_acc = min(tc0, (v_cap - v0) / cruise_accel)
    v1 = v0 + cruise_accel * t_acc
    t_stop = v0 / -brake
    s_end = 0.5 * v0 * t_stop
    t_stop1 = v1 / -brake
    c = np.zeros(6)
    if lateral:
        dp0 = d_dot0 / v0
        dpp0 = (d_ddot0 - dp0 * s_ddot0) / (v0 * v0)
        tt = lateral_length if lateral_length > 0.0 else s_end
        T2 = tt * tt
        T3 = tt * tt * tt
        r0 = d_lane - (d0 + dp0 * tt + 0.5 * dpp0 * T2)
        r1 = 0.0 - (dp0 + dpp0 * tt)
        r2 = 0.0 - dpp0
        c[0] = d0
        c[1] = dp0
        c[2] = 0.5 * dpp0
        c[3] = (10.0 * r0 - 4.0 * r1 * tt + 0.5 * r2 * T2) / T3
        c[4] = (-15.0 * r0 + 7.0 * r1 * tt - r2 * T2) / (T3 * tt)
        c[5] = (6.0 * r0 - 3.0 * r1 * tt + 0.5 * r2 * T2) / (T3 * T2)
    for k in range(n_t):
        t = dt * k
        tb = max(t - tc0, 0.0)  # time spent braking
        if t_acc > 0.0:
            ta = min(t, t_acc)
            tc = min(tb, t_stop1)
            sigma = (
                v0 * ta
                + 0.5 * cruise_accel * (ta * ta)
                + v1 * (min(t, tc0) - ta + tc)
                + 0.5 * brake * (tc * tc)
            )
            if t < tc0:
                sd = v0 + cruise_accel * ta
                sdd = cruise_accel if t < t_acc else 0.0
            else:
                sd = max(v1 + brake * tb, 0.0)
                sdd = brake if (tb < t_stop1 and v1 > 0.0) else 0.0
        else:
            tc = min(tb, t_stop)
            sigma = v0 * (min(t, tc0) + tc) + 0.5 * brake * (tc * tc)
            sd = max(v0 + brake * tb, 0.0)
            sdd = brake if (t >= tc0 and tb < t_stop and v0 > 0.0) else 0.0
        out[0, k] = t
        out[7, k] = s0 + sigma
        out[8, k] = sd
        out[9, k] = sdd
        if lateral:
            sg = min(sigma, lateral_length if lateral_length > 0.0 else s_end)
            p2 = sg * sg
            p3 = sg**3.0
            p4 = sg**4.0
            p5 = sg**5.0
            d_s = c[0] + (c[1] * sg + c[2] * p2 + c[3] * p3 + c[4] * p4 + c[5] * p5)
            dp_s = c[1] + (2.0 * sg * c[2] + 3.0 * p2 * c[3] + 4.0 * p3 * c[4] + 5.0 * p4 * c[5])
            dpp_s = 2.0 * c[2] + (6.0 * sg * c[3] + 12.0 * p2 * c[4] + 20.0 * p3 * c[5])
            out[10, k] = d_s
            out[11, k] = dp_s * sd
            out[12, k] = dpp_s * (sd * sd) + dp_s * sdd
        else:
            out[10, k] = d0
    return out


# The prepared arrays of the occupancies the emergency stops were checked against: a shield step
# verifies several backups against one backup occupancy (and the last resort against the
# step's), which would otherwise be prepared once per call. Keyed on identity (the cache holds
# the occupancies, so their ids cannot be reused); the arrays are only read.
_STOP_OCCUPANCY_CACHE = OccupancyCache(size=4)


@numba.njit(cache=True, nogil=True)
def _stop_check(
    out: FloatArray,
    rx: FloatArray,
    ry: FloatArray,
    rth: FloatArray,
    rk: FloatArray,
    limits: FloatArray,
    half_length: float,
    half_width: float,
    check_collision: bool,
    polygons: FloatArray,
    normals: FloatArray,
    centres: FloatArray,
    radii: FloatArray,
    group_start: NDArray[np.int64],
    group_centre: FloatArray,
    group_radius: FloatArray,
    group_spread: FloatArray,
    margin: float,
    dist_floor: float,
) -> int:
    """Cartesian rows and rejection code of an :func:`emergency_stop_plan` trajectory.

    Fills the rows 1..6 of ``out`` (from :func:`_stop_profiles`) and checks speed, curvature and
    road like :func:`check_arrays` (no acceleration check), then, if ``check_collision`` and
    nothing failed, the occupancy with :func:`collision_and_clearance`.

    Parameters
    ----------
    out : ndarray, shape (13, N + 1)
        Plan rows (:data:`_PLAN_ROWS`).
    rx, ry, rth, rk : ndarray, shape (N + 1,)
        Reference pose and curvature at ``s(t)``.
    limits : ndarray, shape (8,)
        As in :func:`evaluate_candidates`.
    half_length, half_width : float
        Half ego size, m.
    check_collision : bool
        Whether to check the occupancy.
    polygons, normals, centres, radii, group_start, group_centre, group_radius, group_spread
        The occupancy (:func:`occupancy_arrays`).
    margin, dist_floor : float
        See :func:`collision_and_clearance`.

    Returns
    -------
    int
        Rejection code (0 when feasible).
    """
    v_max, k_max, k_speed, d_lo, d_hi, tol = (
        limits[0],
        limits[3],
        limits[4],
        limits[5],
        limits[6],
        limits[7],
    )
    cartesian_rows(out, rx, ry, rth, rk, out[8], out[9], out[10], out[11], out[12])
    bad_speed = False
    bad_kappa = False
    off = False
    for k in range(1, out.shape[1]):
        v = out[3, k]
        if out[8, k] < -tol or v > v_max + tol:
            bad_speed = True
        if abs(out[5, k]) > k_max + tol and v >= k_speed:
            bad_kappa = True
        dth = out[4, k] - rth[k]
        ext = half_length * abs(np.sin(dth)) + half_width * abs(np.cos(dth))
        dd = out[10, k]
        if dd - ext < d_lo - tol or dd + ext > d_hi + tol:
            off = True
    if bad_speed:
        return SPEED
    if bad_kappa:
        return CURVATURE
    if off:
        return OFF_ROAD
    if check_collision:
        collide, _ = collision_and_clearance(
            out[1:2], out[2:3], out[4:5], np.ones(1, dtype=np.bool_), half_length, half_width,
            polygons, normals, centres, radii, group_start, group_centre, group_radius,
            group_spread, margin, dist_floor,
        )  # fmt: skip
        if collide[0]:
            return COLLISION
    return OK


# ---------------------------------------------------------------------------------------- planner
class FrenetPlanner:
    """Werling et al. (2010) sampling planner in the Frenet frame of the road's reference line.

    Parameters
    ----------
    config : PlannerConfig, optional
        Sampling, limits and weights.

    Attributes
    ----------
    occupancy_cache : OccupancyCache
        The prepared arrays of the occupancies :meth:`plan` checked last.
    """

    def __init__(self, config: PlannerConfig | None = None) -> None:
        self.config = PlannerConfig() if config is None else config
        self.occupancy_cache = OccupancyCache()
        cfg = self.config
        n = cfg.n_steps
        self._t = (cfg.dt * np.arange(n + 1)).astype(np.float64)
        T = np.asarray(cfg.terminal_times)
        self._T = T
        tau = np.minimum(self._t[None, :], T[:, None])  # (n_T, N+1): hold after T
        self._tau = tau
        self._rest = self._t[None, :] - tau
        # power bases (n_T, N+1, 6) for the quintic and (n_T, N+1, 5) for the quartic
        self._lat_basis = np.stack([power_basis(tau, 5, r) for r in range(3)])
        self._lon_basis = np.stack([power_basis(tau, 4, r) for r in range(3)])

    # ------------------------------------------------------------------ sampling
    def sample_targets(
        self, ego: FrenetState, road: Road, ego_width: float, reference_speed: float
    ) -> tuple[FloatArray, FloatArray]:
        """Lateral targets ``d_T`` (m) and target speeds ``v_T`` (m/s) of one cycle.

        Returns
        -------
        d_targets : ndarray, shape (n_D,)
            Lane centres, ``n_lateral`` offsets across the band and the current offset (unique).
        v_targets : ndarray, shape (n_V,)
            ``n_speeds`` speeds in ``[0, v_hi]``, the reference speed and the current speed.
        """
        cfg = self.config
        lo = road.d_min + 0.5 * ego_width + cfg.road_margin
        hi = road.d_max - 0.5 * ego_width - cfg.road_margin
        d_samples = [float(z) for z in road.lane_offsets]
        d_samples.append(float(ego.d))
        if cfg.n_lateral > 0 and hi >= lo:
            d_samples.extend(linspace(lo, hi, int(cfg.n_lateral)))
        d_targets = unique_sorted_list(d_samples, 0.05)
        v0 = float(ego.s_dot)
        v_hi = min(cfg.v_max, max(reference_speed, v0) + cfg.speed_margin)
        v_samples = [min(reference_speed, cfg.v_max), min(max(v0, 0.0), cfg.v_max)]
        if cfg.n_speeds > 0:
            v_samples.extend(linspace(0.0, v_hi, int(cfg.n_speeds)))
        v_targets = unique_sorted_list(v_samples, 0.05)
        return d_targets, v_targets

    # ---------------------------------------------------------------------- plan
    def plan(
        self,
        ego_frenet_state: FrenetState,
        occupancy: Occupancy | None,
        road: Road,
        ego_length: float = 5.0,
        ego_width: float = 2.0,
        reference_speed: float | None = None,
        target_offset: float = 0.0,
        following: Leaders | None = None,
    ) -> Plan:
        """Plan one cycle: sample, evaluate, check and rank every candidate.

        Parameters
        ----------
        ego_frenet_state : FrenetState
            Current ego state in the Frenet frame of ``road.reference`` (scalars).
        occupancy : Occupancy or None
            Predicted obstacles, same ``dt`` as the planner (``None``: no obstacles).
        road : Road
            Reference line and drivable band.
        ego_length, ego_width : float, optional
            Ego footprint, m.
        reference_speed : float, optional
            Desired speed ``v_ref``, m/s; default ``road.speed_limit``.
        target_offset : float, optional
            Preferred lateral offset ``d_ref`` in the cost, m (0: the reference lane).
        following : Leaders or None, optional
            Cars ahead to keep the following distance to
            (:func:`~safe_tube_env.planning.following.too_close`); candidates that close in
            beyond it are rejected with the reason ``"following"``. ``None``: no such check.

        Returns
        -------
        Plan
            The cheapest feasible candidate, or (``feasible=False``, ``emergency=True``) the
            braking-in-lane trajectory when every candidate is rejected.
        """
        cfg = self.config
        ego = ego_frenet_state
        v_ref = float(road.speed_limit if reference_speed is None else reference_speed)
        if not np.isfinite(v_ref) or v_ref < 0.0:
            raise ValueError(f"reference_speed must be finite and >= 0, got {v_ref!r}")
        d_t, v_t = self.sample_targets(ego, road, ego_width, v_ref)
        T = self._T
        n_D, n_V = d_t.size, v_t.size

        # lateral quintics (n_T, n_D, 6) and longitudinal quartics (n_T, n_V, 5), evaluated on the
        # grid, with their Werling costs (closed-form jerk integrals), in one compiled pass
        lanes = np.asarray(road.lane_offsets, dtype=float)
        weights = np.array(
            [cfg.k_j, cfg.k_t, cfg.k_d, cfg.k_lane, cfg.k_v, float(target_offset), v_ref]
        )
        lat, lon, c_lat, c_lon = candidate_profiles(
            float(ego.s),
            float(ego.s_dot),
            float(ego.s_ddot),
            float(ego.d),
            float(ego.d_dot),
            float(ego.d_ddot),
            T,
            d_t,
            v_t,
            self._lat_basis,
            self._lon_basis,
            self._rest,
            lanes,
            weights,
        )
        d, d_dot, d_ddot = lat[0], lat[1], lat[2]
        s, s_dot, s_ddot = lon[0], lon[1], lon[2]
        rx, ry, rth, rk = road.reference.evaluate(s)  # (n_T, n_V, N+1)

        # fused conversion + checks over the (n_T, n_D, n_V) product, no per-candidate Python loop
        limits = np.array(
            [
                cfg.v_max,
                cfg.a_min,
                cfg.a_max,
                cfg.kappa_max,
                cfg.curvature_min_speed,
                road.d_min + cfg.road_margin,
                road.d_max - cfg.road_margin,
                TOL,
            ]
        )
        rx, ry, rth, rk = (np.ascontiguousarray(z, dtype=np.float64) for z in (rx, ry, rth, rk))
        x, y, theta, reason = evaluate_candidates(
            rx,
            ry,
            rth,
            rk,
            s_dot,
            s_ddot,
            d,
            d_dot,
            d_ddot,
            limits,
            0.5 * ego_length,
            0.5 * ego_width,
        )
        if following is not None and following.n:
            close = too_close(
                self._t, s, s_dot, d, d_t, following, 0.5 * ego_length, 0.5 * ego_width
            ).reshape(-1)
            reason[close & (reason == OK)] = FOLLOWING
        arr = occupancy_arrays(occupancy, cfg.dt, self.occupancy_cache)
        collide, s_obs = collision_and_clearance(
            x,
            y,
            theta,
            reason == OK,
            0.5 * ego_length,
            0.5 * ego_width,
            arr.polygons,
            arr.normals,
            arr.centres,
            arr.radii,
            arr.group_start,
            arr.group_centre,
            arr.group_radius,
            arr.group_spread,
            cfg.collision_margin,
            cfg.dist_floor,
        )
        # total cost k_lat C_lat + k_lon C_lon + k_obs s_obs, collisions marked in reason
        factors = np.array([cfg.k_lat, cfg.k_lon, cfg.k_obs])
        cost, grid_T, grid_d, grid_v, best = rank_candidates(
            reason, collide, s_obs, c_lat, c_lon, factors, T, d_t, v_t
        )
        cands = Candidates(
            terminal_time=grid_T,
            d_target=grid_d,
            v_target=grid_v,
            cost=cost,
            reason=reason,
            x=x,
            y=y,
        )
        if best < 0:
            backup = emergency_stop_plan(
                ego, road, cfg, occupancy=occupancy, ego_length=ego_length, ego_width=ego_width
            )
            return replace(backup, candidates=cands, feasible=False)
        it, rem = divmod(best, n_D * n_V)
        idd, iv = divmod(rem, n_V)
        rows = np.empty((13, self._t.size))
        rows[0] = self._t
        rows[7] = s[it, iv]
        rows[8] = s_dot[it, iv]
        rows[9] = s_ddot[it, iv]
        rows[10] = d[it, idd]
        rows[11] = d_dot[it, idd]
        rows[12] = d_ddot[it, idd]
        cartesian_rows(
            rows, rx[it, iv], ry[it, iv], rth[it, iv], rk[it, iv],
            rows[8], rows[9], rows[10], rows[11], rows[12],
        )  # fmt: skip
        rows[1] = x[best]  # the candidate's own pose (same formulas)
        rows[2] = y[best]
        rows[4] = theta[best]
        return make_plan(
            rows,
            feasible=True,
            emergency=False,
            cost=float(cost[best]),
            reason=OK,
            candidates=cands,
            best_index=best,
        )


def emergency_stop_plan(
    ego_frenet_state: FrenetState,
    road: Road,
    config: PlannerConfig | None = None,
    occupancy: Occupancy | None = None,
    ego_length: float = 5.0,
    ego_width: float = 2.0,
    cruise_time: float = 0.0,
    cruise_accel: float = 0.0,
    lateral_target: float | None = None,
    lateral_length: float = 0.0,
) -> Plan:
    """Maximum braking along the current lane: the safety shield's backup trajectory.

    Longitudinal: constant deceleration ``a_min`` (``s_ddot = a_min`` until ``s_dot = 0``, then
    standstill; the braking jerk is not limited). Lateral: a quintic in the travelled arc length
    ``sigma = s - s_0`` from the current ``(d, dd/ds, d²d/ds²)`` to the nearest lane centre with
    zero slope, completed at the stopping distance, so the lateral motion ends exactly when the
    car stops and the curvature stays bounded. When the stopping distance is shorter than
    10 m, or the car is almost standing (``s_dot < 1 m/s``), the current offset is held instead.

    With ``cruise_time > 0`` the car first keeps its speed for ``cruise_time`` s and then brakes
    (the shield's *pass, then brake* backup: clearing a crossing lane instead of stopping in
    front of it); the current offset is held throughout. With ``cruise_accel > 0`` that phase
    accelerates at ``cruise_accel`` (up to ``config.v_max``) instead of keeping the speed (the
    *accelerate through, then brake* backup).

    With ``lateral_target`` the lateral quintic ends at that offset instead of the nearest lane
    centre, over ``lateral_length`` m of travel (the arc length a lane-changing plan still
    needs to reach its target lane), also during a keep-speed or accelerating phase: the
    *brake along the planned lane change* backup. It is used when the car moves at least
    1 m/s and ``lateral_length >= 1`` m; otherwise the default lateral motion applies.

    Parameters
    ----------
    ego_frenet_state : FrenetState
        Current ego state.
    road : Road
        Reference line and lanes.
    config : PlannerConfig, optional
        Time grid and ``a_min``.
    occupancy : Occupancy, optional
        When given, the trajectory is also checked for collisions against it. ``feasible`` and
        ``reason`` report the checks of speed, curvature, road and (with an occupancy) collision;
        the acceleration limit is not checked, since the plan brakes at ``a_min`` by construction
        (the lateral motion adds a little to the tangential deceleration).
    ego_length, ego_width : float, optional
        Ego footprint, m.
    cruise_time : float, optional
        Keep-speed phase before the braking, s (``>= 0``).
    cruise_accel : float, optional
        Acceleration of that phase, m/s² (``>= 0``; the caller keeps it within what the car can
        track, the acceleration limit is not checked).
    lateral_target : float or None, optional
        Lateral offset the backup moves to, m (``None``: the nearest lane centre).
    lateral_length : float, optional
        Arc length of that lateral move, m (used with ``lateral_target``).

    Returns
    -------
    Plan
        ``emergency=True``, ``cost=inf``, ``candidates=None``.

    Raises
    ------
    ValueError
        If ``cruise_time`` or ``cruise_accel`` is negative or not finite.
    """
    if not np.isfinite(cruise_time) or cruise_time < 0.0:
        raise ValueError(f"cruise_time must be a finite duration >= 0 s, got {cruise_time!r}")
    if not np.isfinite(cruise_accel) or cruise_accel < 0.0:
        raise ValueError(
            f"cruise_accel must be a finite acceleration >= 0 m/s², got {cruise_accel!r}"
        )
    if lateral_target is not None and not (
        np.isfinite(lateral_target) and np.isfinite(lateral_length)
    ):
        raise ValueError(
            "lateral_target and lateral_length must be finite, "
            f"got {lateral_target!r} and {lateral_length!r}"
        )
    cfg = PlannerConfig() if config is None else config
    ego = ego_frenet_state
    v0 = max(float(ego.s_dot), 0.0)
    brake = float(cfg.a_min)
    s_end = 0.5 * v0 * (v0 / -brake)
    d0 = float(ego.d)
    lanes = road.lane_offsets
    d_lane = float(lanes[0])
    for lane in lanes:  # nearest lane centre (the first of equally near ones)
        if abs(float(lane) - d0) < abs(d_lane - d0):
            d_lane = float(lane)
    lateral = v0 >= 1.0 and s_end >= 10.0 and cruise_time == 0.0
    lat_len = 0.0
    if lateral_target is not None and v0 >= 1.0 and lateral_length >= 1.0:
        d_lane, lat_len, lateral = float(lateral_target), float(lateral_length), True
    rows = _stop_profiles(
        float(cfg.dt),
        cfg.n_steps + 1,
        float(ego.s),
        v0,
        brake,
        d0,
        float(ego.d_dot),
        float(ego.d_ddot),
        float(ego.s_ddot),
        d_lane,
        lateral,
        float(cruise_time),
        float(cruise_accel) if cruise_time > 0.0 else 0.0,
        float(cfg.v_max),
        lat_len,
    )
    rx, ry, rth, rk = (
        np.ascontiguousarray(z, dtype=np.float64) for z in road.reference.evaluate(rows[7])
    )
    limits = np.array(
        [
            cfg.v_max,
            cfg.a_min,
            cfg.a_max,
            cfg.kappa_max,
            cfg.curvature_min_speed,
            road.d_min + cfg.road_margin,
            road.d_max - cfg.road_margin,
            TOL,
        ]
    )
    arr = (
        occupancy_arrays(occupancy, cfg.dt, _STOP_OCCUPANCY_CACHE)
        if occupancy is not None
        else EMPTY_OCCUPANCY
    )
    reason = _stop_check(
        rows, rx, ry, rth, rk, limits, 0.5 * ego_length, 0.5 * ego_width,
        occupancy is not None, arr.polygons, arr.normals, arr.centres, arr.radii,
        arr.group_start, arr.group_centre, arr.group_radius, arr.group_spread,
        cfg.collision_margin, cfg.dist_floor,
    )  # fmt: skip
    return make_plan(
        rows,
        feasible=reason == OK,
        emergency=True,
        cost=float("inf"),
        reason=reason,
        candidates=None,
        best_index=-1,
    )


def first_conflict_steps(
    plan: Plan,
    occupancy: Occupancy,
    ego_length: float = 5.0,
    ego_width: float = 2.0,
    config: PlannerConfig | None = None,
) -> NDArray[np.int64]:
    """The first plan step at which the footprint meets each obstacle's occupancy.

    The collision test is the planner's (:func:`collision_and_clearance`: the footprint at
    ``t_k`` against the occupancy of steps ``k`` and ``k + 1``, with ``config``'s
    ``collision_margin``), applied to one obstacle at a time. A plan's prefix ``t_0..t_k``
    meets an obstacle iff some step ``<= k`` does, so the first step is found by bisection on
    the prefix length. The safety shield ranks plans that all collide with it (the least bad
    last resort).

    Parameters
    ----------
    plan : Plan
        Trajectory on the grid ``t_k = k dt``, ``k = 0..N``.
    occupancy : Occupancy
        Predicted occupancy, with ``config.dt`` steps.
    ego_length, ego_width : float, optional
        Footprint checked along the plan, m (the caller adds its margins).
    config : PlannerConfig, optional
        Supplies ``dt``, ``collision_margin`` and ``dist_floor``.

    Returns
    -------
    ndarray of int64, shape (occupancy.n_obstacles,)
        For obstacle ``i``, the first step ``k`` in ``1..N`` whose footprint meets its
        occupancy, or ``N + 1`` if none does (a later first conflict is a larger number).

    Raises
    ------
    ValueError
        If the occupancy's step differs from ``config.dt``.
    """
    cfg = PlannerConfig() if config is None else config
    n_t = int(plan.t.shape[0])
    out = np.full(occupancy.n_obstacles, n_t, dtype=np.int64)
    pose = (
        np.ascontiguousarray(plan.x, dtype=np.float64)[None],
        np.ascontiguousarray(plan.y, dtype=np.float64)[None],
        np.ascontiguousarray(plan.theta, dtype=np.float64)[None],
    )
    active = np.ones(1, dtype=np.bool_)
    for i in range(occupancy.n_obstacles):
        arr = occupancy_arrays(occupancy.select([i]), cfg.dt)

        def meets(k: int, arr: OccupancyArrays = arr) -> bool:
            x, y, th = (np.ascontiguousarray(p[:, : k + 1]) for p in pose)
            collide, _ = collision_and_clearance(
                x, y, th, active, 0.5 * ego_length, 0.5 * ego_width, arr.polygons,
                arr.normals, arr.centres, arr.radii, arr.group_start, arr.group_centre,
                arr.group_radius, arr.group_spread, cfg.collision_margin, cfg.dist_floor,
            )  # fmt: skip
            return bool(collide[0])

        if n_t < 2 or not meets(n_t - 1):
            continue
        lo, hi = 0, n_t - 1  # the prefix to lo is clear, the one to hi meets the obstacle
        while hi - lo > 1:
            mid = (lo + hi) // 2
            if meets(mid):
                hi = mid
            else:
                lo = mid
        out[i] = hi
    return out
