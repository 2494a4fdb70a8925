"""The SafeTube Gymnasium environment, its scenarios, traffic and rendering."""

from safe_tube_env.envs.config import (
    NOISE_PRESETS,
    SCENARIOS,
    ActionScale,
    EnvConfig,
    NoiseConfig,
)
from safe_tube_env.envs.safe_tube_env import SafeTubeEnv

__all__ = ["NOISE_PRESETS", "SCENARIOS", "ActionScale", "EnvConfig", "NoiseConfig", "SafeTubeEnv"]
