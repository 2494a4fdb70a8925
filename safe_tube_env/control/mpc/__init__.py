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

Modules
-------
* :mod:`~safe_tube_env.control.mpc.config`: :class:`MPCConfig` and the result types;
* :mod:`~safe_tube_env.control.mpc.tube`: tube-set utilities and the cache-key rounding;
* :mod:`~safe_tube_env.control.mpc.tightening`: constraint tightening by the tube;
* :mod:`~safe_tube_env.control.mpc.kernels`: the compiled per-solve kernels;
* :mod:`~safe_tube_env.control.mpc.controller`: :class:`NominalMPC`, :class:`TubeMPC`.
"""

from __future__ import annotations

from safe_tube_env.control.mpc.config import (
    MPCConfig,
    MPCSolution,
    TightenedConstraints,
    TubeSet,
)
from safe_tube_env.control.mpc.controller import NominalMPC, TubeMPC, inputs_from_states
from safe_tube_env.control.mpc.tightening import footprint_support, tighten_constraints, tube_bounds
from safe_tube_env.control.mpc.tube import error_in_tube, inner_zonotope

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
    "tube_bounds",
]
