"""Discrete kinematic bicycle model of the ego car and its closed-form Jacobians.

State ``x = [p_x, p_y, v, theta]`` (m, m, m/s, rad), input ``u = [a, delta]`` (m/s², rad).
The update is the paper's exact arc update (Sec. II, ego model; DESIGN §5): with curvature
``kappa = tan(delta) / L`` and travelled distance ``l = v dt + a dt² / 2``,

.. math::

    p_x^+ = p_x + l \\cos(\\theta + \\kappa l / 2)\\,\\mathrm{sinc}(\\kappa l / 2), \\qquad
    p_y^+ = p_y + l \\sin(\\theta + \\kappa l / 2)\\,\\mathrm{sinc}(\\kappa l / 2),

    v^+ = v + a\\,dt, \\qquad \\theta^+ = \\theta + \\kappa l,

which equals ``(sin(theta + kappa l) - sin(theta)) / kappa`` etc. and is smooth at ``kappa = 0``
without a branch (``sinc(phi) = sin(phi) / phi``). The car never reverses: under braking the speed
stops at zero inside the step and ``l`` is the distance to standstill, ``v^2 / (-2 a)``.

In general ``l`` is the integral of the clamped speed ramp ``max(v + a t, 0)`` over the step and
``v^+ = max(v + a dt, 0)``. This also defines the update at a negative speed, which the model
meets on *perceived* states (a car at rest perceived with noise): the deficit must be accelerated
away before the car moves, ``l = (v + a dt)^2 / (2 a)`` if ``v + a dt > 0`` and ``l = 0``
otherwise. The update is exact, finite everywhere (no division by zero at ``v = 0`` or
``a >= 0``) and continuously differentiable in ``v`` across ``v = 0`` at ``a > 0``.

:func:`sinc` and :func:`sinc_prime` act on arrays; :func:`sinc_scalar` and
:func:`sinc_prime_scalar` are their compiled (numba) scalar forms, the one copy the compiled
kernels of the road, the MPC and the environment call. This module is numpy and numba; it
imports no gymnasium.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numba
import numpy as np
from numpy.typing import ArrayLike, NDArray

FloatArray = NDArray[np.float64]

__all__ = ["KinematicBicycle", "sinc", "sinc_prime", "sinc_prime_scalar", "sinc_scalar"]

_SERIES_EPS = 1e-4


def sinc(phi: ArrayLike) -> FloatArray:
    """Unnormalized sinc, ``sin(phi) / phi`` with ``sinc(0) = 1``.

    Parameters
    ----------
    phi : array_like, shape (...)
        Angle, rad.

    Returns
    -------
    ndarray, shape (...)
    """
    phi = np.asarray(phi, dtype=float)
    return np.sinc(phi / np.pi)


def sinc_prime(phi: ArrayLike) -> FloatArray:
    """Derivative of the unnormalized sinc, ``(phi cos phi - sin phi) / phi²``.

    A Taylor series ``-phi/3 + phi³/30`` is used for ``|phi| < 1e-4``, where the closed form loses
    precision; both agree to machine precision at the switch.

    Parameters
    ----------
    phi : array_like, shape (...)
        Angle, rad.

    Returns
    -------
    ndarray, shape (...)
    """
    phi = np.asarray(phi, dtype=float)
    small = np.abs(phi) < _SERIES_EPS
    safe = np.where(small, 1.0, phi)
    closed = (safe * np.cos(safe) - np.sin(safe)) / safe**2
    series = -phi / 3.0 + phi**3 / 30.0
    return np.where(small, series, closed)


@numba.njit(cache=True, nogil=True)
def sinc_scalar(phi: float) -> float:
    """:func:`sinc` of a scalar, compiled: ``sin(y) / y`` with ``y = pi (phi / pi)``.

    The same operations as ``np.sinc(phi / pi)`` (``1e-20`` in place of a zero ``y``, so the
    value at 0 is 1), hence bitwise equal to :func:`sinc`. ``sinc_scalar.py_func`` is the same
    function in plain Python.

    Parameters
    ----------
    phi : float
        Angle, rad.

    Returns
    -------
    float
    """
    x = phi / math.pi
    y = math.pi * (x if x != 0.0 else 1.0e-20)
    return math.sin(y) / y


@numba.njit(cache=True, nogil=True)
def sinc_prime_scalar(phi: float) -> float:
    """:func:`sinc_prime` of a scalar, compiled (the same series switch at ``|phi| < 1e-4``).

    Parameters
    ----------
    phi : float
        Angle, rad.

    Returns
    -------
    float
    """
    if abs(phi) < _SERIES_EPS:
        return -phi / 3.0 + phi**3 / 30.0
    return (phi * math.cos(phi) - math.sin(phi)) / (phi * phi)


@dataclass(frozen=True)
class KinematicBicycle:
    """Discrete kinematic bicycle; ``(p_x, p_y)`` is the footprint centre (the paper's position).

    Parameters
    ----------
    wheelbase : float
        Distance between the axles ``L``, m. Must be positive.
    """

    wheelbase: float

    def __post_init__(self) -> None:
        if not np.isfinite(self.wheelbase) or self.wheelbase <= 0.0:
            raise ValueError(f"wheelbase must be a positive finite number, got {self.wheelbase!r}")

    # ------------------------------------------------------------------ helpers
    def curvature(self, delta: ArrayLike) -> FloatArray:
        """Path curvature ``kappa = tan(delta) / L``, 1/m, for steering angle ``delta`` (rad)."""
        return np.tan(np.asarray(delta, dtype=float)) / self.wheelbase

    @staticmethod
    def _check_dt(dt: float) -> None:
        if not np.isfinite(dt) or dt <= 0.0:
            raise ValueError(f"dt must be a positive finite number of seconds, got {dt!r}")

    # --------------------------------------------------------------------- model
    def step(self, x: ArrayLike, u: ArrayLike, dt: float) -> FloatArray:
        """One exact step of the bicycle (paper's discrete update, DESIGN §5).

        Parameters
        ----------
        x : array_like, shape (..., 4)
            States ``[p_x, p_y, v, theta]`` (m, m, m/s, rad). A negative ``v`` (a perceived
            state) is a speed deficit: the car moves only once ``v + a t`` is positive.
        u : array_like, shape (..., 2)
            Inputs ``[a, delta]`` (m/s², rad), broadcast against ``x``.
        dt : float
            Step length, s.

        Returns
        -------
        ndarray, shape (..., 4)
            Next states, finite for all finite inputs. Under braking the car stops at ``v = 0``
            inside the step and does not reverse; ``v^+ = max(v + a dt, 0)``.
        """
        self._check_dt(dt)
        x = np.asarray(x, dtype=float)
        u = np.asarray(u, dtype=float)
        if x.shape == (4,) and u.shape == (2,):
            return self._step_one(x, u, dt)
        px, py, v, th = np.moveaxis(x, -1, 0)
        a, delta = np.moveaxis(u, -1, 0)
        kappa = self.curvature(delta)
        v_next_free = v + a * dt
        # The speed ramp v + a t is clamped at zero: the car stops and never reverses. Four cases
        # of the distance l = integral of max(v + a t, 0) over the step (each divisor is nonzero
        # where it is used, so no branch divides by zero):
        stops = (v >= 0.0) & (v_next_free < 0.0)  # stops inside the step (a < 0): v²/(-2a)
        starts = (v < 0.0) & (v_next_free > 0.0)  # a negative (perceived) speed recovers (a > 0)
        idle = (v < 0.0) & (v_next_free <= 0.0)  # stays at or below zero: no motion
        a_stop = np.where(stops, a, -1.0)
        a_start = np.where(starts, a, 1.0)
        l_free = v * dt + 0.5 * a * dt * dt
        ell = np.where(
            stops,
            v * v / (-2.0 * a_stop),
            np.where(starts, v_next_free * v_next_free / (2.0 * a_start), l_free),
        )
        ell = np.where(idle, 0.0, ell)
        v_next = np.maximum(v_next_free, 0.0)
        phi = 0.5 * kappa * ell
        psi = th + phi
        s = ell * sinc(phi)
        return np.stack(
            np.broadcast_arrays(px + s * np.cos(psi), py + s * np.sin(psi), v_next, th + 2.0 * phi),
            axis=-1,
        )

    def _step_one(self, x: FloatArray, u: FloatArray, dt: float) -> FloatArray:
        """:meth:`step` for one state (4,) and input (2,) in scalar arithmetic.

        The same operations in the same order as the array path (bitwise equal results, tested),
        about ten times faster for the environment's single-car step.
        """
        px, py, v, th = (float(c) for c in x)
        a, delta = float(u[0]), float(u[1])
        kappa = float(np.tan(delta)) / self.wheelbase
        v_next_free = v + a * dt
        if v >= 0.0 and v_next_free < 0.0:
            ell = v * v / (-2.0 * a)
        elif v < 0.0 and v_next_free > 0.0:
            ell = v_next_free * v_next_free / (2.0 * a)
        elif v < 0.0:
            ell = 0.0
        else:
            ell = v * dt + 0.5 * a * dt * dt
        phi = 0.5 * kappa * ell
        psi = th + phi
        s = ell * sinc_scalar.py_func(phi)  # numpy's sinc(phi / pi), in Python floats
        return np.array(
            (px + s * math.cos(psi), py + s * math.sin(psi), max(v_next_free, 0.0), th + 2.0 * phi)
        )

    def jacobians(self, x: ArrayLike, u: ArrayLike, dt: float) -> tuple[FloatArray, FloatArray]:
        """Closed-form Jacobians of :meth:`step` without the standstill clamp.

        The linearization is that of the smooth update (``l = v dt + a dt²/2``); it is what the
        LTV MPC uses along a reference with positive speed.

        Parameters
        ----------
        x : array_like, shape (..., 4)
            Linearization states.
        u : array_like, shape (..., 2)
            Linearization inputs.
        dt : float
            Step length, s.

        Returns
        -------
        A : ndarray, shape (..., 4, 4)
            ``d x^+ / d x``.
        B : ndarray, shape (..., 4, 2)
            ``d x^+ / d u``.
        """
        self._check_dt(dt)
        x = np.asarray(x, dtype=float)
        u = np.asarray(u, dtype=float)
        _, _, v, th = np.moveaxis(x, -1, 0)
        a, delta = np.moveaxis(u, -1, 0)
        v, th, a, delta = np.broadcast_arrays(v, th, a, delta)
        kappa = self.curvature(delta)
        dkappa = 1.0 / (self.wheelbase * np.cos(delta) ** 2)
        ell = v * dt + 0.5 * a * dt * dt
        phi = 0.5 * kappa * ell
        psi = th + phi
        S = sinc(phi)
        Sp = sinc_prime(phi)
        c, sn = np.cos(psi), np.sin(psi)

        def d_pos(dl: FloatArray, dphi: FloatArray, dth: FloatArray) -> tuple[FloatArray, ...]:
            dpsi = dth + dphi
            dx = dl * c * S - ell * sn * S * dpsi + ell * c * Sp * dphi
            dy = dl * sn * S + ell * c * S * dpsi + ell * sn * Sp * dphi
            return dx, dy

        zeros = np.zeros_like(v)
        ones = np.ones_like(v)
        # derivatives of (l, phi, theta) wrt v, theta, a, delta
        dx_v, dy_v = d_pos(dt * ones, 0.5 * kappa * dt, zeros)
        dx_t, dy_t = d_pos(zeros, zeros, ones)
        dx_a, dy_a = d_pos(0.5 * dt * dt * ones, 0.25 * kappa * dt * dt, zeros)
        dx_d, dy_d = d_pos(zeros, 0.5 * ell * dkappa, zeros)

        shape = v.shape
        A = np.zeros((*shape, 4, 4))
        A[..., 0, 0] = 1.0
        A[..., 1, 1] = 1.0
        A[..., 2, 2] = 1.0
        A[..., 3, 3] = 1.0
        A[..., 0, 2] = dx_v
        A[..., 1, 2] = dy_v
        A[..., 0, 3] = dx_t
        A[..., 1, 3] = dy_t
        A[..., 3, 2] = kappa * dt
        B = np.zeros((*shape, 4, 2))
        B[..., 0, 0] = dx_a
        B[..., 1, 0] = dy_a
        B[..., 0, 1] = dx_d
        B[..., 1, 1] = dy_d
        B[..., 2, 0] = dt
        B[..., 3, 0] = 0.5 * kappa * dt * dt
        B[..., 3, 1] = ell * dkappa
        return A, B
