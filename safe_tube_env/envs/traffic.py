"""highway-env road networks and traffic built from our scenario descriptions.

We use highway-env's lane classes (:class:`StraightLane`, :class:`CircularLane`), its road network
and its IDM drivers, but never instantiate a highway-env *environment* (they mutate class
attributes process-wide). Collisions are not handled here: highway-env's push/impact model is never
called; the env tests exact footprint overlap itself.

Two interchangeable backends move the cars:

* ``"highway-env"``: highway-env's own :class:`IDMVehicle` / :class:`Vehicle` objects, stepped one
  car after the other (the reference implementation; it also supports MOBIL lane changes);
* ``"compiled"``: the same models in one numba kernel over flat arrays: highway-env's IDM with its
  class parameters, its lane-following steering controller, its ``follow_road`` lane switching,
  its neighbour search (``Road.neighbour_vehicles``), its kinematics (``Vehicle.step``) and its
  closest-lane update, with the lane geometry of the network's ``StraightLane`` and
  ``CircularLane`` objects. The operations and their order are those of highway-env, so the two
  backends agree to rounding (``tests/test_env.py`` compares them on every scenario), at about a
  twentieth of the cost. ``"auto"`` (default) picks it whenever the scenario needs nothing else
  (no MOBIL lane changes, no branching roads).

Two departures from highway-env in both backends:

* an IDM car's speed is clipped at 0 after each step. highway-env allows speeds down to
  ``Vehicle.MIN_SPEED`` (-40 m/s), so a car that brakes hard behind a stopped one overshoots into
  reverse and drives backwards into whatever stopped behind it; the prediction of
  :mod:`safe_tube_env.prediction` (like real cars) has ``v >= 0``;
* an IDM driver with no leader on its own lane segment looks for one on the next segments of its
  road (up to :data:`ROUTE_SEGMENTS`, each the first successor, as ``RoadNetwork.next_lane``
  picks without a route), at the distance along the road. highway-env's
  ``Road.neighbour_vehicles`` sees only the car's own segment (and one car length past its end),
  so a driver approaching a car that stands just past the join of two segments (a curve and the
  straight after it) starts braking only when it crosses the join, too late to stop: validation
  seed 2000033 of the RL benchmark (``tests/test_shield_known_failures.py``) ended that way.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numba as nb
import numpy as np
from highway_env import utils
from highway_env.road.lane import AbstractLane, CircularLane, LineType, StraightLane
from highway_env.road.road import Road as HwRoad
from highway_env.road.road import RoadNetwork
from highway_env.vehicle.behavior import IDMVehicle
from highway_env.vehicle.controller import ControlledVehicle
from highway_env.vehicle.kinematics import Vehicle
from numpy.typing import NDArray

from safe_tube_env.envs.scenarios import ScenarioSpec, TrafficCar
from safe_tube_env.road.reference_line import ReferenceLine, Road

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]

__all__ = ["BACKENDS", "ROUTE_SEGMENTS", "EgoCar", "RouteIDMVehicle", "Traffic", "build_network"]

BACKENDS: tuple[str, ...] = ("auto", "compiled", "highway-env")

_KIND_IDM, _KIND_CONSTANT, _KIND_PARKED = 0, 1, 2

ROUTE_SEGMENTS = 3
"""How many segments past its own an IDM driver looks for a leader (when its own has none)."""
_KINDS = {"idm": _KIND_IDM, "constant": _KIND_CONSTANT, "parked": _KIND_PARKED}

# highway-env's model parameters, read from its classes (so both backends use the same values)
_PARAMS = np.array(
    [
        IDMVehicle.ACC_MAX,  # 0
        IDMVehicle.COMFORT_ACC_MAX,  # 1
        IDMVehicle.COMFORT_ACC_MIN,  # 2
        IDMVehicle.DISTANCE_WANTED,  # 3
        IDMVehicle.TIME_WANTED,  # 4
        IDMVehicle.DELTA,  # 5
        ControlledVehicle.TAU_PURSUIT,  # 6
        ControlledVehicle.KP_LATERAL,  # 7
        ControlledVehicle.KP_HEADING,  # 8
        ControlledVehicle.MAX_STEERING_ANGLE,  # 9
        Vehicle.MAX_SPEED,  # 10
        Vehicle.MIN_SPEED,  # 11
        AbstractLane.VEHICLE_LENGTH,  # 12
    ],
    dtype=np.float64,
)

# lane table columns: kind (0 straight, 1 circular), 5 geometry values, length, width, speed limit
#   straight: start x, start y, direction x, direction y, heading
#   circular: centre x, centre y, radius, start phase, direction (+1 clockwise, -1 otherwise)
_LANE_COLS = 9


class EgoCar(Vehicle):
    """The ego car as highway-env sees it (for the IDM drivers and the road drawing).

    Its state is written by :class:`SafeTubeEnv` from our own plant; highway-env never steps it.
    """

    def step(self, dt: float) -> None:
        return None


class RouteIDMVehicle(IDMVehicle):
    """highway-env's IDM driver that sees a leader on the next segments of its road as well.

    :meth:`act` is ``IDMVehicle.act`` with one change: when ``Road.neighbour_vehicles`` finds no
    leader on the car's own lane segment, the leader is looked for on the next segments
    (:data:`ROUTE_SEGMENTS`, the first successor of each), at the distance along the road (the
    module's second departure; the compiled kernel's ``_front_on_route``).
    """

    def act(self, action: dict | str | None = None) -> None:
        if self.crashed:
            return
        command: dict[str, float] = {}
        self.follow_road()
        if self.enable_lane_change:
            self.change_lane_policy()
        command["steering"] = float(
            np.clip(
                self.steering_control(self.target_lane_index),
                -self.MAX_STEERING_ANGLE,
                self.MAX_STEERING_ANGLE,
            )
        )
        front, rear = self.road.neighbour_vehicles(self, self.lane_index)
        leader = self._leader_on_route() if front is None else None
        if leader is not None:
            acc = self._acceleration_behind(*leader)
        else:
            acc = self.acceleration(ego_vehicle=self, front_vehicle=front, rear_vehicle=rear)
        if self.lane_index != self.target_lane_index:
            front, rear = self.road.neighbour_vehicles(self, self.target_lane_index)
            acc = min(
                acc, self.acceleration(ego_vehicle=self, front_vehicle=front, rear_vehicle=rear)
            )
        command["acceleration"] = float(np.clip(acc, -self.ACC_MAX, self.ACC_MAX))
        Vehicle.act(self, command)

    def _leader_on_route(self) -> tuple[Vehicle, float] | None:
        """The first vehicle on the next segments and its distance along the road (m), or None."""
        net = self.road.network
        lane_index = self.lane_index
        lane = net.get_lane(lane_index)
        ahead = float(lane.length - lane.local_coordinates(self.position)[0])
        _, to, lane_id = lane_index
        for _ in range(ROUTE_SEGMENTS):
            succ = net.graph.get(to, {})
            if not succ:
                break
            nxt = next(iter(succ))
            lane_n = net.get_lane((to, nxt, lane_id))
            best: tuple[Vehicle, float] | None = None
            for v in self.road.vehicles + self.road.objects:
                if v is self:
                    continue
                s_v, lat_v = lane_n.local_coordinates(v.position)
                if not lane_n.on_lane(v.position, s_v, lat_v, margin=1):
                    continue
                if ahead + s_v > 0.0 and (best is None or s_v <= best[1]):
                    best = (v, float(s_v))
            if best is not None:
                return best[0], ahead + best[1]
            ahead += float(lane_n.length)
            to = nxt
        return None

    def _acceleration_behind(self, front: Vehicle, gap: float) -> float:
        """``IDMVehicle.acceleration(self, front)`` with the distance ``gap`` along the road."""
        target = getattr(self, "target_speed", 0)
        if self.lane and self.lane.speed_limit is not None:
            target = np.clip(target, 0, self.lane.speed_limit)
        acc = self.COMFORT_ACC_MAX * (
            1 - np.power(max(self.speed, 0) / abs(utils.not_zero(target)), self.DELTA)
        )
        return float(
            acc
            - self.COMFORT_ACC_MAX
            * np.power(self.desired_gap(self, front) / utils.not_zero(gap), 2)
        )


def _lane_objects(ref: ReferenceLine, road: Road, lane_id: int) -> list[AbstractLane]:
    """highway-env lanes of one lane of ``road``, one per segment of its reference line."""
    d = road.lane_offsets[lane_id]
    lanes: list[AbstractLane] = []
    s0 = 0.0
    order = np.argsort(road.lane_offsets)
    rank = int(np.where(order == lane_id)[0][0])
    right = LineType.CONTINUOUS if rank == 0 else LineType.STRIPED
    left = LineType.CONTINUOUS if rank == len(order) - 1 else LineType.NONE
    # highway-env draws (left, right) w.r.t. its lateral axis, which is our +d
    line_types = (right, left)
    for seg in ref.segments:
        k = seg.curvature
        x0, y0, _ = (float(v) for v in ref.frenet_to_cartesian(s0, d))
        if k == 0.0:
            x1, y1, _ = ref.frenet_to_cartesian(s0 + seg.length, d)
            lanes.append(
                StraightLane(
                    [x0, y0],
                    [float(x1), float(y1)],
                    width=road.lane_width,
                    line_types=line_types,
                    speed_limit=road.speed_limit,
                )
            )
        else:
            xr, yr, thr, _ = ref.evaluate(s0)
            cx, cy = float(xr - np.sin(thr) / k), float(yr + np.cos(thr) / k)
            phase0 = float(np.arctan2(y0 - cy, x0 - cx))
            radius = abs(1.0 / k - d) if k > 0 else abs(1.0 / k) + d
            lanes.append(
                CircularLane(
                    [cx, cy],
                    radius,
                    phase0,
                    phase0 + seg.length * k,
                    clockwise=k > 0,
                    width=road.lane_width,
                    line_types=line_types,
                    speed_limit=road.speed_limit,
                )
            )
        s0 += seg.length
    return lanes


def build_network(spec: ScenarioSpec) -> tuple[RoadNetwork, dict[tuple[str, int], ReferenceLine]]:
    """highway-env network of all roads of ``spec`` and each lane's centre line.

    Returns
    -------
    network : RoadNetwork
        Edges ``f"{road}{i}" -> f"{road}{i + 1}"``, one per segment, with one lane per offset.
    lane_lines : dict
        ``(road name, lane id) -> ReferenceLine`` of that lane's centre.
    """
    net = RoadNetwork()
    lines: dict[tuple[str, int], ReferenceLine] = {}
    for rs in spec.roads:
        ref = rs.road.reference
        per_lane = [_lane_objects(ref, rs.road, i) for i in range(len(rs.road.lane_offsets))]
        for i in range(len(rs.road.lane_offsets)):
            lines[(rs.name, i)] = ref.offset(rs.road.lane_offsets[i])
        for j in range(len(ref.segments)):
            for i in range(len(rs.road.lane_offsets)):
                net.add_lane(f"{rs.name}{j}", f"{rs.name}{j + 1}", per_lane[i][j])
    return net, lines


# ----------------------------------------------------------------------------- compiled kernel
@nb.njit(cache=True)
def _wrap_to_pi(x: float) -> float:
    """highway-env's ``utils.wrap_to_pi`` (Python float modulo semantics)."""
    return ((x + math.pi) % (2.0 * math.pi)) - math.pi


@nb.njit(cache=True)
def _not_zero(x: float) -> float:
    """highway-env's ``utils.not_zero`` with eps = 1e-2."""
    if abs(x) > 1e-2:
        return x
    if x >= 0.0:
        return 1e-2
    return -1e-2


@nb.njit(cache=True)
def _local(lanes: FloatArray, i: int, x: float, y: float) -> tuple[float, float]:
    """``lane.local_coordinates((x, y))`` of lane ``i``: (longitudinal, lateral), m."""
    dx = x - lanes[i, 1]
    dy = y - lanes[i, 2]
    if lanes[i, 0] == 0.0:
        return dx * lanes[i, 3] + dy * lanes[i, 4], dx * (-lanes[i, 4]) + dy * lanes[i, 3]
    sp = lanes[i, 4]
    phi = sp + _wrap_to_pi(math.atan2(dy, dx) - sp)
    r = math.sqrt(dx * dx + dy * dy)
    return lanes[i, 5] * (phi - sp) * lanes[i, 3], lanes[i, 5] * (lanes[i, 3] - r)


@nb.njit(cache=True)
def _heading_at(lanes: FloatArray, i: int, s: float) -> float:
    """``lane.heading_at(s)`` of lane ``i``, rad."""
    if lanes[i, 0] == 0.0:
        return lanes[i, 5]
    d = lanes[i, 5]
    return d * s / lanes[i, 3] + lanes[i, 4] + math.pi / 2.0 * d


@nb.njit(cache=True)
def _closest_lane(lanes: FloatArray, x: float, y: float, heading: float) -> int:
    """``RoadNetwork.get_closest_lane_index`` (distance with heading, first minimum)."""
    best = 0
    best_d = math.inf
    for i in range(lanes.shape[0]):
        s, r = _local(lanes, i, x, y)
        angle = abs(_wrap_to_pi(heading - _heading_at(lanes, i, s)))
        d = abs(r) + max(s - lanes[i, 6], 0.0) + max(0.0 - s, 0.0) + angle
        if d < best_d:
            best_d = d
            best = i
    return best


@nb.njit(cache=True)
def _nearest_on_lane(
    lanes: FloatArray,
    lane: int,
    i: int,
    state: FloatArray,
    ego: FloatArray,
    p: FloatArray,
    s_min: float,
) -> tuple[int, float]:
    """The vehicle on lane ``lane`` with the smallest longitudinal coordinate ``>= s_min``.

    highway-env's ``on_lane`` with a 1 m margin decides who is on the lane; ties go to the last
    one (cars in road order, then the ego, as in ``road.vehicles``). Returns its index (``n``
    for the ego, -1 for none) and its coordinate, m.
    """
    n = state.shape[0]
    half_w = lanes[lane, 7] / 2.0 + 1.0
    vl = p[12]  # AbstractLane.VEHICLE_LENGTH
    front = -1
    s_front = 0.0
    for j in range(n + 1):
        if j == i:
            continue
        if j < n:
            xj, yj = state[j, 0], state[j, 1]
        else:
            xj, yj = ego[0], ego[1]
        s_v, lat_v = _local(lanes, lane, xj, yj)
        if not (abs(lat_v) <= half_w and -vl <= s_v < lanes[lane, 6] + vl):
            continue
        if s_min <= s_v and (front < 0 or s_v <= s_front):
            s_front = s_v
            front = j
    return front, s_front


@nb.njit(cache=True)
def _front_vehicle(
    lanes: FloatArray, lane: int, i: int, state: FloatArray, ego: FloatArray, p: FloatArray
) -> int:
    """``Road.neighbour_vehicles(car i, lane)[0]``: index of the front vehicle, ``n`` for the ego,
    -1 for none."""
    s, _ = _local(lanes, lane, state[i, 0], state[i, 1])
    return _nearest_on_lane(lanes, lane, i, state, ego, p, s)[0]


@nb.njit(cache=True)
def _front_on_route(
    lanes: FloatArray,
    lane_next: IntArray,
    lane: int,
    i: int,
    state: FloatArray,
    ego: FloatArray,
    p: FloatArray,
) -> tuple[int, float]:
    """The leader of car ``i`` on the next segments of its road, and its distance along the road.

    Segment after segment (``lane_next``, up to ``ROUTE_SEGMENTS``), the vehicle on it nearest
    to the segment's start (:func:`_nearest_on_lane`) that is ahead of car ``i`` along the
    road; ``(-1, 0.0)`` if none. The distance is the rest of car ``i``'s own segment, the
    lengths of the segments between, and the vehicle's longitudinal coordinate on its segment
    (centre to centre, m).
    """
    s_i, _ = _local(lanes, lane, state[i, 0], state[i, 1])
    ahead = lanes[lane, 6] - s_i
    cur = lane
    for _ in range(ROUTE_SEGMENTS):
        nxt = lane_next[cur]
        if nxt == cur:
            break
        front, s_v = _nearest_on_lane(lanes, nxt, i, state, ego, p, np.nextafter(-ahead, np.inf))
        if front >= 0:
            return front, ahead + s_v
        ahead += lanes[nxt, 6]
        cur = nxt
    return -1, 0.0


@nb.njit(cache=True)
def _idm_acceleration(
    lanes: FloatArray,
    lane: int,
    i: int,
    front: int,
    gap: float,
    state: FloatArray,
    ego: FloatArray,
    target_speed: float,
    p: FloatArray,
) -> float:
    """``IDMVehicle.acceleration(car i, front)``; distances along the car's current lane, or
    ``gap`` (m, centre to centre) when it is not NaN (a leader on a later segment)."""
    v = state[i, 2]
    target = target_speed
    lim = lanes[lane, 8]
    if not math.isnan(lim):
        target = min(max(target, 0.0), lim)
    acc = p[1] * (1.0 - math.pow(max(v, 0.0) / abs(_not_zero(target)), p[5]))
    if front >= 0:
        n = state.shape[0]
        if front < n:
            xf, yf, vf, hf = state[front, 0], state[front, 1], state[front, 2], state[front, 3]
        else:
            xf, yf, vf, hf = ego[0], ego[1], ego[2], ego[3]
        if math.isnan(gap):
            d = _local(lanes, lane, xf, yf)[0] - _local(lanes, lane, state[i, 0], state[i, 1])[0]
        else:
            d = gap
        ch, sh = math.cos(state[i, 3]), math.sin(state[i, 3])
        dv = (v * ch - vf * math.cos(hf)) * ch + (v * sh - vf * math.sin(hf)) * sh
        ab = -p[1] * p[2]
        d_star = p[3] + v * p[4] + v * dv / (2.0 * math.sqrt(ab))
        acc -= p[1] * math.pow(d_star / _not_zero(d), 2.0)
    return acc


@nb.njit(cache=True)
def _traffic_step(
    lanes: FloatArray,
    lane_next: IntArray,
    state: FloatArray,
    length: FloatArray,
    kind: IntArray,
    target_speed: FloatArray,
    lane_idx: IntArray,
    target_idx: IntArray,
    action: FloatArray,
    ego: FloatArray,
    dt: float,
    decide: bool,
    p: FloatArray,
) -> None:
    """Advance every car by ``dt`` in place, one car after the other (like the Python backend).

    ``state`` (n, 4) holds ``[p_x, p_y, v, theta]``, ``action`` (n, 2) the stored command
    ``[steering, acceleration]`` that highway-env keeps between decisions.
    """
    n = state.shape[0]
    for i in range(n):
        k = kind[i]
        if k == 2:  # parked: never stepped
            continue
        if k == 1:  # constant: act({"acceleration": 0, "steering": 0})
            action[i, 0] = 0.0
            action[i, 1] = 0.0
        elif decide:  # IDMVehicle.act without lane changes
            x, y, v, h = state[i, 0], state[i, 1], state[i, 2], state[i, 3]
            t = target_idx[i]
            if _local(lanes, t, x, y)[0] > lanes[t, 6] - p[12] / 2.0:  # follow_road
                t = lane_next[t]
                target_idx[i] = t
            # steering_control(target lane)
            s_t, lat_t = _local(lanes, t, x, y)
            future_heading = _heading_at(lanes, t, s_t + v * p[6])
            lat_cmd = -p[7] * lat_t
            heading_cmd = math.asin(min(max(lat_cmd / _not_zero(v), -1.0), 1.0))
            heading_ref = future_heading + min(max(heading_cmd, -math.pi / 4), math.pi / 4)
            rate_cmd = p[8] * _wrap_to_pi(heading_ref - h)
            slip = math.asin(min(max(length[i] / 2.0 / _not_zero(v) * rate_cmd, -1.0), 1.0))
            steer = math.atan(2.0 * math.tan(slip))
            action[i, 0] = min(max(steer, -p[9]), p[9])
            # longitudinal: IDM on the current lane, and on the target lane while changing
            li = lane_idx[i]
            front = _front_vehicle(lanes, li, i, state, ego, p)
            gap = math.nan
            if front < 0:  # no leader on its own segment: the next ones (a departure)
                front, gap = _front_on_route(lanes, lane_next, li, i, state, ego, p)
                if front < 0:
                    gap = math.nan
            acc = _idm_acceleration(lanes, li, i, front, gap, state, ego, target_speed[i], p)
            if li != t:
                front = _front_vehicle(lanes, t, i, state, ego, p)
                acc = min(
                    acc,
                    _idm_acceleration(
                        lanes, li, i, front, math.nan, state, ego, target_speed[i], p
                    ),
                )
            action[i, 1] = min(max(acc, -p[0]), p[0])
        # Vehicle.step: clip_actions, kinematics, on_state_update
        v = state[i, 2]
        if v > p[10]:
            action[i, 1] = min(action[i, 1], 1.0 * (p[10] - v))
        elif v < p[11]:
            action[i, 1] = max(action[i, 1], 1.0 * (p[11] - v))
        beta = math.atan(1.0 / 2.0 * math.tan(action[i, 0]))
        h = state[i, 3]
        state[i, 0] += v * math.cos(h + beta) * dt
        state[i, 1] += v * math.sin(h + beta) * dt
        state[i, 3] = h + v * math.sin(beta) / (length[i] / 2.0) * dt
        # a braking car stops: highway-env's MIN_SPEED (-40 m/s) would let an IDM car that
        # overshoots behind a stopped one drive backwards, which the prediction (v >= 0) excludes
        state[i, 2] = max(v + action[i, 1] * dt, 0.0)
        if k == 0:
            lane_idx[i] = _closest_lane(lanes, state[i, 0], state[i, 1], state[i, 3])


def _lane_row(lane: AbstractLane) -> list[float]:
    """One row of the compiled lane table (``_LANE_COLS`` values) of a highway-env lane."""
    lim = float("nan") if lane.speed_limit is None else float(lane.speed_limit)
    if isinstance(lane, StraightLane) and type(lane) is StraightLane:  # not a SineLane
        geo = [0.0, *map(float, lane.start), *map(float, lane.direction), float(lane.heading)]
    elif type(lane) is CircularLane:
        geo = [
            1.0,
            *map(float, lane.center),
            float(lane.radius),
            float(lane.start_phase),
            float(lane.direction),
        ]
    else:
        raise TypeError(f"no compiled geometry for {type(lane).__name__}")
    return [*geo, float(lane.length), float(lane.width_at(0.0)), lim]


@dataclass
class _Car:
    spec: TrafficCar
    vehicle: Vehicle | None  # the highway-env object (``"highway-env"`` backend only)
    line: ReferenceLine


class Traffic:
    """The other cars of one episode, driven by highway-env's IDM (see the module docstring).

    Parameters
    ----------
    spec : ScenarioSpec
    np_random : numpy.random.Generator
        The env's generator (handed to highway-env's road, whose drivers may draw from it).
    backend : {"auto", "compiled", "highway-env"}
        Which implementation moves the cars; ``"compiled"`` raises ``ValueError`` for a scenario
        it does not support (MOBIL lane changes or branching roads).
    """

    def __init__(
        self, spec: ScenarioSpec, np_random: np.random.Generator, backend: str = "auto"
    ) -> None:
        if backend not in BACKENDS:
            raise ValueError(f"unknown traffic backend {backend!r}; valid: {list(BACKENDS)}")
        for car in spec.cars:
            if car.kind not in _KINDS:
                raise ValueError(f"unknown car kind {car.kind!r}; valid: idm, constant, parked")
        self.network, self.lane_lines = build_network(spec)
        self.road = HwRoad(network=self.network, vehicles=[], np_random=np_random)
        self._lane_keys = [
            (f, t, i)
            for f, tos in self.network.graph.items()
            for t, ls in tos.items()
            for i in range(len(ls))
        ]
        why = self._unsupported(spec)
        if backend == "compiled" and why:
            raise ValueError(f"the compiled traffic backend does not support this scenario: {why}")
        self.backend = "highway-env" if backend == "highway-env" or why else "compiled"
        self.cars: list[_Car] = []
        self._sizes = np.array([[c.length, c.width] for c in spec.cars], dtype=float).reshape(-1, 2)
        self._ego_state = np.array(spec.ego_start, dtype=float)
        if self.backend == "compiled":
            self._init_compiled(spec)
        else:
            self._init_highway_env(spec)
        x0, y0, v0, th0 = spec.ego_start
        self.ego = EgoCar(self.road, np.array([x0, y0]), heading=th0, speed=v0)
        self.road.vehicles.append(self.ego)

    def _unsupported(self, spec: ScenarioSpec) -> str:
        if any(c.kind == "idm" and c.lane_change for c in spec.cars):
            return "MOBIL lane changes"
        graph = self.network.graph
        for f, t, _ in self._lane_keys:
            succ = graph.get(t, {})
            if len(succ) > 1:
                return f"road node {t!r} branches"
            if any(len(ls) != len(graph[f][t]) for ls in succ.values()):
                return f"the lane count changes at {t!r}"
        for f, t, i in self._lane_keys:
            lane = graph[f][t][i]
            if type(lane) not in (StraightLane, CircularLane):
                return f"lane type {type(lane).__name__}"
        return ""

    def _init_highway_env(self, spec: ScenarioSpec) -> None:
        for car in spec.cars:
            line = self.lane_lines[(car.road, car.lane)]
            x, y, th, _ = line.evaluate(car.s)
            pos = np.array([float(x), float(y)])
            veh: Vehicle
            if car.kind == "idm":
                veh = RouteIDMVehicle(
                    self.road,
                    pos,
                    heading=float(th),
                    speed=car.speed,
                    target_speed=car.target_speed if car.target_speed is not None else car.speed,
                    enable_lane_change=car.lane_change,
                )
            else:
                veh = Vehicle(self.road, pos, heading=float(th), speed=car.speed)
            veh.LENGTH = car.length
            veh.WIDTH = car.width
            self.road.vehicles.append(veh)
            self.cars.append(_Car(car, veh, line))

    def _init_compiled(self, spec: ScenarioSpec) -> None:
        graph = self.network.graph
        index = {key: j for j, key in enumerate(self._lane_keys)}
        self._lanes = np.array([_lane_row(graph[f][t][i]) for f, t, i in self._lane_keys])
        assert self._lanes.shape == (len(self._lane_keys), _LANE_COLS)
        nxt = []
        for f, t, i in self._lane_keys:  # RoadNetwork.next_lane without a route
            succ = graph.get(t, {})
            nxt.append(index[(t, next(iter(succ)), i)] if succ else index[(f, t, i)])
        self._lane_next = np.array(nxt, dtype=np.int64)
        n = len(spec.cars)
        self._state = np.zeros((n, 4))
        self._length = np.array([c.length for c in spec.cars], dtype=float)
        self._kind = np.array([_KINDS[c.kind] for c in spec.cars], dtype=np.int64)
        self._target_speed = np.zeros(n)
        self._lane_idx = np.zeros(n, dtype=np.int64)
        self._action = np.zeros((n, 2))
        for j, car in enumerate(spec.cars):
            line = self.lane_lines[(car.road, car.lane)]
            x, y, th, _ = line.evaluate(car.s)
            self._state[j] = (float(x), float(y), float(car.speed), float(th))
            key = self.network.get_closest_lane_index(self._state[j, :2], float(th))
            self._lane_idx[j] = index[key]
            target = car.target_speed if car.target_speed is not None else car.speed
            self._target_speed[j] = target or car.speed  # ControlledVehicle's `or`
            self.cars.append(_Car(car, None, line))
        self._target_idx = self._lane_idx.copy()

    def set_ego(self, state: FloatArray) -> None:
        """Write the true ego state into highway-env's view of the ego."""
        self._ego_state[:] = state
        self.ego.position = np.array([state[0], state[1]])
        self.ego.speed = float(state[2])
        self.ego.heading = float(state[3])

    def step(self, dt: float, decide: bool = True) -> None:
        """Advance every other car by ``dt`` seconds.

        Parameters
        ----------
        dt : float
            Integration step, s.
        decide : bool
            Whether the IDM/MOBIL drivers choose a new command now; otherwise they keep their last
            one (drivers decide at a lower rate than the integration, like highway-env's
            policy/simulation frequencies).
        """
        if self.backend == "compiled":
            if len(self.cars):
                _traffic_step(
                    self._lanes,
                    self._lane_next,
                    self._state,
                    self._length,
                    self._kind,
                    self._target_speed,
                    self._lane_idx,
                    self._target_idx,
                    self._action,
                    self._ego_state,
                    float(dt),
                    bool(decide),
                    _PARAMS,
                )
            return
        for car in self.cars:
            kind = car.spec.kind
            veh = car.vehicle
            assert veh is not None
            if kind == "idm":
                if decide:
                    veh.act()
                veh.step(dt)
                veh.speed = max(float(veh.speed), 0.0)  # never backwards (as in _traffic_step)
            elif kind == "constant":
                veh.act({"acceleration": 0.0, "steering": 0.0})
                veh.step(dt)

    def states(self) -> FloatArray:
        """True states ``[p_x, p_y, v, theta]`` of the other cars, shape (n, 4) (a copy)."""
        if self.backend == "compiled":
            return self._state.copy()
        if not self.cars:
            return np.zeros((0, 4))
        return np.array(
            [
                [*c.vehicle.position, c.vehicle.speed, c.vehicle.heading]  # type: ignore[union-attr]
                for c in self.cars
            ],
            dtype=np.float64,
        )

    def sizes(self) -> FloatArray:
        """Footprint ``[length, width]`` of the other cars, shape (n, 2) (a copy)."""
        return self._sizes.copy()

    def lane_of(self, i: int) -> ReferenceLine:
        """Centre line of the lane car ``i`` drives in (its target lane for IDM drivers)."""
        car = self.cars[i]
        if self.backend == "compiled":
            if car.spec.kind != "idm":
                return car.line
            lane_id = self._lane_keys[int(self._target_idx[i])][2]
            return self.lane_lines.get((car.spec.road, int(lane_id)), car.line)
        veh = car.vehicle
        if isinstance(veh, IDMVehicle) and veh.target_lane_index is not None:
            _from, _to, lane_id = veh.target_lane_index
            return self.lane_lines.get((car.spec.road, int(lane_id)), car.line)
        return car.line
