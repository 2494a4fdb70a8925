"""Configuration of the shield core: :class:`ShieldConfig` and its option groups.

Every option that changes what the filter does is a field here, with the value that runs by
default; the filter reads the plant (control period, wheelbase, actuator limits) from the env
and nothing else. The option groups are

* :class:`MPCOptions` (``ShieldConfig.mpc``): the shield's settings of the (tube) MPC, combined
  with the plant and the sensor accuracy into a
  :class:`~safe_tube_env.control.mpc.MPCConfig` by :meth:`ShieldConfig.mpc_config`;
* :class:`~safe_tube_env.learning.GPConfig` (``ShieldConfig.gp``), default :data:`SHIELD_GP`;
* :class:`~safe_tube_env.prediction.PredictionConfig` (``ShieldConfig.prediction``), resolved by
  :meth:`ShieldConfig.prediction_config`;
* :class:`~safe_tube_env.planning.PlannerConfig` (``ShieldConfig.planner``), whose acceleration
  limits :meth:`ShieldConfig.planner_config` clamps to ``planner_accel_fraction`` of the
  actuator box;
* the decision ladder's order (``ShieldConfig.ladder``, :mod:`safe_tube_env.shield.rules`).
"""

from __future__ import annotations

import itertools
from dataclasses import asdict, dataclass, field, fields, replace
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from safe_tube_env.control.mpc import MPCConfig
from safe_tube_env.geometry import IrisOptions
from safe_tube_env.learning import GPConfig
from safe_tube_env.planning import PlannerConfig
from safe_tube_env.prediction import PredictionConfig

__all__ = [
    "BACKUP_MODES",
    "LADDER",
    "LANE_HEADING_ERROR",
    "LANE_YAW_RATE",
    "PAPER_PIPELINE",
    "RULE_NAMES",
    "SHIELD_GP",
    "W_FRAMES",
    "MPCOptions",
    "ShieldConfig",
    "replace_config",
]

LANE_YAW_RATE = 0.25
"""Yaw-rate bound of a car on a lane relative to its lane, rad/s (the prediction's
``lane_yaw_rate`` when ``ShieldConfig.prediction`` is ``None``). SafeTube-v0's traffic follows its
lanes, whose own yaw rate reaches 0.28 rad/s (18 m/s on a 60 m radius); 0.25 rad/s on top admits
a lane change with a lateral acceleration up to ``0.25 v`` (2.5 m/s² at 10 m/s: a 4 m change in
about 3 s with a quintic profile). A sharper cut-in is outside the model, as it is for the
long-term envelope of the backup check, which holds each car in its lane."""

LANE_HEADING_ERROR = 0.06
"""Bound of a lane-matched car's heading relative to its lane, rad (the prediction's
``lane_heading_error`` when ``ShieldConfig.prediction`` is ``None``). SafeTube-v0's traffic stays
within 0.042 rad of its lane's heading (``benchmarks/traffic_heading.py``); the perceived heading
is off by up to ``sensor_accuracy[3]`` (0.1 rad at paper noise), so for a car in its lane the lane
is the sharper source of its heading."""

BACKUP_MODES: tuple[str, ...] = ("policy", "always", "never")
"""The choices of :attr:`ShieldConfig.accelerating_backups`: on the steps with a policy
command, on every step, on none."""

W_FRAMES: tuple[str, ...] = ("heading", "global")
"""The choices of :attr:`MPCOptions.W_frame`."""

RULE_NAMES: tuple[str, ...] = (
    "accept",
    "track_backup",
    "plan_rescue",
    "continue_maneuver",
    "brake_in_lane",
)
"""The rules of the decision ladder (:mod:`safe_tube_env.shield.rules`)."""

LADDER: tuple[str, ...] = RULE_NAMES
"""The default order of the decision ladder: accept the candidate, track the committed backup,
rescue with the plan, continue the committed maneuver, brake in lane."""

SHIELD_GP = GPConfig(
    prior_halfwidth=(0.03, 0.05, 0.05, 0.006),
    noise_var_bounds=(1e-8, 10.0),
    calibration="conformal",
    calibration_level=0.9975,
    calibration_scores="per_output",
)
"""The shield's disturbance GP (``ShieldConfig.gp``'s default).

* ``prior_halfwidth``: the heading-frame residual box ``[lon, lat, v, theta]`` per 0.05 s step
  (m, m, m/s, rad) used until 20 transitions are in the window: the car's odometry and actuator
  specification;
* ``calibration="conformal"``: the perceived residual is time-correlated (a slowly drifting
  perception bias), so the ``c sigma`` box alone under-covers; the online conformal quantile
  restores the coverage;
* ``calibration_level=0.9975`` per output: the four outputs together at least 0.99
  (Bonferroni), the coverage of the joint residual the tube's premise needs;
* ``calibration_scores="per_output"``: one quantile per output, so that the heading outliers of
  a few hard-steering steps do not widen the speed and position bounds as well.
"""


@dataclass(frozen=True)
class MPCOptions:
    """The shield's settings of the (tube) MPC.

    :meth:`ShieldConfig.mpc_config` builds the :class:`~safe_tube_env.control.mpc.MPCConfig`
    from these, the plant (control period ``dt``, wheelbase, actuator limits ``a_min``, ``a_max``,
    ``delta_max``) and the sensor accuracy (``perception_error`` from its position halfwidths,
    ``perception_heading_error`` from its heading halfwidth); the other MPCConfig fields keep
    their defaults. The meaning of each field is MPCConfig's.

    Parameters
    ----------
    W_frame : {"heading", "global"}
        Frame of the disturbance box W: the reference heading frame ``[lon, lat, v, theta]``
        (default) or the global ``[p_x, p_y, v, theta]``.
    w_quantum_ratio : float or None
        Relative quantization of W for the tube cache (default 1.25).
    speed_quantum : float
        Speed quantization of the tube cache, m/s (default 1.0).
    v_floor : float
        Lowest linearization speed of the tube's gain, m/s (default 8.0).
    nominal_heading_error : float or None
        Largest heading offset of the nominal start from the reference's, rad (default 0.05);
        ``None``: the nominal starts at the perceived heading.
    lookahead_time : float
        Drift look-ahead of the position constraints, s (default 0.5).
    """

    W_frame: str = "heading"
    w_quantum_ratio: float | None = 1.25
    speed_quantum: float = 1.0
    v_floor: float = 8.0
    nominal_heading_error: float | None = 0.05
    lookahead_time: float = 0.5

    def __post_init__(self) -> None:
        if self.W_frame not in W_FRAMES:
            raise ValueError(f"W_frame must be one of {W_FRAMES}, got {self.W_frame!r}")


@dataclass(frozen=True)
class ShieldConfig:
    """Configuration of the safety filter (DESIGN §2-§5).

    Parameters
    ----------
    robust : bool
        Tube MPC with the GP-learned (or oracle) W (default); ``False`` gives the nominal filter
        (``Z = {0}``).
    sensor_accuracy : tuple of 4 floats
        The localization and perception specification of the car, halfwidths on
        ``[p_x, p_y, v, theta]`` (m, m, m/s, rad); default ``(0.2, 0.2, 0.2, 0.1)``, the bound of
        the env's ``"paper"`` noise preset. It sets the perception-error set N that tightens the
        position constraints, the initial uncertainty box of the prediction and the long-term
        envelope's perception error. With a stronger noise preset set it to that preset's
        ``perception`` bound (``NOISE_PRESETS[name].perception``): an under-stated heading error
        lets the shield turn a wrongly perceived heading to the road's.
    mpc : MPCOptions or MPCConfig
        The MPC's settings (default ``MPCOptions()``); an ``MPCConfig`` is used as given (the
        plant and sensor fields included).
    planner : PlannerConfig
        Frenet planner parameters (default ``PlannerConfig()``); its acceleration limits are
        clamped by ``planner_accel_fraction``.
    planner_accel_fraction : float
        The planner's acceleration limits are clamped to this fraction of the actuator limits,
        ``[max(planner.a_min, f a_min), min(planner.a_max, f a_max)]`` (default 0.9): plans the
        car can follow with a margin for the tube's feedback.
    prediction : PredictionConfig or None
        Obstacle model; ``None`` (default) uses ``PredictionConfig(state_uncertainty =
        sensor_accuracy, lane_yaw_rate =`` :data:`LANE_YAW_RATE` ``, lane_heading_error =``
        :data:`LANE_HEADING_ERROR` ``)`` (:meth:`prediction_config`).
    gp : GPConfig
        Disturbance GP parameters (default :data:`SHIELD_GP`).
    iris : IrisOptions
        IRIS options (default ``IrisOptions()``).
    oracle_W : tuple or None
        Evaluation only: a fixed bound of the one-step residual of the perceived state (the
        true bound, computed from the env's noise model), used instead of the GP, in the MPC's
        W frame (default ``None``: the GP). Either 4 symmetric halfwidths, or a speed-banded
        table: rows ``(v_hi, h_1, h_2, h_3, h_4)`` sorted by ``v_hi`` (m/s), row ``j`` bounding
        the residual for true speeds in ``[v_hi_{j-1}, v_hi_j]`` (``v_hi_{-1} = 0``); the filter
        takes the componentwise maximum of the rows whose band meets ``[v̂ - 1, v̂ + 1]`` m/s
        (``v̂`` the perceived speed; the last row beyond).
    replan_every : int
        Frenet re-planning period, control steps (default 2).
    n_required_points : int
        Number of reference points (at the MPC's grid, from ``t = dt``) that IRIS keeps inside
        the region (default 3).
    iris_range : float
        Half-size of the square IRIS domain around the ego, m (default 50).
    iris_windows : tuple of float
        Times after the perception, s, that split the MPC horizon into the time windows of
        IRIS's obstacles (default ``(0.1, 0.2)``, the prediction's steps): each car is one
        obstacle per window (the convex hull of its predicted sets over the window), and a face
        of the region constrains only the MPC steps whose sampling interval overlaps the window
        of an obstacle it separates (:func:`~safe_tube_env.shield.region.iris_region`). Times at
        or beyond the horizon are ignored; ``()`` gives one time-invariant region.
    backup_check : bool
        Verify a backup from the candidate's next state (model-predictive shielding, DESIGN §5;
        default on). Off, the candidate is applied with the MPC's own status.
    obstacle_brake : float
        Largest deceleration of the other cars in the backup check's long-term envelope, m/s²
        (RSS's ``a_max,brake``; default 6.0). See :mod:`safe_tube_env.backup_envelope`.
    rest_horizon : float
        A backup's rest pose must stay clear of the other cars' envelopes until this many
        seconds after the perception time (at least until the backup stops), s (default 10).
    cruise_times : tuple of float
        Keep-speed phases of the *pass, then brake* backups, s, tried in order when braking at
        once is not verified (default ``(1, 2, 3)``); each at most the planner's horizon. ``()``
        gives braking-only backups.
    correction_penalty : float
        Weight of the shield's correction ``|u_applied - u_policy|²`` (normalized) subtracted
        from the reward by the wrapper (default 0: off).
    plan_rescue : bool
        Enables the ladder's ``plan_rescue`` rule (default on): when the policy's candidate is
        refused and the committed backup is lost, apply the candidate that tracks the Frenet plan
        if its own backup verifies. The full-stack agents (no policy command) are unaffected:
        their candidate already tracks the plan.
    accelerating_backups : {"policy", "always", "never"}
        When the *accelerate, then brake* backups are tried after the keep-speed ones:
        accelerate at 90 % of the MPC's tightened ``a_max`` for each of ``cruise_times`` (up to
        the planner's ``v_max``), then brake. ``"policy"`` (default): on the steps with a policy
        command; ``"always"``: also for the full-stack agents; ``"never"``: keep-speed backups
        only.
    untrackable_continuation : bool
        When the committed backup still verifies but the MPC cannot track it, try the
        ``continue_maneuver`` rule before braking in lane, and drive a continuation the MPC
        cannot track with the maneuver's acceleration and the lane-holding steering (default on).
    checked_last_resort : bool
        The last resort (braking at the actuator limit when no backup can be tracked) plans its
        braking toward the last verified backup's end lane (reached at the stop) and toward the
        nearest lane, checks both against the occupancy, follows the first clear one (else the
        less bad) with its steering law, and commits that plan as the backup
        (:func:`~safe_tube_env.shield.backups.last_resort_plan`). Off, it steers toward the end
        lane at once and commits braking toward the nearest lane. Default on.
    least_bad_continuation : bool
        When braking at the limit and continuing the committed maneuver both meet the predicted
        occupancy, continue if that is the less bad of the two
        (:func:`~safe_tube_env.shield.backups.less_bad`; default on).
    recursive_feasibility : bool
        Tube MPC only (``robust``), on the steps without a policy command (the full-stack
        agents): the main candidate ends its nominal on the reference (the terminal set); when
        the next step's QP is infeasible the filter solves the continuation of the last accepted
        solve (``docs/tube_mpc.md``; default on).
    continuation_follows_plan : bool
        The continuation's one-step extension accelerates toward the current plan's speed
        (within the tube's input set) instead of holding the last reference speed (default on,
        :func:`~safe_tube_env.shield.candidate.continuation_reference`); off, a chain of
        continuations never speeds up.
    plan_consistency : bool
        When no new Frenet candidate is feasible, keep the previous plan if the part of it still
        ahead is clear of the new prediction (default on); off, the planner's emergency plan
        replaces it.
    plan_keep_min : float
        Shortest remainder of the previous plan that may be kept, s (default 2.0).
    plan_tube_margins : bool
        The planner checks its candidates with the footprint the tube MPC will constrain: grown
        by the tube's position extent and the sweep over the footprint constraint's heading range
        (default on); off, grown by the perception error only.
    hold_beside_in_lane : bool
        Hold the cars beside the ego in another lane (same way, footprints at least 1 m apart
        sideways) in their lanes for the planner and the backup check (default on); IRIS and
        the MPC keep their sound short-term sets.
    plan_continuity : bool
        Continue the previous Frenet plan while the car follows it
        (:func:`~safe_tube_env.planning.replan.replan_start`) and start the nominal at that plan's
        heading when it moves at 2 m/s or more; a fresh plan starts at zero acceleration
        (default on). Off, every plan starts from the perceived state at the road's heading and
        the commanded acceleration.
    fresh_start_on_road : bool
        A fresh plan (the car left the previous one) starts with the car driving along the road
        at its offset, at zero lateral acceleration relative to the road (default on,
        :func:`~safe_tube_env.shield.plan.fresh_start`). Off, the car is taken to drive straight:
        in a bend the plan then starts with a lateral acceleration ``-v^2 kappa`` toward the
        outside (the behaviour of 0.1.0).
    following_distance : bool
        With ``backup_check``: the planner rejects candidates that close in on a car ahead
        beyond the distance from which a braking backup stays clear of that car braking at
        ``obstacle_brake`` (RSS's safe longitudinal distance,
        :mod:`safe_tube_env.planning.following`; default on). Off, the planner keeps only clear
        of the nominal prediction, and the backup check refuses the plans that come closer.
    lane_change_backups : bool
        Also try the backups that brake along the current plan's lane change, toward its target
        offset, for a candidate that tracks the plan (default on). Off, every backup brakes
        toward the nearest lane centre (or holds its offset below 10 m of stopping distance).
    nonnegative_speed : bool
        Clamp the perceived speed at 0 m/s, since the plant never reverses (default on).
    course_heading : bool
        The lane-holding steering of the last resort and of the unverified continuations steers
        on the perceived heading minus its bias measured against the car's motion over the last
        second (:func:`~safe_tube_env.shield.course.course_heading_bias`; default on). Off, or
        while the car has moved less than 3 m, minus the tube's heading centre: with a cold GP
        (its prior box is centred) a perception heading bias ``b`` then turns the true heading
        by ``-b`` and the car drifts ``16 b`` m off its lane centre.
    ladder : tuple of str
        The order in which the decision ladder's rules are tried, every name of
        :data:`RULE_NAMES` once with ``"brake_in_lane"`` last (default :data:`LADDER`).
    fault_hold : float
        How long an obstacle that drops out of the perception, or whose perceived state is not
        finite, is replaced by its last good perception with its reachable set grown over the
        gap, s (default 1.0); 0 forgets it at once.
    w_input_memory : int
        With an input-conditioned GP (``gp.input_features``): the W of a step is the hull of
        the GP's box over the inputs the step may apply, the last solve's nominal inputs shifted
        by one step and the inputs applied over the last ``w_input_memory`` steps (default 5,
        0.25 s; at least 1). A longer memory covers a switch back to a recent mode (braking
        after accelerating) at the price of a wider W after every change of input.
    """

    robust: bool = True
    sensor_accuracy: tuple[float, float, float, float] = (0.2, 0.2, 0.2, 0.1)
    mpc: MPCOptions | MPCConfig = field(default_factory=MPCOptions)
    planner: PlannerConfig = field(default_factory=PlannerConfig)
    planner_accel_fraction: float = 0.9
    prediction: PredictionConfig | None = None
    gp: GPConfig = SHIELD_GP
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
    checked_last_resort: bool = True
    recursive_feasibility: bool = True
    continuation_follows_plan: bool = True
    plan_consistency: bool = True
    plan_keep_min: float = 2.0
    plan_tube_margins: bool = True
    hold_beside_in_lane: bool = True
    plan_continuity: bool = True
    fresh_start_on_road: bool = True
    following_distance: bool = True
    lane_change_backups: bool = True
    nonnegative_speed: bool = True
    course_heading: bool = True
    ladder: tuple[str, ...] = LADDER
    fault_hold: float = 1.0
    w_input_memory: int = 5

    def __post_init__(self) -> None:
        acc = np.asarray(self.sensor_accuracy, dtype=float)
        if acc.shape != (4,) or not np.all(np.isfinite(acc)) or np.any(acc < 0):
            raise ValueError(
                f"sensor_accuracy must be 4 finite halfwidths >= 0, got {self.sensor_accuracy!r}"
            )
        if not isinstance(self.mpc, MPCOptions | MPCConfig):
            raise ValueError(f"mpc must be an MPCOptions or an MPCConfig, got {self.mpc!r}")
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
        f = self.planner_accel_fraction
        if not np.isfinite(f) or not 0.0 < f <= 1.0:
            raise ValueError(f"planner_accel_fraction must be in (0, 1], got {f!r}")
        ladder = tuple(self.ladder)
        if sorted(ladder) != sorted(RULE_NAMES) or ladder[-1] != "brake_in_lane":
            raise ValueError(
                f"ladder must name each of {RULE_NAMES} once, 'brake_in_lane' last, "
                f"got {self.ladder!r}"
            )
        object.__setattr__(self, "ladder", ladder)
        if (
            isinstance(self.w_input_memory, bool)
            or not isinstance(self.w_input_memory, int | np.integer)
            or self.w_input_memory < 1
        ):
            raise ValueError(f"w_input_memory must be an int >= 1, got {self.w_input_memory!r}")
        if not np.isfinite(self.fault_hold) or self.fault_hold < 0:
            raise ValueError(f"fault_hold must be a finite time >= 0 s, got {self.fault_hold!r}")

    def mpc_config(
        self, dt: float, wheelbase: float, u_low: ArrayLike, u_high: ArrayLike
    ) -> MPCConfig:
        """The MPC configuration the filter runs with.

        Parameters
        ----------
        dt : float
            Control period, s.
        wheelbase : float
            The controllers' nominal wheelbase, m.
        u_low, u_high : array_like, shape (2,)
            Actuator limits ``[a_min, -delta_max]`` and ``[a_max, delta_max]`` (m/s², rad).

        Returns
        -------
        MPCConfig
            ``mpc`` itself when it is an MPCConfig; else built from the plant, the sensor
            accuracy and the :class:`MPCOptions`.
        """
        if isinstance(self.mpc, MPCConfig):
            return self.mpc
        lo = np.asarray(u_low, dtype=float)
        hi = np.asarray(u_high, dtype=float)
        acc = self.sensor_accuracy
        return MPCConfig(
            dt=float(dt),
            wheelbase=float(wheelbase),
            a_min=float(lo[0]),
            a_max=float(hi[0]),
            delta_max=float(hi[1]),
            perception_error=(acc[0], acc[1]),
            perception_heading_error=float(acc[3]),
            **asdict(self.mpc),
        )

    def prediction_config(self) -> PredictionConfig:
        """The obstacle model the filter runs with (``prediction`` or its sensor default)."""
        if self.prediction is not None:
            return self.prediction
        return PredictionConfig(
            state_uncertainty=self.sensor_accuracy,
            lane_yaw_rate=LANE_YAW_RATE,
            lane_heading_error=LANE_HEADING_ERROR,
        )

    def planner_config(self, u_low: ArrayLike, u_high: ArrayLike) -> PlannerConfig:
        """The planner configuration the filter runs with: limits clamped to the actuators.

        ``u_low``, ``u_high`` (shape (2,)) are the actuator limits; the planner's ``a_min``,
        ``a_max`` (m/s²) become ``max(a_min, f u_low[0])`` and ``min(a_max, f u_high[0])`` with
        ``f = planner_accel_fraction``.
        """
        cp, f = self.planner, self.planner_accel_fraction
        return replace(
            cp,
            a_min=max(cp.a_min, f * float(np.asarray(u_low, dtype=float)[0])),
            a_max=min(cp.a_max, f * float(np.asarray(u_high, dtype=float)[0])),
        )


def replace_config(config: ShieldConfig, **changes: Any) -> ShieldConfig:
    """A copy of ``config`` with fields replaced (validated); unknown names are refused."""
    names = {f.name for f in fields(ShieldConfig)}
    unknown = sorted(set(changes) - names)
    if unknown:
        raise ValueError(f"unknown ShieldConfig fields {unknown}; the fields are {sorted(names)}")
    return replace(config, **changes)


PAPER_PIPELINE = ShieldConfig(
    backup_check=False,
    plan_rescue=False,
    untrackable_continuation=False,
    least_bad_continuation=False,
    accelerating_backups="never",
    following_distance=False,
)
"""The paper's pipeline without the model-predictive backup layer: prediction, Frenet plan,
IRIS, GP-learned ``W`` and the (tube) MPC, with no backup check and no continuation rules (the
``paper-tube`` and ``paper-nominal`` rows of ``safe-tube bench nominal-vs-tube``)."""
