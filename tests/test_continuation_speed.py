"""A chain of continuations follows the plan's speed (``ShieldConfig.continuation_follows_plan``).

Found on overtake seed 883157 (paper noise, full-stack tube MPC): at 1.5 m/s after the start the
fresh QP's terminal set was out of reach on every step (the reference started 0.12 m to the side
of the perceived car; 0.25 s at 1.5 m/s cannot make that up), so every step applied the
continuation of the last accepted solve. Its one-step extension held the last reference speed,
and the car crawled at 1.5-1.6 m/s for the whole 25 s while its plans asked for 7.5 m/s.

The independent truth is the simulator's true speed: with the extension toward the plan's speed
the car is past 5 m/s within 10 s, without it (everything else equal) it is still below 2 m/s.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
import pytest

import safe_tube_env  # noqa: F401  (registers the envs)
from safe_tube_env.agents import TubeMPCAgent
from safe_tube_env.wrappers import ShieldConfig

SEED = 883157
STEPS = 200  # 10 s


def _run(follows: bool) -> dict[str, Any]:
    env = gym.make("SafeTube-v0", scenario="overtake", noise="paper")
    try:
        obs, info = env.reset(seed=SEED)
        agent = TubeMPCAgent(env, ShieldConfig(continuation_follows_plan=follows))
        speeds: list[float] = []
        continued = 0
        for _ in range(STEPS):
            action, _ = agent.predict(obs)
            assert agent.last_result is not None
            continued += "continuation of the previous plan" in agent.last_result.reason
            obs, _, term, trunc, info = env.step(action)
            assert not info["collision"] and not info["offroad"]
            speeds.append(float(info["true_state"][2]))
            if term or trunc:
                break
        return {"speeds": np.array(speeds), "continued": continued}
    finally:
        env.close()


@pytest.fixture(scope="module")
def runs() -> dict[bool, dict[str, Any]]:
    return {follows: _run(follows) for follows in (True, False)}


def test_the_continuation_speeds_up_with_the_plan(runs: dict[bool, dict[str, Any]]) -> None:
    assert float(np.max(runs[True]["speeds"])) > 5.0


def test_without_it_the_chain_crawls(runs: dict[bool, dict[str, Any]]) -> None:
    control = runs[False]
    assert float(np.max(control["speeds"][100:])) < 2.0, "the control no longer crawls"
    assert control["continued"] > 100
