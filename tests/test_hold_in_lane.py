"""The planner's view of cars beside the ego (prediction.beside_in_other_lane, hold_in_lane)."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from safe_tube_env.perception import PerceivedObstacle
from safe_tube_env.planning import ReferenceLine, Segment
from safe_tube_env.prediction import PredictionConfig, beside_in_other_lane, hold_in_lane, predict

LANE0 = ReferenceLine([Segment(300.0)])
LANE1 = LANE0.offset(4.0)
EGO = np.array([20.0, 0.0, 5.0, 0.0])


def _car(x: float, y: float, v: float, th: float, lane: ReferenceLine | None) -> PerceivedObstacle:
    return PerceivedObstacle(np.array([x, y, v, th]), 5.0, 2.0, lane)


def test_beside_means_same_way_and_a_metre_apart_sideways() -> None:
    cars = [
        _car(15.0, 4.0, 22.0, 0.0, LANE1),  # behind-left, 2 m gap: beside
        _car(45.0, 3.1, 8.0, 0.0, LANE1),  # ahead, |lat| = 3.1 >= 1 + 1 + 1: beside
        _car(45.0, 2.9, 8.0, 0.0, LANE1),  # 0.9 m gap only
        _car(30.0, 0.0, 8.0, 0.0, LANE0),  # in the ego's lane
        _car(30.0, -4.0, 8.0, np.pi, None),  # oncoming
        _car(50.0, -20.0, 5.0, np.pi / 2, None),  # crossing
    ]
    np.testing.assert_array_equal(
        beside_in_other_lane(cars, EGO, 2.0), [True, True, False, False, False, False]
    )
    assert beside_in_other_lane([], EGO, 2.0).shape == (0,)


def test_held_cars_get_their_particles_and_the_others_keep_their_sets() -> None:
    cfg = PredictionConfig(lane_yaw_rate=0.25, lane_heading_error=0.06)
    cars = [_car(15.0, 4.0, 22.0, 0.0, LANE1), _car(40.0, 0.0, 8.0, 0.0, LANE0)]
    occ = predict(cars, 4.0, 0.1, cfg)
    held = hold_in_lane(occ, cars, [True, False], cfg)
    m = cfg.splits
    particles = predict(cars[:1], 4.0, 0.1, replace(cfg, short_term_horizon=0.0))
    np.testing.assert_array_equal(held.polygons[:, :m], particles.polygons)
    np.testing.assert_array_equal(held.polygons[:, m:], occ.polygons[:, m:])
    # the particle of a car on its lane centre keeps its footprint's lateral extent, |y - 4| <= 1,
    # where the sound set reaches across the marking (y = 2) toward the ego within 0.5 s
    n_short = occ.short_term_steps
    assert np.all(np.abs(held.polygons[:n_short, :m, :, 1] - 4.0) <= 1.0 + 1e-9)
    assert occ.polygons[:n_short, :m, :, 1].min() < 2.0
    assert hold_in_lane(occ, cars, [False, False], cfg) is occ
    with pytest.raises(ValueError, match="entries"):
        hold_in_lane(occ, cars, [True], cfg)
