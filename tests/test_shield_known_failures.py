"""Known shield failures, replayed from recorded policy actions (no torch needed).

``tests/data/shield_crossing_failures.json`` holds the deterministic actions of three PPO agents
on validation seed 2000019 of ``SafeTube-Random-v0`` (paper noise): a crossing where the agents
approach at 12-14 m/s while a car crosses at a constant 6.5 m/s. Through ``TubeMPCShield`` each
episode ends in a collision (README, *Where the shield still fails*): the committed backup is
lost (re-verified with a weaker deceleration as the GP's W grows under hard braking, or no
longer trackable by the tube MPC), then both braking at the limit and continuing the pass meet
the predicted occupancy, and the last resort brakes into the crossing car's path.

The episodes are deterministic, so replaying the recorded actions open loop reproduces them
exactly (at the recorded times). The test is a strict ``xfail``: it fails as soon as the shield
avoids one of these collisions, so that the marker goes with the fix.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import pytest

import safe_tube_env  # noqa: F401  (registers the envs)
from safe_tube_env.wrappers import TubeMPCShield

DATA = Path(__file__).parent / "data" / "shield_crossing_failures.json"
RECORD: dict[str, Any] = json.loads(DATA.read_text())
EPISODES = RECORD["episodes"]
IDS = [e["agent"].split(",")[0].replace(" ", "-") + f"-{i}" for i, e in enumerate(EPISODES)]


def _replay(actions: list[list[float]]) -> tuple[bool, float]:
    """(collision, time of the last step in s) of the actions replayed through the shield."""
    env = TubeMPCShield(gym.make(RECORD["env_id"], noise=RECORD["noise"]))
    try:
        env.reset(seed=int(RECORD["seed"]))
        collided, t = False, 0.0
        for a in actions:
            _, _, term, trunc, info = env.step(np.asarray(a, dtype=np.float32))
            t = float(info["time"])
            collided = collided or bool(info["collision"])
            if term or trunc:
                break
        return collided, t
    finally:
        env.close()


# episode 0 is avoided since the committed backup is re-verified at its own deceleration;
# episodes 1 and 2 still collide: the tube MPC becomes infeasible at 14.3 m/s (the IRIS region
# ahead is cut short by the crossing car's sets) while the committed pass is still verified
_KNOWN = pytest.mark.xfail(
    strict=True,
    raises=AssertionError,
    reason="known shield failure at a crossing (README: Where the shield still fails)",
)
CASES = [
    pytest.param(e, id=i, marks=() if k == 0 else (_KNOWN,))
    for k, (e, i) in enumerate(zip(EPISODES, IDS, strict=True))
]


@pytest.mark.parametrize("episode", CASES)
def test_shield_avoids_the_crossing_collision(episode: dict[str, Any]) -> None:
    collided, t = _replay(episode["actions"])
    assert not collided, f"collision at {t:.2f} s (recorded at {episode['collision_time_s']} s)"
