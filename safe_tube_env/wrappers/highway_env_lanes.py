"""highway-env lanes as the project's reference lines (straight and circular segments).

:class:`~safe_tube_env.road.reference_line.ReferenceLine` is a G1 chain of constant-curvature
segments. highway-env's lane classes map onto it as follows (``tol`` is the largest distance of
a point of highway-env's centre line, ``lane.position(s, 0)``, from the reference line, m):

* :class:`StraightLane`: one straight segment, exact (rounding only); the arc length is
  highway-env's longitudinal coordinate.
* :class:`CircularLane`: one arc of curvature ``direction / radius`` (highway-env's
  ``clockwise=True`` turns left in the x-right, y-up frame of the maths: the heading grows),
  exact; the arc length is the longitudinal coordinate, and highway-env's lateral coordinate is
  the Frenet ``d`` (positive left) of both.
* :class:`SineLane`: a biarc spline. The centre line ``start + l e + A sin(omega l + phi) n`` is
  sampled at ``n + 1`` equally spaced ``l`` with its exact tangent (the angle
  ``heading + atan(A omega cos(omega l + phi))``, highway-env's ``heading_at``); each interval gets
  the biarc through both samples with both tangents and the joint tangent
  ``2 alpha - (theta_0 + theta_1) / 2`` (``alpha`` the chord angle; a circle is reproduced
  exactly). The biarc error falls as ``h^3`` with the sample spacing ``h``; ``n`` is doubled until
  the error measured on a dense grid is below ``tol``. highway-env's longitudinal coordinate of a
  sine lane is the distance along its straight axis, not the arc length, so only the curve (not
  its parametrization) is matched.
* :class:`PolyLaneFixedWidth` / :class:`PolyLane`: highway-env's centre line is the polyline
  through ``lane_points`` (``LinearSpline2D`` interpolates linearly in arc length). A G1 chain
  cannot have corners, so each corner of turn ``Delta`` is rounded with the fillet arc whose
  distance from the corner is ``tol / 2``: radius ``r = (tol / 2) / (sec(Delta / 2) - 1)``, cut
  ``r tan(|Delta| / 2)`` from both adjacent pieces (at most a third of the shorter one). The
  fillets of sharp corners have a large curvature (``Delta² / (4 tol)`` for small ``Delta``); the
  Frenet planner then rejects candidates through such a corner, as a car could not drive the
  polyline either. No environment of the supported set uses poly lanes.

A route (a sequence of highway-env lanes, each starting where the previous ends) becomes one
reference line: the segments of every lane in order, starting at the first lane's start pose.
:func:`route_to_reference_line` checks each join; where highway-env's lanes do not meet (the
racetrack's do not: gaps up to 1.2 m, kinks up to 4 degrees), a short biarc bridges into the
next lane (beyond the end of a route the reference continues as a straight tangent).

Imports highway-env's lane classes only (no environment).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
from highway_env.road.lane import (
    AbstractLane,
    CircularLane,
    PolyLaneFixedWidth,
    SineLane,
    StraightLane,
)
from numpy.typing import NDArray

from safe_tube_env.road.reference_line import ReferenceLine, Segment

FloatArray = NDArray[np.float64]

__all__ = [
    "LANE_CLASSES",
    "lane_segments",
    "lane_start_pose",
    "lane_to_reference_line",
    "route_to_reference_line",
]

LANE_CLASSES: tuple[type, ...] = (StraightLane, CircularLane, SineLane, PolyLaneFixedWidth)
"""The highway-env lane classes that convert (``PolyLane`` is a ``PolyLaneFixedWidth``)."""

_MIN_LEN = 1e-9  # m; shorter pieces are dropped (Segment needs a positive length)


def _wrap(a: float) -> float:
    return (a + math.pi) % (2.0 * math.pi) - math.pi


def lane_start_pose(lane: AbstractLane) -> tuple[float, float, float]:
    """Start pose ``(x, y, theta)`` (m, m, rad) of a highway-env lane's centre line."""
    if isinstance(lane, PolyLaneFixedWidth):
        pts = _poly_points(lane)
        d = pts[1] - pts[0]
        return float(pts[0, 0]), float(pts[0, 1]), math.atan2(float(d[1]), float(d[0]))
    p = np.asarray(lane.position(0.0, 0.0), dtype=float)
    return float(p[0]), float(p[1]), float(lane.heading_at(0.0))


def _arc_end(
    x: float, y: float, th: float, length: float, kappa: float
) -> tuple[float, float, float]:
    """End pose of an arc (the reference line's branch-free formula)."""
    half = 0.5 * kappa * length
    r = length * (math.sin(half) / half if half != 0.0 else 1.0)
    return x + r * math.cos(th + half), y + r * math.sin(th + half), th + kappa * length


def _arc_to(p0: FloatArray, th0: float, p1: FloatArray) -> tuple[float, float]:
    """Length and curvature of the arc from ``p0`` with tangent angle ``th0`` through ``p1``."""
    d = p1 - p0
    c = float(math.hypot(d[0], d[1]))
    if c < _MIN_LEN:
        return 0.0, 0.0
    half = _wrap(math.atan2(float(d[1]), float(d[0])) - th0)  # half the turning angle
    length = c if half == 0.0 else c * half / math.sin(half)
    return length, 2.0 * half / length


def _biarc(p0: FloatArray, th0: float, p1: FloatArray, th1: float) -> list[tuple[float, float]]:
    """Two arcs ``(length, curvature)`` from pose ``(p0, th0)`` to ``(p1, th1)`` (G1 at both).

    The equal-tangent biarc: control points ``q0 = p0 + e t0`` and ``q1 = p1 - e t1`` with
    ``|q1 - q0| = 2 e``, joint ``(q0 + q1) / 2`` with tangent along ``q1 - q0``; ``e > 0``
    always exists (the positive root of ``2 (1 - t0.t1) e² + 2 (v.(t0 + t1)) e - v.v = 0``,
    ``v = p1 - p0``). It reproduces a circular arc exactly (by symmetry).
    """
    t0 = np.array([math.cos(th0), math.sin(th0)])
    t1 = np.array([math.cos(th1), math.sin(th1)])
    v = p1 - p0
    vv = float(v @ v)
    if vv < _MIN_LEN * _MIN_LEN:
        return []
    vt = float(v @ (t0 + t1))
    a = 2.0 * (1.0 - float(t0 @ t1))
    root = math.sqrt(max(vt * vt + a * vv, 0.0))
    # e = (-vt + root) / a, in the form that stays accurate as a -> 0
    e = vv / (vt + root) if vt + root > 1e-12 else math.sqrt(vv) / 2.0
    q0 = p0 + e * t0
    q1 = p1 - e * t1
    joint = 0.5 * (q0 + q1)
    dj = q1 - q0
    thj = math.atan2(float(dj[1]), float(dj[0])) if float(dj @ dj) > 0.0 else th0
    out = []
    for pa, ta, pb in ((p0, th0, joint), (joint, thj, p1)):
        length, kappa = _arc_to(pa, ta, pb)
        if length >= _MIN_LEN:
            out.append((length, kappa))
    return out


def _sine_samples(lane: SineLane, n: int) -> tuple[FloatArray, FloatArray]:
    lon = np.linspace(0.0, float(lane.length), n + 1)
    pts = np.array([lane.position(float(s), 0.0) for s in lon], dtype=float)
    th = np.array([float(lane.heading_at(float(s))) for s in lon])
    return pts, th


def _chain_error(
    segs: Sequence[Segment], start: tuple[float, float, float], pts: FloatArray
) -> float:
    ref = ReferenceLine(segs, start)
    _, d = ref.to_frenet(pts)
    return float(np.max(np.abs(d)))


def _sine_segments(lane: SineLane, tol: float) -> list[Segment]:
    dense = np.array(
        [lane.position(float(s), 0.0) for s in np.linspace(0.0, float(lane.length), 2001)]
    )
    start = lane_start_pose(lane)
    n = max(1, math.ceil(float(lane.length) / 4.0))
    while True:
        pts, th = _sine_samples(lane, n)
        segs: list[Segment] = []
        for i in range(n):
            segs.extend(
                Segment(length, kappa)
                for length, kappa in _biarc(pts[i], th[i], pts[i + 1], th[i + 1])
            )
        if _chain_error(segs, start, dense) <= tol or n >= 2**16:
            return segs
        n *= 2


def _interp_knots(f: object) -> tuple[FloatArray, FloatArray]:
    """The knots ``(x, y)`` of a highway-env ``numpy_interp1d`` interpolator (its closure)."""
    code = f.__code__  # type: ignore[attr-defined]
    cells = f.__closure__  # type: ignore[attr-defined]
    free = dict(zip(code.co_freevars, (c.cell_contents for c in cells), strict=True))
    return np.asarray(free["x"], dtype=float), np.asarray(free["y"], dtype=float)


def _poly_points(lane: PolyLaneFixedWidth) -> FloatArray:
    """The vertices of a poly lane's centre polyline (its ``lane_points``), shape (m, 2).

    ``LinearSpline2D`` interpolates ``x(s)`` and ``y(s)`` linearly between the lane points, at
    their cumulative arc lengths; the points are the knots of those two interpolators.
    """
    _, xs = _interp_knots(lane.curve.x_curve)
    _, ys = _interp_knots(lane.curve.y_curve)
    pts = np.column_stack((xs, ys))
    keep = np.concatenate(([True], np.hypot(*np.diff(pts, axis=0).T) > _MIN_LEN))
    return pts[keep]


def _poly_segments(lane: PolyLaneFixedWidth, tol: float) -> list[Segment]:
    pts = _poly_points(lane)
    if len(pts) < 2:
        raise ValueError("a poly lane needs at least two distinct points")
    d = np.diff(pts, axis=0)
    lengths = np.hypot(d[:, 0], d[:, 1])
    heads = np.arctan2(d[:, 1], d[:, 0])
    turns = np.array([_wrap(float(heads[i + 1] - heads[i])) for i in range(len(heads) - 1)])
    cuts = np.zeros(len(turns))
    radii = np.zeros(len(turns))
    for i, delta in enumerate(turns):
        if abs(delta) < 1e-12:
            continue
        sec_m1 = 1.0 / math.cos(0.5 * abs(delta)) - 1.0
        r = 0.5 * tol / sec_m1
        cut = r * math.tan(0.5 * abs(delta))
        cap = min(lengths[i], lengths[i + 1]) / 3.0
        if cut > cap:
            cut = cap
            r = cut / math.tan(0.5 * abs(delta))
        cuts[i], radii[i] = cut, r
    segs: list[Segment] = []
    for i, length in enumerate(lengths):
        before = cuts[i - 1] if i > 0 else 0.0
        after = cuts[i] if i < len(cuts) else 0.0
        straight = float(length - before - after)
        if straight >= _MIN_LEN:
            segs.append(Segment(straight, 0.0))
        if i < len(turns) and radii[i] > 0.0:
            delta = float(turns[i])
            segs.append(Segment(radii[i] * abs(delta), math.copysign(1.0 / radii[i], delta)))
    return segs


def _split_turns(segs: Sequence[Segment]) -> list[Segment]:
    """Split arcs that turn more than pi/2 into equal pieces of at most pi/2.

    :meth:`ReferenceLine.to_frenet` projects onto an arc by the angle about its centre
    (``atan2``, in ``(-pi, pi]``), so an arc turning more than pi projects its far points onto
    its end (the racetrack's 181 degree turn ``d -> e`` did: 2.2 mm off its own centre line).
    """
    out: list[Segment] = []
    for seg in segs:
        turn = abs(seg.curvature) * seg.length
        n = max(1, math.ceil(turn / (0.5 * math.pi) - 1e-12))
        out.extend([Segment(seg.length / n, seg.curvature)] * n)
    return out


def lane_segments(lane: AbstractLane, tol: float = 1e-7) -> list[Segment]:
    """The reference-line segments of one highway-env lane (module docstring).

    Parameters
    ----------
    lane : highway_env.road.lane.AbstractLane
        A :data:`LANE_CLASSES` lane.
    tol : float, optional
        Largest distance of highway-env's centre line from the segments, m (sine and poly lanes;
        straight and circular lanes are exact).

    Returns
    -------
    list of Segment
        In the direction of travel, from :func:`lane_start_pose`.

    Raises
    ------
    ValueError
        For another lane class (naming the supported ones) or a lane of non-positive length.
    """
    if not (np.isfinite(tol) and tol > 0.0):
        raise ValueError(f"tol must be a positive distance in m, got {tol!r}")
    if isinstance(lane, SineLane):  # before StraightLane: SineLane subclasses it
        return _sine_segments(lane, tol)
    if isinstance(lane, StraightLane):
        if not lane.length > 0.0:
            raise ValueError(f"a straight lane needs a positive length, got {lane.length!r}")
        return [Segment(float(lane.length), 0.0)]
    if isinstance(lane, CircularLane):
        if not lane.length > 0.0:
            raise ValueError(
                f"a circular lane needs a positive length (end_phase past start_phase in its "
                f"direction), got {lane.length!r}"
            )
        return _split_turns(
            [Segment(float(lane.length), float(lane.direction) / float(lane.radius))]
        )
    if isinstance(lane, PolyLaneFixedWidth):
        return _poly_segments(lane, tol)
    names = ", ".join(c.__name__ for c in LANE_CLASSES)
    raise ValueError(
        f"unsupported highway-env lane class {type(lane).__name__}; supported: {names}"
    )


def lane_to_reference_line(lane: AbstractLane, tol: float = 1e-7) -> ReferenceLine:
    """One highway-env lane as a :class:`ReferenceLine` (see :func:`lane_segments`)."""
    return ReferenceLine(lane_segments(lane, tol), lane_start_pose(lane))


def _tail_segments(lane: AbstractLane, s_from: float) -> list[Segment] | None:
    """Segments of a straight or circular lane from longitudinal ``s_from`` on (else None)."""
    rest = float(lane.length) - s_from
    if rest < _MIN_LEN:
        return []
    if isinstance(lane, StraightLane) and not isinstance(lane, SineLane):
        return [Segment(rest, 0.0)]
    if isinstance(lane, CircularLane):
        return _split_turns([Segment(rest, float(lane.direction) / float(lane.radius))])
    return None


def route_to_reference_line(
    lanes: Sequence[AbstractLane],
    tol: float = 1e-7,
    join_tol: float = 1e-6,
    bridge_length: float = 10.0,
) -> tuple[ReferenceLine, int]:
    """A route of consecutive highway-env lanes as one :class:`ReferenceLine`.

    Where a lane does not start where the chain ends (a gap larger than ``join_tol`` m or a kink
    larger than ``join_tol`` rad; highway-env's racetrack has gaps up to 1.2 m and kinks up to
    0.07 rad between its lanes), a biarc bridges from the chain's end pose to the pose of the
    next lane at ``min(bridge_length, length / 2)`` m along it, and the chain continues with the
    rest of that lane, exactly. A bad join into a sine or poly lane ends the chain.

    Parameters
    ----------
    lanes : sequence of AbstractLane
        The lanes in driving order (at least one).
    tol : float, optional
        Per-lane tolerance of :func:`lane_segments`, m.
    join_tol : float, optional
        Largest gap (m) and kink (rad) joined without a bridge.
    bridge_length : float, optional
        How far into the next lane a bridge ends, m.

    Returns
    -------
    ReferenceLine
    int
        How many of ``lanes`` the line covers (``>= 1``).
    """
    if not lanes:
        raise ValueError("a route needs at least one lane")
    start = lane_start_pose(lanes[0])
    segs: list[Segment] = []
    x, y, th = start
    used = 0
    for lane in lanes:
        lane_segs: list[Segment] | None
        if used:
            sx, sy, sth = lane_start_pose(lane)
            if math.hypot(sx - x, sy - y) > join_tol or abs(_wrap(sth - th)) > join_tol:
                s_b = min(bridge_length, 0.5 * float(lane.length))
                lane_segs = _tail_segments(lane, s_b)
                if lane_segs is None:
                    break
                pb = np.asarray(lane.position(s_b, 0.0), dtype=float)
                bridge = [
                    Segment(length, kappa)
                    for length, kappa in _biarc(
                        np.array([x, y]), th, pb, float(lane.heading_at(s_b))
                    )
                ]
                lane_segs = bridge + lane_segs
            else:
                lane_segs = lane_segments(lane, tol)
        else:
            lane_segs = lane_segments(lane, tol)
        for seg in lane_segs:
            x, y, th = _arc_end(x, y, th, seg.length, seg.curvature)
        segs.extend(lane_segs)
        used += 1
    return ReferenceLine(segs, start), used
