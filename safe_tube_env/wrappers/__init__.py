"""The safety shields ``TubeMPCShield`` (SafeTube-v0) and ``HighwayEnvShield`` (highway-env's own
envs), Gymnasium wrappers over the pure ``SafetyFilter``, and the safe-RL step adapter."""

from safe_tube_env.shield import (
    Certificate,
    FilterResult,
    SafetyFilter,
    ShieldConfig,
    Trajectory,
)
from safe_tube_env.wrappers.episode_recorder import EpisodeRecorder, replay_episode
from safe_tube_env.wrappers.highway_env_shield import (
    SUPPORTED_ENVS,
    HighwayEnvShield,
    HighwayShieldConfig,
)
from safe_tube_env.wrappers.safe_rl import SafetyGymnasiumStep, safety_gymnasium_step
from safe_tube_env.wrappers.shield import TubeMPCShield, draw_certificate

__all__ = [
    "SUPPORTED_ENVS",
    "Certificate",
    "EpisodeRecorder",
    "FilterResult",
    "HighwayEnvShield",
    "HighwayShieldConfig",
    "SafetyFilter",
    "SafetyGymnasiumStep",
    "ShieldConfig",
    "Trajectory",
    "TubeMPCShield",
    "draw_certificate",
    "replay_episode",
    "safety_gymnasium_step",
]
