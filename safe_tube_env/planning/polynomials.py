"""Vectorized quintic and quartic polynomials of the Frenet planner (Werling et al. 2010).

Polynomials are stored as coefficient arrays in increasing powers, ``p(t) = sum_i c[..., i] t^i``.
Every function broadcasts over leading batch dimensions, so that thousands of candidate
trajectories are built and evaluated at once (evaluation at a fixed time grid is one matrix
product with a precomputed power basis).

Pure numpy; imports no gymnasium.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

FloatArray = NDArray[np.float64]

__all__ = [
    "jerk_cost",
    "polyval",
    "power_basis",
    "quartic_coefficients",
    "quintic_coefficients",
]


def quintic_coefficients(
    x0: ArrayLike,
    v0: ArrayLike,
    a0: ArrayLike,
    x1: ArrayLike,
    v1: ArrayLike,
    a1: ArrayLike,
    T: ArrayLike,
) -> FloatArray:
    """Quintic with given position, velocity and acceleration at ``t = 0`` and ``t = T``.

    The jerk-optimal connection of two states (Werling et al. 2010, lateral movement).

    Parameters
    ----------
    x0, v0, a0 : array_like, shape (...)
        Start value and its first two time derivatives.
    x1, v1, a1 : array_like, shape (...)
        End value and derivatives.
    T : array_like, shape (...)
        Duration, s (> 0).

    Returns
    -------
    ndarray, shape (..., 6)
        Coefficients ``c0..c5``.
    """
    x0, v0, a0, x1, v1, a1, T = np.broadcast_arrays(
        *(np.asarray(z, dtype=float) for z in (x0, v0, a0, x1, v1, a1, T))
    )
    T2, T3 = T * T, T * T * T
    # residuals after the known low-order part
    r0 = x1 - (x0 + v0 * T + 0.5 * a0 * T2)
    r1 = v1 - (v0 + a0 * T)
    r2 = a1 - a0
    c3 = (10.0 * r0 - 4.0 * r1 * T + 0.5 * r2 * T2) / T3
    c4 = (-15.0 * r0 + 7.0 * r1 * T - r2 * T2) / (T3 * T)
    c5 = (6.0 * r0 - 3.0 * r1 * T + 0.5 * r2 * T2) / (T3 * T2)
    return np.stack((x0, v0, 0.5 * a0, c3, c4, c5), axis=-1)


def quartic_coefficients(
    x0: ArrayLike, v0: ArrayLike, a0: ArrayLike, v1: ArrayLike, a1: ArrayLike, T: ArrayLike
) -> FloatArray:
    """Quartic with given start state and end velocity/acceleration (velocity keeping).

    Werling et al. (2010), longitudinal velocity keeping: the end position is free.

    Parameters
    ----------
    x0, v0, a0 : array_like, shape (...)
        Start value and its first two time derivatives.
    v1, a1 : array_like, shape (...)
        End velocity and acceleration.
    T : array_like, shape (...)
        Duration, s (> 0).

    Returns
    -------
    ndarray, shape (..., 5)
        Coefficients ``c0..c4``.
    """
    x0, v0, a0, v1, a1, T = np.broadcast_arrays(
        *(np.asarray(z, dtype=float) for z in (x0, v0, a0, v1, a1, T))
    )
    r1 = v1 - (v0 + a0 * T)
    r2 = a1 - a0
    c3 = (3.0 * r1 - r2 * T) / (3.0 * T * T)
    c4 = (-2.0 * r1 + r2 * T) / (4.0 * T * T * T)
    return np.stack((x0, v0, 0.5 * a0, c3, c4), axis=-1)


def power_basis(t: ArrayLike, degree: int, derivative: int = 0) -> FloatArray:
    """Basis matrix ``B`` with ``B[..., i] = d^r/dt^r t^i`` so that ``p^(r)(t) = B @ c``.

    Parameters
    ----------
    t : array_like, shape (...)
        Times, s.
    degree : int
        Polynomial degree (``degree + 1`` coefficients).
    derivative : int, optional
        Order ``r`` of the derivative.

    Returns
    -------
    ndarray, shape (..., degree + 1)
    """
    t = np.asarray(t, dtype=float)
    out = np.zeros((*t.shape, degree + 1))
    for i in range(derivative, degree + 1):
        factor = 1.0
        for j in range(derivative):
            factor *= i - j
        out[..., i] = factor * t ** (i - derivative)
    return out


def polyval(coeffs: ArrayLike, t: ArrayLike, derivative: int = 0) -> FloatArray:
    """Evaluate polynomials (or a derivative) at times, broadcasting batch dimensions.

    Parameters
    ----------
    coeffs : array_like, shape (..., n)
        Coefficients in increasing powers.
    t : array_like, shape (...)
        Times, broadcast against the batch shape of ``coeffs``.
    derivative : int, optional
        Derivative order.

    Returns
    -------
    ndarray, shape (...)
    """
    c = np.asarray(coeffs, dtype=float)
    basis = power_basis(t, c.shape[-1] - 1, derivative)
    return np.sum(basis * c, axis=-1)


def jerk_cost(coeffs: ArrayLike, T: ArrayLike) -> FloatArray:
    """Integral of the squared third derivative over ``[0, T]``, in closed form.

    For ``p'''(t) = 6 c3 + 24 c4 t + 60 c5 t²`` (missing high coefficients are 0).

    Parameters
    ----------
    coeffs : array_like, shape (..., n), n in {4, 5, 6}
        Coefficients in increasing powers.
    T : array_like, shape (...)
        Upper limit, s.

    Returns
    -------
    ndarray, shape (...)
        ``int_0^T p'''(t)^2 dt`` (units²/s⁵).
    """
    c = np.asarray(coeffs, dtype=float)
    T = np.asarray(T, dtype=float)
    if c.shape[-1] < 6:
        c = np.concatenate((c, np.zeros((*c.shape[:-1], 6 - c.shape[-1]))), axis=-1)
    a, b, g = 6.0 * c[..., 3], 24.0 * c[..., 4], 60.0 * c[..., 5]
    return (
        a * a * T
        + a * b * T**2
        + (b * b + 2.0 * a * g) * T**3 / 3.0
        + 0.5 * b * g * T**4
        + g * g * T**5 / 5.0
    )
