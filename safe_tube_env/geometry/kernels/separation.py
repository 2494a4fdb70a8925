"""The separating-axis test of convex polygons (compiled): whether an axis separates the
projections of two point sets, and whether an edge normal of one convex polygon does.

Two convex polygons are disjoint iff some edge normal of one of them separates their projections
(the separating-axis theorem), so ``not (edges_separate(p, q, m) or edges_separate(q, p, m))`` is
the overlap test. The normals need not be unit vectors when ``margin`` is 0; with a positive
margin they must be (the margin is a distance along the axis, m).
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from safe_tube_env.geometry.kernels.jit import jit

FloatArray = NDArray[np.float64]

__all__ = ["axis_separates", "edges_separate"]


@jit
def axis_separates(p: FloatArray, q: FloatArray, nx: float, ny: float, margin: float) -> bool:
    """Whether the projections of ``p`` and ``q`` on ``(nx, ny)`` are more than ``margin`` apart.

    Parameters
    ----------
    p : ndarray, shape (k, 2)
        Points, m.
    q : ndarray, shape (m, 2)
        Points, m.
    nx, ny : float
        The axis (a unit vector when ``margin > 0``).
    margin : float
        Gap the projections must exceed, m (0: any gap; touching sets are not separated).

    Returns
    -------
    bool
    """
    pmin, pmax = np.inf, -np.inf
    for v in range(p.shape[0]):
        x = nx * p[v, 0] + ny * p[v, 1]
        pmin, pmax = min(pmin, x), max(pmax, x)
    qmin, qmax = np.inf, -np.inf
    for v in range(q.shape[0]):
        x = nx * q[v, 0] + ny * q[v, 1]
        qmin, qmax = min(qmin, x), max(qmax, x)
    return pmax + margin < qmin or qmax + margin < pmin


@jit
def edges_separate(p: FloatArray, q: FloatArray, margin: float) -> bool:
    """Whether an edge normal of the convex polygon ``p`` separates it from ``q``.

    The normal of the edge from vertex ``i`` to ``i + 1`` is that edge turned by +90° (not
    normalized, so ``margin`` is in units of the edge length times metres; use 0 for the exact
    test). Either orientation of ``p`` works.

    Parameters
    ----------
    p : ndarray, shape (k, 2)
        Convex polygon, m.
    q : ndarray, shape (m, 2)
        Points (a convex polygon), m.
    margin : float
        Gap the projections must exceed (0: any gap).

    Returns
    -------
    bool
    """
    k = p.shape[0]
    for i in range(k):
        j = (i + 1) % k
        if axis_separates(p, q, -(p[j, 1] - p[i, 1]), p[j, 0] - p[i, 0], margin):
            return True
    return False
