"""Constraint tightening by the tube: the support of the car's footprint over a heading
range, the speed and heading-error bounds of a tube and :func:`tighten_constraints` (``X_c`` by
``Z`` and the footprint, ``U`` by ``K Z``; support functions, exact).
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

from safe_tube_env.control.mpc.config import N_X, MPCConfig, TightenedConstraints
from safe_tube_env.control.mpc.kernels import tighten_kernel
from safe_tube_env.geometry import Zonotope

FloatArray = NDArray[np.float64]

__all__ = ["footprint_support", "tighten_constraints", "tube_bounds"]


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


# The generator row sums |G|·1 of the last few tubes asked about (a step asks for the bounds
# of one tube several times): (G, its row sums), newest first. Only for read-only arrays that
# own their data (a tube's Z), recognized by identity; the entries hold them.
_GABS_CACHE: list[tuple[FloatArray, FloatArray]] = []


def _generator_abs_sums(G: FloatArray) -> FloatArray:
    """``np.abs(G).sum(axis=1)`` (the cached value for a read-only ``G`` seen lately)."""
    cacheable = isinstance(G, np.ndarray) and not G.flags.writeable and G.base is None
    if cacheable:
        for G_c, gabs in _GABS_CACHE:
            if G_c is G:
                return gabs
    gabs = np.abs(G).sum(axis=1)
    if cacheable:
        gabs.setflags(write=False)
        _GABS_CACHE.insert(0, (G, gabs))
        del _GABS_CACHE[4:]
    return gabs


def tube_bounds(
    c: FloatArray, G: FloatArray, config: MPCConfig
) -> tuple[FloatArray, FloatArray, float, float]:
    """Speed bounds, heading-error bounds and footprint heading spreads of a tube ``(c, G)``.

    Returns ``v_bounds`` (2,), ``dtheta_bounds`` (2,) (rad) and the heading range
    ``[theta_ref - spread_lo, theta_ref + spread_hi]`` of the footprint (see
    :func:`tighten_constraints`).
    """
    gabs = _generator_abs_sums(G) if G.shape[1] else np.zeros(N_X)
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
    v_bounds, dtheta_bounds, spread_lo, spread_hi = tube_bounds(c, G, config)
    # Direction [H_j, 0, 0] seen in the local frame of step k: R_k^T H_j^T, i.e. rows H_j R_k;
    # its support on Z, the perception box and the footprint over the heading range (compiled).
    shape = (theta.shape[0], Hc.shape[0])
    margin_Z, margin_F, b_tight = np.empty(shape), np.empty(shape), np.empty(shape)
    margin_N = np.empty(Hc.shape[0])
    tighten_kernel(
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
