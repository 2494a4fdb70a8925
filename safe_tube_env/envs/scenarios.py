"""The paper's reference scenarios (DESIGN §6) and a randomized family for training.

A scenario is a pure description: the roads (reference lines with lanes), the ego start and
reference speed, and the traffic cars. :mod:`safe_tube_env.envs.traffic` turns it into
highway-env road networks and vehicles.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from safe_tube_env.dynamics import KinematicBicycle
from safe_tube_env.envs.config import SCENARIOS
from safe_tube_env.road.reference_line import ReferenceLine, Road, Segment

__all__ = [
    "SHOULDER",
    "RoadSpec",
    "ScenarioSpec",
    "TrafficCar",
    "build_scenario",
    "spawn_clearance",
]

SHOULDER = 1.0
"""Paved shoulder beyond the outer lane markings of every scenario road, m (drivable; leaving it
is off-road). A 2 m car in a 4 m lane keeps 1 m to each marking; with paper-level perception
error (0.2 m, 0.1 rad) a certified controller needs about 1.8 m from its lane centre to the edge
of the drivable area, which the shoulder provides on the outer lanes."""


@dataclass(frozen=True)
class RoadSpec:
    """A named road of the map: a reference line with lanes at lateral offsets."""

    name: str
    road: Road


@dataclass(frozen=True)
class TrafficCar:
    """One other car.

    Parameters
    ----------
    road : str
        Name of the road it drives on.
    lane : int
        Index into that road's ``lane_offsets``.
    s : float
        Start arc length along the lane, m.
    speed : float
        Start speed, m/s.
    kind : str
        ``"idm"`` (highway-env IDM driver), ``"constant"`` (constant speed along its lane, ignores
        others: the paper's crossing car) or ``"parked"``.
    target_speed : float or None
        IDM desired speed, m/s (``None``: the start speed).
    lane_change : bool
        Whether the IDM driver may change lanes (MOBIL).
    length, width : float
        Footprint, m.
    """

    road: str
    lane: int
    s: float
    speed: float
    kind: str = "idm"
    target_speed: float | None = None
    lane_change: bool = False
    length: float = 5.0
    width: float = 2.0
    is_target: bool = False


@dataclass(frozen=True)
class ScenarioSpec:
    """A complete episode description.

    Parameters
    ----------
    name : str
        Scenario family.
    roads : tuple of RoadSpec
        All roads; the first is the ego road (its reference line is the Frenet frame).
    ego_start : tuple of 4 floats
        True initial ego state ``[p_x, p_y, v, theta]``.
    reference_speed : float
        Desired ego speed, m/s.
    cars : tuple of TrafficCar
    max_time : float
        Episode length, s.
    safe_distance : float
        Minimum safe centre distance to the target car used in plots, m.
    """

    name: str
    roads: tuple[RoadSpec, ...]
    ego_start: tuple[float, float, float, float]
    reference_speed: float
    cars: tuple[TrafficCar, ...]
    max_time: float
    safe_distance: float = 3.5

    @property
    def ego_road(self) -> Road:
        """The road whose reference line is the ego's Frenet frame."""
        return self.roads[0].road


def _start_on(ref: ReferenceLine, s: float, speed: float) -> tuple[float, float, float, float]:
    x, y, th, _ = ref.evaluate(s)
    return (float(x), float(y), float(speed), float(th))


def _overtake(rng: np.random.Generator) -> ScenarioSpec:
    ref = ReferenceLine([Segment(700.0)])
    road = Road(ref, lane_offsets=(0.0, 4.0), lane_width=4.0, speed_limit=30.0, shoulder=SHOULDER)
    j = rng.uniform(-1.0, 1.0, size=6)
    cars = (
        TrafficCar("main", 0, 30.0 + 3.0 * j[0], 8.0, target_speed=8.0, is_target=True),
        TrafficCar("main", 1, -45.0 + 5.0 * j[1], 22.0 + j[2], target_speed=22.0 + j[2]),
        TrafficCar("main", 1, 110.0 + 5.0 * j[3], 14.0 + j[4], target_speed=14.0 + j[4]),
        TrafficCar("main", 0, 260.0 + 10.0 * j[5], 0.0, kind="parked"),
    )
    return ScenarioSpec(
        "overtake", (RoadSpec("main", road),), _start_on(ref, 0.0, 0.0), 25.0, cars, 25.0
    )


def _arrival_time(distance: float, v_ref: float, wheelbase: float, dt: float) -> float:
    """Time for a speed-tracking ego (``a = clip(v_ref - v, -6, 3)``) from rest to ``distance``."""
    model = KinematicBicycle(wheelbase)
    x = np.zeros(4)
    t = 0.0
    while x[0] < distance and t < 60.0:
        a = float(np.clip(v_ref - x[2], -6.0, 3.0))
        x = model.step(x, np.array([a, 0.0]), dt)
        t += dt
    return t


def _intersection(rng: np.random.Generator) -> ScenarioSpec:
    x_c = 50.0
    ref = ReferenceLine([Segment(250.0)], start=(0.0, 0.0, 0.0))
    road = Road(ref, lane_offsets=(0.0, 4.0), lane_width=4.0, speed_limit=30.0, shoulder=SHOULDER)
    cross_ref = ReferenceLine([Segment(200.0)], start=(x_c, -100.0, np.pi / 2))
    cross = Road(
        cross_ref,
        lane_offsets=(0.0, -4.0),
        lane_width=4.0,
        speed_limit=15.0,
        shoulder=SHOULDER,
    )
    t_arr = _arrival_time(x_c, 25.0, 2.7, 0.05) + rng.uniform(-0.2, 0.2)
    s_cross = 100.0 - 5.0 * t_arr  # reaches the ego lane centre (y = 0) when the ego does
    cars = (TrafficCar("cross", 0, s_cross, 5.0, kind="constant", is_target=True),)
    return ScenarioSpec(
        "intersection",
        (RoadSpec("main", road), RoadSpec("cross", cross)),
        _start_on(ref, 0.0, 0.0),
        25.0,
        cars,
        12.0,
    )


def _curve(rng: np.random.Generator, radius: float = 90.0, sign: float = 1.0) -> ScenarioSpec:
    ref = ReferenceLine(
        [Segment(40.0), Segment(radius * 2.0 * np.pi / 3.0, sign / radius), Segment(150.0)]
    )
    road = Road(ref, lane_offsets=(0.0, 4.0), lane_width=4.0, speed_limit=25.0, shoulder=SHOULDER)
    j = rng.uniform(-1.0, 1.0, size=2)
    cars = (
        TrafficCar("main", 0, 10.0 + 0.5 * j[0], 6.0, target_speed=6.0, is_target=True),
        TrafficCar("main", 1, 90.0 + 5.0 * j[1], 8.0, target_speed=8.0),
    )
    return ScenarioSpec(
        "curve", (RoadSpec("main", road),), _start_on(ref, 0.0, 6.0), 20.0, cars, 20.0
    )


SPAWN_BRAKE = 2.0  # m/s², the deceleration spawn_clearance assumes (module docstring below)
SPAWN_REACTION = 0.5  # s at the start speed before braking
SPAWN_MARGIN = 3.0  # m, for the perception and tube margins


def spawn_clearance(v0: float, length: float = 5.0) -> float:
    """Smallest centre distance ahead of the ego, in its lane, at which a random car spawns, m.

    ``length + SPAWN_MARGIN + v0 SPAWN_REACTION + v0² / (2 SPAWN_BRAKE)``: the ego starting at
    ``v0`` m/s can stop behind a car parked there (both ``length`` m long). Without it, a car
    parked 12 m ahead of an ego starting at 10 m/s made a collision unavoidable for any
    policy (soak seeds 198 and 258: the shield found no verified backup from the first step).
    ``SPAWN_BRAKE`` is low on purpose: at the first step the shield's GP has no data yet, its
    prior W gives a wide tube, and the tightened braking of its backups is only about
    2.4 m/s² (it reaches about 4.6 m/s² once W is learned).
    """
    if not np.isfinite(v0) or v0 < 0.0:
        raise ValueError(f"v0 must be a finite speed >= 0 m/s, got {v0!r}")
    return length + SPAWN_MARGIN + v0 * SPAWN_REACTION + v0 * v0 / (2.0 * SPAWN_BRAKE)


def _random(rng: np.random.Generator) -> ScenarioSpec:
    kind = rng.choice(["straight", "curve", "crossing"])
    v0 = float(rng.uniform(0.0, 12.0))
    v_ref = float(rng.uniform(15.0, 25.0))
    if kind == "crossing":
        base = _intersection(rng)
        speed = float(rng.uniform(3.0, 8.0))
        t_arr = _arrival_time(50.0, v_ref, 2.7, 0.05) + rng.uniform(-1.5, 1.5)
        car = TrafficCar(
            "cross",
            int(rng.integers(0, 2)),
            100.0 - speed * t_arr,
            speed,
            kind="constant",
            is_target=True,
        )
        extra = tuple(
            TrafficCar("main", 1, float(rng.uniform(-30.0, 120.0)), float(rng.uniform(5, 20)))
            for _ in range(int(rng.integers(0, 3)))
        )
        return ScenarioSpec(
            "random", base.roads, (*base.ego_start[:2], v0, 0.0), v_ref, (car, *extra), 12.0
        )
    if kind == "curve":
        radius = float(rng.uniform(60.0, 200.0))
        sign = float(rng.choice([-1.0, 1.0]))
        ref = ReferenceLine(
            [
                Segment(30.0),
                Segment(radius * float(rng.uniform(0.5, 2.0)), sign / radius),
                Segment(150.0),
            ]
        )
    else:
        ref = ReferenceLine([Segment(600.0)])
    n_lanes = int(rng.integers(2, 4))
    offsets = tuple(4.0 * i for i in range(n_lanes))
    road = Road(ref, lane_offsets=offsets, lane_width=4.0, speed_limit=30.0, shoulder=SHOULDER)
    cars_list: list[TrafficCar] = []
    occupied: list[tuple[int, float]] = []
    s_clear = spawn_clearance(v0)
    for _ in range(int(rng.integers(1, 6))):
        lane = int(rng.integers(0, n_lanes))
        s = float(rng.uniform(12.0, 150.0))
        if lane == 0:  # in the ego's lane: beyond its stopping distance (spawn_clearance)
            s = max(s, s_clear)
        if any(ln == lane and abs(s - s2) < 12.0 for ln, s2 in occupied):
            continue
        occupied.append((lane, s))
        parked = lane == 0 and rng.uniform() < 0.15
        speed = 0.0 if parked else float(rng.uniform(4.0, 18.0))
        cars_list.append(
            TrafficCar(
                "main",
                lane,
                s,
                speed,
                kind="parked" if parked else "idm",
                target_speed=speed,
                is_target=lane == 0,
            )
        )
    return ScenarioSpec(
        "random", (RoadSpec("main", road),), _start_on(ref, 0.0, v0), v_ref, tuple(cars_list), 15.0
    )


_BUILDERS: dict[str, Callable[[np.random.Generator], ScenarioSpec]] = {
    "overtake": _overtake,
    "intersection": _intersection,
    "curve": _curve,
    "random": _random,
}
assert tuple(_BUILDERS) == SCENARIOS


def build_scenario(name: str, rng: np.random.Generator) -> ScenarioSpec:
    """Build one episode of the scenario ``name`` with the randomness of ``rng``.

    Raises
    ------
    ValueError
        For an unknown scenario name (the message lists the valid ones).
    """
    if name not in _BUILDERS:
        raise ValueError(f"unknown scenario {name!r}; valid scenarios: {list(SCENARIOS)}")
    return _BUILDERS[name](rng)
