"""A time-varying free region from one IRIS polygon: each face constrains only some MPC steps.

IRIS (:mod:`safe_tube_env.geometry.iris`) returns one convex polygon ``P`` clear of every
obstacle. When the obstacles are the predicted sets of moving cars over time windows, step ``k``
of an MPC needs to avoid only the sets whose window overlaps its own sampling interval. A single
time-invariant ``P`` must also avoid the sets of a faster car behind at the end of the horizon,
which can reach the ego's *current* position: the line IRIS puts there cuts the footprint the
MPC needs at step 0.

:func:`time_windowed_faces` keeps ``P`` and gives every face the steps it constrains:

* every obstacle inside the domain gets its own separating half-plane ``n·p <= c`` with ``P``
  inside and the obstacle in ``n·p >= c`` (:func:`separating_halfplane`); a time-invariant
  obstacle's (an off-road piece's) and the domain's sides constrain every step, a timed
  obstacle's exactly the steps that must avoid it;
* the faces of ``P`` are kept (so that the intersection of all rows is ``P``) but constrain no
  step: a face of ``P`` may do double duty, e.g. one line behind the ego separating both an
  off-road piece and a follower's late sets, and would keep the latter's cut at every step.

So step ``k``'s region ``X_k`` (its active rows) is clear of every obstacle relevant at ``k``
(each is excluded by its own half-plane or by the domain), and ``X_k ⊇ P`` at every step: the
MPC's problem can only become less constrained than with ``P`` alone.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from numpy.typing import NDArray

from safe_tube_env.geometry.hpolytope import HPolytope, _hull_2d

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]

__all__ = ["separating_halfplane", "time_windowed_faces"]

_TOL = 1e-9


def _edge_normals(vertices: FloatArray) -> FloatArray:
    """Unit normals of the edges of a polygon (either orientation), shape (k, 2)."""
    e = np.roll(vertices, -1, axis=0) - vertices
    n = np.column_stack((e[:, 1], -e[:, 0]))
    norm = np.linalg.norm(n, axis=1)
    keep = norm > 1e-12
    return n[keep] / norm[keep, None]


def separating_halfplane(
    inner: FloatArray, obstacle: FloatArray, tol: float = 1e-7
) -> tuple[FloatArray, float] | None:
    """A half-plane that contains ``conv(inner)`` and leaves ``conv(obstacle)`` outside.

    By the separating axis theorem, two convex polygons are disjoint (up to touching) iff one
    of their edge normals separates them. Of those, the one with the largest gap
    ``min_O n·o - max_P n·p`` is taken, with the offset ``c = min_O n·o`` (touching the
    obstacle; exact in floating point: every obstacle vertex has ``n·o >= c``).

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
    P = np.asarray(inner, dtype=float)
    O = np.asarray(obstacle, dtype=float)
    cand = []
    for V in (P, O):
        if len(V) >= 2:
            cand.append(_edge_normals(_hull_2d(V)))
    if not cand:
        d = O.mean(axis=0) - P.mean(axis=0)
        if np.linalg.norm(d) <= 1e-12:
            return None
        cand.append((d / np.linalg.norm(d))[None, :])
    N = np.concatenate(cand)
    N = np.concatenate((N, -N))
    p_max = (P @ N.T).max(axis=0)
    o_min = (O @ N.T).min(axis=0)
    gap = o_min - p_max
    j = int(np.argmax(gap))
    if gap[j] < -tol:
        return None
    n = N[j].copy()
    return n, float((O @ n).min())


def time_windowed_faces(
    region: HPolytope,
    domain: HPolytope,
    timed: Sequence[FloatArray],
    relevance: BoolArray,
    fixed: Sequence[FloatArray] = (),
    vertices: FloatArray | None = None,
) -> tuple[HPolytope, BoolArray]:
    """Faces of a time-varying free region built from an obstacle-free polygon (module doc).

    Parameters
    ----------
    region : HPolytope
        The obstacle-free polygon ``P`` (IRIS's), ``f`` faces, bounded, m.
    domain : HPolytope
        The domain ``P`` was built in (``P ⊆ domain``, bounded); its sides constrain every step.
    timed : sequence of ndarray, each of shape (k_i, 2)
        Obstacles each to be avoided at some steps only (a car's sets over a time window), m.
    relevance : ndarray of bool, shape (K, len(timed))
        ``relevance[k, i]``: step ``k`` must avoid ``timed[i]``.
    fixed : sequence of ndarray, each of shape (k_i, 2)
        Obstacles to avoid at every step (off-road pieces), m.
    vertices : ndarray, shape (v, 2), optional
        Vertices of ``P`` (computed when not given), m.

    Returns
    -------
    polytope : HPolytope
        ``F`` rows: ``P``'s ``f`` faces first (their intersection with the rest is ``P``), then
        the rows that constrain steps: the domain's sides and the fixed obstacles' own
        half-planes (every step; the redundant ones among them dropped), then the timed
        obstacles' own half-planes (those not already implied by the former).
    face_steps : ndarray of bool, shape (K, F)
        The steps each row constrains; ``P``'s own faces constrain none. If an obstacle cannot
        be separated from ``P`` (an overlap: ``P`` is not obstacle-free), only ``P``'s faces
        are returned, constraining every step.

    Raises
    ------
    ValueError
        ``relevance`` is not a bool array of shape (K, len(timed)).
    """
    rel = np.asarray(relevance)
    if rel.dtype != np.bool_ or rel.ndim != 2 or rel.shape[1] != len(timed):
        raise ValueError(
            f"relevance must be a bool array of shape (K, {len(timed)}), got {rel.dtype} "
            f"{rel.shape}"
        )
    K = rel.shape[0]
    A, b = region.A, region.b
    D, d = domain.A, domain.b
    V = region.vertices() if vertices is None else np.asarray(vertices, dtype=float)

    def beyond(o: FloatArray) -> bool:
        """Whether ``o`` lies entirely beyond one side of the domain (so the domain avoids it)."""
        return bool(np.any((o @ D.T).min(axis=0) >= d - 1e-7))

    # every step: the domain and the fixed obstacles' own half-planes
    fix_A: list[FloatArray] = [D]
    fix_b: list[FloatArray] = [d]
    for o in fixed:
        o = np.asarray(o, dtype=float)
        if beyond(o):
            continue
        hp = separating_halfplane(V, o)
        if hp is None:
            return region, np.ones((K, len(b)), dtype=bool)
        fix_A.append(hp[0][None, :])
        fix_b.append(np.array([hp[1]]))
    FA, Fb = _irredundant(np.vstack(fix_A), np.concatenate(fix_b))
    Q = HPolytope(FA, Fb).vertices()
    # the timed obstacles' own half-planes, merged when equal
    t_A: list[FloatArray] = []
    t_b: list[float] = []
    t_steps: list[BoolArray] = []
    for i, o in enumerate(timed):
        o = np.asarray(o, dtype=float)
        if not rel[:, i].any() or beyond(o):
            continue
        hp = separating_halfplane(V, o)
        if hp is None:
            return region, np.ones((K, len(b)), dtype=bool)
        n, c = hp
        if len(Q) and float((Q @ n).max()) <= c + 1e-9:
            continue  # the every-step rows already keep it out
        for j in range(len(t_b)):
            if np.all(np.abs(t_A[j] - n) <= _TOL) and abs(t_b[j] - c) <= 1e-7:
                t_steps[j] = t_steps[j] | rel[:, i]
                break
        else:
            t_A.append(n)
            t_b.append(c)
            t_steps.append(rel[:, i].copy())
    n_t = len(t_b)
    rows_A = np.vstack((A, FA, np.array(t_A).reshape(n_t, 2)))
    rows_b = np.concatenate((b, Fb, np.array(t_b, dtype=float)))
    steps = np.zeros((K, len(rows_b)), dtype=bool)
    steps[:, len(b) : len(b) + len(Fb)] = True
    if n_t:
        steps[:, len(b) + len(Fb) :] = np.array(t_steps).T
    return HPolytope(rows_A, rows_b), steps


def _irredundant(A: FloatArray, b: FloatArray) -> tuple[FloatArray, FloatArray]:
    """The rows of a bounded 2-D ``{p : A p <= b}`` that touch its polygon (duplicates once)."""
    V = HPolytope(A, b).vertices()
    if len(V) < 3:
        return A, b
    tight = np.abs(V @ A.T - b[None, :]).min(axis=0) <= 1e-7 * max(1.0, float(np.abs(b).max()))
    keep: list[int] = []
    for j in np.flatnonzero(tight):
        if not any(np.all(np.abs(A[j] - A[i]) <= _TOL) and abs(b[j] - b[i]) <= 1e-7 for i in keep):
            keep.append(int(j))
    return A[keep], b[keep]
