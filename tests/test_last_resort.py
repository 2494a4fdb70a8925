"""The last resort brakes along a checked plan (``ShieldConfig.checked_last_resort``).

Found on overtake seed 883013 (paper noise) with the full stack and the nominal MPC: at 25 m/s
in the passing lane, 11 m behind a parked car in the home lane, no backup could be tracked and
the last resort braked at the limit. Its lane-holding law steered at once toward the end lane
of the last verified backup, the home lane, which that backup reached only beyond the parked
car, and the car ran into the parked car at 16.3 s (``docs/shield.md``). With the checked last
resort the braking plan is checked against the occupancy, followed and committed as one motion.

The independent truth is the simulator's collision flag on the true state: the fixed shield
must not collide on the episode, and the control (the switch off, everything else equal) must
still collide there, so the test exercises the hazard. Both run with the planner's following
distance off (``following_distance=False``): with it the planner keeps its distance to the
parked car on this seed and the hazard no longer arises, while the last resort is what is tested.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
import pytest

import safe_tube_env  # noqa: F401  (registers the envs)
from safe_tube_env.agents import NominalMPCAgent
from safe_tube_env.wrappers import ShieldConfig

SEED = 883013
STEPS = 400
"""20 s at 20 Hz: the recorded collision came at step 326 (16.3 s); 3.7 s more show that it was
not only postponed."""


def _run(checked: bool) -> dict[str, Any]:
    env = gym.make("SafeTube-v0", scenario="overtake", noise="paper")
    try:
        obs, info = env.reset(seed=SEED)
        agent = NominalMPCAgent(
            env, ShieldConfig(checked_last_resort=checked, following_distance=False)
        )
        statuses: list[str] = []
        for step in range(STEPS):
            action, _ = agent.predict(obs)
            assert np.all(np.isfinite(action))
            assert agent.last_result is not None
            statuses.append(agent.last_result.status)
            obs, _, term, trunc, info = env.step(action)
            if info["collision"] or info["offroad"]:
                return {"collision": bool(info["collision"]), "step": step, "statuses": statuses}
            if term or trunc:
                break
        return {"collision": False, "step": None, "statuses": statuses}
    finally:
        env.close()


@pytest.fixture(scope="module")
def runs() -> dict[bool, dict[str, Any]]:
    return {checked: _run(checked) for checked in (True, False)}


def test_checked_last_resort_avoids_the_parked_car(runs: dict[bool, dict[str, Any]]) -> None:
    fixed = runs[True]
    assert fixed["step"] is None, f"collision or off-road at step {fixed['step']}"
    # the hazard was met: the last resort acted on this episode
    assert "infeasible" in fixed["statuses"]


def test_without_the_check_the_collision_returns(runs: dict[bool, dict[str, Any]]) -> None:
    control = runs[False]
    assert control["collision"], "the control run no longer collides: the test lost its hazard"
    assert 300 <= control["step"] <= 340
