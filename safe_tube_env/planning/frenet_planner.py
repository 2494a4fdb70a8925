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
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numba
import numpy as np
from numpy.typing import NDArray

from safe_tube_env.planning.frenet import FrenetState
from safe_tube_env.planning.polynomials import power_basis
from safe_tube_env.prediction import Occupancy
from safe_tube_env.road.reference_line import Road

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]
IntArray = NDArray[np.int8]

__all__ = [
    "REJECTION_REASONS",
    "Candidates",
    "FrenetPlanner",
    "Plan",
    "PlannerConfig",
    "emergency_stop_plan",
    "first_conflict_steps",
]

#: Names of the rejection codes in :attr:`Candidates.reason` (index = code).
REJECTION_REASONS: tuple[str, ...] = (
    "ok",
    "speed",
    "acceleration",
    "curvature",
    "off_road",
    "collision",
)
OK, SPEED, ACCELERATION, CURVATURE, OFF_ROAD, COLLISION = range(6)
_TOL = 1e-6
_V_EPS = 1e-9  # speed below which a car counts as standing (as in planning.frenet)


@dataclass(frozen=True)
class PlannerConfig:
    """Sampling, limits and cost weights of the Frenet planner.

    Parameters
    ----------
    dt : float
        Output time step, s (the occupancy must use the same step).
    terminal_times : tuple of float
        Sampled maneuver durations ``T``, s; the horizon is ``max(terminal_times)`` (a multiple of
        ``dt``).
    n_lateral : int
        Offsets sampled uniformly across the drivable band (kept ``W/2 + road_margin`` inside
        its edges), in addition to the lane centres and the current offset.
    n_speeds : int
        Target speeds sampled uniformly in ``[0, min(v_max, max(v_ref, v0) + speed_margin)]``, in
        addition to ``v_ref`` and the current speed.
    speed_margin : float
        How far above the reference (or current) speed the samples reach, m/s.
    v_max, a_min, a_max, kappa_max : float
        Kinematic limits: speed (m/s), tangential acceleration (m/s²), curvature (1/m).
    curvature_min_speed : float
        The curvature limit is checked only where ``v`` is at least this, m/s.
    k_j, k_t, k_d, k_v, k_lat, k_lon, k_obs : float
        Cost weights (Werling et al. 2010; ``k_obs`` the paper's obstacle weight).
    k_lane : float
        Weight of the squared distance of ``d_T`` to the nearest lane centre.
    collision_margin : float
        Extra clearance in the overlap test, m.
    road_margin : float
        The footprint must stay this far inside the road edges, m.
    dist_floor : float
        Lower clip of the centre distance in the obstacle cost, m.
    """

    dt: float = 0.1
    terminal_times: tuple[float, ...] = (3.0, 3.5, 4.0)
    n_lateral: int = 7
    n_speeds: int = 9
    speed_margin: float = 5.0
    v_max: float = 35.0
    a_min: float = -8.0
    a_max: float = 4.0
    kappa_max: float = 0.2
    curvature_min_speed: float = 1.0
    k_j: float = 0.1
    k_t: float = 0.1
    k_d: float = 0.1
    k_lane: float = 1.0
    k_v: float = 1.0
    k_lat: float = 1.0
    k_lon: float = 1.0
    k_obs: float = 1.0
    collision_margin: float = 0.0
    road_margin: float = 0.0
    dist_floor: float = 0.5

    def __post_init__(self) -> None:
        if not np.isfinite(self.dt) or self.dt <= 0.0:
            raise ValueError(f"dt must be a positive number of seconds, got {self.dt!r}")
        times = tuple(float(t) for t in self.terminal_times)
        if not times or not all(np.isfinite(t) and t > 0.0 for t in times):
            raise ValueError(
                f"terminal_times must be positive durations, got {self.terminal_times!r}"
            )
        horizon = max(times)
        if abs(horizon / self.dt - round(horizon / self.dt)) > 1e-6:
            raise ValueError(
                f"max(terminal_times) = {horizon} s must be a multiple of dt = {self.dt} s"
            )
        object.__setattr__(self, "terminal_times", tuple(sorted(set(times))))
        for name in ("n_lateral", "n_speeds"):
            val = getattr(self, name)
            if int(val) != val or val < 0:
                raise ValueError(f"{name} must be an integer >= 0, got {val!r}")
        if self.v_max <= 0.0 or not np.isfinite(self.v_max):
            raise ValueError(f"v_max must be positive and finite, got {self.v_max!r}")
        if not self.a_min < 0.0 < self.a_max:
            raise ValueError(f"need a_min < 0 < a_max, got a_min={self.a_min}, a_max={self.a_max}")
        if self.kappa_max <= 0.0:
            raise ValueError(f"kappa_max must be positive, got {self.kappa_max!r}")
        for name in (
            "speed_margin",
            "curvature_min_speed",
            "k_j",
            "k_t",
            "k_d",
            "k_lane",
            "k_v",
            "k_lat",
            "k_lon",
            "k_obs",
            "collision_margin",
            "road_margin",
        ):
            val = getattr(self, name)
            if not np.isfinite(val) or val < 0.0:
                raise ValueError(f"{name} must be finite and >= 0, got {val!r}")
        if not np.isfinite(self.dist_floor) or self.dist_floor <= 0.0:
            raise ValueError(f"dist_floor must be positive, got {self.dist_floor!r}")

    @property
    def horizon(self) -> float:
        """Planning horizon ``max(terminal_times)``, s."""
        return max(self.terminal_times)

    @property
    def n_steps(self) -> int:
        """Number of steps ``N`` of the time grid ``t_0..t_N``."""
        return round(self.horizon / self.dt)


@dataclass(frozen=True)
class Candidates:
    """Every sampled candidate of one planning cycle, for plots and diagnostics.

    Parameters
    ----------
    terminal_time, d_target, v_target : ndarray, shape (n,)
        Sampling parameters ``T`` (s), ``d_T`` (m), ``v_T`` (m/s).
    cost : ndarray, shape (n,)
        Total cost (``inf`` for rejected candidates).
    reason : ndarray of int8, shape (n,)
        Rejection code, index into :attr:`reason_names` (0 = ``"ok"``).
    x, y : ndarray, shape (n, N + 1)
        Candidate paths, m.
    reason_names : tuple of str
        :data:`REJECTION_REASONS`.
    """

    terminal_time: FloatArray
    d_target: FloatArray
    v_target: FloatArray
    cost: FloatArray
    reason: IntArray
    x: FloatArray
    y: FloatArray
    reason_names: tuple[str, ...] = REJECTION_REASONS

    @property
    def n(self) -> int:
        """Number of candidates."""
        return int(self.cost.shape[0])

    def counts(self) -> dict[str, int]:
        """Number of candidates per rejection reason (``"ok"`` = feasible)."""
        return {
            name: int(np.count_nonzero(self.reason == code))
            for code, name in enumerate(self.reason_names)
        }


@dataclass(frozen=True)
class Plan:
    """A planned trajectory on the grid ``t_k = k dt``, ``k = 0..N``.

    Parameters
    ----------
    t : ndarray, shape (N + 1,)
        Times, s (relative to the planning instant).
    x, y : ndarray, shape (N + 1,)
        Footprint-centre position, m.
    v : ndarray, shape (N + 1,)
        Speed, m/s.
    theta : ndarray, shape (N + 1,)
        Heading, rad.
    kappa : ndarray, shape (N + 1,)
        Curvature, 1/m.
    a : ndarray, shape (N + 1,)
        Tangential acceleration, m/s².
    s, s_dot, s_ddot, d, d_dot, d_ddot : ndarray, shape (N + 1,)
        The Frenet state along the trajectory.
    feasible : bool
        Whether the trajectory passed every check (speed, acceleration, curvature, road,
        collision). ``False`` flags an emergency plan that is the best available, not a verified
        one.
    emergency : bool
        Whether this is the braking-in-lane backup of :func:`emergency_stop_plan`.
    cost : float
        Cost of the chosen candidate (``inf`` for an emergency plan).
    reason : int
        Rejection code of this trajectory itself (0 when feasible).
    candidates : Candidates or None
        Every candidate of the cycle (``None`` for a stand-alone emergency plan).
    best_index : int
        Index of the chosen candidate in :attr:`candidates`, ``-1`` if none.
    """

    t: FloatArray
    x: FloatArray
    y: FloatArray
    v: FloatArray
    theta: FloatArray
    kappa: FloatArray
    a: FloatArray
    s: FloatArray
    s_dot: FloatArray
    s_ddot: FloatArray
    d: FloatArray
    d_dot: FloatArray
    d_ddot: FloatArray
    feasible: bool
    emergency: bool = False
    cost: float = float("inf")
    reason: int = OK
    candidates: Candidates | None = field(default=None, repr=False)
    best_index: int = -1

    def states(self) -> FloatArray:
        """Car states ``[p_x, p_y, v, theta]`` along the plan, shape (N + 1, 4)."""
        return np.stack((self.x, self.y, self.v, self.theta), axis=-1)

    def frenet_state(self, k: int = 0) -> FrenetState:
        """Frenet state at grid index ``k`` (e.g. to re-plan from the previous plan)."""
        return FrenetState(
            s=float(self.s[k]),
            s_dot=float(self.s_dot[k]),
            s_ddot=float(self.s_ddot[k]),
            d=float(self.d[k]),
            d_dot=float(self.d_dot[k]),
            d_ddot=float(self.d_ddot[k]),
        )


# ------------------------------------------------------------------------------- helper functions
def _unique_sorted(values: FloatArray, tol: float) -> FloatArray:
    v = np.sort(np.asarray(values, dtype=float))
    if v.size == 0:
        return v
    keep = np.concatenate(([True], np.diff(v) > tol))
    return v[keep]


def _linspace(lo: float, hi: float, n: int) -> list[float]:
    """``np.linspace(lo, hi, n)`` (the same values) as a list of floats."""
    if n == 1:
        return [lo]
    step = (hi - lo) / (n - 1)
    if step == 0.0:
        return [lo + 0.0 * i for i in range(n)]
    out = [i * step + lo for i in range(n - 1)]
    out.append(hi)
    return out


def _unique_sorted_list(values: list[float], tol: float) -> FloatArray:
    """:func:`_unique_sorted` of a short list of floats."""
    v = sorted(values)
    out = v[:1]
    for i in range(1, len(v)):
        if v[i] - v[i - 1] > tol:
            out.append(v[i])
    return np.array(out, dtype=np.float64)


def _make_plan(rows: FloatArray, **fields: object) -> Plan:
    """A :class:`Plan` whose arrays are the rows of ``rows`` (shape (13, N + 1), order
    :data:`_PLAN_ROWS`), with the other fields given."""
    return Plan(**dict(zip(_PLAN_ROWS, rows, strict=True)), **fields)  # type: ignore[arg-type]


@dataclass(frozen=True)
class _OccupancyArrays:
    """Occupancy polygons prepared for :func:`collision_and_clearance` (see its parameters)."""

    polygons: FloatArray
    normals: FloatArray
    centres: FloatArray
    radii: FloatArray
    group_start: NDArray[np.int64]
    group_centre: FloatArray
    group_radius: FloatArray
    group_spread: FloatArray


def _empty_occupancy_arrays() -> _OccupancyArrays:
    z = np.zeros
    return _OccupancyArrays(
        z((0, 0, 4, 2)), z((0, 0, 4, 2)), z((0, 0, 2)), z((0, 0)),
        z((0, 1), dtype=np.int64), z((0, 0, 2)), z((0, 0)), z((0, 0)),
    )  # fmt: skip


_EMPTY_OCCUPANCY = _empty_occupancy_arrays()
#: Prepared arrays of the most recently used occupancies, newest first:
#: ``(occupancy, its polygons, its owner, arrays)``. Keyed on identity (the occupancy and its two
#: arrays are held, so their ids cannot be reused while cached).
_OCCUPANCY_CACHE: list[tuple[Occupancy, FloatArray, NDArray[np.int64], _OccupancyArrays]] = []
_OCCUPANCY_CACHE_SIZE = 4


def _occupancy_arrays(occupancy: Occupancy | None, dt: float) -> _OccupancyArrays:
    """Polygons, unit edge normals, centroids, radii and per-obstacle groups of an occupancy.

    Within each step, a polygon equal to the previous one of the same obstacle is dropped (the
    long-term particle footprint is repeated on all of an obstacle's ``splits`` slots), and the
    remaining ones are sorted by obstacle: group ``g`` of step ``k + 1`` is
    ``polygons[k, group_start[k, g]:group_start[k, g + 1]]``, the rest of the row is padding.
    Each group gets a bounding circle (``group_centre``, ``group_radius``: it contains all the
    group's vertices) and ``group_spread``, the largest distance of a polygon centroid to
    ``group_centre``. Empty arrays if there is no occupancy.

    The result is cached for the last few occupancies, keyed on the identity of the
    :class:`~safe_tube_env.prediction.Occupancy` and of its ``polygons`` and ``owner`` arrays
    (the safety shield checks several plans against the same prediction per step); an occupancy
    is treated as immutable, so its arrays must not be modified in place after a plan used it.
    The returned arrays are shared between calls and must not be modified.
    """
    if occupancy is None:
        return _EMPTY_OCCUPANCY
    poly = occupancy.polygons
    owner = occupancy.owner
    for entry in _OCCUPANCY_CACHE:
        if entry[0] is occupancy and entry[1] is poly and entry[2] is owner:
            if abs(occupancy.dt - dt) > 1e-9:
                break  # raise below
            return entry[3]
    if poly.shape[0] == 0 or poly.shape[1] == 0:
        return _EMPTY_OCCUPANCY
    if abs(occupancy.dt - dt) > 1e-9:
        raise ValueError(
            f"occupancy step {occupancy.dt} s differs from the planner step {dt} s; "
            "predict with the planner's dt"
        )
    assert owner is not None  # set by Occupancy.__post_init__
    arr = _OccupancyArrays(*_prepare_occupancy_unsorted(poly, np.asarray(owner, dtype=np.int64)))
    _OCCUPANCY_CACHE.insert(0, (occupancy, poly, owner, arr))
    del _OCCUPANCY_CACHE[_OCCUPANCY_CACHE_SIZE:]
    return arr


@numba.njit(cache=True, nogil=True)
def _prepare_occupancy_unsorted(
    polygons: FloatArray, owner: NDArray[np.int64]
) -> tuple[
    FloatArray,
    FloatArray,
    FloatArray,
    FloatArray,
    NDArray[np.int64],
    FloatArray,
    FloatArray,
    FloatArray,
]:
    """:func:`_prepare_occupancy` of polygons in any owner order (stably sorted by owner here).

    Parameters
    ----------
    polygons : ndarray, shape (K, n_polygons, 4, 2)
        Occupancy polygons (``n_polygons >= 1``).
    owner : ndarray of int64, shape (n_polygons,)
        Obstacle index of each polygon, ``0..n_obs-1``.
    """
    n_steps, n_poly = polygons.shape[0], polygons.shape[1]
    n_obs = owner.max() + 1
    grouped = True
    for p in range(1, n_poly):
        if owner[p] < owner[p - 1]:
            grouped = False
            break
    if grouped:  # already sorted by owner (as predict makes it): no copy needed
        return _prepare_occupancy(np.ascontiguousarray(polygons), owner, n_obs)
    # stable counting sort by owner (== np.argsort(owner, kind="stable"))
    count = np.zeros(n_obs + 1, dtype=np.int64)
    for p in range(n_poly):
        count[owner[p] + 1] += 1
    for g in range(n_obs):
        count[g + 1] += count[g]
    order = np.empty(n_poly, dtype=np.int64)
    for p in range(n_poly):
        order[count[owner[p]]] = p
        count[owner[p]] += 1
    poly = np.empty((n_steps, n_poly, 4, 2))
    sorted_owner = np.empty(n_poly, dtype=np.int64)
    for q in range(n_poly):
        sorted_owner[q] = owner[order[q]]
    for k in range(n_steps):
        for q in range(n_poly):
            p = order[q]
            for v in range(4):
                poly[k, q, v, 0] = polygons[k, p, v, 0]
                poly[k, q, v, 1] = polygons[k, p, v, 1]
    return _prepare_occupancy(poly, sorted_owner, n_obs)


@numba.njit(cache=True, nogil=True)
def _prepare_occupancy(
    polygons: FloatArray, owner: NDArray[np.int64], n_obs: int
) -> tuple[
    FloatArray,
    FloatArray,
    FloatArray,
    FloatArray,
    NDArray[np.int64],
    FloatArray,
    FloatArray,
    FloatArray,
]:
    """Compiled body of :func:`_occupancy_arrays` (``owner`` sorted, every index present)."""
    n_steps, n_poly = polygons.shape[0], polygons.shape[1]
    poly = np.zeros((n_steps, n_poly, 4, 2))
    normals = np.zeros((n_steps, n_poly, 4, 2))
    centres = np.zeros((n_steps, n_poly, 2))
    radii = np.zeros((n_steps, n_poly))
    group_start = np.zeros((n_steps, n_obs + 1), dtype=np.int64)
    group_centre = np.zeros((n_steps, n_obs, 2))
    group_radius = np.zeros((n_steps, n_obs))
    group_spread = np.zeros((n_steps, n_obs))
    for k in range(n_steps):
        q = 0  # kept polygons so far
        for p in range(n_poly):
            g = owner[p]
            if p > 0 and owner[p - 1] == g:
                same = True
                for v in range(4):
                    for d in range(2):
                        if polygons[k, p, v, d] != polygons[k, p - 1, v, d]:
                            same = False
                            break
                    if not same:
                        break
                if same:
                    continue
            cx = 0.0
            cy = 0.0
            for v in range(4):
                poly[k, q, v, 0] = polygons[k, p, v, 0]
                poly[k, q, v, 1] = polygons[k, p, v, 1]
                cx += 0.25 * polygons[k, p, v, 0]
                cy += 0.25 * polygons[k, p, v, 1]
            r = 0.0
            for v in range(4):
                w = (v + 1) % 4
                ex = polygons[k, p, w, 0] - polygons[k, p, v, 0]
                ey = polygons[k, p, w, 1] - polygons[k, p, v, 1]
                norm = np.sqrt(ex * ex + ey * ey)
                if norm <= 0.0:
                    norm = 1.0
                normals[k, q, v, 0] = -ey / norm
                normals[k, q, v, 1] = ex / norm
                dx = polygons[k, p, v, 0] - cx
                dy = polygons[k, p, v, 1] - cy
                r = max(r, np.sqrt(dx * dx + dy * dy))
            centres[k, q, 0] = cx
            centres[k, q, 1] = cy
            radii[k, q] = r
            group_start[k, g + 1] = q + 1
            q += 1
        for g in range(n_obs):  # groups of obstacles without a polygon are empty
            group_start[k, g + 1] = max(group_start[k, g + 1], group_start[k, g])
            lo, hi = group_start[k, g], group_start[k, g + 1]
            if hi == lo:
                continue
            gx = 0.0
            gy = 0.0
            for o in range(lo, hi):
                gx += centres[k, o, 0] / (hi - lo)
                gy += centres[k, o, 1] / (hi - lo)
            spread = 0.0
            reach = 0.0
            for o in range(lo, hi):
                dx = centres[k, o, 0] - gx
                dy = centres[k, o, 1] - gy
                dist = np.sqrt(dx * dx + dy * dy)
                spread = max(spread, dist)
                reach = max(reach, dist + radii[k, o])
            group_centre[k, g, 0] = gx
            group_centre[k, g, 1] = gy
            group_spread[k, g] = spread
            group_radius[k, g] = reach
    return poly, normals, centres, radii, group_start, group_centre, group_radius, group_spread


def _check_arrays(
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
    bad_speed = np.any((s_dot[sl] < -_TOL) | (v[sl] > cfg.v_max + _TOL), axis=-1)
    bad_acc = np.any((a[sl] < cfg.a_min - _TOL) | (a[sl] > cfg.a_max + _TOL), axis=-1)
    bad_acc &= check_acceleration
    bad_kappa = np.any(
        (np.abs(kappa[sl]) > cfg.kappa_max + _TOL) & (v[sl] >= cfg.curvature_min_speed), axis=-1
    )
    ext = half_length * np.abs(np.sin(dtheta[sl])) + half_width * np.abs(np.cos(dtheta[sl]))
    lo = road.d_min + cfg.road_margin
    hi = road.d_max - cfg.road_margin
    off = np.any((d[sl] - ext < lo - _TOL) | (d[sl] + ext > hi + _TOL), axis=-1)
    reason = np.full(bad_speed.shape, OK, dtype=np.int8)
    for code, bad in ((OFF_ROAD, off), (CURVATURE, bad_kappa), (ACCELERATION, bad_acc)):
        reason[bad] = code
    reason[bad_speed] = SPEED
    return reason


# ------------------------------------------------------------------- compiled collision kernel
@numba.njit(cache=True, nogil=True)
def _rect_separated(
    cx: float,
    cy: float,
    c: float,
    s: float,
    hl: float,
    hw: float,
    poly: FloatArray,
    normals: FloatArray,
    margin: float,
) -> bool:
    """SAT: is the oriented rectangle separated (by more than ``margin``) from the quad?"""
    # rectangle corners
    rx = np.empty(4)
    ry = np.empty(4)
    sl = (1.0, 1.0, -1.0, -1.0)
    sw = (-1.0, 1.0, 1.0, -1.0)
    for i in range(4):
        dx = sl[i] * hl
        dy = sw[i] * hw
        rx[i] = cx + dx * c - dy * s
        ry[i] = cy + dx * s + dy * c
    # axes of the rectangle: (c, s) and (-s, c); of the quad: its unit edge normals
    for ax in range(6):
        if ax == 0:
            nx, ny = c, s
        elif ax == 1:
            nx, ny = -s, c
        else:
            nx = normals[ax - 2, 0]
            ny = normals[ax - 2, 1]
        pmin = np.inf
        pmax = -np.inf
        qmin = np.inf
        qmax = -np.inf
        for i in range(4):
            p = rx[i] * nx + ry[i] * ny
            pmin = min(pmin, p)
            pmax = max(pmax, p)
            q = poly[i, 0] * nx + poly[i, 1] * ny
            qmin = min(qmin, q)
            qmax = max(qmax, q)
        if pmax + margin < qmin or qmax + margin < pmin:
            return True
    return False


@numba.njit(cache=True, nogil=True)
def collision_and_clearance(
    x: FloatArray,
    y: FloatArray,
    theta: FloatArray,
    active: BoolArray,
    half_length: float,
    half_width: float,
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
) -> tuple[BoolArray, FloatArray]:
    """Collision flags and the inverse-distance obstacle cost of candidate trajectories.

    The ego footprint at planner time ``t_k`` (``k >= 1``) is tested against the occupancy
    polygons of steps ``k`` and ``k + 1`` (the two step intervals that contain ``t_k``): a
    bounding-circle prefilter per obstacle (group), then per polygon, then exact SAT on the close
    pairs. The arrays come from :func:`_occupancy_arrays`.

    Parameters
    ----------
    x, y, theta : ndarray, shape (n, N + 1)
        Candidate poses at ``t_0..t_N``.
    active : ndarray of bool, shape (n,)
        Candidates to check (others get ``False`` and cost 0).
    half_length, half_width : float
        Half ego size, m.
    polygons : ndarray, shape (K, m, 4, 2)
        Occupancy polygons per step, grouped by obstacle.
    normals : ndarray, shape (K, m, 4, 2)
        Their unit edge normals.
    centres : ndarray, shape (K, m, 2)
        Vertex centroids.
    radii : ndarray, shape (K, m)
        Largest centroid-vertex distances.
    group_start : ndarray of int64, shape (K, G + 1)
        Group ``g`` of step ``k + 1`` is ``polygons[k, group_start[k, g]:group_start[k, g + 1]]``.
    group_centre : ndarray, shape (K, G, 2)
        Centre of a circle containing the group's polygons, m.
    group_radius : ndarray, shape (K, G)
        Its radius, m.
    group_spread : ndarray, shape (K, G)
        Largest distance of a group polygon's centroid to ``group_centre``, m.
    margin : float
        Extra clearance, m.
    dist_floor : float
        Lower clip of the centre distance in the inverse-distance cost, m.

    Returns
    -------
    collide : ndarray of bool, shape (n,)
    s_obs : ndarray, shape (n,)
        ``sum_k 1 / max(dist_k, dist_floor)`` with ``dist_k`` the distance from the ego centre to
        the nearest occupancy-polygon centroid of step ``k`` (0 without obstacles; for a
        colliding candidate, the partial sum up to its first collision).
    """
    n, n_t = x.shape
    n_steps = polygons.shape[0]
    n_groups = group_start.shape[1] - 1
    r_ego = np.sqrt(half_length * half_length + half_width * half_width)
    collide = np.zeros(n, dtype=np.bool_)
    s_obs = np.zeros(n)
    for i in range(n):
        if not active[i]:
            continue
        total = 0.0
        hit = False
        for k in range(1, n_t):
            cx = x[i, k]
            cy = y[i, k]
            c = np.cos(theta[i, k])
            s = np.sin(theta[i, k])
            if k <= n_steps and n_groups > 0:
                best = np.inf  # nearest centroid distance
                for g in range(n_groups):
                    gx = cx - group_centre[k - 1, g, 0]
                    gy = cy - group_centre[k - 1, g, 1]
                    if np.sqrt(gx * gx + gy * gy) - group_spread[k - 1, g] >= best:
                        continue  # no centroid of this group is nearer
                    for o in range(group_start[k - 1, g], group_start[k - 1, g + 1]):
                        dx = cx - centres[k - 1, o, 0]
                        dy = cy - centres[k - 1, o, 1]
                        best = min(best, np.sqrt(dx * dx + dy * dy))
                total += 1.0 / max(best, dist_floor)
            for j in (k - 1, k):  # 0-based indices of steps k and k + 1
                if j >= n_steps:
                    continue
                for g in range(n_groups):
                    gx = cx - group_centre[j, g, 0]
                    gy = cy - group_centre[j, g, 1]
                    reach = r_ego + group_radius[j, g] + margin
                    if gx * gx + gy * gy > reach * reach:
                        continue
                    for o in range(group_start[j, g], group_start[j, g + 1]):
                        dx = cx - centres[j, o, 0]
                        dy = cy - centres[j, o, 1]
                        reach = r_ego + radii[j, o] + margin
                        if dx * dx + dy * dy > reach * reach:
                            continue
                        if not _rect_separated(
                            cx, cy, c, s, half_length, half_width, polygons[j, o], normals[j, o],
                            margin,
                        ):  # fmt: skip
                            hit = True
                            break
                    if hit:
                        break
                if hit:
                    break
            if hit:
                break
        collide[i] = hit
        s_obs[i] = total
    return collide, s_obs


@numba.njit(cache=True, nogil=True)
def _evaluate_candidates(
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

    Same formulas as :func:`safe_tube_env.planning.frenet._frenet_to_cartesian_arrays` and the
    same checks, in the same priority, as :func:`_check_arrays` (which the tests compare with).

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
def _candidate_profiles(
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
def _rank_candidates(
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
def _cartesian_rows(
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
    """:func:`~safe_tube_env.planning.frenet._frenet_to_cartesian_arrays` of one trajectory.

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
        if v > _V_EPS:
            out[5, k] = (A * P_n - B * P_t) / v**3.0
            out[6, k] = (A * P_t + B * P_n) / v
        else:
            out[5, k] = 0.0
            out[6, k] = P_t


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
    road like :func:`_check_arrays` (no acceleration check), then, if ``check_collision`` and
    nothing failed, the occupancy with :func:`collision_and_clearance`.

    Parameters
    ----------
    out : ndarray, shape (13, N + 1)
        Plan rows (:data:`_PLAN_ROWS`).
    rx, ry, rth, rk : ndarray, shape (N + 1,)
        Reference pose and curvature at ``s(t)``.
    limits : ndarray, shape (8,)
        As in :func:`_evaluate_candidates`.
    half_length, half_width : float
        Half ego size, m.
    check_collision : bool
        Whether to check the occupancy.
    polygons, normals, centres, radii, group_start, group_centre, group_radius, group_spread
        The occupancy (:func:`_occupancy_arrays`).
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
    _cartesian_rows(out, rx, ry, rth, rk, out[8], out[9], out[10], out[11], out[12])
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


#: Row order of the ``(13, N + 1)`` blocks the kernels fill, as :class:`Plan` fields.
_PLAN_ROWS: tuple[str, ...] = (
    "t",
    "x",
    "y",
    "v",
    "theta",
    "kappa",
    "a",
    "s",
    "s_dot",
    "s_ddot",
    "d",
    "d_dot",
    "d_ddot",
)


# ---------------------------------------------------------------------------------------- planner
class FrenetPlanner:
    """Werling et al. (2010) sampling planner in the Frenet frame of the road's reference line.

    Parameters
    ----------
    config : PlannerConfig, optional
        Sampling, limits and weights.
    """

    def __init__(self, config: PlannerConfig | None = None) -> None:
        self.config = PlannerConfig() if config is None else config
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
            d_samples.extend(_linspace(lo, hi, int(cfg.n_lateral)))
        d_targets = _unique_sorted_list(d_samples, 0.05)
        v0 = float(ego.s_dot)
        v_hi = min(cfg.v_max, max(reference_speed, v0) + cfg.speed_margin)
        v_samples = [min(reference_speed, cfg.v_max), min(max(v0, 0.0), cfg.v_max)]
        if cfg.n_speeds > 0:
            v_samples.extend(_linspace(0.0, v_hi, int(cfg.n_speeds)))
        v_targets = _unique_sorted_list(v_samples, 0.05)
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
        lat, lon, c_lat, c_lon = _candidate_profiles(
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
                _TOL,
            ]
        )
        rx, ry, rth, rk = (np.ascontiguousarray(z, dtype=np.float64) for z in (rx, ry, rth, rk))
        x, y, theta, reason = _evaluate_candidates(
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
        arr = _occupancy_arrays(occupancy, cfg.dt)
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
        cost, grid_T, grid_d, grid_v, best = _rank_candidates(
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
        _cartesian_rows(
            rows, rx[it, iv], ry[it, iv], rth[it, iv], rk[it, iv],
            rows[8], rows[9], rows[10], rows[11], rows[12],
        )  # fmt: skip
        rows[1] = x[best]  # the candidate's own pose (same formulas)
        rows[2] = y[best]
        rows[4] = theta[best]
        return _make_plan(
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
            _TOL,
        ]
    )
    arr = _occupancy_arrays(occupancy, cfg.dt) if occupancy is not None else _EMPTY_OCCUPANCY
    reason = _stop_check(
        rows, rx, ry, rth, rk, limits, 0.5 * ego_length, 0.5 * ego_width,
        occupancy is not None, arr.polygons, arr.normals, arr.centres, arr.radii,
        arr.group_start, arr.group_centre, arr.group_radius, arr.group_spread,
        cfg.collision_margin, cfg.dist_floor,
    )  # fmt: skip
    return _make_plan(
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
        arr = _occupancy_arrays(occupancy.select([i]), cfg.dt)

        def meets(k: int, arr: _OccupancyArrays = arr) -> bool:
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
