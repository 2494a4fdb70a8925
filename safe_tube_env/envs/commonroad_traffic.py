"""Replay of recorded CommonRoad road users, and the scenario's goal and fault rules.

:class:`ReplayTraffic` has the interface of :class:`safe_tube_env.envs.traffic.Traffic` (the env
steps either). It is non-reactive: every road user follows its recording whatever the ego does.

Time grid
    The env steps at ``dt`` (0.05 s); the file records at ``time_step_size`` (0.1 s or 0.2 s), an
    integer multiple ``r`` of ``dt`` (checked to 1e-9 relative, else ``ValueError``). The replay
    counts env steps ``n`` as an integer, so recorded step ``k`` is env step ``n = k r`` exactly,
    with no accumulated floating-point time: there a road user's state *is* the recorded one (the
    same floats). Between recorded steps, position, speed and (unwrapped) heading are linearly
    interpolated, ``(1 - f) x_k + f x_{k+1}`` with ``f = (n mod r) / r``.

Presence
    A dynamic road user exists from its first to its last recorded step (CommonRoad's
    convention); outside that window it waits far outside every sensor range
    (:func:`~safe_tube_env.envs.commonroad_scenario.far_position`), so it is neither perceived
    nor hit. A static obstacle stands at its initial state for the whole episode.

Fault
    :func:`collision_at_fault`: a collision is the ego's fault unless a recorded vehicle drove
    into an ego that was standing (``v <= STANDING_SPEED``) or braking at the comfort limit or
    harder (true acceleration over the step ``<= -COMFORT_BRAKE``), with its footprint inside one
    lane of the route's corridor (a lanelet with its predecessors and successors: "in its
    lane"), and the other car's speed toward the ego exceeded the
    ego's speed toward it.

Imports no gymnasium.
"""

from __future__ import annotations

import math

import numpy as np
from highway_env.road.road import Road as HwRoad
from highway_env.road.road import RoadNetwork
from numpy.typing import NDArray

from safe_tube_env.envs.commonroad_scenario import (
    CommonRoadEpisode,
    far_position,
    goal_reached,
    points_in_polygon,
    predecessors,
    successors,
)
from safe_tube_env.geometry.shapes import polygons_overlap, rectangle_corners
from safe_tube_env.road.reference_line import ReferenceLine

FloatArray = NDArray[np.float64]

__all__ = [
    "COMFORT_BRAKE",
    "STANDING_SPEED",
    "GoalStatus",
    "ReplayTraffic",
    "collision_at_fault",
    "steps_per_record",
]

COMFORT_BRAKE = 3.0
"""Comfortable deceleration limit, m/s²: an ego braking at least this hard is not at fault when
a recorded car runs into it."""
STANDING_SPEED = 0.05
"""An ego at or below this speed is standing, m/s."""


def steps_per_record(time_step_size: float, dt: float) -> int:
    """Number ``r`` of env steps per recorded step, ``time_step_size = r dt`` exactly.

    Raises
    ------
    ValueError
        If ``time_step_size`` is not an integer multiple of ``dt``.
    """
    ratio = time_step_size / dt
    r = round(ratio)
    if r < 1 or abs(ratio - r) > 1e-9 * max(1.0, ratio):
        raise ValueError(
            f"the scenario's time step {time_step_size} s is not an integer multiple of the "
            f"env's dt = {dt} s"
        )
    return int(r)


class ReplayTraffic:
    """Recorded road users of a CommonRoad episode (see the module docstring).

    Parameters
    ----------
    episode : CommonRoadEpisode
    dt : float
        The env's step, s.
    """

    def __init__(self, episode: CommonRoadEpisode, dt: float) -> None:
        self.episode = episode
        self.dt = float(dt)
        self.ratio = steps_per_record(episode.time_step_size, dt)
        self.users = episode.users
        self._sizes = np.array([[u.length, u.width] for u in self.users], dtype=float).reshape(
            -1, 2
        )
        self.road = HwRoad(network=RoadNetwork(), vehicles=[])
        self.n = 0
        self._ego = np.asarray(episode.spec.ego_start, dtype=float)
        self._states = self.states_at(0)

    @property
    def time_step(self) -> float:
        """Current time in recorded steps (a multiple of ``1 / ratio``)."""
        return self.n / self.ratio

    def set_ego(self, state: FloatArray) -> None:
        """Remember the true ego state (the replay does not react to it)."""
        self._ego = np.asarray(state, dtype=float).copy()

    def step(self, dt: float, decide: bool = True) -> None:
        """Advance by one env step (``dt`` must be the env's).

        Raises
        ------
        ValueError
            If ``dt`` differs from the step this replay was built for.
        """
        if abs(dt - self.dt) > 1e-12:
            raise ValueError(f"the replay steps by dt = {self.dt} s, got {dt}")
        self.n += 1
        self._states = self.states_at(self.n)

    def present(self, n: int) -> NDArray[np.bool_]:
        """Which road users are in the scene at env step ``n``, shape (m,)."""
        k, rem = divmod(n, self.ratio)
        out = np.empty(len(self.users), dtype=bool)
        for i, u in enumerate(self.users):
            if u.role == "static":
                out[i] = True
            else:
                out[i] = u.first_step <= k and (k < u.last_step or (k == u.last_step and rem == 0))
        return out

    def states_at(self, n: int) -> FloatArray:
        """States ``[p_x, p_y, v, theta]`` of every road user at env step ``n``, shape (m, 4).

        At ``n = k r`` the recorded state of step ``k`` itself; between, the linear
        interpolation; road users not in the scene at :func:`far_position`.
        """
        k, rem = divmod(n, self.ratio)
        out = np.empty((len(self.users), 4))
        for i, u in enumerate(self.users):
            if u.role == "static":
                row = u.states[0].copy()
                row[2] = 0.0
            elif u.first_step <= k < u.last_step or (k == u.last_step and rem == 0):
                j = k - u.first_step
                if rem == 0:
                    row = u.states[j].copy()
                else:
                    f = rem / self.ratio
                    row = (1.0 - f) * u.states[j] + f * u.states[j + 1]
            else:
                row = np.array([*far_position(i), 0.0, 0.0])
            if np.any(u.offset != 0.0):  # shape centre off the recorded reference point
                c, s = math.cos(row[3]), math.sin(row[3])
                row[0] += c * u.offset[0] - s * u.offset[1]
                row[1] += s * u.offset[0] + c * u.offset[1]
            out[i] = row
        return out

    def states(self) -> FloatArray:
        """True states of the road users now, shape (m, 4) (a copy)."""
        return self._states.copy()

    def sizes(self) -> FloatArray:
        """Footprints ``[length, width]``, shape (m, 2) (a copy)."""
        return self._sizes.copy()

    def lane_of(self, i: int) -> ReferenceLine | None:
        """Centre line of the map lane road user ``i`` is in at the last recorded step (the
        lanelet containing its recorded position, best aligned with its heading, and its
        successors), ``None`` off the lanes or for a static obstacle."""
        u = self.users[i]
        if u.role == "static" or self.episode.lanes is None:
            return None
        j = self.n // self.ratio - u.first_step
        if not 0 <= j < len(u.lanelets):
            return None
        lid = u.lanelets[j]
        return None if lid is None else self.episode.lanes.line(lid)


class GoalStatus:
    """Tracks the planning problem's goal over an episode.

    Parameters
    ----------
    episode : CommonRoadEpisode
    """

    def __init__(self, episode: CommonRoadEpisode) -> None:
        self.episode = episode
        goal = episode.goal
        self.time_only = not (
            goal.position_shapes
            or goal.position_lanelets
            or goal.orientation is not None
            or goal.velocity is not None
        )
        self.reached_at: float | None = None  # first time step at which the conditions held
        self.reached_in_interval_at: float | None = None

    def update(self, state: FloatArray, time_step: float) -> tuple[bool, bool]:
        """Record the ego's true state at ``time_step`` (recorded steps, may be fractional).

        Returns
        -------
        reached : bool
            The goal's state conditions hold now (a time-only goal: the interval's end is reached).
        in_interval : bool
            ... and ``time_step`` lies in the goal's time interval.
        """
        goal = self.episode.goal
        if self.time_only:
            reached = time_step >= goal.time_step.hi - 1e-9
        else:
            reached = goal_reached(
                goal,
                self.episode.scenario.lanelets,
                state[:2],
                float(state[3]),
                float(state[2]),
            )
        in_interval = reached and goal.time_step.contains(time_step, 1e-9)
        if reached and self.reached_at is None:
            self.reached_at = time_step
        if in_interval and self.reached_in_interval_at is None:
            self.reached_in_interval_at = time_step
        return reached, in_interval


def collision_at_fault(
    episode: CommonRoadEpisode,
    ego: FloatArray,
    ego_prev: FloatArray,
    dt: float,
    ego_length: float,
    ego_width: float,
    states: FloatArray,
    sizes: FloatArray,
) -> bool:
    """Whether the ego is at fault for its collision now (see the module docstring).

    Parameters
    ----------
    episode : CommonRoadEpisode
    ego, ego_prev : ndarray, shape (4,)
        True ego state now and one step earlier.
    dt : float
        Step, s.
    ego_length, ego_width : float
        m.
    states, sizes : ndarray, shape (m, 4), (m, 2)
        Road users now.
    """
    accel = (float(ego[2]) - float(ego_prev[2])) / dt
    standing = float(ego[2]) <= STANDING_SPEED
    if not (standing or accel <= -COMFORT_BRAKE + 1e-9):
        return True
    fp = rectangle_corners(ego[:2], ego[3], ego_length, ego_width)
    if not _in_one_lane(episode, fp):
        return True
    cars = rectangle_corners(states[:, :2], states[:, 3], sizes[:, 0], sizes[:, 1])
    hit = np.flatnonzero(polygons_overlap(fp[None], cars))
    if not len(hit):
        return True
    for i in hit.tolist():
        o = states[i]
        u = ego[:2] - o[:2]
        norm = float(np.hypot(*u))
        if norm < 1e-9:
            return True
        u = u / norm
        other_toward = float(o[2]) * (math.cos(o[3]) * u[0] + math.sin(o[3]) * u[1])
        ego_toward = -float(ego[2]) * (math.cos(ego[3]) * u[0] + math.sin(ego[3]) * u[1])
        if other_toward <= max(ego_toward, 0.0):
            return True
    return False


def _in_one_lane(episode: CommonRoadEpisode, footprint: FloatArray) -> bool:
    """Whether every corner of ``footprint`` (4, 2) lies in one lane of the corridor: a corridor
    lanelet together with its predecessors and successors (a footprint may span the joint of two
    successive lanelets of its lane, not a lane marking)."""
    sc = episode.scenario
    for lid in episode.road.lanelets:
        lane = [lid, *predecessors(sc, lid), *successors(sc, lid)]
        inside = np.zeros(len(footprint), dtype=bool)
        for j in lane:
            inside |= points_in_polygon(footprint, sc.lanelets[j].polygon, tol=1e-6)
        if bool(np.all(inside)):
            return True
    return False
