"""Configuration and result types of the LTV MPC: :class:`MPCConfig`, the tube set
:class:`TubeSet`, the tightened constraints :class:`TightenedConstraints` and the solution
:class:`MPCSolution`; the state and input dimensions ``N_X = 4``, ``N_U = 2``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Literal, Protocol, runtime_checkable

import numpy as np
from numpy.typing import ArrayLike, NDArray

from safe_tube_env.control.lqr import HeadingFrameLQR
from safe_tube_env.control.qp import SOLVERS
from safe_tube_env.geometry import Zonotope

FloatArray = NDArray[np.float64]
Status = Literal["ok", "fallback", "infeasible"]

__all__ = [
    "N_U",
    "N_X",
    "BoxBound",
    "DisturbanceLike",
    "MPCConfig",
    "MPCSolution",
    "TightenedConstraints",
    "TubeSet",
]


N_X = 4
N_U = 2


@runtime_checkable
class BoxBound(Protocol):
    """Anything with ``lo`` and ``hi`` arrays of shape (4,), e.g. ``learning.DisturbanceBound``."""

    @property
    def lo(self) -> FloatArray: ...  # pragma: no cover - protocol

    @property
    def hi(self) -> FloatArray: ...  # pragma: no cover - protocol


DisturbanceLike = BoxBound | Zonotope | tuple[ArrayLike, ArrayLike]


# ----------------------------------------------------------------------------------- config
def _positive(name: str, value: float) -> None:
    if not np.isfinite(value) or value <= 0.0:
        raise ValueError(f"{name} must be a finite number in (0, inf), got {value!r}")


def _nonnegative(name: str, value: float) -> None:
    if not np.isfinite(value) or value < 0.0:
        raise ValueError(f"{name} must be a finite number in [0, inf), got {value!r}")


@dataclass(frozen=True)
class MPCConfig:
    """Configuration of :class:`NominalMPC` and :class:`TubeMPC`.

    Parameters
    ----------
    horizon : int, default 5
        Prediction horizon ``N`` (steps), ``>= 1``.
    dt : float, default 0.05
        Step, s.
    wheelbase : float, default 2.7
        Controller's model wheelbase, m.
    Q : tuple of 4 floats, default (10, 10, 1, 1)
        Heading-frame state weights on ``[longitudinal, lateral, speed, heading]`` errors
        (m⁻², m⁻², (m/s)⁻², rad⁻²), ``>= 0``.
    R : tuple of 2 floats, default (0.1, 1.0)
        Input weights on ``[a, delta]`` ((m/s²)⁻², rad⁻²), ``> 0``.
    v_floor : float, default 3.0
        Minimum LQR design speed, m/s, ``> 0`` (lateral dynamics are uncontrollable at rest).
    a_min, a_max : float, default -6.0, 3.0
        Acceleration bounds, m/s², ``a_min < 0 < a_max``.
    delta_max : float, default 0.5
        Steering bound, rad, in ``(0, pi/2)``.
    v_max : float, default 30.0
        Speed bound, m/s, ``> 0`` (the lower bound is 0).
    theta_max : float, default 0.2
        Heading-error bound ``|theta - theta_ref|``, rad, in ``(0, pi)``. It also sets the
        heading range of the footprint tightening (``theta_ref_k ± theta_max``), so a large value
        costs lateral room: ``0.2`` rad gives a lateral footprint margin of 1.48 m for a 5 x 2 m
        car (``0.6``: 2.24 m, which no 3.5 m lane accommodates).
    nominal_heading_error : float or None, default None
        ``None``: the heading-error bound ``theta_max`` holds for the (perceived) state, so the
        nominal heading error is tightened by ``Z`` to ``theta_max - h_Z(±e_theta)`` and the
        footprint heading range is ``theta_ref ± (theta_max + perception_heading_error)``. A
        value ``h`` (rad, in ``(0, theta_max]``) bounds the *nominal* heading error instead,
        ``|theta̅_k - theta_ref_k| <= h`` (untightened), and the footprint heading range becomes
        the exact ``theta_ref ± (h + h_Z(±e_theta) + perception_heading_error)``: at low speed,
        where the heading tube is wide, this stays feasible and only costs lateral room.
    car_length, car_width : float, default 5.0, 2.0
        Ego footprint, m (the footprint must lie in ``X_c``).
    perception_error : tuple of 2 floats, default (0, 0)
        Half-widths of the perception-error box ``N`` on ``(p_x, p_y)``, m (the localization
        spec); the position constraints are tightened by it (DESIGN §5).
    perception_heading_error : float, default 0.0
        Perception error bound on the heading, rad; widens the heading range of the footprint.
    mrpi_eps : float, default 1e-3
        Raković's accuracy ``eps`` for ``Z``.
    mrpi_max_order : float or None, default None
        Forwarded to :func:`~safe_tube_env.control.invariant.mrpi_zonotope` (``None``: no
        reduction, the eps-accurate set; tightening cost is linear in the generator count).
    init_generators : int, default 16
        Largest number of ``ξ`` variables of the initial constraint (inner zonotope above it).
    speed_quantum, heading_quantum : float, default 0.5 m/s, 0.035 rad
        Cache quantization of the design speed and the reference heading, ``> 0``.
    w_quantum : tuple of 4 floats, default (1e-3, 1e-3, 1e-3, 2e-4)
        Outward rounding grid of ``W`` per state dimension, ``> 0``.
    w_quantum_ratio : float or None, default None
        ``None``: the grid of ``W`` is uniform with step ``w_quantum``. A ratio ``r > 1`` makes
        it geometric, ``{0, ±w_quantum r^k : k >= 0}``: a bound that moves by a few percent (a
        learned ``W`` does every step) then keeps its cached tube, at a conservatism of at most
        the factor ``r`` per bound.
    cache_size : int, default 64
        Number of cached tubes, ``>= 1``.
    target_weight : float, default 100
        Weight of ``||u - u_target||²`` (inputs normalized by the half-ranges of ``U``) in
        policy-target mode, ``> 0``.
    target_tracking_scale : float, default 1e-3
        Factor on the tracking cost in policy-target mode, ``>= 0``.
    xi_regularization : float, default 1e-5
        Small weight on ``||ξ||²`` that makes the QP strictly convex in ``ξ`` (``x̄_0`` depends on
        ``ξ`` only through 4 dimensions), ``> 0``.
    solver : str, default "daqp"
        ``qpsolvers`` backend: one of ``"daqp"``, ``"proxqp"``, ``"osqp"``, ``"clarabel"``.
    solver_options : tuple of (str, value) pairs, default ()
        Extra backend options.
    W_frame : {"global", "heading"}, default "global"
        Frame of the disturbance box passed to :meth:`TubeMPC.solve`: ``"global"`` boxes are on
        ``[p_x, p_y, v, theta]`` and rotated into the reference heading frame (a rotated box,
        inflated for the heading quantum); ``"heading"`` boxes are already on
        ``[longitudinal, lateral, v, theta]`` in the reference heading frame (DESIGN §5), which
        keeps the asymmetry of the residual (small along the path, larger across it).
    recovery_speed : float, default 0.0
        Below this perceived speed (m/s, ``>= 0``; ``0`` disables it) a face ``H_j p <= b_j`` of
        ``X_c`` that the current state already violates, after the tightening (the nominal
        position ``x - c_Z`` against ``b_tight[k, j]`` of any constrained step), is relaxed by
        that violation: the plan may not increase it, but it is not infeasible from the start.
        A car that came to rest where the footprint's margins (its heading uncertainty, say)
        reach over the road edge could otherwise never move again: every plan from there is
        infeasible, and braking at rest does nothing. Not in the paper; off by default, and
        the shield does not turn it on, because it is not safe: each face is relaxed by its
        largest violation over the constrained steps, so at a step whose tightened bound is
        looser the plan may go deeper than the start, and the start's margins (perception,
        heading) are already used up. In the soak (random actions, seed 298) a car at 0.6 m/s
        steered outward under it and put a corner beyond the shoulder; with 0 it stands there.
    lookahead_time : float, default 0.0
        Drift look-ahead ``T``, s (``>= 0``; ``0`` disables it). At every step ``k = 1..N``
        each state of the tube around the nominal one must also satisfy the position
        constraints after the lateral drift its heading error would add over ``T``:
        ``H_j (p + T v_k (theta - theta_k) n_k) <= b_j - margin_N - margin_F[k]`` for all
        ``(p, theta)`` in ``xbar_k ⊕ Z``, with ``n_k = (-sin theta_k, cos theta_k)`` and
        ``v_k``, ``theta_k`` the reference's (linear in the state; tightened by the exact
        support of ``Z`` in that direction). Near a face of ``X_c`` the heading error toward
        it is then at most the distance over ``T v``: the car approaches the face no faster
        than exponentially with time constant ``T`` (a discrete control-barrier condition).
        The horizon (0.25 s by default) is too short to see that a car heading toward a face
        will not be able to turn back in time: every constraint holds over it, a later solve
        is infeasible, and the shield brakes at the limit. Constraining the nominal alone
        would not help: the plan promises to turn later (or shifts within the tube) and the
        applied input stays the same. Not a safety constraint (the footprint constraints of
        every step are) and not in the paper: a viability margin. When the problem is
        infeasible with these rows it is solved again without them, so the option never
        makes the MPC less feasible.
    fallback_heading_gain, fallback_lateral_gain : float, default 1.0, 0.3
        Gains of the braking lane-holding law ``delta = k_theta (theta_ref - theta) -
        atan(k_y e_lat / max(v, 1))`` (rad/rad, 1/s).
    """

    horizon: int = 5
    dt: float = 0.05
    wheelbase: float = 2.7
    Q: tuple[float, float, float, float] = (10.0, 10.0, 1.0, 1.0)
    R: tuple[float, float] = (0.1, 1.0)
    v_floor: float = 3.0
    a_min: float = -6.0
    a_max: float = 3.0
    delta_max: float = 0.5
    v_max: float = 30.0
    theta_max: float = 0.2
    nominal_heading_error: float | None = None
    car_length: float = 5.0
    car_width: float = 2.0
    perception_error: tuple[float, float] = (0.0, 0.0)
    perception_heading_error: float = 0.0
    mrpi_eps: float = 1e-3
    mrpi_max_order: float | None = None
    init_generators: int = 16
    speed_quantum: float = 0.5
    heading_quantum: float = 0.035
    w_quantum: tuple[float, float, float, float] = (1e-3, 1e-3, 1e-3, 2e-4)
    w_quantum_ratio: float | None = None
    cache_size: int = 64
    target_weight: float = 100.0
    target_tracking_scale: float = 1e-3
    xi_regularization: float = 1e-5
    solver: str = "daqp"
    solver_options: tuple[tuple[str, Any], ...] = ()
    fallback_heading_gain: float = 1.0
    fallback_lateral_gain: float = 0.3
    W_frame: Literal["global", "heading"] = "global"
    recovery_speed: float = 0.0
    lookahead_time: float = 0.0

    def __post_init__(self) -> None:
        if int(self.horizon) != self.horizon or self.horizon < 1:
            raise ValueError(f"horizon must be an integer in [1, inf), got {self.horizon!r}")
        if int(self.init_generators) != self.init_generators or self.init_generators < 1:
            raise ValueError(f"init_generators must be an integer >= 1, got {self.init_generators}")
        if int(self.cache_size) != self.cache_size or self.cache_size < 1:
            raise ValueError(f"cache_size must be an integer >= 1, got {self.cache_size!r}")
        for name in (
            "dt",
            "wheelbase",
            "v_floor",
            "v_max",
            "car_length",
            "car_width",
            "mrpi_eps",
            "speed_quantum",
            "heading_quantum",
            "target_weight",
            "xi_regularization",
        ):
            _positive(name, float(getattr(self, name)))
        for name in (
            "perception_heading_error",
            "target_tracking_scale",
            "fallback_heading_gain",
            "fallback_lateral_gain",
            "recovery_speed",
            "lookahead_time",
        ):
            _nonnegative(name, float(getattr(self, name)))
        if len(self.Q) != 4 or any(not np.isfinite(q) or q < 0 for q in self.Q):
            raise ValueError(f"Q must be 4 weights in [0, inf), got {self.Q!r}")
        if len(self.R) != 2 or any(not np.isfinite(r) or r <= 0 for r in self.R):
            raise ValueError(f"R must be 2 weights in (0, inf), got {self.R!r}")
        if not (np.isfinite(self.a_min) and np.isfinite(self.a_max)) or not (
            self.a_min < 0.0 < self.a_max
        ):
            raise ValueError(f"need a_min < 0 < a_max (m/s²), got {self.a_min}, {self.a_max}")
        if not (0.0 < self.delta_max < np.pi / 2):
            raise ValueError(f"delta_max must be in (0, pi/2) rad, got {self.delta_max!r}")
        if not (0.0 < self.theta_max < np.pi):
            raise ValueError(f"theta_max must be in (0, pi) rad, got {self.theta_max!r}")
        h = self.nominal_heading_error
        if h is not None and not (0.0 < h <= self.theta_max):
            raise ValueError(
                "nominal_heading_error must be None or in "
                f"(0, theta_max={self.theta_max}], got {h!r}"
            )
        if len(self.perception_error) != 2 or any(
            not np.isfinite(p) or p < 0 for p in self.perception_error
        ):
            raise ValueError(
                f"perception_error must be 2 values in [0, inf) m, got {self.perception_error!r}"
            )
        if len(self.w_quantum) != 4 or any(not np.isfinite(q) or q <= 0 for q in self.w_quantum):
            raise ValueError(f"w_quantum must be 4 values in (0, inf), got {self.w_quantum!r}")
        r = self.w_quantum_ratio
        if r is not None and not (np.isfinite(r) and r > 1.0):
            raise ValueError(f"w_quantum_ratio must be None or a finite ratio > 1, got {r!r}")
        if self.W_frame not in ("global", "heading"):
            raise ValueError(f'W_frame must be "global" or "heading", got {self.W_frame!r}')
        if self.mrpi_max_order is not None and not self.mrpi_max_order >= 1:
            raise ValueError(f"mrpi_max_order must be None or >= 1, got {self.mrpi_max_order!r}")
        if self.solver not in SOLVERS:
            raise ValueError(f"solver must be one of {SOLVERS}, got {self.solver!r}")

    @property
    def u_lo(self) -> FloatArray:
        """Lower input bounds ``[a_min, -delta_max]``, shape (2,)."""
        return np.array([self.a_min, -self.delta_max])

    @property
    def u_hi(self) -> FloatArray:
        """Upper input bounds ``[a_max, delta_max]``, shape (2,)."""
        return np.array([self.a_max, self.delta_max])


# ----------------------------------------------------------------------------- data types
@dataclass(frozen=True)
class TubeSet:
    """A cached tube: LQR gain and RPI set in the heading frame.

    Attributes
    ----------
    lqr : HeadingFrameLQR
        Gain, closed loop and DARE terminal cost at the design speed.
    Z_local : Zonotope
        RPI set of ``e_loc+ = A_K e_loc + w_loc`` (heading frame, 4-D).
    W_local : Zonotope
        Disturbance set used (quantized outward, rotated, inflated for the heading quantum).
    G_init : ndarray, shape (4, m_init)
        Generators of the initial-constraint set ``c_Z + G_init ξ`` (``⊆ Z_local``).
    init_exact : bool
        Whether ``G_init`` describes ``Z_local`` exactly.
    KZ_lo, KZ_hi : ndarray, shape (2,)
        ``-h_{KZ}(-e_i)`` and ``h_{KZ}(e_i)``: the input tightening.
    """

    lqr: HeadingFrameLQR
    Z_local: Zonotope
    W_local: Zonotope
    G_init: FloatArray
    init_exact: bool
    KZ_lo: FloatArray
    KZ_hi: FloatArray


@dataclass(frozen=True)
class TightenedConstraints:
    """The tightened constraints of one solve (the step's certificate data).

    Position rows apply to ``(p̄_x, p̄_y)`` of the nominal plan at each constrained step.

    Attributes
    ----------
    steps : ndarray of int, shape (K,)
        Constrained steps (``0..N`` for the tube, ``1..N`` for the nominal MPC).
    H : ndarray, shape (n_c, 2)
        Normals of ``X_c``.
    b : ndarray, shape (n_c,)
        Offsets of ``X_c``.
    b_tight : ndarray, shape (N + 1, n_c)
        ``b - margin_Z - margin_N - margin_F`` per step.
    margin_Z : ndarray, shape (N + 1, n_c)
        ``h_{Z_k}([H_j, 0, 0])`` with ``Z_k = T(theta_ref_k)^T Z``, m.
    margin_N : ndarray, shape (n_c,)
        Support of the perception-error box, m.
    margin_F : ndarray, shape (N + 1, n_c)
        Support of the footprint over the heading range
        ``theta_ref_k ± (theta_max + perception_heading_error)``, m.
    v_bounds : ndarray, shape (2,)
        Tightened ``[v_lo, v_hi]`` for the nominal speed, m/s.
    dtheta_bounds : ndarray, shape (2,)
        Tightened bounds of ``θ̄_k - theta_ref_k``, rad.
    u_lo, u_hi : ndarray, shape (2,)
        Tightened input box ``U ⊖ K Z`` for ``ū``.
    """

    steps: NDArray[np.intp]
    H: FloatArray
    b: FloatArray
    b_tight: FloatArray
    margin_Z: FloatArray
    margin_N: FloatArray
    margin_F: FloatArray
    v_bounds: FloatArray
    dtheta_bounds: FloatArray
    u_lo: FloatArray
    u_hi: FloatArray


@dataclass(frozen=True)
class MPCSolution:
    """Result of :meth:`TubeMPC.solve` / :meth:`NominalMPC.solve`.

    Attributes
    ----------
    u : ndarray, shape (2,)
        Applied input ``ubar_0 + K (x - xbar_0)`` ([m/s², rad]), always finite and in ``U``.
    ubar : ndarray, shape (N, 2)
        Nominal inputs.
    xbar : ndarray, shape (N + 1, 4)
        Nominal states (for ``"fallback"``: the shifted previous plan, padded with its last entry;
        for ``"infeasible"``: the reference).
    status : {"ok", "fallback", "infeasible"}
        ``"ok"``: QP solved; ``"fallback"``: shifted previous plan with feedback;
        ``"infeasible"``: braking lane-holding action.
    timings : dict
        ``z_s`` (tube lookup/computation), ``assembly_s`` (linearization, tightening, QP
        assembly), ``solve_s`` (backend call), s.
    Z : Zonotope
        Tube cross-section at step 0 in the global frame, ``T(theta_ref_0)^T Z_local``.
    Z_local : Zonotope
        The same in the heading frame.
    K : ndarray, shape (2, 4)
        Global-frame feedback gain ``K_loc T(theta_ref_0)``.
    W : Zonotope or None
        Disturbance set used, heading frame (``None`` for the nominal MPC).
    constraints : TightenedConstraints or None
        Tightened constraint data (``None`` if the solve did not get to assembly).
    u_in_bounds : bool
        Whether the unclipped applied input was inside ``U`` (to 1e-6); always true for ``"ok"``
        up to solver tolerance, by the tightening ``U ⊖ K Z``.
    cost : float
        QP objective (``nan`` when not ``"ok"``).
    solver : str
        Backend used.
    tube : TubeSet or None
        The tube (gain, ``Z``, ``W``) the solve used; a later solve can be given it
        (``solve(..., tube=...)``) to keep the constraints of this one (the continuation of
        :class:`~safe_tube_env.shield.SafetyFilter`).
    """

    u: FloatArray
    ubar: FloatArray
    xbar: FloatArray
    status: Status
    timings: dict[str, float]
    Z: Zonotope
    Z_local: Zonotope
    K: FloatArray
    W: Zonotope | None
    constraints: TightenedConstraints | None
    u_in_bounds: bool
    cost: float
    solver: str
    tube: TubeSet | None = None
