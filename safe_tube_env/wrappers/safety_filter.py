"""The safety filter: prediction → Frenet plan → IRIS → GP bound W → tube MPC → safe action.

This is the pure core (no gymnasium) behind :class:`~safe_tube_env.wrappers.TubeMPCShield` and
the full-stack agents. One call of :meth:`SafetyFilter.project` runs, in order (DESIGN §2):

1. the GP update with the residual of the last transition (perceived states, applied input), and
   the disturbance box ``W = mu ± c sigma`` at the current state (or a fixed oracle box);
2. the two-stage prediction of the other cars (sound reachable boxes for 0.5 s, particles after);
3. the Frenet plan (re-planned every ``replan_every`` steps), the reference of the MPC and of
   IRIS's required points;
4. IRIS: a convex obstacle-free polygon around the perceived ego position; its obstacles are the
   predicted occupancy over the MPC horizon and the off-road area;
5. the tube MPC (or the nominal MPC), whose objective is the distance of the *applied* input
   ``ubar_0 + K (x - xbar_0)`` to the policy's command (plus a small tracking term), or pure plan
   tracking when there is no policy (the full-stack agents);
6. **safety beyond the horizon** (model-predictive shielding, DESIGN §5): the candidate is
   accepted only if a backup in lane started from the nominal next state ``xbar_1`` stays
   clear of the other cars over the planning horizon, with the tube and perception margins (the
   sound reachable sets for the short term, then the long-term envelope of
   :mod:`safe_tube_env.backup_envelope`: perception error, braking leaders), stays clear of the
   envelope while it still brakes beyond the horizon, and comes to rest where no car's envelope
   reaches it before ``rest_horizon``. The backups tried are: brake at once, then keep the speed
   for each of ``cruise_times`` and brake (clearing a crossing lane before the crossing car
   arrives instead of stopping in front of it), then (``accelerating_backups``, by default on
   the steps with a policy command) accelerate for each of ``cruise_times`` and brake.
   Otherwise the filter tracks the last verified backup (which starts where the last accepted
   step was headed), re-verified as the same maneuver against the new prediction; without one
   it brakes at the actuator limit, holding its lane, unless that braking would stop in the
   predicted path and continuing the lost backup's maneuver would not (then the maneuver is
   continued, unverified).

The plan and the MPC reference start at the heading nearest the road's among those consistent
with the tube (:meth:`SafetyFilter._nominal_heading_state`; the perceived heading when the W is
unbiased and the car drives along the road), and IRIS keeps in its region the car's own
footprint points of the first MPC constraint and the front corners of the reference's last pose.

The filter reads only the :class:`~safe_tube_env.perception.Perception` and its own past
commands, never the true state.

Obstacles entirely behind the ego, moving its way and directly behind it (their footprints
overlap sideways in the ego's heading frame) are left out of the backup check: a car braking in
its lane is not at fault when its follower runs into it (the responsibility convention of RSS);
they stay in the prediction used by the planner and by IRIS. A car behind in another lane is
checked: moving into its lane in front of it is a cut-in, the ego's fault (a policy that steers
into the next lane in front of a faster car must be refused there, not braked for afterwards).
Cars alongside or ahead, and oncoming or crossing cars, are always checked.
"""

from __future__ import annotations

import itertools
import time
from dataclasses import dataclass, field, replace
from typing import Any

import numba
import numpy as np
from numpy.typing import ArrayLike, NDArray

from safe_tube_env.backup_envelope import (
    EnvelopeModel,
    PreparedObstacles,
    envelope_overlaps,
    envelope_polygons,
)
from safe_tube_env.control.mpc import (
    MPCConfig,
    MPCSolution,
    NominalMPC,
    TubeMPC,
    TubeSet,
    _tube_bounds,
    inputs_from_states,
)
from safe_tube_env.dynamics import KinematicBicycle
from safe_tube_env.geometry import HPolytope, IrisOptions, iris
from safe_tube_env.geometry.shapes import rectangle_corners
from safe_tube_env.geometry.windowed_region import time_windowed_faces
from safe_tube_env.learning import DisturbanceBound, DisturbanceGP, GPConfig, state_residual
from safe_tube_env.perception import Perception
from safe_tube_env.planning import FrenetPlanner, Plan, PlannerConfig
from safe_tube_env.planning.frenet import cartesian_to_frenet, frenet_to_cartesian
from safe_tube_env.planning.frenet_planner import (
    COLLISION,
    emergency_stop_plan,
    first_conflict_steps,
)
from safe_tube_env.planning.replan import replan_start
from safe_tube_env.prediction import (
    Occupancy,
    PredictionConfig,
    beside_in_other_lane,
    hold_in_lane,
    predict,
)

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]

__all__ = ["FilterResult", "SafetyFilter", "ShieldConfig", "Trajectory"]

_STATUSES = ("ok", "fallback", "infeasible")

_GP_DEFAULTS: dict[str, Any] = {
    # heading-frame residual [lon, lat, v, theta] per 0.05 s step: the prior box is the car's
    # specification (odometry/actuator) until 20 transitions are in the window
    "prior_halfwidth": (0.03, 0.05, 0.05, 0.006),
    "noise_var_bounds": (1e-8, 10.0),
    # the perceived residual is time-correlated (slowly drifting perception bias), so the
    # c-sigma box alone under-covers; the online conformal quantile restores the coverage
    "calibration": "conformal",
    # per output at 1 - 0.01 / 4: the four together at least 0.99 (Bonferroni), the coverage
    # the tube's premise needs of the joint residual
    "calibration_level": 0.9975,
    # one quantile per output: the heading outliers of a few hard-steering steps (actuator
    # mismatch grows with the input, which the state inputs cannot explain) would otherwise
    # widen the speed and position bounds as well, until U ⊖ K Z is empty
    "calibration_scores": "per_output",
}


LANE_YAW_RATE = 0.25
"""Default yaw-rate bound of a car on a lane relative to its lane, rad/s (the prediction's
``lane_yaw_rate`` when ``ShieldConfig.prediction`` is ``None``). The env's traffic follows its
lanes and does not change them: its largest true yaw rate, 0.28 rad/s (measured over 150 random
and 60 paper episodes), is the lane's own (18 m/s on a 60 m radius). 0.25 rad/s on top admits a
lane change with a lateral acceleration up to 0.25 v (2.5 m/s² at 10 m/s: a 4 m change in about
3 s, with a quintic profile); a sharper cut-in is outside the model, as it is for the long-term
envelope of the backup check, which holds each car in its lane."""

LANE_HEADING_ERROR = 0.06
"""Default bound of a lane-matched car's heading relative to its lane, rad (the prediction's
``lane_heading_error`` when ``ShieldConfig.prediction`` is ``None``). The env's traffic (IDM with
highway-env's lane-following steering, no lane changes) stays within 0.042 rad of its lane's
heading: the largest of 126,888 samples of every car at every step over 150 random and 60
paper-scenario episodes (the largest of a car almost at rest, 0.01 m/s; on the curve scenario
0.027 rad; ``benchmarks/traffic_heading.py``). The perceived heading is
off by up to ``sensor_accuracy[3]`` (0.1 rad at paper noise), so for a car in its lane the lane is
the sharper source: the short-term sets of a slower car in the next lane no longer turn its
corners toward the ego by the whole perception error."""

BACKUP_MODES: tuple[str, ...] = ("policy", "always", "never")
"""The choices of :attr:`ShieldConfig.accelerating_backups`: on the steps with a policy
command, on every step, on none."""


@dataclass(frozen=True)
class ShieldConfig:
    """Configuration of the safety filter.

    Parameters
    ----------
    robust : bool
        Tube MPC with the GP-learned (or oracle) W; ``False`` gives the nominal filter (Z = {0}).
    sensor_accuracy : tuple of 4 floats
        The localization/perception specification of the car, halfwidths on
        ``[p_x, p_y, v, theta]`` (m, m, m/s, rad). It sets the perception-error set N that
        tightens the position constraints, and the initial uncertainty box of the prediction. A
        real car knows this from its sensor datasheet; it is not read from the environment.
        The default is the paper's, the bound of the env's ``"paper"`` noise preset; with a
        stronger preset set it to that preset's ``perception`` bound
        (``NOISE_PRESETS[name].perception``): an under-stated heading error lets the shield
        turn a wrongly perceived heading to the road's and drive the true car off it
        (``benchmarks/sensor_model.py``: at ``"extreme"`` 5 of 150 episodes off the road with
        the default, 0 with the matched bound, at a quarter to a third of the speed).
    mpc : MPCConfig or None
        MPC parameters; ``None`` builds them from the env's actuator limits and nominal wheelbase.
    planner : PlannerConfig
        Frenet planner parameters.
    prediction : PredictionConfig or None
        Obstacle model; ``None`` uses the defaults with ``state_uncertainty = sensor_accuracy``,
        ``lane_yaw_rate =`` :data:`LANE_YAW_RATE` and ``lane_heading_error =``
        :data:`LANE_HEADING_ERROR`.
    gp : GPConfig
        Disturbance GP parameters.
    iris : IrisOptions
        IRIS options.
    oracle_W : tuple or None
        EVALUATION ONLY: a fixed bound of the one-step residual of the perceived state (the
        true bound, computed from the env's noise model), used instead of the GP, in the MPC's
        W frame. Either 4 symmetric halfwidths, or a speed-banded table: rows
        ``(v_hi, h_1, h_2, h_3, h_4)`` sorted by ``v_hi``, row ``j`` bounding the residual for
        true speeds in ``[v_hi_{j-1}, v_hi_j]`` (``v_hi_{-1} = 0``); the filter takes the
        componentwise maximum of the rows whose band meets ``[v̂ - 1, v̂ + 1]`` m/s (``v̂`` the
        perceived speed, within 0.2 m/s of the truth at paper noise; the last row beyond).
    replan_every : int
        Frenet re-planning period in control steps.
    n_required_points : int
        Number of reference points (at the MPC's 0.05 s grid, from ``t = dt``) that IRIS keeps
        inside the region.
    iris_range : float
        Half-size of the square IRIS domain around the ego, m.
    iris_windows : tuple of float
        Times, s after the perception, that split the MPC horizon into the time windows of
        IRIS's obstacles: each car is one obstacle per window (the convex hull of its predicted
        sets over that window), and a face of the region constrains only the MPC steps whose
        sampling interval overlaps the window of an obstacle it separates
        (:meth:`SafetyFilter._iris_region`). Times at or beyond the horizon are ignored; ``()``
        gives one time-invariant region (each car's hull over the whole horizon). The default
        splits at the prediction's steps (0.1 s): a faster follower in the next lane reaches the
        ego's current position only later in the horizon, and its whole-horizon hull cut the
        region behind the ego's current footprint so that the tube at step 0 did not fit
        (validation seed 2000019, ``tests/test_shield_known_failures.py``); with the split at
        0.1 s only, the hull over 0.1-0.3 s still cut the region at step 2 there. Cost: the IRIS
        step 0.88 -> 1.47 ms median, the whole step 4.0 -> 5.0 ms (450 shield steps each, same
        run; ``benchmarks/shield_timing.py`` measures it).
    backup_check : bool
        Verify a braking backup from the candidate's next state (model-predictive shielding).
    obstacle_brake : float
        Largest deceleration of the other cars in the backup check's long-term envelope, m/s²
        (RSS's ``a_max,brake``; highway-env's IDM clips its braking at 6 m/s²). See
        :mod:`safe_tube_env.backup_envelope`.
    rest_horizon : float
        A backup's rest pose must stay clear of the other cars' envelopes until this many
        seconds after the perception time (at least until the backup stops), s.
    cruise_times : tuple of float
        Keep-speed phases of the *pass, then brake* backups, s, tried in order when braking at
        once is not verified (e.g. in front of a crossing lane the car can clear before the
        crossing car arrives); each at most the planner's horizon. ``()`` gives braking-only
        backups.
    correction_penalty : float
        Weight of the shield's correction ``|u_applied - u_policy|²`` (normalized) subtracted
        from the reward by the wrapper (0: off).
    plan_rescue : bool
        When the policy's candidate is refused and the committed backup no longer verifies,
        try the candidate that tracks the Frenet plan (and its own backup) before the last
        resort of maximum braking in lane. The full-stack agents (no policy command) are
        unaffected: their candidate already tracks the plan.
    accelerating_backups : {"policy", "always", "never"}
        When the *accelerate through, then brake* backups are tried (after the keep-speed
        ones): accelerate at 90 % of the MPC's tightened ``a_max`` for each of ``cruise_times``
        (up to the planner's ``v_max``), then brake. A policy that accelerates across a crossing
        lane is refused when only keeping its speed is checked: the car then stops in front of
        the crossing although it could clear it. ``"policy"`` (default) tries them on the
        steps that have a policy command (the shield wrapper); ``"always"`` also for the
        full-stack agents, whose candidates track the Frenet plan; ``"never"`` keeps the
        keep-speed backups only. They commit the car to more passes; a committed pass whose
        re-verification fails (a new, noisy perception of the crossing car) is continued by
        the last resort (:meth:`SafetyFilter._continue_pass`). The measurements behind the
        default are in ``docs/engineering_log.md``.
    untrackable_continuation : bool
        When the committed backup still verifies but the MPC cannot track it, try continuing
        its maneuver (:meth:`SafetyFilter._continue_pass`, as when no backup verifies) before
        braking at the limit; and drive a continuation the MPC cannot track with the
        maneuver's acceleration and the last resort's lane-holding steering (unverified, like
        the braking it replaces). Braking at the limit commits the braking and gives up a
        pass that is clearing a crossing, and can stop the car in the crossing car's path
        (``tests/test_shield_training_collisions.py`` replays two such episodes). Default on.
    recursive_feasibility : bool
        Tube MPC only (``robust``). On the steps without a policy command (the full-stack
        agents), the main candidate's MPC ends its nominal on the reference
        (``xbar_N = x_ref_N``, the terminal set), and an accepted solve is remembered with its
        reference, tube and region. When the next step's QP is infeasible, the filter solves
        the *continuation*: the previous reference shifted by one step and extended by one
        lane-holding, non-accelerating model step, the previous tube, the previous region's
        faces for the steps they covered and this step's region for the new last step. The
        previous solution, shifted, is feasible for it whenever the perceived state stayed in
        ``xbar_1 ⊕ Z`` and the extended end is admissible (the argument and its assumptions:
        ``docs/tube_mpc.md``). Off, each step's QP is built from scratch and a lost
        feasibility falls back to the shifted plan and then to braking.
    plan_consistency : bool
        When no new Frenet candidate is feasible, keep the previous plan if the part of it
        still ahead is clear of the new prediction (:meth:`SafetyFilter._previous_plan_clear`);
        off, the planner's emergency plan replaces it.
    plan_keep_min : float
        Shortest remainder of the previous plan that may be kept, s (default 2.0).
    plan_tube_margins : bool
        The planner checks its candidates with the footprint the tube MPC will constrain:
        grown by the tube's position extent and the sweep over the footprint constraint's
        heading range (:meth:`SafetyFilter._plan_footprint`); off, grown by the perception
        error only.
    least_bad_continuation : bool
        When braking at the limit and continuing the lost backup's maneuver both meet the
        predicted occupancy (:meth:`SafetyFilter._continue_pass`), continue if that is the
        less bad of the two: no car's occupancy is met earlier than braking meets it, and one's
        later or not at all (:func:`~safe_tube_env.planning.frenet_planner.first_conflict_steps`).
        Off, the car brakes at the limit whenever continuing meets the occupancy, also where
        braking stops it in a crossing car's path and the pass would not meet that car
        (``tests/test_shield_known_failures.py`` replays such an episode). Default on.
    hold_beside_in_lane : bool
        Hold the cars beside the ego in another lane (same way, footprints at least 1 m apart
        sideways) in their lanes for the planner (their long-term particles from the first
        step, :func:`~safe_tube_env.prediction.hold_in_lane`) and for the backup check (the
        envelope from the first step, :meth:`SafetyFilter._backup_occupancy`); IRIS and the
        MPC keep their sound short-term sets. Off, their sound sets, which cross the lane
        marking within 0.5 s, left no moving plan and no verified backup while a car passed
        in the next lane (``docs/maneuvers.md``).
    plan_continuity : bool
        Continue the previous Frenet plan while the car follows it
        (:func:`~safe_tube_env.planning.replan.replan_start`: within 1.5 m, 0.5 m and 1 m/s),
        and start the nominal at that plan's heading (:meth:`SafetyFilter._nominal_heading_state`)
        when it moves at 2 m/s or more; a fresh plan starts at zero acceleration. Off, every
        plan starts from the perceived state at the road's heading and the commanded
        acceleration: each cycle restarted the lateral quintic from zero lateral speed, and
        no lane change got under way (``docs/maneuvers.md``).
    lane_change_backups : bool
        Also try the backups that brake along the current plan's lane change, toward its target
        offset, for a candidate that tracks the plan (:meth:`SafetyFilter._adopt_backup`; not
        for a policy's command, which need not follow the plan). Off, every backup brakes
        toward the nearest lane centre (or holds its offset below 10 m of stopping distance).
    nonnegative_speed : bool
        Clamp the perceived speed at 0 (the plant never reverses). Off, a perceived -0.19 m/s
        at a standstill left the nominal MPC without a feasible input (``tests/test_stall.py``).
    """

    robust: bool = True
    sensor_accuracy: tuple[float, float, float, float] = (0.2, 0.2, 0.2, 0.1)
    mpc: MPCConfig | None = None
    planner: PlannerConfig = field(default_factory=PlannerConfig)
    prediction: PredictionConfig | None = None
    gp: GPConfig = field(default_factory=lambda: GPConfig(**_GP_DEFAULTS))
    iris: IrisOptions = field(default_factory=IrisOptions)
    oracle_W: tuple[float, ...] | tuple[tuple[float, ...], ...] | None = None
    replan_every: int = 2
    n_required_points: int = 3
    iris_range: float = 50.0
    iris_windows: tuple[float, ...] = (0.1, 0.2)
    backup_check: bool = True
    obstacle_brake: float = 6.0
    rest_horizon: float = 10.0
    cruise_times: tuple[float, ...] = (1.0, 2.0, 3.0)
    correction_penalty: float = 0.0
    plan_rescue: bool = True
    accelerating_backups: str = "policy"
    untrackable_continuation: bool = True
    least_bad_continuation: bool = True
    recursive_feasibility: bool = True
    plan_consistency: bool = True
    plan_keep_min: float = 2.0
    plan_tube_margins: bool = True
    hold_beside_in_lane: bool = True
    plan_continuity: bool = True
    lane_change_backups: bool = True
    nonnegative_speed: bool = True

    def __post_init__(self) -> None:
        acc = np.asarray(self.sensor_accuracy, dtype=float)
        if acc.shape != (4,) or not np.all(np.isfinite(acc)) or np.any(acc < 0):
            raise ValueError(
                f"sensor_accuracy must be 4 finite halfwidths >= 0, got {self.sensor_accuracy!r}"
            )
        if self.oracle_W is not None:
            w = np.asarray(self.oracle_W, dtype=float)
            table = w.ndim == 2 and w.shape[1] == 5 and w.shape[0] >= 1
            if not (w.shape == (4,) or table) or not np.all(np.isfinite(w)) or np.any(w < 0):
                raise ValueError(
                    "oracle_W must be 4 finite halfwidths >= 0 or rows (v_hi, h1, h2, h3, h4), "
                    f"got {self.oracle_W!r}"
                )
            if table and np.any(np.diff(w[:, 0]) <= 0):
                raise ValueError("oracle_W table rows must be sorted by strictly increasing v_hi")
        if int(self.replan_every) != self.replan_every or self.replan_every < 1:
            raise ValueError(f"replan_every must be a positive integer, got {self.replan_every!r}")
        if self.n_required_points < 0:
            raise ValueError(f"n_required_points must be >= 0, got {self.n_required_points!r}")
        if not np.isfinite(self.iris_range) or self.iris_range <= 0:
            raise ValueError(f"iris_range must be positive, got {self.iris_range!r}")
        windows = tuple(float(t) for t in self.iris_windows)
        if not all(np.isfinite(t) and t > 0.0 for t in windows) or any(
            b <= a for a, b in itertools.pairwise(windows)
        ):
            raise ValueError(
                f"iris_windows must be strictly increasing times > 0 s, got {self.iris_windows!r}"
            )
        object.__setattr__(self, "iris_windows", windows)
        if not np.isfinite(self.obstacle_brake) or self.obstacle_brake <= 0:
            raise ValueError(
                "obstacle_brake must be a positive deceleration (m/s²), "
                f"got {self.obstacle_brake!r}"
            )
        if not np.isfinite(self.rest_horizon) or self.rest_horizon < 0:
            raise ValueError(
                f"rest_horizon must be a finite time >= 0 s, got {self.rest_horizon!r}"
            )
        horizon = max(self.planner.terminal_times)
        cruise = tuple(float(c) for c in self.cruise_times)
        if not all(np.isfinite(c) and 0.0 < c <= horizon + 1e-9 for c in cruise):
            raise ValueError(
                f"cruise_times must be durations in (0, {horizon}] s (the planner's horizon), "
                f"got {self.cruise_times!r}"
            )
        object.__setattr__(self, "cruise_times", cruise)
        if not np.isfinite(self.correction_penalty) or self.correction_penalty < 0:
            raise ValueError(f"correction_penalty must be >= 0, got {self.correction_penalty!r}")
        if self.accelerating_backups not in BACKUP_MODES:
            raise ValueError(
                f"accelerating_backups must be one of {BACKUP_MODES}, "
                f"got {self.accelerating_backups!r}"
            )


@dataclass(frozen=True)
class Trajectory:
    """A state trajectory on a uniform time grid, with absolute start time.

    Parameters
    ----------
    t0 : float
        Absolute time of the first sample, s.
    dt : float
        Sample spacing, s.
    states : ndarray, shape (n, 4)
        ``[p_x, p_y, v, theta]`` samples (heading unwrapped along the trajectory).
    """

    t0: float
    dt: float
    states: FloatArray

    def sample(self, t: ArrayLike) -> FloatArray:
        """States at absolute times ``t`` (linear interpolation, held at both ends), (..., 4)."""
        tau = (np.asarray(t, dtype=float) - self.t0) / self.dt
        grid = np.arange(len(self.states), dtype=float)
        return np.stack([np.interp(tau, grid, self.states[:, j]) for j in range(4)], axis=-1)

    @property
    def t_end(self) -> float:
        """Absolute time of the last sample, s."""
        return self.t0 + self.dt * (len(self.states) - 1)


@dataclass(frozen=True)
class FreeRegion:
    """The MPC's free region: the IRIS polygon, with the MPC steps each face constrains.

    Attributes
    ----------
    polytope : HPolytope
        The IRIS region ``{p : A p <= b}`` (``f`` faces), m; it is clear of every obstacle
        over the whole horizon.
    face_steps : ndarray of bool, shape (N + 1, f)
        Face ``j`` constrains MPC step ``k`` where ``face_steps[k, j]``: step ``k``'s region,
        the intersection of its active faces, is clear of the obstacles over the step's
        sampling interval ``[t_k - dt, t_k + dt]`` (see :meth:`SafetyFilter._iris_region`).
    """

    polytope: HPolytope
    face_steps: BoolArray


@dataclass(frozen=True)
class Continuation:
    """An accepted plan-tracking solve, kept so the next step can continue it.

    Attributes
    ----------
    time : float
        Perception time of the solve, s.
    x_ref : ndarray, shape (N + 1, 4)
        Its reference (the nominal ends on ``x_ref[N]``).
    u_ref : ndarray, shape (N, 2)
        Its reference inputs (the linearization points).
    solution : MPCSolution
        The solve (its ``tube`` and nominal ``xbar``).
    region : FreeRegion
        The region it was solved in.
    """

    time: float
    x_ref: FloatArray
    u_ref: FloatArray
    solution: MPCSolution
    region: FreeRegion


@dataclass(frozen=True)
class Certificate:
    """What one filter step certified (DESIGN §4), as one object.

    One object rather than separate arrays so that vectorized envs can batch ``info["shield"]``:
    the IRIS region's face count and the tube's generator count change from step to step, and
    Gymnasium's vector envs assume a fixed shape for every array in ``info`` (an object is kept
    per env instead).

    Attributes
    ----------
    iris_A, iris_b : ndarray, shape (f, 2) and (f,)
        The IRIS region ``{p : A p <= b}``, m.
    iris_face_steps : ndarray of bool, shape (N + 1, f), or None
        The MPC steps each face constrains (:class:`FreeRegion`); ``None``: every step.
    Z_center, Z_generators : ndarray, shape (4,) and (4, g), or None
        The tube cross-section ``Z`` (zonotope, in the MPC's error coordinates; ``None`` without
        an MPC solution).
    xbar : ndarray, shape (N + 1, 4), or None
        The nominal plan.
    ubar : ndarray, shape (N, 2), or None
        The nominal inputs.
    W_lo, W_hi : ndarray, shape (4,), or None
        The disturbance box used (``None`` for the nominal filter).
    """

    iris_A: FloatArray
    iris_b: FloatArray
    iris_face_steps: BoolArray | None = None
    Z_center: FloatArray | None = None
    Z_generators: FloatArray | None = None
    xbar: FloatArray | None = None
    ubar: FloatArray | None = None
    W_lo: FloatArray | None = None
    W_hi: FloatArray | None = None


@dataclass
class FilterResult:
    """What one filter step decided.

    Attributes
    ----------
    u : ndarray, shape (2,)
        Physical command ``[a, delta]`` to apply (finite, inside the actuator limits).
    u_policy : ndarray, shape (2,) or None
        The policy's physical command (``None`` in plan-tracking mode or for an invalid action).
    status : {"ok", "fallback", "infeasible"}
        ``ok``: the candidate (policy or plan tracking) was verified and applied;
        ``fallback``: the candidate was refused and the verified backup is tracked (or the MPC
        fell back to its shifted plan); ``infeasible``: no verified option was left and the
        emergency braking action is applied.
    reason : str
        Why the step is not ``ok`` (empty when it is).
    invalid_action : bool
        The policy's action was NaN, infinite or out of range and was replaced.
    timings : dict
        Seconds per component: ``gp``, ``prediction``, ``planning``, ``iris``, ``z``,
        ``qp_assembly``, ``qp_solve``, ``backup``, ``total``.
    mpc : MPCSolution or None
    plan : Plan or None
        The current Frenet plan.
    backup : Trajectory or None
        The committed (verified) backup after this step.
    iris_A, iris_b : ndarray
        The IRIS region ``{p : A p <= b}`` (H-rep), m.
    iris_face_steps : ndarray of bool, shape (N + 1, f), or None
        The MPC steps each face constrains (:class:`FreeRegion`; ``None`` when no region was
        built).
    occupancy : Occupancy or None
    W : DisturbanceBound or None
        Disturbance box used (in the MPC's ``W_frame``, by default the reference heading frame
        ``[lon, lat, v, theta]``).
    x_ref : ndarray, shape (N + 1, 4) or None
        The reference the applied MPC solution tracked (its ``x_ref[0, 3]`` is the frame of W).
    """

    u: FloatArray
    u_policy: FloatArray | None
    status: str
    reason: str = ""
    invalid_action: bool = False
    timings: dict[str, float] = field(default_factory=dict)
    mpc: MPCSolution | None = None
    plan: Plan | None = None
    backup: Trajectory | None = None
    iris_A: FloatArray = field(default_factory=lambda: np.zeros((0, 2)))
    iris_b: FloatArray = field(default_factory=lambda: np.zeros(0))
    iris_face_steps: BoolArray | None = None
    occupancy: Occupancy | None = None
    W: DisturbanceBound | None = None
    x_ref: FloatArray | None = None

    def certificate(self) -> Certificate:
        """The step's certificate: IRIS region, tube cross-section, nominal plan and W."""
        cert: dict[str, Any] = {
            "iris_A": self.iris_A,
            "iris_b": self.iris_b,
            "iris_face_steps": self.iris_face_steps,
        }
        if self.mpc is not None:
            cert["Z_center"] = self.mpc.Z.center
            cert["Z_generators"] = self.mpc.Z.generators
            cert["xbar"] = self.mpc.xbar
            cert["ubar"] = self.mpc.ubar
        if self.W is not None:
            cert["W_lo"] = self.W.lo
            cert["W_hi"] = self.W.hi
        return Certificate(**cert)


@numba.njit(cache=True, nogil=True)
def _resample_reference(
    traj_t: FloatArray, traj_x: FloatArray, theta0: float, dt: float, N: int, turn_rate: float
) -> FloatArray:
    """Body of :meth:`SafetyFilter._reference`: ``(N + 1, 4)`` samples at ``0, dt, .., N dt``.

    Positions and speed are interpolated linearly (held at both ends); the heading is
    unwrapped along the trajectory, shifted by a multiple of 2 pi to start near ``theta0``,
    interpolated, and then rate-limited to ``max(v_k, 0) dt turn_rate`` per step from
    ``theta0`` (``turn_rate = tan(0.8 delta_max) / L``, 1/m).
    """
    n = traj_t.shape[0]
    th = np.empty(n)
    th[0] = traj_x[0, 3]
    for i in range(1, n):  # np.unwrap
        d = traj_x[i, 3] - traj_x[i - 1, 3]
        dm = (d + np.pi) % (2.0 * np.pi) - np.pi
        if dm == -np.pi and d > 0.0:
            dm = np.pi
        th[i] = th[i - 1] + (dm if abs(d) >= np.pi else d)
    shift = 2.0 * np.pi * np.round((theta0 - th[0]) / (2.0 * np.pi))
    out = np.empty((N + 1, 4))
    tk = dt * np.arange(N + 1)
    for j in range(3):
        out[:, j] = np.interp(tk, traj_t, traj_x[:, j])
    target = np.interp(tk, traj_t, th) + shift
    out[0, 3] = theta0
    for k in range(1, N + 1):
        lim = max(out[k - 1, 2], 0.0) * dt * turn_rate
        out[k, 3] = out[k - 1, 3] + min(max(target[k] - out[k - 1, 3], -lim), lim)
    return out


class SafetyFilter:
    """Projects a command into the robust safe set of the tube MPC (module docstring).

    Parameters
    ----------
    config : ShieldConfig
    dt : float
        Control period, s.
    wheelbase : float
        The controllers' nominal wheelbase, m.
    u_low, u_high : array_like, shape (2,)
        Actuator limits ``[a_min, -delta_max]``, ``[a_max, delta_max]`` (physical).
    """

    def __init__(
        self,
        config: ShieldConfig,
        dt: float,
        wheelbase: float,
        u_low: ArrayLike,
        u_high: ArrayLike,
    ) -> None:
        self.config = config
        self.dt = float(dt)
        self.model = KinematicBicycle(wheelbase)
        self.u_low = np.asarray(u_low, dtype=float)
        self.u_high = np.asarray(u_high, dtype=float)
        if config.mpc is None:
            mpc_cfg = MPCConfig(
                dt=self.dt,
                wheelbase=float(wheelbase),
                a_min=float(self.u_low[0]),
                a_max=float(self.u_high[0]),
                delta_max=float(self.u_high[1]),
                perception_error=(config.sensor_accuracy[0], config.sensor_accuracy[1]),
                perception_heading_error=float(config.sensor_accuracy[3]),
                W_frame="heading",
                w_quantum_ratio=1.25,
                speed_quantum=1.0,
                v_floor=8.0,
                nominal_heading_error=0.05,
                lookahead_time=0.5,
            )
        else:
            mpc_cfg = config.mpc
        self.mpc_config = mpc_cfg
        self.prediction_config = (
            config.prediction
            if config.prediction is not None
            else PredictionConfig(
                state_uncertainty=config.sensor_accuracy,
                lane_yaw_rate=LANE_YAW_RATE,
                lane_heading_error=LANE_HEADING_ERROR,
            )
        )
        # plans the car can follow: the planner's acceleration limits clamped to 90 % of the
        # actuator box (the planner's defaults allow -8..4 m/s²)
        cp = config.planner
        self.planner_config = replace(
            cp,
            a_min=max(cp.a_min, 0.9 * float(self.u_low[0])),
            a_max=min(cp.a_max, 0.9 * float(self.u_high[0])),
        )
        acc = config.sensor_accuracy
        self._envelope = EnvelopeModel(
            position_accuracy=max(acc[0], acc[1]),
            speed_accuracy=acc[2],
            heading_accuracy=acc[3],
            brake=config.obstacle_brake,
            pieces=self.prediction_config.splits,
        )
        self._mpc: TubeMPC | NominalMPC | None = None
        self._planner: FrenetPlanner | None = None
        self._gp: DisturbanceGP | None = None
        self.reset()

    # ------------------------------------------------------------------ state
    def reset(self) -> None:
        """Forget the episode: GP window, warm starts, plans and the committed backup."""
        self._prev_x: FloatArray | None = None
        self._prev_u: FloatArray | None = None
        self._prev_theta_ref = 0.0
        self._plan: Plan | None = None
        self._plan_time = -np.inf
        self._backup: Trajectory | None = None
        self._backup_brake_time = -np.inf  # absolute time the committed backup starts braking
        self._step = 0
        self._heading_bias = 0.0  # heading centre of Z this step (see _braking_input), rad
        # lateral offset where the last verified backup ends (the lane the last resort brakes in)
        self._safe_lane_d: float | None = None
        self._a_brake = 0.9 * float(self.u_low[0])
        self._a_pass = 0.9 * float(self.u_high[0])  # accelerating backups (see _update_brake)
        self._accel_backups = False  # whether this step tries the accelerating backups
        self._backup_cruise_accel = 0.0  # acceleration of the committed backup's first phase
        # deceleration the committed backup was planned with (None: the last resort's braking)
        self._backup_a_brake: float | None = None
        # lateral move of the committed backup: (target offset d, arc length s where it ends),
        # m; None: braking toward the nearest lane centre (see _adopt_backup)
        self._backup_lateral: tuple[float, float] | None = None
        self._last_x_ref: FloatArray | None = None
        self._now = 0.0  # perception time of the step being filtered, s
        self._cont: Continuation | None = None  # the last accepted plan-tracking solve
        self._solved: dict[int, Continuation] = {}  # this step's terminal-constrained solves
        self._continued = 0  # steps solved by the continuation in this episode
        self._offroad_cache: tuple[Any, FloatArray, list[FloatArray], float] | None = None
        self._backup_obstacles: PreparedObstacles = PreparedObstacles.from_obstacles([])
        if self._mpc is not None:
            self._mpc.reset()
        if self._gp is not None:
            self._gp.reset()

    def _lazy(self) -> tuple[TubeMPC | NominalMPC, FrenetPlanner, DisturbanceGP]:
        """Solver state is built on first use, in the process that uses it."""
        if self._mpc is None:
            cls = TubeMPC if self.config.robust else NominalMPC
            self._mpc = cls(self.mpc_config)
        if self._planner is None:
            self._planner = FrenetPlanner(self.planner_config)
        if self._gp is None:
            self._gp = DisturbanceGP(self.config.gp)
        return self._mpc, self._planner, self._gp

    def __getstate__(self) -> dict[str, Any]:
        state = self.__dict__.copy()
        state["_mpc"] = None  # solver objects are rebuilt lazily in the receiving process
        state["_planner"] = None
        return state

    @property
    def gp(self) -> DisturbanceGP:
        """The disturbance GP (built on first use)."""
        return self._lazy()[2]

    # --------------------------------------------------------------- helpers
    def _disturbance(self, x: FloatArray, gp: DisturbanceGP) -> DisturbanceBound:
        if self.config.oracle_W is not None:
            h = np.asarray(self.config.oracle_W, dtype=float)
            if h.ndim == 2:
                v_hi = h[:, 0]
                v_lo = np.concatenate(([0.0], v_hi[:-1]))
                v = float(x[2])
                meet = (v_lo <= v + 1.0) & (v_hi >= v - 1.0)
                meet[-1] |= v - 1.0 > v_hi[-1]
                h = h[meet, 1:].max(axis=0)
            return DisturbanceBound(-h, h)
        return gp.bound(x)

    def _to_w_frame(self, r: FloatArray) -> FloatArray:
        """Express a residual in the MPC's W frame (heading frame of the last reference)."""
        if self.mpc_config.W_frame == "global":
            return r
        c, s = np.cos(self._prev_theta_ref), np.sin(self._prev_theta_ref)
        return np.array([c * r[0] + s * r[1], -s * r[0] + c * r[1], r[2], r[3]])

    def _frenet(self, perception: Perception, x: FloatArray, a: float = 0.0) -> Any:
        return cartesian_to_frenet(
            perception.road.reference, x[0], x[1], x[3], max(float(x[2]), 0.0), a, 0.0
        )

    def _reference(self, traj_t: FloatArray, traj_x: FloatArray, x: FloatArray) -> FloatArray:
        """Resample a trajectory (relative times ``traj_t``) at the MPC grid 0, dt, ..., N dt.

        The reference heading is made kinematically reachable: it starts at the heading
        ``x[3]`` (the nominal heading estimate, :meth:`_nominal_heading_state`) and turns toward
        the trajectory's heading by at most the yaw step the bicycle can make,
        ``v_k dt tan(0.8 delta_max) / L``. At speed this changes nothing; near standstill a
        Frenet plan's heading (``atan(d_dot / s_dot)``) is not a motion the car can follow.
        """
        N = self.mpc_config.horizon
        return _resample_reference(
            np.ascontiguousarray(traj_t, dtype=np.float64),
            np.ascontiguousarray(traj_x, dtype=np.float64),
            float(x[3]),
            self.dt,
            N,
            np.tan(0.8 * float(self.u_high[1])) / self.model.wheelbase,
        )

    def _tube(
        self, mpc: TubeMPC | NominalMPC, v_ref: float, theta_ref: float, W: DisturbanceBound
    ) -> TubeSet | None:
        """The (cached) tube the MPC uses for this reference and W; ``None`` if there is none.

        The nominal filter gets its zero tube (``W`` is not used).
        """
        try:
            return mpc.tube(v_ref, theta_ref, W if self.config.robust else None)
        except ValueError:
            return None

    def _nominal_heading_state(
        self,
        perception: Perception,
        x: FloatArray,
        mpc: TubeMPC | NominalMPC,
        W: DisturbanceBound,
        heading: float | None = None,
    ) -> tuple[FloatArray, float]:
        """The perceived state with its heading moved toward the road's, inside the tube.

        ``heading`` (rad) replaces the road's heading as the target: the heading of the Frenet
        plan the car is following, at the current time (:meth:`project`). Mid-lane-change that
        heading is the road's plus ``atan(d_dot / s_dot)``; moving the nominal start to the
        road's heading there told the MPC that the car drives parallel to the road, and its
        feedback ``K (x - xbar)`` steered the true heading back to the road's at every step:
        the lane change never got under way.

        The robust MPC needs ``x - xbar_0 in Z`` and ``|theta_bar_0 - theta_ref_0| <= h``, so
        any start heading ``theta_ref_0`` of the reference with ``theta_ref_0 - theta_hat`` in
        ``[-(c + g) - h, -(c - g) + h]`` (``c ± g`` the heading range of ``Z``) is consistent
        with the tube, and the plan and the reference start at the one nearest the road's
        heading ``theta_road(s)`` (5 mrad inside the interval). Why not simply the perceived
        heading:

        * the footprint constraint sweeps ``theta_ref ± (h + g + N_theta)``; a car standing
          near its lane's outer marking with its nose toward the lane centre (say 0.08 rad)
          swung its rear corners off the road at the far end of that range, every QP was
          infeasible and, unable to move sideways at a standstill, it stood there for good;
        * a perception heading bias makes the residual one-signed sideways, the learned ``W``
          biased and ``Z`` off-centre in heading; when ``|c| > g + h`` the interval misses the
          perceived heading itself and the QP was infeasible from its first step.

        The perceived state is returned unchanged when the road's heading is the nearest; the
        nominal filter uses ``x`` itself.

        Returns
        -------
        x_nom : ndarray, shape (4,)
            ``x`` with the shifted heading.
        heading_bias : float
            The heading centre ``c`` of this step's tube ``Z``, rad (0 for the nominal filter
            or without a tube); :meth:`_braking_input` steers on ``theta_hat - c``.
        """
        if not self.config.robust or self.mpc_config.nominal_heading_error is None:
            return x, 0.0
        ts = self._tube(mpc, max(float(x[2]), 0.0), float(x[3]), W)
        if ts is None:  # no tube for this W: the MPC falls back anyway
            return x, 0.0
        c = float(ts.Z_local.center[3])
        G = ts.Z_local.generators
        g = float(np.abs(G[3]).sum()) if G.shape[1] else 0.0
        h = float(self.mpc_config.nominal_heading_error)
        lo, hi = -(c + g) - h, -(c - g) + h
        if hi < lo:
            return x, c
        ref = perception.road.reference
        if heading is None:
            s, _ = ref.to_frenet(x[:2])
            th_road = float(ref.evaluate(float(s))[2])
        else:
            th_road = float(heading)
        to_road = float(np.angle(np.exp(1j * (th_road - float(x[3])))))
        eps = min(0.005, 0.5 * (hi - lo))
        shift = min(max(to_road, lo + eps), hi - eps)
        if shift == to_road and abs(to_road) < 1e-12:
            return x, c
        out = x.copy()
        out[3] += shift
        return out, c

    def _plan_footprint(
        self,
        perception: Perception,
        mpc: TubeMPC | NominalMPC,
        x: FloatArray,
        W: DisturbanceBound,
        margin: float,
    ) -> tuple[float, float]:
        """Length and width of the footprint the planner checks, m.

        The footprint grown by ``margin`` on each side (the perception error and, without a
        solution yet, nothing of the tube) and, with :attr:`ShieldConfig.plan_tube_margins`,
        by what the tube MPC's footprint constraint will add: the tube's position extent and
        the sweep of the car's rectangle over the constraint's heading range
        ``theta_ref ± spread`` (:func:`~safe_tube_env.control.mpc.tighten_constraints`),
        ``L/2 sin(spread) + W/2 (cos(spread) - 1)`` sideways and
        ``W/2 sin(spread) + L/2 (cos(spread) - 1)`` lengthwise. A plan checked with a smaller
        footprint than the MPC's can pass a car closer than the MPC can certify: the QP then
        becomes infeasible half way through the maneuver.
        """
        length = perception.ego_length + 2.0 * margin
        width = perception.ego_width + 2.0 * margin
        if not self.config.plan_tube_margins:
            return length, width
        ts = self._tube(mpc, max(float(x[2]), 0.0), float(x[3]), W)
        if ts is None:
            return length, width
        _, _, spread_lo, spread_hi = _tube_bounds(
            ts.Z_local.center, ts.Z_local.generators, self.mpc_config
        )
        phi = min(max(spread_lo, spread_hi), 0.5 * np.pi)
        half_l, half_w = 0.5 * perception.ego_length, 0.5 * perception.ego_width
        lat = half_l * np.sin(phi) + half_w * (np.cos(phi) - 1.0)
        lon = half_w * np.sin(phi) + half_l * (np.cos(phi) - 1.0)
        lo, hi = ts.Z_local.box_hull()
        z_lon = float(max(abs(lo[0]), abs(hi[0])))
        z_lat = float(max(abs(lo[1]), abs(hi[1])))
        return length + 2.0 * (max(lon, 0.0) + z_lon), width + 2.0 * (max(lat, 0.0) + z_lat)

    def _previous_plan_clear(
        self, perception: Perception, occ: Occupancy, length: float, width: float
    ) -> bool:
        """Whether the previous plan, still ahead of the car, is clear of this step's prediction.

        When no new candidate is feasible, the rest of the previous plan is a candidate too
        (temporal consistency of the planner): it was collision-free against the previous
        prediction, and it is kept only if it is collision-free against this one (the
        planner's own collision test, every obstacle, over the part that remains) and at
        least ``plan_keep_min`` s of it remain. Sampled candidates from the new start, with
        their fixed terminal times, can all miss the maneuver that the previous plan is
        already half way through (a lane change past a slower car, whose lateral motion no
        longer fits into a new 3-4 s quintic before the gap closes).
        """
        prev = self._plan
        if not self.config.plan_consistency or prev is None or not prev.feasible:
            return False
        dt_p = self.planner_config.dt
        m = round((perception.time - self._plan_time) / dt_p)
        n = prev.t.shape[0]
        if m < 1 or (n - 1 - m) * dt_p < self.config.plan_keep_min - 1e-9:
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
            rest, occ, ego_length=length, ego_width=width, config=self.planner_config
        )
        return bool(np.all(first >= rest.t.shape[0]))

    def _margin(self, sol: MPCSolution | None) -> float:
        """Radius added to the ego footprint in the backup check: tube position extent + N."""
        r = float(np.hypot(*self.config.sensor_accuracy[:2]))
        if sol is not None and self.config.robust:
            lo, hi = sol.Z.box_hull()
            r += float(np.max(np.maximum(np.abs(lo[:2]), np.abs(hi[:2]))))
        return r

    def _backup_occupancy(self, perception: Perception, occ: Occupancy) -> Occupancy:
        """Occupancy for the backup check: followers directly behind dropped, shifted, enveloped.

        The backup starts at ``xbar_1`` (``t = dt``); its sample ``j`` at ``dt + j dt_p`` lies in
        the occupancy interval ``[j dt_p, (j + 1) dt_p]`` when ``dt <= dt_p``, i.e. in step
        ``j + 1`` (index ``j``), while the planner checks its sample ``k`` against index
        ``k - 1``; the steps are therefore shifted by one. The short-term steps keep the sound
        reachable sets of the prediction; the long-term steps hold the envelope of
        :mod:`safe_tube_env.backup_envelope` (perception error, braking leaders) instead of the
        nominal particles. The kept obstacles are remembered for the rest check.

        A car moving the ego's way in another lane beside it (a lateral gap of at least 1 m
        between the footprints, in the ego's heading frame) gets the envelope in the short term
        as well, which holds it in its lane: the sound set lets it swerve across the lane
        marking within 0.5 s, which no backup of a car in its own lane can avoid (a car
        passing in the next lane at 22 m/s made the braking of a standing ego unverifiable,
        and the ego stood still on an empty lane; an ego passing the slower car in the curve
        braked alongside it). Keeping to its lane is the other car's duty (RSS's lateral
        responsibility); moving into its lane is the ego's, and a backup that enters its lane
        meets the envelope there. The planner and IRIS keep the sound sets.
        """
        x = perception.ego
        prep = PreparedObstacles.from_obstacles(perception.obstacles)
        rel = prep.xy - x[:2]
        fwd = np.cos(x[3]) * rel[:, 0] + np.sin(x[3]) * rel[:, 1]
        same_way = np.cos(prep.heading - x[3]) > np.cos(np.pi / 4)
        behind = fwd < -(0.5 * perception.ego_length + prep.half_l)
        lat = -np.sin(x[3]) * rel[:, 0] + np.cos(x[3]) * rel[:, 1]
        in_line = np.abs(lat) < 0.5 * perception.ego_width + prep.half_w
        keep = ~(behind & same_way & in_line)
        beside = same_way & (np.abs(lat) >= 0.5 * perception.ego_width + prep.half_w + 1.0)
        beside &= self.config.hold_beside_in_lane
        dist = np.hypot(rel[:, 0], rel[:, 1])
        self._backup_obstacles = prep.subset(
            np.flatnonzero(keep & self._can_reach(perception, prep, dist, self._rest_window(x)))
        )
        # the time-based check needs only the cars that can come near over the horizon
        occ_rows = np.flatnonzero(
            keep & self._can_reach(perception, prep, dist, occ.dt * (occ.n_steps + 1))
        )
        occ_keep = [int(i) for i in occ_rows]
        prep = prep.subset(occ_rows)
        K = occ.n_steps
        m = self._envelope.pieces
        poly = np.empty((K, len(occ_keep) * m, 4, 2))
        n_short = max(0, occ.short_term_steps - 1)
        if len(occ_keep) and n_short > 0:
            sub = occ.select(list(occ_keep))
            poly[:n_short] = sub.polygons[1 : n_short + 1]
            lane_held = np.flatnonzero(beside[occ_rows])
            if len(lane_held):
                k = np.arange(n_short)
                env_short = envelope_polygons(
                    prep, (k + 1) * occ.dt, (k + 2) * occ.dt, self._envelope
                )
                cols = (lane_held[:, None] * m + np.arange(m)[None, :]).reshape(-1)
                poly[:n_short, cols] = env_short[:, cols]
        if len(occ_keep) and K > n_short:
            k = np.arange(n_short, K)
            # shifted index k covers [(k + 1) dt_p, (k + 2) dt_p] after the perception time
            poly[n_short:] = envelope_polygons(
                prep, (k + 1) * occ.dt, (k + 2) * occ.dt, self._envelope
            )
        return Occupancy(
            polygons=poly,
            times=occ.times,
            dt=occ.dt,
            short_term_steps=n_short,
            owner=np.repeat(np.arange(len(occ_keep), dtype=np.int64), m),
        )

    def _rest_window(self, x: FloatArray) -> float:
        """Latest time the rest check looks at, s: ``rest_horizon`` or when a backup stops."""
        v = max(float(x[2]), 0.0) + 1.0
        a_c = self._reach_accel()
        if a_c > 0.0:
            v += a_c * max(self.config.cruise_times, default=0.0)
        return max(
            self.config.rest_horizon,
            self.dt + self.config.planner.horizon + v / -float(self._a_brake),
        )

    @staticmethod
    def _mode_on(mode: str, target: FloatArray | None) -> bool:
        """Whether a :data:`BACKUP_MODES` option applies to this step."""
        return mode == "always" or (mode == "policy" and target is not None)

    def _reach_accel(self) -> float:
        """Largest first-phase acceleration of a backup checked or re-verified this step, m/s²."""
        a_c = self._backup_cruise_accel
        if self._accel_backups:
            a_c = max(a_c, self._a_pass)
        return a_c

    def _can_reach(
        self, perception: Perception, prep: PreparedObstacles, dist: FloatArray, horizon: float
    ) -> NDArray[np.bool_]:
        """Which cars' envelopes can reach the ego's backup within ``horizon`` s, (n,) bool.

        A backup stays within ``v dt + v T_c + v² / (2 |a_brake|)`` (``T_c`` the longest
        keep-speed phase; plus the footprint and a 3 m allowance for the margins) of the ego,
        within ``v dt + v T_c + a T_c² / 2 + (v + a T_c)² / (2 |a_brake|)`` when its first phase
        may accelerate at ``a`` (:meth:`_reach_accel`); a car's envelope within its largest travel
        ``(v + e_v) horizon`` (with 20 % for the path's sideways spread) plus its footprint and
        the position error. Cars farther apart (``dist``, m) than the sum cannot meet it.
        """
        v = max(float(perception.ego[2]), 0.0) + 1.0
        cruise = max(self.config.cruise_times, default=0.0)
        a_c = self._reach_accel()  # 0 without accelerating backups: v_b = v exactly
        v_b = v + a_c * cruise
        r_ego = (
            2.0 * v * self.dt
            + v * cruise
            + 0.5 * a_c * cruise * cruise
            + v_b * v_b / (-2.0 * float(self._a_brake))
            + 0.5 * float(np.hypot(perception.ego_length, perception.ego_width))
            + 3.0
        )
        env = self._envelope
        e_p = np.sqrt(2.0) * env.position_accuracy
        travel = (prep.v + env.speed_accuracy) * horizon
        r_ob = 1.2 * (travel + e_p + prep.half_l) + prep.half_w + e_p + 2.0
        return np.asarray(dist <= r_ego + r_ob)

    def _rest_is_clear(
        self, perception: Perception, plan: Plan, margin: float, a_brake: float | None = None
    ) -> bool:
        """Whether the backup's rest pose stays clear until ``rest_horizon`` (DESIGN §5).

        A braking backup ends at standstill; a car whose path crosses the rest pose hits it
        after the planning horizon (the crossing car of the intersection). The rest pose
        (extrapolated at the backup's deceleration if the plan has not stopped yet) must be
        clear of every kept obstacle's envelope from the time the backup stops to
        ``rest_horizon`` s after the perception time.
        """
        kept = self._backup_obstacles
        if kept.n == 0:
            return True
        v_end = max(float(plan.s_dot[-1]), 0.0)
        brake = -float(self._a_brake if a_brake is None else a_brake)
        extra = v_end * v_end / (2.0 * brake) if v_end > 0.0 else 0.0
        t_rest = self.dt + float(plan.t[-1]) + (v_end / brake if v_end > 0.0 else 0.0)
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
        t_end = max(self.config.rest_horizon, t_rest)
        return not envelope_overlaps(rect, kept, t_rest, t_end, self._envelope)

    def _braking_config(self, a_min: float) -> PlannerConfig:
        """The planner configuration of a braking backup at ``a_min`` (m/s², cached)."""
        cache = self.__dict__.setdefault("_brake_cfgs", {})
        cfg = cache.get(a_min)
        if cfg is None:
            if len(cache) > 64:
                cache.clear()
            cfg = cache[a_min] = replace(self.config.planner, a_min=a_min)
        return cfg

    def _verify_backup(
        self,
        perception: Perception,
        x_start: FloatArray,
        occ_backup: Occupancy,
        margin: float,
        cruise_time: float = 0.0,
        cruise_accel: float = 0.0,
        a_brake: float | None = None,
        lateral_end: tuple[float, float] | None = None,
    ) -> tuple[bool, Plan]:
        """Backup in lane from ``x_start``: keep speed for ``cruise_time`` s, then brake.

        ``lateral_end = (d, s)`` moves the backup to the offset ``d`` (m) instead of to the
        nearest lane centre: the lane a lane-changing plan heads for (:meth:`_adopt_backup`).
        The move ends at the arc length ``s`` (m) or where the backup stops, whichever comes
        first: at speed the plan spreads a lane change over 60-80 m, and a backup that stops
        after 25 m along that path has hardly left the slower car's lane.

        With ``cruise_accel > 0`` (m/s²) the first phase accelerates instead of keeping speed.
        ``a_brake`` (m/s², negative) overrides this step's backup deceleration (the
        re-verification of a committed backup uses the deceleration it was committed with).

        The backup brakes at :meth:`_update_brake`'s deceleration, which the (tube) MPC can
        track; it is verified when it is collision-free over the planning horizon (the shifted
        occupancy), the rest of its braking beyond the horizon is clear
        (:meth:`_tail_is_clear`) and its rest pose stays clear (:meth:`_rest_is_clear`).
        """
        a_b = self._a_brake if a_brake is None else float(a_brake)
        cfg_p = self._braking_config(a_b)
        v = max(float(x_start[2]), 0.0)
        length = perception.ego_length + 2.0 * margin + v * cfg_p.dt  # swept over one step
        width = perception.ego_width + 2.0 * margin
        start = self._frenet(perception, x_start)
        lat_d, lat_len = None, 0.0
        if lateral_end is not None:
            lat_d = lateral_end[0]
            lat_len = self._lateral_length(
                lateral_end, float(start.s), v, cruise_time, cruise_accel, a_b
            )
        plan = emergency_stop_plan(
            start,
            perception.road,
            cfg_p,
            occupancy=occ_backup,
            ego_length=length,
            ego_width=width,
            cruise_time=cruise_time,
            cruise_accel=cruise_accel,
            lateral_target=lat_d,
            lateral_length=lat_len,
        )
        ok = (
            bool(plan.feasible)
            and self._tail_is_clear(perception, plan, margin, a_b)
            and self._rest_is_clear(perception, plan, margin, a_b)
        )
        return ok, plan

    def _adopt_backup(
        self,
        perception: Perception,
        sol: MPCSolution,
        occ_backup: Occupancy,
        margin: float,
        tracks_plan: bool = True,
    ) -> bool:
        """Verify a backup from the candidate's next state ``sol.xbar[1]``; commit it if found.

        Braking at once is tried first, then each of ``cruise_times`` (pass first, then
        brake; the shortest keep-speed phase first), then, when this step allows them
        (``accelerating_backups``), each of ``cruise_times`` accelerating at ``_a_pass``. The
        first verified backup becomes the committed one (with its braking start, first-phase
        acceleration and final lane offset).

        When the candidate tracks the Frenet plan (``tracks_plan``: the full-stack agents, the
        plan rescue; not a policy's command, which need not follow the plan's lane change) and
        the plan changes lanes, the same backups are then tried moving to
        the plan's target offset along the arc length the plan needs for it
        (:meth:`_lane_change_end`) instead of to the nearest lane centre. A backup that brakes
        back into the lane of the car being overtaken cannot be verified once the ego is
        closing in on it at speed, although braking in the lane the plan moves to is clear:
        without these backups every overtake that starts behind the slower car was refused
        mid-change and the car fell back to following it.
        """
        tries = [(0.0, 0.0), *((c, 0.0) for c in self.config.cruise_times)]
        if self._accel_backups and self._a_pass > 0.0:
            tries += [(c, self._a_pass) for c in self.config.cruise_times]
        laterals: list[tuple[float, float] | None] = [None]
        if self.config.lane_change_backups and tracks_plan:
            lane_change = self._lane_change_end(perception, sol.xbar[1])
            if lane_change is not None:
                laterals.append(lane_change)
        for lateral, (cruise, accel) in itertools.product(laterals, tries):
            ok, bplan = self._verify_backup(
                perception,
                sol.xbar[1],
                occ_backup,
                margin,
                cruise_time=cruise,
                cruise_accel=accel,
                lateral_end=lateral,
            )
            if ok:
                self._backup_lateral = lateral
                t_b = perception.time + self.dt
                self._backup = Trajectory(t_b, self.config.planner.dt, bplan.states())
                self._backup_brake_time = t_b + cruise
                self._backup_cruise_accel = accel
                self._backup_a_brake = self._a_brake
                self._safe_lane_d = float(bplan.d[-1])
                return True
        return False

    def _lateral_length(
        self,
        lateral_end: tuple[float, float],
        s0: float,
        v: float,
        cruise_time: float,
        cruise_accel: float,
        a_brake: float,
    ) -> float:
        """Arc length of a backup's lateral move toward ``lateral_end = (d, s)``, m.

        From ``s0`` to ``s`` or to where the backup (speed ``v``, a ``cruise_time`` s phase at
        ``cruise_accel``, then braking at ``a_brake < 0``) stops, whichever is shorter.
        """
        v1 = min(v + cruise_accel * cruise_time, max(v, self.config.planner.v_max))
        s_stop = 0.5 * (v + v1) * cruise_time + v1 * v1 / (-2.0 * a_brake)
        return min(lateral_end[1] - s0, s_stop)

    def _lane_change_end(
        self, perception: Perception, x_start: FloatArray
    ) -> tuple[float, float] | None:
        """Where the current plan's lateral move ends, ``(d_T, s_T)`` (m), or ``None``.

        ``d_T`` is the plan's final offset and ``s_T`` its arc length at the candidate's
        terminal time (when ``d`` reaches ``d_T``). ``None`` when the plan is an emergency plan,
        or ends within 0.1 m of ``x_start``'s offset, or its move is over by ``x_start`` (the
        default backups then apply: toward the nearest lane centre, or holding the offset
        when the stopping distance is under 10 m, which mid-change is straddling two lanes).
        """
        plan = self._plan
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

    def _tail_is_clear(
        self, perception: Perception, plan: Plan, margin: float, a_brake: float | None = None
    ) -> bool:
        """Whether a backup that still moves at the horizon's end stays clear until it stops.

        Beyond the planning horizon the backup brakes at ``a_brake`` along its final offset
        ``d``. The remaining path is cut into pieces of at most 4 m; piece ``i`` (travel
        ``[s_i, s_i+1]`` over ``[t_i, t_i+1]``) must not meet any kept car's envelope over that
        interval. Its rectangle lies along the chord, lengthened by the footprint and margins and
        widened by the arc's sagitta and the footprint's turn over the piece (half the heading
        change at either end), so it holds every footprint on that piece of the path.
        """
        kept = self._backup_obstacles
        v_end = max(float(plan.s_dot[-1]), 0.0)
        if kept.n == 0 or v_end <= 0.0:
            return True
        brake = -float(self._a_brake if a_brake is None else a_brake)
        t_a = self.dt + float(plan.t[-1])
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
            if envelope_overlaps(rect, kept, t_a + tau[i], t_a + tau[i + 1], self._envelope):
                return False
        return True

    def _offroad(self, road: Any, s0: float, s1: float) -> list[FloatArray]:
        """Off-road quadrilaterals meeting ``[s0, s1]`` (8 m pieces, cached per road)."""
        ds = 8.0
        cached = self._offroad_cache
        if cached is None or cached[0] is not road:
            lo = -50.0
            hi = road.reference.length + 50.0 + self.config.iris_range
            quads = road.offroad_polygons(lo, hi, ds=ds, depth=10.0)
            n = len(quads) // 2
            starts = np.linspace(lo, hi, n + 1)[:-1]
            cached = (road, np.concatenate((starts, starts)), quads, (hi - lo) / n)
            self._offroad_cache = cached
        _, starts, quads, step = cached
        keep = np.flatnonzero((starts <= s1) & (starts + step >= s0))
        return [quads[i] for i in keep]

    def _footprint_points(
        self,
        perception: Perception,
        mpc: TubeMPC | NominalMPC,
        x_ref: FloatArray,
        W: DisturbanceBound,
    ) -> FloatArray:
        """Points the MPC's footprint constraints need inside the region, (12, 2), m.

        The robust MPC constrains the footprint, grown by the perception error N, of every state
        in ``xbar_k + Z`` at headings in ``[theta_ref_k - spread_lo, theta_ref_k + spread_hi]``
        (:func:`~safe_tube_env.control.mpc.tighten_constraints`).

        * Step 0 (8 points): the perceived state ``x`` is one of the states of ``xbar_0 + Z``, so
          the footprint corners at ``x`` at both extreme headings, each moved by the vertex of
          the N box that points outward, must lie in ``X_c``, or the QP is infeasible from its
          first step (a necessary condition). Otherwise a separating line may cut through the
          car, e.g. at a standstill close behind a parked car.
        * Step N (4 points): the front corners of the reference's last pose at both extreme
          headings, moved outward by the N box and the tube's position box (rotated to the
          reference heading). Otherwise the separating line of a car ahead in the next lane may
          cut diagonally through the ego's own lane within the horizon, and even braking in
          lane is infeasible.

        IRIS keeps them as required points after the reference points (in this order: a point
        that conflicts with an obstacle is dropped with the ones after it).
        """
        cfg = self.mpc_config
        ts = self._start_tube(mpc, x_ref, W)
        _, _, spread_lo, spread_hi = _tube_bounds(ts.Z_local.center, ts.Z_local.generators, cfg)
        pe = np.asarray(cfg.perception_error, dtype=float)
        x0 = np.asarray(perception.ego[:2], dtype=float)
        th0 = float(x_ref[0, 3])
        start = rectangle_corners(
            np.broadcast_to(x0, (2, 2)),
            np.array([th0 - spread_lo, th0 + spread_hi]),
            perception.ego_length,
            perception.ego_width,
        ).reshape(-1, 2)
        out0 = start - x0
        start = x0 + out0 + np.sign(out0) * pe
        # step N: the front corners (rectangle_corners lists front-right, front-left first)
        N = cfg.horizon
        end = self._tube_corners(perception, ts, x_ref[N, :2], float(x_ref[N, 3]))[:, :2]
        return np.concatenate((start, end.reshape(-1, 2)))

    def _start_tube(
        self, mpc: TubeMPC | NominalMPC, x_ref: FloatArray, W: DisturbanceBound
    ) -> TubeSet:
        """The tube at the reference's start, or the zero tube when there is none for ``W``."""
        ts = self._tube(mpc, float(x_ref[0, 2]), float(x_ref[0, 3]), W)
        if ts is None:  # no RPI tube for this W: the MPC falls back anyway
            ts = mpc.tube(float(x_ref[0, 2]), float(x_ref[0, 3]), None)
        return ts

    def _tube_corners(
        self, perception: Perception, ts: TubeSet, center: FloatArray, theta: float
    ) -> FloatArray:
        """Footprint corners of the tube's cross-section around a nominal pose, (2, 4, 2), m.

        At both extreme headings ``theta - spread_lo`` and ``theta + spread_hi``, each corner is
        moved outward by the N box and by the tube's position box (rotated to ``theta``) and
        by the tube's centre: the corners of every footprint the MPC's constraint at that pose
        covers, per axis.
        """
        cfg = self.mpc_config
        Zc, Zg = ts.Z_local.center, ts.Z_local.generators
        _, _, spread_lo, spread_hi = _tube_bounds(Zc, Zg, cfg)
        pe = np.asarray(cfg.perception_error, dtype=float)
        p = np.asarray(center, dtype=float)
        corners = rectangle_corners(
            np.broadcast_to(p, (2, 2)),
            np.array([theta - spread_lo, theta + spread_hi]),
            perception.ego_length,
            perception.ego_width,
        )
        c, s = np.cos(theta), np.sin(theta)
        R = np.array([[c, -s], [s, c]])
        z_c = R @ Zc[:2]
        z_r = np.abs(R @ Zg[:2]).sum(axis=1) if Zg.shape[1] else np.zeros(2)
        return corners + np.sign(corners - p) * (pe + z_r) + z_c

    def _iris_windows(self) -> FloatArray:
        """Edges ``0 = e_0 < ... < e_W = N dt`` of the IRIS obstacles' time windows, s."""
        T = self.mpc_config.horizon * self.dt
        inner = [t for t in self.config.iris_windows if t < T - 1e-6]
        return np.array([0.0, *inner, T])

    def _iris_region(
        self, perception: Perception, occ: Occupancy, required: FloatArray
    ) -> tuple[FreeRegion, str]:
        """IRIS around the perceived ego, with the MPC steps each face constrains.

        The obstacles are the off-road pieces (time-invariant) and, per car and per time
        window ``[e_w, e_{w+1}]`` of :meth:`_iris_windows`, the convex hull of the car's
        predicted sets over the window (sound: the union of the sets of the prediction steps
        meeting the window bounds the car over it). IRIS makes one region clear of all of them.

        The MPC's step ``k`` (time ``t_k = k dt``) needs a region clear of the cars over its
        sampling interval ``I_k = [t_k - dt, t_k + dt] ∩ [0, N dt]`` (the footprints between
        two samples lie in the convex hull of theirs): the car pieces whose window overlaps
        ``I_k`` with positive length, and the off-road pieces.
        :func:`~safe_tube_env.geometry.windowed_region.time_windowed_faces` gives each face the
        steps it constrains (each car piece its own separating half-plane from the IRIS
        polygon ``P``, active at the steps that must avoid it), so that every step's region
        contains ``P`` and is clear of the obstacles relevant at that step. With a single
        window (``iris_windows = ()``) the region is ``P`` at every step.

        Without it, a faster car behind in the next lane, whose sets at the end of the horizon
        reach the ego's current position, cuts the region behind the ego's current footprint
        (the obstacle is the hull over the whole horizon), and the tube at step 0 no longer
        fits (validation seed 2000019).
        """
        x = perception.ego
        N = self.mpc_config.horizon
        dt = self.dt
        edges = self._iris_windows()
        cars: list[FloatArray] = []
        windows: list[int] = []
        for w in range(len(edges) - 1):
            # sets of the prediction steps meeting the open window (a step ending at e_w bounds
            # the car up to e_w only, and the next step covers e_w as well)
            lo, hi = edges[w], edges[w + 1]
            shrink = min(1e-6, 0.25 * (hi - lo))
            for h in occ.obstacle_hulls(lo + shrink, hi - shrink):
                if len(h) >= 3:
                    cars.append(h)
                    windows.append(w)
        s_ego, _ = perception.road.reference.to_frenet(x[:2])
        offroad = self._offroad(
            perception.road, float(s_ego) - 20.0, float(s_ego) + self.config.iris_range
        )
        R = self.config.iris_range
        domain = HPolytope.from_box(x[:2] - R, x[:2] + R)
        region = iris(
            cars + offroad, x[:2], domain, required_points=required, options=self.config.iris
        )
        if len(edges) == 2:
            faces = region.polytope
            face_steps = np.ones((N + 1, faces.n_constraints), dtype=bool)
        else:
            # step k avoids the cars' sets over I_k = [t_k - dt, t_k + dt] ∩ [0, N dt]: the
            # windows that overlap it with positive length (the sets of a window cover its ends)
            t = dt * np.arange(N + 1)
            i_lo, i_hi = np.maximum(t - dt, 0.0), np.minimum(t + dt, N * dt)
            overlap = np.minimum(i_hi[:, None], edges[None, 1:]) - np.maximum(
                i_lo[:, None], edges[None, :-1]
            )
            relevance = (overlap > 1e-9)[:, np.asarray(windows, dtype=np.intp)]
            faces, face_steps = time_windowed_faces(
                region.polytope, domain, cars, relevance, offroad, vertices=region.vertices
            )
        return FreeRegion(faces, face_steps), region.status

    # ------------------------------------------------------------------ main
    def project(self, perception: Perception, u_policy: ArrayLike | None = None) -> FilterResult:
        """One filter step.

        Parameters
        ----------
        perception : Perception
            What the car perceives now.
        u_policy : array_like, shape (2,), or None
            The policy's physical command ``[a, delta]``; ``None`` tracks the Frenet plan (the
            full-stack agents). A non-finite or out-of-limits command is replaced by the plan
            tracking command and flagged.

        Returns
        -------
        FilterResult
        """
        t_start = time.perf_counter()
        mpc, planner, gp = self._lazy()
        timings: dict[str, float] = {}
        self._now = float(perception.time)
        self._solved.clear()
        x = np.asarray(perception.ego, dtype=float).copy()
        # a car's speed is never negative (the plant does not reverse): a perceived negative
        # speed is perception error, and 0 is nearer the truth. Without this the nominal MPC,
        # whose first state is the perceived one, had no feasible input at a standstill with
        # v_hat = -0.19 m/s (reaching v >= 0 in one step needs 3.8 m/s² > a_max) and the car
        # never moved off (intersection seed 0, tests/test_stall.py)
        if self.config.nonnegative_speed:
            x[2] = max(float(x[2]), 0.0)
        invalid = False
        target: FloatArray | None = None
        if u_policy is not None:
            up = np.asarray(u_policy, dtype=float).reshape(-1)
            tol = 1e-9
            if (
                up.shape != (2,)
                or not np.all(np.isfinite(up))
                or np.any(up < self.u_low - tol)
                or np.any(up > self.u_high + tol)
            ):
                invalid = True
            else:
                target = up
        self._accel_backups = self._mode_on(self.config.accelerating_backups, target)

        # 1. GP: learn from the last transition, then bound W here
        t0 = time.perf_counter()
        if self._prev_x is not None and self._prev_u is not None and self.config.oracle_W is None:
            pred = self.model.step(self._prev_x, self._prev_u, self.dt)
            # crawling transitions (perceived speed < 0.5 m/s or a prediction clamped at the
            # stop) are perception error and stop clamp, not a disturbance of the motion
            if pred[2] > 0.0 and self._prev_x[2] >= 0.5:
                gp.update(self._prev_x, self._to_w_frame(state_residual(x, pred)))
        W = self._disturbance(x, gp)
        timings["gp"] = time.perf_counter() - t0

        # 2. prediction over the planning horizon
        t0 = time.perf_counter()
        cfg_p = self.planner_config
        occ = predict(perception.obstacles, cfg_p.horizon, cfg_p.dt, self.prediction_config)
        timings["prediction"] = time.perf_counter() - t0

        # 3. Frenet plan (re-planned every replan_every steps, else the previous one, shifted),
        # from the perceived state at the heading the tube's nominal moves along
        t0 = time.perf_counter()
        # temporal consistency (Werling et al. 2010): continue the previous plan while the car
        # follows it (position and speed, planning.replan), and start the nominal at the plan's
        # heading then; else start afresh from the perceived state, at the road's heading
        start, follows = replan_start(
            self._plan, perception.time - self._plan_time, self._frenet(perception, x)
        )
        follows &= self.config.plan_continuity
        th_follow: float | None = None
        # (a plan's heading atan(d_dot / s_dot) near standstill is not a motion the car can
        # make: there the road's heading stays the target, as before)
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
        x_nom, self._heading_bias = self._nominal_heading_state(perception, x, mpc, W, th_follow)
        # with a continuation, the MPC's reference starts where the last accepted reference
        # is now: the tube bounds the perceived state around it, and a reference re-anchored
        # at the perceived state would follow every drift instead of correcting it
        # (docs/tube_mpc.md)
        cont_ref = self._continuation_reference(perception) if self._terminal_on(target) else None
        if cont_ref is not None:
            x_nom = cont_ref[0][0].copy()
        margin_plan = self._margin(None)
        plan_length, plan_width = self._plan_footprint(perception, mpc, x, W, margin_plan)
        if self._plan is None or self._step % self.config.replan_every == 0:
            if not follows and self.config.plan_continuity:
                # afresh, at zero acceleration: the last command of a car that left its plan
                # (the braking of a refused step, say) is not a state the new plan continues
                start = self._frenet(perception, x_nom, 0.0)
            elif not follows:  # without continuity: from the commanded acceleration
                a_now = 0.0 if self._prev_u is None else float(self._prev_u[0])
                if x[2] < 1.0:  # a standing car pressing the brake does not decelerate
                    a_now = max(a_now, 0.0)
                start = self._frenet(perception, x_nom, a_now)
            # the planner holds cars beside the ego in their lanes (prediction.hold_in_lane);
            # IRIS, the MPC and the backup check keep their sound short-term sets
            occ_plan = occ
            if self.config.hold_beside_in_lane:
                beside = beside_in_other_lane(perception.obstacles, x, perception.ego_width)
                occ_plan = hold_in_lane(occ, perception.obstacles, beside, self.prediction_config)
            new_plan = planner.plan(
                start,
                occ_plan,
                perception.road,
                ego_length=plan_length,
                ego_width=plan_width,
                reference_speed=perception.reference_speed,
            )
            if new_plan.feasible or not self._previous_plan_clear(
                perception, occ_plan, plan_length, plan_width
            ):
                self._plan = new_plan
                self._plan_time = perception.time
        plan = self._plan
        timings["planning"] = time.perf_counter() - t0
        plan_t = plan.t + (self._plan_time - perception.time)
        plan_x = plan.states()

        # reference for the MPC: the plan, or the committed backup when tracking it
        x_ref = self._reference(plan_t, plan_x, x_nom)

        # 4. IRIS around the perceived ego; required points: the reference points, then the
        # corners the MPC's first footprint constraint needs
        t0 = time.perf_counter()
        k_req = min(self.config.n_required_points, self.mpc_config.horizon)
        required = np.concatenate(
            (x_ref[1 : 1 + k_req, :2], self._footprint_points(perception, mpc, x_ref, W))
        )
        # the continuation's new last pose, with its tube, must be in this step's region
        if cont_ref is not None:
            assert self._cont is not None and self._cont.solution.tube is not None
            N = self.mpc_config.horizon
            end = cont_ref[0][N]
            corners = self._tube_corners(
                perception, self._cont.solution.tube, end[:2], float(end[3])
            )
            required = np.concatenate((required, corners.reshape(-1, 2)))
        try:
            X_c, iris_status = self._iris_region(perception, occ, required)
        except ValueError as err:  # seed in an obstacle: no certificate can be built
            timings["iris"] = time.perf_counter() - t0
            return self._emergency(
                perception, x, target, invalid, timings, t_start, occ, W, reason=f"iris: {err}"
            )
        timings["iris"] = time.perf_counter() - t0

        # 5. the (tube) MPC candidate; if its QP is infeasible, the continuation of the last
        # accepted solve (recursive feasibility, docs/tube_mpc.md)
        region_used = X_c
        continued = False
        if cont_ref is None:
            sol = self._solve(mpc, x, x_ref, X_c, W, target, terminal=True)
        else:
            assert self._cont is not None
            u_ref = np.clip(
                inputs_from_states(x_ref, self.dt, self.model.wheelbase), self.u_low, self.u_high
            )
            self._last_x_ref = x_ref
            sol = self._solve_in(mpc, x, x_ref, u_ref, X_c, W, target, None, shift=False)
            if sol.status != "ok":
                self._add_mpc_timings(timings, sol)
                region_c = self._continuation_region(X_c)
                tube_c = self._cont.solution.tube
                alt = self._solve_in(
                    mpc, x, cont_ref[0], cont_ref[1], region_c, None, None, tube_c, shift=False
                )
                if alt.status == "ok":
                    sol, region_used, continued = alt, region_c, True
                    x_ref = cont_ref[0]
                    self._last_x_ref = x_ref
                    self._continued += 1
                else:
                    self._add_mpc_timings(timings, alt)
                    # no certified option: this step's QP without the terminal set
                    sol = self._solve(mpc, x, x_ref, X_c, W, target)
        self._add_mpc_timings(timings, sol)
        status: str = sol.status
        reason = "" if sol.status == "ok" else f"mpc: {sol.status}"

        # 6. safety beyond the horizon: verify a braking backup from xbar_1
        t0 = time.perf_counter()
        if sol.status == "ok":
            self._update_brake(sol)
        occ_b = self._backup_occupancy(perception, occ)
        chosen = sol
        if self.config.backup_check:
            margin = self._margin(sol)
            ok = sol.status == "ok" and self._adopt_backup(
                perception, sol, occ_b, margin, tracks_plan=target is None
            )
            if not ok:
                chosen, status, reason = self._track_backup(
                    perception, mpc, x, x_nom, X_c, W, occ_b, margin, sol, occ
                )
                if sol.status != "ok" and status == "fallback":
                    reason = f"candidate not solved (mpc: {sol.status}); tracking the backup"
            if status == "infeasible" and target is not None and self.config.plan_rescue:
                # the policy's candidate is refused and the committed backup is lost: before
                # the last resort, try the candidate that tracks the Frenet plan (its own
                # verified backup restores the invariant, e.g. clearing a crossing lane
                # instead of stopping in it)
                x_ref_last = self._last_x_ref
                alt = self._solve(mpc, x, x_ref, X_c, W, None)
                self._add_mpc_timings(timings, alt)
                if alt.status == "ok":
                    self._update_brake(alt)
                if alt.status == "ok" and self._adopt_backup(
                    perception, alt, occ_b, self._margin(alt)
                ):
                    chosen, status = alt, "fallback"
                    reason = (
                        "candidate refused and the committed backup lost; tracking the plan "
                        "(its backup is verified)"
                    )
                else:
                    self._last_x_ref = x_ref_last
        timings["backup"] = time.perf_counter() - t0

        u = np.clip(chosen.u, self.u_low, self.u_high)
        if not np.all(np.isfinite(u)):
            return self._emergency(
                perception,
                x,
                target,
                invalid,
                timings,
                t_start,
                occ,
                W,
                reason="non-finite MPC input",
            )
        self._commit(x, u, float(x_ref[0, 3]))
        self._cont = self._solved.get(id(chosen)) if chosen.status == "ok" else None
        self._solved.clear()
        if chosen is not sol:
            region_used = X_c
        if status == "ok":
            if continued and chosen is sol:
                reason = "mpc: continuation of the previous plan (fresh QP infeasible)"
            else:
                reason = "iris: " + iris_status if iris_status != "ok" else ""
        timings["total"] = time.perf_counter() - t_start
        return FilterResult(
            u=u,
            u_policy=target,
            status=status,
            reason=reason,
            invalid_action=invalid,
            timings=timings,
            mpc=chosen,
            plan=plan,
            backup=self._backup,
            iris_A=region_used.polytope.A,
            iris_b=region_used.polytope.b,
            iris_face_steps=region_used.face_steps,
            occupancy=occ,
            W=W if self.config.robust else None,
            x_ref=self._last_x_ref,
        )

    # ------------------------------------------------------------ internals
    def _solve(
        self,
        mpc: TubeMPC | NominalMPC,
        x: FloatArray,
        x_ref: FloatArray,
        X_c: FreeRegion | HPolytope,
        W: DisturbanceBound,
        target: FloatArray | None,
        terminal: bool = False,
    ) -> MPCSolution:
        """The MPC solve for reference ``x_ref`` in ``X_c`` (a plain polytope: every step).

        With ``terminal`` (the filter's main candidate), :attr:`ShieldConfig.recursive_feasibility`
        and no policy command, the nominal first must end on the reference
        (``xbar_N = x_ref_N``; a solved step is then a :class:`Continuation` candidate), and
        without that terminal set if it cannot. The plan rescue and the backup tracking solve
        without it (their candidates are accepted by the backup check, not continued).
        """
        self._last_x_ref = x_ref
        u_ref = inputs_from_states(x_ref, self.dt, self.model.wheelbase)
        u_ref = np.clip(u_ref, self.u_low, self.u_high)
        region = (
            X_c
            if isinstance(X_c, FreeRegion)
            else FreeRegion(
                X_c, np.ones((self.mpc_config.horizon + 1, X_c.n_constraints), dtype=bool)
            )
        )
        if terminal and self._terminal_on(target):
            sol = self._solve_in(mpc, x, x_ref, u_ref, region, W, target, None, shift=False)
            if sol.status == "ok":
                return sol
        return self._solve_in(mpc, x, x_ref, u_ref, region, W, target, None, terminal=False)

    def _terminal_on(self, target: FloatArray | None) -> bool:
        """Whether this solve ends its nominal on the reference (the terminal set).

        Only for the tube MPC: the continuation needs the next state inside the tube around
        the shifted nominal, and the nominal MPC's tube is a point (its nominal starts at the
        perceived state, which no disturbance leaves where the model put it). With it, the
        nominal MPC held a car at rest: every reference began at the previous one, off the
        state, which a car at rest cannot reach sideways in 0.25 s.
        """
        return self.config.recursive_feasibility and self.config.robust and target is None

    def _solve_in(
        self,
        mpc: TubeMPC | NominalMPC,
        x: FloatArray,
        x_ref: FloatArray,
        u_ref: FloatArray,
        region: FreeRegion,
        W: DisturbanceBound | None,
        target: FloatArray | None,
        tube: TubeSet | None,
        shift: bool = True,
        terminal: bool = True,
    ) -> MPCSolution:
        """One MPC solve; the terminal equality when ``terminal`` and :meth:`_terminal_on`.

        ``shift=False``: an infeasible QP leaves the MPC's shifted-plan fallback untouched
        (another QP follows).
        """
        terminal = terminal and self._terminal_on(target)
        sol = mpc.solve(
            x,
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
        if terminal and sol.status == "ok":
            self._solved[id(sol)] = Continuation(
                self._now, np.array(x_ref, dtype=float), np.array(u_ref, dtype=float), sol, region
            )
        return sol

    def _continuation_reference(
        self, perception: Perception
    ) -> tuple[FloatArray, FloatArray] | None:
        """The previous accepted reference shifted by one step, extended by the model.

        ``r'_k = r_{k+1}`` and ``u'_k = u_{k+1}`` for ``k < N - 1``; the last input ``u_e``
        holds the lane (the braking law's steering: the road's curvature, the heading error
        to the road and the offset to the lane of the plan's end, :meth:`_lane_steer`) and
        does not accelerate (the previous last acceleration, at most 0), clipped to the
        tube's input set ``U ⊖ K Z``; ``r'_N = f(r_N, u_e)``, so that the shifted nominal,
        which ends on ``r_N``, ends on ``r'_N`` exactly. Extending with the previous last
        input instead repeats its steering: a chain of continuations then drives a circle
        (traced on a curve episode at 2-4 m/s, heading turned by 0.8 rad). ``None`` when there
        is nothing to continue.
        """
        cont = self._cont
        if cont is None or abs(self._now - cont.time - self.dt) > 1e-6:
            return None
        ts = cont.solution.tube
        if ts is None:
            return None
        cfg = self.mpc_config
        d_plan = None if self._plan is None else float(self._plan.d[-1])
        steer = self._lane_steer(perception, cont.x_ref[-1], 0.0, d_plan)
        u_e = np.array([min(float(cont.u_ref[-1, 0]), 0.0), steer])
        u_last = np.clip(u_e, cfg.u_lo - ts.KZ_lo, cfg.u_hi - ts.KZ_hi)
        end = self.model.step(cont.x_ref[-1], u_last, self.dt)
        end[3] = float(cont.x_ref[-1, 3]) + float(
            np.angle(np.exp(1j * (float(end[3]) - float(cont.x_ref[-1, 3]))))
        )
        x_ref = np.vstack((cont.x_ref[1:], end[None, :]))
        u_ref = np.vstack((cont.u_ref[1:], u_last[None, :]))
        return x_ref, u_ref

    def _continuation_region(self, region: FreeRegion) -> FreeRegion:
        """The previous region's faces for the steps it covered, ``region``'s for the last step.

        Step ``k < N`` of the continuation is step ``k + 1`` of the previous solve (the same
        absolute time), whose faces were built from a sound prediction of that time; the
        new last step ``N`` is covered by this step's region (its step-``N`` faces).
        """
        assert self._cont is not None
        old = self._cont.region
        N = self.mpc_config.horizon
        f_old, f_new = old.polytope.n_constraints, region.polytope.n_constraints
        steps = np.zeros((N + 1, f_old + f_new), dtype=bool)
        steps[:N, :f_old] = old.face_steps[1:]
        steps[N, f_old:] = region.face_steps[N]
        poly = HPolytope(
            np.vstack((old.polytope.A, region.polytope.A)),
            np.concatenate((old.polytope.b, region.polytope.b)),
        )
        return FreeRegion(poly, steps)

    @staticmethod
    def _add_mpc_timings(timings: dict[str, float], sol: MPCSolution) -> None:
        for key, name in (("z_s", "z"), ("assembly_s", "qp_assembly"), ("solve_s", "qp_solve")):
            timings[name] = timings.get(name, 0.0) + float(sol.timings.get(key, 0.0))

    def _track_backup(
        self,
        perception: Perception,
        mpc: TubeMPC | NominalMPC,
        x: FloatArray,
        x_nom: FloatArray,
        X_c: FreeRegion | HPolytope,
        W: DisturbanceBound,
        occ_b: Occupancy,
        margin: float,
        candidate: MPCSolution,
        occ: Occupancy | None = None,
    ) -> tuple[MPCSolution, str, str]:
        """Refuse the candidate and track the committed backup (re-verified), or brake.

        Without a verified backup the last resort applies: maximum braking with
        the lane-holding steering law (:meth:`_braking_input`), not the tracking of a gentler
        braking plan. One exception (:meth:`_continue_pass`): when braking at the limit
        collides with the predicted occupancy ``occ`` and continuing the lost backup's maneuver
        (the rest of its pass phase, then its braking) does not, the maneuver is continued
        (unverified, status ``infeasible``).
        """
        now = perception.time
        backup = self._backup
        verified = False
        if backup is not None and backup.t_end > now:
            t_rel = np.arange(0.0, backup.t_end - now + 1e-9, self.config.planner.dt)
            states = backup.sample(now + t_rel)
            # re-verify the remainder (the same maneuver: the rest of its keep-speed phase, then
            # the braking) against the new prediction
            j = min(1, len(states) - 1)
            cruise = max(self._backup_brake_time - (now + t_rel[j]), 0.0)
            # at the deceleration it was committed with, unless this step's is stronger: a tube
            # that widened since (W grows while the car brakes hard) would otherwise re-plan a
            # longer stop and drop a backup that is still clear; whether the car can still track
            # it is the MPC solve's decision below. The obstacles kept for the check reach at
            # least as far (they are selected with this step's, weaker, deceleration).
            a_ver = self._a_brake
            if self._backup_a_brake is not None:
                a_ver = min(a_ver, self._backup_a_brake)
            verified, rplan = self._verify_backup(
                perception,
                states[j],
                occ_b,
                margin,
                cruise_time=cruise,
                cruise_accel=self._backup_cruise_accel if cruise > 0.0 else 0.0,
                a_brake=a_ver,
                lateral_end=self._backup_lateral,
            )
            if verified:
                self._safe_lane_d = float(rplan.d[-1])

        def continued(why: str) -> tuple[MPCSolution, str, str] | None:
            """The continuation of :meth:`_continue_pass` with its reason, or ``None``."""
            assert occ is not None
            kept = self._continue_pass(perception, mpc, x, x_nom, X_c, W, occ, margin)
            if kept is None:
                return None
            return kept[0], "infeasible", f"{why}: continuing the committed maneuver ({kept[1]})"

        if not verified and occ is not None:
            out = continued("no verified backup")
            if out is not None:
                return out
        if not verified:
            sol = replace(candidate, u=self._braking_input(perception, x), status="infeasible")
            self._commit_braking(perception, x)
            return sol, "infeasible", "no verified backup: maximum braking in lane"
        assert backup is not None
        x_ref = self._reference(t_rel, states, x_nom)
        sol = self._solve(mpc, x, x_ref, X_c, W, None)
        if sol.status != "ok" and occ is not None and self.config.untrackable_continuation:
            # the same maneuver re-planned from the perceived state, if braking at the limit
            # would stop the car in the predicted path and it does not
            out = continued("backup not trackable")
            if out is not None:
                return out
        if sol.status != "ok":
            # the MPC's own fallback would replay the refused candidate's plan: brake instead,
            # and commit that braking: the car leaves the old backup (a pass, say), whose
            # re-verification from its own states would no longer say anything about the car
            # (a car braking off an accelerating pass resumed it late and lost it in front of
            # the crossing lane: validation seed 2000019, tests/test_shield_known_failures.py)
            sol = replace(sol, u=self._braking_input(perception, x), status="infeasible")
            self._commit_braking(perception, x)
            return sol, "infeasible", "backup not trackable: maximum braking in lane"
        self._backup = Trajectory(
            now + self.dt,
            self.config.planner.dt,
            backup.sample(now + self.dt + self.config.planner.dt * np.arange(len(states))),
        )
        return sol, "fallback", "candidate refused: its backup is not verified; tracking the backup"

    def _commit_braking(self, perception: Perception, x: FloatArray) -> None:
        """Commit braking at the actuator limit from the perceived state ``x`` as the backup.

        The car brakes at the limit (the last resort); the same braking is kept as the backup
        that is re-verified next step (a gentler plan would run ahead of the car and leave a
        reference the MPC cannot reach).
        """
        fresh = emergency_stop_plan(
            self._frenet(perception, x),
            perception.road,
            self._braking_config(float(self.u_low[0])),
        )
        self._backup = self._shifted(perception.time, fresh.states())
        self._backup_brake_time = perception.time
        self._backup_cruise_accel = 0.0
        self._backup_a_brake = None
        self._backup_lateral = None

    def _shifted(self, now: float, states: FloatArray) -> Trajectory:
        """A plan of ``states`` (planner steps from ``now``) as a backup starting at ``now + dt``.

        The states are resampled one control step later, so the backup starts where the car is
        headed after this step (the same number of samples).
        """
        dt_p = self.config.planner.dt
        t = now + self.dt + dt_p * np.arange(len(states))
        return Trajectory(now + self.dt, dt_p, Trajectory(now, dt_p, states).sample(t))

    def _continue_pass(
        self,
        perception: Perception,
        mpc: TubeMPC | NominalMPC,
        x: FloatArray,
        x_nom: FloatArray,
        X_c: FreeRegion | HPolytope,
        W: DisturbanceBound,
        occ: Occupancy,
        margin: float,
    ) -> tuple[MPCSolution, str] | None:
        """The last resort's choice between braking at the limit and continuing a lost backup.

        A committed backup that no longer verifies (a new perception of the crossing car, say)
        can leave the car in front of or inside a crossing lane: braking at the actuator limit
        there stops it in the crossing car's path (the soak's collisions of this kind), while
        its committed maneuver would carry it across first. Both are planned from the perceived
        state ``x`` and checked against the planning occupancy ``occ`` (the sound short-term
        sets, then the likely long-term future), with the backup check's footprint margins: if
        braking at the limit meets it and the rest of the committed backup does not (its
        remaining keep-speed or accelerating phase, then braking at the backup's rate; only the
        braking once the pass phase is over), that maneuver is tracked by the MPC and committed
        as the backup. With ``ShieldConfig.least_bad_continuation`` it is also taken when both
        meet the occupancy and continuing is the less bad (:meth:`_less_bad`). ``None``
        otherwise. If the MPC cannot track the maneuver, ``None`` as well, or, with
        ``ShieldConfig.untrackable_continuation``, the maneuver's acceleration with the
        lane-holding steering of :meth:`_braking_input` (unverified).

        Returns
        -------
        tuple of (MPCSolution, str) or None
            The solution (status ``infeasible``) and why the maneuver was continued.
        """
        now = perception.time
        if self._backup is None:
            return None
        # the rest of the pass phase (0 in its braking phase: braking at the backup's rate);
        # absolute times differ from step sums by rounding, so a few ns count as none
        cruise = self._backup_brake_time - now
        cruise = 0.0 if cruise < 1e-9 else min(cruise, max(self.config.planner.terminal_times))
        frenet = self._frenet(perception, x)
        v = max(float(x[2]), 0.0)
        cfg_hard = self._braking_config(float(self.u_low[0]))
        length = perception.ego_length + 2.0 * margin + v * cfg_hard.dt
        width = perception.ego_width + 2.0 * margin
        brake = emergency_stop_plan(
            frenet, perception.road, cfg_hard, occupancy=occ, ego_length=length, ego_width=width
        )
        if brake.feasible:
            return None
        cont = emergency_stop_plan(
            frenet,
            perception.road,
            self._braking_config(self._a_brake),
            occupancy=occ,
            ego_length=length,
            ego_width=width,
            cruise_time=cruise,
            cruise_accel=self._backup_cruise_accel,
            lateral_target=None if self._backup_lateral is None else self._backup_lateral[0],
            lateral_length=0.0
            if self._backup_lateral is None
            else self._lateral_length(
                self._backup_lateral,
                float(frenet.s),
                v,
                cruise,
                self._backup_cruise_accel,
                self._a_brake,
            ),
        )
        why = "braking at the limit would stop in the predicted path"
        if not cont.feasible:
            if not (
                self.config.least_bad_continuation
                and self._less_bad(cont, brake, occ, length, width)
            ):
                return None
            why = (
                "braking at the limit and continuing both meet the predicted occupancy; "
                "continuing meets no car's earlier and one's later"
            )
        states = cont.states()
        t_rel = self.config.planner.dt * np.arange(len(states), dtype=np.float64)
        x_ref = self._reference(t_rel, states, x_nom)
        sol = self._solve(mpc, x, x_ref, X_c, W, None)
        if sol.status != "ok" and not self.config.untrackable_continuation:
            return None
        if sol.status != "ok":
            # the MPC cannot track it (its tube's footprint leaves the road, say): the
            # maneuver's acceleration with the last resort's lane-holding steering, unverified
            a0 = self._backup_cruise_accel if cruise > 0.0 else self._a_brake
            sol = replace(sol, u=self._braking_input(perception, x, accel=a0))
        self._backup = self._shifted(now, states)
        self._backup_a_brake = self._a_brake
        return replace(sol, status="infeasible"), why

    def _less_bad(
        self, cont: Plan, brake: Plan, occ: Occupancy, length: float, width: float
    ) -> bool:
        """Whether continuing is the less bad of two plans that both meet the occupancy.

        Both must be rejected for a collision alone (not off the road, say). Per car, the first
        plan step whose footprint (``length`` x ``width``, m, margins included) meets its
        predicted occupancy is compared (:func:`first_conflict_steps`): continuing is less bad
        when it meets no car earlier than braking does and one later or never (Pareto
        dominance). A car both plans meet equally early, like a faster car coming up in the
        next lane whose sound set reaches the ego's lane whatever the ego does, then does not
        decide; a car only braking meets, the crossing car the ego would stop in front of, does.
        """
        if cont.reason != COLLISION or brake.reason != COLLISION:
            return False
        cfg = self.config.planner
        t_cont = first_conflict_steps(cont, occ, length, width, cfg)
        t_brake = first_conflict_steps(brake, occ, length, width, cfg)
        return bool(np.all(t_cont >= t_brake) and np.any(t_cont > t_brake))

    def _update_brake(self, sol: MPCSolution) -> None:
        """Deceleration of the backups: 90 % of what the MPC can command with its tube.

        The robust MPC's input bound is ``U ⊖ K Z``; a backup braking harder than its tightened
        ``a_min`` could not be tracked. The nominal filter uses 90 % of ``a_min``. The
        accelerating backups use 90 % of the tightened ``a_max`` in the same way.
        """
        a_min = float(self.u_low[0])
        a_max = float(self.u_high[0])
        if self.config.robust and sol.constraints is not None:
            a_min = min(float(sol.constraints.u_lo[0]), -0.5)
            a_max = min(float(sol.constraints.u_hi[0]), a_max)
        self._a_brake = 0.9 * a_min
        self._a_pass = 0.9 * max(a_max, 0.0)

    def _braking_input(
        self, perception: Perception, x: FloatArray, accel: float | None = None
    ) -> FloatArray:
        """Maximum braking with a lane-holding steering law (the last resort), physical (2,).

        ``accel`` replaces the maximum braking by another longitudinal command, m/s² (a
        continued maneuver the MPC cannot track, :meth:`_continue_pass`); clipped to the
        actuator limits like the steering.

        The heading it steers on is the perceived one minus the heading centre ``c`` of this
        step's tube Z (0 for the nominal filter or a centred W). A perception heading bias ``b``
        makes the residual one-signed sideways (``-v dt b`` per step), and the tube's error
        then settles at ``theta_hat - theta_bar = c ≈ b``, so ``theta_hat - c`` is the heading
        the car actually moves along. Steering the biased perceived heading to the lane's (as
        this law first did) turned the true heading away by ``b``: at strong noise
        (``b ≈ -0.15`` rad) a car braking at 16 m/s drifted 0.7 m sideways off the road.

        The lane it holds is the one the last verified backup ended in (the lane that was
        verified clear), else the nearest lane. Holding the nearest lane (as this law first
        did) steered a car that was more than half-way into the next lane, mid-pass, into
        that lane and onto the slower car in it (shielded evaluation, seed 1000096 of the
        training-seed-2 run: a rear-end collision at 8.6 m/s after 2 s of braking).
        """
        delta = self._lane_steer(perception, x, self._heading_bias, self._safe_lane_d)
        a = self.u_low[0] if accel is None else accel
        return np.clip(np.array([a, delta]), self.u_low, self.u_high)

    def _lane_steer(
        self, perception: Perception, x: FloatArray, heading_bias: float, d_target: float | None
    ) -> float:
        """Lane-holding steering at state ``x``, rad (unclipped).

        ``atan(L kappa) - 0.8 (theta - bias - theta_road) - 0.05 (d - d_lane)``: the road's
        curvature, the heading error to the road (``bias`` subtracted from the heading) and
        the offset to the lane nearest ``d_target`` (the car's own offset when ``None``).
        """
        road = perception.road
        s, d = road.reference.to_frenet(x[:2])
        _, _, th_ref, kappa = road.reference.evaluate(s)
        offsets = np.asarray(road.lane_offsets)
        d_lane = offsets[np.argmin(np.abs(offsets - (d if d_target is None else d_target)))]
        err = float(np.angle(np.exp(1j * (x[3] - heading_bias - th_ref))))
        return float(np.arctan(self.model.wheelbase * kappa) - 0.8 * err - 0.05 * (d - d_lane))

    def _commit(self, x: FloatArray, u: FloatArray, theta_ref: float | None = None) -> None:
        self._prev_theta_ref = float(x[3]) if theta_ref is None else float(theta_ref)
        self._prev_x = x
        self._prev_u = u
        self._step += 1

    def _emergency(
        self,
        perception: Perception,
        x: FloatArray,
        target: FloatArray | None,
        invalid: bool,
        timings: dict[str, float],
        t_start: float,
        occ: Occupancy,
        W: DisturbanceBound,
        reason: str,
    ) -> FilterResult:
        """Maximum braking with a lane-holding steering law (the last resort)."""
        u = self._braking_input(perception, x)
        self._commit(x, u)
        self._cont = None
        self._solved.clear()
        timings["total"] = time.perf_counter() - t_start
        return FilterResult(
            u=u,
            u_policy=target,
            status="infeasible",
            reason=reason,
            invalid_action=invalid,
            timings=timings,
            plan=self._plan,
            backup=self._backup,
            occupancy=occ,
            W=W,
        )


def replace_config(config: ShieldConfig, **changes: Any) -> ShieldConfig:
    """A copy of ``config`` with fields replaced (validated)."""
    return replace(config, **changes)
