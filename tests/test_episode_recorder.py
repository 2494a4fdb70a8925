"""EpisodeRecorder / replay_episode: an unseeded episode of a shielded env replays exactly.

Independent truth: the original rollout itself (true states, rewards and shield commands, step
by step, compared exactly).
"""

from __future__ import annotations

import numpy as np
import pytest

import safe_tube_env  # noqa: F401  (registers the envs)
from safe_tube_env.wrappers import EpisodeRecorder, TubeMPCShield, replay_episode


def _make() -> TubeMPCShield:
    import gymnasium as gym

    return TubeMPCShield(gym.make("SafeTube-Random-v0", noise="paper", max_episode_steps=60))


def test_unseeded_episode_of_a_shielded_env_replays_exactly() -> None:
    env = EpisodeRecorder(_make(), on_events_only=False)
    rng = np.random.default_rng(0)
    env.reset(seed=11)
    for _ in range(25):  # the first episode moves the env's random stream on
        env.step(rng.uniform(-1, 1, 2).astype(np.float32))
    env.reset()  # unseeded: the recorder keeps np_random's state before it
    states, rewards, applied = [], [], []
    replay = env.replay
    for _ in range(60):
        _, r, term, trunc, info = env.step(rng.uniform(-1, 1, 2).astype(np.float32))
        states.append(info["true_state"])
        rewards.append(float(r))
        applied.append(info["shield"]["action_applied"])
        replay = info["episode_replay"]
        if term or trunc:
            break
    env.close()
    assert "rng_state" in replay and len(replay["actions"]) == len(states)
    out = replay_episode(_make, replay)
    assert len(out) == len(states)
    np.testing.assert_array_equal(np.array([o[4]["true_state"] for o in out]), np.array(states))
    np.testing.assert_array_equal([o[1] for o in out], rewards)
    np.testing.assert_array_equal(
        np.array([o[4]["shield"]["action_applied"] for o in out]), np.array(applied)
    )


def test_replay_needs_a_start_and_actions() -> None:
    with pytest.raises(ValueError, match="replay must hold 'actions' and one of"):
        replay_episode(_make, {"actions": [[0.0, 0.0]]})
