"""Record what it takes to replay an episode: the env's random state at reset and the actions.

A shielded training run that collides cannot otherwise be traced: the training envs of a vector
env are seeded once and then continue their own random streams, and the policy is stochastic.
:class:`EpisodeRecorder` keeps, for the current episode, the reset seed (or, for an unseeded
reset, the state of ``env.unwrapped.np_random`` just before it) and every action passed to the
wrapped env; on a collision or off-road step it puts them into ``info["episode_replay"]``
(:class:`~safe_tube_env.agents.sb3.SafetyCounts` stores them with the event).
:func:`replay_episode` plays them back through a fresh env: every draw of the env and its
traffic comes from ``np_random`` and the shield is deterministic, so the episode is reproduced
exactly.
"""

from __future__ import annotations

import copy
from collections.abc import Callable
from typing import Any, SupportsFloat

import gymnasium as gym
import numpy as np

__all__ = ["EpisodeRecorder", "replay_episode"]


class EpisodeRecorder(gym.Wrapper[Any, Any, Any, Any]):
    """Keep the current episode's reset seed or random state and its actions (module doc).

    Parameters
    ----------
    env : gymnasium.Env
        The env to record (outermost wrapper: the actions recorded are the ones it receives,
        e.g. the policy's before the shield projects them).
    on_events_only : bool
        Put ``info["episode_replay"]`` only on collision and off-road steps (default); else on
        every step.
    """

    def __init__(self, env: gym.Env[Any, Any], on_events_only: bool = True) -> None:
        super().__init__(env)
        self.on_events_only = on_events_only
        self._start: dict[str, Any] = {}
        self._actions: list[list[float]] = []

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[Any, dict[str, Any]]:
        if seed is not None:
            self._start = {"seed": int(seed)}
        else:
            rng = self.env.unwrapped.np_random
            self._start = {"rng_state": copy.deepcopy(rng.bit_generator.state)}
        self._actions = []
        return self.env.reset(seed=seed, options=options)

    def step(self, action: Any) -> tuple[Any, SupportsFloat, bool, bool, dict[str, Any]]:
        self._actions.append([float(a) for a in np.asarray(action, dtype=float).reshape(-1)])
        obs, reward, term, trunc, info = self.env.step(action)
        if not self.on_events_only or info.get("collision") or info.get("offroad"):
            info["episode_replay"] = self.replay
        return obs, reward, term, trunc, info

    @property
    def replay(self) -> dict[str, Any]:
        """The current episode so far: ``seed`` or ``rng_state``, and ``actions`` (JSON-ready)."""
        return {**copy.deepcopy(self._start), "actions": [list(a) for a in self._actions]}


def replay_episode(
    make_env: Callable[[], gym.Env[Any, Any]], replay: dict[str, Any]
) -> list[tuple[Any, float, bool, bool, dict[str, Any]]]:
    """Play a recorded episode back through a fresh env; the step results in order.

    Parameters
    ----------
    make_env : callable
        Builds the env as it was recorded (same id, noise, wrappers and shield configuration;
        without the recorder).
    replay : dict
        ``info["episode_replay"]`` (or :attr:`EpisodeRecorder.replay`): ``seed`` or
        ``rng_state``, and ``actions``.

    Returns
    -------
    list of (obs, reward, terminated, truncated, info)

    Raises
    ------
    ValueError
        ``replay`` has neither ``seed`` nor ``rng_state``, or no ``actions``.
    """
    if "actions" not in replay or not ("seed" in replay or "rng_state" in replay):
        raise ValueError(
            "replay must hold 'actions' and one of 'seed' / 'rng_state' (an "
            f"info['episode_replay']), got keys {sorted(replay)}"
        )
    env = make_env()
    try:
        if "seed" in replay:
            env.reset(seed=int(replay["seed"]))
        else:
            env.reset(seed=0)  # creates np_random; its state is then the recorded one
            env.unwrapped.np_random.bit_generator.state = copy.deepcopy(replay["rng_state"])
            env.reset()
        out = []
        for a in replay["actions"]:
            step = env.step(np.asarray(a, dtype=np.float32))
            out.append((step[0], float(step[1]), bool(step[2]), bool(step[3]), step[4]))
            if step[2] or step[3]:
                break
        return out
    finally:
        env.close()
