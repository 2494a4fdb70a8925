"""highway-env road networks and traffic built from our scenario descriptions.

We use highway-env's lane classes (:class:`StraightLane`, :class:`CircularLane`), its road network
and its IDM/MOBIL drivers, but never instantiate a highway-env *environment* (they mutate class
attributes process-wide). Collisions are not handled here: highway-env's push/impact model is never
called; the env tests exact footprint overlap itself.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from highway_env.road.lane import AbstractLane, CircularLane, LineType, StraightLane
from highway_env.road.road import Road as HwRoad
from highway_env.road.road import RoadNetwork
from highway_env.vehicle.behavior import IDMVehicle
from highway_env.vehicle.kinematics import Vehicle
from numpy.typing import NDArray

from safe_tube_env.envs.scenarios import ScenarioSpec, TrafficCar
from safe_tube_env.planning.reference_line import ReferenceLine, Road

FloatArray = NDArray[np.float64]

__all__ = ["EgoCar", "Traffic", "build_network"]


class EgoCar(Vehicle):
    """The ego car as highway-env sees it (for the IDM drivers and the road drawing).

    Its state is written by :class:`SafeTubeEnv` from our own plant; highway-env never steps it.
    """

    def step(self, dt: float) -> None:  # noqa: D102 - the env moves the ego itself
        return None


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
        x0, y0, th0 = (float(v) for v in ref.frenet_to_cartesian(s0, d))
        if k == 0.0:
            x1, y1, _ = ref.frenet_to_cartesian(s0 + seg.length, d)
            lanes.append(
                StraightLane([x0, y0], [float(x1), float(y1)], width=road.lane_width,
                             line_types=line_types, speed_limit=road.speed_limit)
            )
        else:
            xr, yr, thr, _ = ref.evaluate(s0)
            cx, cy = float(xr - np.sin(thr) / k), float(yr + np.cos(thr) / k)
            phase0 = float(np.arctan2(y0 - cy, x0 - cx))
            radius = abs(1.0 / k - d) if k > 0 else abs(1.0 / k) + d
            lanes.append(
                CircularLane([cx, cy], radius, phase0, phase0 + seg.length * k,
                             clockwise=k > 0, width=road.lane_width, line_types=line_types,
                             speed_limit=road.speed_limit)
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


@dataclass
class _Car:
    spec: TrafficCar
    vehicle: Vehicle
    line: ReferenceLine


class Traffic:
    """The other cars of one episode, driven by highway-env.

    Parameters
    ----------
    spec : ScenarioSpec
    np_random : numpy.random.Generator
        The env's generator (highway-env drivers draw their timers from it).
    """

    def __init__(self, spec: ScenarioSpec, np_random: np.random.Generator) -> None:
        self.network, self.lane_lines = build_network(spec)
        self.road = HwRoad(network=self.network, vehicles=[], np_random=np_random)
        self.cars: list[_Car] = []
        for car in spec.cars:
            line = self.lane_lines[(car.road, car.lane)]
            x, y, th, _ = line.evaluate(car.s)
            pos = np.array([float(x), float(y)])
            veh: Vehicle
            if car.kind == "idm":
                veh = IDMVehicle(
                    self.road, pos, heading=float(th), speed=car.speed,
                    target_speed=car.target_speed if car.target_speed is not None else car.speed,
                    enable_lane_change=car.lane_change,
                )
            elif car.kind in ("constant", "parked"):
                veh = Vehicle(self.road, pos, heading=float(th), speed=car.speed)
            else:
                raise ValueError(f"unknown car kind {car.kind!r}; valid: idm, constant, parked")
            veh.LENGTH = car.length
            veh.WIDTH = car.width
            self.road.vehicles.append(veh)
            self.cars.append(_Car(car, veh, line))
        x0, y0, v0, th0 = spec.ego_start
        self.ego = EgoCar(self.road, np.array([x0, y0]), heading=th0, speed=v0)
        self.road.vehicles.append(self.ego)

    def set_ego(self, state: FloatArray) -> None:
        """Write the true ego state into highway-env's view of the ego."""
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
        for car in self.cars:
            kind = car.spec.kind
            if kind == "idm":
                if decide:
                    car.vehicle.act()
                car.vehicle.step(dt)
            elif kind == "constant":
                car.vehicle.act({"acceleration": 0.0, "steering": 0.0})
                car.vehicle.step(dt)

    def states(self) -> FloatArray:
        """True states ``[p_x, p_y, v, theta]`` of the other cars, shape (n, 4)."""
        if not self.cars:
            return np.zeros((0, 4))
        return np.array(
            [[*c.vehicle.position, c.vehicle.speed, c.vehicle.heading] for c in self.cars],
            dtype=float,
        )

    def sizes(self) -> FloatArray:
        """Footprint ``[length, width]`` of the other cars, shape (n, 2)."""
        return np.array([[c.spec.length, c.spec.width] for c in self.cars], dtype=float).reshape(
            -1, 2
        )

    def lane_of(self, i: int) -> ReferenceLine:
        """Centre line of the lane car ``i`` drives in (its target lane for IDM drivers)."""
        car = self.cars[i]
        veh = car.vehicle
        if isinstance(veh, IDMVehicle) and veh.target_lane_index is not None:
            _from, _to, lane_id = veh.target_lane_index
            road_name = car.spec.road
            return self.lane_lines.get((road_name, int(lane_id)), car.line)
        return car.line
