"""Where a re-plan starts: the previous plan's state, or the measured one (Werling et al. 2010).

A receding-horizon Frenet planner that starts every cycle from the *measured* state restarts
each lateral quintic from the measured lateral velocity and zero lateral acceleration. Its
``d(t)`` grows like ``10 (d_T - d_0) (t / T)³`` at first, so in one re-planning period
(0.1 s of a 4 s lane change) the plan asks for a few millimetres of lateral motion; the
tracking controller follows those millimetres, the next cycle restarts from (almost) the
same state, and the lane change never gets under way (the car follows the slower car it
chose to overtake). Werling et al. (2010, section III-A) avoid this by starting the next
cycle from the previous plan's state at the current time ("temporal consistency"), and
re-initializing from the measurement only when the car has left the plan.

:func:`replan_start` is that rule. The previous plan is continued when the measured state is
within :class:`ReplanTolerance` of it in position and speed (the tracking error and the
perception noise; the lateral speed is not compared: at 17 m/s a 0.1 rad heading error of the
perception is 1.7 m/s of lateral speed, and a real deviation shows in ``d`` soon); else the
measured state is used, with the start acceleration of the measured state reset to 0 (the
acceleration of a car that left its plan is the command of whatever replaced it, e.g. the
safety filter's braking, not a state the new plan must continue; the actuator changes it
within one step).

Pure numpy; imports no gymnasium.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from safe_tube_env.planning.frenet import FrenetState
from safe_tube_env.planning.planner_config import Plan

__all__ = ["ReplanTolerance", "replan_start"]


@dataclass(frozen=True)
class ReplanTolerance:
    """How far the measured state may be from the previous plan for the plan to be continued.

    Parameters
    ----------
    s : float
        Along the road, m.
    d : float
        Across the road, m.
    s_dot : float
        Speed along the road, m/s.
    max_age : float
        The previous plan is continued only if it was made at most this long ago, s.
    """

    s: float = 1.5
    d: float = 0.5
    s_dot: float = 1.0
    max_age: float = 1.0

    def __post_init__(self) -> None:
        for name in ("s", "d", "s_dot", "max_age"):
            val = getattr(self, name)
            if not np.isfinite(val) or val <= 0.0:
                raise ValueError(f"ReplanTolerance.{name} must be finite and > 0, got {val!r}")


def replan_start(
    previous: Plan | None,
    age: float,
    measured: FrenetState,
    tolerance: ReplanTolerance | None = None,
) -> tuple[FrenetState, bool]:
    """The start state of the next planning cycle.

    Parameters
    ----------
    previous : Plan or None
        The plan of the last cycle (its times relative to when it was made).
    age : float
        Time since the previous plan was made, s.
    measured : FrenetState
        The measured (perceived) state now, scalars.
    tolerance : ReplanTolerance, optional

    Returns
    -------
    start : FrenetState
        The previous plan's Frenet state at ``age`` (linear interpolation on its grid) when the
        measurement is within ``tolerance`` of it; otherwise ``measured`` with
        ``s_ddot = d_ddot = 0``.
    continued : bool
        Whether the previous plan was continued.
    """
    tol = ReplanTolerance() if tolerance is None else tolerance
    if (
        previous is not None
        and previous.feasible
        and not previous.emergency
        and 0.0 <= age <= min(tol.max_age, float(previous.t[-1]))
    ):
        t = previous.t
        p = {
            name: float(np.interp(age, t, getattr(previous, name)))
            for name in ("s", "s_dot", "s_ddot", "d", "d_dot", "d_ddot")
        }
        if (
            abs(p["s"] - float(measured.s)) <= tol.s
            and abs(p["d"] - float(measured.d)) <= tol.d
            and abs(p["s_dot"] - float(measured.s_dot)) <= tol.s_dot
        ):
            return FrenetState(**p), True
    fresh = FrenetState(
        s=float(measured.s),
        s_dot=float(measured.s_dot),
        s_ddot=0.0,
        d=float(measured.d),
        d_dot=float(measured.d_dot),
        d_ddot=0.0,
    )
    return fresh, False
