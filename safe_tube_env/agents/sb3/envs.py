"""SafeTube envs for Stable-Baselines3: one (shielded) env, and the vector env for training.

*Shielded training* puts :class:`~safe_tube_env.wrappers.TubeMPCShield` inside every env of the
vector env (``make_vec_env(..., wrapper_class=TubeMPCShield)``): the agent's action is projected
before the car executes it, and the algorithm stores the agent's own action (the shield is part
of the environment it learns). The training envs of :func:`make_train_env` are seeded
``seed, seed + 1, ...`` at their first reset and then continue their own random streams.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import gymnasium as gym
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv, VecEnv

import safe_tube_env  # noqa: F401  (registers the envs)
from safe_tube_env.wrappers import EpisodeRecorder, ShieldConfig, TubeMPCShield

__all__ = ["DEFAULT_ENV_ID", "make_env", "make_train_env"]

DEFAULT_ENV_ID = "SafeTube-Random-v0"


def _env_kwargs(noise: str, max_episode_steps: int | None, extra: dict[str, Any] | None) -> dict:
    kwargs: dict[str, Any] = {"noise": noise}
    if max_episode_steps is not None:
        kwargs["max_episode_steps"] = int(max_episode_steps)
    if extra:
        kwargs.update(extra)
    return kwargs


def make_env(
    env_id: str = DEFAULT_ENV_ID,
    *,
    noise: str = "paper",
    shield: bool = False,
    robust: bool = True,
    shield_config: ShieldConfig | None = None,
    max_episode_steps: int | None = None,
    env_kwargs: dict[str, Any] | None = None,
) -> gym.Env[Any, Any]:
    """One SafeTube env, optionally wrapped in :class:`~safe_tube_env.wrappers.TubeMPCShield`.

    Parameters
    ----------
    env_id : str
        A registered SafeTube id (``"SafeTube-Random-v0"``, ``"SafeTube-v0"``, ...).
    noise : str
        Noise preset of the true world.
    shield : bool
        Wrap the env in the shield.
    robust : bool
        Tube (``True``) or nominal shield.
    shield_config : ShieldConfig, optional
        Shield configuration (defaults to ``ShieldConfig()``).
    max_episode_steps : int, optional
        Time limit in steps (``gymnasium.wrappers.TimeLimit``); ``None`` keeps the scenario's.
    env_kwargs : dict, optional
        Further keyword arguments of ``gym.make`` (e.g. ``scenario=...`` for ``SafeTube-v0``).

    Returns
    -------
    gymnasium.Env
    """
    env = gym.make(env_id, **_env_kwargs(noise, max_episode_steps, env_kwargs))
    if shield:
        env = TubeMPCShield(env, robust=robust, config=shield_config)
    return env


def make_train_env(
    n_envs: int = 2,
    *,
    env_id: str = DEFAULT_ENV_ID,
    noise: str = "paper",
    shielded: bool = False,
    robust: bool = True,
    shield_config: ShieldConfig | None = None,
    max_episode_steps: int | None = None,
    seed: int = 0,
    subprocess: bool = True,
    env_kwargs: dict[str, Any] | None = None,
    record_episodes: bool | None = None,
) -> VecEnv:
    """A vector env for training, through SB3's ``make_vec_env``.

    Each env is ``gym.make(env_id, ...)`` → ``Monitor`` → (``TubeMPCShield`` if ``shielded``) →
    (:class:`~safe_tube_env.wrappers.EpisodeRecorder` if ``record_episodes``), so the Monitor's
    episode returns are the env's own rewards (without the shield's optional correction
    penalty), comparable between shielded and unshielded training.

    Parameters
    ----------
    n_envs : int
        Number of envs.
    env_id, noise, robust, shield_config, max_episode_steps, env_kwargs
        See :func:`make_env`.
    shielded : bool
        Put the shield in every env.
    seed : int
        Env ``i`` is seeded ``seed + i`` at its first reset.
    subprocess : bool
        ``SubprocVecEnv`` (one process per env) if true and ``n_envs > 1``, else ``DummyVecEnv``.
        The worker processes are started with ``forkserver``/``spawn``, so a script that builds
        one needs the ``if __name__ == "__main__":`` guard.
    record_episodes : bool, optional
        Put ``info["episode_replay"]`` (reset seed or random state, and the policy's actions)
        on collision and off-road steps, so that :class:`SafetyCallback` keeps them with the
        event and :func:`~safe_tube_env.wrappers.replay_episode` can replay it. Default: with
        the shield only (unshielded training collides hundreds of times).

    Returns
    -------
    stable_baselines3.common.vec_env.VecEnv
    """
    vec_cls: type[DummyVecEnv] | type[SubprocVecEnv] = (
        SubprocVecEnv if (subprocess and n_envs > 1) else DummyVecEnv
    )
    record = shielded if record_episodes is None else bool(record_episodes)
    wrapper_class: Callable[..., gym.Env[Any, Any]] | None = None
    wrapper_kwargs: dict[str, Any] | None = None
    if shielded or record:
        wrapper_class = _train_wrappers
        wrapper_kwargs = {
            "shielded": shielded,
            "robust": robust,
            "config": shield_config,
            "record": record,
        }
    return make_vec_env(
        env_id,
        n_envs=n_envs,
        seed=seed,
        env_kwargs=_env_kwargs(noise, max_episode_steps, env_kwargs),
        wrapper_class=wrapper_class,
        wrapper_kwargs=wrapper_kwargs,
        vec_env_cls=vec_cls,
    )


def _train_wrappers(
    env: gym.Env[Any, Any],
    shielded: bool,
    robust: bool,
    config: ShieldConfig | None,
    record: bool,
) -> gym.Env[Any, Any]:
    """The shield, then the episode recorder, around one training env (picklable)."""
    if shielded:
        env = TubeMPCShield(env, robust=robust, config=config)
    if record:
        env = EpisodeRecorder(env)
    return env
