"""Collision kernels of the Frenet planner: the occupancy polygons prepared for the check
(unit edge normals, centroids, per-obstacle bounding circles), a cache of prepared occupancies,
and the compiled collision and clearance pass over candidate poses. The prepared occupancy is
an argument of every kernel.
"""

from __future__ import annotations

from dataclasses import dataclass

import numba
import numpy as np
from numpy.typing import NDArray

from safe_tube_env.geometry.kernels.separation import axis_separates
from safe_tube_env.prediction import Occupancy

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]

__all__ = [
    "EMPTY_OCCUPANCY",
    "OccupancyArrays",
    "OccupancyCache",
    "collision_and_clearance",
    "occupancy_arrays",
]


@dataclass(frozen=True)
class OccupancyArrays:
    """Occupancy polygons prepared for :func:`collision_and_clearance` (see its parameters)."""

    polygons: FloatArray
    normals: FloatArray
    centres: FloatArray
    radii: FloatArray
    group_start: NDArray[np.int64]
    group_centre: FloatArray
    group_radius: FloatArray
    group_spread: FloatArray


def _empty_occupancy_arrays() -> OccupancyArrays:
    z = np.zeros
    return OccupancyArrays(
        z((0, 0, 4, 2)), z((0, 0, 4, 2)), z((0, 0, 2)), z((0, 0)),
        z((0, 1), dtype=np.int64), z((0, 0, 2)), z((0, 0)), z((0, 0)),
    )  # fmt: skip


EMPTY_OCCUPANCY = _empty_occupancy_arrays()


class OccupancyCache:
    """Prepared arrays of the most recently used occupancies (the safety shield checks several
    plans against the same prediction per step).

    Keyed on the identity of the :class:`~safe_tube_env.prediction.Occupancy` and of its
    ``polygons`` and ``owner`` arrays: the occupancy and its two arrays are held, so their ids
    cannot be reused while cached. An occupancy is treated as immutable, so its arrays must not
    be modified in place after a plan used it. The contents are not pickled or copied (a copy
    starts empty).

    Parameters
    ----------
    size : int, optional
        Number of occupancies kept (default 4).

    Attributes
    ----------
    entries : list of tuple
        ``(occupancy, its polygons, its owner, arrays)``, newest first.
    """

    def __init__(self, size: int = 4) -> None:
        self.size = int(size)
        self.entries: list[tuple[Occupancy, FloatArray, NDArray[np.int64], OccupancyArrays]] = []

    def __getstate__(self) -> dict[str, int]:
        return {"size": self.size}

    def __setstate__(self, state: dict[str, int]) -> None:
        self.__init__(state["size"])  # type: ignore[misc]

    def lookup(self, occupancy: Occupancy) -> tuple[Occupancy, OccupancyArrays] | None:
        """The cached entry ``(occupancy, arrays)`` of ``occupancy``, or None."""
        for entry in self.entries:
            if entry[0] is occupancy and entry[1] is occupancy.polygons:
                if entry[2] is occupancy.owner:
                    return entry[0], entry[3]
        return None

    def insert(self, occupancy: Occupancy, arrays: OccupancyArrays) -> None:
        """Keep ``arrays`` as the prepared arrays of ``occupancy`` (dropping the oldest)."""
        owner = occupancy.owner
        assert owner is not None  # set by Occupancy.__post_init__
        self.entries.insert(0, (occupancy, occupancy.polygons, owner, arrays))
        del self.entries[self.size :]


def occupancy_arrays(
    occupancy: Occupancy | None, dt: float, cache: OccupancyCache | None = None
) -> OccupancyArrays:
    """Polygons, unit edge normals, centroids, radii and per-obstacle groups of an occupancy.

    Within each step, a polygon equal to the previous one of the same obstacle is dropped (the
    long-term particle footprint is repeated on all of an obstacle's ``splits`` slots), and the
    remaining ones are sorted by obstacle: group ``g`` of step ``k + 1`` is
    ``polygons[k, group_start[k, g]:group_start[k, g + 1]]``, the rest of the row is padding.
    Each group gets a bounding circle (``group_centre``, ``group_radius``: it contains all the
    group's vertices) and ``group_spread``, the largest distance of a polygon centroid to
    ``group_centre``. Empty arrays if there is no occupancy.

    Parameters
    ----------
    occupancy : Occupancy or None
        Predicted occupancy with steps of ``dt``.
    dt : float
        The planner's step, s.
    cache : OccupancyCache, optional
        Where the result is looked up and kept (none: prepared afresh).

    Returns
    -------
    OccupancyArrays
        Shared between calls with a cache: must not be modified.

    Raises
    ------
    ValueError
        If the occupancy's step differs from ``dt``.
    """
    if occupancy is None:
        return EMPTY_OCCUPANCY
    poly = occupancy.polygons
    owner = occupancy.owner
    hit = cache.lookup(occupancy) if cache is not None else None
    if hit is not None and abs(occupancy.dt - dt) <= 1e-9:
        return hit[1]
    if poly.shape[0] == 0 or poly.shape[1] == 0:
        return EMPTY_OCCUPANCY
    if abs(occupancy.dt - dt) > 1e-9:
        raise ValueError(
            f"occupancy step {occupancy.dt} s differs from the planner step {dt} s; "
            "predict with the planner's dt"
        )
    assert owner is not None  # set by Occupancy.__post_init__
    arr = OccupancyArrays(*_prepare_occupancy_unsorted(poly, np.asarray(owner, dtype=np.int64)))
    if cache is not None:
        cache.insert(occupancy, arr)
    return arr


@numba.njit(cache=True, nogil=True)
def _prepare_occupancy_unsorted(
    polygons: FloatArray, owner: NDArray[np.int64]
) -> tuple[
    FloatArray,
    FloatArray,
    FloatArray,
    FloatArray,
    NDArray[np.int64],
    FloatArray,
    FloatArray,
    FloatArray,
]:
    """:func:`_prepare_occupancy` of polygons in any owner order (stably sorted by owner here).

    Parameters
    ----------
    polygons : ndarray, shape (K, n_polygons, 4, 2)
        Occupancy polygons (``n_polygons >= 1``).
    owner : ndarray of int64, shape (n_polygons,)
        Obstacle index of each polygon, ``0..n_obs-1``.
    """
    n_steps, n_poly = polygons.shape[0], polygons.shape[1]
    n_obs = owner.max() + 1
    grouped = True
    for p in range(1, n_poly):
        if owner[p] < owner[p - 1]:
            grouped = False
            break
    if grouped:  # already sorted by owner (as predict makes it): no copy needed
        return _prepare_occupancy(np.ascontiguousarray(polygons), owner, n_obs)
    # stable counting sort by owner (== np.argsort(owner, kind="stable"))
    count = np.zeros(n_obs + 1, dtype=np.int64)
    for p in range(n_poly):
        count[owner[p] + 1] += 1
    for g in range(n_obs):
        count[g + 1] += count[g]
    order = np.empty(n_poly, dtype=np.int64)
    for p in range(n_poly):
        order[count[owner[p]]] = p
        count[owner[p]] += 1
    poly = np.empty((n_steps, n_poly, 4, 2))
    sorted_owner = np.empty(n_poly, dtype=np.int64)
    for q in range(n_poly):
        sorted_owner[q] = owner[order[q]]
    for k in range(n_steps):
        for q in range(n_poly):
            p = order[q]
            for v in range(4):
                poly[k, q, v, 0] = polygons[k, p, v, 0]
                poly[k, q, v, 1] = polygons[k, p, v, 1]
    return _prepare_occupancy(poly, sorted_owner, n_obs)


@numba.njit(cache=True, nogil=True)
def _prepare_occupancy(
    polygons: FloatArray, owner: NDArray[np.int64], n_obs: int
) -> tuple[
    FloatArray,
    FloatArray,
    FloatArray,
    FloatArray,
    NDArray[np.int64],
    FloatArray,
    FloatArray,
    FloatArray,
]:
    """Compiled body of :func:`occupancy_arrays` (``owner`` sorted, every index present)."""
    n_steps, n_poly = polygons.shape[0], polygons.shape[1]
    poly = np.zeros((n_steps, n_poly, 4, 2))
    normals = np.zeros((n_steps, n_poly, 4, 2))
    centres = np.zeros((n_steps, n_poly, 2))
    radii = np.zeros((n_steps, n_poly))
    group_start = np.zeros((n_steps, n_obs + 1), dtype=np.int64)
    group_centre = np.zeros((n_steps, n_obs, 2))
    group_radius = np.zeros((n_steps, n_obs))
    group_spread = np.zeros((n_steps, n_obs))
    for k in range(n_steps):
        q = 0  # kept polygons so far
        for p in range(n_poly):
            g = owner[p]
            if p > 0 and owner[p - 1] == g:
                same = True
                for v in range(4):
                    for d in range(2):
                        if polygons[k, p, v, d] != polygons[k, p - 1, v, d]:
                            same = False
                            break
                    if not same:
                        break
                if same:
                    continue
            cx = 0.0
            cy = 0.0
            for v in range(4):
                poly[k, q, v, 0] = polygons[k, p, v, 0]
                poly[k, q, v, 1] = polygons[k, p, v, 1]
                cx += 0.25 * polygons[k, p, v, 0]
                cy += 0.25 * polygons[k, p, v, 1]
            r = 0.0
            for v in range(4):
                w = (v + 1) % 4
                ex = polygons[k, p, w, 0] - polygons[k, p, v, 0]
                ey = polygons[k, p, w, 1] - polygons[k, p, v, 1]
                norm = np.sqrt(ex * ex + ey * ey)
                if norm <= 0.0:
                    norm = 1.0
                normals[k, q, v, 0] = -ey / norm
                normals[k, q, v, 1] = ex / norm
                dx = polygons[k, p, v, 0] - cx
                dy = polygons[k, p, v, 1] - cy
                r = max(r, np.sqrt(dx * dx + dy * dy))
            centres[k, q, 0] = cx
            centres[k, q, 1] = cy
            radii[k, q] = r
            group_start[k, g + 1] = q + 1
            q += 1
        for g in range(n_obs):  # groups of obstacles without a polygon are empty
            group_start[k, g + 1] = max(group_start[k, g + 1], group_start[k, g])
            lo, hi = group_start[k, g], group_start[k, g + 1]
            if hi == lo:
                continue
            gx = 0.0
            gy = 0.0
            for o in range(lo, hi):
                gx += centres[k, o, 0] / (hi - lo)
                gy += centres[k, o, 1] / (hi - lo)
            spread = 0.0
            reach = 0.0
            for o in range(lo, hi):
                dx = centres[k, o, 0] - gx
                dy = centres[k, o, 1] - gy
                dist = np.sqrt(dx * dx + dy * dy)
                spread = max(spread, dist)
                reach = max(reach, dist + radii[k, o])
            group_centre[k, g, 0] = gx
            group_centre[k, g, 1] = gy
            group_spread[k, g] = spread
            group_radius[k, g] = reach
    return poly, normals, centres, radii, group_start, group_centre, group_radius, group_spread


# ------------------------------------------------------------------- compiled collision kernel
@numba.njit(cache=True, nogil=True)
def _rect_separated(
    cx: float,
    cy: float,
    c: float,
    s: float,
    hl: float,
    hw: float,
    poly: FloatArray,
    normals: FloatArray,
    margin: float,
) -> bool:
    """SAT: is the oriented rectangle separated (by more than ``margin``) from the quad?"""
    rect = np.empty((4, 2))
    sl = (1.0, 1.0, -1.0, -1.0)
    sw = (-1.0, 1.0, 1.0, -1.0)
    for i in range(4):
        dx = sl[i] * hl
        dy = sw[i] * hw
        rect[i, 0] = cx + dx * c - dy * s
        rect[i, 1] = cy + dx * s + dy * c
    # axes of the rectangle: (c, s) and (-s, c); of the quad: its unit edge normals
    if axis_separates(rect, poly, c, s, margin) or axis_separates(rect, poly, -s, c, margin):
        return True
    for e in range(4):
        if axis_separates(rect, poly, normals[e, 0], normals[e, 1], margin):
            return True
    return False


@numba.njit(cache=True, nogil=True)
def collision_and_clearance(
    x: FloatArray,
    y: FloatArray,
    theta: FloatArray,
    active: BoolArray,
    half_length: float,
    half_width: float,
    polygons: FloatArray,
    normals: FloatArray,
    centres: FloatArray,
    radii: FloatArray,
    group_start: NDArray[np.int64],
    group_centre: FloatArray,
    group_radius: FloatArray,
    group_spread: FloatArray,
    margin: float,
    dist_floor: float,
) -> tuple[BoolArray, FloatArray]:
    """Collision flags and the inverse-distance obstacle cost of candidate trajectories.

    The ego footprint at planner time ``t_k`` (``k >= 1``) is tested against the occupancy
    polygons of steps ``k`` and ``k + 1`` (the two step intervals that contain ``t_k``): a
    bounding-circle prefilter per obstacle (group), then per polygon, then exact SAT on the close
    pairs. The arrays come from :func:`occupancy_arrays`.

    Parameters
    ----------
    x, y, theta : ndarray, shape (n, N + 1)
        Candidate poses at ``t_0..t_N``.
    active : ndarray of bool, shape (n,)
        Candidates to check (others get ``False`` and cost 0).
    half_length, half_width : float
        Half ego size, m.
    polygons : ndarray, shape (K, m, 4, 2)
        Occupancy polygons per step, grouped by obstacle.
    normals : ndarray, shape (K, m, 4, 2)
        Their unit edge normals.
    centres : ndarray, shape (K, m, 2)
        Vertex centroids.
    radii : ndarray, shape (K, m)
        Largest centroid-vertex distances.
    group_start : ndarray of int64, shape (K, G + 1)
        Group ``g`` of step ``k + 1`` is ``polygons[k, group_start[k, g]:group_start[k, g + 1]]``.
    group_centre : ndarray, shape (K, G, 2)
        Centre of a circle containing the group's polygons, m.
    group_radius : ndarray, shape (K, G)
        Its radius, m.
    group_spread : ndarray, shape (K, G)
        Largest distance of a group polygon's centroid to ``group_centre``, m.
    margin : float
        Extra clearance, m.
    dist_floor : float
        Lower clip of the centre distance in the inverse-distance cost, m.

    Returns
    -------
    collide : ndarray of bool, shape (n,)
    s_obs : ndarray, shape (n,)
        ``sum_k 1 / max(dist_k, dist_floor)`` with ``dist_k`` the distance from the ego centre to
        the nearest occupancy-polygon centroid of step ``k`` (0 without obstacles; for a
        colliding candidate, the partial sum up to its first collision).
    """
    n, n_t = x.shape
    n_steps = polygons.shape[0]
    n_groups = group_start.shape[1] - 1
    r_ego = np.sqrt(half_length * half_length + half_width * half_width)
    collide = np.zeros(n, dtype=np.bool_)
    s_obs = np.zeros(n)
    for i in range(n):
        if not active[i]:
            continue
        total = 0.0
        hit = False
        for k in range(1, n_t):
            cx = x[i, k]
            cy = y[i, k]
            c = np.cos(theta[i, k])
            s = np.sin(theta[i, k])
            if k <= n_steps and n_groups > 0:
                best = np.inf  # nearest centroid distance
                for g in range(n_groups):
                    gx = cx - group_centre[k - 1, g, 0]
                    gy = cy - group_centre[k - 1, g, 1]
                    if np.sqrt(gx * gx + gy * gy) - group_spread[k - 1, g] >= best:
                        continue  # no centroid of this group is nearer
                    for o in range(group_start[k - 1, g], group_start[k - 1, g + 1]):
                        dx = cx - centres[k - 1, o, 0]
                        dy = cy - centres[k - 1, o, 1]
                        best = min(best, np.sqrt(dx * dx + dy * dy))
                total += 1.0 / max(best, dist_floor)
            for j in (k - 1, k):  # 0-based indices of steps k and k + 1
                if j >= n_steps:
                    continue
                for g in range(n_groups):
                    gx = cx - group_centre[j, g, 0]
                    gy = cy - group_centre[j, g, 1]
                    reach = r_ego + group_radius[j, g] + margin
                    if gx * gx + gy * gy > reach * reach:
                        continue
                    for o in range(group_start[j, g], group_start[j, g + 1]):
                        dx = cx - centres[j, o, 0]
                        dy = cy - centres[j, o, 1]
                        reach = r_ego + radii[j, o] + margin
                        if dx * dx + dy * dy > reach * reach:
                            continue
                        if not _rect_separated(
                            cx, cy, c, s, half_length, half_width, polygons[j, o], normals[j, o],
                            margin,
                        ):  # fmt: skip
                            hit = True
                            break
                    if hit:
                        break
                if hit:
                    break
            if hit:
                break
        collide[i] = hit
        s_obs[i] = total
    return collide, s_obs
