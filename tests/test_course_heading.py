"""The heading bias measured against the car's motion, and the last resort that steers on it.

Truth: the kinematic bicycle (``safe_tube_env.dynamics``) driven with varying steering; the
perceived poses are the true ones plus known biases (constant, or the env's bounded random walk).
Closed loop: the real shield on the recorded A9 motorway, where the car starts with no verifiable
backup and a perception heading bias of about -0.09 rad.
"""

from __future__ import annotations

from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest

import safe_tube_env  # noqa: F401
from safe_tube_env.dynamics import KinematicBicycle
from safe_tube_env.envs.commonroad_scenario import RECORDED_TRAFFIC_PREDICTION
from safe_tube_env.shield import ShieldConfig
from safe_tube_env.shield.course import COURSE_WINDOW, course_heading_bias
from safe_tube_env.wrappers import TubeMPCShield

DATA = Path(__file__).parent / "data" / "commonroad"
DT = 0.05


def _drive(rng: np.random.Generator, n: int, v0: float) -> np.ndarray:
    """True states (n, 4) of the bicycle under random smooth steering and acceleration."""
    car = KinematicBicycle(2.7)
    x = np.array([rng.uniform(-50, 50), rng.uniform(-50, 50), v0, rng.uniform(-np.pi, np.pi)])
    out = [x]
    delta = rng.uniform(-0.05, 0.05)
    for _ in range(n - 1):
        delta = float(np.clip(delta + rng.uniform(-0.01, 0.01), -0.1, 0.1))
        x = car.step(x, np.array([rng.uniform(-1.0, 1.0), delta]), DT)
        out.append(x)
    return np.array(out)


def test_a_constant_bias_is_recovered_exactly() -> None:
    # every chord of the arc update points along the mean of its end headings, so biasing all
    # headings by b (and all positions by a constant) rotates the heading sum by exactly b
    rng = np.random.default_rng(0)
    for _ in range(200):
        X = _drive(rng, COURSE_WINDOW, rng.uniform(5.0, 30.0))
        b = rng.uniform(-0.1, 0.1)
        poses = np.column_stack((X[:, :2] + rng.uniform(-0.2, 0.2, 2), X[:, 3] + b))
        est = course_heading_bias(poses, bound=0.1)
        assert est is not None
        assert est == pytest.approx(b, abs=1e-9)


def test_a_random_walk_bias_is_recovered_within_its_change_over_the_window() -> None:
    # the env's perception error: a random walk per component, steps of at most 2 % of the bound
    rng = np.random.default_rng(1)
    bound = np.array([0.2, 0.2, 0.1])
    errs = []
    for _ in range(300):
        v0 = rng.uniform(5.0, 30.0)
        X = _drive(rng, COURSE_WINDOW, v0)
        e = np.empty((COURSE_WINDOW, 3))
        e[0] = rng.uniform(-1, 1, 3) * bound
        for k in range(1, COURSE_WINDOW):
            e[k] = np.clip(e[k - 1] + 0.02 * bound * rng.uniform(-1, 1, 3), -bound, bound)
        poses = np.column_stack((X[:, :2] + e[:, :2], X[:, 3] + e[:, 2]))
        est = course_heading_bias(poses, bound=0.1)
        assert est is not None
        chord = float(np.hypot(*(X[-1, :2] - X[0, :2])))
        drift_p = float(np.hypot(*(e[-1, :2] - e[0, :2])))
        # error bound: the heading bias's spread over the window plus the chord's rotation by
        # the change of the position error (with a little slack for the weights l_k)
        bound_k = float(np.ptp(e[:, 2])) + np.arcsin(drift_p / chord) + 2e-3
        err = abs(est - e[-1, 2])
        assert err <= bound_k
        errs.append(err)
    # and it is far better than the perceived heading itself (off by up to 0.1 rad)
    assert float(np.median(errs)) < 0.01


def test_no_estimate_without_motion_or_with_bad_poses() -> None:
    still = np.tile([1.0, 2.0, 0.3], (COURSE_WINDOW, 1))
    assert course_heading_bias(still, bound=0.1) is None
    short = np.array([[0.0, 0.0, 0.0], [2.9, 0.0, 0.0]])
    assert course_heading_bias(short, bound=0.1) is None
    assert course_heading_bias(np.array([[0.0, 0.0, 0.0], [5.0, 0.0, 0.0]]), 0.1) == 0.0
    assert course_heading_bias(np.array([[0.0, 0.0, 0.0], [np.nan, 0.0, 0.0]]), 0.1) is None
    assert course_heading_bias(np.zeros((1, 3)), 0.1) is None
    # clipped to the sensor bound: the bias cannot exceed it
    skew = np.array([[0.0, 0.0, 0.5], [5.0, 0.0, 0.5]])
    assert course_heading_bias(skew, bound=0.1) == pytest.approx(0.1)


def _a9_full_throttle(course_heading: bool) -> tuple[dict, float]:
    """Shielded full throttle on the A9 file, seed 0: the last info and the largest true
    heading error to the road over the first 0.85 s, rad."""
    env = TubeMPCShield(
        gym.make(
            "SafeTube-v0",
            scenario="commonroad",
            scenario_file=DATA / "DEU_A9-3_1_T-1.xml",
            noise="paper",
        ),
        config=ShieldConfig(prediction=RECORDED_TRAFFIC_PREDICTION, course_heading=course_heading),
    )
    _, info = env.reset(seed=0)
    ref = info["perception"].road.reference
    worst = 0.0
    term = trunc = False
    while not (term or trunc):
        _, _, term, trunc, info = env.step(np.array([1.0, 0.0], dtype=np.float32))
        x = info["true_state"]
        if info["time"] <= 0.85:
            s, _ = ref.to_frenet(x[:2])
            err = float(np.angle(np.exp(1j * (x[3] - ref.evaluate(s)[2]))))
            worst = max(worst, abs(err))
    return info, worst


def test_the_last_resort_holds_its_lane_under_a_heading_bias_on_the_a9() -> None:
    # no backup verifies from the first step (cold GP), so the last resort brakes in lane; the
    # perception's heading is off by about -0.09 rad. Steering on it, the car turns 0.08 rad
    # off the road's heading and its left corner leaves the 1.7 m band within 0.85 s.
    plain, worst_plain = _a9_full_throttle(course_heading=False)
    assert plain["offroad"] and worst_plain > 0.07
    info, _ = _a9_full_throttle(course_heading=True)
    assert not info["offroad"]
    assert not (info["collision"] and info.get("at_fault", False))
