"""The MPC solves of one filter step, and the candidate (DESIGN §4, ``docs/tube_mpc.md``).

The candidate is the (tube) MPC's solve whose objective is the distance of the applied input
``ubar_0 + K (x - xbar_0)`` to the policy's command (plus a small tracking term), or pure plan
tracking when there is no policy (the full-stack agents). Without a policy command, and with
``recursive_feasibility``, the candidate's nominal ends on the reference (the terminal set);
when that QP is infeasible the continuation of the last accepted solve is solved: the previous
reference shifted by one step and extended by one lane-holding model step, in the previous
tube and the previous region's faces (:func:`continuation_reference`,
:func:`~safe_tube_env.shield.region.continuation_region`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from safe_tube_env.control.mpc import (
    MPCSolution,
    NominalMPC,
    TubeMPC,
    TubeSet,
    inputs_from_states,
)
from safe_tube_env.geometry import HPolytope
from safe_tube_env.learning import DisturbanceBound
from safe_tube_env.perception import Perception
from safe_tube_env.planning import Plan
from safe_tube_env.shield.backups import lane_steer
from safe_tube_env.shield.region import continuation_region
from safe_tube_env.shield.types import Continuation, FreeRegion, Setup

FloatArray = NDArray[np.float64]

__all__ = ["Candidate", "StepSolver", "continuation_reference", "solve_candidate"]


@dataclass(frozen=True)
class Candidate:
    """The step's candidate solve.

    Attributes
    ----------
    solution : MPCSolution
    region : FreeRegion
        The region it was solved in (the continuation's when ``continued``).
    x_ref : ndarray, shape (N + 1, 4)
        The reference it tracked.
    continued : bool
        Solved by the continuation of the last accepted solve.
    continuation : Continuation or None
        The solve as the next step's continuation, when it ended on its reference (the terminal
        set) and succeeded.
    """

    solution: MPCSolution
    region: FreeRegion
    x_ref: FloatArray
    continued: bool
    continuation: Continuation | None


class StepSolver:
    """The MPC solves of one filter step, at the perceived state ``x`` with the step's ``W``.

    Parameters
    ----------
    setup : Setup
    mpc : TubeMPC or NominalMPC
    x : ndarray, shape (4,)
        The perceived (clamped) state.
    W : DisturbanceBound or None
        The step's disturbance box (``None``: only :meth:`solve_in` with its own W).
    region : FreeRegion
        The step's IRIS region.
    now : float
        Perception time, s.
    timings : dict
        ``z``, ``qp_assembly`` and ``qp_solve`` seconds are added to it.
    """

    def __init__(
        self,
        setup: Setup,
        mpc: TubeMPC | NominalMPC,
        x: FloatArray,
        W: DisturbanceBound | None,
        region: FreeRegion,
        now: float,
        timings: dict[str, float],
    ) -> None:
        self.setup = setup
        self.mpc = mpc
        self.x = x
        self.W = W
        self.region = region
        self.now = now
        self.timings = timings

    def terminal_on(self, target: FloatArray | None) -> bool:
        """Whether a candidate solve ends its nominal on the reference (the terminal set).

        Only for the tube MPC without a policy command: the continuation needs the next state
        inside the tube around the shifted nominal, and the nominal MPC's tube is a point (its
        nominal starts at the perceived state, which no disturbance leaves where the model put
        it).
        """
        cfg = self.setup.config
        return cfg.recursive_feasibility and cfg.robust and target is None

    def reference_inputs(self, x_ref: FloatArray) -> FloatArray:
        """Reference inputs of ``x_ref`` (N + 1, 4), clipped to the actuators, (N, 2)."""
        u_ref = inputs_from_states(x_ref, self.setup.dt, self.setup.model.wheelbase)
        return np.clip(u_ref, self.setup.u_low, self.setup.u_high)

    def solve_in(
        self,
        x_ref: FloatArray,
        u_ref: FloatArray,
        region: FreeRegion,
        W: DisturbanceBound | None,
        target: FloatArray | None,
        tube: TubeSet | None = None,
        shift: bool = True,
        terminal: bool = True,
    ) -> tuple[MPCSolution, Continuation | None]:
        """One MPC solve; with the terminal equality when ``terminal`` and :meth:`terminal_on`.

        ``shift=False``: an infeasible QP leaves the MPC's shifted-plan fallback untouched
        (another QP follows). Returns the solution and, for a successful terminal-constrained
        solve, its :class:`Continuation`.
        """
        terminal = terminal and self.terminal_on(target)
        sol = self.mpc.solve(
            self.x,
            x_ref,
            u_ref,
            region.polytope,
            W=W,
            u_target=target,
            face_steps=region.face_steps,
            tube=tube,
            shift_on_failure=shift,
            terminal_equality=terminal,
        )
        for key, name in (("z_s", "z"), ("assembly_s", "qp_assembly"), ("solve_s", "qp_solve")):
            self.timings[name] = self.timings.get(name, 0.0) + float(sol.timings.get(key, 0.0))
        if terminal and sol.status == "ok":
            record = Continuation(
                self.now, np.array(x_ref, dtype=float), np.array(u_ref, dtype=float), sol, region
            )
            return sol, record
        return sol, None

    def solve(
        self,
        x_ref: FloatArray,
        target: FloatArray | None = None,
        terminal: bool = False,
        region: FreeRegion | HPolytope | None = None,
    ) -> tuple[MPCSolution, Continuation | None]:
        """The MPC solve for reference ``x_ref`` (N + 1, 4) toward the command ``target``.

        ``region`` defaults to the step's (a plain polytope constrains every step). With
        ``terminal`` (the candidate) and :meth:`terminal_on`, the nominal first must end on the
        reference (``xbar_N = x_ref_N``), and without that terminal set if it cannot. The plan
        rescue and the backup tracking solve without it.
        """
        if region is None:
            region = self.region
        elif isinstance(region, HPolytope):
            region = FreeRegion.everywhere(region, self.setup.mpc.horizon)
        u_ref = self.reference_inputs(x_ref)
        if terminal and self.terminal_on(target):
            sol, record = self.solve_in(x_ref, u_ref, region, self.W, target, None, shift=False)
            if sol.status == "ok":
                return sol, record
        return self.solve_in(x_ref, u_ref, region, self.W, target, None, terminal=False)

    def track(self, x_ref: FloatArray) -> MPCSolution:
        """Plan or backup tracking in the step's region, without the terminal set."""
        return self.solve(x_ref, None)[0]


def continuation_reference(
    setup: Setup,
    perception: Perception,
    cont: Continuation | None,
    plan: Plan | None,
    now: float,
    plan_time: float | None = None,
) -> tuple[FloatArray, FloatArray] | None:
    """The previous accepted reference shifted by one step, extended by the model.

    ``r'_k = r_{k+1}`` and ``u'_k = u_{k+1}`` for ``k < N - 1``; the last input ``u_e`` holds the
    lane (the lane-holding steering law,
    :func:`~safe_tube_env.shield.backups.lane_steer`, toward the lane of the plan's end) and,
    with ``continuation_follows_plan`` and the current ``plan`` (started at ``plan_time``, s),
    accelerates toward the plan's speed one step after the reference's end; else it does not
    accelerate (the previous last acceleration, at most 0). The input is clipped to the tube's
    input set ``U ⊖ K Z``; ``r'_N = f(r_N, u_e)``, so that the shifted nominal, which ends on
    ``r_N``, ends on ``r'_N`` exactly. Without the plan's speed a chain of continuations keeps
    the speed of its first reference: a car that crawls when its fresh QP's terminal set is out
    of reach (a lateral offset of 0.1 m that 0.25 s at 1.5 m/s cannot make up) crawls on.
    Extending with the previous last input instead would repeat its steering, and a chain of
    continuations would drive a circle.

    Returns
    -------
    tuple of ndarray or None
        ``x_ref`` (N + 1, 4) and ``u_ref`` (N, 2); ``None`` when there is nothing to continue
        (no accepted solve at the previous control step, or no tube).
    """
    if cont is None or abs(now - cont.time - setup.dt) > 1e-6:
        return None
    ts = cont.solution.tube
    if ts is None:
        return None
    cfg = setup.mpc
    d_plan = None if plan is None else float(plan.d[-1])
    steer = lane_steer(setup, perception, cont.x_ref[-1], 0.0, d_plan)
    accel = min(float(cont.u_ref[-1, 0]), 0.0)
    if setup.config.continuation_follows_plan and plan is not None and plan_time is not None:
        # toward the plan's speed one step after the reference's end
        t_next = now + (len(cont.x_ref) - 1) * setup.dt + setup.dt - plan_time
        v_plan = float(np.interp(t_next, plan.t, plan.v))
        accel = (v_plan - float(cont.x_ref[-1, 2])) / setup.dt
    u_e = np.array([accel, steer])
    u_last = np.clip(u_e, cfg.u_lo - ts.KZ_lo, cfg.u_hi - ts.KZ_hi)
    end = setup.model.step(cont.x_ref[-1], u_last, setup.dt)
    end[3] = float(cont.x_ref[-1, 3]) + float(
        np.angle(np.exp(1j * (float(end[3]) - float(cont.x_ref[-1, 3]))))
    )
    x_ref = np.vstack((cont.x_ref[1:], end[None, :]))
    u_ref = np.vstack((cont.u_ref[1:], u_last[None, :]))
    return x_ref, u_ref


def solve_candidate(
    solver: StepSolver,
    x_ref: FloatArray,
    target: FloatArray | None,
    cont: Continuation | None,
    cont_ref: tuple[FloatArray, FloatArray] | None,
) -> Candidate:
    """The candidate: the step's solve, or the continuation of the last accepted solve.

    Without ``cont_ref`` the MPC solves for ``x_ref`` toward ``target`` (with the terminal set
    when :meth:`StepSolver.terminal_on`). With it (the continuation reference, whose start the
    step's reference shares) the step's QP is tried first; if it is infeasible, the
    continuation (``cont_ref``, the previous tube and the continuation region), and if that
    fails as well, the step's QP without the terminal set.
    """
    setup = solver.setup
    if cont_ref is None:
        sol, record = solver.solve(x_ref, target, terminal=True)
        return Candidate(sol, solver.region, x_ref, False, record)
    assert cont is not None
    u_ref = solver.reference_inputs(x_ref)
    sol, record = solver.solve_in(x_ref, u_ref, solver.region, solver.W, target, shift=False)
    if sol.status == "ok":
        return Candidate(sol, solver.region, x_ref, False, record)
    region_c = continuation_region(cont.region, solver.region, setup.mpc.horizon)
    alt, record = solver.solve_in(
        cont_ref[0], cont_ref[1], region_c, None, None, cont.solution.tube, shift=False
    )
    if alt.status == "ok":
        return Candidate(alt, region_c, cont_ref[0], True, record)
    # no certified option: this step's QP without the terminal set
    sol, record = solver.solve(x_ref, target)
    return Candidate(sol, solver.region, x_ref, False, record)
