"""The road of a CommonRoad route: the reference line, the true drivable area and the band.

Imports no gymnasium.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from safe_tube_env.envs.commonroad_scenario.polylines import points_in_polygon
from safe_tube_env.road.commonroad import Lanelet
from safe_tube_env.road.reference_line import ReferenceLine, Road

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]

__all__ = ["APRON", "LaneletRoad", "drivable_band", "entry_apron"]

_BAND_DS = 1.0
_BAND_DD = 0.05
_BAND_REACH = 20.0


@dataclass(frozen=True, eq=False)
class LaneletRoad(Road):
    """A road from a lanelet map: the route's reference line with an inner constant band.

    Parameters
    ----------
    band : tuple of 2 floats
        ``(d_min, d_max)``, the drivable Frenet band the controllers see, m.
    outlines : tuple of ndarray
        Outline polygons (k, 2) of the route's lanelets, m: their union is the true drivable area.
    route : tuple of int
        Lanelet ids of the route (start first).
    lanelets : tuple of int
        Ids of the lanelets whose outlines are ``outlines`` (the route's corridor).
    """

    band: tuple[float, float] = (-2.0, 2.0)
    outlines: tuple[FloatArray, ...] = field(default=(), repr=False)
    route: tuple[int, ...] = ()
    lanelets: tuple[int, ...] = ()

    @property
    def d_min(self) -> float:
        """Right edge of the band the controllers see, m."""
        return float(self.band[0])

    @property
    def d_max(self) -> float:
        """Left edge of the band the controllers see, m."""
        return float(self.band[1])

    def in_area(self, points: FloatArray) -> BoolArray:
        """Whether each point (n, 2) lies in the union of the route lanelets (true area)."""
        pts = np.asarray(points, dtype=float).reshape(-1, 2)
        inside = np.zeros(len(pts), dtype=bool)
        for poly in self.outlines:
            inside |= points_in_polygon(pts, poly, tol=1e-6)
        return inside

    def is_on_road(self, corners: FloatArray) -> BoolArray:  # type: ignore[override]
        """Whether every corner of each footprint (..., k, 2) lies in the route lanelets' union."""
        c = np.asarray(corners, dtype=float)
        ok = self.in_area(c.reshape(-1, 2)).reshape(c.shape[:-1])
        return np.asarray(np.all(ok, axis=-1))


APRON = 10.0
"""Length of the apron added before a corridor lanelet without predecessors, m: the map's start
is not a road edge (an ego whose centre starts on the first lanelet has its rear half before
it)."""


def entry_apron(ll: Lanelet) -> FloatArray:
    """Quadrilateral extending a lanelet backward by :data:`APRON` m along its first pieces.

    Parameters
    ----------
    ll : Lanelet

    Returns
    -------
    ndarray, shape (4, 2)
        Its vertices: the lanelet's first left and right bound points and their backward
        extensions, m.
    """

    def back(line: FloatArray) -> FloatArray:
        e = line[1] - line[0]
        return np.asarray(line[0] - APRON * e / max(float(np.hypot(*e)), 1e-9), dtype=float)

    return np.array([ll.left[0], back(ll.left), back(ll.right), ll.right[0]])


def drivable_band(
    ref: ReferenceLine, outlines: tuple[FloatArray, ...], s0: float, s1: float
) -> tuple[float, float]:
    """Widest constant Frenet band around ``d = 0`` inside the union of ``outlines`` on [s0, s1].

    Sampled every 1 m in arc length and every 0.05 m laterally, out to 20 m on each side: an
    inner approximation of the union.

    Parameters
    ----------
    ref : ReferenceLine
    outlines : tuple of ndarray
        Outline polygons (k, 2), m.
    s0, s1 : float
        Arc-length interval, m.

    Returns
    -------
    tuple of 2 floats
        ``(d_min, d_max)``, m.

    Raises
    ------
    ValueError
        If the reference line itself leaves the union somewhere on the interval.
    """
    s = np.arange(s0, s1 + 1e-9, _BAND_DS)
    d = np.arange(-_BAND_REACH, _BAND_REACH + 1e-9, _BAND_DD)
    S, D = np.meshgrid(s, d, indexing="ij")
    x, y, _ = ref.frenet_to_cartesian(S, D)
    pts = np.column_stack((x.ravel(), y.ravel()))
    inside = np.zeros(len(pts), dtype=bool)
    lo_p, hi_p = pts.min(axis=0), pts.max(axis=0)
    for poly in outlines:
        if np.any(poly.max(axis=0) < lo_p) or np.any(poly.min(axis=0) > hi_p):
            continue
        box = np.all((pts >= poly.min(axis=0) - 1e-6) & (pts <= poly.max(axis=0) + 1e-6), axis=1)
        idx = np.flatnonzero(box & ~inside)
        if len(idx):
            inside[idx] |= points_in_polygon(pts[idx], poly, tol=1e-6)
    grid = inside.reshape(S.shape)
    j0 = int(np.argmin(np.abs(d)))
    lo, hi = -_BAND_REACH, _BAND_REACH
    for row in grid:
        if not row[j0]:
            raise ValueError("the reference line leaves the route lanelets")
        out_r = np.flatnonzero(~row[:j0])
        out_l = np.flatnonzero(~row[j0:])
        lo = max(lo, float(d[out_r[-1] + 1]) if len(out_r) else -_BAND_REACH)
        hi = min(hi, float(d[j0 + out_l[0] - 1]) if len(out_l) else _BAND_REACH)
    return lo, hi
