"""Shield failures found on validation seeds, replayed from recorded policy actions (no torch).

``tests/data/shield_known_failures.json`` holds the deterministic actions of SB3 agents on
validation seeds of ``SafeTube-Random-v0`` (paper noise) whose shielded episodes ended in a
collision on the sources before the fixes (README, *Where the shield failed*); all five are
avoided now:

* seed 2000019, three PPO agents: a crossing the agents approach at 12-14 m/s while a car crosses
  at a constant 6.5 m/s. The committed backup was lost, either re-verified with a weaker
  deceleration as the GP's W grew under hard braking (fixed: it is re-verified at the
  deceleration it was committed with), or no longer trackable because a faster next-lane
  follower's sets at the end of the MPC horizon cut the IRIS region behind the ego's current
  footprint (fixed: time-windowed faces, ``ShieldConfig.iris_windows``); the last resort then
  braked into the crossing car's path;
* seed 2000033, a SAC agent with the shield added at evaluation: on a curved road the car
  comes to a stop (the policy brakes hard, and a slower car alongside in the next lane cut the
  region the same way) and a following IDM car runs into it. The env's IDM drivers, like
  highway-env's, took as leader only a car on their own lane segment, and the ego stood 6 m
  past the join of the curve and the next segment: the follower, 18 m behind at 11.5 m/s,
  braked only once it crossed the join (fixed in the traffic model: drivers look for a leader
  on the next segments of their road, ``safe_tube_env/envs/traffic.py``);
* seed 2000019 again (stop 21), a SAC agent with the shield added at evaluation: the committed
  pass across the crossing fails its re-verification at 2.70 s because a faster car coming up
  in the next lane (16.5 against 13.8 m/s, 5 m behind) has sound short-term sets that reach the
  ego's lane at 0.4 s whatever the ego does. Braking at the limit and continuing the pass both
  met the predicted occupancy, so the last resort braked, and the car stopped in the crossing
  car's path (which only braking meets, at 1.6 s). Fixed: when both meet it, the pass is
  continued if it meets no car earlier and one later (``ShieldConfig.least_bad_continuation``;
  the control test below shows the replay still collides without it).

The episodes are deterministic, so replaying the recorded actions open loop reproduces them
exactly; after the recording (which ends at the collision) the last action is held for 3 s
more, so that a collision only postponed also fails.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import gymnasium as gym
import pytest
from replay_actions import step_actions

import safe_tube_env  # noqa: F401  (registers the envs)
from safe_tube_env.wrappers import ShieldConfig, TubeMPCShield

DATA = Path(__file__).parent / "data" / "shield_known_failures.json"
RECORD: dict[str, Any] = json.loads(DATA.read_text())
EPISODES = RECORD["episodes"]
IDS = [
    e["agent"].split(",")[0].replace(" ", "-") + f"-{e['seed']}-{i}" for i, e in enumerate(EPISODES)
]


EXTRA_STEPS = 60
"""Steps (3 s) the last recorded action is repeated after the recording, which ends at the
collision: the shield must keep the car safe under any policy, also past that time."""


def _replay(
    seed: int, actions: list[list[float]], config: ShieldConfig | None = None
) -> tuple[bool, float]:
    """(collision, its time or the last step's in s) of the actions replayed through the shield."""
    env = TubeMPCShield(gym.make(RECORD["env_id"], noise=RECORD["noise"]), config=config)
    try:
        env.reset(seed=seed)
        return step_actions(env, actions, EXTRA_STEPS)
    finally:
        env.close()


@pytest.mark.parametrize("episode", EPISODES, ids=IDS)
def test_shield_avoids_the_recorded_collision(episode: dict[str, Any]) -> None:
    collided, t = _replay(int(episode["seed"]), episode["actions"])
    assert not collided, f"collision at {t:.2f} s (recorded at {episode['collision_time_s']} s)"


@pytest.mark.parametrize(
    "episode",
    [e for e in EPISODES if e.get("fixed_by") == "least_bad_continuation"],
    ids=lambda e: f"{e['seed']}",
)
def test_without_the_least_bad_continuation_the_recorded_collision_returns(
    episode: dict[str, Any],
) -> None:
    """Control: the replay still meets the crossing car when the last resort always brakes."""
    collided, t = _replay(
        int(episode["seed"]),
        episode["actions"],
        ShieldConfig(  # the recording shield's planner and backups (before docs/maneuvers.md)
            least_bad_continuation=False,
            plan_continuity=False,
            lane_change_backups=False,
            hold_beside_in_lane=False,
            nonnegative_speed=False,
        ),
    )
    assert collided and t == pytest.approx(episode["collision_time_s"])
