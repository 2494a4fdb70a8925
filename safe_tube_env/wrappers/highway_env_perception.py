"""The project's :class:`~safe_tube_env.perception.Perception` built from a highway-env scene.

highway-env's state is exact (no sensor noise), so the perception is highway-env's state:

* ego ``[x, y, speed, heading]`` of highway-env's controlled vehicle (heading wrapped to
  ``[-pi, pi)``) and its ``LENGTH`` x ``WIDTH`` footprint;
* every other vehicle of ``road.vehicles`` and every static object of ``road.objects`` whose
  centre is within ``sensor_range`` of the ego's, with its state, its footprint and, for a
  vehicle on a lane, the centre line of the lane it follows (its ``target_lane_index`` when it
  has one, else its current lane) chained with the next lanes of its route, as a
  :class:`~safe_tube_env.road.reference_line.ReferenceLine`;
* the road: the ego's route (its current lane and the lanes that follow it: the shortest path to
  the env's ``config["destination"]`` when the env has one, else highway-env's own
  ``RoadNetwork.next_lane`` choice), as the reference line, and the drivable band of the lanes of
  the ego's current road segment (``RoadNetwork.all_side_lanes``), their lateral offsets from
  the reference and the ego lane's width and speed limit. The band extends past the outer lane
markings by the shoulder ``(lane_width - ego_width) / 2`` (1 m for highway-env's 4 m lanes and
2 m cars): a footprint inside the band has its centre within ``lane_width / 2`` of an outer
lane's centre, which is highway-env's own ``on_road`` test (``AbstractLane.on_lane``: the centre
within half the lane width). Without it a car in an outer lane, with the tube's margins, does not
fit its own lane and every backup there is off the road.

A chain stops where the next lane turns back by more than 90 degrees (in the intersection the
outbound lane's end node also starts the inbound lane of the same road; following it would be a
U-turn bridged by a 1 m radius arc, and one such arc in the reference makes
:meth:`Road.offroad_polygons`, which sizes its chord correction by the reference's largest
curvature, cover the whole road: IRIS then found its seed inside the off-road area).

The road is rebuilt when the ego leaves the segments its route covers or gets within half the
``route_length`` of the reference's end, and kept otherwise (a lane change on the same segment
keeps the same road, so the planner's Frenet frame stays put).

The band is the lanes of the ego's current segment, carried along the whole route: where a later
segment has fewer lanes (the end of an exit lane), the band claims lanes that stop. highway-env's
own ``on_road`` test is looser than the band (the vehicle's centre within the width of its closest
lane of any direction, where the band asks every footprint corner to be in a lane of its own
segment).
"""

from __future__ import annotations

import itertools
import math
from typing import Any

import numpy as np
from highway_env.road.lane import AbstractLane
from numpy.typing import NDArray

from safe_tube_env.perception import PerceivedObstacle, Perception
from safe_tube_env.road.reference_line import ReferenceLine, Road
from safe_tube_env.wrappers.highway_env_lanes import route_to_reference_line

FloatArray = NDArray[np.float64]
LaneIndex = tuple[str, str, int]

__all__ = ["HighwayPerception", "vehicle_state"]


def vehicle_state(obj: Any) -> FloatArray:
    """``[x, y, speed, heading]`` (m, m, m/s, rad, heading wrapped to ``[-pi, pi)``), (4,)."""
    th = float(obj.heading)
    return np.array(
        (
            float(obj.position[0]),
            float(obj.position[1]),
            float(obj.speed),
            (th + math.pi) % (2.0 * math.pi) - math.pi,
        )
    )


class HighwayPerception:
    """Builds a :class:`Perception` from a highway-env env's road and vehicles (module docstring).

    Parameters
    ----------
    sensor_range : float
        Centre distance within which other vehicles and objects are perceived, m.
    route_length : float
        How far ahead of the ego (m) the reference line and the other cars' lanes are chained.
    lane_tol : float
        Geometric tolerance of the lane conversion, m
        (:func:`~safe_tube_env.wrappers.highway_env_lanes.lane_segments`).
    """

    def __init__(self, sensor_range: float, route_length: float, lane_tol: float) -> None:
        self.sensor_range = float(sensor_range)
        self.route_length = float(route_length)
        self.lane_tol = float(lane_tol)
        self.reset()

    def reset(self) -> None:
        """Forget the episode's lanes and road (highway-env rebuilds its network on reset)."""
        self._lines: dict[tuple[LaneIndex, ...], ReferenceLine] = {}
        self._road: Road | None = None
        self._road_edges: set[tuple[str, str]] = set()

    # ---------------------------------------------------------------- lanes
    def _chain(
        self, network: Any, start: LaneIndex, route: list[Any] | None, position: FloatArray
    ) -> tuple[LaneIndex, ...]:
        """Lane indices from ``start`` along ``route`` (or highway-env's choice) for
        ``route_length`` m past ``position``."""
        lanes = [start]
        lane = network.get_lane(start)
        s_here = float(lane.local_coordinates(position)[0])
        ahead = float(lane.length) - s_here
        rt = list(route) if route else None
        while ahead < self.route_length and len(lanes) < 64:
            cur = lanes[-1]
            end = network.get_lane(cur).position(float(network.get_lane(cur).length), 0.0)
            nxt = network.next_lane(cur, route=rt, position=end)
            if nxt is None or tuple(nxt) == tuple(cur) or tuple(nxt) in lanes:
                break
            cur_lane, nxt_lane = network.get_lane(cur), network.get_lane(nxt)
            turn = float(nxt_lane.heading_at(0.0)) - float(cur_lane.heading_at(cur_lane.length))
            if abs((turn + math.pi) % (2.0 * math.pi) - math.pi) > 0.5 * math.pi:
                break  # a road that leads back (the intersection's outer node): not a route
            lanes.append(tuple(nxt))
            ahead += float(network.get_lane(nxt).length)
        return tuple(lanes)

    def _line(self, network: Any, chain: tuple[LaneIndex, ...]) -> ReferenceLine:
        line = self._lines.get(chain)
        if line is None:
            lanes: list[AbstractLane] = [network.get_lane(i) for i in chain]
            line, _ = route_to_reference_line(lanes, tol=self.lane_tol)
            self._lines[chain] = line
        return line

    def _vehicle_lane(self, network: Any, veh: Any) -> ReferenceLine | None:
        idx = getattr(veh, "target_lane_index", None) or getattr(veh, "lane_index", None)
        if idx is None:
            return None
        route = getattr(veh, "route", None)
        chain = self._chain(network, tuple(idx), route, np.asarray(veh.position, dtype=float))
        return self._line(network, chain)

    # ----------------------------------------------------------------- road
    def _ego_route(self, env: Any) -> list[Any] | None:
        ego = env.vehicle
        route = getattr(ego, "route", None)
        if route:
            return list(route)
        dest = env.config.get("destination") if hasattr(env, "config") else None
        if not dest:
            return None
        network = env.road.network
        try:
            path = network.shortest_path(ego.lane_index[1], dest)
        except (KeyError, ValueError):
            return None
        if not path:
            return None
        nodes = [ego.lane_index[1], *path] if path[0] != ego.lane_index[1] else path
        return [(a, b, None) for a, b in itertools.pairwise(nodes)]

    def road(self, env: Any) -> Road:
        """The ego's :class:`Road` (rebuilt as described in the module docstring)."""
        ego = env.vehicle
        network = env.road.network
        idx = tuple(ego.lane_index)
        pos = np.asarray(ego.position, dtype=float)
        if self._road is not None and idx[:2] in self._road_edges:
            s, _ = self._road.reference.to_frenet(pos)
            if float(s) < self._road.reference.length - 0.5 * self.route_length:
                return self._road
        chain = self._chain(network, idx, self._ego_route(env), pos)
        ref = self._line(network, chain)
        lane = network.get_lane(idx)
        offsets = []
        for side in network.all_side_lanes(idx):
            sl = network.get_lane(side)
            s_side = float(sl.local_coordinates(pos)[0])
            p = np.asarray(sl.position(s_side, 0.0), dtype=float)
            offsets.append(float(ref.to_frenet(p)[1]))
        if not offsets:
            offsets = [0.0]
        s_ego = float(lane.local_coordinates(pos)[0])
        limit = getattr(lane, "speed_limit", None)
        width = float(lane.width_at(s_ego))
        self._road = Road(
            ref,
            lane_offsets=tuple(sorted(offsets)),
            lane_width=width,
            speed_limit=float(limit) if limit else 30.0,
            shoulder=max(0.0, 0.5 * (width - float(ego.WIDTH))),
        )
        self._road_edges = {c[:2] for c in chain}
        return self._road

    # ----------------------------------------------------------- perception
    def perceive(self, env: Any, time: float | None = None) -> Perception:
        """The :class:`Perception` of highway-env's current scene.

        Parameters
        ----------
        env : highway_env.envs.common.abstract.AbstractEnv
            The unwrapped env (its ``vehicle``, ``road`` and ``config``).
        time : float, optional
            Time stamp, s (default ``env.time``).
        """
        ego = env.vehicle
        network = env.road.network
        ex = vehicle_state(ego)
        obstacles: list[PerceivedObstacle] = []
        n_vehicles = len(env.road.vehicles)
        for k, obj in enumerate([*env.road.vehicles, *env.road.objects]):
            if obj is ego:
                continue
            st = vehicle_state(obj)
            if math.hypot(st[0] - ex[0], st[1] - ex[1]) > self.sensor_range:
                continue
            if getattr(obj, "solid", True) is False:
                continue  # landmarks the vehicles drive through (parking spots, goals)
            # vehicles follow lanes; static objects (obstacles) get none
            lane = self._vehicle_lane(network, obj) if k < n_vehicles else None
            obstacles.append(
                PerceivedObstacle(
                    state=st, length=float(obj.LENGTH), width=float(obj.WIDTH), lane=lane
                )
            )
        return Perception(
            ego=ex,
            obstacles=tuple(obstacles),
            road=self.road(env),
            time=float(env.time if time is None else time),
            ego_length=float(ego.LENGTH),
            ego_width=float(ego.WIDTH),
            reference_speed=None,
        )
