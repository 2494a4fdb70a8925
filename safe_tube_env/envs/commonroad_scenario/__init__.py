"""A CommonRoad scenario as a SafeTube episode: route, road, goal and recorded road users.

:func:`build_commonroad` turns a :class:`~safe_tube_env.road.commonroad.Scenario` into what the
env needs:

Route
    The ego's initial lanelet is the lanelet whose outline contains the planning problem's initial
    position with the centre-line direction closest to its heading. The goal lanelets are the
    goal's own lanelet references, else the lanelets containing the centre of its position shape;
    the route is the cheapest path from the initial lanelet to a goal lanelet over successors
    (cost: the lanelet's length) and same-direction neighbours (cost: 5 m, a lane change). A goal
    without a position (a time interval only) has no goal lanelet: the route follows the first
    successors from the initial lanelet.

Reference line (the Frenet frame)
    The *backbone* is the successor chain through the route's last lanelet, extended backward
    over predecessors while they lie beside the route (to cover the start) and forward over first
    successors (past the goal). Its centre line (mean of the bounds) is resampled every
    :data:`FIT_STEP` m and followed by a pure-pursuit chain of circular arcs
    (:func:`fit_reference_line`): a G1 :class:`~safe_tube_env.road.reference_line.ReferenceLine`
    within a few centimetres of the centre line (the fit error is measured and stored).

Drivable area
    The route's corridor is the route's and the backbone's lanelets with their same-direction
    neighbours (the lanes a driver may use on the way), plus an apron of :data:`APRON` m before
    each corridor lanelet that has no predecessor (the map's start is not a road edge). Truth
    (the env's off-road test): a footprint corner outside the union of the corridor's outlines
    (:meth:`LaneletRoad.is_on_road`). The controllers see a :class:`LaneletRoad`, whose
    constant Frenet band ``[d_min, d_max]`` is the widest band around the backbone that lies
    inside that union at every arc length between the ego start and the end of the route (sampled
    every 1 m laterally at 0.05 m): an inner approximation, so a controller that keeps to the band
    stays on the true road. Lane centres (``lane_offsets``) are the backbone (0) and the route's
    neighbour lanes whose centre lies in the band.

Goal
    :func:`goal_reached` checks a goal state's position (shapes or lanelets), orientation and
    velocity intervals at an instant; the time interval is checked separately (``in_interval``).
    A goal with no position, orientation or velocity condition is reached at the end of its time
    interval (the scenario asks the ego to drive until then).

Road users
    :class:`RecordedUser` holds one obstacle's recorded states on the scenario's time grid (see
    :mod:`safe_tube_env.envs.commonroad_traffic` for the replay) and, per recorded state, the
    lanelet it is in (:class:`LaneMatcher`), whose fitted centre line is the lane the perception
    reports for it.

The modules, one concern each: :mod:`~safe_tube_env.envs.commonroad_scenario.polylines`
(polyline geometry, the reference-line fit),
:mod:`~safe_tube_env.envs.commonroad_scenario.lanelet_graph` (initial lanelet, route, backbone,
lane matching),
:mod:`~safe_tube_env.envs.commonroad_scenario.lanelet_road` (:class:`LaneletRoad`, the band) and
:mod:`~safe_tube_env.envs.commonroad_scenario.episode` (road users, goal test, the episode);
the names below are importable from this package.

Imports no gymnasium.
"""

from __future__ import annotations

from safe_tube_env.envs.commonroad_scenario.episode import (
    RECORDED_TRAFFIC_PREDICTION,
    CommonRoadEpisode,
    RecordedUser,
    build_commonroad,
    far_position,
    goal_reached,
    load_commonroad,
)
from safe_tube_env.envs.commonroad_scenario.lanelet_graph import (
    LANE_CHANGE_COST,
    LaneMatcher,
    find_route,
    initial_lanelet,
    lanelets_containing,
    predecessors,
    successors,
)
from safe_tube_env.envs.commonroad_scenario.lanelet_road import APRON, LaneletRoad
from safe_tube_env.envs.commonroad_scenario.polylines import (
    FIT_LOOKAHEAD,
    FIT_STEP,
    fit_reference_line,
    points_in_polygon,
)

__all__ = [
    "APRON",
    "FIT_LOOKAHEAD",
    "FIT_STEP",
    "LANE_CHANGE_COST",
    "RECORDED_TRAFFIC_PREDICTION",
    "CommonRoadEpisode",
    "LaneMatcher",
    "LaneletRoad",
    "RecordedUser",
    "build_commonroad",
    "far_position",
    "find_route",
    "fit_reference_line",
    "goal_reached",
    "initial_lanelet",
    "lanelets_containing",
    "load_commonroad",
    "points_in_polygon",
    "predecessors",
    "successors",
]
