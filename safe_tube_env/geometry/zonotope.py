"""Zonotopes ``Z = {c + G xi : ||xi||_inf <= 1}``.

Zonotopes are closed under linear maps and Minkowski sums, and their support function is closed
form, ``h_Z(d) = d^T c + sum_i |d^T g_i|``, which is all the tube-MPC tightening needs
(DESIGN §5). 2-D zonotopes additionally get an exact H-representation and vertex list.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

from safe_tube_env.geometry.hpolytope import HPolytope

FloatArray = NDArray[np.float64]

__all__ = ["Zonotope"]


class Zonotope:
    """Zonotope ``{c + G xi : xi in [-1, 1]^m}``.

    Parameters
    ----------
    center : array_like, shape (n,)
    generators : array_like, shape (n, m)
        One generator per column; ``m = 0`` (shape (n, 0)) is the single point ``{c}``.
    """

    __slots__ = ("_G", "_c")

    def __init__(self, center: ArrayLike, generators: ArrayLike) -> None:
        c = np.array(center, dtype=np.float64).reshape(-1)
        G = np.array(generators, dtype=np.float64)
        if G.ndim == 1 and G.shape[0] == c.shape[0]:
            G = G.reshape(-1, 1)
        if G.ndim != 2 or G.shape[0] != c.shape[0]:
            raise ValueError(f"generators must have shape ({c.shape[0]}, m), got {G.shape}")
        if not (np.all(np.isfinite(c)) and np.all(np.isfinite(G))):
            raise ValueError("center and generators must be finite")
        if c.shape[0] == 0:
            raise ValueError("dimension must be >= 1")
        c.setflags(write=False)
        G.setflags(write=False)
        self._c = c
        self._G = G

    @classmethod
    def _trusted(cls, c: FloatArray, G: FloatArray) -> Zonotope:
        obj = cls.__new__(cls)
        c.setflags(write=False)
        G.setflags(write=False)
        obj._c = c
        obj._G = G
        return obj

    @classmethod
    def from_box(cls, lo: ArrayLike, hi: ArrayLike) -> Zonotope:
        """Axis-aligned box ``[lo, hi]`` as a zonotope with diagonal generators.

        Zero-width dimensions get no generator.
        """
        lo_a = np.array(lo, dtype=np.float64).reshape(-1)
        hi_a = np.array(hi, dtype=np.float64).reshape(-1)
        if lo_a.shape != hi_a.shape or np.any(lo_a > hi_a):
            raise ValueError("from_box needs lo <= hi of equal shape")
        if not (np.all(np.isfinite(lo_a)) and np.all(np.isfinite(hi_a))):
            raise ValueError("box bounds must be finite")
        half = 0.5 * (hi_a - lo_a)
        G = np.diag(half)[:, half > 0]
        return cls._trusted(0.5 * (hi_a + lo_a), np.ascontiguousarray(G))

    # ------------------------------------------------------------------ properties
    @property
    def center(self) -> FloatArray:
        """Center ``c``, shape (n,)."""
        return self._c

    @property
    def generators(self) -> FloatArray:
        """Generator matrix ``G``, shape (n, m)."""
        return self._G

    @property
    def dim(self) -> int:
        """Ambient dimension ``n``."""
        return int(self._c.shape[0])

    @property
    def n_generators(self) -> int:
        """Number of generators ``m``."""
        return int(self._G.shape[1])

    @property
    def order(self) -> float:
        """Order ``m / n``."""
        return self.n_generators / self.dim

    def __repr__(self) -> str:
        return f"Zonotope(dim={self.dim}, n_generators={self.n_generators})"

    # ------------------------------------------------------------------ set operations
    def support(self, directions: ArrayLike) -> FloatArray:
        """Support function ``h_Z(d) = d^T c + sum_i |d^T g_i|``.

        Parameters
        ----------
        directions : array_like, shape (..., n)

        Returns
        -------
        ndarray, shape (...)
        """
        D = np.asarray(directions, dtype=np.float64)
        if D.shape[-1] != self.dim:
            raise ValueError(f"directions must have trailing dimension {self.dim}")
        return np.asarray(D @ self._c + np.abs(D @ self._G).sum(axis=-1))

    def linear_map(self, M: ArrayLike) -> Zonotope:
        """Image ``M Z = {M z}``, ``M`` of shape (k, n)."""
        Mm = np.asarray(M, dtype=np.float64)
        if Mm.ndim != 2 or Mm.shape[1] != self.dim:
            raise ValueError(f"M must have shape (k, {self.dim})")
        return Zonotope._trusted(Mm @ self._c, Mm @ self._G)

    def translate(self, t: ArrayLike) -> Zonotope:
        """The set ``Z + t``."""
        return Zonotope._trusted(self._c + np.asarray(t, dtype=np.float64), self._G.copy())

    def scale(self, factor: float) -> Zonotope:
        """The set ``factor * Z = {factor z}`` (scaling about the origin, center scales too)."""
        f = float(factor)
        return Zonotope._trusted(f * self._c, f * self._G)

    def minkowski_sum(self, other: Zonotope | ArrayLike) -> Zonotope:
        """Minkowski sum with another zonotope (generators concatenated) or a vector."""
        if isinstance(other, Zonotope):
            if other.dim != self.dim:
                raise ValueError("dimension mismatch")
            return Zonotope._trusted(self._c + other.center, np.hstack([self._G, other.generators]))
        return self.translate(other)

    def box_hull(self) -> tuple[FloatArray, FloatArray]:
        """Tightest axis-aligned box ``(lo, hi)`` containing ``Z`` (each of shape (n,))."""
        r = np.abs(self._G).sum(axis=1)
        return self._c - r, self._c + r

    def reduce_parallel(self, tol: float = 1e-12) -> Zonotope:
        """Simplify without changing the set: drop zero generators and merge parallel ones
        (``g1 + g2`` after aligning signs; ``{a g} ⊕ {b g} = {(|a| + |b|) g}``).

        Parameters
        ----------
        tol : float
            Generators whose unit directions agree to ``tol`` (after rounding) are merged, and
            generators with ``||g|| <= tol * max ||g||`` are dropped; both change the set by at most
            ``O(tol)`` relative to its size.
        """
        G = self._G
        if G.shape[1] == 0:
            return self
        norms = np.linalg.norm(G, axis=0)
        gmax = float(norms.max())
        keep = norms > tol * gmax
        if not np.any(keep):
            return Zonotope._trusted(self._c.copy(), np.zeros((self.dim, 0)))
        G = G[:, keep]
        U = G / norms[keep]
        idx = np.argmax(np.abs(U) > 1e-9, axis=0)
        sgn = np.sign(U[idx, np.arange(U.shape[1])])
        U = U * sgn
        G = G * sgn
        decimals = int(max(0, -np.log10(tol) - 1))
        _, inverse = np.unique(np.round(U, decimals).T, axis=0, return_inverse=True)
        inverse = inverse.reshape(-1)
        n_groups = int(inverse.max()) + 1
        if n_groups == G.shape[1]:
            return Zonotope._trusted(self._c.copy(), np.ascontiguousarray(G))
        merged = np.zeros((self.dim, n_groups))
        for k in range(self.dim):
            merged[k] = np.bincount(inverse, weights=G[k], minlength=n_groups)
        return Zonotope._trusted(self._c.copy(), merged)

    def order_reduction(self, max_order: float) -> Zonotope:
        """Outer order reduction (Girard 2005, "box" method).

        Keeps the ``n (o - 1)`` generators with the largest ``||g||_1 - ||g||_inf`` and replaces
        the others by their interval hull (``n`` axis-aligned generators), so the result has at
        most ``n o`` generators and contains ``Z``.

        Parameters
        ----------
        max_order : float
            Target order ``o >= 1``.
        """
        if max_order < 1:
            raise ValueError("max_order must be >= 1")
        n, m = self.dim, self.n_generators
        if m <= max_order * n:
            return self
        n_keep = int(np.floor(n * (max_order - 1)))
        G = self._G
        score = np.abs(G).sum(axis=0) - np.abs(G).max(axis=0)
        order = np.argsort(-score, kind="stable")
        kept = G[:, order[:n_keep]]
        rest = G[:, order[n_keep:]]
        box = np.diag(np.abs(rest).sum(axis=1))
        box = box[:, np.diag(box) > 0]
        return Zonotope._trusted(self._c.copy(), np.hstack([kept, box]))

    def contains(self, x: ArrayLike, tol: float = 1e-9) -> NDArray[np.bool_] | bool:
        """Exact membership ``x in Z``.

        2-D: via the exact H-representation (:meth:`hrep`). n-D: a small LP per point,
        ``min t  s.t.  G xi = x - c, -t <= xi_i <= t``, contained iff ``t* <= 1 + tol``.

        Parameters
        ----------
        x : array_like, shape (..., n)
        tol : float
            Absolute slack in the 2-D H-rep test, relative slack on ``t`` for n-D.
        """
        pts = np.asarray(x, dtype=np.float64)
        if pts.shape[-1] != self.dim:
            raise ValueError(f"points must have trailing dimension {self.dim}")
        if self.dim == 2:
            return self.hrep().contains(pts, tol=tol)
        from scipy.optimize import linprog

        flat = pts.reshape(-1, self.dim)
        m = self.n_generators
        out = np.empty(len(flat), dtype=bool)
        for k, p in enumerate(flat):
            r = p - self._c
            if m == 0:
                out[k] = bool(np.all(np.abs(r) <= tol))
                continue
            c = np.r_[np.zeros(m), 1.0]
            eye = np.eye(m)
            A_ub = np.block([[eye, -np.ones((m, 1))], [-eye, -np.ones((m, 1))]])
            res = linprog(
                c,
                A_ub=A_ub,
                b_ub=np.zeros(2 * m),
                A_eq=np.c_[self._G, np.zeros(self.dim)],
                b_eq=r,
                bounds=[(None, None)] * (m + 1),
                method="highs",
            )
            out[k] = bool(res.status == 0 and res.x[m] <= 1.0 + tol)
        if pts.ndim == 1:
            return bool(out[0])
        return out.reshape(pts.shape[:-1])

    # ------------------------------------------------------------------ 2-D closed forms
    def _planar_generators(self) -> FloatArray:
        if self.dim != 2:
            raise ValueError("only for 2-D zonotopes")
        return self.reduce_parallel().generators

    def hrep(self) -> HPolytope:
        """Exact H-representation of a 2-D zonotope.

        After merging parallel generators, each generator ``g`` gives the pair of edge normals
        ``±g_perp / ||g||`` with offsets from the support function. Degenerate cases: no generator
        gives the point as a zero-width box, one generator a segment (two extra cap rows).
        """
        G = self._planar_generators()
        c = self._c
        m = G.shape[1]
        if m == 0:
            return HPolytope.from_box(c, c)
        N = np.column_stack([-G[1, :], G[0, :]])
        N /= np.linalg.norm(N, axis=1, keepdims=True)
        if m == 1:
            t = G[:, 0] / np.linalg.norm(G[:, 0])
            N = np.vstack([N, t[None, :]])
        A = np.vstack([N, -N])
        b = A @ c + np.abs(A @ G).sum(axis=1)
        return HPolytope.from_arrays_unchecked(A, b)

    def vertices(self) -> FloatArray:
        """Vertices of a 2-D zonotope in counter-clockwise order, shape (2 m', 2).

        ``m'`` is the number of generators after merging parallel ones; a point returns shape
        (1, 2) and a segment its two end points.
        """
        G = self._planar_generators()
        c = self._c
        m = G.shape[1]
        if m == 0:
            return c.reshape(1, 2).copy()
        # orient generators into the upper half plane, sort by angle
        flip = (G[1] < 0) | ((G[1] == 0) & (G[0] < 0))
        G = np.where(flip, -G, G)
        ang = np.arctan2(G[1], G[0])
        G = G[:, np.argsort(ang)]
        if m == 1:
            return np.array([c - G[:, 0], c + G[:, 0]])
        start = c - G.sum(axis=1)  # lowest-angle extreme point (bottom)
        steps = np.hstack([2 * G, -2 * G])
        V = start + np.vstack([np.zeros(2), np.cumsum(steps.T, axis=0)[:-1]])
        return V

    def area(self) -> float:
        """Area of a 2-D zonotope, ``4 sum_{i<j} |det[g_i, g_j]|``."""
        G = self._planar_generators()
        if G.shape[1] < 2:
            return 0.0
        det = np.abs(np.outer(G[0], G[1]) - np.outer(G[1], G[0]))
        return float(2.0 * det.sum())
