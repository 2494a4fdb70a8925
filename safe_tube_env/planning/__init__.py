"""Planning: the road's reference line / Frenet frame and the Werling et al. (2010) planner.

Pure numpy (+ numba); imports no gymnasium.
"""

from safe_tube_env.planning.frenet import (
    CartesianState,
    FrenetState,
    cartesian_to_frenet,
    frenet_to_cartesian,
)
from safe_tube_env.planning.frenet_planner import (
    REJECTION_REASONS,
    Candidates,
    FrenetPlanner,
    Plan,
    PlannerConfig,
    emergency_stop_plan,
    first_conflict_steps,
)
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
