"""Cartesian <-> Frenet conversion of full car states, with time derivatives.

A point is ``p = r(s) + d n(s)``, with ``r`` the reference line, ``t`` its unit tangent, ``n`` the
left normal and ``kappa_r`` its curvature (``t' = kappa_r n``, ``n' = -kappa_r t``; ``kappa_r' = 0``
inside every segment of the composite :class:`ReferenceLine`). Differentiating,

.. math::

    \\dot p = A\\,t + B\\,n, \\qquad A = \\dot s (1 - \\kappa_r d), \\quad B = \\dot d,

    \\ddot p = (\\dot A - B \\kappa_r \\dot s)\\,t + (\\ddot d + A \\kappa_r \\dot s)\\,n,
    \\qquad \\dot A = \\ddot s (1 - \\kappa_r d) - \\dot s \\kappa_r \\dot d.

So the Cartesian speed is ``v = hypot(A, B)``, the heading ``theta = theta_r + atan2(B, A)``, the
tangential acceleration ``a = (A P_t + B P_n) / v`` and the curvature
``kappa = (A P_n - B P_t) / v³`` with ``(P_t, P_n)`` the components of ``p̈``. The inverse map
follows from the same identities with ``p̈ = a T + v² kappa N`` (``T``, ``N`` the car's tangent and
normal). Time derivatives (rather than Werling's ``d' = dd/ds``) stay finite at standstill.

One point given as plain floats takes a compiled (numba) fast path of the same arithmetic.

Pure numpy + numba; imports no gymnasium.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numba
import numpy as np
from numpy.typing import ArrayLike, NDArray

from safe_tube_env.road.reference_line import (
    ReferenceLine,
    evaluate_point,
    project_point,
)

FloatArray = NDArray[np.float64]

__all__ = [
    "CartesianState",
    "FrenetState",
    "cartesian_to_frenet",
    "frenet_to_cartesian",
    "frenet_to_cartesian_arrays",
]

_V_EPS = 1e-9
_FIELDS = ("s", "s_dot", "s_ddot", "d", "d_dot", "d_ddot")
_SCALAR_TYPES = frozenset((float, int, np.float64))


@dataclass(frozen=True)
class FrenetState:
    """Frenet state of a car (scalars, or arrays of one common shape).

    Parameters
    ----------
    s, s_dot, s_ddot : float or ndarray
        Arc length along the reference (m) and its time derivatives (m/s, m/s²).
    d, d_dot, d_ddot : float or ndarray
        Left lateral offset (m) and its time derivatives (m/s, m/s²).
    """

    s: float | FloatArray
    s_dot: float | FloatArray = 0.0
    s_ddot: float | FloatArray = 0.0
    d: float | FloatArray = 0.0
    d_dot: float | FloatArray = 0.0
    d_ddot: float | FloatArray = 0.0

    def __post_init__(self) -> None:
        for name in _FIELDS:
            value = getattr(self, name)
            if isinstance(value, float):
                finite = math.isfinite(value)
            else:
                finite = bool(np.all(np.isfinite(value)))
            if not finite:
                raise ValueError(f"FrenetState.{name} must be finite, got {value!r}")

    @classmethod
    def from_cartesian(
        cls,
        reference: ReferenceLine,
        state: ArrayLike,
        a: ArrayLike = 0.0,
        kappa: ArrayLike = 0.0,
    ) -> FrenetState:
        """Frenet state of a car state ``[p_x, p_y, v, theta]`` with acceleration and curvature.

        Parameters
        ----------
        reference : ReferenceLine
            The Frenet frame.
        state : array_like, shape (..., 4)
            ``[p_x, p_y, v, theta]`` (m, m, m/s, rad).
        a : array_like, shape (...), optional
            Tangential acceleration, m/s².
        kappa : array_like, shape (...), optional
            Path curvature, 1/m (e.g. ``tan(delta) / L`` of the last command).

        Returns
        -------
        FrenetState
        """
        x = np.asarray(state, dtype=float)
        return cartesian_to_frenet(reference, x[..., 0], x[..., 1], x[..., 3], x[..., 2], a, kappa)

    def as_array(self) -> FloatArray:
        """``[s, s_dot, s_ddot, d, d_dot, d_ddot]``, shape (..., 6)."""
        return np.stack(
            np.broadcast_arrays(self.s, self.s_dot, self.s_ddot, self.d, self.d_dot, self.d_ddot),
            axis=-1,
        ).astype(float)


@dataclass(frozen=True)
class CartesianState:
    """Cartesian car state with acceleration and curvature (arrays of one common shape).

    Parameters
    ----------
    x, y : ndarray
        Position, m.
    theta : ndarray
        Heading, rad (continuous, not wrapped).
    v : ndarray
        Speed ``>= 0``, m/s.
    a : ndarray
        Tangential acceleration, m/s².
    kappa : ndarray
        Path curvature, 1/m (0 where ``v`` is 0: undefined there).
    """

    x: FloatArray
    y: FloatArray
    theta: FloatArray
    v: FloatArray
    a: FloatArray
    kappa: FloatArray


def frenet_to_cartesian(
    reference: ReferenceLine,
    s: ArrayLike,
    s_dot: ArrayLike,
    s_ddot: ArrayLike,
    d: ArrayLike,
    d_dot: ArrayLike,
    d_ddot: ArrayLike,
) -> CartesianState:
    """Map Frenet states (with time derivatives) to Cartesian states.

    Parameters
    ----------
    reference : ReferenceLine
        The Frenet frame.
    s, s_dot, s_ddot, d, d_dot, d_ddot : array_like, shape (...)
        Frenet state (broadcast), m, m/s, m/s².

    Returns
    -------
    CartesianState
        Arrays of the broadcast shape. Where ``v = 0`` the heading is that of the reference and the
        curvature is reported as 0.
    """
    s, s_dot, s_ddot, d, d_dot, d_ddot = np.broadcast_arrays(
        *(np.asarray(z, dtype=float) for z in (s, s_dot, s_ddot, d, d_dot, d_ddot))
    )
    rx, ry, rth, rk = reference.evaluate(s)
    return frenet_to_cartesian_arrays(rx, ry, rth, rk, s_dot, s_ddot, d, d_dot, d_ddot)


def frenet_to_cartesian_arrays(
    rx: FloatArray,
    ry: FloatArray,
    rth: FloatArray,
    rk: FloatArray,
    s_dot: FloatArray,
    s_ddot: FloatArray,
    d: FloatArray,
    d_dot: FloatArray,
    d_ddot: FloatArray,
) -> CartesianState:
    """Core of :func:`frenet_to_cartesian` given the reference pose at ``s`` (broadcasting)."""
    sin_r, cos_r = np.sin(rth), np.cos(rth)
    x = rx - d * sin_r
    y = ry + d * cos_r
    one_kd = 1.0 - rk * d
    A = s_dot * one_kd
    B = d_dot
    ks = rk * s_dot
    P_t = s_ddot * one_kd - 2.0 * ks * d_dot
    P_n = d_ddot + A * ks
    v = np.hypot(A, B)
    moving = v > _V_EPS
    v_safe = np.where(moving, v, 1.0)
    theta = rth + np.arctan2(B, A)
    a = np.where(moving, (A * P_t + B * P_n) / v_safe, P_t)
    kappa = np.where(moving, (A * P_n - B * P_t) / v_safe**3, 0.0)
    return CartesianState(x=x, y=y, theta=theta, v=v, a=a, kappa=kappa)


def cartesian_to_frenet(
    reference: ReferenceLine,
    x: ArrayLike,
    y: ArrayLike,
    theta: ArrayLike,
    v: ArrayLike,
    a: ArrayLike = 0.0,
    kappa: ArrayLike = 0.0,
) -> FrenetState:
    """Map Cartesian states to Frenet states with time derivatives.

    Parameters
    ----------
    reference : ReferenceLine
        The Frenet frame.
    x, y : array_like, shape (...)
        Position, m.
    theta : array_like, shape (...)
        Heading, rad.
    v : array_like, shape (...)
        Speed, m/s.
    a : array_like, shape (...), optional
        Tangential acceleration, m/s².
    kappa : array_like, shape (...), optional
        Path curvature, 1/m.

    Returns
    -------
    FrenetState
        Fields of the broadcast shape (0-d arrays become floats). ``s`` and ``d`` come from
        :meth:`ReferenceLine.to_frenet` (global closest point).

    Raises
    ------
    ValueError
        If a point lies at or beyond the reference's centre of curvature (``1 - kappa_r d <= 0``).
    """
    if (
        type(x) in _SCALAR_TYPES
        and type(y) in _SCALAR_TYPES
        and type(theta) in _SCALAR_TYPES
        and type(v) in _SCALAR_TYPES
        and type(a) in _SCALAR_TYPES
        and type(kappa) in _SCALAR_TYPES
    ):
        fs, fs_dot, fs_ddot, fd, fd_dot, fd_ddot, inside = _cartesian_to_frenet_point(
            reference.segment_table,
            float(x),  # type: ignore[arg-type]
            float(y),  # type: ignore[arg-type]
            float(theta),  # type: ignore[arg-type]
            float(v),  # type: ignore[arg-type]
            float(a),  # type: ignore[arg-type]
            float(kappa),  # type: ignore[arg-type]
        )
        if not inside:
            raise ValueError(
                "a point lies beyond the reference's centre of curvature (1 - kappa d <= 0)"
            )
        return FrenetState(s=fs, s_dot=fs_dot, s_ddot=fs_ddot, d=fd, d_dot=fd_dot, d_ddot=fd_ddot)
    x, y, theta, v, a, kappa = np.broadcast_arrays(
        *(np.asarray(z, dtype=float) for z in (x, y, theta, v, a, kappa))
    )
    s, d = reference.project_xy(x, y)
    _, _, rth, rk = reference.evaluate(s)
    one_kd = 1.0 - rk * d
    if np.any(one_kd <= 0.0):
        raise ValueError(
            "a point lies beyond the reference's centre of curvature (1 - kappa d <= 0)"
        )
    dth = theta - rth
    c, sn = np.cos(dth), np.sin(dth)
    A = v * c
    B = v * sn
    s_dot = A / one_kd
    d_dot = B
    v2k = v * v * kappa
    P_t = a * c - v2k * sn
    P_n = a * sn + v2k * c
    ks = rk * s_dot
    d_ddot = P_n - A * ks
    s_ddot = (P_t + 2.0 * ks * d_dot) / one_kd

    def out(z: FloatArray) -> float | FloatArray:
        return float(z) if z.ndim == 0 else z

    return FrenetState(
        s=out(s),
        s_dot=out(s_dot),
        s_ddot=out(s_ddot),
        d=out(d),
        d_dot=out(d_dot),
        d_ddot=out(d_ddot),
    )


@numba.njit(cache=True, nogil=True)
def _cartesian_to_frenet_point(
    table: FloatArray, x: float, y: float, theta: float, v: float, a: float, kappa: float
) -> tuple[float, float, float, float, float, float, bool]:
    """:func:`cartesian_to_frenet` of one state, from floats and a segment table.

    ``table`` is :attr:`ReferenceLine.segment_table`.

    Returns ``s, s_dot, s_ddot, d, d_dot, d_ddot`` and whether ``1 - kappa_r d > 0`` (or NaN).
    """
    s, d = project_point(table, x, y)
    _, _, rth, rk = evaluate_point(table, s)
    one_kd = 1.0 - rk * d
    if one_kd <= 0.0:
        return s, 0.0, 0.0, d, 0.0, 0.0, False
    dth = theta - rth
    c = math.cos(dth)
    sn = math.sin(dth)
    A = v * c
    B = v * sn
    s_dot = A / one_kd
    d_dot = B
    v2k = v * v * kappa
    P_t = a * c - v2k * sn
    P_n = a * sn + v2k * c
    ks = rk * s_dot
    d_ddot = P_n - A * ks
    s_ddot = (P_t + 2.0 * ks * d_dot) / one_kd
    return s, s_dot, s_ddot, d, d_dot, d_ddot, True
