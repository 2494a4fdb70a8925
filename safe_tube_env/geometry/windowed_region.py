"""A time-varying free region from one IRIS polygon: each face constrains only some MPC steps.

IRIS (:mod:`safe_tube_env.geometry.iris`) returns one convex polygon ``P`` clear of every
obstacle. When the obstacles are the predicted sets of moving cars over time windows, step ``k``
of an MPC needs to avoid only the sets whose window overlaps its own sampling interval. A single
time-invariant ``P`` must also avoid the sets of a faster car behind at the end of the horizon,
which can reach the ego's *current* position: the line IRIS puts there cuts the footprint the
MPC needs at step 0.

:func:`time_windowed_faces` keeps ``P`` and gives every face the steps it constrains:

* a face of ``P`` that separates no timed obstacle (on its own: the whole obstacle on its far
  side) constrains every step: the domain's sides, the road edges;
* a face of ``P`` that separates a timed obstacle constrains no step of its own: it may do
  double duty, e.g. one line behind the ego separating both an off-road piece and a follower's
  late sets, and would keep the latter's cut at every step;
* every timed obstacle inside the domain gets its own separating half-plane ``n·p <= c``, with
  ``P`` inside and the obstacle in ``n·p >= c`` (:func:`separating_halfplane`), that constrains
  exactly the steps that must avoid it; so does a time-invariant obstacle (constraining every
  step) that no face of the first kind separates; the domain's sides missing from ``P``
  (redundant there) are added for every step.

So step ``k``'s region ``X_k`` (its active rows) is clear of every obstacle relevant at ``k``
(each is excluded by one of its rows or lies beyond the domain), and ``X_k ⊇ P`` at every step
(every row contains ``P``): the MPC's problem can only become less constrained than with ``P``
alone. The intersection of all rows is ``P``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
from numpy.typing import NDArray

from safe_tube_env.geometry.hpolytope import HPolytope
from safe_tube_env.geometry.kernels.hull import convex_hull
from safe_tube_env.geometry.kernels.jit import jit

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]

__all__ = ["separating_halfplane", "time_windowed_faces"]


@jit
def _best_over_edges(E: FloatArray, PH: FloatArray, O: FloatArray, out: FloatArray) -> None:
    """Try the unit normals (both signs) of the edges of polygon ``E`` as separating directions.

    ``out = [n_x, n_y, gap]`` holds the best so far, ``gap = min_O n·o - max_P n·p``.
    """
    h = E.shape[0]
    if h < 2:
        return
    for j in range(h):
        ex = E[(j + 1) % h, 0] - E[j, 0]
        ey = E[(j + 1) % h, 1] - E[j, 1]
        nrm = math.hypot(ex, ey)
        if nrm <= 1e-12:
            continue
        for sgn in (1.0, -1.0):
            ux = sgn * ey / nrm
            uy = -sgn * ex / nrm
            pmax = -np.inf
            for i in range(PH.shape[0]):
                pmax = max(pmax, ux * PH[i, 0] + uy * PH[i, 1])
            omin = np.inf
            for i in range(O.shape[0]):
                omin = min(omin, ux * O[i, 0] + uy * O[i, 1])
            if omin - pmax > out[2]:
                out[0] = ux
                out[1] = uy
                out[2] = omin - pmax


@jit
def _separators(
    PV: FloatArray, RV: FloatArray, RS: NDArray[np.int64], which: NDArray[np.int64]
) -> FloatArray:
    """Best edge-normal separator of ``conv(PV)`` from each obstacle ``which[t]``, (k, 3).

    Rows ``[n_x, n_y, gap]``; obstacle ``i`` has the vertices ``RV[RS[i]:RS[i + 1]]``.
    """
    PH = convex_hull(PV)
    out = np.empty((which.shape[0], 3))
    for t in range(which.shape[0]):
        i = which[t]
        O = convex_hull(RV[RS[i] : RS[i + 1]])
        best = np.array([1.0, 0.0, -np.inf])
        _best_over_edges(PH, PH, O, best)
        _best_over_edges(O, PH, O, best)
        out[t] = best
    return out


def separating_halfplane(
    inner: FloatArray, obstacle: FloatArray, tol: float = 1e-7
) -> tuple[FloatArray, float] | None:
    """A half-plane that contains ``conv(inner)`` and leaves ``conv(obstacle)`` outside.

    By the separating axis theorem, two convex polygons are disjoint (up to touching) iff one
    of their edge normals separates them. Of those, the one with the largest gap
    ``min_O n·o - max_P n·p`` is taken, with the offset ``c = min_O n·o`` (touching the
    obstacle; every obstacle vertex has ``n·o >= c`` as ``obstacle @ n`` evaluates it).

    Parameters
    ----------
    inner : ndarray, shape (m, 2)
        Vertices of the polygon to keep inside (any order), m.
    obstacle : ndarray, shape (k, 2)
        Vertices of the obstacle (any order; its convex hull is used), m.
    tol : float
        Largest overlap accepted as touching, m.

    Returns
    -------
    (n, c) with n an ndarray of shape (2,) (unit) and c a float, or None
        ``{p : n·p <= c}``; ``None`` when the polygons overlap by more than ``tol``.
    """
    P = np.ascontiguousarray(inner, dtype=np.float64)
    O = np.ascontiguousarray(obstacle, dtype=np.float64)
    res = _separators(P, O, np.array([0, len(O)], dtype=np.int64), np.zeros(1, dtype=np.int64))
    if not res[0, 2] >= -tol:
        return None
    n = res[0, :2].copy()
    return n, float((O @ n).min())


def time_windowed_faces(
    region: HPolytope,
    domain: HPolytope,
    timed: Sequence[FloatArray],
    relevance: BoolArray,
    fixed: Sequence[FloatArray] = (),
    vertices: FloatArray | None = None,
    tol: float = 1e-7,
) -> tuple[HPolytope, BoolArray]:
    """Rows of a time-varying free region built from an obstacle-free polygon (module doc).

    Parameters
    ----------
    region : HPolytope
        The obstacle-free polygon ``P`` (IRIS's), ``f`` faces, bounded, m.
    domain : HPolytope
        The domain ``P`` was built in (``P ⊆ domain``); its sides constrain every step.
    timed : sequence of ndarray, each of shape (k_i, 2)
        Obstacles each to be avoided at some steps only (a car's sets over a time window), m.
    relevance : ndarray of bool, shape (K, len(timed))
        ``relevance[k, i]``: step ``k`` must avoid ``timed[i]``.
    fixed : sequence of ndarray, each of shape (k_i, 2)
        Obstacles to avoid at every step (off-road pieces), m.
    vertices : ndarray, shape (v, 2), optional
        Vertices of ``P`` (computed when not given), m.
    tol : float
        Distance within which a vertex counts as on a line, m.

    Returns
    -------
    polytope : HPolytope
        ``F`` rows: ``P``'s ``f`` faces first, then the domain's sides that ``P`` lacks, then
        the obstacles' own half-planes (the time-invariant ones' first).
    face_steps : ndarray of bool, shape (K, F)
        The steps each row constrains. If an obstacle cannot be separated from ``P`` (an
        overlap: ``P`` is not obstacle-free), only ``P``'s faces are returned, constraining
        every step.

    Raises
    ------
    ValueError
        ``relevance`` is not a bool array of shape (K, len(timed)).
    """
    rel = np.asarray(relevance)
    n_t = len(timed)
    if rel.dtype != np.bool_ or rel.ndim != 2 or rel.shape[1] != n_t:
        raise ValueError(
            f"relevance must be a bool array of shape (K, {n_t}), got {rel.dtype} {rel.shape}"
        )
    K = rel.shape[0]
    A, b = region.A, region.b
    f = len(b)
    D, d = domain.A, domain.b
    V = region.vertices() if vertices is None else np.asarray(vertices, dtype=np.float64)
    obstacles = [np.asarray(o, dtype=np.float64) for o in (*timed, *fixed)]
    if not obstacles:
        return region, np.ones((K, f), dtype=bool)
    RV = np.ascontiguousarray(np.concatenate(obstacles))
    RS = np.zeros(len(obstacles) + 1, dtype=np.int64)
    RS[1:] = np.cumsum([len(o) for o in obstacles])
    starts = RS[:-1]
    # the whole obstacle beyond a row: min over its vertices of the row's value >= offset
    beyond_domain: BoolArray = np.asarray(
        (np.minimum.reduceat(RV @ D.T, starts, axis=0) >= d - tol).any(axis=1)
    )
    sep: BoolArray = np.asarray(np.minimum.reduceat(RV @ A.T, starts, axis=0) >= b - tol)
    is_timed = np.zeros(len(obstacles), dtype=bool)
    is_timed[:n_t] = True
    live: BoolArray = ~beyond_domain
    live[:n_t] &= rel.any(axis=0)
    every: BoolArray = ~np.asarray(sep[live & is_timed].any(axis=0))  # every-step faces of P
    # obstacles that need a half-plane of their own: live timed ones, and live fixed ones no
    # every-step face of P separates
    own = live & (is_timed | ~(sep & every[None, :]).any(axis=1))
    which = np.flatnonzero(own).astype(np.int64)
    rows_A = [A]
    rows_b = [b]
    steps = [np.repeat(every[None, :], K, axis=0)]
    same = np.all(np.abs(A[:, None, :] - D[None, :, :]) <= 1e-12, axis=2) & (
        np.abs(b[:, None] - d[None, :]) <= tol
    )
    missing = ~same.any(axis=0)
    rows_A.append(D[missing])
    rows_b.append(d[missing])
    steps.append(np.ones((K, int(missing.sum())), dtype=bool))
    if which.size:
        res = _separators(np.ascontiguousarray(V), RV, RS, which)
        if not np.all(res[:, 2] >= -tol):
            return region, np.ones((K, f), dtype=bool)
        own_A: list[FloatArray] = []
        own_b: list[float] = []
        own_steps: list[BoolArray] = []
        index: dict[tuple[float, float, float], int] = {}  # equal half-planes share a row
        every_step = np.ones(K, dtype=bool)
        for t, i in enumerate(which.tolist()):
            n = res[t, :2]
            c = float((obstacles[i] @ n).min())
            active = rel[:, i] if i < n_t else every_step
            key = (float(n[0]), float(n[1]), c)
            j = index.get(key)
            if j is not None:
                own_steps[j] = own_steps[j] | active
            else:
                index[key] = len(own_b)
                own_A.append(n)
                own_b.append(c)
                own_steps.append(active.copy())
        rows_A.append(np.array(own_A))
        rows_b.append(np.array(own_b))
        steps.append(np.array(own_steps).T)
    return HPolytope(np.vstack(rows_A), np.concatenate(rows_b)), np.hstack(steps)
