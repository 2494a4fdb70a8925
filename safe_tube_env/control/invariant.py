"""Robust positively invariant sets for the tube error dynamics ``e+ = A_K e + w, w in W``.

* :func:`mrpi_zonotope` -- Raković, Kerrigan, Kouramas & Mayne (2005), "Invariant approximations
  of the minimal robust positively invariant set", IEEE TAC 50(3): the outer eps-approximation
  ``F(alpha, s) = (1 - alpha)^-1 ⊕_{i<s} A_K^i W`` with ``A_K^s W ⊆ alpha W`` (their Thm. 1 and
  eqs. (10)-(14)), as a zonotope, optionally reduced to a low order by :func:`reduce_rpi_zonotope`.
* :func:`reduce_rpi_zonotope` -- a low-order zonotope that is itself RPI and close to the
  unreduced set (template directions by clustering, scales by one linear program; "Order
  reduction" below).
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

Order reduction
---------------
The unreduced set has ``s m_W`` generators (hundreds for the bicycle at dt = 0.05 s). A generic
outer reduction (Girard's box method) is not RPI any more, and re-establishing invariance by
scaling the reduced set uniformly is very conservative: for the tube-MPC closed loop no uniform
scaling of the Girard set works at all (some facet is not contracted by ``A_K``), and where it
works the set grows several-fold. :func:`reduce_rpi_zonotope` instead

1. merges parallel generators exactly (``{a g} ⊕ {b g} = {(|a| + |b|) g}``);
2. picks ``p = floor(max_order n)`` template directions ``t_i``: a sign-invariant, norm-weighted
   k-means clustering of the generator directions (each cluster's sign-aligned sum is one
   column), and, as a second candidate, Girard's reduction;
3. for each template solves one LP for the scales ``lam >= 0`` of ``S = {sum_i lam_i t_i xi_i}``.
   The facet normals ``f`` of ``S`` do not depend on ``lam`` (generalized cross products of
   ``n - 1`` columns), and ``A_K S ⊕ W0 ⊆ S`` holds iff for every such ``f``
   ``sum_i lam_i (|f^T t_i| - |f^T A_K t_i|) >= h_W0(f)``: linear in ``lam``, and exact. The
   objective is the mean support-function ratio ``h_S(d) / h_Z(d)`` over fixed directions;
4. verifies invariance of the result exactly (facet normals of the final set) and rescales it
   by the smallest factor that makes it RPI, keeping the better candidate.

The result is RPI, hence contains the minimal RPI set ``F_inf`` (every closed RPI set does), but
it need not contain the eps-approximation ``Z``; its support function is compared with ``Z``'s
in ``benchmarks/sets.py``.
"""

from __future__ import annotations

from collections.abc import Sequence
from itertools import combinations
from math import comb

import numba as nb
import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.optimize import linprog

from safe_tube_env.geometry.hpolytope import HPolytope
from safe_tube_env.geometry.zonotope import Zonotope

FloatArray = NDArray[np.float64]

__all__ = [
    "hrep_by_projection",
    "invariance_gamma",
    "mrpi_parameters",
    "mrpi_zonotope",
    "reduce_rpi_zonotope",
    "spectral_radius",
]

_MAX_FACETS = 60_000
_N_DIRECTIONS_PER_DIM = 64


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
            raise ValueError(
                "an HPolytope W must be an axis-aligned box (use a Zonotope otherwise)"
            )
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
        lo_w, hi_w = W
        Z = Zonotope.from_box(lo_w, hi_w)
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
    diagonal = G.shape[1] == n and np.count_nonzero(G - np.diag(np.diag(G))) == 0
    if diagonal and bool(np.all(np.abs(np.diag(G)) > 1e-9 * scale)):
        # a square diagonal G's singular values are its |G_ii|; an SVD computes them to about
        # 1e-15 scale, so matrix_rank (tol 1e-12 scale) would find full rank: skip the SVD
        full_rank = True
    else:
        full_rank = bool(np.linalg.matrix_rank(G, tol=1e-12 * scale) >= n)
    if not full_rank:
        # Raković's Thm. 1 needs 0 in int(W0): inflate flat directions by 1e-9 of the size.
        # A set that is RPI for the inflated W0' ⊇ W0 is RPI for W0.
        G = np.hstack([G, 1e-9 * scale * np.eye(n)])
        diagonal = False  # n more columns
    if diagonal:
        Gpinv = np.diag(1.0 / np.diag(G))
    else:
        Gpinv = np.asarray(np.linalg.pinv(G), dtype=np.float64)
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


# Matrices (their bytes and shape) already found Schur stable: the tube MPC builds every RPI set
# of one LQR gain from the same A_K, and the eigenvalues are the costliest part of the check.
_SCHUR_STABLE: dict[tuple[tuple[int, ...], bytes], None] = {}


def _check_schur(A_K: ArrayLike) -> FloatArray:
    A = np.ascontiguousarray(np.asarray(A_K, dtype=np.float64))
    if A.ndim != 2 or A.shape[0] != A.shape[1]:
        raise ValueError(f"A_K must be square, got shape {A.shape}")
    key = (A.shape, A.tobytes())
    if key in _SCHUR_STABLE:  # finite and stable when it was stored
        return A
    if not np.all(np.isfinite(A)):
        raise ValueError("A_K must be finite")
    rho = spectral_radius(A)
    if rho >= 1.0:
        raise ValueError(
            f"A_K is not Schur stable: spectral radius {rho:.6g} >= 1; no bounded RPI set exists"
        )
    if len(_SCHUR_STABLE) >= 1024:
        _SCHUR_STABLE.clear()
    _SCHUR_STABLE[key] = None
    return A


def _facet_normals(G: FloatArray) -> FloatArray:
    """Unit facet-normal candidates (one per ± pair) of the zonotope ``G B``. Shape (k, n).

    The generalized cross product of every (n - 1)-subset of generators (columns normalized
    first: a facet's normal does not depend on the generator lengths). Every facet normal of a
    full-dimensional ``G B`` is among them; the others are extra directions.
    """
    n = G.shape[0]
    if n == 1:
        return np.ones((1, 1))
    norms = np.linalg.norm(G, axis=0)
    U = G[:, norms > 0] / norms[norms > 0]
    subsets = np.array(list(combinations(range(U.shape[1]), n - 1)), dtype=np.intp)
    if len(subsets) == 0:
        return np.zeros((0, n))
    M = U[:, subsets].transpose(1, 0, 2)  # (k, n, n-1)
    N = np.empty((len(subsets), n))
    for j in range(n):
        minor = np.delete(M, j, axis=1)
        N[:, j] = (-1.0) ** j * (np.linalg.det(minor) if n > 2 else minor[:, 0, 0])
    nrm = np.linalg.norm(N, axis=1)
    ok = nrm > 1e-13
    return np.asarray(N[ok] / nrm[ok, None])


def invariance_gamma(A: FloatArray, G_z: FloatArray, G_w: FloatArray) -> float:
    """Smallest ``gamma`` with ``A (gamma Z0) ⊕ W0 ⊆ gamma Z0`` for ``Z0 = G_z B``, ``W0 = G_w B``.

    Exact by the facet normals ``f`` of a full-dimensional ``Z0``:
    ``gamma >= h_W0(f) / (h_Z0(f) - h_AZ0(f))``; ``inf`` when some facet of ``Z0`` is not
    strictly contracted by ``A`` or ``Z0`` is not full-dimensional.
    """
    n = G_z.shape[0]
    if G_z.shape[1] < n or np.linalg.matrix_rank(G_z) < n:
        return float("inf")
    F = _facet_normals(G_z)
    hz = np.abs(F @ G_z).sum(axis=1)
    haz = np.abs(F @ (A @ G_z)).sum(axis=1)
    hw = np.abs(F @ G_w).sum(axis=1)
    den = hz - haz
    if len(F) == 0 or np.any(den <= 1e-14 * hz):
        return float("inf")
    return float(np.max(hw / den))


def _merge_parallel(G: FloatArray) -> FloatArray:
    """Generators of the same set with parallel columns merged exactly.

    Columns are grouped by their sign-normalized unit direction (rounded to 1e-11); each group is
    replaced by its sign-aligned sum. For exactly parallel columns the set is unchanged; for
    columns whose directions differ by less than the rounding the change is of relative size
    1e-11 (callers re-verify invariance).
    """
    return Zonotope(np.zeros(G.shape[0]), G).reduce_parallel().generators


def _cluster_template(G: FloatArray, p: int, iterations: int = 30) -> FloatArray:
    """``p`` template columns: norm-weighted k-means of the generator directions up to sign.

    Seeds by farthest-point sampling (the largest generator first, then the one with the largest
    ``||g|| (1 - max cos^2)`` to the seeds), then alternates assignment by ``|cos|`` and centroids
    = normalized sign-aligned sums. Each output column is the sign-aligned sum of its cluster,
    shape (n, <= p).
    """
    n = G.shape[0]
    norms = np.linalg.norm(G, axis=0)
    keep = norms > 0
    G, norms = G[:, keep], norms[keep]
    m = G.shape[1]
    if m <= p:
        return np.array(G)
    U = G / norms
    cent = np.empty((n, p))
    cent[:, 0] = U[:, int(np.argmax(norms))]
    best_cos2 = (cent[:, 0] @ U) ** 2
    for k in range(1, p):
        cent[:, k] = U[:, int(np.argmax(norms * (1.0 - best_cos2)))]
        best_cos2 = np.maximum(best_cos2, (cent[:, k] @ U) ** 2)
    T = np.zeros((n, p))
    label = np.full(m, -1)
    for _ in range(iterations):
        sim = cent.T @ U  # (p, m)
        new_label = np.argmax(np.abs(sim), axis=0)
        sign = np.where(sim[new_label, np.arange(m)] >= 0.0, 1.0, -1.0)
        Gs = G * sign
        T = np.zeros((n, p))
        for i in range(n):
            T[i] = np.bincount(new_label, weights=Gs[i], minlength=p)
        if np.array_equal(new_label, label):
            break
        label = new_label
        tn = np.linalg.norm(T, axis=0)
        ok = tn > 0
        cent[:, ok] = T[:, ok] / tn[ok]
    return np.asarray(T[:, np.linalg.norm(T, axis=0) > 0])


def _objective_directions(n: int) -> FloatArray:
    """Fixed unit directions (seeded Gaussian), shape (64 n, n), for the reduction objective."""
    D = np.random.default_rng(20050301).normal(size=(_N_DIRECTIONS_PER_DIM * n, n))
    return np.asarray(D / np.linalg.norm(D, axis=1, keepdims=True))


def _lp_scales(
    A: FloatArray, T: FloatArray, G_w: FloatArray, weights: FloatArray
) -> FloatArray | None:
    """Scales ``lam >= 0`` minimizing ``weights @ lam`` s.t. ``A S ⊕ W0 ⊆ S``, ``S = T diag(lam)``.

    One constraint per facet-normal candidate ``f`` of ``T``:
    ``sum_i lam_i (|f^T t_i| - |f^T A t_i|) >= h_W0(f)`` (module docstring). ``None`` if
    infeasible or too many facets.
    """
    n, p = T.shape
    if comb(p, n - 1) > _MAX_FACETS:
        return None
    F = _facet_normals(T)
    if len(F) == 0:
        return None
    contraction = np.abs(F @ T) - np.abs(F @ (A @ T))
    hw = np.abs(F @ G_w).sum(axis=1)
    res = linprog(weights, A_ub=-contraction, b_ub=-hw, bounds=[(0.0, None)] * p, method="highs")
    if res.status != 0:
        return None
    return np.asarray(res.x, dtype=np.float64)


def reduce_rpi_zonotope(
    A_K: ArrayLike,
    Z: Zonotope,
    W: HPolytope | Zonotope | tuple[ArrayLike, ArrayLike],
    max_order: float,
) -> Zonotope:
    """A zonotope of order ``<= max_order`` that is RPI for ``e+ = A_K e + w`` and close to ``Z``.

    Algorithm in the module docstring ("Order reduction"): exact merge of parallel generators,
    then, if the order is still too high, clustered and Girard templates whose scales come from
    one LP each (exact invariance constraints, objective the mean of ``h_S(d) / h_Z(d)`` over
    ``64 n`` fixed directions); the result's invariance is re-verified on its own facet normals
    and it is rescaled by the smallest RPI factor (times ``1 + 1e-12``).

    Parameters
    ----------
    A_K : array_like, shape (n, n)
        Schur-stable closed-loop error matrix.
    Z : Zonotope, dimension n
        The set to approximate, usually :func:`mrpi_zonotope` without reduction; its center must
        be the fixed point ``(I - A_K)^-1 c_W`` of the mean dynamics (it is kept).
    W : HPolytope (axis-aligned box), Zonotope, or (lo, hi) tuple
        Disturbance set, state units per step.
    max_order : float
        Largest order ``m / n`` of the result, ``>= 1``.

    Returns
    -------
    Zonotope
        RPI (``A_K S ⊕ W ⊆ S``), with at most ``floor(max_order n)`` generators. If no template
        can be made invariant, ``Z`` with parallel generators merged is returned (it may exceed
        ``max_order``; it is RPI when ``Z`` is).

    Raises
    ------
    ValueError
        If ``A_K`` is not Schur stable, ``max_order < 1``, or shapes mismatch.
    """
    A = _check_schur(A_K)
    n = A.shape[0]
    if not max_order >= 1:
        raise ValueError(f"max_order must be >= 1, got {max_order!r}")
    if Z.dim != n:
        raise ValueError(f"Z has dimension {Z.dim}, A_K is {n}x{n}")
    G_w, _ = _symmetric_part(_as_disturbance(W, n))
    Gz = _merge_parallel(Z.generators)
    if G_w.shape[1] == 0 or Gz.shape[1] == 0:
        return Zonotope(Z.center, Gz)
    p = int(np.floor(max_order * n))
    D = _objective_directions(n)
    hz = np.abs(D @ Gz).sum(axis=1)
    if Gz.shape[1] <= p:
        templates = [Gz]
    else:
        girard = Zonotope(np.zeros(n), Gz).order_reduction(p / n).generators
        templates = [_cluster_template(Gz, p), girard]
    best: FloatArray | None = None
    best_cost = np.inf
    for T in templates:
        if T.shape[1] < n or np.linalg.matrix_rank(T) < n:
            continue
        ratio_cols = np.abs(D @ T) / hz[:, None]  # (n_dir, p): h_S(d) / h_Z(d) per unit lam
        if T is Gz:
            lam: FloatArray | None = np.ones(T.shape[1])
        else:
            lam = _lp_scales(A, T, G_w, ratio_cols.mean(axis=0))
        if lam is None:
            continue
        size = lam * np.linalg.norm(T, axis=0)
        big = size > 1e-12 * float(np.max(size))
        Gs = T[:, big] * lam[big]
        gamma = invariance_gamma(A, Gs, G_w)
        if not np.isfinite(gamma):
            continue
        Gs = Gs * (gamma * (1.0 + 1e-12))
        cost = float(np.mean(np.abs(D @ Gs).sum(axis=1) / hz))
        if cost < best_cost:
            best, best_cost = Gs, cost
    if best is None:
        return Zonotope(Z.center, Gz)
    return Zonotope(Z.center, best)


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
        ``None`` (default): no reduction. The result is exactly Raković's set, with generator
        matrix ``[G_W, A_K G_W, ..., A_K^{s-1} G_W] / (1 - alpha)`` in this block order (plus
        ``n`` columns of the identity in ``G_W`` when W is flat); ``s m_W`` generators, often
        hundreds. Support functions stay cheap (one (k, n) x (n, s m_W) product).
        A number ``>= 1``: :func:`reduce_rpi_zonotope` -- parallel generators merged exactly, then,
        if needed, a low-order set that is RPI by construction and verification (at most
        ``floor(max_order n)`` generators; tightness reported by ``benchmarks/sets.py``). The
        eps bound ``Z ⊆ F_inf ⊕ B_inf(eps)`` no longer holds then; ``F_inf ⊆ Z`` still does.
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
        ``max_order < 1``, or no ``s <= s_max`` meets the eps criterion.
    """
    A = _check_schur(A_K)
    n = A.shape[0]
    if max_order is not None and not max_order >= 1:
        raise ValueError(f"max_order must be None or >= 1, got {max_order!r}")
    Wz = _as_disturbance(W, n)
    e_star = np.linalg.solve(np.eye(n) - A, Wz.center)
    G, Gpinv = _symmetric_part(Wz)
    if G.shape[1] == 0:
        return Zonotope(e_star, np.zeros((n, 0)))
    s, alpha, blocks = _rakovic_loop(A, G, Gpinv, float(eps), int(s_max))
    if s < 0:
        raise ValueError(f"no s <= {s_max} meets the eps criterion; raise s_max or eps")
    Z = Zonotope(e_star, blocks / (1.0 - alpha))
    if max_order is None:
        return Z
    return reduce_rpi_zonotope(A, Z, Wz, max_order)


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
