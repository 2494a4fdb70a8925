"""Ellipsoids ``{C u + d : ||u|| <= 1}`` and the maximum-volume inscribed ellipsoid (MVIE)."""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike, NDArray

from safe_tube_env.geometry.hpolytope import HPolytope
from safe_tube_env.geometry.kernels.mvie import mvie_polygon

FloatArray = NDArray[np.float64]

__all__ = ["Ellipsoid", "maximum_volume_inscribed_ellipsoid"]


class Ellipsoid:
    """Ellipsoid ``E = {C u + d : ||u||_2 <= 1}``.

    Parameters
    ----------
    C : array_like, shape (n, n)
        Nonsingular shape matrix (the MVIE returns it symmetric positive definite); units of x.
    d : array_like, shape (n,)
        Center.
    """

    __slots__ = ("_C", "_d")

    def __init__(self, C: ArrayLike, d: ArrayLike) -> None:
        Cm = np.array(C, dtype=np.float64)
        dv = np.array(d, dtype=np.float64).reshape(-1)
        if Cm.ndim != 2 or Cm.shape != (dv.shape[0], dv.shape[0]):
            raise ValueError(f"C must have shape ({dv.shape[0]}, {dv.shape[0]}), got {Cm.shape}")
        if not (np.all(np.isfinite(Cm)) and np.all(np.isfinite(dv))):
            raise ValueError("C and d must be finite")
        if abs(np.linalg.det(Cm)) <= 0.0:
            raise ValueError("C must be nonsingular")
        Cm.setflags(write=False)
        dv.setflags(write=False)
        self._C = Cm
        self._d = dv

    @classmethod
    def from_arrays_unchecked(cls, C: FloatArray, d: FloatArray) -> Ellipsoid:
        """An ellipsoid wrapping arrays the caller guarantees valid, without copying (fast path).

        Skips the constructor's checks and copies: that ``C`` is a finite nonsingular float64
        (n, n) matrix and ``d`` a finite float64 (n,) vector. The arrays are not copied, and are
        made read-only in place, so the caller must not write to them afterwards.

        Parameters
        ----------
        C : ndarray of float64, shape (n, n)
            Finite nonsingular shape matrix (not checked).
        d : ndarray of float64, shape (n,)
            Finite center (not checked).

        Returns
        -------
        Ellipsoid
        """
        obj = cls.__new__(cls)
        C.setflags(write=False)
        d.setflags(write=False)
        obj._C = C
        obj._d = d
        return obj

    @property
    def C(self) -> FloatArray:
        """Shape matrix, shape (n, n)."""
        return self._C

    @property
    def d(self) -> FloatArray:
        """Center, shape (n,)."""
        return self._d

    @property
    def center(self) -> FloatArray:
        """Alias of :attr:`d`."""
        return self._d

    @property
    def dim(self) -> int:
        """Ambient dimension ``n``."""
        return int(self._d.shape[0])

    def __repr__(self) -> str:
        return f"Ellipsoid(dim={self.dim}, volume={self.volume():.6g})"

    def volume(self) -> float:
        """``|det C|`` times the unit-ball volume ``pi^{n/2} / Gamma(n/2 + 1)`` (area in 2-D)."""
        n = self.dim
        unit = math.pi ** (n / 2) / math.gamma(n / 2 + 1)
        return float(unit * abs(np.linalg.det(self._C)))

    def contains(self, x: ArrayLike, tol: float = 1e-9) -> NDArray[np.bool_] | bool:
        """``||C^-1 (x - d)|| <= 1 + tol`` for points of shape (..., n)."""
        pts = np.asarray(x, dtype=np.float64)
        if pts.shape[-1] != self.dim:
            raise ValueError(f"points must have trailing dimension {self.dim}")
        u = np.linalg.solve(self._C, (pts - self._d).reshape(-1, self.dim).T).T
        ok = np.linalg.norm(u, axis=1) <= 1.0 + tol
        if pts.ndim == 1:
            return bool(ok[0])
        return ok.reshape(pts.shape[:-1])

    def support(self, directions: ArrayLike) -> FloatArray:
        """``h_E(n) = n^T d + ||C^T n||`` for directions of shape (..., n)."""
        D = np.asarray(directions, dtype=np.float64)
        return np.asarray(D @ self._d + np.linalg.norm(D @ self._C, axis=-1))


def _mvie_nd(A: FloatArray, b: FloatArray, gap: float) -> tuple[FloatArray, FloatArray]:
    """n-D barrier-Newton MVIE (same barrier as the 2-D kernel, numpy, vech parametrization)."""
    n = A.shape[1]
    m = A.shape[0]
    P = HPolytope.from_arrays_unchecked(A.copy(), b.copy())
    c, r = P.chebyshev_center()
    if not (np.isfinite(r) and r > 0):
        raise ValueError("the polytope must be bounded with a non-empty interior")
    iu = np.triu_indices(n)
    p = len(iu[0])
    E = np.zeros((p, n, n))
    for k, (i, j) in enumerate(zip(*iu, strict=True)):
        E[k, i, j] = 1.0
        E[k, j, i] = 1.0
    J = np.einsum("knl,il->ink", E, A)  # (m, n, p): d(C a_i)/d vech(C)

    def unpack(z: FloatArray) -> tuple[FloatArray, FloatArray]:
        C = np.zeros((n, n))
        C[iu] = z[:p]
        C = C + C.T - np.diag(np.diag(C))
        return C, z[p:]

    def value(z: FloatArray, t: float) -> float:
        C, d = unpack(z)
        try:
            L = np.linalg.cholesky(C)
        except np.linalg.LinAlgError:
            return np.inf
        sig = b - A @ d
        if np.any(sig <= 0):
            return np.inf
        U = A @ C
        w = sig**2 - np.einsum("ij,ij->i", U, U)
        if np.any(w <= 0):
            return np.inf
        return float(-t * 2.0 * np.sum(np.log(np.diag(L))) - np.sum(np.log(w)))

    z = np.concatenate([(0.5 * r * np.eye(n))[iu], c])
    nu = 2.0 * m
    t = 1.0
    while True:
        for _ in range(80):
            C, d = unpack(z)
            Ci = np.linalg.inv(C)
            sig = b - A @ d
            U = A @ C
            w = sig**2 - np.einsum("ij,ij->i", U, U)
            CiE = np.einsum("ab,kbc->kac", Ci, E)
            g_ld = np.einsum("kaa->k", CiE)
            H_ld = np.einsum("kab,lba->kl", CiE, CiE)
            gw = np.concatenate([-2.0 * np.einsum("ink,in->ik", J, U), -2.0 * sig[:, None] * A], 1)
            g = np.concatenate([-t * g_ld, np.zeros(n)]) - (gw / w[:, None]).sum(0)
            H = (gw[:, :, None] * gw[:, None, :] / (w**2)[:, None, None]).sum(0)
            H[:p, :p] += t * H_ld + 2.0 * np.einsum("ink,inl->kl", J, J / w[:, None, None])
            H[p:, p:] -= 2.0 * (A.T / w) @ A
            dz = np.linalg.solve(H, -g)
            lam2 = float(-g @ dz)
            if lam2 <= 2e-10:
                break
            f0 = value(z, t)
            s = 1.0
            while value(z + s * dz, t) > f0 - 0.25 * s * lam2 and s > 1e-12:
                s *= 0.5
            z = z + s * dz
        if nu / t <= gap:
            break
        t *= 10.0
    C, d = unpack(z)
    return C, d


def maximum_volume_inscribed_ellipsoid(polytope: HPolytope, gap: float = 1e-10) -> Ellipsoid:
    """Maximum-volume ellipsoid inscribed in a bounded polytope with non-empty interior.

    Solves ``max log det C  s.t.  ||C a_i|| + a_i^T d <= b_i`` (Boyd & Vandenberghe §8.4.2) by a
    barrier method with the second-order-cone barrier ``-log((b_i - a_i^T d)^2 - ||C a_i||^2)``
    and damped Newton steps. 2-D uses a compiled 5-unknown kernel (tens of microseconds); n-D a
    numpy implementation of the same method.

    Parameters
    ----------
    polytope : HPolytope
        Bounded, with non-empty interior.
    gap : float
        Barrier duality-gap target ``2 m / t`` on ``log det C`` (absolute).

    Returns
    -------
    Ellipsoid
        With ``C`` symmetric positive definite.
    """
    A = np.ascontiguousarray(polytope.A, dtype=np.float64)
    b = np.ascontiguousarray(polytope.b, dtype=np.float64)
    norms = np.linalg.norm(A, axis=1)
    if np.any(norms == 0):
        keep = norms > 0
        if np.any(b[~keep] < 0):
            raise ValueError("the polytope is empty")
        A, b, norms = A[keep], b[keep], norms[keep]
    A = A / norms[:, None]
    b = b / norms
    if polytope.dim == 2:
        if not HPolytope.from_arrays_unchecked(A, b).is_bounded():
            raise ValueError("the polytope must be bounded")
        z, ok = mvie_polygon(A, b, gap)
        if not ok:
            raise ValueError("the polytope must be bounded with a non-empty interior")
        C = np.array([[z[0], z[1]], [z[1], z[2]]])
        return Ellipsoid.from_arrays_unchecked(C, z[3:].copy())
    C, d = _mvie_nd(A, b, gap)
    return Ellipsoid.from_arrays_unchecked(C, d)
