"""The Frenet plan of one filter step and the start of the MPC's nominal (DESIGN §3).

The plan is re-planned every ``replan_every`` steps (else the previous one is kept), from the
perceived state at the heading the tube's nominal moves along. With ``plan_continuity`` the
previous plan is continued while the car follows it (temporal consistency, Werling et al.
2010), and the nominal then starts at the plan's heading; else the plan starts afresh from the
perceived state at the road's heading. With a continuation of the last accepted solve
(``docs/tube_mpc.md``) the nominal starts where the last accepted reference is now: the tube
bounds the perceived state around it.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
from numpy.typing import NDArray

from safe_tube_env.control.mpc import NominalMPC, TubeMPC
from safe_tube_env.learning import DisturbanceBound
from safe_tube_env.perception import Perception
from safe_tube_env.planning import FrenetPlanner, Plan
from safe_tube_env.planning.following import Leaders
from safe_tube_env.planning.frenet import FrenetState, cartesian_to_frenet, frenet_to_cartesian
from safe_tube_env.planning.frenet_planner import first_conflict_steps
from safe_tube_env.planning.replan import replan_start
from safe_tube_env.prediction import Occupancy, beside_in_other_lane, hold_in_lane
from safe_tube_env.shield.backups import frenet_state, margin
from safe_tube_env.shield.course import course_heading_bias
from safe_tube_env.shield.region import nominal_heading_state, plan_footprint
from safe_tube_env.shield.state import ShieldState
from safe_tube_env.shield.types import Setup

FloatArray = NDArray[np.float64]

__all__ = ["PlanStep", "following_leaders", "fresh_start", "plan_step", "previous_plan_clear"]


@dataclass(frozen=True)
class PlanStep:
    """The plan of one step and the start of the nominal.

    Attributes
    ----------
    plan : Plan
        The current Frenet plan.
    plan_time : float
        Perception time the plan starts at, s.
    x_nom : ndarray, shape (4,)
        Start of the MPC's nominal and reference: the perceived state with the tube-consistent
        heading (:func:`~safe_tube_env.shield.region.nominal_heading_state`), or the start of
        the continuation reference.
    heading_bias : float
        The heading bias the lane-holding steering subtracts from the perceived heading, rad:
        with ``ShieldConfig.course_heading`` the one measured against the car's motion
        (:func:`~safe_tube_env.shield.course.course_heading_bias`) where the window allows,
        else the heading centre of this step's tube ``Z``.
    """

    plan: Plan
    plan_time: float
    x_nom: FloatArray
    heading_bias: float


def previous_plan_clear(
    setup: Setup,
    perception: Perception,
    prev: Plan | None,
    prev_time: float,
    occ: Occupancy,
    length: float,
    width: float,
) -> bool:
    """Whether the previous plan, still ahead of the car, is clear of this step's prediction.

    When no new candidate is feasible, the rest of the previous plan ``prev`` (started at
    ``prev_time``, s) is a candidate too (temporal consistency of the planner): it was
    collision-free against the previous prediction, and it is kept only if it is collision-free
    against this one (the planner's own collision test with the footprint ``length`` x
    ``width``, m, every obstacle, over the part that remains) and at least ``plan_keep_min`` s
    of it remain. Sampled candidates from the new start, with their fixed terminal times, can
    all miss a maneuver that the previous plan is already half way through.
    """
    if not setup.config.plan_consistency or prev is None or not prev.feasible:
        return False
    dt_p = setup.planner.dt
    m = round((perception.time - prev_time) / dt_p)
    n = prev.t.shape[0]
    if m < 1 or (n - 1 - m) * dt_p < setup.config.plan_keep_min - 1e-9:
        return False
    rest = replace(
        prev,
        **{
            k: getattr(prev, k)[m:]
            for k in ("x", "y", "v", "theta", "kappa", "a", "s", "s_dot", "s_ddot", "d")
        },
        d_dot=prev.d_dot[m:],
        d_ddot=prev.d_ddot[m:],
        t=prev.t[m:] - prev.t[m],
        candidates=None,
    )
    if occ.n_obstacles == 0:
        return True
    first = first_conflict_steps(
        rest, occ, ego_length=length, ego_width=width, config=setup.planner
    )
    return bool(np.all(first >= rest.t.shape[0]))


def following_leaders(setup: Setup, perception: Perception, a_brake: float) -> Leaders:
    """The cars ahead the plan keeps its following distance to (``following_distance``).

    Every perceived car that moves the road's way (heading within 45° of the reference line's
    at its arc length) and lies within the road's band widened by its half width, in the road's
    Frenet frame, with its speed less the speed accuracy as the lower bound. The backups brake
    at ``a_brake`` (m/s², negative), the leaders at ``obstacle_brake``; the position error is
    the norm of the sensor's position bounds.
    """
    road = perception.road
    ref = road.reference
    rows: list[tuple[float, float, float, float, float]] = []
    e_v = setup.envelope.speed_accuracy
    for ob in perception.obstacles:
        st = np.asarray(ob.state, dtype=float)
        s_arr, d_arr = ref.to_frenet(st[:2])
        s_i, d_i = float(s_arr), float(d_arr)
        half_w = 0.5 * float(ob.width)
        if not road.d_min - half_w <= d_i <= road.d_max + half_w:
            continue
        th_ref = float(ref.evaluate(np.array([s_i]))[2][0])
        rel = float(st[3]) - th_ref
        if np.cos(rel) <= np.cos(np.pi / 4):
            continue
        v_lo = max(float(st[2]) * float(np.cos(rel)) - e_v, 0.0)
        rows.append((s_i, d_i, v_lo, 0.5 * float(ob.length), half_w))
    arr = np.array(rows, dtype=float).reshape(-1, 5)
    acc = setup.config.sensor_accuracy
    return Leaders(
        s=arr[:, 0].copy(),
        d=arr[:, 1].copy(),
        v_lo=arr[:, 2].copy(),
        half_length=arr[:, 3].copy(),
        half_width=arr[:, 4].copy(),
        ego_brake=max(-float(a_brake), 1e-3),
        leader_brake=float(setup.envelope.brake),
        reaction=float(setup.dt),
        position_accuracy=float(np.hypot(acc[0], acc[1])),
        kappa_max=float(setup.planner.kappa_max),
    )


def fresh_start(
    perception: Perception, x: FloatArray, a: float, on_road: bool = True
) -> FrenetState:
    """The Frenet state a fresh plan starts from: ``x`` at tangential acceleration ``a``.

    The car is taken to drive along the road at its offset (path curvature
    ``kappa_r / (1 - kappa_r d)``, that of the offset line through it), so that a car with no
    lateral motion relative to the road starts with ``d_ddot = 0``. With ``on_road`` off it is
    taken to drive straight (curvature 0), as in 0.1.0: in a bend of curvature
    ``kappa_r`` that is a lateral acceleration ``d_ddot = -v^2 kappa_r`` (-4.4 m/s² at 20 m/s on
    the curve's 90 m radius) toward the outside, which the new plan starts with; its lateral
    quintic then dips about 1 m toward the outer edge before it returns to the lane
    (``docs/tube_mpc.md``, *Traced: the tube MPC leaving the curve*).
    """
    if not on_road:
        out: FrenetState = frenet_state(perception, x, a)
        return out
    ref = perception.road.reference
    s, d = ref.to_frenet(np.asarray(x[:2], dtype=float))
    k_r = float(ref.evaluate(float(s))[3])
    kappa = k_r / max(1.0 - k_r * float(d), 1e-6)
    return cartesian_to_frenet(ref, x[0], x[1], x[3], max(float(x[2]), 0.0), a, kappa)


def plan_step(
    setup: Setup,
    planner: FrenetPlanner,
    mpc: TubeMPC | NominalMPC,
    perception: Perception,
    x: FloatArray,
    W: DisturbanceBound,
    occ: Occupancy,
    state: ShieldState,
    cont_start: FloatArray | None,
) -> PlanStep:
    """The step's Frenet plan and the start of the nominal (module docstring).

    Parameters
    ----------
    setup : Setup
    planner : FrenetPlanner
    mpc : TubeMPC or NominalMPC
        The MPC (its tubes set the nominal heading and the planner's footprint).
    perception : Perception
    x : ndarray, shape (4,)
        The perceived (clamped) ego state.
    W : DisturbanceBound
        The step's disturbance box.
    occ : Occupancy
        The step's prediction.
    state : ShieldState
        The episode state (its plan, plan time, step count and last input are read).
    cont_start : ndarray, shape (4,), or None
        The start of the continuation reference, when there is one.
    """
    cfg = setup.config
    start, follows = replan_start(
        state.plan, perception.time - state.plan_time, frenet_state(perception, x)
    )
    follows &= cfg.plan_continuity
    th_follow: float | None = None
    # a plan's heading atan(d_dot / s_dot) near standstill is not a motion the car can make:
    # there the road's heading stays the target
    if follows and float(start.s_dot) >= 2.0:
        th_follow = float(
            frenet_to_cartesian(
                perception.road.reference,
                start.s,
                start.s_dot,
                start.s_ddot,
                start.d,
                start.d_dot,
                start.d_ddot,
            ).theta
        )
    x_nom, heading_bias = nominal_heading_state(setup, perception, x, mpc, W, th_follow)
    if cfg.course_heading:
        poses = np.array([*state.course_poses, x[[0, 1, 3]]])
        measured = course_heading_bias(poses, float(cfg.sensor_accuracy[3]))
        if measured is not None:
            heading_bias = measured
    if cont_start is not None:
        x_nom = cont_start.copy()
    length, width = plan_footprint(setup, perception, mpc, x, W, margin(setup, None))
    plan, plan_time = state.plan, state.plan_time
    if plan is None or state.step % cfg.replan_every == 0:
        if not follows and cfg.plan_continuity:
            # afresh, at zero acceleration: the last command of a car that left its plan (the
            # braking of a refused step, say) is not a state the new plan continues
            start = fresh_start(perception, x_nom, 0.0, cfg.fresh_start_on_road)
        elif not follows:  # without continuity: from the commanded acceleration
            a_now = 0.0 if state.prev_u is None else float(state.prev_u[0])
            if x[2] < 1.0:  # a standing car pressing the brake does not decelerate
                a_now = max(a_now, 0.0)
            start = fresh_start(perception, x_nom, a_now, cfg.fresh_start_on_road)
        # the planner holds cars beside the ego in their lanes; IRIS, the MPC and the backup
        # check keep their sound short-term sets
        occ_plan = occ
        if cfg.hold_beside_in_lane:
            beside = beside_in_other_lane(perception.obstacles, x, perception.ego_width)
            occ_plan = hold_in_lane(occ, perception.obstacles, beside, setup.prediction)
        following = None
        if cfg.following_distance and cfg.backup_check:
            following = following_leaders(setup, perception, state.a_brake)
        new_plan = planner.plan(
            start,
            occ_plan,
            perception.road,
            ego_length=length,
            ego_width=width,
            reference_speed=perception.reference_speed,
            following=following,
        )
        if new_plan.feasible or not previous_plan_clear(
            setup, perception, plan, plan_time, occ_plan, length, width
        ):
            plan, plan_time = new_plan, perception.time
    assert plan is not None
    return PlanStep(plan, plan_time, x_nom, heading_bias)
