"""The decision ladder: which input a filter step applies (DESIGN §5).

Each rule is a function ``(StepContext) -> Decision | None``: it reads the step's context and
returns the decision it makes, or ``None`` when it does not apply. :func:`decide` tries the
rules in the order of ``ShieldConfig.ladder`` and returns the first decision whose input is
finite; only that decision is committed to the episode state (by the filter). The rules, in the
default order :data:`~safe_tube_env.shield.config.LADDER`:

1. ``accept`` (:func:`accept`): the candidate is applied when a backup from its nominal next
   state verifies (status ``ok``); with ``backup_check`` off it is applied with the MPC's own
   status.
2. ``track_backup`` (:func:`track_backup`): the committed backup, re-verified as the same
   maneuver against the new prediction, is tracked by the MPC (``fallback``).
3. ``plan_rescue`` (:func:`plan_rescue`): for a policy's command, the candidate that tracks the
   Frenet plan is applied when its own backup verifies (``fallback``).
4. ``continue_maneuver`` (:func:`continue_maneuver`): when no backup verifies (or the verified
   one cannot be tracked) and braking at the limit would stop in the predicted path while
   continuing the committed maneuver would not (or is the less bad), the maneuver is continued,
   unverified (``infeasible``).
5. ``brake_in_lane`` (:func:`brake_in_lane`): braking at the actuator limit with the
   lane-holding steering law, unverified (``infeasible``); it always decides.

The context memoizes what several rules read (the re-verification of the committed backup, its
tracking solve), so that each is computed once, when a rule first needs it. The MPC solves the
rules make leave the MPC's shifted-plan memory behind, as any solve does.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from dataclasses import dataclass, replace

import numpy as np
from numpy.typing import NDArray

from safe_tube_env.control.mpc import MPCSolution
from safe_tube_env.learning import DisturbanceBound
from safe_tube_env.perception import Perception
from safe_tube_env.planning import Plan
from safe_tube_env.prediction import Occupancy
from safe_tube_env.shield.backups import (
    BackupCheck,
    brake_in_lane_input,
    brake_limits,
    braking_backup,
    continuation_plan,
    last_resort_plan,
    margin,
    search_backup,
    shifted,
    verify_backup,
)
from safe_tube_env.shield.candidate import Candidate, StepSolver
from safe_tube_env.shield.config import RULE_NAMES
from safe_tube_env.shield.region import reference
from safe_tube_env.shield.state import CommittedBackup
from safe_tube_env.shield.types import Decision, Setup, Trajectory

FloatArray = NDArray[np.float64]

__all__ = [
    "RULES",
    "Reverification",
    "StepContext",
    "accept",
    "brake_in_lane",
    "continue_maneuver",
    "continued_maneuver",
    "decide",
    "plan_rescue",
    "track_backup",
]


@dataclass(frozen=True)
class Reverification:
    """The committed backup re-verified against this step's prediction.

    Attributes
    ----------
    verified : bool
    t_rel : ndarray, shape (n,)
        Times of its remaining samples after the perception, s.
    states : ndarray, shape (n, 4)
        Its remaining states.
    lane_d : float or None
        The lane braking in lane holds, m: the re-verified backup's final offset, else the
        committed one's.
    """

    verified: bool
    t_rel: FloatArray
    states: FloatArray
    lane_d: float | None


class StepContext:
    """What the rules of one step read.

    Parameters
    ----------
    setup : Setup
    perception : Perception
    x : ndarray, shape (4,)
        The perceived (clamped) ego state.
    x_nom : ndarray, shape (4,)
        Start of the nominal (:class:`~safe_tube_env.shield.plan.PlanStep`).
    heading_bias : float
        Heading centre of this step's tube, rad.
    W : DisturbanceBound
    occ : Occupancy
        The step's prediction (the planning occupancy).
    check : BackupCheck
        The backup check's obstacles and decelerations.
    candidate : Candidate
    target : ndarray, shape (2,), or None
        The policy's physical command (``None``: plan tracking).
    plan : Plan
        The step's Frenet plan.
    backup : CommittedBackup
        The backup committed by the previous step.
    solver : StepSolver
        The step's MPC solves.
    iris_status : str
        IRIS's status (``"ok"`` or why a required point was dropped).
    """

    def __init__(
        self,
        setup: Setup,
        perception: Perception,
        x: FloatArray,
        x_nom: FloatArray,
        heading_bias: float,
        W: DisturbanceBound,
        occ: Occupancy,
        check: BackupCheck,
        candidate: Candidate,
        target: FloatArray | None,
        plan: Plan,
        backup: CommittedBackup,
        solver: StepSolver,
        iris_status: str,
    ) -> None:
        self.setup = setup
        self.perception = perception
        self.x = x
        self.x_nom = x_nom
        self.heading_bias = heading_bias
        self.W = W
        self.occ = occ
        self.check = check
        self.candidate = candidate
        self.target = target
        self.plan = plan
        self.backup = backup
        self.solver = solver
        self.iris_status = iris_status
        self.margin = margin(setup, candidate.solution)

    @functools.cached_property
    def reverification(self) -> Reverification:
        """The committed backup's remainder, re-verified as the same maneuver.

        The rest of its keep-speed phase, then its braking, from its next sample, at the
        deceleration it was committed with unless this step's is stronger: a tube that widened
        since (W grows while the car brakes hard) would otherwise re-plan a longer stop and drop a
        backup that is still clear; whether the car can still track it is the tracking solve's
        decision. The obstacles kept for the check reach at least as far (they are selected with
        this step's, weaker, deceleration).
        """
        now = self.perception.time
        b = self.backup
        traj = b.trajectory
        empty = np.zeros(0)
        if traj is None or traj.t_end <= now:
            return Reverification(False, empty, np.zeros((0, 4)), b.lane_d)
        t_rel = np.arange(0.0, traj.t_end - now + 1e-9, self.setup.config.planner.dt)
        states = traj.sample(now + t_rel)
        j = min(1, len(states) - 1)
        cruise = max(b.brake_time - (now + t_rel[j]), 0.0)
        a_ver = self.check.a_brake
        if b.a_brake is not None:
            a_ver = min(a_ver, b.a_brake)
        ok, rplan = verify_backup(
            self.setup,
            self.perception,
            self.check,
            states[j],
            self.margin,
            cruise_time=cruise,
            cruise_accel=b.cruise_accel if cruise > 0.0 else 0.0,
            a_brake=a_ver,
            lateral_end=b.lateral,
        )
        return Reverification(ok, t_rel, states, float(rplan.d[-1]) if ok else b.lane_d)

    @functools.cached_property
    def tracking(self) -> tuple[MPCSolution, FloatArray] | None:
        """The MPC's tracking of the re-verified backup and its reference (``None``: lost)."""
        rv = self.reverification
        if not rv.verified:
            return None
        x_ref = reference(self.setup, rv.t_rel, rv.states, self.x_nom)
        return self.solver.track(x_ref), x_ref

    def untrackable(self) -> bool:
        """The committed backup verifies but the MPC cannot track it."""
        return self.tracking is not None and self.tracking[0].status != "ok"

    def decision(
        self,
        rule: str,
        status: str,
        reason: str,
        solution: MPCSolution,
        x_ref: FloatArray,
        backup: CommittedBackup,
        **extra: object,
    ) -> Decision:
        """A decision applying ``solution.u`` in the step's region."""
        return Decision(
            rule=rule,
            status=status,
            reason=reason,
            u=np.clip(solution.u, self.setup.u_low, self.setup.u_high),
            solution=solution,
            region=self.solver.region,
            x_ref=x_ref,
            backup=backup,
            **extra,  # type: ignore[arg-type]
        )


def _ok_reason(ctx: StepContext) -> str:
    """The reason of an ``ok`` step: the continuation, or IRIS's status when not ``ok``."""
    if ctx.candidate.continued:
        return "mpc: continuation of the previous plan (fresh QP infeasible)"
    return "iris: " + ctx.iris_status if ctx.iris_status != "ok" else ""


def accept(ctx: StepContext) -> Decision | None:
    """Apply the candidate when a backup from its next state ``xbar_1`` verifies.

    With ``backup_check`` off the candidate is applied with the MPC's own status. The verified
    backup becomes the committed one; a terminal-constrained candidate becomes the next step's
    continuation.
    """
    cand = ctx.candidate
    sol = cand.solution
    if ctx.setup.config.backup_check:
        if sol.status != "ok":
            return None
        found = search_backup(
            ctx.setup,
            ctx.perception,
            ctx.check,
            sol,
            ctx.margin,
            ctx.plan,
            ctx.target is None,
            ctx.check.a_brake,
            ctx.check.a_pass,
        )
        if found is None:
            return None
        backup = found
    else:
        backup = ctx.backup
    reason = _ok_reason(ctx) if sol.status == "ok" else f"mpc: {sol.status}"
    return replace(
        ctx.decision("accept", sol.status, reason, sol, cand.x_ref, backup),
        region=cand.region,
        continuation=cand.continuation if sol.status == "ok" else None,
    )


def track_backup(ctx: StepContext) -> Decision | None:
    """Track the committed backup, when it re-verifies and the MPC can track it."""
    tracking = ctx.tracking
    if tracking is None or tracking[0].status != "ok":
        return None
    sol, x_ref = tracking
    setup, now = ctx.setup, ctx.perception.time
    traj = ctx.backup.trajectory
    assert traj is not None
    dt_p = setup.config.planner.dt
    n = len(ctx.reverification.states)
    moved = Trajectory(now + setup.dt, dt_p, traj.sample(now + setup.dt + dt_p * np.arange(n)))
    backup = replace(ctx.backup, trajectory=moved, lane_d=ctx.reverification.lane_d)
    cand = ctx.candidate.solution
    if cand.status != "ok":
        reason = f"candidate not solved (mpc: {cand.status}); tracking the backup"
    else:
        reason = "candidate refused: its backup is not verified; tracking the backup"
    return ctx.decision("track_backup", "fallback", reason, sol, x_ref, backup)


def plan_rescue(ctx: StepContext) -> Decision | None:
    """For a policy's command: track the Frenet plan when its own backup verifies.

    The policy's candidate is refused and the committed backup is lost; the candidate that
    tracks the plan may still have a verified backup (clearing a crossing lane instead of
    stopping in it, say). Its solve sets the backups' decelerations it is checked with.
    """
    cfg = ctx.setup.config
    if ctx.target is None or not cfg.plan_rescue or not cfg.backup_check:
        return None
    x_ref = ctx.candidate.x_ref
    alt = ctx.solver.track(x_ref)
    if alt.status != "ok":
        return None
    a_brake, a_pass = brake_limits(ctx.setup, alt)
    found = search_backup(
        ctx.setup,
        ctx.perception,
        ctx.check,
        alt,
        margin(ctx.setup, alt),
        ctx.plan,
        True,
        a_brake,
        a_pass,
    )
    if found is None:
        return None
    if not ctx.reverification.verified or ctx.untrackable():
        reason = (
            "candidate refused and the committed backup lost; tracking the plan "
            "(its backup is verified)"
        )
    else:  # tried before the committed backup (``ladder``)
        reason = "candidate refused; tracking the plan (its backup is verified)"
    return ctx.decision(
        "plan_rescue", "fallback", reason, alt, x_ref, found, brake_limits=(a_brake, a_pass)
    )


def continue_maneuver(ctx: StepContext) -> Decision | None:
    """Continue the committed maneuver, unverified, where braking at the limit is worse.

    Applies when no backup verifies, or (``untrackable_continuation``) the verified one cannot
    be tracked, and :func:`continued_maneuver` continues it.
    """
    cfg = ctx.setup.config
    rv = ctx.reverification
    if rv.verified:
        if not (cfg.untrackable_continuation and ctx.untrackable()):
            return None
        why_lost = "backup not trackable"
    else:
        why_lost = "no verified backup"
    found = continued_maneuver(
        ctx.setup,
        ctx.perception,
        ctx.solver,
        ctx.x_nom,
        ctx.heading_bias,
        ctx.occ,
        ctx.backup,
        ctx.margin,
        ctx.check.a_brake,
        rv.lane_d,
    )
    if found is None:
        return None
    sol, x_ref, backup, why = found
    reason = f"{why_lost}: continuing the committed maneuver ({why})"
    return ctx.decision("continue_maneuver", "infeasible", reason, sol, x_ref, backup)


def continued_maneuver(
    setup: Setup,
    perception: Perception,
    solver: StepSolver,
    x_nom: FloatArray,
    heading_bias: float,
    occ: Occupancy,
    backup: CommittedBackup,
    margin: float,
    a_brake: float,
    lane_d: float | None,
) -> tuple[MPCSolution, FloatArray, CommittedBackup, str] | None:
    """The committed maneuver continued from the perceived state ``solver.x``, or ``None``.

    :func:`~safe_tube_env.shield.backups.continuation_plan` decides whether continuing is better
    than braking at the limit (against the planning occupancy ``occ``, with the footprint
    ``margin``, m, and the backups' deceleration ``a_brake``, m/s²). The MPC tracks the continued
    maneuver (reference from ``x_nom``); if it cannot, the maneuver's acceleration with the
    lane-holding steering (``heading_bias`` rad, lane ``lane_d`` m) is applied with
    ``untrackable_continuation``, else ``None``.

    Returns
    -------
    tuple or None
        The solution (status ``infeasible``, its ``u`` the input to apply), its reference
        (N + 1, 4), the backup to commit (the continued maneuver, from ``t + dt``) and why the
        maneuver is continued.
    """
    cfg = setup.config
    x = solver.x
    found = continuation_plan(setup, perception, x, occ, backup, margin, a_brake)
    if found is None:
        return None
    cont, why, cruise = found
    states = cont.states()
    t_rel = cfg.planner.dt * np.arange(len(states), dtype=np.float64)
    x_ref = reference(setup, t_rel, states, x_nom)
    sol = solver.track(x_ref)
    if sol.status != "ok":
        if not cfg.untrackable_continuation:
            return None
        # the MPC cannot track it (its tube's footprint leaves the road, say): the maneuver's
        # acceleration with the lane-holding steering, unverified
        a0 = backup.cruise_accel if cruise > 0.0 else a_brake
        u = brake_in_lane_input(setup, perception, x, heading_bias, lane_d, a0)
        sol = applied_motion(setup, sol, x, u)
    committed = replace(
        backup,
        trajectory=shifted(setup, perception.time, states),
        a_brake=a_brake,
        lane_d=lane_d,
    )
    return replace(sol, status="infeasible"), x_ref, committed, why


def applied_motion(setup: Setup, sol: MPCSolution, x: FloatArray, u: FloatArray) -> MPCSolution:
    """``sol`` with the input ``u`` (2,) that a rule applies instead of the MPC's, and its motion.

    The certificate describes the applied input (:meth:`FilterResult.certificate`): ``ubar``
    becomes ``u`` held over the horizon, ``xbar`` (N + 1, 4) the nominal model's rollout of it
    from the perceived state ``x`` (the car stops and does not reverse under braking,
    :meth:`~safe_tube_env.dynamics.KinematicBicycle.step`). The tube ``Z`` and the constraints
    are kept: they say what the refused solve could certify, not what this input does.
    """
    n = len(sol.ubar)
    xbar = np.empty((n + 1, 4))
    xbar[0] = x
    for k in range(n):
        xbar[k + 1] = setup.model.step(xbar[k], u, setup.dt)
    return replace(sol, u=u, ubar=np.tile(np.asarray(u, dtype=float), (n, 1)), xbar=xbar)


def brake_in_lane(ctx: StepContext) -> Decision:
    """Brake at the actuator limit along a checked braking plan (the last resort).

    With ``checked_last_resort`` (default) the braking toward the last verified backup's end
    lane or toward the nearest lane, whichever is clear of the occupancy
    (:func:`~safe_tube_env.shield.backups.last_resort_plan`), is followed and committed; off,
    the lane-holding law steers toward the end lane at once.

    The braking is committed as the backup: the car leaves the old backup (a pass, say), whose
    re-verification from its own states would no longer say anything about the car. The
    certificate's nominal is the refused solve's (the candidate's, or the backup tracking's).
    """
    setup = ctx.setup
    rv = ctx.reverification
    # the braking plan starts from the heading the car moves along (the perceived one minus its
    # bias): from the perceived heading, its lateral start speed would carry ``v b`` sideways
    # and the steering would follow that plan off the lane
    x_moving = np.array(ctx.x, dtype=float)
    x_moving[3] -= ctx.heading_bias
    stop = (
        last_resort_plan(setup, ctx.perception, x_moving, ctx.occ, ctx.margin, rv.lane_d)
        if setup.config.checked_last_resort
        else None
    )
    u = brake_in_lane_input(setup, ctx.perception, ctx.x, ctx.heading_bias, rv.lane_d, plan=stop)
    tracking = ctx.tracking
    if tracking is not None:
        base, x_ref = tracking
        reason = "backup not trackable: maximum braking in lane"
    else:
        base, x_ref = ctx.candidate.solution, ctx.candidate.x_ref
        reason = "no verified backup: maximum braking in lane"
    sol = replace(applied_motion(setup, base, ctx.x, u), status="infeasible")
    backup = braking_backup(setup, ctx.perception, ctx.x, rv.lane_d, plan=stop)
    return ctx.decision("brake_in_lane", "infeasible", reason, sol, x_ref, backup)


RULES: dict[str, Callable[[StepContext], Decision | None]] = {
    "accept": accept,
    "track_backup": track_backup,
    "plan_rescue": plan_rescue,
    "continue_maneuver": continue_maneuver,
    "brake_in_lane": brake_in_lane,
}
"""The rules by name (:data:`~safe_tube_env.shield.config.RULE_NAMES`)."""

assert tuple(RULES) == RULE_NAMES


def decide(ctx: StepContext, order: tuple[str, ...]) -> Decision:
    """The first decision of the rules in ``order`` whose input is finite.

    ``order`` ends with ``"brake_in_lane"``, which always decides (with a finite input for a
    finite perceived state).
    """
    for name in order:
        decision = RULES[name](ctx)
        if decision is not None and bool(np.all(np.isfinite(decision.u))):
            return decision
    return brake_in_lane(ctx)
