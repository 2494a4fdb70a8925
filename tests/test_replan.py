"""Re-planning from the previous plan (temporal consistency) and the lane-change backup."""

from __future__ import annotations

import numpy as np
import pytest

from safe_tube_env.planning import (
    REJECTION_REASONS,
    FrenetPlanner,
    FrenetState,
    ReferenceLine,
    Road,
    Segment,
    emergency_stop_plan,
)
from safe_tube_env.planning.replan import ReplanTolerance, replan_start
from safe_tube_env.prediction import predict

STRAIGHT = ReferenceLine([Segment(600.0)])
TWO_LANES = Road(STRAIGHT, lane_offsets=(0.0, 4.0), lane_width=4.0, speed_limit=30.0)
PLANNER = FrenetPlanner()
EMPTY = predict([], 4.0, 0.1)


def _lane_change_plan(ego: FrenetState):  # type: ignore[no-untyped-def]
    # d_ref = 4: the cost prefers the left lane, so the plan changes lanes
    return PLANNER.plan(ego, EMPTY, TWO_LANES, reference_speed=15.0, target_offset=4.0)


def test_a_followed_plan_is_continued_at_its_own_state() -> None:
    plan = _lane_change_plan(FrenetState(s=10.0, s_dot=15.0))
    assert plan.d[-1] == pytest.approx(4.0)
    k = 3  # t = 0.3 s, a grid point: the interpolation is the plan's own sample
    measured = FrenetState(
        s=float(plan.s[k]) + 0.3, s_dot=float(plan.s_dot[k]) - 0.2, d=float(plan.d[k]) + 0.1
    )
    start, follows = replan_start(plan, 0.3, measured)
    assert follows
    for name in ("s", "s_dot", "s_ddot", "d", "d_dot", "d_ddot"):
        assert getattr(start, name) == pytest.approx(float(getattr(plan, name)[k]), abs=1e-12)


@pytest.mark.parametrize(
    ("ds", "dd", "dv", "age"),
    [(2.0, 0.0, 0.0, 0.3), (0.0, 0.6, 0.0, 0.3), (0.0, 0.0, 1.2, 0.3), (0.0, 0.0, 0.0, 1.5)],
)
def test_a_car_off_its_plan_starts_afresh_at_zero_acceleration(
    ds: float, dd: float, dv: float, age: float
) -> None:
    plan = _lane_change_plan(FrenetState(s=10.0, s_dot=15.0))
    k = round(min(age, 0.3) / 0.1)
    measured = FrenetState(
        s=float(np.interp(age, plan.t, plan.s)) + ds,
        s_dot=float(plan.s_dot[k]) + dv,
        s_ddot=1.7,
        d=float(np.interp(age, plan.t, plan.d)) + dd,
        d_dot=0.4,
        d_ddot=0.3,
    )
    start, follows = replan_start(plan, age, measured)
    assert not follows
    assert (start.s, start.s_dot, start.d, start.d_dot) == (
        measured.s,
        measured.s_dot,
        measured.d,
        measured.d_dot,
    )
    assert start.s_ddot == 0.0 and start.d_ddot == 0.0


def test_an_emergency_plan_is_never_continued_and_bad_tolerances_are_refused() -> None:
    stop = emergency_stop_plan(FrenetState(s=0.0, s_dot=10.0), TWO_LANES)
    _, follows = replan_start(
        stop, 0.1, FrenetState(s=float(stop.s[1]), s_dot=float(stop.s_dot[1]))
    )
    assert not follows
    _, follows = replan_start(None, 0.1, FrenetState(s=0.0))
    assert not follows
    with pytest.raises(ValueError, match=r"ReplanTolerance\.d "):
        ReplanTolerance(d=0.0)


def _closed_loop(continue_plan: bool, seconds: float = 5.0) -> float:
    """Lateral offset after ``seconds`` of re-planning every 0.1 s with perfect tracking."""
    state = FrenetState(s=10.0, s_dot=15.0)
    plan = None
    for _ in range(round(seconds / 0.1)):
        if continue_plan and plan is not None:
            state, follows = replan_start(plan, 0.1, state)
            assert follows  # perfect tracking: the car is on its plan
        elif plan is not None:  # restart from the measured offset, no lateral motion
            state = FrenetState(s=state.s, s_dot=state.s_dot, d=state.d)
        plan = _lane_change_plan(state)
        state = plan.frenet_state(1)  # the car is where the plan says at t = 0.1 s
    return float(state.d)


def test_continuing_the_plan_completes_the_lane_change() -> None:
    # the first plan alone reaches the lane in at most 4 s (the quintic's end condition)
    first = _lane_change_plan(FrenetState(s=10.0, s_dot=15.0))
    assert float(np.interp(4.0, first.t, first.d)) == pytest.approx(4.0)
    assert _closed_loop(True) > 3.8
    # restarting each cycle without the lateral speed and acceleration: the quintic's first
    # 0.1 s moves a few millimetres, and the lane change does not get under way
    assert _closed_loop(False) < 0.5


def test_lane_change_backup_follows_the_quintic_in_arc_length() -> None:
    ego = FrenetState(s=20.0, s_dot=15.0)
    cfg = PLANNER.config  # a_min = -8 m/s²: the car stops after 15² / 16 = 14.1 m
    length = 12.0  # d'' peaks at 5.77 * 4 / 12² = 0.16 1/m < kappa_max = 0.2
    plan = emergency_stop_plan(ego, TWO_LANES, cfg, lateral_target=4.0, lateral_length=length)
    default = emergency_stop_plan(ego, TWO_LANES, cfg)
    assert plan.feasible, REJECTION_REASONS[plan.reason]
    np.testing.assert_allclose(plan.s, default.s)  # the braking is the same
    u = np.clip((plan.s - ego.s) / length, 0.0, 1.0)
    np.testing.assert_allclose(plan.d, 4.0 * (10 * u**3 - 15 * u**4 + 6 * u**5), atol=1e-9)
    assert plan.d[-1] == pytest.approx(4.0)
    # a move that short is beyond the curvature limit: d'' peaks at 5.77 * 4 / L² = 0.37 1/m
    sharp = emergency_stop_plan(ego, TWO_LANES, cfg, lateral_target=4.0, lateral_length=6.0)
    assert REJECTION_REASONS[sharp.reason] == "curvature"
    # a standing car holds its offset (no lateral move without motion)
    still = emergency_stop_plan(
        FrenetState(s=20.0, s_dot=0.5, d=0.3), TWO_LANES, cfg, lateral_target=4.0,
        lateral_length=15.0,
    )  # fmt: skip
    np.testing.assert_allclose(still.d, 0.3)
    with pytest.raises(ValueError, match="finite"):
        emergency_stop_plan(ego, TWO_LANES, cfg, lateral_target=float("nan"))
