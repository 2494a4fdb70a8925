"""Fast and safe 2-D IRIS (Deits & Tedrake 2015, "Computing large convex regions of obstacle-free
space through semidefinite programming", WAFR), with required points and a domain.

The loop runs in one compiled kernel
(:func:`~safe_tube_env.geometry.kernels.iris_loop.iris_kernel`):

1. *Separating lines* (Deits & Tedrake Alg. 2): whiten with the current ellipse
   ``y = C^-1 (x - d)``; process obstacles by increasing whitened distance; the closest point of the
   obstacle polygon to the origin (exact: point-to-convex-polygon distance over edges, or 0 if
   inside) gives the tangent line of the ellipse level set there, normal ``C^-T y*``; the offset is
   ``min_v a^T v`` over the obstacle's vertices, so every vertex lies on the far closed side
   exactly in floating point. Obstacles all of whose vertices violate a line found so far are
   dropped.
2. *Ellipse* (Alg. 1, step 2): the maximum-area inscribed ellipse of the polygon by a barrier
   Newton method on 5 unknowns.
3. Stop when the ellipse area grows by less than ``relative_termination``; return the iterate
   with the largest polygon area (every iterate is obstacle-free).

Required points: before the loop, the longest prefix of ``required_points`` such that
``conv(seed ∪ prefix)`` touches no obstacle and lies in the domain is kept (the rest are dropped
and reported). A tangent line that would cut ``conv(seed ∪ kept)`` is replaced by the line through
the obstacle's point closest to that hull, normal along the closest pair (the max-margin
direction), which separates the obstacle from all kept points with a positive margin.

Input conventions: obstacle vertex lists may be non-convex or unordered (their convex hull is
used); segments and single points are valid (degenerate) obstacles; obstacles may cross the
domain boundary (they are separated by lines like the others; obstacles entirely outside the
domain are ignored). The region is closed: an obstacle may touch its boundary but never its
interior.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from safe_tube_env.geometry.ellipsoid import Ellipsoid
from safe_tube_env.geometry.hpolytope import HPolytope
from safe_tube_env.geometry.kernels import iris_loop

FloatArray = NDArray[np.float64]

__all__ = ["IrisOptions", "IrisRegion", "iris"]


@dataclass(frozen=True)
class IrisOptions:
    """Options of :func:`iris`.

    Attributes
    ----------
    max_iterations : int
        Maximum number of (separating lines, ellipse) passes (Drake's ``iteration_limit``).
    relative_termination : float
        Stop when ``(area_k - area_{k-1}) / area_{k-1}`` of the ellipse falls below this.
    initial_radius : float
        Radius (m) of the starting disc at the seed (shrunk to half the seed's obstacle distance).
    warm_start : Ellipsoid or None
        A previous ellipse to start from instead of the disc (scaled down if it touches an
        obstacle; ignored when its center is inside one).
    mvie_gap : float
        Barrier gap of the inner ellipse solves (absolute on ``log det C``).
    """

    max_iterations: int = 100
    relative_termination: float = 1e-3
    initial_radius: float = 1e-2
    warm_start: Ellipsoid | None = None
    mvie_gap: float = 1e-3

    def __post_init__(self) -> None:
        if self.max_iterations < 1:
            raise ValueError("max_iterations must be >= 1")
        if not (self.initial_radius > 0 and np.isfinite(self.initial_radius)):
            raise ValueError("initial_radius must be positive and finite")
        if not (self.relative_termination >= 0 and self.mvie_gap > 0):
            raise ValueError("relative_termination must be >= 0 and mvie_gap > 0")
        if self.warm_start is not None and self.warm_start.dim != 2:
            raise ValueError("warm_start must be a 2-D Ellipsoid")


@dataclass(frozen=True)
class IrisRegion:
    """Result of :func:`iris`.

    Attributes
    ----------
    polytope : HPolytope
        Obstacle-free convex region (unit-norm, non-redundant rows), inside the domain, containing
        the seed and the first ``n_required_kept`` required points.
    ellipse : Ellipsoid
        The maximum-area ellipse inscribed in ``polytope``.
    iterations : int
        Number of (lines, ellipse) passes.
    status : str
        ``"ok"``, ``"max_iterations"``, or ``"conflict:<j>"`` with ``j`` the index (into
        ``required_points``) of the first required point that could not be kept; it and all later
        ones are dropped.
    n_required_kept : int
        Length of the kept prefix of ``required_points``.
    conflicting_obstacles : tuple of int
        Obstacles that intersect ``conv(seed ∪ required[: j + 1])`` (empty when point ``j`` was
        outside the domain).
    vertices : ndarray, shape (k, 2)
        Polygon vertices, counter-clockwise.
    area : float
        Polygon area, m^2.
    """

    polytope: HPolytope
    ellipse: Ellipsoid
    iterations: int
    status: str
    n_required_kept: int
    conflicting_obstacles: tuple[int, ...]
    vertices: FloatArray
    area: float


_ERRORS = {
    iris_loop.ERR_SEED_OUTSIDE_DOMAIN: "seed is outside the domain",
    iris_loop.ERR_SEED_IN_OBSTACLE: "seed is inside (or on the boundary of) obstacle",
    iris_loop.ERR_DOMAIN_UNBOUNDED: "domain must be a bounded polytope",
    iris_loop.ERR_DOMAIN_EMPTY: "domain is empty or has an empty interior (or a zero row)",
    iris_loop.ERR_DEGENERATE_REGION: "the obstacle-free region around the seed has zero area",
}

_NO_C0 = np.eye(2)
_NO_D0 = np.zeros(2)


def iris(
    obstacles: Sequence[ArrayLike],
    seed: ArrayLike,
    domain: HPolytope,
    required_points: ArrayLike | None = None,
    options: IrisOptions = IrisOptions(),
) -> IrisRegion:
    """Large obstacle-free convex polygon around ``seed`` (2-D IRIS, module docstring).

    Parameters
    ----------
    obstacles : sequence of array_like, each of shape (k_i, 2), k_i >= 1
        Obstacle vertices in m; the convex hull of each is the obstacle.
    seed : array_like, shape (2,)
        Point the region must contain (the ego position), m.
    domain : HPolytope
        Bounded 2-D polytope the region must lie in (e.g. the drivable area).
    required_points : array_like, shape (r, 2), optional
        Points to keep inside (the first reference points of the plan), in priority order.
    options : IrisOptions

    Returns
    -------
    IrisRegion

    Raises
    ------
    ValueError
        Non-finite or badly shaped input (a ragged or non-numeric obstacle, required points not of
        shape (r, 2)), an unbounded domain or one with an empty interior, a seed outside the
        domain, or a seed inside / on the boundary of an obstacle (message names the obstacle).

    Notes
    -----
    Degenerate input is handled, never turned into a wrong region: non-convex or unordered
    vertex lists stand for their convex hull; segments, single points, slivers and repeated
    vertices are obstacles like the others; an obstacle crossing the domain boundary is
    separated like the others (one entirely outside is ignored); with no obstacles the region is
    the domain. A required point that cannot be kept (inside or on an obstacle, or outside the
    domain) is reported by ``status = "conflict:<j>"`` and ``conflicting_obstacles``.
    """
    if not isinstance(domain, HPolytope) or domain.dim != 2:
        raise ValueError("domain must be a 2-D HPolytope")
    s = np.array(seed, dtype=np.float64)  # fresh writable copies: one numba specialization
    if s.shape != (2,):
        raise ValueError(f"seed must have shape (2,), got {s.shape}")
    n_obs = len(obstacles)
    if n_obs:
        arrs = []
        for i, o in enumerate(obstacles):
            try:
                arrs.append(np.asarray(o, dtype=np.float64))
            except (TypeError, ValueError) as exc:
                raise ValueError(f"obstacle {i} is not a numeric (k, 2) array: {exc}") from None
        sizes = np.empty(n_obs + 1, dtype=np.int64)
        sizes[0] = 0
        for i, a in enumerate(arrs):
            if a.ndim != 2 or a.shape[1] != 2 or a.shape[0] == 0:
                raise ValueError(f"obstacle {i} must have shape (k, 2) with k >= 1, got {a.shape}")
            sizes[i + 1] = a.shape[0]
        RV = np.concatenate(arrs)
        RS = np.cumsum(sizes)
    else:
        RV = np.zeros((0, 2))
        RS = np.zeros(1, dtype=np.int64)
    if required_points is None:
        R = np.zeros((0, 2))
    else:
        R = np.array(required_points, dtype=np.float64)
        if R.size == 0:
            R = np.zeros((0, 2))
        if R.ndim == 1 and R.shape == (2,):
            R = R.reshape(1, 2)
        if R.ndim != 2 or R.shape[1] != 2:
            raise ValueError(f"required_points must have shape (r, 2), got {R.shape}")
    if not (np.isfinite(RV).all() and np.isfinite(s).all() and np.isfinite(R).all()):
        raise ValueError("obstacles, seed and required_points must be finite")
    ws = options.warm_start
    status, iters, kept, A, b, z, V, confl, _, area = iris_loop.iris_kernel(
        RV,
        RS,
        domain.A,
        domain.b,
        s,
        R,
        int(options.max_iterations),
        float(options.relative_termination),
        float(options.initial_radius),
        ws is not None,
        _NO_C0 if ws is None else np.array(ws.C),
        _NO_D0 if ws is None else np.array(ws.d),
        float(options.mvie_gap),
    )
    if status < 0:
        msg = _ERRORS[status]
        if status == iris_loop.ERR_SEED_IN_OBSTACLE:
            msg += f" {int(np.flatnonzero(confl)[0])}"
        raise ValueError(msg)
    conflicting = tuple(int(i) for i in np.flatnonzero(confl))
    if status == iris_loop.CONFLICT:
        st = f"conflict:{kept}"
    elif status == iris_loop.MAX_ITER:
        st = "max_iterations"
    else:
        st = "ok"
    C = np.array([[z[0], z[1]], [z[1], z[2]]])
    return IrisRegion(
        polytope=HPolytope.from_arrays_unchecked(A, b),
        ellipse=Ellipsoid.from_arrays_unchecked(C, z[3:].copy()),
        iterations=int(iters),
        status=st,
        n_required_kept=int(kept),
        conflicting_obstacles=conflicting,
        vertices=V,
        area=float(area),
    )
