"""Evaluation of an agent on held-out seeds, with or without the shield.

*Shield at evaluation time only* is :func:`evaluate_agent` with ``shield=True`` on an agent
trained without it. Episode ``i`` is reset with ``seed = EVAL_SEED_OFFSET + i`` (held-out seeds,
never used to seed training).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray
from stable_baselines3.common.base_class import BaseAlgorithm

from safe_tube_env.agents.sb3.counts import SafetyCounts
from safe_tube_env.agents.sb3.envs import DEFAULT_ENV_ID, make_env
from safe_tube_env.wrappers import ShieldConfig

__all__ = ["EVAL_SEED_OFFSET", "EvalResult", "evaluate_agent"]

EVAL_SEED_OFFSET = 1_000_000
"""Evaluation episode ``i`` is reset with seed ``EVAL_SEED_OFFSET + i`` (held out from training)."""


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
