"""PPO and SAC factories with small-budget defaults for the SafeTube observation."""

from __future__ import annotations

from typing import Any, TypeVar

import gymnasium as gym
from stable_baselines3 import PPO, SAC
from stable_baselines3.common.vec_env import VecEnv

__all__ = ["PPO_DEFAULTS", "SAC_DEFAULTS", "make_ppo", "make_sac"]

PPO_DEFAULTS: dict[str, Any] = {
    "learning_rate": 3e-4,
    "n_steps": 512,
    "batch_size": 128,
    "n_epochs": 10,
    "gamma": 0.99,
    "gae_lambda": 0.95,
    "clip_range": 0.2,
    "ent_coef": 0.0,
    "vf_coef": 0.5,
    "max_grad_norm": 0.5,
    "policy_kwargs": {"net_arch": [64, 64], "log_std_init": -0.5},
}
"""Small-budget PPO hyper-parameters (``n_steps`` is per env)."""

SAC_DEFAULTS: dict[str, Any] = {
    "learning_rate": 3e-4,
    "buffer_size": 100_000,
    "learning_starts": 1_000,
    "batch_size": 128,
    "tau": 0.005,
    "gamma": 0.99,
    "train_freq": 1,
    "gradient_steps": 1,
    "ent_coef": "auto",
    "policy_kwargs": {"net_arch": [128, 128]},
}
"""Small-budget SAC hyper-parameters (one gradient step per vector-env step)."""


def _merge(defaults: dict[str, Any], overrides: dict[str, Any]) -> dict[str, Any]:
    kwargs = {**defaults, **overrides}
    if "policy_kwargs" in overrides and overrides["policy_kwargs"] is not None:
        kwargs["policy_kwargs"] = {**defaults["policy_kwargs"], **overrides["policy_kwargs"]}
    else:
        kwargs["policy_kwargs"] = dict(defaults["policy_kwargs"])
    return kwargs


_Algo = TypeVar("_Algo", PPO, SAC)


def _mlp_algorithm(
    cls: type[_Algo],
    defaults: dict[str, Any],
    env: VecEnv | gym.Env[Any, Any],
    seed: int | None,
    tensorboard_log: str | None,
    verbose: int,
    device: str,
    overrides: dict[str, Any],
) -> _Algo:
    """``cls`` with an MLP policy, ``defaults`` updated by ``overrides`` (:func:`make_ppo`)."""
    return cls(
        "MlpPolicy",
        env,
        seed=seed,
        tensorboard_log=tensorboard_log,
        verbose=verbose,
        device=device,
        **_merge(defaults, overrides),
    )


def make_ppo(
    env: VecEnv | gym.Env[Any, Any],
    *,
    seed: int | None = 0,
    tensorboard_log: str | None = None,
    verbose: int = 0,
    device: str = "cpu",
    **overrides: Any,
) -> PPO:
    """PPO with :data:`PPO_DEFAULTS` (an MLP policy on the 44-d observation).

    Parameters
    ----------
    env : VecEnv or gymnasium.Env
        Training env (e.g. from :func:`make_train_env`).
    seed : int, optional
        Seed of the algorithm (torch, action sampling).
    tensorboard_log : str, optional
        TensorBoard log folder.
    verbose : int
        SB3 verbosity.
    device : str
        Torch device (CPU by default: the networks are small).
    **overrides
        Any PPO keyword, replacing the default (``policy_kwargs`` is merged).

    Returns
    -------
    stable_baselines3.PPO
    """
    return _mlp_algorithm(PPO, PPO_DEFAULTS, env, seed, tensorboard_log, verbose, device, overrides)


def make_sac(
    env: VecEnv | gym.Env[Any, Any],
    *,
    seed: int | None = 0,
    tensorboard_log: str | None = None,
    verbose: int = 0,
    device: str = "cpu",
    **overrides: Any,
) -> SAC:
    """SAC with :data:`SAC_DEFAULTS`; parameters as in :func:`make_ppo`.

    Returns
    -------
    stable_baselines3.SAC
    """
    return _mlp_algorithm(SAC, SAC_DEFAULTS, env, seed, tensorboard_log, verbose, device, overrides)
