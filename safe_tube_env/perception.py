"""What the car perceives: the data a controller or the safety shield may read.

These containers are pure numpy (no gymnasium). The environment fills them each step with the true
states plus bounded sensor noise (DESIGN §2); the shield, the agents and the planner read only them.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from safe_tube_env.road.reference_line import ReferenceLine, Road

FloatArray = NDArray[np.float64]

__all__ = ["PerceivedObstacle", "Perception"]


@dataclass(frozen=True, eq=False)
class PerceivedObstacle:
    """A perceived other car.

    Parameters
    ----------
    state : ndarray, shape (4,)
        Perceived ``[p_x, p_y, v, theta]`` of its footprint centre (m, m, m/s, rad).
    length, width : float
        Footprint size, m (known exactly: the class of the car).
    lane : ReferenceLine or None
        Centre line of the map lane the car is matched to, for lane-following prediction; ``None``
        when the car is not on a known lane (constant-velocity prediction then).
    """

    state: FloatArray
    length: float
    width: float
    lane: ReferenceLine | None = None

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, PerceivedObstacle):
            return NotImplemented
        return (
            np.array_equal(self.state, other.state)
            and self.length == other.length
            and self.width == other.width
            and self.lane == other.lane
        )

    __hash__ = None  # type: ignore[assignment]


@dataclass(frozen=True, eq=False)
class Perception:
    """Everything the ego car perceives at one instant.

    Parameters
    ----------
    ego : ndarray, shape (4,)
        Perceived ego state ``[p_x, p_y, v, theta]`` (m, m, m/s, rad).
    obstacles : tuple of PerceivedObstacle
        Perceived other cars within sensor range.
    road : Road
        The ego road from the map: reference line (ego lane centre) and drivable band.
    time : float
        Simulation time, s.
    ego_length, ego_width : float
        Ego footprint, m.
    reference_speed : float or None
        The mission's desired speed, m/s (``None``: the road's speed limit).
    sensor_range : float or None
        Range of the perception, m: every car whose centre is within it is perceived
        (``None``: not stated). The shield holds a car that vanishes well inside it as occluded.
    """

    ego: FloatArray
    obstacles: tuple[PerceivedObstacle, ...]
    road: Road
    time: float
    ego_length: float = 5.0
    ego_width: float = 2.0
    reference_speed: float | None = None
    sensor_range: float | None = None

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, Perception):
            return NotImplemented
        return (
            np.array_equal(self.ego, other.ego)
            and self.obstacles == other.obstacles
            and self.road == other.road
            and self.time == other.time
            and (self.ego_length, self.ego_width) == (other.ego_length, other.ego_width)
            and self.reference_speed == other.reference_speed
            and self.sensor_range == other.sensor_range
        )

    __hash__ = None  # type: ignore[assignment]
