"""Backups: the maneuvers the shield falls back to, their verification, and braking in lane.

Model-predictive shielding (DESIGN §5): a candidate is accepted only if a backup started from
its nominal next state ``xbar_1`` is verified:

* collision-free over the planning horizon against the backup check's occupancy
  (:func:`backup_occupancy`: the sound reachable sets for the short term, then the long-term
  envelope of :mod:`safe_tube_env.backup_envelope`, which holds each car in its lane and lets it
  brake at ``obstacle_brake``), with the tube and perception margins (:func:`margin`);
* clear of the envelope while it still brakes beyond the horizon (:func:`tail_is_clear`);
* at rest where no car's envelope reaches it before ``rest_horizon`` (:func:`rest_is_clear`).

The maneuvers tried (:func:`search_backup`): brake at once; keep the speed for each of
``cruise_times``, then brake (clearing a crossing lane before the crossing car arrives);
accelerate for each of ``cruise_times``, then brake (``accelerating_backups``); each toward the
nearest lane centre and, for a candidate that tracks a lane-changing plan, toward the plan's
target lane.

Obstacles entirely behind the ego, moving its way and directly behind it (their footprints
overlap sideways in the ego's heading frame) are left out of the backup check: a car braking in
its lane is not at fault when its follower runs into it (the responsibility convention of RSS).
A car behind in another lane is checked: moving into its lane in front of it is a cut-in.

When no backup verifies, the last resorts are continuing the committed maneuver
(:func:`continuation_plan`, :func:`less_bad`) and braking at the actuator limit with the
lane-holding steering law (:func:`brake_in_lane_input`, :func:`braking_backup`).
"""

from __future__ import annotations

import functools
import itertools
from dataclasses import dataclass, replace
from typing import Any

import numpy as np
from numpy.typing import NDArray

from safe_tube_env.backup_envelope import (
    PreparedObstacles,
    envelope_overlaps,
    envelope_polygons,
)
from safe_tube_env.control.mpc import MPCSolution
from safe_tube_env.geometry.shapes import rectangle_corners
from safe_tube_env.perception import Perception
from safe_tube_env.planning import Plan, PlannerConfig
from safe_tube_env.planning.frenet import cartesian_to_frenet
from safe_tube_env.planning.frenet_planner import (
    COLLISION,
    emergency_stop_plan,
    first_conflict_steps,
)
from safe_tube_env.prediction import Occupancy
from safe_tube_env.shield.state import CommittedBackup
from safe_tube_env.shield.types import Setup, Trajectory

FloatArray = NDArray[np.float64]

__all__ = [
    "BackupCheck",
    "backup_occupancy",
    "brake_in_lane_input",
    "brake_limits",
    "braking_backup",
    "continuation_plan",
    "lane_steer",
    "less_bad",
    "margin",
    "search_backup",
    "verify_backup",
]


@dataclass(frozen=True)
class BackupCheck:
    """What one step's backup checks read: the obstacles, the decelerations, the maneuvers.

    Attributes
    ----------
    occupancy : Occupancy
        The backup check's occupancy (shifted by one control step, :func:`backup_occupancy`).
    kept : PreparedObstacles
        The obstacles the tail and rest checks look at.
    a_brake : float
        Deceleration of the braking backups this step, m/s² (negative).
    a_pass : float
        Acceleration of the accelerating backups this step, m/s².
    accelerating : bool
        Whether this step tries the accelerating backups.
    """

    occupancy: Occupancy
    kept: PreparedObstacles
    a_brake: float
    a_pass: float
    accelerating: bool


def frenet_state(perception: Perception, x: FloatArray, a: float = 0.0) -> Any:
    """The Frenet state of ``x = [p_x, p_y, v, theta]`` on the road, at acceleration ``a``."""
    return cartesian_to_frenet(
        perception.road.reference, x[0], x[1], x[3], max(float(x[2]), 0.0), a, 0.0
    )


def margin(setup: Setup, sol: MPCSolution | None) -> float:
    """Radius added to the ego footprint in the backup check, m: tube position extent + N."""
    r = float(np.hypot(*setup.config.sensor_accuracy[:2]))
    if sol is not None and setup.config.robust:
        lo, hi = sol.Z.box_hull()
        r += float(np.max(np.maximum(np.abs(lo[:2]), np.abs(hi[:2]))))
    return r


def brake_limits(setup: Setup, sol: MPCSolution) -> tuple[float, float]:
    """Deceleration and acceleration of the backups, m/s²: 90 % of what the MPC can command.

    The robust MPC's input bound is ``U ⊖ K Z``; a backup braking harder than its tightened
    ``a_min`` could not be tracked. The nominal filter uses 90 % of ``a_min``. The accelerating
    backups use 90 % of the tightened ``a_max`` in the same way.
    """
    a_min = float(setup.u_low[0])
    a_max = float(setup.u_high[0])
    if setup.config.robust and sol.constraints is not None:
        a_min = min(float(sol.constraints.u_lo[0]), -0.5)
        a_max = min(float(sol.constraints.u_hi[0]), a_max)
    return 0.9 * a_min, 0.9 * max(a_max, 0.0)


def reach_accel(backup: CommittedBackup, accelerating: bool, a_pass: float) -> float:
    """Largest first-phase acceleration of a backup checked or re-verified this step, m/s²."""
    a_c = backup.cruise_accel
    if accelerating:
        a_c = max(a_c, a_pass)
    return a_c


def rest_window(setup: Setup, x: FloatArray, a_brake: float, a_reach: float) -> float:
    """Latest time the rest check looks at, s: ``rest_horizon`` or when a backup stops."""
    v = max(float(x[2]), 0.0) + 1.0
    if a_reach > 0.0:
        v += a_reach * max(setup.config.cruise_times, default=0.0)
    return max(
        setup.config.rest_horizon, setup.dt + setup.config.planner.horizon + v / -float(a_brake)
    )


def can_reach(
    setup: Setup,
    perception: Perception,
    prep: PreparedObstacles,
    dist: FloatArray,
    horizon: float,
    a_brake: float,
    a_reach: float,
) -> NDArray[np.bool_]:
    """Which cars' envelopes can reach the ego's backup within ``horizon`` s, (n,) bool.

    A backup stays within ``v dt + v T_c + v² / (2 |a_brake|)`` (``T_c`` the longest keep-speed
    phase; plus the footprint and a 3 m allowance for the margins) of the ego, within
    ``v dt + v T_c + a T_c² / 2 + (v + a T_c)² / (2 |a_brake|)`` when its first phase may
    accelerate at ``a = a_reach``; a car's envelope within its largest travel
    ``(v + e_v) horizon`` (with 20 % for the path's sideways spread) plus its footprint and the
    position error. Cars farther apart (``dist``, (n,), m) than the sum cannot meet it.
    """
    v = max(float(perception.ego[2]), 0.0) + 1.0
    cruise = max(setup.config.cruise_times, default=0.0)
    v_b = v + a_reach * cruise
    r_ego = (
        2.0 * v * setup.dt
        + v * cruise
        + 0.5 * a_reach * cruise * cruise
        + v_b * v_b / (-2.0 * float(a_brake))
        + 0.5 * float(np.hypot(perception.ego_length, perception.ego_width))
        + 3.0
    )
    env = setup.envelope
    e_p = np.sqrt(2.0) * env.position_accuracy
    travel = (prep.v + env.speed_accuracy) * horizon
    r_ob = 1.2 * (travel + e_p + prep.half_l) + prep.half_w + e_p + 2.0
    return np.asarray(dist <= r_ego + r_ob)


def backup_occupancy(
    setup: Setup,
    perception: Perception,
    occ: Occupancy,
    backup: CommittedBackup,
    a_brake: float,
    a_pass: float,
    accelerating: bool,
) -> BackupCheck:
    """The backup check's obstacles: followers directly behind dropped, shifted, enveloped.

    The backup starts at ``xbar_1`` (``t = dt``); its sample ``j`` at ``dt + j dt_p`` lies in the
    occupancy interval ``[j dt_p, (j + 1) dt_p]`` when ``dt <= dt_p``, i.e. in step ``j + 1``
    (index ``j``), while the planner checks its sample ``k`` against index ``k - 1``; the steps
    are therefore shifted by one. The short-term steps keep the sound reachable sets of the
    prediction; the long-term steps hold the envelope of :mod:`safe_tube_env.backup_envelope`
    (perception error, braking leaders) instead of the nominal particles.

    A car moving the ego's way in another lane beside it (a lateral gap of at least 1 m between
    the footprints, in the ego's heading frame) gets the envelope in the short term as well, with
    ``hold_beside_in_lane``: the envelope holds it in its lane, while the sound set lets it swerve
    across the lane marking within 0.5 s, which no backup of a car in its own lane can avoid.
    Keeping to its lane is the other car's duty (RSS's lateral responsibility); moving into its
    lane is the ego's, and a backup that enters its lane meets the envelope there.
    """
    x = perception.ego
    a_reach = reach_accel(backup, accelerating, a_pass)
    prep = PreparedObstacles.from_obstacles(perception.obstacles)
    rel = prep.xy - x[:2]
    fwd = np.cos(x[3]) * rel[:, 0] + np.sin(x[3]) * rel[:, 1]
    same_way = np.cos(prep.heading - x[3]) > np.cos(np.pi / 4)
    behind = fwd < -(0.5 * perception.ego_length + prep.half_l)
    lat = -np.sin(x[3]) * rel[:, 0] + np.cos(x[3]) * rel[:, 1]
    in_line = np.abs(lat) < 0.5 * perception.ego_width + prep.half_w
    keep = ~(behind & same_way & in_line)
    beside = same_way & (np.abs(lat) >= 0.5 * perception.ego_width + prep.half_w + 1.0)
    beside &= setup.config.hold_beside_in_lane
    dist = np.hypot(rel[:, 0], rel[:, 1])
    window = rest_window(setup, x, a_brake, a_reach)
    kept = prep.subset(
        np.flatnonzero(keep & can_reach(setup, perception, prep, dist, window, a_brake, a_reach))
    )
    # the time-based check needs only the cars that can come near over the horizon
    horizon = occ.dt * (occ.n_steps + 1)
    occ_rows = np.flatnonzero(
        keep & can_reach(setup, perception, prep, dist, horizon, a_brake, a_reach)
    )
    occ_keep = [int(i) for i in occ_rows]
    prep = prep.subset(occ_rows)
    K = occ.n_steps
    m = setup.envelope.pieces
    poly = np.empty((K, len(occ_keep) * m, 4, 2))
    n_short = max(0, occ.short_term_steps - 1)
    if len(occ_keep) and n_short > 0:
        sub = occ.select(list(occ_keep))
        poly[:n_short] = sub.polygons[1 : n_short + 1]
        lane_held = np.flatnonzero(beside[occ_rows])
        if len(lane_held):
            k = np.arange(n_short)
            env_short = envelope_polygons(prep, (k + 1) * occ.dt, (k + 2) * occ.dt, setup.envelope)
            cols = (lane_held[:, None] * m + np.arange(m)[None, :]).reshape(-1)
            poly[:n_short, cols] = env_short[:, cols]
    if len(occ_keep) and K > n_short:
        k = np.arange(n_short, K)
        # shifted index k covers [(k + 1) dt_p, (k + 2) dt_p] after the perception time
        poly[n_short:] = envelope_polygons(prep, (k + 1) * occ.dt, (k + 2) * occ.dt, setup.envelope)
    # valid by construction (float64 (K, n m, 4, 2) polygons, the prediction's times,
    # 0 <= n_short <= K, every owner 0..n-1 used m times): no re-validation
    occupancy = Occupancy.from_validated(
        poly, occ.times, occ.dt, n_short, np.repeat(np.arange(len(occ_keep), dtype=np.int64), m)
    )
    return BackupCheck(occupancy, kept, float(a_brake), float(a_pass), bool(accelerating))


def rest_is_clear(
    setup: Setup,
    perception: Perception,
    check: BackupCheck,
    plan: Plan,
    margin: float,
    a_brake: float,
) -> bool:
    """Whether the backup's rest pose stays clear until ``rest_horizon`` (DESIGN §5).

    A braking backup ends at standstill; a car whose path crosses the rest pose hits it after
    the planning horizon (the crossing car of an intersection). The rest pose (extrapolated at
    the backup's deceleration ``a_brake`` (m/s²) if the plan has not stopped yet) must be clear
    of every kept obstacle's envelope from the time the backup stops to ``rest_horizon`` s after
    the perception time.
    """
    kept = check.kept
    if kept.n == 0:
        return True
    v_end = max(float(plan.s_dot[-1]), 0.0)
    brake = -float(a_brake)
    extra = v_end * v_end / (2.0 * brake) if v_end > 0.0 else 0.0
    t_rest = setup.dt + float(plan.t[-1]) + (v_end / brake if v_end > 0.0 else 0.0)
    if v_end > 0.0:
        xr, yr, thr = perception.road.reference.frenet_to_cartesian(
            float(plan.s[-1]) + extra, float(plan.d[-1])
        )
        pose = (float(xr), float(yr), float(thr))
    else:
        pose = (float(plan.x[-1]), float(plan.y[-1]), float(plan.theta[-1]))
    rect = rectangle_corners(
        np.array(pose[:2]),
        pose[2],
        perception.ego_length + 2.0 * margin,
        perception.ego_width + 2.0 * margin,
    )
    t_end = max(setup.config.rest_horizon, t_rest)
    return not envelope_overlaps(rect, kept, t_rest, t_end, setup.envelope)


def tail_is_clear(
    setup: Setup,
    perception: Perception,
    check: BackupCheck,
    plan: Plan,
    margin: float,
    a_brake: float,
) -> bool:
    """Whether a backup that still moves at the horizon's end stays clear until it stops.

    Beyond the planning horizon the backup brakes at ``a_brake`` (m/s²) along its final offset
    ``d``. The remaining path is cut into pieces of at most 4 m; piece ``i`` (travel
    ``[s_i, s_i+1]`` over ``[t_i, t_i+1]``) must not meet any kept car's envelope over that
    interval. Its rectangle lies along the chord, lengthened by the footprint and margins and
    widened by the arc's sagitta and the footprint's turn over the piece (half the heading
    change at either end), so it holds every footprint on that piece of the path.
    """
    kept = check.kept
    v_end = max(float(plan.s_dot[-1]), 0.0)
    if kept.n == 0 or v_end <= 0.0:
        return True
    brake = -float(a_brake)
    t_a = setup.dt + float(plan.t[-1])
    dist = v_end * v_end / (2.0 * brake)
    n = max(1, int(np.ceil(dist / 4.0)))
    tau = np.linspace(0.0, v_end / brake, n + 1)
    s = float(plan.s[-1]) + v_end * tau - 0.5 * brake * tau * tau
    d = float(plan.d[-1])
    ref = perception.road.reference
    px, py, _ = ref.frenet_to_cartesian(s, np.full_like(s, d))
    _, _, th, _ = ref.evaluate(s)
    px, py, th = np.asarray(px), np.asarray(py), np.unwrap(np.asarray(th))
    half_l = 0.5 * perception.ego_length + margin
    half_w = 0.5 * perception.ego_width + margin
    for i in range(n):
        cx, cy = px[i + 1] - px[i], py[i + 1] - py[i]
        chord = float(np.hypot(cx, cy))
        turn = 0.5 * abs(float(th[i + 1] - th[i]))
        sin_t = np.sin(min(turn, 0.5 * np.pi))
        ds = float(s[i + 1] - s[i])
        length = chord + 2.0 * (half_l + half_w * sin_t)
        width = 2.0 * (half_w + half_l * sin_t + 0.25 * ds * turn)
        heading = float(np.arctan2(cy, cx)) if chord > 1e-9 else float(th[i])
        centre = np.array([0.5 * (px[i] + px[i + 1]), 0.5 * (py[i] + py[i + 1])])
        rect = rectangle_corners(centre, heading, length, width)
        if envelope_overlaps(rect, kept, t_a + tau[i], t_a + tau[i + 1], setup.envelope):
            return False
    return True


@functools.lru_cache(maxsize=64)
def braking_config(planner: PlannerConfig, a_min: float) -> PlannerConfig:
    """The planner configuration of a braking backup at ``a_min`` (m/s²)."""
    return replace(planner, a_min=a_min)


def lateral_length(
    setup: Setup,
    lateral_end: tuple[float, float],
    s0: float,
    v: float,
    cruise_time: float,
    cruise_accel: float,
    a_brake: float,
) -> float:
    """Arc length of a backup's lateral move toward ``lateral_end = (d, s)``, m.

    From ``s0`` to ``s`` or to where the backup (speed ``v`` m/s, a ``cruise_time`` s phase at
    ``cruise_accel`` m/s², then braking at ``a_brake < 0``) stops, whichever is shorter.
    """
    v1 = min(v + cruise_accel * cruise_time, max(v, setup.config.planner.v_max))
    s_stop = 0.5 * (v + v1) * cruise_time + v1 * v1 / (-2.0 * a_brake)
    return min(lateral_end[1] - s0, s_stop)


def verify_backup(
    setup: Setup,
    perception: Perception,
    check: BackupCheck,
    x_start: FloatArray,
    margin: float,
    cruise_time: float = 0.0,
    cruise_accel: float = 0.0,
    a_brake: float | None = None,
    lateral_end: tuple[float, float] | None = None,
) -> tuple[bool, Plan]:
    """Backup in lane from ``x_start`` (4,): keep speed for ``cruise_time`` s, then brake.

    ``lateral_end = (d, s)`` moves the backup to the offset ``d`` (m) instead of to the nearest
    lane centre: the lane a lane-changing plan heads for. The move ends at the arc length ``s``
    (m) or where the backup stops, whichever comes first: at speed the plan spreads a lane
    change over 60-80 m, and a backup that stops after 25 m along that path has hardly left the
    lane it started in.

    With ``cruise_accel > 0`` (m/s²) the first phase accelerates instead of keeping speed.
    ``a_brake`` (m/s², negative) replaces the step's deceleration ``check.a_brake``. ``margin``
    (m) grows the footprint on each side.

    The backup is verified when it is collision-free over the planning horizon (the shifted
    occupancy), the rest of its braking beyond the horizon is clear (:func:`tail_is_clear`) and
    its rest pose stays clear (:func:`rest_is_clear`).

    Returns
    -------
    verified : bool
    plan : Plan
        The backup.
    """
    a_b = check.a_brake if a_brake is None else float(a_brake)
    cfg_p = braking_config(setup.config.planner, a_b)
    v = max(float(x_start[2]), 0.0)
    length = perception.ego_length + 2.0 * margin + v * cfg_p.dt  # swept over one step
    width = perception.ego_width + 2.0 * margin
    start = frenet_state(perception, x_start)
    lat_d, lat_len = None, 0.0
    if lateral_end is not None:
        lat_d = lateral_end[0]
        lat_len = lateral_length(
            setup, lateral_end, float(start.s), v, cruise_time, cruise_accel, a_b
        )
    plan = emergency_stop_plan(
        start,
        perception.road,
        cfg_p,
        occupancy=check.occupancy,
        ego_length=length,
        ego_width=width,
        cruise_time=cruise_time,
        cruise_accel=cruise_accel,
        lateral_target=lat_d,
        lateral_length=lat_len,
    )
    ok = (
        bool(plan.feasible)
        and tail_is_clear(setup, perception, check, plan, margin, a_b)
        and rest_is_clear(setup, perception, check, plan, margin, a_b)
    )
    return ok, plan


def lane_change_end(
    perception: Perception, plan: Plan | None, x_start: FloatArray
) -> tuple[float, float] | None:
    """Where the current plan's lateral move ends, ``(d_T, s_T)`` (m), or ``None``.

    ``d_T`` is the plan's final offset and ``s_T`` its arc length at the candidate's terminal
    time (when ``d`` reaches ``d_T``). ``None`` when the plan is an emergency plan, or ends
    within 0.1 m of ``x_start``'s offset, or its move is over by ``x_start`` (the default
    backups then apply: toward the nearest lane centre, or holding the offset when the stopping
    distance is under 10 m).
    """
    if plan is None or plan.emergency or not plan.feasible:
        return None
    ref = perception.road.reference
    s0, d0 = ref.to_frenet(np.asarray(x_start[:2], dtype=float))
    d_T = float(plan.d[-1])
    if abs(d_T - float(d0)) < 0.1:
        return None
    T = float(plan.t[-1])
    if plan.candidates is not None and plan.best_index >= 0:
        T = float(plan.candidates.terminal_time[plan.best_index])
    s_T = float(np.interp(T, plan.t, plan.s))
    if s_T - float(s0) < 1.0:
        return None
    return d_T, s_T


def search_backup(
    setup: Setup,
    perception: Perception,
    check: BackupCheck,
    sol: MPCSolution,
    margin: float,
    plan: Plan | None,
    tracks_plan: bool,
    a_brake: float,
    a_pass: float,
) -> CommittedBackup | None:
    """The first verified backup from the candidate's next state ``sol.xbar[1]``, or ``None``.

    Braking at once is tried first, then each of ``cruise_times`` (pass first, then brake; the
    shortest keep-speed phase first), then, when this step allows them
    (``check.accelerating``), each of ``cruise_times`` accelerating at ``a_pass`` (m/s²). The
    backups brake at ``a_brake`` (m/s²).

    When the candidate tracks the Frenet plan ``plan`` (``tracks_plan``: the full-stack agents,
    the plan rescue; not a policy's command, which need not follow the plan's lane change) and
    the plan changes lanes, the same backups are then tried moving to the plan's target offset
    along the arc length the plan needs for it (:func:`lane_change_end`) instead of to the
    nearest lane centre: a backup that brakes back into the lane of the car being overtaken
    cannot be verified once the ego is closing in on it at speed, although braking in the lane
    the plan moves to is clear.

    Returns
    -------
    CommittedBackup or None
        The backup to commit (trajectory from ``t + dt``, braking start, first-phase
        acceleration, deceleration, lateral move and final lane offset).
    """
    cfg = setup.config
    tries = [(0.0, 0.0), *((c, 0.0) for c in cfg.cruise_times)]
    if check.accelerating and a_pass > 0.0:
        tries += [(c, a_pass) for c in cfg.cruise_times]
    laterals: list[tuple[float, float] | None] = [None]
    if cfg.lane_change_backups and tracks_plan:
        lane_change = lane_change_end(perception, plan, sol.xbar[1])
        if lane_change is not None:
            laterals.append(lane_change)
    step_check = replace(check, a_brake=a_brake)
    for lateral, (cruise, accel) in itertools.product(laterals, tries):
        ok, bplan = verify_backup(
            setup,
            perception,
            step_check,
            sol.xbar[1],
            margin,
            cruise_time=cruise,
            cruise_accel=accel,
            lateral_end=lateral,
        )
        if ok:
            t_b = perception.time + setup.dt
            return CommittedBackup(
                trajectory=Trajectory(t_b, cfg.planner.dt, bplan.states()),
                brake_time=t_b + cruise,
                cruise_accel=accel,
                a_brake=a_brake,
                lateral=lateral,
                lane_d=float(bplan.d[-1]),
            )
    return None


def shifted(setup: Setup, now: float, states: FloatArray) -> Trajectory:
    """A plan of ``states`` (planner steps from ``now``, s) as a backup starting at ``now + dt``.

    The states are resampled one control step later, so the backup starts where the car is
    headed after this step (the same number of samples).
    """
    dt_p = setup.config.planner.dt
    t = now + setup.dt + dt_p * np.arange(len(states))
    return Trajectory(now + setup.dt, dt_p, Trajectory(now, dt_p, states).sample(t))


def last_resort_plan(
    setup: Setup,
    perception: Perception,
    x: FloatArray,
    occ: Occupancy,
    margin: float,
    lane_d: float | None,
) -> Plan:
    """The braking at the actuator limit that the last resort applies and commits.

    Two lateral motions are planned from the perceived state ``x`` (4,) (Frenet, braking at
    ``u_low[0]`` until the stop, :func:`~safe_tube_env.planning.frenet_planner.emergency_stop_plan`)
    and checked against the occupancy ``occ`` with the backup check's footprint ``margin`` (m):
    toward the lane ``lane_d`` (m) the last verified backup ended in, reached at the stop, and
    toward the nearest lane. The first that is clear of ``occ`` and of the road's edges is
    taken, in that order; when neither is, the nearest-lane one if it is the less bad
    (:func:`less_bad`), else the first. The steering law (:func:`brake_in_lane_input` with the
    plan) follows the chosen plan's offset, and the same plan is committed as the backup, so
    the input applied and the backup re-verified next step are one motion (``docs/shield.md``).

    Returns
    -------
    Plan
        The braking plan (planner time grid); ``feasible`` is the outcome of the check.
    """
    frenet = frenet_state(perception, x)
    v = max(float(x[2]), 0.0)
    a_min = float(setup.u_low[0])
    cfg_hard = braking_config(setup.config.planner, a_min)
    length = perception.ego_length + 2.0 * margin + v * cfg_hard.dt
    width = perception.ego_width + 2.0 * margin
    plans: list[Plan] = []
    if lane_d is not None and v >= 1.0:
        plans.append(
            emergency_stop_plan(
                frenet,
                perception.road,
                cfg_hard,
                occupancy=occ,
                ego_length=length,
                ego_width=width,
                lateral_target=lane_d,
                lateral_length=max(v * v / (2.0 * abs(a_min)), 1.0),
            )
        )
    plans.append(
        emergency_stop_plan(
            frenet, perception.road, cfg_hard, occupancy=occ, ego_length=length, ego_width=width
        )
    )
    for plan in plans:
        if plan.feasible:
            return plan
    if len(plans) == 2 and less_bad(setup.config.planner, plans[1], plans[0], occ, length, width):
        return plans[1]
    return plans[0]


def braking_backup(
    setup: Setup,
    perception: Perception,
    x: FloatArray,
    lane_d: float | None,
    plan: Plan | None = None,
) -> CommittedBackup:
    """Braking at the actuator limit from the perceived state ``x`` (4,), as the backup.

    The car brakes at the limit (the last resort); the same braking is kept as the backup that
    is re-verified next step (a gentler plan would run ahead of the car and leave a reference
    the MPC cannot reach). ``lane_d`` (m) is the lane the braking holds; ``plan`` the braking
    the last resort chose (:func:`last_resort_plan`), else braking toward the nearest lane.
    """
    fresh = plan
    if fresh is None:
        fresh = emergency_stop_plan(
            frenet_state(perception, x),
            perception.road,
            braking_config(setup.config.planner, float(setup.u_low[0])),
        )
    return CommittedBackup(
        trajectory=shifted(setup, perception.time, fresh.states()),
        brake_time=perception.time,
        cruise_accel=0.0,
        a_brake=None,
        lateral=None,
        lane_d=lane_d,
    )


def continuation_plan(
    setup: Setup,
    perception: Perception,
    x: FloatArray,
    occ: Occupancy,
    backup: CommittedBackup,
    margin: float,
    a_brake: float,
) -> tuple[Plan, str, float] | None:
    """The committed maneuver continued from ``x``, when it is better than braking at the limit.

    A committed backup that no longer verifies (a new perception of the crossing car, say) can
    leave the car in front of or inside a crossing lane: braking at the actuator limit there
    stops it in the crossing car's path, while its committed maneuver would carry it across
    first. Both are planned from the perceived state ``x`` (4,) and checked against the planning
    occupancy ``occ`` (the sound short-term sets, then the likely long-term future), with the
    backup check's footprint ``margin`` (m): if braking at the limit meets it and the rest of the
    committed backup does not (its remaining keep-speed or accelerating phase, then braking at
    ``a_brake`` m/s²; only the braking once the pass phase is over), that maneuver is returned.
    With ``ShieldConfig.least_bad_continuation`` it is also returned when both meet the
    occupancy and continuing is the less bad (:func:`less_bad`).

    Returns
    -------
    tuple of (Plan, str, float) or None
        The maneuver, why it is continued, and the rest of its keep-speed or accelerating
        phase (s, 0 in its braking phase); ``None``: braking at the limit.
    """
    now = perception.time
    if backup.trajectory is None:
        return None
    cfg = setup.config
    # the rest of the pass phase (0 in its braking phase: braking at the backup's rate);
    # absolute times differ from step sums by rounding, so a few ns count as none
    cruise = backup.brake_time - now
    cruise = 0.0 if cruise < 1e-9 else min(cruise, max(cfg.planner.terminal_times))
    frenet = frenet_state(perception, x)
    v = max(float(x[2]), 0.0)
    cfg_hard = braking_config(cfg.planner, float(setup.u_low[0]))
    length = perception.ego_length + 2.0 * margin + v * cfg_hard.dt
    width = perception.ego_width + 2.0 * margin
    brake = emergency_stop_plan(
        frenet, perception.road, cfg_hard, occupancy=occ, ego_length=length, ego_width=width
    )
    if brake.feasible:
        return None
    lateral = backup.lateral
    cont = emergency_stop_plan(
        frenet,
        perception.road,
        braking_config(cfg.planner, a_brake),
        occupancy=occ,
        ego_length=length,
        ego_width=width,
        cruise_time=cruise,
        cruise_accel=backup.cruise_accel,
        lateral_target=None if lateral is None else lateral[0],
        lateral_length=0.0
        if lateral is None
        else lateral_length(
            setup, lateral, float(frenet.s), v, cruise, backup.cruise_accel, a_brake
        ),
    )
    why = "braking at the limit would stop in the predicted path"
    if not cont.feasible:
        if not (
            cfg.least_bad_continuation and less_bad(cfg.planner, cont, brake, occ, length, width)
        ):
            return None
        why = (
            "braking at the limit and continuing both meet the predicted occupancy; "
            "continuing meets no car's earlier and one's later"
        )
    return cont, why, cruise


def less_bad(
    planner: PlannerConfig, cont: Plan, brake: Plan, occ: Occupancy, length: float, width: float
) -> bool:
    """Whether continuing is the less bad of two plans that both meet the occupancy.

    Both must be rejected for a collision alone (not off the road, say). Per car, the first plan
    step whose footprint (``length`` x ``width``, m, margins included) meets its predicted
    occupancy is compared (:func:`~safe_tube_env.planning.frenet_planner.first_conflict_steps`):
    continuing is less bad when it meets no car earlier than braking does and one later or never
    (Pareto dominance). A car both plans meet equally early (a faster car coming up in the next
    lane whose sound set reaches the ego's lane whatever the ego does) does not decide; a car
    only braking meets (the crossing car the ego would stop in front of) does.
    """
    if cont.reason != COLLISION or brake.reason != COLLISION:
        return False
    t_cont = first_conflict_steps(cont, occ, length, width, planner)
    t_brake = first_conflict_steps(brake, occ, length, width, planner)
    return bool(np.all(t_cont >= t_brake) and np.any(t_cont > t_brake))


def lane_steer(
    setup: Setup,
    perception: Perception,
    x: FloatArray,
    heading_bias: float,
    d_target: float | None,
    snap: bool = True,
) -> float:
    """The lane-holding steering law at state ``x`` (4,), rad (unclipped).

    ``atan(L kappa) - 0.8 (theta - bias - theta_road) - 0.05 (d - d_lane)``: the road's
    curvature, the heading error to the road (``heading_bias`` (rad) subtracted from the
    heading) and the offset to the lane nearest ``d_target`` (m; the car's own offset when
    ``None``), or with ``snap=False`` to the offset ``d_target`` itself.
    """
    road = perception.road
    s, d = road.reference.to_frenet(x[:2])
    _, _, th_ref, kappa = road.reference.evaluate(s)
    offsets = np.asarray(road.lane_offsets)
    if not snap and d_target is not None:
        d_lane = float(d_target)
    else:
        d_lane = offsets[np.argmin(np.abs(offsets - (d if d_target is None else d_target)))]
    err = float(np.angle(np.exp(1j * (x[3] - heading_bias - th_ref))))
    return float(np.arctan(setup.model.wheelbase * kappa) - 0.8 * err - 0.05 * (d - d_lane))


def brake_in_lane_input(
    setup: Setup,
    perception: Perception,
    x: FloatArray,
    heading_bias: float,
    lane_d: float | None,
    accel: float | None = None,
    plan: Plan | None = None,
) -> FloatArray:
    """Maximum braking with the lane-holding steering law (the last resort), physical (2,).

    ``accel`` replaces the maximum braking by another longitudinal command, m/s² (a continued
    maneuver the MPC cannot track); clipped to the actuator limits like the steering.

    The heading it steers on is the perceived one minus the heading centre ``c`` of this step's
    tube Z (``heading_bias``, rad; 0 for the nominal filter or a centred W). A perception
    heading bias ``b`` makes the residual one-signed sideways (``-v dt b`` per step), and the
    tube's error then settles at ``theta_hat - theta_bar = c ≈ b``, so ``theta_hat - c`` is the
    heading the car actually moves along; steering the biased perceived heading to the lane's
    would turn the true heading away by ``b``.

    The lane it holds is the one the last verified backup ended in (``lane_d``, m: the lane
    that was verified clear), else the nearest lane: a car more than half-way into the next
    lane, mid-pass, is not steered into that lane. With ``plan`` (the braking the last resort
    chose, :func:`last_resort_plan`) it steers on that plan's offset half a second ahead
    instead, so the car follows the lateral path that was checked.
    """
    if plan is not None:
        s_now = float(perception.road.reference.to_frenet(x[:2])[0])
        d_plan = float(np.interp(s_now + 0.5 * max(float(x[2]), 0.0), plan.s, plan.d))
        delta = lane_steer(setup, perception, x, heading_bias, d_plan, snap=False)
    else:
        delta = lane_steer(setup, perception, x, heading_bias, lane_d)
    a = setup.u_low[0] if accel is None else accel
    return np.clip(np.array([a, delta]), setup.u_low, setup.u_high)
