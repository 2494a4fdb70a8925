"""Configuration and result types of the Frenet planner: :class:`PlannerConfig`, the
rejection codes (:data:`REJECTION_REASONS`), the candidate set :class:`Candidates` and the
trajectory :class:`Plan`.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from safe_tube_env.planning.frenet import FrenetState

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int8]

__all__ = [
    "ACCELERATION",
    "COLLISION",
    "CURVATURE",
    "OFF_ROAD",
    "OK",
    "REJECTION_REASONS",
    "SPEED",
    "TOL",
    "V_EPS",
    "Candidates",
    "Plan",
    "PlannerConfig",
    "make_plan",
]


#: Names of the rejection codes in :attr:`Candidates.reason` (index = code).
REJECTION_REASONS: tuple[str, ...] = (
    "ok",
    "speed",
    "acceleration",
    "curvature",
    "off_road",
    "collision",
    "following",
)
OK, SPEED, ACCELERATION, CURVATURE, OFF_ROAD, COLLISION, FOLLOWING = range(7)
TOL = 1e-6
V_EPS = 1e-9  # speed below which a car counts as standing (as in planning.frenet)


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
        cols = (self.x, self.y, self.v, self.theta)
        out = np.empty((*np.shape(self.x), 4), dtype=np.result_type(*cols))  # np.stack(cols, -1)
        for j in range(4):
            out[..., j] = cols[j]
        return out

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


def make_plan(rows: FloatArray, **fields: object) -> Plan:
    """A :class:`Plan` whose arrays are the rows of ``rows`` (shape (13, N + 1), order
    :data:`_PLAN_ROWS`), with the other fields given."""
    return Plan(**dict(zip(_PLAN_ROWS, rows, strict=True)), **fields)  # type: ignore[arg-type]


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
