"""The safety shield: ``TubeMPCShield`` (a Gymnasium wrapper) over the pure ``SafetyFilter``."""

from safe_tube_env.wrappers.episode_recorder import EpisodeRecorder, replay_episode
from safe_tube_env.wrappers.safety_filter import (
    Certificate,
    FilterResult,
    SafetyFilter,
    ShieldConfig,
    Trajectory,
)
from safe_tube_env.wrappers.shield import TubeMPCShield, draw_certificate

__all__ = [
    "Certificate",
    "EpisodeRecorder",
    "FilterResult",
    "SafetyFilter",
    "ShieldConfig",
    "Trajectory",
    "TubeMPCShield",
    "draw_certificate",
    "replay_episode",
]
