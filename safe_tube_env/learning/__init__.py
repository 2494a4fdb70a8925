"""Online learning of the ego disturbance bound (GP regression of transition residuals).

Modules: :mod:`~safe_tube_env.learning.config` (configuration and result types),
:mod:`~safe_tube_env.learning.features` (GP input features and argument checks),
:mod:`~safe_tube_env.learning.cholesky` (window Cholesky updates),
:mod:`~safe_tube_env.learning.likelihood` (likelihood and hyper-parameter fit),
:mod:`~safe_tube_env.learning.calibration` (conformal calibration) and
:mod:`~safe_tube_env.learning.gp` (the learner :class:`DisturbanceGP`). Imports no gymnasium.
"""

from safe_tube_env.learning.config import (
    CoverageStats,
    DisturbanceBound,
    GPConfig,
    GPHyperparameters,
    state_residual,
)
from safe_tube_env.learning.gp import DisturbanceGP

__all__ = [
    "CoverageStats",
    "DisturbanceBound",
    "DisturbanceGP",
    "GPConfig",
    "GPHyperparameters",
    "state_residual",
]
