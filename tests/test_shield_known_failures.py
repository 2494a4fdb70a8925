"""Shield failures found on validation seeds, replayed from recorded policy actions (no torch).

``tests/data/shield_known_failures.json`` holds the deterministic actions of SB3 agents on
validation seeds of ``SafeTube-Random-v0`` (paper noise) whose shielded episodes ended in a
collision on the versions before the fixes (``docs/engineering_log.md``, *Where the shield
failed*). Each replay fails on a collision *or* on the car leaving the road, and each has a
control run: with the fixes undone (the episode's ``control`` entry) the recorded collision
returns at the recorded time, so the replay still exercises the hazard.

* seed 2000019, two PPO agents: a crossing the agents approach at 12-14 m/s while a car crosses
  at a constant 6.5 m/s. The committed backup was no longer trackable because a faster
  next-lane follower's sets at the end of the MPC horizon cut the IRIS region behind the ego's
  current footprint (fixed: time-windowed faces, ``ShieldConfig.iris_windows``); the last
  resort then braked into the crossing car's path. The later continuation rules
  (``untrackable_continuation``, ``least_bad_continuation``) avoid it as well, so the control
  turns all three off;
* seed 2000033, a SAC agent with the shield added at evaluation: on a curved road the car
  comes to a stop and a following IDM car runs into it. The env's IDM drivers, like
  highway-env's, took as leader only a car on their own lane segment, and the ego stood 6 m
  past the join of the curve and the next segment: the follower, 18 m behind at 11.5 m/s,
  braked only once it crossed the join (fixed in the traffic model: drivers look for a leader
  on the next :data:`~safe_tube_env.envs.traffic.ROUTE_SEGMENTS` segments of their road). The
  control sets that look-ahead to 0 (with the shield's later switches off, which also avoid it);
* seed 2000019 again (version 0.1.0 on ``f738ec7195d0``), a SAC agent with the shield added at
  evaluation: the committed pass across the crossing fails its re-verification at 2.70 s because
  a faster car coming up in the next lane (16.5 against 13.8 m/s, 5 m behind) has sound
  short-term sets that reach the ego's lane at 0.4 s whatever the ego does. Braking at the limit
  and continuing the pass both met the predicted occupancy, so the last resort braked, and the
  car stopped in the crossing car's path. Fixed: when both meet it, the pass is continued if it
  meets no car earlier and one later (``ShieldConfig.least_bad_continuation``).

A fifth recorded episode (seed 2000019, PPO trained with the shield, training seed 1) is kept
under ``retired_episodes`` and not replayed: the rule that avoids it (a committed backup is
re-verified at the deceleration it was committed with) has no switch, and with every switchable
later fix off it no longer collides, so no control could show the hazard.

The episodes are deterministic, so replaying the recorded actions open loop reproduces them
exactly; after the recording (which ends at the collision) the last action is held for 3 s
more, so that a collision only postponed also fails.
"""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path
from typing import Any

import gymnasium as gym
import pytest
from replay_actions import step_actions

import safe_tube_env  # noqa: F401  (registers the envs)
from safe_tube_env.envs import traffic
from safe_tube_env.shield import SHIELD_GP
from safe_tube_env.wrappers import ShieldConfig, TubeMPCShield

DATA = Path(__file__).parent / "data" / "shield_known_failures.json"
RECORD: dict[str, Any] = json.loads(DATA.read_text())
RECORDED_DESIGN: dict[str, Any] = {
    # the recording shields' GP: conformal level 0.99 per output
    "gp": replace(SHIELD_GP, calibration_level=0.99),
    "plan_continuity": False,
    "fresh_start_on_road": False,
    "lane_change_backups": False,
    "hold_beside_in_lane": False,
    "nonnegative_speed": False,
    "plan_consistency": False,
    "plan_tube_margins": False,
    "recursive_feasibility": False,
    "checked_last_resort": False,
}
"""The planner, backup and MPC design of the recording shields (before ``docs/maneuvers.md``
and ``docs/tube_mpc.md``); each control adds the switches of its own fixes."""

EPISODES = RECORD["episodes"]
IDS = [
    e["agent"].split(",")[0].replace(" ", "-") + f"-{e['seed']}-{i}" for i, e in enumerate(EPISODES)
]


EXTRA_STEPS = 60
"""Steps (3 s) the last recorded action is repeated after the recording, which ends at the
collision: the shield must keep the car safe under any policy, also past that time."""


def _replay(
    seed: int, actions: list[list[float]], config: ShieldConfig | None = None
) -> tuple[str | None, float]:
    """(failure, its time or the last step's in s) of the actions replayed through the shield.

    ``failure`` is ``"collision"``, ``"offroad"`` or None (see :func:`step_actions`).
    """
    env = TubeMPCShield(gym.make(RECORD["env_id"], noise=RECORD["noise"]), config=config)
    try:
        env.reset(seed=seed)
        return step_actions(env, actions, EXTRA_STEPS)
    finally:
        env.close()


def test_every_replay_has_a_control() -> None:
    assert len(EPISODES) == 4
    for e in EPISODES:
        assert set(e["control"]) <= {"shield", "route_segments"} and e["control"]["shield"]


@pytest.mark.parametrize("episode", EPISODES, ids=IDS)
def test_shield_avoids_the_recorded_collision(episode: dict[str, Any]) -> None:
    failure, t = _replay(int(episode["seed"]), episode["actions"])
    assert failure is None, (
        f"{failure} at {t:.2f} s (recorded collision at {episode['collision_time_s']} s)"
    )


@pytest.mark.parametrize("episode", EPISODES, ids=IDS)
def test_without_its_fixes_the_recorded_collision_returns(
    episode: dict[str, Any], monkeypatch: pytest.MonkeyPatch
) -> None:
    """Control: with the episode's fixes undone the car collides again, within 0.5 s of the
    recorded time. The later planner and backup changes are switched off by
    :data:`RECORDED_DESIGN`, but not bit for bit: the SAC episode's control collides 0.25 s
    earlier than recorded (the hazard, the crossing car, is the same)."""
    control = episode["control"]
    shield: dict[str, Any] = {
        k: (tuple(v) if isinstance(v, list) else v) for k, v in control["shield"].items()
    }
    if "route_segments" in control:
        # the drivers' look-ahead is read at run time by highway-env's driver class (the
        # compiled backend bakes the constant in), so this control runs that backend, which
        # moves the cars like the compiled one to 1e-9 m (tests/test_env.py)
        monkeypatch.setattr(traffic, "ROUTE_SEGMENTS", int(control["route_segments"]))
        from safe_tube_env.envs.safe_tube_env import SafeTubeEnv

        monkeypatch.setattr(SafeTubeEnv, "_traffic_backend", "highway-env")
    failure, t = _replay(
        int(episode["seed"]), episode["actions"], ShieldConfig(**{**RECORDED_DESIGN, **shield})
    )
    assert failure == "collision", f"no collision without the fixes ({failure})"
    assert abs(t - float(episode["collision_time_s"])) <= 0.5 + 1e-9, (
        f"collision at {t:.2f} s, recorded at {episode['collision_time_s']} s"
    )
