"""Collisions of shielded training runs, replayed from their recorded episodes (no torch).

``tests/data/shield_training_collisions.json`` holds the shielded training episodes of
``benchmarks/shield_rl.py`` that ended in a collision on ``1e33fe22ae74`` (version 0.1.0), as
:class:`~safe_tube_env.wrappers.EpisodeRecorder` kept them: the env's random state at the
(unseeded) reset and the stochastic policy's actions. Replayed through the shield they reproduce
the episode exactly up to the shield's own decisions; the actions are replayed open loop, and
after the recording the last action is held 3 s more, so that a collision only postponed also
fails. A replay fails on a collision or on the car leaving the road.

PPO trained with the shield, training seed 2, episode 336: the car drives at 13 m/s toward a
crossing that a car coming from the right reaches about 1.5 s later. The committed backup is
an accelerating pass across it. Near the right edge of its lane, with the tube's heading spread,
the robust MPC's footprint constraint no longer fits the road, so neither the pass nor its
re-planned continuation could be tracked; the shield braked at the limit, committed that braking
as its backup and so lost the pass, and the braking stopped the car in the crossing car's path
(a collision at 4.6 m/s). Now the last resort continues the pass: when the backup cannot be
tracked it first tries the continuation (the ``continue_maneuver`` rule,
:func:`safe_tube_env.shield.rules.continued_maneuver`), and a continuation the MPC
cannot track is driven with the maneuver's acceleration and the last resort's lane-holding
steering, unverified like the braking it replaces (``ShieldConfig.untrackable_continuation``,
on by default). The replays still collide without it (the control runs below), also with
``least_bad_continuation`` (which postpones the PPO collision by 0.05 s only).
"""

from __future__ import annotations

import copy
import json
from dataclasses import replace
from pathlib import Path
from typing import Any

import pytest
from replay_actions import step_actions

import safe_tube_env  # noqa: F401  (registers the envs)
from safe_tube_env.agents.sb3 import make_env
from safe_tube_env.shield import SHIELD_GP, replace_config
from safe_tube_env.wrappers import ShieldConfig

DATA = Path(__file__).parent / "data" / "shield_training_collisions.json"
RECORDED_MANEUVERS: dict[str, Any] = {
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
"""The planner, backup and MPC behaviour of the recording shield (before docs/maneuvers.md and
docs/tube_mpc.md)."""
RECORD: dict[str, Any] = json.loads(DATA.read_text())
EPISODES = RECORD["episodes"]
IDS = [f"{e['agent'].split(',')[0].replace(' ', '-')}-{e['training_episode']}" for e in EPISODES]

EXTRA_STEPS = 60
"""Steps (3 s) the last recorded action is repeated after the recording (which ends at the
collision)."""


def _replay(episode: dict[str, Any], **changes: Any) -> tuple[str | None, float]:
    """(failure, its time or the last step's in s) of the episode replayed through the shield.

    ``failure`` is ``"collision"``, ``"offroad"`` or None (see :func:`step_actions`).

    ``changes`` are :class:`ShieldConfig` fields set against the defaults.
    """
    cfg = replace_config(ShieldConfig(correction_penalty=RECORD["correction_penalty"]), **changes)
    env = make_env(shield=True, shield_config=cfg, noise=RECORD["noise"], max_episode_steps=None)
    try:
        start = episode["replay"]
        if "seed" in start:
            env.reset(seed=int(start["seed"]))
        else:  # as replay_episode does it
            env.reset(seed=0)
            env.unwrapped.np_random.bit_generator.state = copy.deepcopy(start["rng_state"])
            env.reset()
        return step_actions(env, start["actions"], EXTRA_STEPS)
    finally:
        env.close()


@pytest.mark.parametrize("episode", EPISODES, ids=IDS)
@pytest.mark.parametrize("least_bad", [True, False], ids=["least-bad", "no-least-bad"])
def test_untrackable_continuation_avoids_the_recorded_training_collision(
    episode: dict[str, Any], least_bad: bool
) -> None:
    """The default shield, and the untrackable continuation alone, avoid the collision."""
    failure, t = _replay(episode, least_bad_continuation=least_bad)
    assert failure is None, (
        f"{failure} at {t:.2f} s (recorded collision at {episode['collision_time_s']} s)"
    )


@pytest.mark.parametrize("episode", EPISODES, ids=IDS)
def test_the_recording_shield_reproduces_the_recorded_training_collision(
    episode: dict[str, Any],
) -> None:
    """The recording is replayed exactly with the shield it was recorded with (both
    continuations off)."""
    failure, t = _replay(
        episode, untrackable_continuation=False, least_bad_continuation=False, **RECORDED_MANEUVERS
    )
    assert failure == "collision" and t == pytest.approx(episode["collision_time_s"])


@pytest.mark.parametrize("episode", EPISODES, ids=IDS)
def test_the_least_bad_continuation_alone_does_not_avoid_the_training_collision(
    episode: dict[str, Any],
) -> None:
    """Control: without the untrackable continuation the car still meets the crossing car."""
    failure, _ = _replay(episode, untrackable_continuation=False, **RECORDED_MANEUVERS)
    assert failure == "collision"
