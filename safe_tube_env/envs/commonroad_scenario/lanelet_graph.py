"""Routes over a CommonRoad lanelet graph, and the lanelet (and map lane) of a road user.

Imports no gymnasium.
"""

from __future__ import annotations

import heapq
import math

import numpy as np
from numpy.typing import NDArray

from safe_tube_env.envs.commonroad_scenario.polylines import (
    fit_reference_line,
    join_polylines,
    points_in_polygon,
    polyline_heading,
    polyline_length,
    wrap_angle,
)
from safe_tube_env.road.commonroad import Lanelet, Scenario
from safe_tube_env.road.reference_line import ReferenceLine

FloatArray = NDArray[np.float64]

__all__ = [
    "LANE_CHANGE_COST",
    "LaneMatcher",
    "backbone_chain",
    "find_route",
    "initial_lanelet",
    "lanelets_containing",
    "opposite_direction_neighbours",
    "predecessors",
    "same_direction_neighbours",
    "successors",
]

LANE_CHANGE_COST = 5.0
"""Route cost of a move to a same-direction neighbour lanelet, m."""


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
            wrap_angle(polyline_heading(scenario.lanelets[i].center, np.asarray(point)) - heading)
        ),
    )


def same_direction_neighbours(ll: Lanelet) -> list[int]:
    """Ids of the lanelet's left and right neighbours that run in its direction.

    Parameters
    ----------
    ll : Lanelet

    Returns
    -------
    list of int
        The left neighbour first, if it is a same-direction one, then the right.
    """
    out = []
    if ll.adjacent_left is not None and ll.adjacent_left_same:
        out.append(ll.adjacent_left)
    if ll.adjacent_right is not None and ll.adjacent_right_same:
        out.append(ll.adjacent_right)
    return out


def opposite_direction_neighbours(ll: Lanelet) -> list[int]:
    """Ids of the lanelet's left and right neighbours that run against its direction.

    Parameters
    ----------
    ll : Lanelet

    Returns
    -------
    list of int
        The left neighbour first, if it is an opposite-direction one, then the right.
    """
    out = []
    if ll.adjacent_left is not None and not ll.adjacent_left_same:
        out.append(ll.adjacent_left)
    if ll.adjacent_right is not None and not ll.adjacent_right_same:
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
        moves = [(s, polyline_length(ll.center)) for s in successors(scenario, lid)]
        moves += [(n, LANE_CHANGE_COST) for n in same_direction_neighbours(ll)]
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
        for n in same_direction_neighbours(scenario.lanelets[todo.pop()]):
            if n not in seen:
                seen.add(n)
                todo.append(n)
    return seen


def backbone_chain(
    scenario: Scenario, route: tuple[int, ...], ahead: float, behind: float
) -> list[int]:
    """The backbone: the successor chain through the route's last lanelet.

    Extended backward over predecessors beside the route until the start's lateral group is
    reached, then ``behind`` m further back over first predecessors, and forward over first
    successors until ``ahead`` m past the route's end (see
    :mod:`safe_tube_env.envs.commonroad_scenario`, *Reference line*).

    Parameters
    ----------
    scenario : Scenario
    route : tuple of int
        Lanelet ids of the route (start first).
    ahead, behind : float
        Lengths to extend the chain forward and backward, m.

    Returns
    -------
    list of int
        Lanelet ids of the chain in driving order.
    """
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
        back += polyline_length(lls[preds[0]].center)
    # forward: first successors until `ahead` m past the route's end
    fwd = 0.0
    while fwd < ahead:
        succ = [s for s in successors(scenario, chain[-1]) if s not in chain]
        if not succ:
            break
        chain.append(succ[0])
        fwd += polyline_length(lls[succ[0]].center)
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
            err = abs(wrap_angle(polyline_heading(ll.center, pt) - heading))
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
                ahead += polyline_length(sc.lanelets[succ[0]].center)
            self._lines[lid] = fit_reference_line(
                join_polylines([sc.lanelets[i].center for i in chain])
            )[0]
        return self._lines[lid]
