"""Online learning of the ego disturbance bound (GP regression of transition residuals)."""

from safe_tube_env.learning.gp import (
    CoverageStats,
    DisturbanceBound,
    DisturbanceGP,
    GPConfig,
    GPHyperparameters,
    state_residual,
)

__all__ = [
    "CoverageStats",
    "DisturbanceBound",
    "DisturbanceGP",
    "GPConfig",
    "GPHyperparameters",
    "state_residual",
]
