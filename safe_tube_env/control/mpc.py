"""Nominal and robust tube MPC for the kinematic bicycle (paper Sec. IV; DESIGN §2, §5).

Both controllers solve the same condensed LTV QP (:mod:`safe_tube_env.control.qp`) over a short
horizon (default ``N = 5`` at ``dt = 0.05`` s):

* the model is the bicycle linearized along the reference,
  ``x_{k+1} ≈ f(xr_k, ur_k) + A_k (x_k - xr_k) + B_k (u_k - ur_k)`` (Jacobians from
  :mod:`safe_tube_env.dynamics`);
* the cost tracks the reference with heading-frame weights ``Q``, ``R`` and the DARE terminal
  cost ``P`` (:mod:`safe_tube_env.control.lqr`), or -- in *policy-target* mode, for the safety
  shield -- mostly penalizes the distance of the applied input to a target input;
* constraints: the car's footprint in the convex free region ``X_c`` (IRIS), speed in
  ``[0, v_max]``, heading error ``|theta - theta_ref| <= theta_max``, input box ``U``.

:class:`TubeMPC` is the tube MPC of Mayne, Seron & Raković (2005): the applied input is
``u = ubar_0 + K (x - xbar_0)`` with the heading-frame LQR gain ``K = K_loc T(theta_ref)``; the
error ``e = x - xbar`` stays in the RPI set ``Z`` (Raković et al. 2005, outer eps-approximation of
the mRPI set of ``e+ = A_K e + w``, ``w in W``, computed in the heading frame); the nominal plan
satisfies the constraints tightened by ``Z`` (support functions, exact: ``b_j - h_Z(H_j)``) and
``U ⊖ K Z``; and the first nominal state is a decision variable with ``x in xbar_0 ⊕ Z`` written
in zonotope form ``x = xbar_0 + T^T (c_Z + G ξ)``, ``ξ in [-1, 1]^m``.
:class:`NominalMPC` is the same QP with ``Z = {0}`` and ``xbar_0 = x``.

Approximations (documented, not hidden)
---------------------------------------
* The error model ``e+ = A_K e + w`` is the linearization at straight driving at the design speed
  (the LQR's model); curvature and speed changes over the 0.25 s horizon and linearization errors
  are not in ``W`` unless the disturbance estimate (GP residuals) captures them.
* ``Z`` is computed in the heading frame of ``theta_ref_0``; at step ``k`` the tube cross-section
  is ``T(theta_ref_k)^T Z``, i.e. the tube turns with the reference.
* The initial constraint uses ``Z`` exactly when ``Z`` has at most ``init_generators`` generators,
  otherwise an *inner* zonotope (sums of consecutive, nearly parallel generators of each
  disturbance direction: a subset of ``Z`` because it fixes some ``ξ_i = ±ξ_j``). Inner is what
  DESIGN §5 allows: every feasible step still has ``x in xbar_0 ⊕ Z``, so the true state satisfies
  the untightened constraints for as long as ``w in W``; recursive feasibility of the shifted plan
  is then not guaranteed by the theory, and a lost feasibility shows as status ``"fallback"``.

Caching of ``Z``
----------------
``Z`` (a ~1 ms computation) is cached by a key of quantized values, built so that the cached set is
conservative for every input mapped to the key:

* ``W`` is rounded **outward** to a grid of ``w_quantum`` per dimension (``lo`` down, ``hi``
  up): the set used contains the requested one, and RPI for a larger ``W`` implies RPI for ``W``;
* ``theta_ref`` is rounded to ``heading_quantum`` ``Δ``; the position part of the rotated
  disturbance ``R(theta)^T w`` differs from ``R(theta_q)^T w`` by at most ``2 sin(Δ/4) |w_pos|``,
  so ``W_loc`` is inflated by a box of that half-width in both position coordinates;
* the design speed ``max(v_ref_0, v_floor)`` is rounded to ``speed_quantum``; speed enters the
  error model itself, so this is a model approximation of the same kind as linearization.
"""

from __future__ import annotations

import math
import time
from collections import OrderedDict
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any, Literal, Protocol, runtime_checkable

import numba
import numpy as np
from numpy.typing import ArrayLike, NDArray

from safe_tube_env.control.invariant import mrpi_zonotope
from safe_tube_env.control.lqr import HeadingFrameLQR, heading_frame, heading_frame_lqr
from safe_tube_env.control.qp import SOLVERS, QPWorkspace, solve_qp
from safe_tube_env.dynamics import KinematicBicycle
from safe_tube_env.geometry import HPolytope, Zonotope

FloatArray = NDArray[np.float64]
Status = Literal["ok", "fallback", "infeasible"]

__all__ = [
    "MPCConfig",
    "MPCSolution",
    "NominalMPC",
    "TightenedConstraints",
    "TubeMPC",
    "TubeSet",
    "error_in_tube",
    "footprint_support",
    "inner_zonotope",
    "inputs_from_states",
    "tighten_constraints",
]

_N_X = 4
_N_U = 2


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
        :class:`~safe_tube_env.wrappers.safety_filter.SafetyFilter`).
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


# ---------------------------------------------------------------------------- geometry helpers
def footprint_support(
    directions: ArrayLike,
    heading_lo: ArrayLike,
    heading_hi: ArrayLike,
    length: float,
    width: float,
) -> FloatArray:
    """Support function of a car footprint over a heading interval.

    The footprint is the ``length x width`` rectangle centred at the origin with its long side at
    heading ``phi``; the returned value is ``max_{phi in [lo, hi]} h_{F(phi)}(n)``, i.e. the
    support of the union of the rotated footprints (exact, closed form). With
    ``g(psi) = a |cos psi| + b |sin psi|`` (``a = length/2``, ``b = width/2``,
    ``psi = angle(n) - phi``) the maximum is ``sqrt(a² + b²)`` if a peak ``±atan2(b, a) + k pi``
    falls in the interval, else the larger end value.

    Parameters
    ----------
    directions : array_like, shape (..., 2)
        Directions ``n`` (any length; the result scales with ``|n|``).
    heading_lo, heading_hi : array_like, shape (...)
        Heading interval, rad, ``lo <= hi``.
    length, width : float
        Footprint size, m.

    Returns
    -------
    ndarray, shape (...)
        Support values, m times ``|n|``.
    """
    n = np.asarray(directions, dtype=float)
    lo = np.asarray(heading_lo, dtype=float)
    hi = np.asarray(heading_hi, dtype=float)
    a, b = 0.5 * length, 0.5 * width
    rho = np.hypot(n[..., 0], n[..., 1])
    alpha = np.arctan2(n[..., 1], n[..., 0])
    psi1 = alpha - hi
    psi2 = alpha - lo

    def g(psi: FloatArray) -> FloatArray:
        return np.asarray(a * np.abs(np.cos(psi)) + b * np.abs(np.sin(psi)))

    beta = np.arctan2(b, a)
    peak = np.zeros(np.broadcast(psi1, psi2).shape, dtype=bool)
    for off in (beta, -beta):
        last = np.floor((psi2 - off) / np.pi) * np.pi + off
        peak |= last >= psi1
    val = np.where(peak, np.hypot(a, b), np.maximum(g(psi1), g(psi2)))
    return np.asarray(rho * val)


def inner_zonotope(Z: Zonotope, max_generators: int, block: int) -> tuple[FloatArray, bool]:
    """Generators of an inner zonotope ``c + G' ξ ⊆ Z`` with at most ``max_generators`` columns.

    ``Z``'s generators are taken as consecutive blocks of ``block`` columns (the Raković sum
    ``[G_W, A G_W, A² G_W, ...]``); for each of the ``block`` disturbance directions the sequence
    ``A^i g_j`` is cut into ``q = max_generators // block`` runs of about equal total norm and each
    run is replaced by its sign-aligned sum. Fixing ``ξ_i = ±ξ_r`` within a run describes a subset
    of ``Z``. If ``Z`` already has ``<= max_generators`` generators it is returned exactly; if the
    block structure does not fit, the ``max_generators`` longest generators are kept (also a
    subset).

    Returns
    -------
    G : ndarray, shape (n, m')
    exact : bool
        Whether ``G`` is ``Z``'s generator matrix.
    """
    G = Z.generators
    m = G.shape[1]
    if m <= max_generators:
        return np.array(G), True
    q = max_generators // block if block > 0 else 0
    if q < 1 or m % block != 0:
        keep = np.argsort(-np.linalg.norm(G, axis=0))[:max_generators]
        return np.array(G[:, np.sort(keep)]), False
    s = m // block
    blocks = G.reshape(G.shape[0], s, block)  # [:, i, j] = A^i g_j
    out = np.zeros((G.shape[0], block, q))
    norms = np.linalg.norm(blocks, axis=0)  # (s, block)
    for j in range(block):
        cum = np.cumsum(norms[:, j])
        total = cum[-1]
        if total <= 0.0:
            continue
        run = np.minimum((q * (cum - 0.5 * norms[:, j]) / total).astype(int), q - 1)
        for r in range(q):
            sel = blocks[:, run == r, j]
            if sel.shape[1] == 0:
                continue
            ref = sel[:, 0]
            sign = np.where(ref @ sel >= 0.0, 1.0, -1.0)
            out[:, j, r] = sel @ sign
    Gi = out.reshape(G.shape[0], block * q)
    Gi = Gi[:, np.linalg.norm(Gi, axis=0) > 0.0]
    return Gi, False


def error_in_tube(
    x_true: ArrayLike,
    xbar: ArrayLike,
    Z: Zonotope,
    theta_ref: float | None = None,
    tol: float = 1e-7,
) -> bool:
    """Whether ``x_true - xbar`` lies in the tube cross-section (exact LP membership).

    Parameters
    ----------
    x_true, xbar : array_like, shape (4,)
        State and nominal state.
    Z : Zonotope
        Tube set: in the heading frame of ``theta_ref`` (``MPCSolution.Z_local``) when
        ``theta_ref`` is given, else in the global frame (``MPCSolution.Z``).
    theta_ref : float, optional
        Reference heading of the frame of ``Z``, rad.
    tol : float
        Relative slack on the zonotope's ``ξ`` scale.
    """
    e = np.asarray(x_true, dtype=float) - np.asarray(xbar, dtype=float)
    if theta_ref is not None:
        e = heading_frame(theta_ref) @ e
    return bool(Z.contains(e, tol=tol))


def inputs_from_states(x_ref: ArrayLike, dt: float, wheelbase: float) -> FloatArray:
    """Reference inputs that reproduce a state trajectory's speed and heading changes.

    ``a_k = (v_{k+1} - v_k) / dt``; ``delta_k = atan(L kappa_k)`` with
    ``kappa_k = wrap(theta_{k+1} - theta_k) / l_k`` and ``l_k = v_k dt + a_k dt² / 2`` (0 where
    the car barely moves, ``l_k < 1e-6`` m).

    Parameters
    ----------
    x_ref : array_like, shape (N + 1, 4)
        Reference states.
    dt : float
        Step, s.
    wheelbase : float
        Wheelbase ``L``, m.

    Returns
    -------
    ndarray, shape (N, 2)
    """
    xr = np.asarray(x_ref, dtype=float)
    a = np.diff(xr[:, 2]) / dt
    dth = np.angle(np.exp(1j * np.diff(xr[:, 3])))
    ell = xr[:-1, 2] * dt + 0.5 * a * dt * dt
    moving = ell > 1e-6
    kappa = np.where(moving, dth / np.where(moving, ell, 1.0), 0.0)
    return np.column_stack([a, np.arctan(wheelbase * kappa)])


def _wrap(angle: FloatArray | float) -> FloatArray:
    return np.asarray(np.mod(np.asarray(angle) + np.pi, 2.0 * np.pi) - np.pi)


def _geometric_round(
    v: FloatArray, q0: FloatArray, ratio: float, up: bool
) -> tuple[NDArray[np.int64], FloatArray]:
    """Round ``v`` to the grid ``{0, ±q0 ratio^k : k >= 0}``, up (``>= v``) or down (``<= v``).

    Returns the integer codes (``0`` for 0, ``±(k + 1)`` for ``±q0 ratio^k``) and the values.
    """
    vv = np.ascontiguousarray(v, dtype=np.float64).reshape(-1)
    qq = np.ascontiguousarray(np.broadcast_to(q0, vv.shape), dtype=np.float64)
    codes = np.empty(vv.shape[0], dtype=np.int64)
    vals = np.empty(vv.shape[0])
    _round_kernel(vv, qq, float(ratio), up, codes, vals)
    return codes.reshape(np.shape(v)), vals.reshape(np.shape(v))


@numba.njit(cache=True, nogil=True)
def _round_kernel(
    v: FloatArray,
    q0: FloatArray,
    ratio: float,
    up: bool,
    codes: NDArray[np.int64],
    vals: FloatArray,
) -> None:
    """Outward rounding of ``v`` (shape (n,)) into ``codes``/``vals``.

    ``ratio > 0``: the geometric grid of :func:`_geometric_round`; ``ratio <= 0``: the uniform grid
    ``q0 Z`` (``ceil`` up, ``floor`` down; the code is the integer multiple).
    """
    for i in range(v.shape[0]):
        x = v[i]
        q = q0[i]
        if ratio <= 0.0:
            kq = math.ceil(x / q) if up else math.floor(x / q)
            codes[i] = np.int64(kq)
            vals[i] = codes[i] * q
            continue
        sign = 1.0 if x > 0.0 else (-1.0 if x < 0.0 else 0.0)
        mag = abs(x)
        # rounding a positive value up (or a negative one down) grows the magnitude, else shrinks
        grow = (sign > 0.0) == up
        e = math.log(max(mag, 1e-300) / q) / math.log(ratio)
        e_grow = max(math.ceil(e - 1e-9), 0.0)
        e_shrink = math.floor(e + 1e-9)
        k = e_grow if grow else e_shrink
        code = 0 if (mag == 0.0 or (not grow and e_shrink < 0.0)) else np.int64(k + 1.0)
        if code == 0 and ((up and sign > 0.0) or (not up and sign < 0.0)):
            code = 1  # up: values in (-q0, 0] round up to 0, (0, q0] to q0 (mirrored down)
        val = q * ratio ** (code - 1.0) if code > 0 else 0.0
        if sign < 0.0:
            vals[i] = val * -1.0
            codes[i] = -code
        else:
            vals[i] = val * 1.0
            codes[i] = code


@numba.njit(cache=True, nogil=True)
def _box_status(lo: FloatArray, hi: FloatArray) -> int:
    """``0``: a valid box; ``1``: some ``lo <= hi`` fails (or NaN); ``2``: not finite."""
    for i in range(lo.shape[0]):
        if not lo[i] <= hi[i]:
            return 1
    for i in range(lo.shape[0]):
        if not (math.isfinite(lo[i]) and math.isfinite(hi[i])):
            return 2
    return 0


def _box_of(W: DisturbanceLike) -> tuple[FloatArray, FloatArray]:
    if isinstance(W, Zonotope):
        return W.box_hull()
    if isinstance(W, tuple):
        lo, hi = (np.asarray(v, dtype=float).reshape(-1) for v in W)
    else:
        lo = np.asarray(W.lo, dtype=float).reshape(-1)
        hi = np.asarray(W.hi, dtype=float).reshape(-1)
    status = 1 if lo.shape != (_N_X,) or hi.shape != (_N_X,) else _box_status(lo, hi)
    if status == 1:
        raise ValueError(f"W must be a box with lo <= hi of shape (4,), got {lo}, {hi}")
    if status == 2:
        raise ValueError("W must be finite")
    return lo, hi


def _tube_bounds(
    c: FloatArray, G: FloatArray, config: MPCConfig
) -> tuple[FloatArray, FloatArray, float, float]:
    """Speed bounds, heading-error bounds and footprint heading spreads of a tube ``(c, G)``.

    Returns ``v_bounds`` (2,), ``dtheta_bounds`` (2,) (rad) and the heading range
    ``[theta_ref - spread_lo, theta_ref + spread_hi]`` of the footprint (see
    :func:`tighten_constraints`).
    """
    gabs = np.abs(G).sum(axis=1) if G.shape[1] else np.zeros(_N_X)
    if config.nominal_heading_error is None:
        spread_lo = spread_hi = config.theta_max + config.perception_heading_error
        dtheta_bounds = np.array(
            [-config.theta_max + (-c[3] + gabs[3]), config.theta_max - (c[3] + gabs[3])]
        )
    else:
        h = config.nominal_heading_error
        spread_hi = h + (c[3] + gabs[3]) + config.perception_heading_error
        spread_lo = h - (c[3] - gabs[3]) + config.perception_heading_error
        dtheta_bounds = np.array([-h, h])
    # The lower speed bound is a model-validity bound, not a safety constraint (the plant never
    # reverses: it stops at v = 0), so only the upper bound is tightened by Z.
    v_bounds = np.array([0.0, config.v_max - (c[2] + gabs[2])])
    return v_bounds, dtheta_bounds, float(spread_lo), float(spread_hi)


def tighten_constraints(
    H: FloatArray,
    b: FloatArray,
    Z_local: Zonotope,
    theta_ref: FloatArray,
    config: MPCConfig,
    KZ_lo: FloatArray,
    KZ_hi: FloatArray,
    steps: NDArray[np.intp],
) -> TightenedConstraints:
    """Tighten ``X_c``, ``V``, ``Theta`` by ``Z`` and ``U`` by ``K Z`` (support functions, exact).

    Parameters
    ----------
    H, b : ndarray, shapes (n_c, 2), (n_c,)
        ``X_c = {p : H p <= b}``.
    Z_local : Zonotope
        Tube set in the heading frame (``{0}`` for the nominal MPC).
    theta_ref : ndarray, shape (N + 1,)
        Reference headings, rad.
    config : MPCConfig
    KZ_lo, KZ_hi : ndarray, shape (2,)
        ``-h_{KZ}(-e_i)``, ``h_{KZ}(e_i)``.
    steps : ndarray of int
        Constrained steps (recorded).

    Returns
    -------
    TightenedConstraints
    """
    c = np.ascontiguousarray(Z_local.center, dtype=np.float64)
    G = np.ascontiguousarray(Z_local.generators, dtype=np.float64)
    theta = np.ascontiguousarray(theta_ref, dtype=np.float64).reshape(-1)
    Hc = np.ascontiguousarray(H, dtype=np.float64)
    v_bounds, dtheta_bounds, spread_lo, spread_hi = _tube_bounds(c, G, config)
    # Direction [H_j, 0, 0] seen in the local frame of step k: R_k^T H_j^T, i.e. rows H_j R_k;
    # its support on Z, the perception box and the footprint over the heading range (compiled).
    shape = (theta.shape[0], Hc.shape[0])
    margin_Z, margin_F, b_tight = np.empty(shape), np.empty(shape), np.empty(shape)
    margin_N = np.empty(Hc.shape[0])
    _tighten_kernel(
        Hc,
        np.ascontiguousarray(b, dtype=np.float64),
        c,
        G,
        theta,
        np.asarray(config.perception_error, dtype=np.float64),
        spread_lo,
        spread_hi,
        float(config.car_length),
        float(config.car_width),
        margin_Z,
        margin_N,
        margin_F,
        b_tight,
    )
    return TightenedConstraints(
        steps=steps,
        H=H,
        b=b,
        b_tight=b_tight,
        margin_Z=margin_Z,
        margin_N=margin_N,
        margin_F=margin_F,
        v_bounds=v_bounds,
        dtheta_bounds=dtheta_bounds,
        u_lo=config.u_lo - KZ_lo,
        u_hi=config.u_hi - KZ_hi,
    )


# ------------------------------------------------------------------------- compiled kernels
# The per-solve numerics (linearization, condensing, cost, tightening, constraint rows) in one
# compiled pass over preallocated arrays. They compute exactly the quantities of the numpy
# reference formulas (:meth:`KinematicBicycle.jacobians`, :meth:`KinematicBicycle.step`,
# :func:`prediction_matrices`, :func:`tighten_constraints`, :func:`footprint_support`), exploiting
# the sparsity of the Jacobians and the causality of ``Gamma_k``; results agree to rounding.
_P_DT, _P_L, _P_TTS, _P_XI = 0, 1, 2, 3
_P_Q, _P_R, _P_WT, _P_PE = 4, 8, 10, 12
_P_SPREAD_LO, _P_SPREAD_HI, _P_LEN, _P_WID = 14, 15, 16, 17
_P_V_LO, _P_V_HI, _P_DTH_LO, _P_DTH_HI = 18, 19, 20, 21
_P_U_LO, _P_U_HI = 22, 24
_N_PRM = 26


@numba.njit(cache=True, nogil=True)
def _footprint_one(n0: float, n1: float, lo: float, hi: float, a: float, b: float) -> float:
    """:func:`footprint_support` of one direction ``(n0, n1)`` over ``[lo, hi]`` (half sizes)."""
    rho = math.hypot(n0, n1)
    alpha = math.atan2(n1, n0)
    psi1 = alpha - hi
    psi2 = alpha - lo
    beta = math.atan2(b, a)
    peak = False
    for off in (beta, -beta):
        last = math.floor((psi2 - off) / math.pi) * math.pi + off
        if last >= psi1:
            peak = True
    if peak:
        val = math.hypot(a, b)
    else:
        g1 = a * abs(math.cos(psi1)) + b * abs(math.sin(psi1))
        g2 = a * abs(math.cos(psi2)) + b * abs(math.sin(psi2))
        val = max(g1, g2)
    return rho * val


@numba.njit(cache=True, nogil=True)
def _tighten_kernel(
    H: FloatArray,
    b: FloatArray,
    c: FloatArray,
    G: FloatArray,
    theta: FloatArray,
    pe: FloatArray,
    spread_lo: float,
    spread_hi: float,
    length: float,
    width: float,
    margin_Z: FloatArray,
    margin_N: FloatArray,
    margin_F: FloatArray,
    b_tight: FloatArray,
) -> None:
    """Margins and tightened offsets of :func:`tighten_constraints` into the output arrays.

    ``margin_Z[k, j] = h_Z(T(theta_k) [H_j, 0, 0])``, ``margin_N[j] = |H_j| pe``,
    ``margin_F[k, j]`` the footprint support over ``[theta_k - spread_lo, theta_k + spread_hi]``
    and ``b_tight = b - margin_Z - margin_N - margin_F`` (shapes (K, n_c), (n_c,)).
    """
    n_c = H.shape[0]
    m = G.shape[1]
    a = 0.5 * length
    bw = 0.5 * width
    for j in range(n_c):
        margin_N[j] = abs(H[j, 0]) * pe[0] + abs(H[j, 1]) * pe[1]
    for k in range(theta.shape[0]):
        cth = math.cos(theta[k])
        sth = math.sin(theta[k])
        lo = theta[k] - spread_lo
        hi = theta[k] + spread_hi
        for j in range(n_c):
            d0 = H[j, 0] * cth + H[j, 1] * sth
            d1 = -H[j, 0] * sth + H[j, 1] * cth
            mz = d0 * c[0] + d1 * c[1]
            if m > 0:
                acc = 0.0
                for i in range(m):
                    acc += abs(d0 * G[0, i] + d1 * G[1, i])
                mz = mz + acc
            mf = _footprint_one(H[j, 0], H[j, 1], lo, hi, a, bw)
            margin_Z[k, j] = mz
            margin_F[k, j] = mf
            b_tight[k, j] = b[j] - mz - margin_N[j] - mf


@numba.njit(cache=True, nogil=True)
def _sinc_scalar(phi: float) -> float:
    """:func:`~safe_tube_env.dynamics.sinc` of a scalar."""
    if phi == 0.0:
        return 1.0
    return math.sin(phi) / phi


@numba.njit(cache=True, nogil=True)
def _sinc_prime_scalar(phi: float) -> float:
    """:func:`~safe_tube_env.dynamics.sinc_prime` of a scalar (same series switch)."""
    if abs(phi) < 1e-4:
        return -phi / 3.0 + phi**3 / 30.0
    return (phi * math.cos(phi) - math.sin(phi)) / (phi * phi)


@numba.njit(cache=True, nogil=True)
def _linearize_kernel(
    xr: FloatArray, ur: FloatArray, dt: float, wheelbase: float, out: FloatArray
) -> None:
    """Jacobians and affine terms of the bicycle along a reference, one row per step.

    Parameters
    ----------
    xr : ndarray, shape (N + 1, 4)
        Reference states.
    ur : ndarray, shape (N, 2)
        Reference inputs.
    dt : float
        Step, s.
    wheelbase : float
        Model wheelbase, m.
    out : ndarray, shape (N, 16)
        Output: ``out[k, :12]`` are the entries of :meth:`KinematicBicycle.jacobians` at
        ``(xr_k, ur_k)`` that are not fixed (``A = I`` elsewhere, ``B = 0`` elsewhere),
        ``[A02, A12, A03, A13, A32, B00, B10, B20, B30, B01, B11, B31]``; ``out[k, 12:]`` is the
        affine term ``c_k = f(xr_k, ur_k) - xr_{k+1}`` of :meth:`KinematicBicycle.step` (with its
        standstill clamp).
    """
    for k in range(ur.shape[0]):
        v = xr[k, 2]
        th = xr[k, 3]
        a = ur[k, 0]
        delta = ur[k, 1]
        kappa = math.tan(delta) / wheelbase
        cd = math.cos(delta)
        dkappa = 1.0 / (wheelbase * cd * cd)
        ell = v * dt + 0.5 * a * dt * dt
        phi = 0.5 * kappa * ell
        psi = th + phi
        S = _sinc_scalar(phi)
        Sp = _sinc_prime_scalar(phi)
        c = math.cos(psi)
        sn = math.sin(psi)
        # d_pos(dl, dphi, dth) of KinematicBicycle.jacobians
        # v: dl = dt, dphi = kappa dt / 2, dth = 0
        dphi = 0.5 * kappa * dt
        out[k, 0] = dt * c * S - ell * sn * S * dphi + ell * c * Sp * dphi
        out[k, 1] = dt * sn * S + ell * c * S * dphi + ell * sn * Sp * dphi
        # theta: dl = 0, dphi = 0, dth = 1
        out[k, 2] = -ell * sn * S
        out[k, 3] = ell * c * S
        out[k, 4] = kappa * dt
        # a: dl = dt²/2, dphi = kappa dt² / 4
        dl = 0.5 * dt * dt
        dphi = 0.25 * kappa * dt * dt
        out[k, 5] = dl * c * S - ell * sn * S * dphi + ell * c * Sp * dphi
        out[k, 6] = dl * sn * S + ell * c * S * dphi + ell * sn * Sp * dphi
        out[k, 7] = dt
        out[k, 8] = 0.5 * kappa * dt * dt
        # delta: dl = 0, dphi = ell dkappa / 2
        dphi = 0.5 * ell * dkappa
        out[k, 9] = -ell * sn * S * dphi + ell * c * Sp * dphi
        out[k, 10] = ell * c * S * dphi + ell * sn * Sp * dphi
        out[k, 11] = ell * dkappa
        # exact step with the standstill clamp
        v_next_free = v + a * dt
        if v >= 0.0 and v_next_free < 0.0:
            ell_s = v * v / (-2.0 * a)
        elif v < 0.0 and v_next_free > 0.0:
            ell_s = v_next_free * v_next_free / (2.0 * a)
        elif v < 0.0:
            ell_s = 0.0
        else:
            ell_s = ell
        phi_s = 0.5 * kappa * ell_s
        psi_s = th + phi_s
        s_s = ell_s * _sinc_scalar(phi_s)
        out[k, 12] = xr[k, 0] + s_s * math.cos(psi_s) - xr[k + 1, 0]
        out[k, 13] = xr[k, 1] + s_s * math.sin(psi_s) - xr[k + 1, 1]
        out[k, 14] = max(v_next_free, 0.0) - xr[k + 1, 2]
        out[k, 15] = th + 2.0 * phi_s - xr[k + 1, 3]


@numba.njit(cache=True, nogil=True)
def _block_sum(a: FloatArray, lo: int, n: int) -> float:
    """``sum(a[lo:lo + n])`` for ``n <= 128`` in numpy's order (eight accumulators)."""
    if n < 8:
        res = 0.0
        for i in range(lo, lo + n):
            res += a[i]
        return res
    r0, r1, r2, r3 = a[lo], a[lo + 1], a[lo + 2], a[lo + 3]
    r4, r5, r6, r7 = a[lo + 4], a[lo + 5], a[lo + 6], a[lo + 7]
    i = 8
    stop = n - n % 8
    while i < stop:
        r0 += a[lo + i]
        r1 += a[lo + i + 1]
        r2 += a[lo + i + 2]
        r3 += a[lo + i + 3]
        r4 += a[lo + i + 4]
        r5 += a[lo + i + 5]
        r6 += a[lo + i + 6]
        r7 += a[lo + i + 7]
        i += 8
    res = ((r0 + r1) + (r2 + r3)) + ((r4 + r5) + (r6 + r7))
    while i < n:
        res += a[lo + i]
        i += 1
    return res


@numba.njit(cache=True, nogil=True)
def _pairwise_sum(
    a: FloatArray, lo: int, n: int, stack: NDArray[np.int64], vals: FloatArray
) -> float:
    """``sum(a[lo:lo + n])`` in numpy's pairwise order (``np.add.reduce`` of float64).

    Blocks of at most 128 entries (:func:`_block_sum`), halved at multiples of 8 above and
    the halves added: the same floating-point result as numpy's reduction, so a compiled sum
    equals the array expression it replaces bit for bit. The halving runs on an explicit
    stack (numba's cache cannot hold recursive functions): ``stack``, int, shape (3, d), and
    ``vals``, shape (d,), are work arrays, ``d > log2(n / 64)``.
    """
    if n <= 128:
        return _block_sum(a, lo, n)
    los, ns, phase = stack[0], stack[1], stack[2]
    phase[0] = 0
    top = 0
    nv = 0
    los[0] = lo
    ns[0] = n
    while top >= 0:
        m = ns[top]
        if m <= 128:
            vals[nv] = _block_sum(a, los[top], m)
            nv += 1
            top -= 1
            continue
        n2 = m // 2
        n2 -= n2 % 8
        if phase[top] == 0:  # the left half first
            phase[top] = 1
            los[top + 1], ns[top + 1], phase[top + 1] = los[top], n2, 0
            top += 1
        elif phase[top] == 1:  # then the right half
            phase[top] = 2
            los[top + 1], ns[top + 1], phase[top + 1] = los[top] + n2, m - n2, 0
            top += 1
        else:  # left + right
            vals[nv - 2] = vals[nv - 2] + vals[nv - 1]
            nv -= 1
            top -= 1
    return vals[0]


@numba.njit(cache=True, nogil=True)
def _generator_support_kernel(
    d0: FloatArray, d1: FloatArray, d3: FloatArray, g0: FloatArray, g1: FloatArray, g3: FloatArray
) -> FloatArray:
    """``sum_i |d0 g0_i + d1 g1_i + d3 g3_i|`` per entry of the direction arrays.

    The generator part of a zonotope's support in the directions ``(d0, d1, 0, d3)`` (the
    generators' rows 0, 1 and 3 given), shape of ``d0``; summed in numpy's order
    (:func:`_pairwise_sum`).
    """
    K, J = d0.shape
    m = g0.shape[0]
    out = np.empty((K, J))
    buf = np.empty(m)
    stack = np.empty((3, 64), dtype=np.int64)
    vals = np.empty(64)
    for k in range(K):
        for j in range(J):
            a, b, c = d0[k, j], d1[k, j], d3[k, j]
            for i in range(m):
                buf[i] = abs(a * g0[i] + b * g1[i] + c * g3[i])
            out[k, j] = 0.0 + _pairwise_sum(buf, 0, m, stack, vals)
    return out


@numba.njit(cache=True, nogil=True)
def _assemble_kernel(
    x0: FloatArray,
    xr: FloatArray,
    ur: FloatArray,
    XA: FloatArray,
    Xb: FloatArray,
    u_target: FloatArray,
    has_target: bool,
    robust: bool,
    Zc: FloatArray,
    Zg: FloatArray,
    Gi: FloatArray,
    P_loc: FloatArray,
    K_loc: FloatArray,
    prm: FloatArray,
    lin: FloatArray,
    P: FloatArray,
    q: FloatArray,
    G: FloatArray,
    h: FloatArray,
    lb: FloatArray,
    ub: FloatArray,
    S: FloatArray,
    s: FloatArray,
    margin_Z: FloatArray,
    margin_N: FloatArray,
    margin_F: FloatArray,
    b_tight: FloatArray,
) -> None:
    """The condensed QP of :meth:`_LTVMPC._assemble` (without extra state sets), in place.

    ``S`` (N + 1, 4, nz) and ``s`` (N + 1, 4) receive the prediction ``dx_k = S_k z + s_k``;
    ``P, q, G[:n_rows], h[:n_rows], lb, ub`` the QP; the margin arrays the tightening
    (:func:`_tighten_kernel`). ``lin`` (N, 16) is scratch for :func:`_linearize_kernel`.
    """
    N = ur.shape[0]
    nu = 2 * N
    m = Gi.shape[1]
    nz = nu + m
    dt = prm[_P_DT]
    scale = prm[_P_TTS] if has_target else 1.0
    _linearize_kernel(xr, ur, dt, prm[_P_L], lin)
    # ---- prediction: S_0 = [0 | -T_0^T G], s_0 = dx_0; S_{k+1} = A_k S_k + [.. B_k ..], etc.
    c0 = math.cos(xr[0, 3])
    s0 = math.sin(xr[0, 3])
    for r in range(4):
        for j in range(nu):
            S[0, r, j] = 0.0
    for i in range(m):
        g0 = Gi[0, i]
        g1 = Gi[1, i]
        S[0, 0, nu + i] = -(c0 * g0 - s0 * g1)
        S[0, 1, nu + i] = -(s0 * g0 + c0 * g1)
        S[0, 2, nu + i] = -Gi[2, i]
        S[0, 3, nu + i] = -Gi[3, i]
    for r in range(4):
        s[0, r] = x0[r] - xr[0, r]
    if robust:
        s[0, 0] -= c0 * Zc[0] - s0 * Zc[1]
        s[0, 1] -= s0 * Zc[0] + c0 * Zc[1]
        s[0, 2] -= Zc[2]
        s[0, 3] -= Zc[3]
    for k in range(N):
        a02, a12, a03, a13, a32 = lin[k, 0], lin[k, 1], lin[k, 2], lin[k, 3], lin[k, 4]
        for j in range(nz):
            x2 = S[k, 2, j]
            x3 = S[k, 3, j]
            S[k + 1, 0, j] = S[k, 0, j] + a02 * x2 + a03 * x3
            S[k + 1, 1, j] = S[k, 1, j] + a12 * x2 + a13 * x3
            S[k + 1, 2, j] = x2
            S[k + 1, 3, j] = x3 + a32 * x2
        j = 2 * k
        S[k + 1, 0, j] += lin[k, 5]
        S[k + 1, 1, j] += lin[k, 6]
        S[k + 1, 2, j] += lin[k, 7]
        S[k + 1, 3, j] += lin[k, 8]
        S[k + 1, 0, j + 1] += lin[k, 9]
        S[k + 1, 1, j + 1] += lin[k, 10]
        S[k + 1, 3, j + 1] += lin[k, 11]
        x2 = s[k, 2]
        x3 = s[k, 3]
        s[k + 1, 0] = s[k, 0] + a02 * x2 + a03 * x3 + lin[k, 12]
        s[k + 1, 1] = s[k, 1] + a12 * x2 + a13 * x3 + lin[k, 13]
        s[k + 1, 2] = x2 + lin[k, 14]
        s[k + 1, 3] = x3 + a32 * x2 + lin[k, 15]
    # ---- cost: sum_k dx_k^T T_k^T W_k T_k dx_k (W = Q, terminal P) + R + xi reg + target
    for i in range(nz):
        q[i] = 0.0
        for j in range(nz):
            P[i, j] = 0.0
    T = np.zeros((4, 4))
    T[2, 2] = 1.0
    T[3, 3] = 1.0
    Wk = np.zeros((4, 4))
    WT = np.empty((4, 4))
    Qs = np.empty((4, 4))
    QS = np.empty((4, nz))
    act = np.empty(nz, dtype=np.int64)
    for k in range(N + 1):
        ck = math.cos(xr[k, 3])
        sk = math.sin(xr[k, 3])
        T[0, 0] = ck
        T[0, 1] = sk
        T[1, 0] = -sk
        T[1, 1] = ck
        if k < N:
            for r in range(4):
                for c in range(4):
                    Wk[r, c] = prm[_P_Q + r] if r == c else 0.0
        else:
            for r in range(4):
                for c in range(4):
                    Wk[r, c] = P_loc[r, c]
        for r in range(4):
            for c in range(4):
                WT[r, c] = (
                    Wk[r, 0] * T[0, c]
                    + Wk[r, 1] * T[1, c]
                    + Wk[r, 2] * T[2, c]
                    + Wk[r, 3] * T[3, c]
                )
        for r in range(4):
            for c in range(4):
                Qs[r, c] = scale * (
                    T[0, r] * WT[0, c]
                    + T[1, r] * WT[1, c]
                    + T[2, r] * WT[2, c]
                    + T[3, r] * WT[3, c]
                )
        # columns that are nonzero at step k: du_j for j < k (causality) and all of xi
        na = 0
        for j in range(2 * k):
            act[na] = j
            na += 1
        for j in range(nu, nz):
            act[na] = j
            na += 1
        for t in range(na):
            j = act[t]
            for r in range(4):
                QS[r, j] = (
                    Qs[r, 0] * S[k, 0, j]
                    + Qs[r, 1] * S[k, 1, j]
                    + Qs[r, 2] * S[k, 2, j]
                    + Qs[r, 3] * S[k, 3, j]
                )
        for t in range(na):
            i = act[t]
            q[i] += (
                QS[0, i] * s[k, 0] + QS[1, i] * s[k, 1] + QS[2, i] * s[k, 2] + QS[3, i] * s[k, 3]
            )
            for u in range(t, na):
                j = act[u]
                P[i, j] += (
                    S[k, 0, i] * QS[0, j]
                    + S[k, 1, i] * QS[1, j]
                    + S[k, 2, i] * QS[2, j]
                    + S[k, 3, i] * QS[3, j]
                )
    for i in range(nz):
        for j in range(i + 1, nz):
            P[j, i] = P[i, j]
    for i in range(nu):
        P[i, i] += scale * prm[_P_R + i % 2]
    for i in range(nu, nz):
        P[i, i] += prm[_P_XI]
    if has_target:
        # applied input u = ubar_0 + K_loc (c_Z + G xi) (robust): rows L z + l0
        Lm = np.zeros((2, nz))
        Lm[0, 0] = 1.0
        Lm[1, 1] = 1.0
        l0 = np.empty(2)
        for a in range(2):
            l0[a] = ur[0, a] - u_target[a]
            if robust:
                l0[a] += (
                    K_loc[a, 0] * Zc[0]
                    + K_loc[a, 1] * Zc[1]
                    + K_loc[a, 2] * Zc[2]
                    + K_loc[a, 3] * Zc[3]
                )
                for i in range(m):
                    Lm[a, nu + i] = (
                        K_loc[a, 0] * Gi[0, i]
                        + K_loc[a, 1] * Gi[1, i]
                        + K_loc[a, 2] * Gi[2, i]
                        + K_loc[a, 3] * Gi[3, i]
                    )
        na = 0
        act[na] = 0
        act[na + 1] = 1
        na = 2
        for j in range(nu, nz):
            act[na] = j
            na += 1
        w0 = prm[_P_WT]
        w1 = prm[_P_WT + 1]
        for t in range(na):
            i = act[t]
            lw0 = Lm[0, i] * w0
            lw1 = Lm[1, i] * w1
            q[i] += lw0 * l0[0] + lw1 * l0[1]
            for u in range(na):
                j = act[u]
                P[i, j] += lw0 * Lm[0, j] + lw1 * Lm[1, j]
    # ---- tightened constraints C dx_k <= d_k at the constrained steps
    n_c = XA.shape[0]
    theta = np.empty(N + 1)
    for k in range(N + 1):
        theta[k] = xr[k, 3]
    _tighten_kernel(
        XA,
        Xb,
        Zc,
        Zg,
        theta,
        prm[_P_PE : _P_PE + 2],
        prm[_P_SPREAD_LO],
        prm[_P_SPREAD_HI],
        prm[_P_LEN],
        prm[_P_WID],
        margin_Z,
        margin_N,
        margin_F,
        b_tight,
    )
    r_blk = n_c + 4
    k0 = 0 if robust else 1
    v_lo = prm[_P_V_LO]
    v_hi = prm[_P_V_HI]
    dth_lo = prm[_P_DTH_LO]
    dth_hi = prm[_P_DTH_HI]
    for k in range(k0, N + 1):
        base = (k - k0) * r_blk
        for jc in range(n_c):
            h0 = XA[jc, 0]
            h1 = XA[jc, 1]
            row = base + jc
            for j in range(nz):
                G[row, j] = h0 * S[k, 0, j] + h1 * S[k, 1, j]
            d = b_tight[k, jc] - (xr[k, 0] * h0 + xr[k, 1] * h1)
            h[row] = d - (h0 * s[k, 0] + h1 * s[k, 1])
        row = base + n_c
        for j in range(nz):
            G[row, j] = S[k, 2, j]
            G[row + 1, j] = -S[k, 2, j]
            G[row + 2, j] = S[k, 3, j]
            G[row + 3, j] = -S[k, 3, j]
        h[row] = (v_hi - xr[k, 2]) - s[k, 2]
        h[row + 1] = (xr[k, 2] - v_lo) + s[k, 2]
        h[row + 2] = dth_hi - s[k, 3]
        h[row + 3] = -dth_lo + s[k, 3]
    for k in range(N):
        for a in range(2):
            lb[2 * k + a] = prm[_P_U_LO + a] - ur[k, a]
            ub[2 * k + a] = prm[_P_U_HI + a] - ur[k, a]
    for i in range(nu, nz):
        lb[i] = -1.0
        ub[i] = 1.0


# --------------------------------------------------------------------------------- the MPC
@dataclass
class _Plan:
    ubar: FloatArray
    xbar: FloatArray
    used: int = 0


@dataclass
class _Buffers:
    pred: FloatArray = field(default_factory=lambda: np.zeros(0))
    S: FloatArray = field(default_factory=lambda: np.zeros(0))
    QS: FloatArray = field(default_factory=lambda: np.zeros(0))
    s: FloatArray = field(default_factory=lambda: np.zeros(0))
    lin: FloatArray = field(default_factory=lambda: np.zeros(0))


@dataclass(frozen=True)
class _KernelData:
    """Per-tube constants of the compiled assembly (derived once from a cached :class:`TubeSet`).

    ``prm`` packs the scalars at the ``_P_*`` offsets; the bounds are those of
    :func:`tighten_constraints` for this tube (copied into each solve's result).
    """

    config: MPCConfig
    tube: TubeSet
    Zc: FloatArray
    Zg: FloatArray
    Gi: FloatArray
    P_loc: FloatArray
    K_loc: FloatArray
    prm: FloatArray
    v_bounds: FloatArray
    dtheta_bounds: FloatArray
    u_lo: FloatArray
    u_hi: FloatArray


class _LTVMPC:
    """Shared machinery of :class:`NominalMPC` and :class:`TubeMPC` (``robust`` switches)."""

    robust: bool = False

    def __init__(self, config: MPCConfig | None = None) -> None:
        self.config = config if config is not None else MPCConfig()
        self.model = KinematicBicycle(self.config.wheelbase)
        self._lqr_cache: OrderedDict[int, HeadingFrameLQR] = OrderedDict()
        self._tube_cache: OrderedDict[tuple[Any, ...], TubeSet] = OrderedDict()
        self._ws = QPWorkspace()
        self._buf = _Buffers()
        self._plan: _Plan | None = None
        self._Qloc = np.diag(np.asarray(self.config.Q, dtype=float))
        self._Rloc = np.diag(np.asarray(self.config.R, dtype=float))
        half = 0.5 * (self.config.u_hi - self.config.u_lo)
        self._Wt = self.config.target_weight * np.diag(1.0 / half**2)
        self._zero_Z = Zonotope(np.zeros(_N_X), np.zeros((_N_X, 0)))
        self._S_view = np.zeros((0, _N_X, 0))
        self._s_view = np.zeros((0, _N_X))
        self._zero_tubes: dict[int, TubeSet] = {}
        self._kernel_data: dict[int, _KernelData] = {}
        self._no_target = np.zeros(_N_U)
        self._wq = np.asarray(self.config.w_quantum, dtype=np.float64)
        self._u_lo, self._u_hi = self.config.u_lo, self.config.u_hi
        self._u_bounds = (self._u_lo.tolist(), self._u_hi.tolist())

    # ------------------------------------------------------------------ state
    def reset(self) -> None:
        """Forget the previous plan (warm/fallback state); caches of gains and tubes are kept."""
        self._plan = None

    # ------------------------------------------------------------------ gains and tubes
    def lqr(self, v_ref: float) -> HeadingFrameLQR:
        """Heading-frame LQR at the quantized design speed ``max(v_ref, v_floor)`` (cached)."""
        cfg = self.config
        key = round(max(float(v_ref), cfg.v_floor) / cfg.speed_quantum)
        hit = self._lqr_cache.get(key)
        if hit is not None:
            return hit
        speed = max(key * cfg.speed_quantum, cfg.v_floor)
        lqr = heading_frame_lqr(self.model, speed, cfg.dt, self._Qloc, self._Rloc, cfg.v_floor)
        self._lqr_cache[key] = lqr
        if len(self._lqr_cache) > 4 * cfg.cache_size:
            self._lqr_cache.popitem(last=False)
        return lqr

    def tube(self, v_ref: float, theta_ref: float, W: DisturbanceLike | None) -> TubeSet:
        """Gain and RPI tube for a reference speed/heading and a global-frame disturbance box.

        See the module docstring ("Caching of Z") for the conservative quantization.
        """
        cfg = self.config
        lqr = self.lqr(v_ref)
        if W is None or not self.robust:
            zt = self._zero_tubes.get(id(lqr))
            if zt is None or zt.lqr is not lqr:
                zero = np.zeros(2)
                zt = TubeSet(lqr, self._zero_Z, self._zero_Z, np.zeros((_N_X, 0)), True, zero, zero)
                if len(self._zero_tubes) > 4 * cfg.cache_size:
                    self._zero_tubes.clear()
                self._zero_tubes[id(lqr)] = zt
            return zt
        lo, hi = _box_of(W)
        wq = self._wq
        ratio = 0.0 if cfg.w_quantum_ratio is None else float(cfg.w_quantum_ratio)
        # uniform grid (ratio 0): floor/ceil to w_quantum; else the geometric grid
        ilo, ihi = np.empty(_N_X, dtype=np.int64), np.empty(_N_X, dtype=np.int64)
        lo_q, hi_q = np.empty(_N_X), np.empty(_N_X)
        _round_kernel(np.ascontiguousarray(lo), wq, ratio, False, ilo, lo_q)
        _round_kernel(np.ascontiguousarray(hi), wq, ratio, True, ihi, hi_q)
        ith = round(float(theta_ref) / cfg.heading_quantum) if cfg.W_frame == "global" else 0
        key = (round(lqr.speed / cfg.speed_quantum), ith, tuple(ilo.tolist()), tuple(ihi.tolist()))
        hit = self._tube_cache.get(key)
        if hit is not None:
            self._tube_cache.move_to_end(key)
            return hit
        th_q = ith * cfg.heading_quantum
        T = heading_frame(th_q) if cfg.W_frame == "global" else np.eye(_N_X)
        center = T @ (0.5 * (lo_q + hi_q))
        Gw = T @ np.diag(0.5 * (hi_q - lo_q))
        Gw = Gw[:, np.abs(Gw).sum(axis=0) > 0.0]
        rho = float(np.hypot(*np.maximum(np.abs(lo_q[:2]), np.abs(hi_q[:2]))))
        infl = 2.0 * np.sin(0.25 * cfg.heading_quantum) * rho if cfg.W_frame == "global" else 0.0
        if infl > 0.0:
            Gw = np.hstack([Gw, infl * np.eye(_N_X)[:, :2]])
        W_loc = Zonotope(center, Gw)
        Z = mrpi_zonotope(lqr.A_K, W_loc, eps=cfg.mrpi_eps, max_order=cfg.mrpi_max_order)
        block = Gw.shape[1]
        if Z.n_generators % max(block, 1) != 0:
            block += _N_X  # mrpi inflates rank-deficient W by the identity (4 extra columns)
        G_init, exact = inner_zonotope(Z, cfg.init_generators, block)
        KZ = Z.linear_map(lqr.K_loc)
        eye = np.eye(_N_U)
        ts = TubeSet(
            lqr=lqr,
            Z_local=Z,
            W_local=W_loc,
            G_init=G_init,
            init_exact=exact,
            KZ_lo=-KZ.support(-eye),
            KZ_hi=KZ.support(eye),
        )
        self._tube_cache[key] = ts
        if len(self._tube_cache) > cfg.cache_size:
            self._tube_cache.popitem(last=False)
        return ts

    # ------------------------------------------------------------------ solve
    def solve(
        self,
        x: ArrayLike,
        x_ref: ArrayLike,
        u_ref: ArrayLike,
        X_c: HPolytope,
        W: DisturbanceLike | None = None,
        u_target: ArrayLike | None = None,
        terminal_set: HPolytope | None = None,
        state_sets: Mapping[int, HPolytope] | None = None,
        face_steps: NDArray[np.bool_] | None = None,
        tube: TubeSet | None = None,
        shift_on_failure: bool = True,
        terminal_equality: bool = False,
    ) -> MPCSolution:
        """Solve the MPC for the current (perceived) state; never raises on infeasibility.

        Parameters
        ----------
        x : array_like, shape (4,)
            Current state ``[p_x, p_y, v, theta]`` (m, m, m/s, rad).
        x_ref : array_like, shape (N + 1, 4)
            Reference states at ``t + k dt`` (headings unwrapped along the horizon).
        u_ref : array_like, shape (N, 2)
            Reference inputs (see :func:`inputs_from_states`).
        X_c : HPolytope
            Convex free region on ``(p_x, p_y)`` (IRIS); the car's footprint must stay inside.
        W : DisturbanceBound, (lo, hi) tuple or Zonotope, optional
            One-step disturbance set, in the frame set by ``config.W_frame`` (required by
            :class:`TubeMPC`, ignored by
            :class:`NominalMPC`); a Zonotope is replaced by its bounding box.
        u_target : array_like, shape (2,), optional
            Policy-target mode: minimize ``target_weight ||u - u_target||²`` (normalized inputs)
            of the *applied* input plus ``target_tracking_scale`` times the tracking cost.
        terminal_set : HPolytope, optional
            Extra constraint ``xbar_N in terminal_set`` (4-D, e.g. the backup's tube).
        state_sets : mapping of int to HPolytope, optional
            Extra constraints ``xbar_k in state_sets[k]`` (4-D), ``k in 0..N``.
        face_steps : ndarray of bool, shape (N + 1, n_c), optional
            A time-varying free region: face ``j`` of ``X_c`` constrains step ``k`` only where
            ``face_steps[k, j]``, so step ``k``'s region is ``X_c^k = {p : H_j p <= b_j for the
            active j}`` (the faces that separate obstacles whose time window does not meet
            step ``k``'s are left out there; see :meth:`SafetyFilter._iris_region
            <safe_tube_env.wrappers.safety_filter.SafetyFilter._iris_region>`). The inactive
            entries of the returned ``constraints.b_tight`` are ``+inf``. Default: every face
            at every step. Rows active at no step are dropped (``constraints`` then lists the
            others only).
        tube : TubeSet, optional
            Use this tube (gain ``K``, ``Z`` and its initial-constraint generators) instead of
            the one :meth:`tube` gives for ``x_ref[0]`` and ``W`` (``W`` is then not used). A
            previous solve's ``MPCSolution.tube`` keeps that solve's tightening exactly, which
            the recursive-feasibility argument of the shifted solution needs
            (``docs/tube_mpc.md``).
        terminal_equality : bool, default False
            End the nominal on the reference, ``xbar_N = x_ref_N``, as equality rows of the
            QP (solved exactly by the active-set backends; a pair of opposite inequalities
            would hold only to the solver's primal tolerance). The terminal set of the
            recursive-feasibility argument (``docs/tube_mpc.md``).
        shift_on_failure : bool, default True
            On an infeasible QP, fall back to the shifted previous plan (status
            ``"fallback"``, advancing it) or to braking (``"infeasible"``). ``False`` reports
            ``"infeasible"`` and leaves the previous plan untouched, for a caller that has
            another QP to try before falling back.

        Returns
        -------
        MPCSolution
        """
        cfg = self.config
        N = cfg.horizon
        t0 = time.perf_counter()
        x0 = np.array(x, dtype=float).reshape(-1)
        xr = np.array(x_ref, dtype=float)
        ur = np.array(u_ref, dtype=float)
        if x0.shape != (_N_X,) or xr.shape != (N + 1, _N_X) or ur.shape != (N, _N_U):
            raise ValueError(
                f"need x (4,), x_ref ({N + 1}, 4), u_ref ({N}, 2); got {x0.shape}, {xr.shape}, "
                f"{ur.shape}"
            )
        if X_c.dim != 2:
            raise ValueError(f"X_c must be a 2-D HPolytope, got dimension {X_c.dim}")
        if self.robust and W is None and tube is None:
            raise ValueError("TubeMPC.solve needs a disturbance set W (or a tube)")
        if face_steps is not None:
            face_steps = np.asarray(face_steps)
            if face_steps.dtype != np.bool_ or face_steps.shape != (N + 1, X_c.n_constraints):
                raise ValueError(
                    f"face_steps must be a bool array of shape ({N + 1}, {X_c.n_constraints}) "
                    f"(steps 0..N x faces of X_c), got {face_steps.dtype} {face_steps.shape}"
                )
            keep = face_steps.any(axis=0)
            if not keep.all():  # rows that constrain no step
                X_c = HPolytope(X_c.A[keep], X_c.b[keep])
                face_steps = face_steps[:, keep]
            if face_steps.all():
                face_steps = None
        th_ref0 = float(xr[0, 3])
        x0[3] = th_ref0 + ((float(x0[3]) - th_ref0 + math.pi) % (2.0 * math.pi) - math.pi)
        try:
            ts = tube if tube is not None else self.tube(xr[0, 2], xr[0, 3], W)
        except ValueError:
            ts = self.tube(xr[0, 2], xr[0, 3], None)
            return self._fallback(x0, xr, ts, {"z_s": time.perf_counter() - t0}, None)
        if float(x0[2]) < cfg.recovery_speed:
            X_c = self._recovery_region(x0, xr, X_c, ts, face_steps)
        t1 = time.perf_counter()
        timings = {"z_s": t1 - t0}
        lookahead = cfg.lookahead_time > 0.0
        args = (x0, xr, ur, X_c, ts, u_target, terminal_set, state_sets)
        cons = self._assemble(*args, lookahead, face_steps)
        if terminal_equality:
            self._ws.set_equalities(self._S_view[N], -self._s_view[N])
        t2 = time.perf_counter()
        timings["assembly_s"] = t2 - t1
        opts = dict(cfg.solver_options)
        res = solve_qp(self._ws, cfg.solver, opts)
        timings["solve_s"] = res.solve_s
        if lookahead and (not res.found or res.x is None):
            # the drift look-ahead is a viability margin, not a constraint of the problem
            cons = self._assemble(*args, False, face_steps)
            if terminal_equality:
                self._ws.set_equalities(self._S_view[N], -self._s_view[N])
            res = solve_qp(self._ws, cfg.solver, opts)
            timings["solve_s"] += res.solve_s
        if not res.found or res.x is None:
            return self._fallback(x0, xr, ts, timings, cons, shift_on_failure)
        return self._extract(res.x, x0, xr, ur, ts, timings, cons)

    # ------------------------------------------------------------------ internals
    def _recovery_region(
        self,
        x0: FloatArray,
        xr: FloatArray,
        X_c: HPolytope,
        ts: TubeSet,
        face_steps: NDArray[np.bool_] | None = None,
    ) -> HPolytope:
        """``X_c`` with the faces the current state violates relaxed (``recovery_speed``).

        The violation of face ``j`` is ``max_k H_j (p - R_0 c_Z) - b_tight[k, j]`` over the
        constrained steps ``k`` (those where the face is active, see ``face_steps`` of
        :meth:`solve`), with ``p`` the perceived position and ``R_0 c_Z`` the tube centre
        (global frame): the amount by which standing still violates the tightened constraint.
        Faces with no violation are unchanged (the region is ``X_c`` itself if none is
        violated).
        """
        N = self.config.horizon
        steps = np.arange(0 if self.robust else 1, N + 1)
        zero = np.zeros(_N_U)
        tc = tighten_constraints(X_c.A, X_c.b, ts.Z_local, xr[:, 3], self.config, zero, zero, steps)
        th = float(xr[0, 3])
        cz = np.asarray(ts.Z_local.center, dtype=float)
        c, s = math.cos(th), math.sin(th)
        p = x0[:2] - np.array([c * cz[0] - s * cz[1], s * cz[0] + c * cz[1]])
        viol = (X_c.A @ p)[None, :] - tc.b_tight[steps]
        if face_steps is not None:
            viol = np.where(face_steps[steps], viol, -np.inf)
        delta = np.maximum(viol.max(axis=0), 0.0)
        if not np.any(delta > 0.0):
            return X_c
        return HPolytope(X_c.A, X_c.b + delta + 1e-6 * (delta > 0.0))

    def _tube_kernel_data(self, ts: TubeSet) -> _KernelData:
        """Constants of the compiled assembly for ``ts`` (computed once per cached tube)."""
        kd = self._kernel_data.get(id(ts))
        if kd is not None and kd.tube is ts and kd.config is self.config:
            return kd
        cfg = self.config
        Zc = np.ascontiguousarray(ts.Z_local.center, dtype=np.float64)
        Zg = np.ascontiguousarray(ts.Z_local.generators, dtype=np.float64)
        Gi = (
            np.ascontiguousarray(ts.G_init, dtype=np.float64)
            if self.robust
            else np.zeros((_N_X, 0))
        )
        v_bounds, dtheta_bounds, spread_lo, spread_hi = _tube_bounds(Zc, Zg, cfg)
        u_lo = cfg.u_lo - ts.KZ_lo
        u_hi = cfg.u_hi - ts.KZ_hi
        prm = np.zeros(_N_PRM)
        prm[_P_DT] = cfg.dt
        prm[_P_L] = self.model.wheelbase
        prm[_P_TTS] = cfg.target_tracking_scale
        prm[_P_XI] = cfg.xi_regularization
        prm[_P_Q : _P_Q + 4] = np.diag(self._Qloc)
        prm[_P_R : _P_R + 2] = np.diag(self._Rloc)
        prm[_P_WT : _P_WT + 2] = np.diag(self._Wt)
        prm[_P_PE : _P_PE + 2] = cfg.perception_error
        prm[_P_SPREAD_LO] = spread_lo
        prm[_P_SPREAD_HI] = spread_hi
        prm[_P_LEN] = cfg.car_length
        prm[_P_WID] = cfg.car_width
        prm[_P_V_LO], prm[_P_V_HI] = v_bounds
        prm[_P_DTH_LO], prm[_P_DTH_HI] = dtheta_bounds
        prm[_P_U_LO : _P_U_LO + 2] = u_lo
        prm[_P_U_HI : _P_U_HI + 2] = u_hi
        kd = _KernelData(
            config=cfg,
            tube=ts,
            Zc=Zc,
            Zg=Zg,
            Gi=Gi,
            P_loc=np.ascontiguousarray(ts.lqr.P_loc, dtype=np.float64),
            K_loc=np.ascontiguousarray(ts.lqr.K_loc, dtype=np.float64),
            prm=prm,
            v_bounds=v_bounds,
            dtheta_bounds=dtheta_bounds,
            u_lo=u_lo,
            u_hi=u_hi,
        )
        if len(self._kernel_data) > 2 * cfg.cache_size + 8:
            self._kernel_data.clear()
        self._kernel_data[id(ts)] = kd
        return kd

    def _assemble(
        self,
        x0: FloatArray,
        xr: FloatArray,
        ur: FloatArray,
        X_c: HPolytope,
        ts: TubeSet,
        u_target: ArrayLike | None,
        terminal_set: HPolytope | None,
        state_sets: Mapping[int, HPolytope] | None,
        lookahead: bool = False,
        face_steps: NDArray[np.bool_] | None = None,
    ) -> TightenedConstraints:
        cfg = self.config
        N = cfg.horizon
        nu = N * _N_U
        kd = self._tube_kernel_data(ts)
        m = kd.Gi.shape[1]
        nz = nu + m
        extra: list[tuple[int, HPolytope]] = []
        if state_sets:
            extra.extend((int(k), P) for k, P in state_sets.items())
        if terminal_set is not None:
            extra.append((N, terminal_set))
        for k, P in extra:
            if not (0 <= k <= N) or P.dim != _N_X:
                raise ValueError(f"state set for step {k} must be a 4-D HPolytope, k in 0..{N}")
        n_extra = sum(P.n_constraints for _, P in extra)
        if lookahead:
            n_extra += N * X_c.n_constraints
        if u_target is not None:
            ut = np.asarray(u_target, dtype=np.float64).reshape(_N_U)
        else:
            ut = self._no_target
        n_c = X_c.n_constraints
        n_steps = N + 1 if self.robust else N
        nrow = n_steps * (n_c + 4)
        ws = self._ws
        ws.ensure(nz, nrow + n_extra)
        buf = self._buf
        if buf.S.shape != (N + 1, _N_X, nz):
            buf.S = np.zeros((N + 1, _N_X, nz))
        if buf.s.shape != (N + 1, _N_X):
            buf.s = np.zeros((N + 1, _N_X))
            buf.lin = np.zeros((N, 16))
        S, s = buf.S, buf.s
        margin_Z = np.empty((N + 1, n_c))
        margin_F = np.empty((N + 1, n_c))
        b_tight = np.empty((N + 1, n_c))
        margin_N = np.empty(n_c)
        # Linearization along the reference, condensing, cost, tightening and constraint rows
        # (dx_k = S_k z + s_k; rows C dx_k <= d_k for all constrained steps), one compiled pass.
        _assemble_kernel(
            x0,
            xr,
            ur,
            np.ascontiguousarray(X_c.A, dtype=np.float64),
            np.ascontiguousarray(X_c.b, dtype=np.float64),
            ut,
            u_target is not None,
            self.robust,
            kd.Zc,
            kd.Zg,
            kd.Gi,
            kd.P_loc,
            kd.K_loc,
            kd.prm,
            buf.lin,
            ws.P,
            ws.q,
            ws.G,
            ws.h,
            ws.lb,
            ws.ub,
            S,
            s,
            margin_Z,
            margin_N,
            margin_F,
            b_tight,
        )
        k0 = 0 if self.robust else 1
        if face_steps is not None:
            # inactive faces: the row 0 <= 1 (always satisfied, never active)
            for k in range(k0, N + 1):
                off = (k - k0) * (n_c + 4) + np.flatnonzero(~face_steps[k])
                ws.G[off] = 0.0
                ws.h[off] = 1.0
            b_tight[~face_steps] = np.inf
        row = nrow
        for k, P in extra:
            p = P.n_constraints
            np.matmul(P.A, S[k], out=ws.G[row : row + p])
            ws.h[row : row + p] = P.b - P.A @ (xr[k] + s[k])
            row += p
        if lookahead:
            row = self._lookahead_rows(row, X_c, xr, S, s, kd, margin_N, margin_F, face_steps)
        self._S_view, self._s_view = S, s
        return TightenedConstraints(
            steps=np.arange(k0, N + 1),
            H=X_c.A,
            b=X_c.b,
            b_tight=b_tight,
            margin_Z=margin_Z,
            margin_N=margin_N,
            margin_F=margin_F,
            v_bounds=kd.v_bounds.copy(),
            dtheta_bounds=kd.dtheta_bounds.copy(),
            u_lo=kd.u_lo.copy(),
            u_hi=kd.u_hi.copy(),
        )

    def _lookahead_rows(
        self,
        row: int,
        X_c: HPolytope,
        xr: FloatArray,
        S: FloatArray,
        s: FloatArray,
        kd: _KernelData,
        margin_N: FloatArray,
        margin_F: FloatArray,
        face_steps: NDArray[np.bool_] | None = None,
    ) -> int:
        """Write the drift look-ahead rows of steps ``1..N`` from ``row``; return the next row.

        Face ``j`` at step ``k``: ``H_j (p + T v_k (theta - theta_k) n_k) <= b_j - margin_N[j] -
        margin_F[k, j] - h_Z(d)`` for every state ``(p, theta)`` of the tube around the nominal
        one, with ``n_k = (-sin theta_k, cos theta_k)``, ``v_k``, ``theta_k`` the reference's,
        and ``d = (H_j R_k, 0, T v_k H_j n_k)`` the direction in the heading frame (its exact
        support on ``Z``). On ``dx_k = S_k z + s_k`` (see :attr:`MPCConfig.lookahead_time`).
        """
        ws = self._ws
        T = self.config.lookahead_time
        N = self.config.horizon
        A = np.ascontiguousarray(X_c.A, dtype=np.float64)
        n_c = A.shape[0]
        # all steps k = 1..N at once, shape (N, n_c[, ...]); the elementwise operations and the
        # reductions are those of the per-step formulas (the same floating-point results)
        th = xr[1:, 3]
        c = np.array([math.cos(float(t)) for t in th])[:, None]
        sn = np.array([math.sin(float(t)) for t in th])[:, None]
        a0, a1 = A[None, :, 0], A[None, :, 1]
        d0 = a0 * c + a1 * sn
        d1 = -a0 * sn + a1 * c
        reach = T * np.maximum(xr[1:, 2], 0.0)[:, None]
        dth = reach * d1
        supp = d0 * kd.Zc[0] + d1 * kd.Zc[1] + dth * kd.Zc[3]
        if kd.Zg.shape[1]:
            Zg = np.ascontiguousarray(kd.Zg, dtype=np.float64)
            supp = supp + _generator_support_kernel(d0, d1, dth, Zg[0], Zg[1], Zg[3])
        b_look = X_c.b - margin_N - margin_F[1:] - supp
        G = ws.G[row : row + N * n_c].reshape(N, n_c, -1)
        np.matmul(A, S[1:, :2], out=G)
        G += dth[:, :, None] * S[1:, None, 3]
        p = xr[1:, :2] + s[1:, :2]
        h = b_look - np.matmul(A, p[:, :, None])[:, :, 0] - dth * s[1:, None, 3]
        ws.h[row : row + N * n_c] = h.reshape(-1)
        if face_steps is not None:
            off = row + np.flatnonzero(~face_steps[1:])
            ws.G[off] = 0.0
            ws.h[off] = 1.0
        return row + N * n_c

    def _clip_input(self, u_raw: FloatArray) -> tuple[FloatArray, bool]:
        """``clip(u_raw, U)`` and whether ``u_raw`` was in ``U`` to 1e-6 (false if not a number)."""
        lo, hi = self._u_bounds
        u0, u1 = float(u_raw[0]), float(u_raw[1])
        excess = max(0.0, lo[0] - u0, lo[1] - u1, u0 - hi[0], u1 - hi[1])
        in_bounds = excess <= 1e-6 and u0 == u0 and u1 == u1
        return np.clip(u_raw, self._u_lo, self._u_hi), in_bounds

    def _extract(
        self,
        z: FloatArray,
        x0: FloatArray,
        xr: FloatArray,
        ur: FloatArray,
        ts: TubeSet,
        timings: dict[str, float],
        cons: TightenedConstraints,
    ) -> MPCSolution:
        cfg = self.config
        N = cfg.horizon
        nu = N * _N_U
        dX = self._S_view @ z + self._s_view
        xbar = xr + dX
        ubar = ur + z[:nu].reshape(N, _N_U)
        T0 = heading_frame(xr[0, 3])
        K = ts.lqr.K_loc @ T0  # = ts.lqr.global_gain(theta_ref_0)
        u_raw = ubar[0] + K @ (x0 - xbar[0])
        u, in_bounds = self._clip_input(u_raw)
        ws = self._ws
        cost = float(0.5 * z @ ws.P @ z + ws.q @ z)
        self._plan = _Plan(ubar=ubar.copy(), xbar=xbar.copy())
        return MPCSolution(
            u=u,
            ubar=ubar,
            xbar=xbar,
            status="ok",
            timings=timings,
            Z=ts.Z_local.linear_map(T0.T),
            Z_local=ts.Z_local,
            K=K,
            W=ts.W_local if self.robust else None,
            constraints=cons,
            u_in_bounds=in_bounds,
            cost=cost,
            solver=cfg.solver,
            tube=ts,
        )

    def _fallback(
        self,
        x0: FloatArray,
        xr: FloatArray,
        ts: TubeSet,
        timings: dict[str, float],
        cons: TightenedConstraints | None,
        shift: bool = True,
    ) -> MPCSolution:
        cfg = self.config
        N = cfg.horizon
        T0 = heading_frame(xr[0, 3])
        K = ts.lqr.K_loc @ T0  # = ts.lqr.global_gain(theta_ref_0)
        timings.setdefault("assembly_s", 0.0)
        timings.setdefault("solve_s", 0.0)
        plan = self._plan
        status: Status
        if shift and plan is not None and plan.used + 1 < N:
            plan.used += 1
            j = plan.used
            ubar = np.vstack([plan.ubar[j:], np.repeat(plan.ubar[-1:], j, axis=0)])
            xbar = np.vstack([plan.xbar[j:], np.repeat(plan.xbar[-1:], j, axis=0)])
            u_raw = ubar[0] + K @ (x0 - xbar[0])
            status = "fallback"
        else:
            if shift:
                self._plan = None
            dx = x0 - xr[0]
            e_lat = -np.sin(xr[0, 3]) * dx[0] + np.cos(xr[0, 3]) * dx[1]
            delta = cfg.fallback_heading_gain * float(_wrap(xr[0, 3] - x0[3])) - np.arctan2(
                cfg.fallback_lateral_gain * e_lat, max(float(x0[2]), 1.0)
            )
            u_raw = np.array([cfg.a_min, delta])
            ubar = np.repeat(u_raw[None, :], N, axis=0)
            xbar = xr.copy()
            status = "infeasible"
        u_raw = np.where(np.isfinite(u_raw), u_raw, np.array([cfg.a_min, 0.0]))
        u, in_bounds = self._clip_input(u_raw)
        return MPCSolution(
            u=u,
            ubar=ubar,
            xbar=xbar,
            status=status,
            timings=timings,
            Z=ts.Z_local.linear_map(T0.T),
            Z_local=ts.Z_local,
            K=K,
            W=ts.W_local if self.robust else None,
            constraints=cons,
            u_in_bounds=in_bounds,
            cost=float("nan"),
            solver=cfg.solver,
            tube=ts,
        )


class NominalMPC(_LTVMPC):
    """Nominal LTV MPC: the tube MPC's QP with ``Z = {0}`` and ``xbar_0 = x`` (``robust=False``).

    Parameters
    ----------
    config : MPCConfig, optional
    """

    robust = False


class TubeMPC(_LTVMPC):
    """Robust tube MPC (Mayne, Seron & Raković 2005) with a heading-frame LQR tube.

    ``solve(x, x_ref, u_ref, X_c, W, u_target=None, terminal_set=None, state_sets=None)``; see
    :meth:`_LTVMPC.solve` and the module docstring.

    Parameters
    ----------
    config : MPCConfig, optional
    """

    robust = True
