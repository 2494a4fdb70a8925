"""Robust positively invariant sets for the tube error dynamics ``e+ = A_K e + w, w in W``.

* :func:`mrpi_zonotope` -- Raković, Kerrigan, Kouramas & Mayne (2005), "Invariant approximations
  of the minimal robust positively invariant set", IEEE TAC 50(3): the outer eps-approximation
  ``F(alpha, s) = (1 - alpha)^-1 ⊕_{i<s} A_K^i W`` with ``A_K^s W ⊆ alpha W`` (their Thm. 1 and
  eqs. (10)-(14)), as a zonotope.
* :func:`hrep_by_projection` -- the paper's fast H-representation (Algorithm 1, DESIGN §5):
  project onto coordinate planes and concatenate the exact 2-D H-reps.

Non-centered W
--------------
A box ``W = mu ± c sigma`` need not contain the origin. Write ``W = c_W ⊕ W0`` with ``W0``
symmetric about 0 and split the error ``e = e_bar + e_tilde`` with ``e_bar+ = A_K e_bar + c_W``
(deterministic) and ``e_tilde+ = A_K e_tilde + w0``, ``w0 in W0``. Then
``F_inf(W) = ⊕_{i>=0} A_K^i W = (I - A_K)^-1 c_W ⊕ F_inf(W0)``; the returned set is
``Z = (I - A_K)^-1 c_W ⊕ Z0`` with ``Z0`` the Raković approximation for ``W0``. It is RPI for W:
``A_K Z ⊕ W = (A_K e* + c_W) ⊕ (A_K Z0 ⊕ W0) ⊆ e* ⊕ Z0`` because ``A_K e* + c_W = e*``.
"""

from __future__ import annotations

from collections.abc import Sequence
from itertools import combinations

import numba as nb
import numpy as np
from numpy.typing import ArrayLike, NDArray

from safe_tube_env.geometry.hpolytope import HPolytope
from safe_tube_env.geometry.zonotope import Zonotope

FloatArray = NDArray[np.float64]

__all__ = ["hrep_by_projection", "mrpi_parameters", "mrpi_zonotope", "spectral_radius"]

_MAX_FACETS = 60_000


def spectral_radius(A: ArrayLike) -> float:
    """``max |eig(A)|`` of a square matrix."""
    return float(np.max(np.abs(np.linalg.eigvals(np.asarray(A, dtype=np.float64)))))


def _as_disturbance(W: HPolytope | Zonotope | tuple[ArrayLike, ArrayLike], n: int) -> Zonotope:
    if isinstance(W, Zonotope):
        Z = W
    elif isinstance(W, HPolytope):
        A, b = W.A, W.b
        nz = np.abs(A) > 0
        if not np.all(nz.sum(axis=1) == 1):
            raise ValueError("an HPolytope W must be an axis-aligned box (use a Zonotope otherwise)")
        lo = np.full(W.dim, -np.inf)
        hi = np.full(W.dim, np.inf)
        for j in range(A.shape[0]):
            k = int(np.nonzero(nz[j])[0][0])
            v = b[j] / A[j, k]
            if A[j, k] > 0:
                hi[k] = min(hi[k], v)
            else:
                lo[k] = max(lo[k], v)
        if not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi))):
            raise ValueError("the box W must be bounded in every coordinate")
        Z = Zonotope.from_box(lo, hi)
    else:
        lo, hi = W
        Z = Zonotope.from_box(lo, hi)
    if Z.dim != n:
        raise ValueError(f"W has dimension {Z.dim}, A_K is {n}x{n}")
    return Z


@nb.njit(cache=True)
def _rakovic_loop(
    A: FloatArray, G: FloatArray, Gpinv: FloatArray, eps: float, s_max: int
) -> tuple[int, float, FloatArray]:
    """Smallest ``s`` with ``alpha(s) <= eps / (eps + M(s))`` (Raković et al. 2005, Alg. 1).

    ``alpha(s) = ||G^+ A^s G||_inf`` is the smallest alpha with ``A^s W0 ⊆ alpha W0`` for a box
    (exact, eq. (12)) and a sufficient value for a full-row-rank zonotope ``W0 = G B``;
    ``M(s) = max_j h_{F_s}(±e_j)`` (eq. (13)). Returns ``s``, ``alpha`` and the generator blocks
    ``[G, A G, ..., A^{s-1} G]`` (shape (n, s m)).
    """
    n, m = G.shape
    cap = 64
    out = np.empty((n, cap * m))
    P = G.copy()
    rows = np.zeros(n)
    for s in range(1, s_max + 1):
        if s > cap:
            bigger = np.empty((n, 2 * cap * m))
            bigger[:, : cap * m] = out
            out = bigger
            cap *= 2
        out[:, (s - 1) * m : s * m] = P
        for j in range(n):
            acc = 0.0
            for k in range(m):
                acc += abs(P[j, k])
            rows[j] += acc
        M = rows.max()
        P = A @ P  # A^s G
        Gam = Gpinv @ P
        alpha = 0.0
        for j in range(Gam.shape[0]):
            acc = 0.0
            for k in range(m):
                acc += abs(Gam[j, k])
            alpha = max(alpha, acc)
        if alpha <= eps / (eps + M):
            return s, alpha, out[:, : s * m]
    return -1, np.inf, out[:, :0]


def _symmetric_part(Wz: Zonotope) -> tuple[FloatArray, FloatArray]:
    """Generators of ``W0`` with full row rank (tiny inflation of flat directions)."""
    G = Wz.generators
    n = Wz.dim
    scale = float(np.max(np.abs(G))) if G.size else 0.0
    if scale == 0.0:
        return np.zeros((n, 0)), np.zeros((0, n))
    if np.linalg.matrix_rank(G, tol=1e-12 * scale) < n:
        # Raković's Thm. 1 needs 0 in int(W0): inflate flat directions by 1e-9 of the size.
        # A set that is RPI for the inflated W0' ⊇ W0 is RPI for W0.
        G = np.hstack([G, 1e-9 * scale * np.eye(n)])
    if G.shape[1] == n and np.count_nonzero(G - np.diag(np.diag(G))) == 0:
        Gpinv = np.diag(1.0 / np.diag(G))
    else:
        Gpinv = np.linalg.pinv(G)
    return np.ascontiguousarray(G), np.ascontiguousarray(Gpinv)


def mrpi_parameters(
    A_K: ArrayLike,
    W: HPolytope | Zonotope | tuple[ArrayLike, ArrayLike],
    eps: float = 1e-3,
    s_max: int = 5000,
) -> tuple[int, float]:
    """The ``(s, alpha)`` pair that :func:`mrpi_zonotope` uses (Raković et al. 2005, Alg. 1)."""
    A = _check_schur(A_K)
    Wz = _as_disturbance(W, A.shape[0])
    G, Gpinv = _symmetric_part(Wz)
    if G.shape[1] == 0:
        return 0, 0.0
    s, alpha, _ = _rakovic_loop(A, G, Gpinv, float(eps), int(s_max))
    if s < 0:
        raise ValueError(f"no s <= {s_max} meets the eps criterion; raise s_max or eps")
    return int(s), float(alpha)


def _check_schur(A_K: ArrayLike) -> FloatArray:
    A = np.ascontiguousarray(np.asarray(A_K, dtype=np.float64))
    if A.ndim != 2 or A.shape[0] != A.shape[1]:
        raise ValueError(f"A_K must be square, got shape {A.shape}")
    if not np.all(np.isfinite(A)):
        raise ValueError("A_K must be finite")
    rho = spectral_radius(A)
    if rho >= 1.0:
        raise ValueError(
            f"A_K is not Schur stable: spectral radius {rho:.6g} >= 1; no bounded RPI set exists"
        )
    return A


def _facet_normals(G: FloatArray) -> FloatArray:
    """Unit facet normals (one per pair ±) of the zonotope ``G B``, from the generalized cross
    product of every (n - 1)-subset of generators. Shape (k, n)."""
    n, m = G.shape
    if n == 1:
        return np.ones((1, 1))
    subsets = np.array(list(combinations(range(m), n - 1)), dtype=np.intp)
    M = G[:, subsets].transpose(1, 0, 2)  # (k, n, n-1)
    N = np.empty((len(subsets), n))
    for j in range(n):
        minor = np.delete(M, j, axis=1)
        N[:, j] = (-1.0) ** j * (np.linalg.det(minor) if n > 2 else minor[:, 0, 0])
    nrm = np.linalg.norm(N, axis=1)
    ok = nrm > 1e-12 * max(1.0, float(nrm.max()))
    return np.asarray(N[ok] / nrm[ok, None])


def _invariance_gamma(A: FloatArray, G_z: FloatArray, G_w: FloatArray) -> float:
    """Smallest ``gamma`` with ``A (gamma Z0) ⊕ W0 ⊆ gamma Z0`` for ``Z0 = G_z B``, ``W0 = G_w B``.

    Exact by the facet normals ``f`` of ``Z0``: ``gamma >= h_W0(f) / (h_Z0(f) - h_AZ0(f))``;
    ``inf`` when some facet of ``Z0`` is not strictly contracted by ``A``.
    """
    F = _facet_normals(G_z)
    hz = np.abs(F @ G_z).sum(axis=1)
    haz = np.abs(F @ (A @ G_z)).sum(axis=1)
    hw = np.abs(F @ G_w).sum(axis=1)
    den = hz - haz
    if np.any(den <= 1e-14 * hz):
        return float("inf")
    return float(np.max(hw / den))


def mrpi_zonotope(
    A_K: ArrayLike,
    W: HPolytope | Zonotope | tuple[ArrayLike, ArrayLike],
    eps: float = 1e-3,
    max_order: float | None = None,
    s_max: int = 5000,
) -> Zonotope:
    """Outer eps-approximation of the minimal RPI set of ``e+ = A_K e + w``, ``w in W``.

    Raković et al. (2005), Thm. 1 and Alg. 1: the smallest ``s`` with ``A_K^s W0 ⊆ alpha W0`` and
    ``alpha / (1 - alpha) M(s) <= eps`` gives ``Z0 = (1 - alpha)^-1 ⊕_{i<s} A_K^i W0``, which is RPI
    and satisfies ``F_inf ⊆ Z0 ⊆ F_inf ⊕ B_inf(eps)``. A non-centered ``W = c_W ⊕ W0`` is handled
    by the affine fixed point ``e* = (I - A_K)^-1 c_W`` (module docstring): ``Z = e* ⊕ Z0``.

    Parameters
    ----------
    A_K : array_like, shape (n, n)
        Closed-loop error matrix ``A + B K``; must be Schur stable.
    W : HPolytope (axis-aligned box), Zonotope, or (lo, hi) tuple of shape-(n,) arrays
        Disturbance set, in state units per step. Flat (zero-width) directions are inflated by
        1e-9 of the set size (Raković's Thm. 1 needs 0 in int(W0); RPI for a larger W implies RPI
        for W).
    eps : float
        Approximation accuracy in the inf-norm, state units (Raković's eps).
    max_order : float or None
        If the zonotope order exceeds this, reduce it (Girard's box method, outer) and then
        re-establish invariance exactly: the reduced ``Z0'`` is scaled by
        ``gamma = max_f h_W0(f) / (h_Z0'(f) - h_{A Z0'}(f))`` over its facet normals ``f`` when
        ``gamma > 1``. The eps accuracy bound no longer holds after reduction (it is an outer
        approximation of the unreduced set, still RPI). If invariance cannot be restored (some
        facet not contracted) the unreduced set is returned. ``None`` (default) disables
        reduction; the unreduced set has ``s * m_W`` generators, which keeps support functions
        cheap (one (k, n) x (n, s m_W) product) but is too many for auxiliary-variable
        formulations of ``x0 in x_bar0 ⊕ Z`` (use an inner box there).
    s_max : int
        Largest ``s`` tried.

    Returns
    -------
    Zonotope
        RPI set ``Z`` with ``A_K Z ⊕ W ⊆ Z``.

    Raises
    ------
    ValueError
        If ``A_K`` is not Schur stable (the message names the spectral radius), shapes mismatch,
        or no ``s <= s_max`` meets the eps criterion.
    """
    A = _check_schur(A_K)
    n = A.shape[0]
    Wz = _as_disturbance(W, n)
    e_star = np.linalg.solve(np.eye(n) - A, Wz.center)
    G, Gpinv = _symmetric_part(Wz)
    if G.shape[1] == 0:
        return Zonotope(e_star, np.zeros((n, 0)))
    s, alpha, blocks = _rakovic_loop(A, G, Gpinv, float(eps), int(s_max))
    if s < 0:
        raise ValueError(f"no s <= {s_max} meets the eps criterion; raise s_max or eps")
    Gz = blocks / (1.0 - alpha)
    Z0 = Zonotope(np.zeros(n), Gz)
    if max_order is not None and Z0.order > max_order:
        Zr = Z0.order_reduction(max_order)
        n_sub = _n_subsets(Zr.n_generators, n - 1)
        if n_sub <= _MAX_FACETS:
            gamma = _invariance_gamma(A, Zr.generators, G)
            if np.isfinite(gamma):
                Z0 = Zr.scale(max(1.0, gamma))
    return Zonotope(e_star, Z0.generators)


def _n_subsets(m: int, k: int) -> int:
    from math import comb

    return comb(m, k)


def hrep_by_projection(
    Z: Zonotope, planes: Sequence[tuple[int, int]] = ((0, 1), (2, 3))
) -> HPolytope:
    """Fast outer H-representation of a zonotope (the paper's Algorithm 1, DESIGN §5).

    Each coordinate plane ``(i, j)`` gets the exact 2-D H-rep of the projection of ``Z`` (edge
    normals perpendicular to the merged projected generators, offsets by the support function);
    the normals are lifted to R^n with zeros elsewhere and all rows are concatenated.

    The result is an **outer** approximation, ``Z ⊆ P`` (every row is a supporting halfspace of
    ``Z``): fine for constraint tightening, **not** for the initial constraint
    ``x0 in x_bar0 ⊕ Z``, which needs an exact or inner description. Coordinates covered by no
    plane are unconstrained.

    Parameters
    ----------
    Z : Zonotope, dimension n
    planes : sequence of (i, j) index pairs

    Returns
    -------
    HPolytope, rows of shape (sum of 2 m_k, n)
    """
    As: list[FloatArray] = []
    bs: list[FloatArray] = []
    for i, j in planes:
        if not (0 <= i < Z.dim and 0 <= j < Z.dim) or i == j:
            raise ValueError(f"bad plane {(i, j)} for a {Z.dim}-D zonotope")
        idx = [i, j]
        P = Zonotope(Z.center[idx], Z.generators[idx, :]).hrep()
        A = np.zeros((P.n_constraints, Z.dim))
        A[:, idx] = P.A
        As.append(A)
        bs.append(np.asarray(P.b))
    return HPolytope(np.vstack(As), np.concatenate(bs))
