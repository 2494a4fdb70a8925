"""Planning: the Frenet frame of the road's reference line and the Werling et al. (2010) planner.

Modules: :mod:`~safe_tube_env.planning.frenet` (Frenet <-> Cartesian states),
:mod:`~safe_tube_env.planning.polynomials`, :mod:`~safe_tube_env.planning.planner_config`
(configuration and result types), :mod:`~safe_tube_env.planning.candidates` (candidate
trajectories), :mod:`~safe_tube_env.planning.collision` (collision kernels),
:mod:`~safe_tube_env.planning.frenet_planner` (the planner) and
:mod:`~safe_tube_env.planning.replan`. The reference line and the road are in
:mod:`safe_tube_env.road` and re-exported here.

Pure numpy (+ numba); imports no gymnasium.
"""

from safe_tube_env.planning.frenet import (
    CartesianState,
    FrenetState,
    cartesian_to_frenet,
    frenet_to_cartesian,
)
from safe_tube_env.planning.frenet_planner import (
    FrenetPlanner,
    emergency_stop_plan,
    first_conflict_steps,
)
from safe_tube_env.planning.planner_config import REJECTION_REASONS, Candidates, Plan, PlannerConfig
from safe_tube_env.planning.polynomials import (
    jerk_cost,
    polyval,
    power_basis,
    quartic_coefficients,
    quintic_coefficients,
)
from safe_tube_env.road.reference_line import ReferenceLine, Road, Segment

__all__ = [
    "REJECTION_REASONS",
    "Candidates",
    "CartesianState",
    "FrenetPlanner",
    "FrenetState",
    "Plan",
    "PlannerConfig",
    "ReferenceLine",
    "Road",
    "Segment",
    "cartesian_to_frenet",
    "emergency_stop_plan",
    "first_conflict_steps",
    "frenet_to_cartesian",
    "jerk_cost",
    "polyval",
    "power_basis",
    "quartic_coefficients",
    "quintic_coefficients",
]
