"""Agents: the full-stack MPC controllers and (with the ``rl`` extra) Stable-Baselines3 helpers.

The SB3 helpers (:mod:`safe_tube_env.agents.sb3`) are exported lazily, so importing this package
does not need torch or stable-baselines3.
"""

from typing import Any

from safe_tube_env.agents.mpc_agents import MPCAgent, NominalMPCAgent, TubeMPCAgent

_SB3 = (
    "EVAL_SEED_OFFSET",
    "EvalResult",
    "SafetyCallback",
    "SafetyCounts",
    "TqdmCallback",
    "evaluate_agent",
    "make_ppo",
    "make_sac",
    "make_train_env",
)

__all__ = ["MPCAgent", "NominalMPCAgent", "TubeMPCAgent", *_SB3]


def __getattr__(name: str) -> Any:
    if name in _SB3:
        from safe_tube_env.agents import sb3

        return getattr(sb3, name)
    raise AttributeError(f"module 'safe_tube_env.agents' has no attribute {name!r}")
