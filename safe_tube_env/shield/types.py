"""Values of the shield core: trajectories, regions, decisions, certificates and results.

Statuses of a step (:data:`STATUSES`, DESIGN §4-§5):

* ``ok``: the candidate (the policy's command, or the plan tracking of the full-stack agents)
  was verified and applied;
* ``fallback``: the candidate was refused and a verified alternative is applied (the committed
  backup, or the plan with its own verified backup), or the MPC fell back to its shifted plan;
* ``infeasible``: no verified option was left; the committed maneuver is continued or the car
  brakes in lane (unverified);
* ``fault``: the perception or the solver failed on this step (a non-finite state, a solver
  exception); the step's decision is made from the last good perception.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from safe_tube_env.backup_envelope import EnvelopeModel
from safe_tube_env.control.mpc import MPCConfig, MPCSolution
from safe_tube_env.dynamics import KinematicBicycle
from safe_tube_env.geometry import HPolytope
from safe_tube_env.learning import DisturbanceBound
from safe_tube_env.planning import Plan, PlannerConfig
from safe_tube_env.prediction import Occupancy, PredictionConfig
from safe_tube_env.shield.config import ShieldConfig

if TYPE_CHECKING:  # the state module builds on these types
    from safe_tube_env.shield.state import CommittedBackup

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]

__all__ = [
    "STATUSES",
    "Certificate",
    "Continuation",
    "Decision",
    "FilterResult",
    "FreeRegion",
    "Setup",
    "Trajectory",
]

STATUSES: tuple[str, ...] = ("ok", "fallback", "infeasible", "fault")
"""The statuses of a filter step (module docstring)."""


@dataclass(frozen=True)
class Setup:
    """What the filter runs with: the configuration, resolved against the plant.

    Attributes
    ----------
    config : ShieldConfig
    dt : float
        Control period, s.
    model : KinematicBicycle
        The controllers' nominal model (its wheelbase, m).
    u_low, u_high : ndarray, shape (2,)
        Actuator limits ``[a_min, -delta_max]``, ``[a_max, delta_max]`` (m/s², rad).
    mpc : MPCConfig
        :meth:`ShieldConfig.mpc_config`.
    planner : PlannerConfig
        :meth:`ShieldConfig.planner_config` (the plans' configuration).
    prediction : PredictionConfig
        :meth:`ShieldConfig.prediction_config`.
    envelope : EnvelopeModel
        The backup check's long-term envelope (sensor accuracy, ``obstacle_brake``).
    """

    config: ShieldConfig
    dt: float
    model: KinematicBicycle
    u_low: FloatArray
    u_high: FloatArray
    mpc: MPCConfig
    planner: PlannerConfig
    prediction: PredictionConfig
    envelope: EnvelopeModel

    @classmethod
    def build(
        cls, config: ShieldConfig, dt: float, wheelbase: float, u_low: ArrayLike, u_high: ArrayLike
    ) -> Setup:
        """Resolve ``config`` for a plant (control period ``dt`` s, wheelbase m, limits)."""
        lo = np.asarray(u_low, dtype=float)
        hi = np.asarray(u_high, dtype=float)
        prediction = config.prediction_config()
        acc = config.sensor_accuracy
        envelope = EnvelopeModel(
            position_accuracy=max(acc[0], acc[1]),
            speed_accuracy=acc[2],
            heading_accuracy=acc[3],
            brake=config.obstacle_brake,
            pieces=prediction.splits,
        )
        return cls(
            config=config,
            dt=float(dt),
            model=KinematicBicycle(wheelbase),
            u_low=lo,
            u_high=hi,
            mpc=config.mpc_config(dt, wheelbase, lo, hi),
            planner=config.planner_config(lo, hi),
            prediction=prediction,
            envelope=envelope,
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
        ``[p_x, p_y, v, theta]`` samples (m, m, m/s, rad; heading unwrapped along the
        trajectory).
    """

    t0: float
    dt: float
    states: FloatArray

    def sample(self, t: ArrayLike) -> FloatArray:
        """States at absolute times ``t`` (linear interpolation, held at both ends), (..., 4)."""
        tau = (np.asarray(t, dtype=float) - self.t0) / self.dt
        grid = np.arange(len(self.states), dtype=float)
        cols = [np.interp(tau, grid, self.states[:, j]) for j in range(4)]
        out = np.empty((*np.shape(cols[0]), 4))  # np.stack(cols, axis=-1), without its overhead
        for j in range(4):
            out[..., j] = cols[j]
        return out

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
        sampling interval ``[t_k - dt, t_k + dt]``
        (:func:`~safe_tube_env.shield.region.iris_region`).
    """

    polytope: HPolytope
    face_steps: BoolArray

    @classmethod
    def everywhere(cls, polytope: HPolytope, horizon: int) -> FreeRegion:
        """``polytope`` constraining every one of the ``horizon + 1`` MPC steps."""
        return cls(polytope, np.ones((horizon + 1, polytope.n_constraints), dtype=bool))


@dataclass(frozen=True)
class Continuation:
    """An accepted plan-tracking solve, kept so that the next step can continue it.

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
class Decision:
    """What one rule of the decision ladder decided (:mod:`safe_tube_env.shield.rules`).

    Attributes
    ----------
    rule : str
        The rule that made it (a name of :data:`~safe_tube_env.shield.config.RULE_NAMES`, or
        ``"region_failed"``, ``"ego_fault"``, ``"solver_fault"`` for the decisions made before
        the ladder).
    status : str
        One of :data:`STATUSES`.
    reason : str
        Why the step is not ``ok`` (empty when it is, or the IRIS status).
    u : ndarray, shape (2,)
        The physical input ``[a, delta]`` to apply (m/s², rad), inside the actuator limits.
    solution : MPCSolution or None
        The MPC solution whose nominal the certificate reports; its ``u`` is ``u``.
    region : FreeRegion or None
        The region ``solution`` was solved in.
    x_ref : ndarray, shape (N + 1, 4), or None
        The reference ``solution`` tracked.
    backup : CommittedBackup
        The committed backup after this step (:class:`~safe_tube_env.shield.state.CommittedBackup`).
    continuation : Continuation or None
        The solve the next step may continue (only a terminal-constrained accepted candidate).
    brake_limits : tuple of 2 floats or None
        The backups' decelerations ``(a_brake, a_pass)`` (m/s²) learned from this decision's
        solve, when they differ from the step's (the plan rescue's solve); ``None``: unchanged.
    """

    rule: str
    status: str
    reason: str
    u: FloatArray
    solution: MPCSolution | None
    region: FreeRegion | None
    x_ref: FloatArray | None
    backup: CommittedBackup
    continuation: Continuation | None = None
    brake_limits: tuple[float, float] | None = None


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
        Physical command ``[a, delta]`` to apply (m/s², rad; finite, inside the actuator
        limits).
    u_policy : ndarray, shape (2,) or None
        The policy's physical command (``None`` in plan-tracking mode or for an invalid action).
    status : {"ok", "fallback", "infeasible", "fault"}
        See :data:`STATUSES`.
    reason : str
        Why the step is not ``ok`` (empty when it is).
    invalid_action : bool
        The policy's action was NaN, infinite or out of range and was replaced.
    timings : dict
        Seconds per component: ``gp``, ``prediction``, ``planning``, ``iris``, ``z``,
        ``qp_assembly``, ``qp_solve``, ``backup``, ``total``.
    mpc : MPCSolution or None
        The MPC solution of the applied decision.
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
    rule : str
        The ladder rule (or pre-ladder decision) that made the step's decision.
    held_obstacles : tuple of int
        Obstacle indices in ``occupancy`` of the obstacles replaced by their last good
        perception (:mod:`safe_tube_env.shield.faults`); their sets are grown over the gap.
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
    rule: str = ""
    held_obstacles: tuple[int, ...] = ()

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
