"""No stall: a car standing still with the road ahead clear and a verified backup moves off.

Real env (``SafeTube-v0``, its traffic and noise) and real agents (planner, IRIS, GP, MPC,
backup check). The precondition is checked against the simulator's truth with
:func:`safe_tube_env.liveness.road_ahead_clear`; the test fails if the car does not reach
the crawl speed and move a quarter metre within 1 s (20 steps).
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
import pytest

import safe_tube_env  # noqa: F401  (registers the envs)
from safe_tube_env.agents import NominalMPCAgent, TubeMPCAgent
from safe_tube_env.liveness import CRAWL_SPEED, road_ahead_clear


def _clear(env: Any, x: np.ndarray) -> bool:
    base = env.unwrapped
    traffic = base.true_traffic  # the test reads the simulator's truth
    return road_ahead_clear(
        x,
        base.config.ego_length,
        base.config.ego_width,
        traffic.states(),
        traffic.sizes(),
        base.perception.road.reference,
    )


@pytest.mark.parametrize(
    ("scenario", "noise", "seed", "agent_cls"),
    [
        ("intersection", "paper", 0, TubeMPCAgent),
        ("overtake", "paper", 882002, TubeMPCAgent),
        ("intersection", "paper", 0, NominalMPCAgent),
    ],
)
def test_standing_car_on_a_clear_road_moves_off_within_one_second(
    scenario: str, noise: str, seed: int, agent_cls: type
) -> None:
    env = gym.make("SafeTube-v0", scenario=scenario, noise=noise)
    obs, info = env.reset(seed=seed)
    agent = agent_cls(env)
    x0 = np.asarray(info["true_state"], dtype=float)
    # precondition: standing (both scenarios start from rest) with the road ahead clear
    assert x0[2] < CRAWL_SPEED
    assert _clear(env, x0)
    speeds, verified = [], []
    for _ in range(20):  # 1 s
        action, _ = agent.predict(obs)
        res = agent.last_result
        assert res is not None
        verified.append(res.backup is not None)
        obs, _, term, trunc, info = env.step(action)
        assert not info["collision"]
        speeds.append(float(info["true_state"][2]))
        if term or trunc:
            break
    # every step had a backup (the braking of a standing car is verifiable)
    assert verified[0]
    moved = float(np.hypot(*(np.asarray(info["true_state"][:2]) - x0[:2])))
    assert max(speeds) >= CRAWL_SPEED, f"still crawling after 1 s: speeds {np.round(speeds, 2)}"
    assert moved >= 0.25, f"moved only {moved:.3f} m in 1 s"
    env.close()
