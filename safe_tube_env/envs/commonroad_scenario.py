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

Imports no gymnasium.
"""

from __future__ import annotations

import heapq
import math
import os
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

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
from safe_tube_env.road.reference_line import ReferenceLine, Road, Segment

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]

__all__ = [
    "FIT_STEP",
    "LANE_CHANGE_COST",
    "RECORDED_TRAFFIC_PREDICTION",
    "CommonRoadEpisode",
    "LaneMatcher",
    "LaneletRoad",
    "RecordedUser",
    "build_commonroad",
    "find_route",
    "fit_reference_line",
    "goal_reached",
    "initial_lanelet",
    "load_commonroad",
    "points_in_polygon",
]

FIT_STEP = 1.0
"""Arc length of each fitted reference segment, m."""
FIT_LOOKAHEAD = 3.0
"""Pure-pursuit look-ahead distance of the reference fit, m."""
LANE_CHANGE_COST = 5.0
"""Route cost of a move to a same-direction neighbour lanelet, m."""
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
_BAND_DS = 1.0
_BAND_DD = 0.05
_BAND_REACH = 20.0
_FAR = 1.0e6  # where a road user waits while it is not in the scene (outside any sensor range)


def points_in_polygon(points: FloatArray, polygon: FloatArray, tol: float = 1e-9) -> BoolArray:
    """Even-odd test of points against a simple polygon; points within ``tol`` of an edge count
    as inside.

    Parameters
    ----------
    points : ndarray, shape (n, 2)
    polygon : ndarray, shape (k, 2)
        Vertices in order (closed implicitly), m.
    tol : float
        Boundary tolerance, m.

    Returns
    -------
    ndarray of bool, shape (n,)
    """
    p = np.asarray(points, dtype=float).reshape(-1, 2)
    a = np.asarray(polygon, dtype=float)
    b = np.roll(a, -1, axis=0)
    px, py = p[:, 0:1], p[:, 1:2]
    ax, ay, bx, by = a[:, 0], a[:, 1], b[:, 0], b[:, 1]
    crosses = (ay > py) != (by > py)
    with np.errstate(divide="ignore", invalid="ignore"):
        x_at = ax + (py - ay) * (bx - ax) / (by - ay)
    inside = np.sum(crosses & (px < x_at), axis=1) % 2 == 1
    ex, ey = bx - ax, by - ay
    den = ex * ex + ey * ey
    t = np.clip(((px - ax) * ex + (py - ay) * ey) / np.where(den > 0.0, den, 1.0), 0.0, 1.0)
    dist2 = (ax + t * ex - px) ** 2 + (ay + t * ey - py) ** 2
    return np.asarray(inside | np.any(dist2 <= tol * tol, axis=1))


def _polyline_heading(line: FloatArray, point: FloatArray) -> float:
    """Direction (rad) of the polyline's piece nearest to ``point``."""
    a, b = line[:-1], line[1:]
    e = b - a
    den = np.maximum(np.sum(e * e, axis=1), 1e-12)
    t = np.clip(np.sum((point - a) * e, axis=1) / den, 0.0, 1.0)
    d2 = np.sum((a + t[:, None] * e - point) ** 2, axis=1)
    j = int(np.argmin(d2))
    return math.atan2(float(e[j, 1]), float(e[j, 0]))


def _wrap(angle: float) -> float:
    return (angle + math.pi) % (2.0 * math.pi) - math.pi


def lanelets_containing(scenario: Scenario, point: FloatArray) -> list[int]:
    """Ids of the lanelets whose outline contains ``point`` (2,), m."""
    pt = np.asarray(point, dtype=float).reshape(1, 2)
    return [
        lid for lid, ll in scenario.lanelets.items() if bool(points_in_polygon(pt, ll.polygon)[0])
    ]


def initial_lanelet(scenario: Scenario, point: FloatArray, heading: float) -> int:
    """The lanelet containing ``point`` whose centre line runs closest to ``heading`` (rad).

    Raises
    ------
    ValueError
        If no lanelet contains the point.
    """
    ids = lanelets_containing(scenario, point)
    if not ids:
        raise ValueError(f"{scenario.path}: no lanelet contains the ego's initial position {point}")
    return min(
        ids,
        key=lambda i: abs(
            _wrap(_polyline_heading(scenario.lanelets[i].center, np.asarray(point)) - heading)
        ),
    )


def _length(line: FloatArray) -> float:
    return float(np.sum(np.hypot(*np.diff(line, axis=0).T)))


def _same_neighbours(ll: Lanelet) -> list[int]:
    out = []
    if ll.adjacent_left is not None and ll.adjacent_left_same:
        out.append(ll.adjacent_left)
    if ll.adjacent_right is not None and ll.adjacent_right_same:
        out.append(ll.adjacent_right)
    return out


def successors(scenario: Scenario, lid: int) -> list[int]:
    """Successors of a lanelet: its own list, then the lanelets that name it as predecessor
    (files are not always symmetric), without itself."""
    own = [s for s in scenario.lanelets[lid].successors if s != lid]
    rev = [k for k, ll in scenario.lanelets.items() if lid in ll.predecessors and k != lid]
    return list(dict.fromkeys(own + rev))


def predecessors(scenario: Scenario, lid: int) -> list[int]:
    """Predecessors of a lanelet (its own list and the reverse successor references)."""
    own = [p for p in scenario.lanelets[lid].predecessors if p != lid]
    rev = [k for k, ll in scenario.lanelets.items() if lid in ll.successors and k != lid]
    return list(dict.fromkeys(own + rev))


def find_route(scenario: Scenario, start: int, goals: set[int]) -> tuple[int, ...]:
    """Cheapest lanelet path from ``start`` to any of ``goals`` (Dijkstra).

    Moves: to a successor (cost: the current lanelet's centre-line length, m) or to a
    same-direction neighbour (cost :data:`LANE_CHANGE_COST`).

    Raises
    ------
    ValueError
        If no goal lanelet is reachable.
    """
    lls = scenario.lanelets
    dist: dict[int, float] = {start: 0.0}
    prev: dict[int, int] = {}
    heap: list[tuple[float, int]] = [(0.0, start)]
    while heap:
        d, lid = heapq.heappop(heap)
        if d > dist.get(lid, math.inf):
            continue
        if lid in goals:
            path = [lid]
            while path[-1] in prev:
                path.append(prev[path[-1]])
            return tuple(reversed(path))
        ll = lls[lid]
        moves = [(s, _length(ll.center)) for s in successors(scenario, lid)]
        moves += [(n, LANE_CHANGE_COST) for n in _same_neighbours(ll)]
        for nxt, cost in moves:
            nd = d + cost
            if nd < dist.get(nxt, math.inf):
                dist[nxt] = nd
                prev[nxt] = lid
                heapq.heappush(heap, (nd, nxt))
    raise ValueError(
        f"{scenario.path}: no route from lanelet {start} to the goal lanelets {sorted(goals)}"
    )


def _lateral_group(scenario: Scenario, lid: int) -> set[int]:
    """The lanelet and all its same-direction neighbours, transitively."""
    seen = {lid}
    todo = [lid]
    while todo:
        for n in _same_neighbours(scenario.lanelets[todo.pop()]):
            if n not in seen:
                seen.add(n)
                todo.append(n)
    return seen


def _backbone(scenario: Scenario, route: tuple[int, ...], ahead: float, behind: float) -> list[int]:
    """Successor chain through the route's last lanelet (see the module docstring)."""
    lls = scenario.lanelets
    beside: set[int] = set()
    for lid in route:
        beside |= _lateral_group(scenario, lid)
    chain = [route[-1]]
    # backward: predecessors beside the route until the start's lateral group is covered
    start_group = _lateral_group(scenario, route[0])
    while chain[0] not in start_group:
        preds = [p for p in predecessors(scenario, chain[0]) if p in beside and p not in chain]
        preds.sort(key=lambda p: p not in route)
        if not preds:
            break
        chain.insert(0, preds[0])
    back = 0.0
    while back < behind:
        preds = [p for p in predecessors(scenario, chain[0]) if p not in chain]
        if not preds:
            break
        chain.insert(0, preds[0])
        back += _length(lls[preds[0]].center)
    # forward: first successors until `ahead` m past the route's end
    fwd = 0.0
    while fwd < ahead:
        succ = [s for s in successors(scenario, chain[-1]) if s not in chain]
        if not succ:
            break
        chain.append(succ[0])
        fwd += _length(lls[succ[0]].center)
    return chain


class LaneMatcher:
    """Map lanes of road users: the lanelet under a position and a fitted centre line for it.

    :meth:`lane_at` returns the :class:`ReferenceLine` of the successor chain (one predecessor
    back, first successors up to 120 m ahead) of the lanelet containing the point whose centre
    line runs within 45 degrees of the heading (the best aligned), or ``None``. Lines are fitted
    once per lanelet and reused (the prediction caches per line object).
    """

    def __init__(self, scenario: Scenario) -> None:
        self.scenario = scenario
        self._ids = list(scenario.lanelets)
        polys = [scenario.lanelets[i].polygon for i in self._ids]
        self._lo = np.array([p.min(axis=0) for p in polys])
        self._hi = np.array([p.max(axis=0) for p in polys])
        self._lines: dict[int, ReferenceLine] = {}

    def lanelet_at(self, point: FloatArray, heading: float) -> int | None:
        """Best-aligned lanelet containing ``point`` (2,), or ``None``."""
        pt = np.asarray(point, dtype=float)
        near = np.flatnonzero(np.all((self._lo <= pt + 1e-6) & (self._hi >= pt - 1e-6), axis=1))
        best: tuple[float, int] | None = None
        for j in near.tolist():
            ll = self.scenario.lanelets[self._ids[j]]
            if not points_in_polygon(pt[None], ll.polygon)[0]:
                continue
            err = abs(_wrap(_polyline_heading(ll.center, pt) - heading))
            if err < math.pi / 4 and (best is None or err < best[0]):
                best = (err, self._ids[j])
        return None if best is None else best[1]

    def line(self, lid: int) -> ReferenceLine:
        """Fitted centre line of the chain through lanelet ``lid``."""
        if lid not in self._lines:
            sc = self.scenario
            chain = [lid]
            preds = predecessors(sc, lid)
            if preds:
                chain.insert(0, preds[0])
            ahead = 0.0
            while ahead < 120.0:
                succ = [x for x in successors(sc, chain[-1]) if x not in chain]
                if not succ:
                    break
                chain.append(succ[0])
                ahead += _length(sc.lanelets[succ[0]].center)
            self._lines[lid] = fit_reference_line(_join([sc.lanelets[i].center for i in chain]))[0]
        return self._lines[lid]


def _join(lines: list[FloatArray]) -> FloatArray:
    out = [lines[0]]
    for ln in lines[1:]:
        out.append(ln[1:] if np.hypot(*(ln[0] - out[-1][-1])) < 1e-6 else ln)
    pts = np.concatenate(out)
    keep = np.concatenate(([True], np.hypot(*np.diff(pts, axis=0).T) > 1e-6))
    return np.asarray(pts[keep], dtype=float)


def _crop(line: FloatArray, point: FloatArray, behind: float, ahead: float) -> FloatArray:
    """The part of a polyline from ``behind`` m before to ``ahead`` m after the point nearest
    to ``point`` (arc length)."""
    seg = np.hypot(*np.diff(line, axis=0).T)
    s = np.concatenate(([0.0], np.cumsum(seg)))
    dense = _resample(line, 0.25)
    s_d = np.linspace(0.0, s[-1], len(dense))
    j = int(np.argmin(np.hypot(*(dense - point).T)))
    lo, hi = max(0.0, s_d[j] - behind), min(s[-1], s_d[j] + ahead)
    inner = (s > lo) & (s < hi)
    q = np.concatenate(([lo], s[inner], [hi]))
    return np.column_stack((np.interp(q, s, line[:, 0]), np.interp(q, s, line[:, 1])))


def _resample(line: FloatArray, ds: float) -> FloatArray:
    seg = np.hypot(*np.diff(line, axis=0).T)
    s = np.concatenate(([0.0], np.cumsum(seg)))
    n = max(2, math.ceil(s[-1] / ds) + 1)
    q = np.linspace(0.0, s[-1], n)
    return np.column_stack((np.interp(q, s, line[:, 0]), np.interp(q, s, line[:, 1])))


def fit_reference_line(
    centre: FloatArray, step: float = FIT_STEP, lookahead: float = FIT_LOOKAHEAD
) -> tuple[ReferenceLine, float]:
    """A G1 chain of arcs following a polyline (pure pursuit).

    From the polyline's start, heading along its first piece, each arc of length ``step`` has the
    curvature ``2 sin(alpha) / l`` that would reach the polyline point ``lookahead`` m (arc
    length) ahead of the current projection (``alpha`` its bearing, ``l`` its distance).

    Parameters
    ----------
    centre : ndarray, shape (n, 2)
        Polyline, m.
    step, lookahead : float
        Segment length and look-ahead distance, m.

    Returns
    -------
    ReferenceLine
    float
        Largest distance from a polyline point (resampled every 0.5 m, away from the last
        look-ahead) to the fitted line, m.
    """
    dense = _resample(centre, 0.25)
    seg = np.hypot(*np.diff(dense, axis=0).T)
    s_d = np.concatenate(([0.0], np.cumsum(seg)))
    total = float(s_d[-1])
    x, y = float(dense[0, 0]), float(dense[0, 1])
    th = math.atan2(float(dense[1, 1] - dense[0, 1]), float(dense[1, 0] - dense[0, 0]))
    start = (x, y, th)
    segments: list[Segment] = []
    s_proj = 0.0
    n = max(1, math.ceil(total / step))
    for _ in range(n):
        s_t = min(total, s_proj + lookahead)
        tx = float(np.interp(s_t, s_d, dense[:, 0]))
        ty = float(np.interp(s_t, s_d, dense[:, 1]))
        dx, dy = tx - x, ty - y
        dist = math.hypot(dx, dy)
        alpha = _wrap(math.atan2(dy, dx) - th) if dist > 1e-9 else 0.0
        kappa = 2.0 * math.sin(alpha) / max(dist, 1e-6)
        kappa = float(np.clip(kappa, -0.5, 0.5))
        segments.append(Segment(step, kappa))
        half = 0.5 * kappa * step
        r = step * (math.sin(half) / half if half != 0.0 else 1.0)
        x += r * math.cos(th + half)
        y += r * math.sin(th + half)
        th += kappa * step
        s_proj += step
    ref = ReferenceLine(segments, start)
    check = dense[s_d <= total - lookahead]
    err = float(np.max(np.abs(ref.to_frenet(check)[1]))) if len(check) else 0.0
    return ref, err


@dataclass(frozen=True, eq=False)
class LaneletRoad(Road):
    """A road from a lanelet map: the route's reference line with an inner constant band.

    Parameters
    ----------
    band : tuple of 2 floats
        ``(d_min, d_max)``, the drivable Frenet band the controllers see, m.
    outlines : tuple of ndarray
        Outline polygons (k, 2) of the route's lanelets, m: their union is the true drivable area.
    route : tuple of int
        Lanelet ids of the route (start first).
    lanelets : tuple of int
        Ids of the lanelets whose outlines are ``outlines`` (the route's corridor).
    """

    band: tuple[float, float] = (-2.0, 2.0)
    outlines: tuple[FloatArray, ...] = field(default=(), repr=False)
    route: tuple[int, ...] = ()
    lanelets: tuple[int, ...] = ()

    @property
    def d_min(self) -> float:
        """Right edge of the band the controllers see, m."""
        return float(self.band[0])

    @property
    def d_max(self) -> float:
        """Left edge of the band the controllers see, m."""
        return float(self.band[1])

    def in_area(self, points: FloatArray) -> BoolArray:
        """Whether each point (n, 2) lies in the union of the route lanelets (true area)."""
        pts = np.asarray(points, dtype=float).reshape(-1, 2)
        inside = np.zeros(len(pts), dtype=bool)
        for poly in self.outlines:
            inside |= points_in_polygon(pts, poly, tol=1e-6)
        return inside

    def is_on_road(self, corners: FloatArray) -> BoolArray:  # type: ignore[override]
        """Whether every corner of each footprint (..., k, 2) lies in the route lanelets' union."""
        c = np.asarray(corners, dtype=float)
        ok = self.in_area(c.reshape(-1, 2)).reshape(c.shape[:-1])
        return np.asarray(np.all(ok, axis=-1))


APRON = 10.0
"""Length of the apron added before a corridor lanelet without predecessors, m: the map's start
is not a road edge (an ego whose centre starts on the first lanelet has its rear half before
it)."""


def _entry_apron(ll: Lanelet) -> FloatArray:
    """Quadrilateral extending a lanelet backward by :data:`APRON` m along its first pieces."""

    def back(line: FloatArray) -> FloatArray:
        e = line[1] - line[0]
        return np.asarray(line[0] - APRON * e / max(float(np.hypot(*e)), 1e-9), dtype=float)

    return np.array([ll.left[0], back(ll.left), back(ll.right), ll.right[0]])


def _band(
    ref: ReferenceLine, outlines: tuple[FloatArray, ...], s0: float, s1: float
) -> tuple[float, float]:
    """Widest constant Frenet band around ``d = 0`` inside the union of ``outlines`` on [s0, s1]."""
    s = np.arange(s0, s1 + 1e-9, _BAND_DS)
    d = np.arange(-_BAND_REACH, _BAND_REACH + 1e-9, _BAND_DD)
    S, D = np.meshgrid(s, d, indexing="ij")
    x, y, _ = ref.frenet_to_cartesian(S, D)
    pts = np.column_stack((x.ravel(), y.ravel()))
    inside = np.zeros(len(pts), dtype=bool)
    lo_p, hi_p = pts.min(axis=0), pts.max(axis=0)
    for poly in outlines:
        if np.any(poly.max(axis=0) < lo_p) or np.any(poly.min(axis=0) > hi_p):
            continue
        box = np.all((pts >= poly.min(axis=0) - 1e-6) & (pts <= poly.max(axis=0) + 1e-6), axis=1)
        idx = np.flatnonzero(box & ~inside)
        if len(idx):
            inside[idx] |= points_in_polygon(pts[idx], poly, tol=1e-6)
    grid = inside.reshape(S.shape)
    j0 = int(np.argmin(np.abs(d)))
    lo, hi = -_BAND_REACH, _BAND_REACH
    for row in grid:
        if not row[j0]:
            raise ValueError("the reference line leaves the route lanelets")
        out_r = np.flatnonzero(~row[:j0])
        out_l = np.flatnonzero(~row[j0:])
        lo = max(lo, float(d[out_r[-1] + 1]) if len(out_r) else -_BAND_REACH)
        hi = min(hi, float(d[j0 + out_l[0] - 1]) if len(out_l) else _BAND_REACH)
    return lo, hi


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
    ``False`` (it is reached at the end of its time interval, see the module docstring).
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
        if abs(_wrap(orientation - mid)) > 0.5 * (hi - lo) + 1e-12:
            return False
    return not (goal.velocity is not None and not goal.velocity.contains(velocity, 1e-12))


def build_commonroad(scenario: Scenario, v_max: float = 30.0) -> CommonRoadEpisode:
    """Route, road, goal and road users of a scenario (see the module docstring).

    Parameters
    ----------
    scenario : Scenario
    v_max : float
        The ego's speed limit, m/s (caps the reference speed and sizes the route ahead).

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
    chain = _backbone(scenario, route, ahead=ahead, behind=30.0)
    lls = scenario.lanelets
    centre = _crop(_join([lls[i].center for i in chain]), p0, behind=30.0, ahead=ahead)
    ref, fit_err = fit_reference_line(centre)
    corridor: list[int] = []
    for lid in [*chain, *route]:
        corridor += [lid, *_same_neighbours(lls[lid])]
    members: list[int] = list(dict.fromkeys(corridor))
    outlines = tuple(lls[i].polygon for i in members) + tuple(
        _entry_apron(lls[i]) for i in members if not predecessors(scenario, i)
    )
    s_start = float(ref.to_frenet(p0)[0])
    s_lo = max(0.0, s_start - 10.0)
    s_hi = ref.length - FIT_LOOKAHEAD
    band = _band(ref, outlines, s_lo, s_hi)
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


def load_commonroad(path: str | os.PathLike[str], v_max: float = 30.0) -> CommonRoadEpisode:
    """Read a CommonRoad file and build its episode (cached per path and ``v_max``)."""
    key = (os.path.abspath(os.fspath(path)), float(v_max))
    if key not in _CACHE:
        _CACHE[key] = build_commonroad(read_scenario(path), v_max)
    return _CACHE[key]


_CACHE: dict[tuple[str, float], CommonRoadEpisode] = {}
