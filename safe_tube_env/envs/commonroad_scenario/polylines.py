"""Polyline geometry of lanelet maps and the pure-pursuit fit of a reference line to a centre line.

Imports no gymnasium.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from safe_tube_env.road.reference_line import ReferenceLine, Segment

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]

__all__ = [
    "FIT_LOOKAHEAD",
    "FIT_STEP",
    "crop_polyline",
    "fit_reference_line",
    "join_polylines",
    "points_in_polygon",
    "polyline_heading",
    "polyline_length",
    "wrap_angle",
]

FIT_STEP = 1.0
"""Arc length of each fitted reference segment, m."""
FIT_LOOKAHEAD = 3.0
"""Pure-pursuit look-ahead distance of the reference fit, m."""


def points_in_polygon(points: FloatArray, polygon: FloatArray, tol: float = 1e-9) -> BoolArray:
    """Even-odd test of points against a simple polygon; points within ``tol`` of an edge count
    as inside.

    Parameters
    ----------
    points : ndarray, shape (n, 2)
    polygon : ndarray, shape (k, 2)
        Vertices in order (closed implicitly), m.
    tol : float
        Boundary tolerance, m.

    Returns
    -------
    ndarray of bool, shape (n,)
    """
    p = np.asarray(points, dtype=float).reshape(-1, 2)
    a = np.asarray(polygon, dtype=float)
    b = np.roll(a, -1, axis=0)
    px, py = p[:, 0:1], p[:, 1:2]
    ax, ay, bx, by = a[:, 0], a[:, 1], b[:, 0], b[:, 1]
    crosses = (ay > py) != (by > py)
    with np.errstate(divide="ignore", invalid="ignore"):
        x_at = ax + (py - ay) * (bx - ax) / (by - ay)
    inside = np.sum(crosses & (px < x_at), axis=1) % 2 == 1
    ex, ey = bx - ax, by - ay
    den = ex * ex + ey * ey
    t = np.clip(((px - ax) * ex + (py - ay) * ey) / np.where(den > 0.0, den, 1.0), 0.0, 1.0)
    dist2 = (ax + t * ex - px) ** 2 + (ay + t * ey - py) ** 2
    return np.asarray(inside | np.any(dist2 <= tol * tol, axis=1))


def polyline_heading(line: FloatArray, point: FloatArray) -> float:
    """Direction of the polyline's piece nearest to ``point``.

    Parameters
    ----------
    line : ndarray, shape (n, 2)
        Polyline, m (n >= 2).
    point : ndarray, shape (2,)
        m.

    Returns
    -------
    float
        rad.
    """
    a, b = line[:-1], line[1:]
    e = b - a
    den = np.maximum(np.sum(e * e, axis=1), 1e-12)
    t = np.clip(np.sum((point - a) * e, axis=1) / den, 0.0, 1.0)
    d2 = np.sum((a + t[:, None] * e - point) ** 2, axis=1)
    j = int(np.argmin(d2))
    return math.atan2(float(e[j, 1]), float(e[j, 0]))


def wrap_angle(angle: float) -> float:
    """An angle wrapped to ``[-pi, pi)``.

    Parameters
    ----------
    angle : float
        rad.

    Returns
    -------
    float
        rad.
    """
    return (angle + math.pi) % (2.0 * math.pi) - math.pi


def polyline_length(line: FloatArray) -> float:
    """Length of a polyline.

    Parameters
    ----------
    line : ndarray, shape (n, 2)
        m.

    Returns
    -------
    float
        m.
    """
    return float(np.sum(np.hypot(*np.diff(line, axis=0).T)))


def join_polylines(lines: list[FloatArray]) -> FloatArray:
    """Consecutive polylines joined into one.

    A line that starts where the previous one ends (within 1e-6 m) drops its first point, and
    repeated points (within 1e-6 m) are removed.

    Parameters
    ----------
    lines : list of ndarray, shape (n_i, 2)
        m, in order (at least one).

    Returns
    -------
    ndarray, shape (n, 2)
    """
    out = [lines[0]]
    for ln in lines[1:]:
        out.append(ln[1:] if np.hypot(*(ln[0] - out[-1][-1])) < 1e-6 else ln)
    pts = np.concatenate(out)
    keep = np.concatenate(([True], np.hypot(*np.diff(pts, axis=0).T) > 1e-6))
    return np.asarray(pts[keep], dtype=float)


def crop_polyline(line: FloatArray, point: FloatArray, behind: float, ahead: float) -> FloatArray:
    """The part of a polyline from ``behind`` m before to ``ahead`` m after the point nearest
    to ``point`` (arc length).

    Parameters
    ----------
    line : ndarray, shape (n, 2)
        m.
    point : ndarray, shape (2,)
        m.
    behind, ahead : float
        Arc lengths kept before and after the nearest point, m (clipped to the line's ends).

    Returns
    -------
    ndarray, shape (m, 2)
    """
    seg = np.hypot(*np.diff(line, axis=0).T)
    s = np.concatenate(([0.0], np.cumsum(seg)))
    dense = _resample(line, 0.25)
    s_d = np.linspace(0.0, s[-1], len(dense))
    j = int(np.argmin(np.hypot(*(dense - point).T)))
    lo, hi = max(0.0, s_d[j] - behind), min(s[-1], s_d[j] + ahead)
    inner = (s > lo) & (s < hi)
    q = np.concatenate(([lo], s[inner], [hi]))
    return np.column_stack((np.interp(q, s, line[:, 0]), np.interp(q, s, line[:, 1])))


def _resample(line: FloatArray, ds: float) -> FloatArray:
    seg = np.hypot(*np.diff(line, axis=0).T)
    s = np.concatenate(([0.0], np.cumsum(seg)))
    n = max(2, math.ceil(s[-1] / ds) + 1)
    q = np.linspace(0.0, s[-1], n)
    return np.column_stack((np.interp(q, s, line[:, 0]), np.interp(q, s, line[:, 1])))


def fit_reference_line(
    centre: FloatArray, step: float = FIT_STEP, lookahead: float = FIT_LOOKAHEAD
) -> tuple[ReferenceLine, float]:
    """A G1 chain of arcs following a polyline (pure pursuit).

    From the polyline's start, heading along its first piece, each arc of length ``step`` has the
    curvature ``2 sin(alpha) / l`` that would reach the polyline point ``lookahead`` m (arc
    length) ahead of the current projection (``alpha`` its bearing, ``l`` its distance).

    Parameters
    ----------
    centre : ndarray, shape (n, 2)
        Polyline, m.
    step, lookahead : float
        Segment length and look-ahead distance, m.

    Returns
    -------
    ReferenceLine
    float
        Largest distance from a polyline point (resampled every 0.5 m, away from the last
        look-ahead) to the fitted line, m.
    """
    dense = _resample(centre, 0.25)
    seg = np.hypot(*np.diff(dense, axis=0).T)
    s_d = np.concatenate(([0.0], np.cumsum(seg)))
    total = float(s_d[-1])
    x, y = float(dense[0, 0]), float(dense[0, 1])
    th = math.atan2(float(dense[1, 1] - dense[0, 1]), float(dense[1, 0] - dense[0, 0]))
    start = (x, y, th)
    segments: list[Segment] = []
    s_proj = 0.0
    n = max(1, math.ceil(total / step))
    for _ in range(n):
        s_t = min(total, s_proj + lookahead)
        tx = float(np.interp(s_t, s_d, dense[:, 0]))
        ty = float(np.interp(s_t, s_d, dense[:, 1]))
        dx, dy = tx - x, ty - y
        dist = math.hypot(dx, dy)
        alpha = wrap_angle(math.atan2(dy, dx) - th) if dist > 1e-9 else 0.0
        kappa = 2.0 * math.sin(alpha) / max(dist, 1e-6)
        kappa = float(np.clip(kappa, -0.5, 0.5))
        segments.append(Segment(step, kappa))
        half = 0.5 * kappa * step
        r = step * (math.sin(half) / half if half != 0.0 else 1.0)
        x += r * math.cos(th + half)
        y += r * math.sin(th + half)
        th += kappa * step
        s_proj += step
    ref = ReferenceLine(segments, start)
    check = dense[s_d <= total - lookahead]
    err = float(np.max(np.abs(ref.to_frenet(check)[1]))) if len(check) else 0.0
    return ref, err
