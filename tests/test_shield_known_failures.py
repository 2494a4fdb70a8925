"""Known shield failures, replayed from recorded policy actions (no torch needed).

``tests/data/shield_known_failures.json`` holds the deterministic actions of SB3 agents on
validation seeds of ``SafeTube-Random-v0`` (paper noise) whose shielded episodes end in a
collision (README, *Where the shield still fails*):

* seed 2000019, three PPO agents: a crossing the agents approach at 12-14 m/s while a car crosses
  at a constant 6.5 m/s; the committed backup is lost (re-verified with a weaker deceleration as
  the GP's W grows under hard braking, or no longer trackable because a next-lane follower's
  horizon hull cuts the IRIS region behind the ego), and the last resort brakes into the
  crossing car's path;
* seed 2000033, a SAC agent with the shield added at evaluation: on a curved road the ego comes
  to a stop and a following IDM car runs into it.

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

DATA = Path(__file__).parent / "data" / "shield_known_failures.json"
RECORD: dict[str, Any] = json.loads(DATA.read_text())
EPISODES = RECORD["episodes"]
IDS = [
    e["agent"].split(",")[0].replace(" ", "-") + f"-{e['seed']}-{i}" for i, e in enumerate(EPISODES)
]


def _replay(seed: int, actions: list[list[float]]) -> tuple[bool, float]:
    """(collision, time of the last step in s) of the actions replayed through the shield."""
    env = TubeMPCShield(gym.make(RECORD["env_id"], noise=RECORD["noise"]))
    try:
        env.reset(seed=seed)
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


# on this branch episode 0 is avoided (the committed backup is re-verified at its own
# deceleration); episodes 1 and 2 still collide (a next-lane follower's horizon hull cuts the
# IRIS region behind the ego and the tube MPC becomes infeasible), and so does episode 3
# (standstill, rear-ended by a follower)
_KNOWN = pytest.mark.xfail(
    strict=True,
    raises=AssertionError,
    reason="known shield failure (README: Where the shield still fails)",
)
FIXED_HERE = {0}
CASES = [
    pytest.param(e, id=i, marks=() if k in FIXED_HERE else (_KNOWN,))
    for k, (e, i) in enumerate(zip(EPISODES, IDS, strict=True))
]


@pytest.mark.parametrize("episode", CASES)
def test_shield_avoids_the_recorded_collision(episode: dict[str, Any]) -> None:
    collided, t = _replay(int(episode["seed"]), episode["actions"])
    assert not collided, f"collision at {t:.2f} s (recorded at {episode['collision_time_s']} s)"
