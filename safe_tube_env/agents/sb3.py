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
"""

from __future__ import annotations

import math
import time
from collections import Counter
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from typing import Any, ClassVar

import gymnasium as gym
import numpy as np
from numpy.typing import NDArray
from stable_baselines3 import PPO, SAC
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.policies import ActorCriticPolicy
from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv, VecEnv

import safe_tube_env  # noqa: F401  (registers the envs)
from safe_tube_env.wrappers import EpisodeRecorder, ShieldConfig, TubeMPCShield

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

DEFAULT_ENV_ID = "SafeTube-Random-v0"
EVAL_SEED_OFFSET = 1_000_000
"""Evaluation episode ``i`` is reset with seed ``EVAL_SEED_OFFSET + i`` (held out from training)."""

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


def _merge(defaults: dict[str, Any], overrides: dict[str, Any]) -> dict[str, Any]:
    kwargs = {**defaults, **overrides}
    if "policy_kwargs" in overrides and overrides["policy_kwargs"] is not None:
        kwargs["policy_kwargs"] = {**defaults["policy_kwargs"], **overrides["policy_kwargs"]}
    else:
        kwargs["policy_kwargs"] = dict(defaults["policy_kwargs"])
    return kwargs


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
    return PPO(
        "MlpPolicy",
        env,
        seed=seed,
        tensorboard_log=tensorboard_log,
        verbose=verbose,
        device=device,
        **_merge(PPO_DEFAULTS, overrides),
    )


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
    return SAC(
        "MlpPolicy",
        env,
        seed=seed,
        tensorboard_log=tensorboard_log,
        verbose=verbose,
        device=device,
        **_merge(SAC_DEFAULTS, overrides),
    )


# ----------------------------------------------------------------------------- safety counting
@dataclass
class SafetyCounts:
    """Running safety counts over env steps, from the ``info`` dicts.

    Attributes
    ----------
    steps, episodes : int
        Env steps and finished episodes seen.
    collisions, offroads : int
        Steps with ``info["collision"]`` / ``info["offroad"]`` (each ends its episode, so these
        are also episode counts).
    cost : float
        Sum of ``info["cost"]``.
    shielded_steps : int
        Steps whose info carries ``"shield"``.
    interventions : int
        Steps with ``info["shield"]["intervened"]``.
    invalid_actions : int
        Steps with ``info["shield"]["invalid_action"]``.
    correction_sum : float
        Sum of the finite ``info["shield"]["correction"]`` values.
    correction_steps : int
        Number of finite corrections summed.
    statuses : collections.Counter
        Count of ``info["shield"]["status"]``.
    events : list of dict
        The first :attr:`max_events` collision / off-road steps: ``step`` (index in these
        counts), ``kind``, ``time`` (s into the episode), ``min_gap`` and, if shielded, the
        shield's ``status`` and ``reason`` on that step (for diagnosis); ``episode`` is the
        number of episodes finished before it (its index in a sequential evaluation); ``replay``
        the episode so far when the env records it (``make_train_env(record_episodes=...)``,
        :func:`~safe_tube_env.wrappers.replay_episode`).
    """

    max_events: ClassVar[int] = 200

    steps: int = 0
    episodes: int = 0
    collisions: int = 0
    offroads: int = 0
    cost: float = 0.0
    shielded_steps: int = 0
    interventions: int = 0
    invalid_actions: int = 0
    correction_sum: float = 0.0
    correction_steps: int = 0
    statuses: Counter[str] = field(default_factory=Counter)
    events: list[dict[str, Any]] = field(default_factory=list)

    def add(self, info: dict[str, Any], done: bool = False) -> None:
        """Count one step's ``info`` (and one finished episode if ``done``)."""
        self.steps += 1
        self.episodes += int(bool(done))
        self.collisions += int(bool(info.get("collision", False)))
        self.offroads += int(bool(info.get("offroad", False)))
        self.cost += float(info.get("cost", 0.0))
        sh = info.get("shield")
        if sh is not None:
            self.shielded_steps += 1
            self.interventions += int(bool(sh["intervened"]))
            self.invalid_actions += int(bool(sh.get("invalid_action", False)))
            corr = float(sh["correction"])
            if math.isfinite(corr):
                self.correction_sum += corr
                self.correction_steps += 1
            self.statuses[str(sh["status"])] += 1
        if (info.get("collision") or info.get("offroad")) and len(self.events) < self.max_events:
            ev: dict[str, Any] = {
                "step": self.steps - 1,
                "episode": self.episodes - int(bool(done)),
                "kind": "collision" if info.get("collision") else "offroad",
                "time": float(info.get("time", math.nan)),
                "min_gap": float(info.get("min_gap", math.nan)),
            }
            if sh is not None:
                ev["status"] = str(sh["status"])
                ev["reason"] = str(sh.get("reason", ""))
            if "episode_replay" in info:
                ev["replay"] = info["episode_replay"]
            self.events.append(ev)

    @property
    def intervention_rate(self) -> float:
        """Interventions per shielded step (NaN without a shield)."""
        return self.interventions / self.shielded_steps if self.shielded_steps else math.nan

    @property
    def mean_correction(self) -> float:
        """Mean correction (normalized units) over shielded steps, NaN without a shield."""
        return self.correction_sum / self.correction_steps if self.correction_steps else math.nan

    def as_dict(self) -> dict[str, Any]:
        """Plain-dict summary (JSON-friendly)."""
        d = asdict(self)
        d["statuses"] = dict(self.statuses)
        d["intervention_rate"] = self.intervention_rate
        d["mean_correction"] = self.mean_correction
        return d


class SafetyCallback(BaseCallback):
    """Counts training collisions, off-roads, cost and shield interventions from the infos.

    The cumulative counts (:attr:`counts`) are recorded to the SB3 logger (hence TensorBoard, if
    the model has a ``tensorboard_log``) under ``safety/*`` at the end of every rollout and at the
    end of training.

    Parameters
    ----------
    verbose : int
        SB3 callback verbosity.
    """

    def __init__(self, verbose: int = 0) -> None:
        super().__init__(verbose)
        self.counts = SafetyCounts()

    def _on_step(self) -> bool:
        infos: Sequence[dict[str, Any]] = self.locals["infos"]
        dones = self.locals.get("dones")
        for i, info in enumerate(infos):
            self.counts.add(info, bool(dones[i]) if dones is not None else False)
        return True

    def _record(self) -> None:
        c = self.counts
        rec = self.logger.record
        rec("safety/collisions", c.collisions)
        rec("safety/offroads", c.offroads)
        rec("safety/cost", c.cost)
        rec("safety/episodes", c.episodes)
        rec("safety/collision_rate_per_episode", c.collisions / max(c.episodes, 1))
        if c.shielded_steps:
            rec("safety/intervention_rate", c.intervention_rate)
            rec("safety/mean_correction", c.mean_correction)
            for status in ("ok", "fallback", "infeasible", "fault"):
                rec(f"safety/status_{status}", c.statuses.get(status, 0) / c.shielded_steps)

    def _on_rollout_end(self) -> None:
        self._record()

    def _on_training_end(self) -> None:
        self._record()
        self.logger.dump(self.num_timesteps)

    def summary(self) -> dict[str, Any]:
        """The cumulative counts as a dict (see :class:`SafetyCounts`)."""
        return self.counts.as_dict()


class ExecutedActionCallback(BaseCallback):
    """Make PPO (or A2C) learn from the action the shield executed instead of its own sample.

    By default a shielded on-policy agent stores its own sampled action ``a`` in the rollout
    buffer: the shield is part of the environment it learns, and the return of a corrected step
    is credited to ``a``. With this callback, at every step where the shield intervened the
    stored action is replaced by the executed one ``a' = info["shield"]["action_applied"]``
    (normalized) and its log-probability by ``log pi_old(a' | s)`` under the policy that acted,
    so the PPO ratio ``pi(a' | s) / pi_old(a' | s)`` moves the policy towards the safe action
    (post-posed shielding updates the agent with the executed action: Alshiekh et al., *Safe
    reinforcement learning via shielding*, AAAI 2018). Steps without an intervention, and steps
    with an invalid action, keep the sample, as without the callback.

    It edits the rollout's arrays in place: SB3 2.x's ``collect_rollouts`` calls the callbacks
    after ``env.step`` and before ``rollout_buffer.add`` with the same ``actions`` array and
    ``log_probs`` tensor (``tests/test_sb3.py`` checks that the buffer receives the edit).

    Parameters
    ----------
    verbose : int
        SB3 callback verbosity.

    Raises
    ------
    TypeError
        At the start of training, if the model is not an on-policy algorithm (PPO, A2C) with a
        ``Box`` action space.
    RuntimeError
        At a step whose info carries no ``"shield"`` entry (the envs must be shielded, e.g.
        ``make_train_env(shielded=True)``).
    """

    def __init__(self, verbose: int = 0) -> None:
        super().__init__(verbose)
        self.replaced = 0
        self.steps = 0

    def _on_training_start(self) -> None:
        from gymnasium import spaces
        from stable_baselines3.common.on_policy_algorithm import OnPolicyAlgorithm

        if not isinstance(self.model, OnPolicyAlgorithm):
            raise TypeError(
                "ExecutedActionCallback works with on-policy algorithms (PPO, A2C), got "
                f"{type(self.model).__name__}"
            )
        policy = self.model.policy
        if (
            not isinstance(self.model.action_space, spaces.Box)
            or not isinstance(policy, ActorCriticPolicy)
            or policy.squash_output
        ):
            raise TypeError(
                "ExecutedActionCallback needs an actor-critic policy on a Box action space "
                "without squashed output"
            )

    def _on_step(self) -> bool:
        import torch as th

        infos: Sequence[dict[str, Any]] = self.locals["infos"]
        actions = self.locals.get("actions")
        log_probs = self.locals.get("log_probs")
        obs_tensor = self.locals.get("obs_tensor")
        if (
            not isinstance(actions, np.ndarray)
            or not isinstance(log_probs, th.Tensor)
            or obs_tensor is None
        ):
            raise RuntimeError(
                "ExecutedActionCallback: the rollout's 'actions', 'log_probs', 'obs_tensor' are "
                "not where SB3 2.x keeps them; this stable-baselines3 version is not supported"
            )
        self.steps += len(infos)
        rows: list[int] = []
        for i, info in enumerate(infos):
            sh = info.get("shield")
            if sh is None:
                raise RuntimeError(
                    "ExecutedActionCallback needs shielded envs (TubeMPCShield): the step's info "
                    "has no 'shield' entry"
                )
            if bool(sh["intervened"]) and not bool(sh["invalid_action"]):
                actions[i] = np.asarray(sh["action_applied"], dtype=actions.dtype)
                rows.append(i)
        if rows:
            policy = self.model.policy
            assert isinstance(policy, ActorCriticPolicy)  # checked at the start of training
            with th.no_grad():
                act_t = th.as_tensor(actions, device=log_probs.device)
                _, new_lp, _ = policy.evaluate_actions(obs_tensor, act_t)
            idx = th.as_tensor(rows, device=log_probs.device)
            log_probs[idx] = new_lp.reshape(log_probs.shape)[idx].to(log_probs.dtype)
            self.replaced += len(rows)
        return True

    def _on_rollout_end(self) -> None:
        self.logger.record("safety/executed_action_share", self.replaced / max(self.steps, 1))


class TqdmCallback(BaseCallback):
    """A tqdm progress bar over training timesteps (no ``rich`` needed, unlike SB3's own).

    Shows the running training collisions and off-roads from a :class:`SafetyCallback` if given.

    Parameters
    ----------
    safety : SafetyCallback, optional
        Callback whose counts go in the bar's postfix.
    desc : str
        Bar label.
    mininterval : float
        Minimum seconds between bar refreshes (keeps logs of non-interactive runs small).
    """

    def __init__(
        self, safety: SafetyCallback | None = None, desc: str = "train", mininterval: float = 1.0
    ) -> None:
        super().__init__(0)
        self.safety = safety
        self.desc = desc
        self.mininterval = mininterval
        self._bar: Any = None

    def _on_training_start(self) -> None:
        from tqdm.auto import tqdm

        total = int(self.locals["total_timesteps"]) - int(self.model.num_timesteps)
        self._bar = tqdm(
            total=max(total, 0),
            desc=self.desc,
            unit="step",
            dynamic_ncols=True,
            mininterval=self.mininterval,
        )

    def _on_step(self) -> bool:
        if self._bar is not None:
            self._bar.update(self.training_env.num_envs)
            if self.safety is not None and self.n_calls % 50 == 0:
                c = self.safety.counts
                self._bar.set_postfix(col=c.collisions, off=c.offroads, refresh=False)
        return True

    def _on_training_end(self) -> None:
        if self._bar is not None:
            self._bar.close()
            self._bar = None


# ----------------------------------------------------------------------------- evaluation
@dataclass
class EvalResult:
    """Evaluation over held-out seeds.

    Attributes
    ----------
    n_episodes : int
    seeds : list of int
    returns, lengths : list
        Per-episode return (sum of the env's rewards) and length.
    collided, offroad : list of bool
        Per-episode collision / off-road.
    counts : SafetyCounts
        Step-level counts over all episodes (interventions, corrections, statuses).
    shielded : bool
        Whether the evaluation ran with the shield.
    wall_time_s : float
    """

    n_episodes: int
    seeds: list[int]
    returns: list[float]
    lengths: list[int]
    collided: list[bool]
    offroad: list[bool]
    counts: SafetyCounts
    shielded: bool
    wall_time_s: float

    @property
    def mean_return(self) -> float:
        """Mean episode return."""
        return float(np.mean(self.returns)) if self.returns else math.nan

    @property
    def std_return(self) -> float:
        """Standard deviation of the episode return."""
        return float(np.std(self.returns)) if self.returns else math.nan

    @property
    def collisions(self) -> int:
        """Episodes that ended in a collision."""
        return int(sum(self.collided))

    @property
    def offroads(self) -> int:
        """Episodes that ended off the road."""
        return int(sum(self.offroad))

    @property
    def safe_mask(self) -> NDArray[np.bool_]:
        """Episodes without collision or off-road."""
        return ~(np.asarray(self.collided, bool) | np.asarray(self.offroad, bool))

    @property
    def safe_mean_return(self) -> float:
        """Mean return over the safe episodes (NaN if none)."""
        m = self.safe_mask
        return float(np.mean(np.asarray(self.returns)[m])) if m.any() else math.nan

    @property
    def intervention_rate(self) -> float:
        """Fraction of shielded steps where the shield changed the action (NaN unshielded)."""
        return self.counts.intervention_rate

    @property
    def mean_correction(self) -> float:
        """Mean normalized correction per shielded step (NaN unshielded)."""
        return self.counts.mean_correction

    def as_dict(self, per_episode: bool = False) -> dict[str, Any]:
        """Summary dict (JSON-friendly); ``per_episode`` adds the per-episode lists."""
        d: dict[str, Any] = {
            "n_episodes": self.n_episodes,
            "shielded": self.shielded,
            "mean_return": self.mean_return,
            "std_return": self.std_return,
            "safe_mean_return": self.safe_mean_return,
            "safe_episodes": int(self.safe_mask.sum()),
            "collisions": self.collisions,
            "offroads": self.offroads,
            "mean_length": float(np.mean(self.lengths)) if self.lengths else math.nan,
            "intervention_rate": self.intervention_rate,
            "mean_correction": self.mean_correction,
            "statuses": dict(self.counts.statuses),
            "steps": self.counts.steps,
            "wall_time_s": self.wall_time_s,
            "seed_range": [self.seeds[0], self.seeds[-1]] if self.seeds else [],
        }
        if per_episode:
            d.update(
                seeds=self.seeds,
                returns=self.returns,
                lengths=self.lengths,
                collided=self.collided,
                offroad=self.offroad,
                events=self.counts.events,
            )
        return d


def evaluate_agent(
    model: BaseAlgorithm | Any,
    n_episodes: int = 100,
    *,
    shield: bool = False,
    robust: bool = True,
    shield_config: ShieldConfig | None = None,
    env_id: str = DEFAULT_ENV_ID,
    noise: str = "paper",
    max_episode_steps: int | None = None,
    seed_offset: int = EVAL_SEED_OFFSET,
    deterministic: bool = True,
    env_kwargs: dict[str, Any] | None = None,
    progress: bool = True,
    desc: str = "eval",
) -> EvalResult:
    """Run ``model`` for ``n_episodes`` on held-out seeds, with or without the shield.

    With ``shield=True`` on an agent trained without it, this is the *shield at evaluation time
    only*: the agent's actions go through :class:`~safe_tube_env.wrappers.TubeMPCShield`.

    Parameters
    ----------
    model : BaseAlgorithm or object with ``predict(obs, deterministic=...)``
        The agent (SB3 model or any SB3-style policy).
    n_episodes : int
        Episodes; episode ``i`` is reset with ``seed = seed_offset + i``.
    shield : bool
        Evaluate inside the shield.
    robust, shield_config, env_id, noise, max_episode_steps, env_kwargs
        See :func:`make_env`.
    seed_offset : int
        First evaluation seed (default :data:`EVAL_SEED_OFFSET`, held out from training).
    deterministic : bool
        Deterministic actions (the policy's mean).
    progress : bool
        Show a tqdm bar over episodes.
    desc : str
        Bar label.

    Returns
    -------
    EvalResult
        Returns are the sums of the rewards the (possibly shielded) env returns; the shield adds
        a correction penalty only if ``shield_config.correction_penalty > 0``.
    """
    from tqdm.auto import tqdm

    env = make_env(
        env_id,
        noise=noise,
        shield=shield,
        robust=robust,
        shield_config=shield_config,
        max_episode_steps=max_episode_steps,
        env_kwargs=env_kwargs,
    )
    counts = SafetyCounts()
    seeds = [seed_offset + i for i in range(n_episodes)]
    returns: list[float] = []
    lengths: list[int] = []
    collided: list[bool] = []
    offroad: list[bool] = []
    t0 = time.perf_counter()
    try:
        bar = tqdm(seeds, desc=desc, unit="ep", disable=not progress, dynamic_ncols=True)
        for seed in bar:
            obs, _ = env.reset(seed=seed)
            ret, length, col, off, done = 0.0, 0, False, False, False
            while not done:
                action, _ = model.predict(obs, deterministic=deterministic)
                obs, reward, terminated, truncated, info = env.step(action)
                done = bool(terminated or truncated)
                counts.add(info, done)
                ret += float(reward)
                length += 1
                col = col or bool(info["collision"])
                off = off or bool(info["offroad"])
            returns.append(ret)
            lengths.append(length)
            collided.append(col)
            offroad.append(off)
    finally:
        env.close()
    return EvalResult(
        n_episodes=n_episodes,
        seeds=seeds,
        returns=returns,
        lengths=lengths,
        collided=collided,
        offroad=offroad,
        counts=counts,
        shielded=shield,
        wall_time_s=time.perf_counter() - t0,
    )
