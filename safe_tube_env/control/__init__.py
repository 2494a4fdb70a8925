"""Control: heading-frame LQR, invariant sets (mRPI), dense QP plumbing, nominal and tube MPC.

See DESIGN §5 ("Tube") and the module docstrings of :mod:`~safe_tube_env.control.mpc` and
:mod:`~safe_tube_env.control.invariant`.
"""

from safe_tube_env.control.invariant import hrep_by_projection, mrpi_zonotope
from safe_tube_env.control.lqr import (
    HeadingFrameLQR,
    dlqr,
    heading_frame,
    heading_frame_lqr,
    heading_frame_model,
    spectral_radius,
)
from safe_tube_env.control.mpc import (
    MPCConfig,
    MPCSolution,
    NominalMPC,
    TightenedConstraints,
    TubeMPC,
    TubeSet,
    error_in_tube,
    footprint_support,
    inner_zonotope,
    inputs_from_states,
    tighten_constraints,
)
from safe_tube_env.control.qp import SOLVERS, QPResult, QPWorkspace, prediction_matrices, solve_qp

__all__ = [
    "SOLVERS",
    "HeadingFrameLQR",
    "MPCConfig",
    "MPCSolution",
    "NominalMPC",
    "QPResult",
    "QPWorkspace",
    "TightenedConstraints",
    "TubeMPC",
    "TubeSet",
    "dlqr",
    "error_in_tube",
    "footprint_support",
    "heading_frame",
    "heading_frame_lqr",
    "heading_frame_model",
    "hrep_by_projection",
    "inner_zonotope",
    "inputs_from_states",
    "mrpi_zonotope",
    "prediction_matrices",
    "solve_qp",
    "spectral_radius",
    "tighten_constraints",
]
