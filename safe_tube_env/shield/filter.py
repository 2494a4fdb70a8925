"""The safety filter: prediction → Frenet plan → IRIS → GP bound W → tube MPC → safe action.

This is the pure core (no gymnasium) behind :class:`~safe_tube_env.wrappers.TubeMPCShield` and
the full-stack agents. One call of :meth:`SafetyFilter.project` runs, in order (DESIGN §2):

1. the GP update with the residual of the last transition (perceived states, applied input), and
   the disturbance box ``W = mu ± c sigma`` at the current state (or a fixed oracle box);
2. the two-stage prediction of the other cars (sound reachable boxes for 0.5 s, particles after);
3. the Frenet plan and the start of the MPC's nominal (:mod:`safe_tube_env.shield.plan`);
4. IRIS: a convex obstacle-free polygon around the perceived ego, clear of the predicted
   occupancy over the MPC horizon and the off-road area (:mod:`safe_tube_env.shield.region`);
5. the candidate: the tube MPC (or the nominal MPC) toward the policy's command, or pure plan
   tracking without one (:mod:`safe_tube_env.shield.candidate`);
6. the decision ladder (:mod:`safe_tube_env.shield.rules`): the candidate is accepted only if a
   backup from its nominal next state verifies (model-predictive shielding, DESIGN §5,
   :mod:`safe_tube_env.shield.backups`); else the committed backup is tracked, the plan rescues
   the step, the committed maneuver is continued, or the car brakes in lane;
7. the applied decision is committed to the episode state (:mod:`safe_tube_env.shield.state`).

Faults of the perception or the solver (:mod:`safe_tube_env.shield.faults`) are decisions too:
a non-finite ego state brakes in lane from the last good estimate, a bad or missing obstacle is
replaced by its last good perception with its reachable set grown over the gap, and a solver
exception brakes in lane.

The filter reads only the :class:`~safe_tube_env.perception.Perception` and its own past
commands, never the true state.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, replace
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from safe_tube_env.control.mpc import MPCConfig, NominalMPC, TubeMPC
from safe_tube_env.learning import DisturbanceBound, DisturbanceGP, state_residual
from safe_tube_env.perception import Perception
from safe_tube_env.planning import FrenetPlanner, PlannerConfig
from safe_tube_env.prediction import Occupancy, PredictionConfig, predict
from safe_tube_env.shield.backups import (
    backup_occupancy,
    brake_in_lane_input,
    brake_limits,
    braking_backup,
)
from safe_tube_env.shield.candidate import StepSolver, continuation_reference, solve_candidate
from safe_tube_env.shield.config import BACKUP_MODES, ShieldConfig
from safe_tube_env.shield.course import COURSE_WINDOW
from safe_tube_env.shield.faults import ObstacleCheck, ego_estimate, held_occupancy, track_obstacles
from safe_tube_env.shield.plan import PlanStep, plan_step
from safe_tube_env.shield.region import (
    OffroadCache,
    footprint_points,
    iris_region,
    reference,
    tube_corners,
)
from safe_tube_env.shield.rules import StepContext, decide
from safe_tube_env.shield.state import CommittedBackup, ShieldState
from safe_tube_env.shield.types import Decision, FilterResult, Setup

FloatArray = NDArray[np.float64]

__all__ = ["SafetyFilter"]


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
        Actuator limits ``[a_min, -delta_max]``, ``[a_max, delta_max]`` (m/s², rad).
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
        self.setup = Setup.build(config, dt, wheelbase, u_low, u_high)
        self.dt = self.setup.dt
        self.model = self.setup.model
        self.u_low = self.setup.u_low
        self.u_high = self.setup.u_high
        self._mpc: TubeMPC | NominalMPC | None = None
        self._planner: FrenetPlanner | None = None
        self._gp: DisturbanceGP | None = None
        self._offroad = OffroadCache()
        self.state = self._fresh_state()

    @property
    def mpc_config(self) -> MPCConfig:
        """The MPC configuration the filter runs with (:meth:`ShieldConfig.mpc_config`)."""
        return self.setup.mpc

    @property
    def planner_config(self) -> PlannerConfig:
        """The planner configuration the filter runs with (:meth:`ShieldConfig.planner_config`)."""
        return self.setup.planner

    @property
    def prediction_config(self) -> PredictionConfig:
        """The obstacle model the filter runs with (:meth:`ShieldConfig.prediction_config`)."""
        return self.setup.prediction

    def _fresh_state(self) -> ShieldState:
        return ShieldState(a_brake=0.9 * float(self.u_low[0]), a_pass=0.9 * float(self.u_high[0]))

    def reset(self) -> None:
        """Forget the episode: GP window, warm starts, plans and the committed backup."""
        self.state = self._fresh_state()
        self._offroad = OffroadCache()
        if self._mpc is not None:
            self._mpc.reset()
        if self._gp is not None:
            self._gp.reset()

    def solvers(self) -> tuple[TubeMPC | NominalMPC, FrenetPlanner, DisturbanceGP]:
        """The MPC, the planner and the GP, built on first use in the process that uses them."""
        if self._mpc is None:
            cls = TubeMPC if self.config.robust else NominalMPC
            self._mpc = cls(self.setup.mpc)
        if self._planner is None:
            self._planner = FrenetPlanner(self.setup.planner)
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
        return self.solvers()[2]

    # ------------------------------------------------------------------ one step
    def project(self, perception: Perception, u_policy: ArrayLike | None = None) -> FilterResult:
        """One filter step.

        Parameters
        ----------
        perception : Perception
            What the car perceives now.
        u_policy : array_like, shape (2,), or None
            The policy's physical command ``[a, delta]`` (m/s², rad); ``None`` tracks the Frenet
            plan (the full-stack agents). A non-finite or out-of-limits command is replaced by
            the plan tracking command and flagged.

        Returns
        -------
        FilterResult
        """
        t_start = time.perf_counter()
        timings: dict[str, float] = {}
        target, invalid = self._policy_command(u_policy)
        if not bool(np.all(np.isfinite(np.asarray(perception.ego, dtype=float)))):
            x_est, decision = self._ego_fault(perception)
            return self._finish(decision, x_est, None, target, invalid, timings, t_start)
        x = self._ego_state(perception)
        seen = track_obstacles(self.setup, perception, self.state.tracks)
        self.state.tracks = seen.tracks
        try:
            decision, step = self._decide(seen, x, target, timings)
        except Exception as err:  # a solver failure is a decision too (faults module)
            decision, step = self._solver_fault(seen.perception, x, err), None
        if seen.reason:
            why = f"{decision.status}: {decision.reason}" if decision.reason else decision.status
            decision = replace(decision, status="fault", reason=f"perception: {seen.reason}; {why}")
        result = self._finish(decision, x, step, target, invalid, timings, t_start)
        n_fresh = len(seen.fresh)
        result.held_obstacles = tuple(range(n_fresh, n_fresh + len(seen.held)))
        return result

    def _decide(
        self,
        seen: ObstacleCheck,
        x: FloatArray,
        target: FloatArray | None,
        timings: dict[str, float],
    ) -> tuple[Decision, Step]:
        """Steps 1-6 of the module docstring: the decision of the step, and what it ran on."""
        mpc, planner, gp = self.solvers()
        setup, state = self.setup, self.state
        perception = seen.perception
        accelerating = self._mode_on(self.config.accelerating_backups, target)

        t0 = time.perf_counter()
        W = self._learn_disturbance(x, gp)
        timings["gp"] = time.perf_counter() - t0

        t0 = time.perf_counter()
        horizon, dt_p = setup.planner.horizon, setup.planner.dt
        occ = predict(seen.fresh, horizon, dt_p, setup.prediction)
        occ = held_occupancy(setup, occ, seen.held, float(perception.time))
        timings["prediction"] = time.perf_counter() - t0

        t0 = time.perf_counter()
        terminal = self.config.recursive_feasibility and self.config.robust and target is None
        cont_ref = (
            continuation_reference(
                setup,
                perception,
                state.continuation,
                state.plan,
                perception.time,
                state.plan_time,
            )
            if terminal
            else None
        )
        cont_start = None if cont_ref is None else cont_ref[0][0]
        ps = plan_step(setup, planner, mpc, perception, x, W, occ, state, cont_start)
        timings["planning"] = time.perf_counter() - t0
        step = Step(ps, occ, W)
        plan_t = ps.plan.t + (ps.plan_time - perception.time)
        x_ref = reference(setup, plan_t, ps.plan.states(), ps.x_nom)

        t0 = time.perf_counter()
        try:
            required = self._required_points(
                perception, mpc, x_ref, W, None if cont_ref is None else cont_ref[0]
            )
            region, iris_status = iris_region(setup, perception, occ, required, self._offroad)
        except ValueError as err:  # seed in an obstacle: no certificate can be built
            timings["iris"] = time.perf_counter() - t0
            return self._region_failed(perception, x, ps, f"iris: {err}"), step
        timings["iris"] = time.perf_counter() - t0

        solver = StepSolver(setup, mpc, x, W, region, float(perception.time), timings)
        candidate = solve_candidate(solver, x_ref, target, state.continuation, cont_ref)

        t0 = time.perf_counter()
        if candidate.solution.status == "ok":
            state.a_brake, state.a_pass = brake_limits(setup, candidate.solution)
        check = backup_occupancy(
            setup, perception, occ, state.backup, state.a_brake, state.a_pass, accelerating
        )
        ctx = StepContext(
            setup,
            perception,
            x,
            ps.x_nom,
            ps.heading_bias,
            W,
            occ,
            check,
            candidate,
            target,
            ps.plan,
            state.backup,
            solver,
            iris_status,
        )
        decision = decide(ctx, self.config.ladder)
        timings["backup"] = time.perf_counter() - t0
        state.prev_theta_ref = float(candidate.x_ref[0, 3])
        return decision, step

    # ------------------------------------------------------------------ stages
    def _ego_state(self, perception: Perception) -> FloatArray:
        """The perceived ego state; with ``nonnegative_speed`` its speed clamped at 0 m/s.

        A car's speed is never negative (the plant does not reverse): a perceived negative speed
        is perception error, and 0 is nearer the truth (the nominal MPC, whose first state is the
        perceived one, has no feasible input at a standstill with a perceived negative speed).
        """
        x = np.asarray(perception.ego, dtype=float).copy()
        if self.config.nonnegative_speed:
            x[2] = max(float(x[2]), 0.0)
        return x

    def _policy_command(self, u_policy: ArrayLike | None) -> tuple[FloatArray | None, bool]:
        """The policy's command if it is valid (finite, inside the limits), and whether not."""
        if u_policy is None:
            return None, False
        up = np.asarray(u_policy, dtype=float).reshape(-1)
        tol = 1e-9
        if up.shape != (2,):
            return None, True
        # the two entries as floats: the checks of np.isfinite and of up < u_low - tol,
        # up > u_high + tol, without the array operations
        a, d = float(up[0]), float(up[1])
        lo, hi = self.u_low, self.u_high
        if (
            not (math.isfinite(a) and math.isfinite(d))
            or a < float(lo[0]) - tol
            or d < float(lo[1]) - tol
            or a > float(hi[0]) + tol
            or d > float(hi[1]) + tol
        ):
            return None, True
        return up, False

    @staticmethod
    def _mode_on(mode: str, target: FloatArray | None) -> bool:
        """Whether a :data:`~safe_tube_env.shield.config.BACKUP_MODES` option applies."""
        assert mode in BACKUP_MODES
        return mode == "always" or (mode == "policy" and target is not None)

    def _learn_disturbance(self, x: FloatArray, gp: DisturbanceGP) -> DisturbanceBound:
        """GP update with the last transition's residual, then the box W at ``x`` (DESIGN §4).

        Crawling transitions (perceived speed under 0.5 m/s, or a prediction clamped at the
        stop) are perception error and the stop clamp, not a disturbance of the motion.
        """
        st = self.state
        if st.prev_x is not None and st.prev_u is not None and self.config.oracle_W is None:
            pred = self.model.step(st.prev_x, st.prev_u, self.dt)
            if pred[2] > 0.0 and st.prev_x[2] >= 0.5:
                gp.update(st.prev_x, self._to_w_frame(state_residual(x, pred)), st.prev_u)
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
        if gp.config.conditions_on_input:
            return gp.bound(x, self._anticipated_inputs())
        return gp.bound(x)

    def _anticipated_inputs(self) -> FloatArray:
        """The inputs this step may apply, (k, 2): the inputs applied over the last
        ``w_input_memory`` steps and the last solve's nominal inputs shifted by one step (its
        plan for this step and the rest of its horizon); zero before the first step. An
        input-conditioned GP issues W as the hull over them, so that the one box serves the
        whole horizon of the tube."""
        st = self.state
        rows = [np.asarray(u, dtype=float) for u in st.recent_u]
        if st.prev_ubar is not None and len(st.prev_ubar) > 1:
            rows.extend(np.asarray(st.prev_ubar[1:], dtype=float))
        if not rows:
            return np.zeros((1, 2))
        u = np.vstack(rows)
        u = np.clip(u[np.all(np.isfinite(u), axis=1)], self.u_low, self.u_high)
        return u if len(u) else np.zeros((1, 2))

    def _to_w_frame(self, r: FloatArray) -> FloatArray:
        """A residual (4,) in the MPC's W frame (the heading frame of the last reference)."""
        if self.setup.mpc.W_frame == "global":
            return r
        c, s = np.cos(self.state.prev_theta_ref), np.sin(self.state.prev_theta_ref)
        return np.array([c * r[0] + s * r[1], -s * r[0] + c * r[1], r[2], r[3]])

    def _required_points(
        self,
        perception: Perception,
        mpc: TubeMPC | NominalMPC,
        x_ref: FloatArray,
        W: DisturbanceBound,
        cont_x_ref: FloatArray | None,
    ) -> FloatArray:
        """IRIS's required points, (k, 2), m: reference points, footprint corners, continuation.

        The first ``n_required_points`` reference points of the step's reference ``x_ref``
        (N + 1, 4), then the corners the MPC's first and last footprint constraints need
        (:func:`~safe_tube_env.shield.region.footprint_points`), then, with a continuation
        (its reference ``cont_x_ref``, (N + 1, 4)), the footprint corners of the
        continuation's new last pose ``cont_x_ref[N]`` with its tube: the pose the
        continuation's terminal constraint puts its nominal on, which this step's region must
        hold for the continuation to stay feasible (``docs/tube_mpc.md``, step 3).
        """
        setup = self.setup
        k_req = min(self.config.n_required_points, setup.mpc.horizon)
        required = np.concatenate(
            (x_ref[1 : 1 + k_req, :2], footprint_points(setup, perception, mpc, x_ref, W))
        )
        if cont_x_ref is None:
            return required
        cont = self.state.continuation
        assert cont is not None and cont.solution.tube is not None
        end = cont_x_ref[setup.mpc.horizon]
        corners = tube_corners(setup, perception, cont.solution.tube, end[:2], float(end[3]))
        return np.concatenate((required, corners.reshape(-1, 2)))

    def _region_failed(
        self, perception: Perception, x: FloatArray, ps: PlanStep, reason: str
    ) -> Decision:
        """Braking in lane when no region can be built (the seed lies in an obstacle)."""
        st = self.state
        u = brake_in_lane_input(self.setup, perception, x, ps.heading_bias, st.backup.lane_d)
        st.prev_theta_ref = float(x[3])
        return Decision(
            rule="region_failed",
            status="infeasible",
            reason=reason,
            u=u,
            solution=None,
            region=None,
            x_ref=None,
            backup=st.backup,
        )

    def _ego_fault(self, perception: Perception) -> tuple[FloatArray, Decision]:
        """Braking in lane from the last good ego estimate (the perceived ego is not finite).

        The estimate is :func:`~safe_tube_env.shield.faults.ego_estimate`; without one (a fault
        on the first step) the car brakes straight at the actuator limit. The braking is
        committed as the backup, and the next step learns no GP residual from the estimate.
        """
        st, setup = self.state, self.setup
        x_est = ego_estimate(setup, st)
        if x_est is None:
            u = np.clip(np.array([setup.u_low[0], 0.0]), setup.u_low, setup.u_high)
            reason = "perception: ego state not finite, no earlier estimate: braking straight"
            x_used, backup = np.full(4, np.nan), st.backup
        else:
            u = brake_in_lane_input(setup, perception, x_est, st.heading_bias, st.backup.lane_d)
            reason = "perception: ego state not finite: braking in lane from the last estimate"
            x_used, backup = x_est, braking_backup(setup, perception, x_est, st.backup.lane_d)
        return x_used, self._fault_decision("ego_fault", reason, u, backup)

    def _solver_fault(self, perception: Perception, x: FloatArray, err: Exception) -> Decision:
        """Braking in lane from the perceived state when a solver raised.

        The MPC's plan memory is cleared (a solve was interrupted); the braking is committed as
        the backup.
        """
        st, setup = self.state, self.setup
        if self._mpc is not None:
            self._mpc.reset()
        u = brake_in_lane_input(setup, perception, x, st.heading_bias, st.backup.lane_d)
        backup = braking_backup(setup, perception, x, st.backup.lane_d)
        reason = f"solver: {type(err).__name__}: {err}: braking in lane"
        return self._fault_decision("solver_fault", reason, u, backup)

    @staticmethod
    def _fault_decision(rule: str, reason: str, u: FloatArray, backup: CommittedBackup) -> Decision:
        return Decision(
            rule=rule,
            status="fault",
            reason=reason,
            u=u,
            solution=None,
            region=None,
            x_ref=None,
            backup=backup,
        )

    def _finish(
        self,
        decision: Decision,
        x: FloatArray,
        step: Step | None,
        target: FloatArray | None,
        invalid: bool,
        timings: dict[str, float],
        t_start: float,
    ) -> FilterResult:
        """Commit the applied decision to the episode state; the step's result.

        ``step`` is ``None`` for a fault decision made before the step's plan and prediction
        (the plan is kept, nothing is learnt from the step).
        """
        st = self.state
        if step is not None:
            st.plan, st.plan_time = step.plan.plan, step.plan.plan_time
            st.heading_bias = step.plan.heading_bias
        if decision.solution is None and decision.rule != "region_failed":
            st.prev_theta_ref = float(x[3]) if np.isfinite(x[3]) else st.prev_theta_ref
        finite = bool(np.all(np.isfinite(x)))
        st.prev_x = x if finite and decision.rule != "ego_fault" else None
        if st.prev_x is None:
            st.course_poses = ()
        else:
            kept_poses = st.course_poses[max(0, len(st.course_poses) - COURSE_WINDOW + 2) :]
            st.course_poses = (*kept_poses, np.asarray(x, dtype=float)[[0, 1, 3]].copy())
        st.prev_u = decision.u
        memory = self.config.w_input_memory
        kept = st.recent_u[max(0, len(st.recent_u) - memory + 1) :]
        st.recent_u = (*kept, np.asarray(decision.u, dtype=float).copy())
        sol = decision.solution
        st.prev_ubar = None if sol is None else np.asarray(sol.ubar, dtype=float).copy()
        st.ego = x if finite else st.ego
        st.step += 1
        st.backup = decision.backup
        st.continuation = decision.continuation
        if decision.brake_limits is not None:
            st.a_brake, st.a_pass = decision.brake_limits
        timings["total"] = time.perf_counter() - t_start
        region = decision.region
        W = None if step is None else step.W
        result = FilterResult(
            u=decision.u,
            u_policy=target,
            status=decision.status,
            reason=decision.reason,
            invalid_action=invalid,
            timings=timings,
            mpc=decision.solution,
            plan=st.plan,
            backup=st.backup.trajectory,
            occupancy=None if step is None else step.occupancy,
            W=W if (self.config.robust or region is None) else None,
            x_ref=decision.x_ref,
            rule=decision.rule,
        )
        if region is not None:
            result.iris_A = region.polytope.A
            result.iris_b = region.polytope.b
            result.iris_face_steps = region.face_steps
        return result


@dataclass(frozen=True)
class Step:
    """What a step's decision ran on: its plan, prediction (fresh and held obstacles) and W."""

    plan: PlanStep
    occupancy: Occupancy
    W: DisturbanceBound
