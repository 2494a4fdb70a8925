"""Safe-RL step conventions: the six-value step of Safety-Gymnasium and OmniSafe.

Safety-Gymnasium's envs (and OmniSafe's wrappers of them) return
``(obs, reward, cost, terminated, truncated, info)`` from ``step``. This project's envs and
shields return Gymnasium's five values with the cost in ``info["cost"]`` (and its running sum in
``info["episode_cost"]``). The adapter below converts, without depending on safety-gymnasium
(which pins an older gymnasium)::

    env = SafetyGymnasiumStep(HighwayEnvShield(gym.make("highway-fast-v0", config=...)))
    obs, info = env.reset(seed=0)
    obs, reward, cost, terminated, truncated, info = env.step(action)
"""

from __future__ import annotations

from typing import Any, SupportsFloat

import gymnasium as gym

__all__ = ["SafetyGymnasiumStep", "safety_gymnasium_step"]


def safety_gymnasium_step(
    result: tuple[Any, SupportsFloat, bool, bool, dict[str, Any]],
) -> tuple[Any, float, float, bool, bool, dict[str, Any]]:
    """A Gymnasium step result with ``info["cost"]`` as the six-value safe-RL step.

    Parameters
    ----------
    result : tuple
        ``(obs, reward, terminated, truncated, info)``; ``info`` must carry a finite ``"cost"``.

    Returns
    -------
    tuple
        ``(obs, reward, cost, terminated, truncated, info)`` with float reward and cost.

    Raises
    ------
    ValueError
        If ``info`` has no ``"cost"`` or it is not a finite number.
    """
    obs, reward, terminated, truncated, info = result
    if "cost" not in info:
        raise ValueError(
            "info has no 'cost'; wrap a SafeTube-v0 env, a TubeMPCShield or a HighwayEnvShield "
            f"(info keys: {sorted(info)})"
        )
    cost = float(info["cost"])
    if cost != cost or cost in (float("inf"), float("-inf")):
        raise ValueError(f"info['cost'] must be finite, got {info['cost']!r}")
    return obs, float(reward), cost, bool(terminated), bool(truncated), info


class SafetyGymnasiumStep(gym.Wrapper[Any, Any, Any, Any]):
    """Steps with Safety-Gymnasium's ``(obs, reward, cost, terminated, truncated, info)``.

    Parameters
    ----------
    env : gymnasium.Env
        An env whose ``info`` carries ``"cost"`` on every step.

    Notes
    -----
    The six-value step is not Gymnasium's API: put this wrapper last (outermost), as
    Safety-Gymnasium's own envs are consumed by safe-RL libraries, not by Gymnasium wrappers.
    """

    def step(self, action: Any) -> tuple[Any, float, float, bool, bool, dict[str, Any]]:  # type: ignore[override]
        """Step the env and move ``info["cost"]`` into the third slot."""
        return safety_gymnasium_step(self.env.step(action))
