"""Stable-Baselines3 helpers: (shielded) vector envs, PPO/SAC factories, safety logging, evaluation.

Needs the ``rl`` extra (``torch``, ``stable-baselines3``, ``tensorboard``)::

    from safe_tube_env.agents.sb3 import (
        make_train_env, make_ppo, SafetyCallback, TqdmCallback, evaluate_agent,
    )
    venv = make_train_env(n_envs=2, shielded=True, max_episode_steps=200)
    model = make_ppo(venv, tensorboard_log="runs/tb")
    safety = SafetyCallback()
    model.learn(20_000, callback=[safety, TqdmCallback(safety)])
    safety.summary()                                # training collisions, interventions, ...
    evaluate_agent(model, n_episodes=100, shield=True).as_dict()

*Shielded training* puts :class:`~safe_tube_env.wrappers.TubeMPCShield` inside every env of the
vector env (``make_vec_env(..., wrapper_class=TubeMPCShield)``): the agent's action is projected
before the car executes it, and the algorithm stores the agent's own action (the shield is part
of the environment it learns); with :class:`ExecutedActionCallback` PPO stores the executed
action instead. *Shield at evaluation time only* is :func:`evaluate_agent` with
``shield=True`` on an agent trained without it.

Seeds: the training envs of :func:`make_train_env` are seeded ``seed, seed + 1, ...`` at their
first reset and then continue their own random streams; :func:`evaluate_agent` resets episode
``i`` with ``seed = EVAL_SEED_OFFSET + i`` (held-out seeds, never used to seed training).

The helpers live in modules of one concern each: :mod:`~safe_tube_env.agents.sb3.envs` (the
envs), :mod:`~safe_tube_env.agents.sb3.training` (the algorithm factories),
:mod:`~safe_tube_env.agents.sb3.counts` and :mod:`~safe_tube_env.agents.sb3.callbacks` (safety
logging during training) and :mod:`~safe_tube_env.agents.sb3.evaluation`; every name is
importable from this package.
"""

from __future__ import annotations

from safe_tube_env.agents.sb3.callbacks import (
    ExecutedActionCallback,
    SafetyCallback,
    TqdmCallback,
)
from safe_tube_env.agents.sb3.counts import SafetyCounts
from safe_tube_env.agents.sb3.envs import DEFAULT_ENV_ID, make_env, make_train_env
from safe_tube_env.agents.sb3.evaluation import EVAL_SEED_OFFSET, EvalResult, evaluate_agent
from safe_tube_env.agents.sb3.training import PPO_DEFAULTS, SAC_DEFAULTS, make_ppo, make_sac

__all__ = [
    "DEFAULT_ENV_ID",
    "EVAL_SEED_OFFSET",
    "PPO_DEFAULTS",
    "SAC_DEFAULTS",
    "EvalResult",
    "ExecutedActionCallback",
    "SafetyCallback",
    "SafetyCounts",
    "TqdmCallback",
    "evaluate_agent",
    "make_env",
    "make_ppo",
    "make_sac",
    "make_train_env",
]
