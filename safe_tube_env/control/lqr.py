"""Discrete LQR and the heading-frame ancillary gain of the tube MPC.

The tube MPC (Mayne, Seron & Raković 2005, "Robust model predictive control of constrained linear
systems with bounded disturbances", Automatica 41) applies ``u = ubar + K (x - xbar)``. The error
``e = x - xbar`` then evolves as ``e+ = A_K e + w`` with ``A_K = A + B K`` (DESIGN §5, "Tube").

For the kinematic bicycle the linearization at heading ``theta`` is the heading-0 linearization seen
through a rotation: with ``T(theta) = blockdiag(R(theta)^T, 1, 1)``,

.. math::

    A(\\theta) = T(\\theta)^\\top A_0 T(\\theta), \\qquad B(\\theta) = T(\\theta)^\\top B_0 .

A gain designed on the *local* (reference-heading) error ``e_loc = T(theta_ref) e`` therefore gives
the closed loop ``A(theta) + B(theta) K_loc T(theta) = T^T (A_0 + B_0 K_loc) T``: one constant
matrix per speed, whatever the heading. A fixed global-frame gain does not have this property and
loses stability as the heading turns (spectral radius > 1 at ``theta = pi/2``; see the tests).
At standstill the lateral dynamics are uncontrollable (``dp_y / d delta = 0`` when ``v = 0``), so
the gain is designed at a speed floor ``max(v, v_floor)``.

Pure numpy/scipy; imports no gymnasium.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.linalg
from numpy.typing import ArrayLike, NDArray

from safe_tube_env.dynamics import KinematicBicycle

FloatArray = NDArray[np.float64]

__all__ = [
    "HeadingFrameLQR",
    "dlqr",
    "heading_frame",
    "heading_frame_lqr",
    "heading_frame_model",
    "spectral_radius",
]


def dlqr(A: ArrayLike, B: ArrayLike, Q: ArrayLike, R: ArrayLike) -> tuple[FloatArray, FloatArray]:
    """Infinite-horizon discrete LQR, ``u = K x``.

    Solves the discrete algebraic Riccati equation (``scipy.linalg.solve_discrete_are``)

    .. math::

        P = A^\\top P A - A^\\top P B (R + B^\\top P B)^{-1} B^\\top P A + Q

    and returns ``K = -(R + B^T P B)^{-1} B^T P A``.

    Parameters
    ----------
    A : array_like, shape (n, n)
        State matrix.
    B : array_like, shape (n, m)
        Input matrix.
    Q : array_like, shape (n, n)
        State weight, symmetric positive semi-definite.
    R : array_like, shape (m, m)
        Input weight, symmetric positive definite.

    Returns
    -------
    K : ndarray, shape (m, n)
        Feedback gain (sign convention ``u = K x``, so ``A + B K`` is the closed loop).
    P : ndarray, shape (n, n)
        Stabilizing DARE solution (the cost-to-go ``x^T P x``).

    Raises
    ------
    ValueError
        If the shapes are inconsistent.
    numpy.linalg.LinAlgError
        If the DARE has no stabilizing solution (e.g. ``(A, B)`` not stabilizable).
    """
    A = np.asarray(A, dtype=float)
    B = np.asarray(B, dtype=float)
    Q = np.asarray(Q, dtype=float)
    R = np.asarray(R, dtype=float)
    n, m = B.shape
    if A.shape != (n, n) or Q.shape != (n, n) or R.shape != (m, m):
        raise ValueError(
            f"inconsistent shapes: A {A.shape}, B {B.shape}, Q {Q.shape}, R {R.shape}; "
            f"expected A ({n}, {n}), Q ({n}, {n}), R ({m}, {m})"
        )
    P = scipy.linalg.solve_discrete_are(A, B, Q, R)
    P = 0.5 * (P + P.T)
    K = -np.linalg.solve(R + B.T @ P @ B, B.T @ P @ A)
    return K, P


def heading_frame(theta: ArrayLike) -> FloatArray:
    """Global-to-local transform ``T(theta) = blockdiag(R(theta)^T, 1, 1)``.

    ``T @ e`` expresses a state error ``e = [dp_x, dp_y, dv, dtheta]`` in the frame of heading
    ``theta``: longitudinal and lateral position error, speed and heading error. ``T`` is
    orthogonal, so the inverse map is ``T.T``.

    Parameters
    ----------
    theta : array_like, shape (...)
        Reference heading, rad.

    Returns
    -------
    ndarray, shape (..., 4, 4)
    """
    theta = np.asarray(theta, dtype=float)
    c, s = np.cos(theta), np.sin(theta)
    T = np.zeros((*theta.shape, 4, 4))
    T[..., 0, 0] = c
    T[..., 0, 1] = s
    T[..., 1, 0] = -s
    T[..., 1, 1] = c
    T[..., 2, 2] = 1.0
    T[..., 3, 3] = 1.0
    return T


def heading_frame_model(
    model: KinematicBicycle, v: float, dt: float
) -> tuple[FloatArray, FloatArray]:
    """Linearized bicycle in the heading frame: straight driving at heading 0 and speed ``v``.

    Parameters
    ----------
    model : KinematicBicycle
        The ego model.
    v : float
        Linearization speed, m/s (the caller applies the speed floor).
    dt : float
        Step, s.

    Returns
    -------
    A_loc : ndarray, shape (4, 4)
    B_loc : ndarray, shape (4, 2)
        Jacobians at ``x = [0, 0, v, 0]``, ``u = [0, 0]``.
    """
    A, B = model.jacobians(np.array([0.0, 0.0, float(v), 0.0]), np.zeros(2), dt)
    return A, B


def spectral_radius(M: ArrayLike) -> float:
    """Largest eigenvalue modulus of a square matrix."""
    return float(np.max(np.abs(np.linalg.eigvals(np.asarray(M, dtype=float)))))


@dataclass(frozen=True)
class HeadingFrameLQR:
    """The ancillary gain of the tube, designed in the reference heading frame.

    Attributes
    ----------
    speed : float
        Design speed ``max(v, v_floor)``, m/s.
    A_loc, B_loc : ndarray, shapes (4, 4), (4, 2)
        Heading-frame linearization (:func:`heading_frame_model`).
    K_loc : ndarray, shape (2, 4)
        Local-frame gain, ``u - ubar = K_loc T(theta_ref) (x - xbar)``.
    P_loc : ndarray, shape (4, 4)
        DARE solution in the local frame (the MPC's terminal cost).
    A_K : ndarray, shape (4, 4)
        Local closed loop ``A_loc + B_loc K_loc`` (Schur stable).
    """

    speed: float
    A_loc: FloatArray
    B_loc: FloatArray
    K_loc: FloatArray
    P_loc: FloatArray
    A_K: FloatArray

    def global_gain(self, theta_ref: float) -> FloatArray:
        """Global-frame gain ``K_loc T(theta_ref)``, shape (2, 4)."""
        return self.K_loc @ heading_frame(theta_ref)


def heading_frame_lqr(
    model: KinematicBicycle,
    v: float,
    dt: float,
    Q: ArrayLike,
    R: ArrayLike,
    v_floor: float = 3.0,
) -> HeadingFrameLQR:
    """Heading-frame LQR at the speed floor ``max(v, v_floor)`` (DESIGN §5).

    Parameters
    ----------
    model : KinematicBicycle
        The ego model.
    v : float
        Reference speed, m/s.
    dt : float
        Step, s.
    Q : array_like, shape (4, 4)
        Local-frame state weight on ``[longitudinal, lateral, speed, heading]`` errors.
    R : array_like, shape (2, 2)
        Input weight on ``[a, delta]``.
    v_floor : float, default 3.0
        Minimum design speed, m/s; must be positive (the lateral error is uncontrollable at 0).

    Returns
    -------
    HeadingFrameLQR
    """
    if not np.isfinite(v_floor) or v_floor <= 0.0:
        raise ValueError(f"v_floor must be a positive finite speed in m/s, got {v_floor!r}")
    speed = max(float(v), float(v_floor))
    A_loc, B_loc = heading_frame_model(model, speed, dt)
    K, P = dlqr(A_loc, B_loc, Q, R)
    return HeadingFrameLQR(
        speed=speed, A_loc=A_loc, B_loc=B_loc, K_loc=K, P_loc=P, A_K=A_loc + B_loc @ K
    )
