"""The real shield on recorded traffic, and the fault rule, on the real CommonRoad files."""

from __future__ import annotations

from pathlib import Path

import gymnasium as gym
import numpy as np

import safe_tube_env  # noqa: F401
from safe_tube_env.envs.commonroad_scenario import RECORDED_TRAFFIC_PREDICTION, load_commonroad
from safe_tube_env.envs.commonroad_traffic import COMFORT_BRAKE, collision_at_fault
from safe_tube_env.shield import ShieldConfig
from safe_tube_env.wrappers import TubeMPCShield

DATA = Path(__file__).parent / "data" / "commonroad"
THROTTLE = np.array([1.0, 0.0], dtype=np.float32)


def _drive(env: gym.Env) -> dict:
    env.reset(seed=0)
    term = trunc = False
    info: dict = {}
    while not (term or trunc):
        _, _, term, trunc, info = env.step(THROTTLE)
    return info


def test_shield_prevents_the_at_fault_collision_of_full_throttle_on_us101() -> None:
    # NGSIM US-101, congested: full throttle runs into the slow queue ahead (the ego's fault).
    path = DATA / "USA_US101-4_1_T-1.xml"
    plain = _drive(gym.make("SafeTube-v0", scenario="commonroad", scenario_file=path))
    assert plain["collision"] and plain["at_fault"]
    shielded = _drive(
        TubeMPCShield(
            gym.make("SafeTube-v0", scenario="commonroad", scenario_file=path),
            config=ShieldConfig(prediction=RECORDED_TRAFFIC_PREDICTION),
        )
    )
    # the shielded ego never causes a collision and stays on the road (a non-reactive recorded
    # car may still run into it while it brakes or stands in its lane)
    assert not (shielded["collision"] and shielded["at_fault"])
    assert not shielded["offroad"]


def test_fault_rule_on_a_rear_end_in_deu_test() -> None:
    # DEU_Test: lane 1 is y in [0, 4] (read by hand); the recorded car 6 (4.5 x 2.1 m) drives
    # at 10 m/s along y = 2.
    ep = load_commonroad(DATA / "DEU_Test-1_1_T-1.xml")
    car = np.array([[40.0, 2.0, 10.0, 0.0]])
    size = np.array([[4.5, 2.1]])
    ego_standing = np.array([44.5, 2.0, 0.0, 0.0])  # rear bumper at 42.0, car's front at 42.25
    args = (0.05, 5.0, 2.0, car, size)
    assert not collision_at_fault(ep, ego_standing, ego_standing, *args)
    # braking at the comfort limit: not at fault; more gently: at fault
    prev = np.array([44.4, 2.0, 2.0, 0.0])
    hard = ego_standing.copy()
    hard[2] = 2.0 - COMFORT_BRAKE * 0.05
    assert not collision_at_fault(ep, hard, prev, *args)
    soft = hard.copy()
    soft[2] = 2.0 - 0.5 * COMFORT_BRAKE * 0.05
    assert collision_at_fault(ep, soft, prev, *args)
    # standing across the lane marking (y = 4) is not "in its lane": at fault
    across = np.array([44.5, 3.5, 0.0, 0.0])
    car_across = np.array([[40.0, 3.5, 10.0, 0.0]])
    assert collision_at_fault(ep, across, across, 0.05, 5.0, 2.0, car_across, size)
    # driving into a standing car ahead without braking is the ego's fault
    ahead = np.array([[49.0, 2.0, 0.0, 0.0]])
    moving = np.array([44.6, 2.0, 3.0, 0.0])
    assert collision_at_fault(ep, moving, moving, 0.05, 5.0, 2.0, ahead, size)


def test_fault_rule_counts_a_lanelet_joint_as_in_lane() -> None:
    # Lanker: lanelet 3630's last centre point is 3650's first (3630 -> 3650 by <successor>);
    # an ego standing on that joint, along the lane, is in its lane.
    ep = load_commonroad(DATA / "USA_Lanker-1_1_T-1.xml")
    lls = ep.scenario.lanelets
    joint = lls[3630].center[-1]
    assert np.allclose(joint, lls[3650].center[0])
    d = lls[3650].center[1] - joint
    heading = float(np.arctan2(d[1], d[0]))
    ego = np.array([joint[0], joint[1], 0.0, heading])
    u = np.array([np.cos(heading), np.sin(heading)])
    behind = np.array([[*(joint - 4.6 * u), 5.0, heading]])
    size = np.array([[4.5, 1.8]])
    assert not collision_at_fault(ep, ego, ego, 0.05, 5.0, 2.0, behind, size)
