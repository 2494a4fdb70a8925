"""One CommonRoad file as a SafeTube episode: route, road, goal and recorded road users.

Imports no gymnasium.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from safe_tube_env.envs.commonroad_scenario.lanelet_graph import (
    LaneMatcher,
    backbone_chain,
    find_route,
    initial_lanelet,
    lanelets_containing,
    opposite_direction_neighbours,
    predecessors,
    same_direction_neighbours,
)
from safe_tube_env.envs.commonroad_scenario.lanelet_road import (
    LaneletRoad,
    drivable_band,
    entry_apron,
)
from safe_tube_env.envs.commonroad_scenario.polylines import (
    FIT_LOOKAHEAD,
    crop_polyline,
    fit_reference_line,
    join_polylines,
    points_in_polygon,
    wrap_angle,
)
from safe_tube_env.envs.scenarios import RoadSpec, ScenarioSpec, TrafficCar
from safe_tube_env.prediction import PredictionConfig
from safe_tube_env.road.commonroad import (
    Circle,
    DynamicObstacle,
    Lanelet,
    Polygon,
    Rectangle,
    Scenario,
    Shape,
    State,
    read_scenario,
)
from safe_tube_env.road.reference_line import ReferenceLine

FloatArray = NDArray[np.float64]

__all__ = [
    "RECORDED_TRAFFIC_PREDICTION",
    "CommonRoadEpisode",
    "RecordedUser",
    "build_commonroad",
    "far_position",
    "goal_reached",
    "load_commonroad",
]

RECORDED_TRAFFIC_PREDICTION = PredictionConfig(
    state_uncertainty=(0.2, 0.2, 6.2, 0.1),
    omega_max=1.6,
)
"""The prediction's traffic model widened for recorded drivers (``docs/commonroad.md``).

The default model (``PredictionConfig()``: speed known to 0.2 m/s, yaw rate at most 0.5 rad/s,
acceleration in [-8, 4] m/s²) is violated by the recordings: on the NGSIM Lankershim file 183 of
12172 checked (road user, step) pairs left the short-term set, 3 / 6185 on the A9 motorway, 2 /
16914 on US-101 and 1 / 1068 on the tutorial. The causes, measured on the files: the recorded
``velocity`` differs from the speed of the recorded positions by up to 5.77 m/s (NGSIM's speed
noise; 1.69 m/s on A9, 1.31 m/s on the tutorial's lane change) and drivers turning at the
Lankershim intersection reach 1.51 rad/s (US-101 0.99 rad/s). The perceived speed is therefore
trusted to 0.2 + 6.0 m/s and the yaw rate bounded by 1.6 rad/s; both bounds cover the worst value
measured in any file, and with them no checked pair of any file leaves its set."""
_FAR = 1.0e6  # where a road user waits while it is not in the scene (outside any sensor range)


@dataclass(frozen=True, eq=False)
class RecordedUser:
    """One obstacle of the file on the scenario's time grid.

    Parameters
    ----------
    id : int
    type : str
    role : {"static", "dynamic"}
    first_step : int
        Time step of its first state.
    lanelets : tuple of int or None
        The lanelet it is in at each recorded state (``None``: on none, or across the lanes).
    states : ndarray, shape (m, 4)
        ``[p_x, p_y, v, theta]`` at steps ``first_step .. first_step + m - 1`` (m, m, m/s, rad;
        the midpoints of interval values, theta unwrapped along the trajectory).
    length, width : float
        Footprint (the bounding rectangle of its shape in its own frame), m.
    offset : ndarray, shape (2,)
        Centre of that rectangle in the obstacle's frame, m (0 for centred shapes).
    """

    id: int
    type: str
    role: str
    first_step: int
    states: FloatArray
    length: float
    width: float
    offset: FloatArray
    lanelets: tuple[int | None, ...] = ()

    @property
    def last_step(self) -> int:
        """Time step of its last state."""
        return self.first_step + len(self.states) - 1


@dataclass(frozen=True, eq=False)
class CommonRoadEpisode:
    """Everything the env takes from one CommonRoad file.

    Parameters
    ----------
    scenario : Scenario
    spec : ScenarioSpec
        The env's episode description (one road: the route; one entry per road user).
    road : LaneletRoad
    users : tuple of RecordedUser
    end_step : int
        Last time step of the episode (the later of the last recorded state and the goal's
        time interval end).
    goal : State
        The planning problem's first goal state.
    goal_lanelets : tuple of int
    initial_lanelet : int
    fit_error : float
        Largest distance between the backbone centre line and the fitted reference, m.
    lanes : LaneMatcher
        The road users' map lanes.
    """

    scenario: Scenario
    spec: ScenarioSpec
    road: LaneletRoad
    users: tuple[RecordedUser, ...]
    end_step: int
    goal: State
    goal_lanelets: tuple[int, ...]
    initial_lanelet: int
    fit_error: float
    lanes: LaneMatcher | None = None

    @property
    def time_step_size(self) -> float:
        """Scenario time step, s."""
        return self.scenario.time_step_size


def _shape_box(shapes: tuple[Shape, ...]) -> tuple[float, float, FloatArray]:
    """Length, width and centre of the axis-aligned (own-frame) bounding box of shapes."""
    pts: list[FloatArray] = []
    for sh in shapes:
        if isinstance(sh, Rectangle):
            pts.append(sh.vertices())
        elif isinstance(sh, Circle):
            c = np.asarray(sh.center, dtype=float)
            r = sh.radius
            pts.append(np.array([c - r, c + r]))
        elif isinstance(sh, Polygon):
            pts.append(np.asarray(sh.vertices, dtype=float))
    allp = np.concatenate(pts)
    lo, hi = allp.min(axis=0), allp.max(axis=0)
    return float(hi[0] - lo[0]), float(hi[1] - lo[1]), 0.5 * (lo + hi)


def _recorded_user(ob: DynamicObstacle, path: str, matcher: LaneMatcher) -> RecordedUser:
    length, width, offset = _shape_box(ob.shape)
    states = ob.states
    steps = [st.time_step for st in states]
    if any(not t.exact for t in steps):
        raise ValueError(f"{path}: obstacle {ob.id} has a state with an uncertain time step")
    first = int(steps[0].lo)
    expect = list(range(first, first + len(states)))
    if [int(t.lo) for t in steps] != expect:
        raise ValueError(
            f"{path}: obstacle {ob.id}: trajectory time steps must be consecutive from {first}"
        )
    rows = np.empty((len(states), 4))
    for i, st in enumerate(states):
        rows[i, :2] = st.center
        rows[i, 2] = 0.0 if st.velocity is None else st.velocity.mid
        rows[i, 3] = 0.0 if st.orientation is None else st.orientation.mid
    rows[:, 3] = np.unwrap(rows[:, 3])
    lanes = tuple(matcher.lanelet_at(r[:2], float(r[3])) for r in rows)
    return RecordedUser(ob.id, ob.type, ob.role, first, rows, length, width, offset, lanes)


def goal_reached(
    goal: State,
    lanelets: dict[int, Lanelet],
    position: FloatArray,
    orientation: float,
    velocity: float,
) -> bool:
    """Whether a state meets the goal's position, orientation and velocity conditions.

    The time condition is not checked here. A goal with none of these conditions returns
    ``False`` (it is reached at the end of its time interval, see
    :mod:`safe_tube_env.envs.commonroad_scenario`).
    """
    has_position = bool(goal.position_shapes or goal.position_lanelets)
    if not (has_position or goal.orientation is not None or goal.velocity is not None):
        return False
    pt = np.asarray(position, dtype=float).reshape(1, 2)
    if has_position:
        inside = False
        for sh in goal.position_shapes:
            if isinstance(sh, Rectangle):
                inside |= bool(points_in_polygon(pt, sh.vertices())[0])
            elif isinstance(sh, Circle):
                inside |= bool(np.hypot(*(pt[0] - sh.center)) <= sh.radius)
            else:
                inside |= bool(points_in_polygon(pt, sh.vertices)[0])
        for lid in goal.position_lanelets:
            inside |= bool(points_in_polygon(pt, lanelets[lid].polygon)[0])
        if not inside:
            return False
    if goal.orientation is not None:
        lo, hi = goal.orientation.lo, goal.orientation.hi
        mid = 0.5 * (lo + hi)
        if abs(wrap_angle(orientation - mid)) > 0.5 * (hi - lo) + 1e-12:
            return False
    return not (goal.velocity is not None and not goal.velocity.contains(velocity, 1e-12))


def build_commonroad(
    scenario: Scenario, v_max: float = 30.0, opposite_lanes: bool = True
) -> CommonRoadEpisode:
    """Route, road, goal and road users of a scenario.

    See :mod:`safe_tube_env.envs.commonroad_scenario`.

    Parameters
    ----------
    scenario : Scenario
    v_max : float
        The ego's speed limit, m/s (caps the reference speed and sizes the route ahead).
    opposite_lanes : bool
        The corridor also holds the opposite-direction neighbours of its lanelets (default):
        they are road (CommonRoad's road boundary is the union of the lanelets) and the lane to
        pass a parked car in (``ZAM_Over``). Off, only the same-direction lanes.

    Raises
    ------
    ValueError
        If the file has no planning problem, the ego starts off every lanelet, or the goal is not
        reachable over the lanelet graph.
    """
    if not scenario.planning_problems:
        raise ValueError(f"{scenario.path}: the scenario has no planning problem")
    pp = scenario.planning_problems[0]
    init = pp.initial_state
    assert init.position is not None and init.orientation is not None
    assert init.velocity is not None
    p0 = np.asarray(init.position, dtype=float)
    th0 = float(init.orientation.lo)
    v0 = float(init.velocity.lo)
    goal = pp.goals[0]
    dt_rec = scenario.time_step_size
    start = initial_lanelet(scenario, p0, th0)
    goal_ids: set[int] = set(goal.position_lanelets)
    if goal.position_shapes:
        for lid in lanelets_containing(scenario, goal.center):
            goal_ids.add(lid)
    if goal.position_lanelets or goal.position_shapes:
        if not goal_ids:
            raise ValueError(f"{scenario.path}: no lanelet contains the goal position")
        route = find_route(scenario, start, goal_ids)
    else:
        route = (start,)
    matcher = LaneMatcher(scenario)
    users = tuple(_recorded_user(ob, scenario.path, matcher) for ob in scenario.obstacles)
    last_rec = max((u.last_step for u in users if u.role == "dynamic"), default=0)
    goal_end = goal.time_step.hi if math.isfinite(goal.time_step.hi) else last_rec
    end_step = int(max(last_rec, goal_end))
    t_end = end_step * dt_rec
    ahead = max(60.0, v_max * t_end + 60.0)
    chain = backbone_chain(scenario, route, ahead=ahead, behind=30.0)
    lls = scenario.lanelets
    centre = crop_polyline(
        join_polylines([lls[i].center for i in chain]), p0, behind=30.0, ahead=ahead
    )
    ref, fit_err = fit_reference_line(centre)
    corridor: list[int] = []
    for lid in [*chain, *route]:
        corridor += [lid, *same_direction_neighbours(lls[lid])]
    if opposite_lanes:
        corridor += [o for lid in list(corridor) for o in opposite_direction_neighbours(lls[lid])]
    members: list[int] = list(dict.fromkeys(corridor))
    outlines = tuple(lls[i].polygon for i in members) + tuple(
        entry_apron(lls[i]) for i in members if not predecessors(scenario, i)
    )
    s_start = float(ref.to_frenet(p0)[0])
    s_lo = max(0.0, s_start - 10.0)
    s_hi = ref.length - FIT_LOOKAHEAD
    band = drivable_band(ref, outlines, s_lo, s_hi)
    widths = [
        float(np.median(np.hypot(*(lls[i].left - lls[i].right).T))) for i in chain if i in route
    ] or [float(np.median(np.hypot(*(lls[chain[0]].left - lls[chain[0]].right).T)))]
    lane_width = float(np.median(widths))
    found: list[float] = []
    for lid in members:
        if lid in chain:
            continue
        d_c = float(np.median(ref.to_frenet(lls[lid].center)[1]))
        if band[0] + 0.4 * lane_width <= d_c <= band[1] - 0.4 * lane_width:
            found.append(d_c)
    offsets = {0.0}
    for d_c in sorted(found):  # one centre per lane: neighbours within half a lane merge
        group = [d for d in found if abs(d - d_c) < 0.5 * lane_width]
        offsets.add(round(float(np.mean(group)), 2))
    offsets = {o for o in offsets if o == 0.0 or abs(o) > 0.5 * lane_width}
    merged: list[float] = []
    for o in sorted(offsets):
        if not merged or o - merged[-1] > 0.5 * lane_width:
            merged.append(o)
    offsets = set(merged)
    limits = [float(v) for i in chain if (v := lls[i].speed_limit) is not None]
    speed_limit = min(limits) if limits else float(v_max)
    road = LaneletRoad(
        ref,
        lane_offsets=tuple(sorted(offsets)),
        lane_width=lane_width,
        speed_limit=min(speed_limit, float(v_max)),
        shoulder=0.0,
        band=band,
        outlines=outlines,
        route=route,
        lanelets=tuple(members),
    )
    v_ref = _reference_speed(goal, ref, p0, v0, dt_rec, road.speed_limit, lls)
    cars = tuple(
        TrafficCar(
            "route",
            0,
            0.0,
            float(u.states[0, 2]),
            kind="replay" if u.role == "dynamic" else "parked",
            length=u.length,
            width=u.width,
        )
        for u in users
    )
    spec = ScenarioSpec(
        name="commonroad",
        roads=(RoadSpec("route", road),),
        ego_start=(float(p0[0]), float(p0[1]), v0, th0),
        reference_speed=v_ref,
        cars=cars,
        max_time=t_end,
    )
    return CommonRoadEpisode(
        scenario=scenario,
        spec=spec,
        road=road,
        users=users,
        end_step=end_step,
        goal=goal,
        goal_lanelets=tuple(sorted(goal_ids)),
        initial_lanelet=start,
        fit_error=fit_err,
        lanes=matcher,
    )


def _reference_speed(
    goal: State,
    ref: ReferenceLine,
    p0: FloatArray,
    v0: float,
    dt_rec: float,
    limit: float,
    lanelets: dict[int, Lanelet],
) -> float:
    """Desired ego speed: the average speed that reaches the goal at the middle of its time
    interval, clipped to the goal's velocity interval; the initial speed (at least 5 m/s) for a
    goal without a position; always within ``[1, limit]`` m/s."""
    lo, hi = 1.0, limit
    if goal.velocity is not None:
        lo, hi = max(lo, goal.velocity.lo), min(hi, max(goal.velocity.hi, 1.0))
    t_mid = goal.time_step.mid * dt_rec if math.isfinite(goal.time_step.hi) else math.nan
    if goal.position_shapes or goal.position_lanelets:
        if goal.position_shapes:
            target = goal.center
        else:
            target = np.mean([lanelets[i].center.mean(axis=0) for i in goal.position_lanelets], 0)
        ds = float(ref.to_frenet(target)[0] - ref.to_frenet(p0)[0])
        v = ds / t_mid if math.isfinite(t_mid) and t_mid > 0 else v0
    else:
        v = max(v0, 5.0)
    return float(np.clip(v, lo, max(lo, hi)))


def far_position(i: int) -> FloatArray:
    """Where road user ``i`` waits while it is not in the scene (outside any sensor range), m."""
    return np.array([_FAR + 50.0 * i, _FAR])


def load_commonroad(
    path: str | os.PathLike[str], v_max: float = 30.0, opposite_lanes: bool = True
) -> CommonRoadEpisode:
    """Read a CommonRoad file and build its episode (cached per path, ``v_max`` and
    ``opposite_lanes``; see :func:`build_commonroad`)."""
    key = (os.path.abspath(os.fspath(path)), float(v_max), bool(opposite_lanes))
    if key not in _CACHE:
        _CACHE[key] = build_commonroad(read_scenario(path), v_max, opposite_lanes)
    return _CACHE[key]


_CACHE: dict[tuple[str, float, bool], CommonRoadEpisode] = {}
