"""Half-space polytopes ``{x : A x <= b}``.

The class is deliberately small and numpy-only. Every operation that has a closed form in 2-D
(vertices, area, support function, redundancy removal) uses it; the n-D fallbacks solve linear
programs with scipy's HiGHS.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Protocol

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.optimize import linprog

from safe_tube_env.geometry.kernels.hull import convex_hull

FloatArray = NDArray[np.float64]

__all__ = ["HPolytope", "SupportFunctionSet"]


class SupportFunctionSet(Protocol):
    """Anything that exposes a vectorized support function ``h(d) = max_{x in S} d^T x``."""

    def support(self, directions: ArrayLike) -> FloatArray:  # pragma: no cover - protocol
        """Support function, ``directions`` of shape (..., n) -> (...,)."""
        ...


def _as_finite(x: ArrayLike, name: str) -> FloatArray:
    arr = np.array(x, dtype=np.float64)
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} must be finite")
    return arr


def _hull_2d(points: FloatArray) -> FloatArray:
    """Convex hull of 2-D points, CCW, no repeated or collinear vertices (:func:`convex_hull`).

    Returns between 1 and ``len(points)`` vertices: a single point or the two ends of a segment when
    the input is degenerate.
    """
    return convex_hull(np.ascontiguousarray(points, dtype=np.float64))


class HPolytope:
    """Convex polyhedron ``P = {x in R^n : A x <= b}``.

    Parameters
    ----------
    A : array_like, shape (m, n)
        Constraint normals (any scaling; rows are *not* normalized automatically, except by the
        constructors :meth:`from_box` and :meth:`from_vertices`).
    b : array_like, shape (m,)
        Offsets, same units as ``A @ x``.

    Notes
    -----
    The arrays are copied and made read-only, so an instance behaves as an immutable value.
    ``m = 0`` is allowed and describes the whole space ``R^n``.
    """

    __slots__ = ("_A", "_b")

    def __init__(self, A: ArrayLike, b: ArrayLike) -> None:
        A_arr = _as_finite(A, "A")
        b_arr = _as_finite(b, "b")
        if A_arr.ndim != 2:
            raise ValueError(f"A must have shape (m, n), got {A_arr.shape}")
        if b_arr.ndim != 1 or b_arr.shape[0] != A_arr.shape[0]:
            raise ValueError(f"b must have shape ({A_arr.shape[0]},), got {b_arr.shape}")
        if A_arr.shape[1] == 0:
            raise ValueError("A must have at least one column")
        A_arr.setflags(write=False)
        b_arr.setflags(write=False)
        self._A = A_arr
        self._b = b_arr

    @classmethod
    def from_arrays_unchecked(cls, A: FloatArray, b: FloatArray) -> HPolytope:
        """A polytope wrapping arrays the caller guarantees valid, without copying (fast path).

        Skips the constructor's checks and copies: that ``A`` and ``b`` are finite float64
        arrays of shapes (m, n) with n >= 1 and (m,). The arrays are not copied, and are made
        read-only in place, so the caller must not write to them afterwards.

        Parameters
        ----------
        A : ndarray of float64, shape (m, n)
            Finite constraint normals (not checked).
        b : ndarray of float64, shape (m,)
            Finite offsets (not checked).

        Returns
        -------
        HPolytope
        """
        obj = cls.__new__(cls)
        A.setflags(write=False)
        b.setflags(write=False)
        obj._A = A
        obj._b = b
        return obj

    # ------------------------------------------------------------------ constructors
    @classmethod
    def from_box(cls, lo: ArrayLike, hi: ArrayLike) -> HPolytope:
        """Axis-aligned box ``{x : lo <= x <= hi}`` with unit-normal rows ``[I; -I]``.

        Parameters
        ----------
        lo, hi : array_like, shape (n,)
            Lower and upper bounds, ``lo <= hi`` elementwise.
        """
        lo_a = _as_finite(lo, "lo").reshape(-1)
        hi_a = _as_finite(hi, "hi").reshape(-1)
        if lo_a.shape != hi_a.shape:
            raise ValueError("lo and hi must have the same shape")
        if np.any(lo_a > hi_a):
            raise ValueError("from_box needs lo <= hi")
        n = lo_a.shape[0]
        eye = np.eye(n)
        return cls.from_arrays_unchecked(np.vstack([eye, -eye]), np.concatenate([hi_a, -lo_a]))

    @classmethod
    def from_vertices(cls, V: ArrayLike) -> HPolytope:
        """Convex hull of points as an H-polytope with unit-norm rows.

        Parameters
        ----------
        V : array_like, shape (k, n)
            Points; in 2-D any number ``k >= 1`` (a point or a segment gives a degenerate,
            zero-area polytope), in n-D the points must span a full-dimensional hull (scipy qhull).
        """
        pts = _as_finite(V, "V")
        if pts.ndim != 2 or pts.shape[0] == 0:
            raise ValueError(f"V must have shape (k, n) with k >= 1, got {pts.shape}")
        n = pts.shape[1]
        if n == 2:
            hull = _hull_2d(pts)
            if len(hull) == 1:
                p = hull[0]
                return cls.from_box(p, p)
            if len(hull) == 2:
                e = hull[1] - hull[0]
                t = e / np.linalg.norm(e)
                nrm = np.array([-t[1], t[0]])
                A = np.array([nrm, -nrm, t, -t])
                b = np.array([nrm @ hull[0], -nrm @ hull[0], t @ hull[1], -t @ hull[0]])
                return cls.from_arrays_unchecked(A, b)
            edges = np.roll(hull, -1, axis=0) - hull
            normals = np.column_stack([edges[:, 1], -edges[:, 0]])  # outward for CCW
            normals /= np.linalg.norm(normals, axis=1, keepdims=True)
            b = np.einsum("ij,ij->i", normals, hull)
            return cls.from_arrays_unchecked(normals, b)
        from scipy.spatial import ConvexHull

        ch = ConvexHull(pts)
        eq = np.unique(np.round(ch.equations, 12), axis=0)
        return cls.from_arrays_unchecked(
            np.ascontiguousarray(eq[:, :-1]), np.ascontiguousarray(-eq[:, -1])
        )

    # ------------------------------------------------------------------ basic properties
    @property
    def A(self) -> FloatArray:
        """Constraint normals, shape (m, n) (read-only)."""
        return self._A

    @property
    def b(self) -> FloatArray:
        """Constraint offsets, shape (m,) (read-only)."""
        return self._b

    @property
    def dim(self) -> int:
        """Ambient dimension ``n``."""
        return int(self._A.shape[1])

    @property
    def n_constraints(self) -> int:
        """Number of rows ``m`` (possibly redundant)."""
        return int(self._A.shape[0])

    def __repr__(self) -> str:
        return f"HPolytope(dim={self.dim}, n_constraints={self.n_constraints})"

    # ------------------------------------------------------------------ membership / geometry
    def contains(self, x: ArrayLike, tol: float = 1e-9) -> NDArray[np.bool_] | bool:
        """Whether points satisfy ``A x <= b + tol``.

        Parameters
        ----------
        x : array_like, shape (..., n)
            Points.
        tol : float
            Absolute slack on every row (units of ``A x``).

        Returns
        -------
        bool or ndarray of bool, shape (...)
        """
        pts = np.asarray(x, dtype=np.float64)
        if pts.shape[-1] != self.dim:
            raise ValueError(f"points must have trailing dimension {self.dim}")
        ok = np.all(pts @ self._A.T <= self._b + tol, axis=-1)
        if ok.ndim == 0:
            return bool(ok)
        return ok

    def chebyshev_center(self) -> tuple[FloatArray, float]:
        """Center and radius of the largest inscribed Euclidean ball (LP, HiGHS).

        Returns
        -------
        center : ndarray, shape (n,)
        radius : float
            Negative when the polytope is empty (the LP maximizes ``r`` subject to
            ``a_j^T x + ||a_j|| r <= b_j`` with ``r`` free); ``inf`` when unbounded balls fit.
        """
        n = self.dim
        if self.n_constraints == 0:
            return np.zeros(n), float("inf")
        norms = np.linalg.norm(self._A, axis=1)
        res = linprog(
            np.r_[np.zeros(n), -1.0],
            A_ub=np.c_[self._A, norms],
            b_ub=self._b,
            bounds=[(None, None)] * (n + 1),
            method="highs",
        )
        if res.status == 3:
            return np.zeros(n), float("inf")
        if res.status != 0:
            raise RuntimeError(f"Chebyshev LP failed: {res.message}")
        return np.asarray(res.x[:n]), float(res.x[n])

    def is_empty(self, tol: float = 1e-9) -> bool:
        """True when no ``x`` satisfies ``A x <= b + tol ||a_j||`` (Chebyshev radius < -tol)."""
        return self.chebyshev_center()[1] < -tol

    def is_bounded(self) -> bool:
        """True when the recession cone ``{d : A d <= 0}`` is ``{0}`` (and the set is non-empty
        or empty; an empty set is reported bounded)."""
        n = self.dim
        if self.n_constraints == 0:
            return False
        if n == 2:
            ang = np.sort(np.arctan2(self._A[:, 1], self._A[:, 0]))
            gaps = np.diff(np.r_[ang, ang[0] + 2 * np.pi])
            return bool(np.max(gaps) < np.pi - 1e-12)
        # n-D: bounded iff max_{d : A d <= 0, |d|_inf <= 1} +-e_k^T d == 0 for all k.
        for k in range(n):
            for sgn in (1.0, -1.0):
                c = np.zeros(n)
                c[k] = -sgn
                res = linprog(
                    c, A_ub=self._A, b_ub=np.zeros(self.n_constraints), bounds=[(-1, 1)] * n
                )
                if res.status == 0 and -res.fun > 1e-9:
                    return False
        return True

    def intersection(self, other: HPolytope) -> HPolytope:
        """Intersection ``self ∩ other`` (rows stacked, not reduced)."""
        if other.dim != self.dim:
            raise ValueError("dimension mismatch")
        return HPolytope.from_arrays_unchecked(
            np.vstack([self._A, other.A]), np.concatenate([self._b, other.b])
        )

    def translate(self, t: ArrayLike) -> HPolytope:
        """The set ``P + t``, ``t`` of shape (n,)."""
        tv = _as_finite(t, "t").reshape(self.dim)
        return HPolytope.from_arrays_unchecked(self._A.copy(), self._b + self._A @ tv)

    def pontryagin_difference(self, other: SupportFunctionSet) -> HPolytope:
        """Exact ``P ⊖ S = {x : x + s in P for all s in S} = {x : A x <= b - h_S(A_j)}``.

        Exact for any convex ``S`` given by its support function (Kolmanovsky & Gilbert 1998,
        Thm. 2.3); this is the tightening used by tube MPC (DESIGN §5).

        Parameters
        ----------
        other : object with ``support(directions) -> (m,)``
        """
        h = np.asarray(other.support(self._A), dtype=np.float64).reshape(self.n_constraints)
        return HPolytope.from_arrays_unchecked(self._A.copy(), self._b - h)

    # ------------------------------------------------------------------ 2-D closed forms
    def _vertices_2d(self, tol: float = 1e-9) -> FloatArray:
        A, b = self._A, self._b
        m = A.shape[0]
        if m == 0 or not self.is_bounded():
            raise ValueError("vertices() needs a bounded polytope")
        i, j = np.triu_indices(m, 1)
        det = A[i, 0] * A[j, 1] - A[i, 1] * A[j, 0]
        scale = np.linalg.norm(A[i], axis=1) * np.linalg.norm(A[j], axis=1)
        ok = np.abs(det) > 1e-12 * scale
        i, j, det = i[ok], j[ok], det[ok]
        x = (b[i] * A[j, 1] - b[j] * A[i, 1]) / det
        y = (A[i, 0] * b[j] - A[j, 0] * b[i]) / det
        P = np.column_stack([x, y])
        if len(P) == 0:
            return np.zeros((0, 2))
        norms = np.linalg.norm(A, axis=1)
        pn = np.linalg.norm(P, axis=1)
        slack_tol = tol * (1.0 + np.abs(b)[None, :] + norms[None, :] * pn[:, None])
        feas = np.all(P @ A.T <= b + slack_tol, axis=1)
        P = P[feas]
        if len(P) == 0:
            return np.zeros((0, 2))
        return _hull_2d(P)

    def vertices(self) -> FloatArray:
        """Vertices of a bounded 2-D polytope in counter-clockwise order.

        Returns
        -------
        ndarray, shape (k, 2)
            ``k = 0`` for an empty set, 1 or 2 for a degenerate (point/segment) set.
        """
        if self.dim != 2:
            raise ValueError("vertices() is implemented for 2-D polytopes only")
        return self._vertices_2d()

    def area(self) -> float:
        """Area of a bounded 2-D polytope (shoelace formula on :meth:`vertices`), m^2."""
        V = self.vertices()
        if len(V) < 3:
            return 0.0
        x, y = V[:, 0], V[:, 1]
        return float(0.5 * (x @ np.roll(y, -1) - y @ np.roll(x, -1)))

    def support(self, directions: ArrayLike) -> FloatArray:
        """Support function ``h_P(d) = max_{x in P} d^T x``.

        Parameters
        ----------
        directions : array_like, shape (..., n)

        Returns
        -------
        ndarray, shape (...)
            ``+inf`` where the LP is unbounded, ``-inf`` for an empty polytope. Bounded 2-D
            polytopes use the vertex enumeration (exact, vectorized); otherwise one HiGHS LP per
            direction.
        """
        D = np.asarray(directions, dtype=np.float64)
        if D.shape[-1] != self.dim:
            raise ValueError(f"directions must have trailing dimension {self.dim}")
        flat = D.reshape(-1, self.dim)
        if self.dim == 2 and self.n_constraints > 0 and self.is_bounded():
            V = self.vertices()
            if len(V) == 0:
                out = np.full(len(flat), -np.inf)
            else:
                out = np.max(flat @ V.T, axis=1)
            return out.reshape(D.shape[:-1])
        out = np.empty(len(flat))
        for k, d in enumerate(flat):
            res = linprog(
                -d,
                A_ub=self._A,
                b_ub=self._b,
                bounds=[(None, None)] * self.dim,
                method="highs",
            )
            if res.status == 0:
                out[k] = -res.fun
            elif res.status == 3:
                out[k] = np.inf
            elif res.status == 2:
                out[k] = -np.inf
            else:
                raise RuntimeError(f"support LP failed: {res.message}")
        return out.reshape(D.shape[:-1])

    def remove_redundancy(self, tol: float = 1e-9) -> HPolytope:
        """Drop rows that do not change the set.

        2-D bounded: keep, for each edge of the vertex polygon, the row supporting it (rows are
        normalized to unit norm). n-D: one LP per row, a row is redundant when
        ``max a_j^T x`` over the other rows is ``<= b_j + tol``.
        """
        A, b = self._A, self._b
        if self.dim == 2 and self.n_constraints > 0 and self.is_bounded():
            V = self.vertices()
            if len(V) >= 3:
                norms = np.linalg.norm(A, axis=1)
                An = A / norms[:, None]
                bn = b / norms
                mid = 0.5 * (V + np.roll(V, -1, axis=0))
                edge = np.roll(V, -1, axis=0) - V
                keep: list[int] = []
                scale = max(1.0, float(np.max(np.abs(V))))
                for e in range(len(V)):
                    res = np.abs(An @ mid[e] - bn)
                    par = np.abs(An @ edge[e]) <= 1e-9 * np.linalg.norm(edge[e])
                    cand = np.nonzero(par & (res <= 1e-9 * scale))[0]
                    if len(cand):
                        keep.append(int(cand[np.argmin(res[cand])]))
                keep = sorted(set(keep))
                return HPolytope.from_arrays_unchecked(An[keep].copy(), bn[keep].copy())
        keep_mask = np.ones(self.n_constraints, dtype=bool)
        for j in range(self.n_constraints):
            others = keep_mask.copy()
            others[j] = False
            A_ub = np.vstack([A[others], A[j]])
            b_ub = np.concatenate([b[others], [b[j] + 1.0]])
            res = linprog(-A[j], A_ub=A_ub, b_ub=b_ub, bounds=[(None, None)] * self.dim)
            if res.status == 0 and -res.fun <= b[j] + tol:
                keep_mask[j] = False
        return HPolytope.from_arrays_unchecked(A[keep_mask].copy(), b[keep_mask].copy())


def stack(polytopes: Sequence[HPolytope]) -> HPolytope:
    """Intersection of several polytopes of equal dimension (rows concatenated)."""
    if not polytopes:
        raise ValueError("need at least one polytope")
    return HPolytope.from_arrays_unchecked(
        np.vstack([p.A for p in polytopes]), np.concatenate([p.b for p in polytopes])
    )
