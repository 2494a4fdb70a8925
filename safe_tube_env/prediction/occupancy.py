"""The predicted occupancy, :class:`Occupancy`: 4-vertex convex polygons per obstacle and
step, with the per-obstacle convex hulls over a time window (for IRIS) and the step selection
(compiled kernels).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numba as nb
import numpy as np
from numpy.typing import NDArray

from safe_tube_env.geometry.kernels.hull import convex_hull

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]

__all__ = ["Occupancy"]


# --------------------------------------------------------------------------------------- results
@dataclass(frozen=True)
class Occupancy:
    """Predicted occupancy of all obstacles, per time step, as a flat set of convex 4-gons.

    Parameters
    ----------
    polygons : ndarray, shape (K, n_polygons, 4, 2)
        Convex CCW quadrilaterals, m. Entry ``[k-1, p]`` bounds (part of) obstacle ``owner[p]``
        over the closed interval ``[t_{k-1}, t_k]`` (``t_k = k dt``); the union of the polygons
        of one obstacle and step bounds that obstacle over the interval. Short-term steps hold
        the sound reachable rectangles of :func:`reachable_polygons`; long-term steps the swept
        particle footprint, repeated on each of the obstacle's polygon slots.
    times : ndarray, shape (K,)
        End times ``t_k`` of the steps, s (relative to the perception time).
    dt : float
        Step length, s.
    short_term_steps : int
        Number of leading steps that are sound reachable sets.
    owner : ndarray of int, shape (n_polygons,), optional
        Obstacle index of each polygon, in ``0..n_obstacles-1``, each index used at least once.
        Default ``arange(n_polygons)`` (one polygon per obstacle).
    """

    polygons: FloatArray
    times: FloatArray
    dt: float
    short_term_steps: int
    owner: IntArray | None = None

    def __post_init__(self) -> None:
        poly = np.asarray(self.polygons, dtype=float)
        if poly.ndim != 4 or poly.shape[2:] != (4, 2):
            raise ValueError(f"polygons must have shape (K, n_polygons, 4, 2), got {poly.shape}")
        times = np.asarray(self.times, dtype=float)
        if times.shape != (poly.shape[0],):
            raise ValueError(f"times must have shape ({poly.shape[0]},), got {times.shape}")
        if not 0 <= self.short_term_steps <= poly.shape[0]:
            raise ValueError(
                f"short_term_steps must be in [0, {poly.shape[0]}], got {self.short_term_steps}"
            )
        n_poly = poly.shape[1]
        if self.owner is None:
            owner = np.arange(n_poly, dtype=np.int64)
        else:
            raw = np.asarray(self.owner)
            if raw.shape != (n_poly,) or (n_poly and raw.dtype.kind not in "iu"):
                raise ValueError(
                    f"owner must be an integer array of shape ({n_poly},), got {raw.shape} "
                    f"{raw.dtype}"
                )
            owner = raw.astype(np.int64)
            if n_poly and not _uses_every_index(owner):
                raise ValueError("owner must use every obstacle index 0..n_obstacles-1")
        object.__setattr__(self, "polygons", poly)
        object.__setattr__(self, "times", times)
        object.__setattr__(self, "owner", owner)

    @classmethod
    def from_validated(
        cls,
        polygons: FloatArray,
        times: FloatArray,
        dt: float,
        short_term_steps: int,
        owner: IntArray,
    ) -> Occupancy:
        """An occupancy from arrays the caller guarantees valid, without the checks (fast path).

        Skips every check and conversion of the constructor: the shapes of ``polygons`` and
        ``times``, the range of ``short_term_steps``, the dtype and shape of ``owner`` and that
        it uses every obstacle index. The arrays are stored as given, not copied. For
        :func:`~safe_tube_env.prediction.predict` and :meth:`select`, which build them so.

        Parameters
        ----------
        polygons : ndarray of float64, shape (K, n_polygons, 4, 2)
            As in the class; the caller guarantees dtype and shape.
        times : ndarray of float64, shape (K,)
            As in the class.
        dt : float
            Step length, s.
        short_term_steps : int
            In ``[0, K]``.
        owner : ndarray of int64, shape (n_polygons,)
            Using every index ``0..n_obstacles-1`` (not checked).

        Returns
        -------
        Occupancy
        """
        occ = object.__new__(cls)
        object.__setattr__(occ, "polygons", polygons)
        object.__setattr__(occ, "times", times)
        object.__setattr__(occ, "dt", dt)
        object.__setattr__(occ, "short_term_steps", short_term_steps)
        object.__setattr__(occ, "owner", owner)
        return occ

    @property
    def n_steps(self) -> int:
        """Number of steps ``K``."""
        return int(self.polygons.shape[0])

    @property
    def n_polygons(self) -> int:
        """Number of polygons per step (a multiple of :attr:`n_obstacles` from :func:`predict`)."""
        return int(self.polygons.shape[1])

    @property
    def n_obstacles(self) -> int:
        """Number of obstacles."""
        owner = self._owner
        return int(owner.max()) + 1 if owner.size else 0

    @property
    def _owner(self) -> IntArray:
        owner = self.owner
        assert owner is not None  # set in __post_init__
        return owner

    def interval(self, k: int) -> tuple[float, float]:
        """The time interval ``[t_{k-1}, t_k]`` (s) covered by step ``k`` (1-based)."""
        self._check_step(k)
        return (k - 1) * self.dt, k * self.dt

    def _check_step(self, k: int) -> None:
        if not 1 <= k <= self.n_steps:
            raise ValueError(f"step k must be in 1..{self.n_steps}, got {k}")

    def at(self, k: int) -> FloatArray:
        """Polygons of step ``k`` (1-based), shape (n_polygons, 4, 2), covering
        ``[t_{k-1}, t_k]``; their owners are :attr:`owner`."""
        self._check_step(k)
        return self.polygons[k - 1]

    def of_obstacle(self, i: int) -> FloatArray:
        """Polygons of obstacle ``i`` at every step, shape (K, n_i, 4, 2)."""
        if not 0 <= i < self.n_obstacles:
            raise ValueError(f"obstacle index must be in 0..{self.n_obstacles - 1}, got {i}")
        return self.polygons[:, self._owner == i]

    def select(self, obstacles: Sequence[int]) -> Occupancy:
        """The occupancy of a subset of the obstacles, renumbered ``0..len(obstacles)-1``.

        Parameters
        ----------
        obstacles : sequence of int
            Distinct obstacle indices to keep; new index ``r`` is ``obstacles[r]``.

        Returns
        -------
        Occupancy
            Same steps, only the polygons of the kept obstacles (the replacement of the former
            ``occupancy.polygons[:, keep]``).
        """
        keep = np.ascontiguousarray(np.asarray(obstacles, dtype=np.int64).reshape(-1))
        order = np.empty(self._owner.size, dtype=np.int64)
        mapped = np.empty(self._owner.size, dtype=np.int64)
        n_kept = _select_kernel(keep, self._owner, self.n_obstacles, order, mapped)
        if n_kept < 0:
            raise ValueError(
                f"obstacles must be distinct indices in 0..{self.n_obstacles - 1}, got {keep}"
            )
        return Occupancy.from_validated(
            self.polygons[:, order[:n_kept]],
            self.times,
            self.dt,
            self.short_term_steps,
            mapped[:n_kept].copy(),
        )

    def union(self, t0: float, t1: float) -> FloatArray:
        """Polygons of every step whose interval meets ``[t0, t1]``.

        Parameters
        ----------
        t0, t1 : float
            Time window, s, relative to the perception time, ``t0 <= t1``.

        Returns
        -------
        ndarray, shape (q, 4, 2)
            Their union bounds every obstacle over ``[t0, t1] ∩ [0, t_K]``; ``q`` is
            ``n_polygons`` times the number of such steps (0 when there is none), step-major;
            their owners are :meth:`union_owner` ``(t0, t1)``.
        """
        return self.polygons[self._steps_meeting(t0, t1)].reshape(-1, 4, 2)

    def union_owner(self, t0: float, t1: float) -> IntArray:
        """Obstacle index of each polygon of :meth:`union` ``(t0, t1)``, shape (q,)."""
        n_meet = int(np.count_nonzero(self._steps_meeting(t0, t1)))
        return np.tile(self._owner, n_meet)

    def obstacle_hulls(self, t0: float, t1: float) -> list[FloatArray]:
        """One convex polygon per obstacle bounding it over a time window.

        Parameters
        ----------
        t0, t1 : float
            Time window, s, relative to the perception time, ``t0 <= t1``.

        Returns
        -------
        list of ndarray, shape (k_i, 2)
            Entry ``i``: the CCW vertices (no repeated or collinear ones) of the convex hull of
            all polygons of obstacle ``i`` in the steps whose interval meets ``[t0, t1]`` (those
            of :meth:`union`), m. It contains each of them, so it bounds obstacle ``i`` over
            ``[t0, t1] ∩ [0, t_K]`` with a single convex obstacle (for IRIS, whose cost grows with
            the number of obstacles), at the price of the area between the steps' polygons.
            ``k_i >= 3`` unless the polygons are degenerate (1 or 2 rows: a point or a segment);
            ``k_i = 0`` when no step meets the window.
        """
        steps = np.flatnonzero(self._steps_meeting(t0, t1))
        n_obs = self.n_obstacles
        verts, counts = _obstacle_hulls_kernel(
            np.ascontiguousarray(self.polygons), steps, self._owner, n_obs
        )
        ends = np.cumsum(counts)
        return [verts[e - c : e] for e, c in zip(ends.tolist(), counts.tolist(), strict=True)]

    def _steps_meeting(self, t0: float, t1: float) -> NDArray[np.bool_]:
        if t1 < t0:
            raise ValueError(f"need t0 <= t1, got t0={t0!r}, t1={t1!r}")
        eps = 1e-9 * max(1.0, self.dt)
        start = self.times - self.dt
        return (start <= t1 + eps) & (self.times >= t0 - eps)


@nb.njit(cache=True, nogil=True)
def _obstacle_hulls_kernel(
    polygons: FloatArray, steps: IntArray, owner: IntArray, n_obstacles: int
) -> tuple[FloatArray, IntArray]:
    """Convex hull of the vertices of each obstacle's polygons over the given steps.

    ``polygons`` (K, n_polygons, 4, 2), ``steps`` (s,) 0-based step indices, ``owner``
    (n_polygons,). Returns the hulls' vertices stacked, (sum k_i, 2), and their counts
    ``k_i`` (n_obstacles,).
    """
    n_poly = owner.shape[0]
    per_obs = np.zeros(n_obstacles, dtype=np.int64)
    for p in range(n_poly):
        per_obs[owner[p]] += 1
    hulls = []
    counts = np.zeros(n_obstacles, dtype=np.int64)
    for i in range(n_obstacles):
        pts = np.empty((steps.shape[0] * per_obs[i] * 4, 2))
        r = 0
        for s in steps:
            for p in range(n_poly):
                if owner[p] == i:
                    for q in range(4):
                        pts[r, 0] = polygons[s, p, q, 0]
                        pts[r, 1] = polygons[s, p, q, 1]
                        r += 1
        hull = convex_hull(pts)
        hulls.append(hull)
        counts[i] = hull.shape[0]
    out = np.empty((int(counts.sum()), 2))
    r = 0
    for i in range(n_obstacles):
        out[r : r + counts[i]] = hulls[i]
        r += counts[i]
    return out, counts


@nb.njit(cache=True, nogil=True)
def _select_kernel(
    keep: IntArray, owner: IntArray, n_obstacles: int, order: IntArray, mapped: IntArray
) -> int:
    """Polygon columns of the kept obstacles for :meth:`Occupancy.select`.

    Fills ``order[:c]`` with the columns of ``keep[0]``, then ``keep[1]``, ... (ascending within
    an obstacle) and ``mapped[:c]`` with their new indices; returns ``c``, or -1 when ``keep``
    has a repeated or out-of-range index.
    """
    new_index = np.full(n_obstacles, -1, dtype=np.int64)
    for r in range(keep.shape[0]):
        i = keep[r]
        if i < 0 or i >= n_obstacles or new_index[i] >= 0:
            return -1
        new_index[i] = r
    c = 0
    for r in range(keep.shape[0]):
        i = keep[r]
        for p in range(owner.shape[0]):
            if owner[p] == i:
                order[c] = p
                mapped[c] = r
                c += 1
    return c


@nb.njit(cache=True, nogil=True)
def _uses_every_index(owner: IntArray) -> bool:
    """Whether the non-empty ``owner`` has no negative entry and uses every ``0..max``."""
    top = 0
    for i in owner:
        if i < 0:
            return False
        top = max(top, i)
    used = np.zeros(top + 1, dtype=np.bool_)
    for i in owner:
        used[i] = True
    return bool(used.all())
