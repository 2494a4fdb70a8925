"""The paper's maneuvers, scored on the simulator's truth (true positions of ego and target).

:func:`safe_tube_env.evaluation.run_episode` runs the real env and the real tube-MPC stack
and marks the target passed when the true ego is one car length ahead of the true target
along the road. Without perception noise nothing but the planner and the shield decide
whether the car overtakes: before the planner continued its plans and the backups could brake
along a lane change, the car followed the slower car in both scenarios.
"""

from __future__ import annotations

import pytest

from safe_tube_env.evaluation import run_episode


def _episode(scenario: str) -> dict[str, object]:
    return run_episode(
        {"scenario": scenario, "noise": "none", "controller": "tube", "seed": 882000}
    )


@pytest.mark.slow
def test_overtakes_the_slow_car_on_the_straight_within_the_scenario() -> None:
    rec = _episode("overtake")
    assert not rec["collision"] and not rec["offroad"]
    assert rec["duration_s"] == pytest.approx(25.0)
    assert rec["passed"], "the ego never passed the 8 m/s car in 25 s"
    assert rec["stall_runs"] == []


@pytest.mark.slow
def test_overtakes_the_slow_car_in_the_curve_within_the_scenario() -> None:
    rec = _episode("curve")
    assert not rec["collision"] and not rec["offroad"]
    assert rec["passed"], "the ego never passed the 6 m/s car in the curve in 20 s"
