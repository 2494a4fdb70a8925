"""Occupancy envelopes of the other cars for the safety filter's backup check.

The two-stage prediction (:mod:`safe_tube_env.prediction`) gives sound reachable sets for the
first 0.5 s and then the *nominal* long-term particles: each car at its perceived speed along its
lane. That is the right input for the planner (it wants the likely future), but a backup that is
verified against it is not safe: the perceived state is off by up to the sensor accuracy, a
leader may brake, and a braking backup that comes to rest inside a crossing car's path is hit
after the planning horizon. The backup check of :class:`~safe_tube_env.wrappers.SafetyFilter`
(model-predictive shielding, DESIGN §5) therefore uses, beyond the short-term stage, the envelope
of this module, which holds under the long-term traffic model of the paper's scenarios:

* a car keeps its lane (constant lateral offset ``d0`` from its lane's centre line, the lane the
  perception matched it to) or, without a lane, its heading up to the heading accuracy;
* it never reverses and never drives faster than its perceived speed plus the speed accuracy;
* it may brake at up to ``brake`` m/s² (RSS's ``a_max,brake`` of the car in front,
  Shalev-Shwartz et al. 2017; highway-env's IDM clips its braking at 6 m/s²);
* its perceived position is off by at most the position accuracy.

With ``v_lo = max(v̂ - e_v, 0)`` and ``v_hi = v̂ + e_v`` the travel along the path over
``[t0, t1]`` lies in ``[tau_min(t0), v_hi t1]``, with the braking travel
``tau_min(t) = v_lo t_c - brake t_c² / 2``, ``t_c = min(t, v_lo / brake)``. The envelope of a car
over ``[t0, t1]`` is that travel interval, widened by the position accuracy and the half
footprint, cut into ``m`` pieces along the path; each piece is a rectangle along its chord,
widened by the chord's sagitta on a curved lane so that it covers the band of the arc. (On a
straight path the pieces are exact; the union of the pieces contains every footprint the model
allows.) The rest check uses one envelope from the time the backup stops to ``rest_horizon``.

Pure numpy + numba (one compiled pass per call); imports no gymnasium.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numba
import numpy as np
from numpy.typing import ArrayLike, NDArray

from safe_tube_env.geometry.kernels.separation import edges_separate
from safe_tube_env.perception import PerceivedObstacle
from safe_tube_env.road.reference_line import ReferenceLine, evaluate_point

FloatArray = NDArray[np.float64]

__all__ = [
    "EnvelopeModel",
    "PreparedObstacles",
    "braking_travel",
    "envelope_overlaps",
    "envelope_polygons",
]


@dataclass(frozen=True)
class EnvelopeModel:
    """The long-term traffic model of the backup check (module docstring).

    Parameters
    ----------
    position_accuracy : float
        Halfwidth of the perceived position error per global axis, m (its norm is at most
        ``sqrt(2)`` times this, which is what the envelope adds in the path frame).
    speed_accuracy : float
        Halfwidth of the perceived speed error, m/s.
    heading_accuracy : float
        Halfwidth of the perceived heading error, rad (used for cars without a lane).
    brake : float
        Largest deceleration of the other cars, m/s² (> 0).
    pieces : int
        Number of rectangles per car and time interval.
    """

    position_accuracy: float = 0.2
    speed_accuracy: float = 0.2
    heading_accuracy: float = 0.1
    brake: float = 6.0
    pieces: int = 6

    def __post_init__(self) -> None:
        for name in ("position_accuracy", "speed_accuracy", "heading_accuracy"):
            val = getattr(self, name)
            if not np.isfinite(val) or val < 0.0:
                raise ValueError(f"{name} must be finite and >= 0, got {val!r}")
        if not np.isfinite(self.brake) or self.brake <= 0.0:
            raise ValueError(f"brake must be a positive deceleration in m/s², got {self.brake!r}")
        if isinstance(self.pieces, bool) or int(self.pieces) != self.pieces or self.pieces < 1:
            raise ValueError(f"pieces must be a positive integer, got {self.pieces!r}")


def braking_travel(v0: ArrayLike, brake: float, t: ArrayLike) -> FloatArray:
    """Distance covered from speed ``v0`` (m/s) braking at ``brake`` (m/s², > 0) until rest.

    ``v0 t_c - brake t_c² / 2`` with ``t_c = min(t, v0 / brake)``; broadcasts, m.
    """
    v = np.maximum(np.asarray(v0, dtype=float), 0.0)
    tc = np.minimum(np.asarray(t, dtype=float), v / brake)
    return np.asarray(v * tc - 0.5 * brake * tc * tc)


def _max_curvature(lane: ReferenceLine) -> float:
    return float(max(abs(seg.curvature) for seg in lane.segments))


@dataclass(frozen=True)
class PreparedObstacles:
    """Per-car quantities of the envelope that do not depend on the time interval.

    Build with :meth:`from_obstacles` once per perception and reuse for every interval.

    Attributes
    ----------
    xy : ndarray, shape (n, 2)
        Perceived positions, m.
    v : ndarray, shape (n,)
        Perceived speeds clipped at 0, m/s.
    heading : ndarray, shape (n,)
        Perceived headings, rad (the path direction of cars without a lane).
    half_l, half_w : ndarray, shape (n,)
        Half footprint, m.
    s0, d0 : ndarray, shape (n,)
        Frenet coordinates on the car's lane (0 without a lane), m.
    direction : ndarray, shape (n,)
        +1 when the car drives along its lane's direction, -1 against it.
    k_off : ndarray, shape (n,)
        Largest curvature of the car's path (its lane's offset curve; 0 without a lane), 1/m.
    lane_of : ndarray of int, shape (n,)
        Index of the car's lane in ``tables`` (-1: no lane).
    tables : ndarray, shape (L, M, 9)
        The distinct lanes' segment tables (``ReferenceLine.segment_table``), zero-padded to
        ``M`` rows.
    rows : ndarray of int, shape (L,)
        Number of rows of each lane's table.
    indices : ndarray of int, shape (n,)
        The caller's index of each car (default ``0..n-1``).
    """

    xy: FloatArray
    v: FloatArray
    heading: FloatArray
    half_l: FloatArray
    half_w: FloatArray
    s0: FloatArray
    d0: FloatArray
    direction: FloatArray
    k_off: FloatArray
    lane_of: NDArray[np.int64]
    tables: FloatArray
    rows: NDArray[np.int64]
    indices: NDArray[np.intp] = field(default_factory=lambda: np.zeros(0, dtype=np.intp))

    @property
    def n(self) -> int:
        """Number of cars."""
        return int(self.v.size)

    def subset(self, rows: ArrayLike) -> PreparedObstacles:
        """The cars at positions ``rows``, in that order."""
        r = np.asarray(rows, dtype=np.intp).reshape(-1)
        # the constructor directly (what dataclasses.replace calls, without its field walk)
        return type(self)(
            xy=self.xy[r],
            v=self.v[r],
            heading=self.heading[r],
            half_l=self.half_l[r],
            half_w=self.half_w[r],
            s0=self.s0[r],
            d0=self.d0[r],
            direction=self.direction[r],
            k_off=self.k_off[r],
            lane_of=self.lane_of[r],
            tables=self.tables,
            rows=self.rows,
            indices=self.indices[r],
        )

    @classmethod
    def from_obstacles(
        cls, obstacles: Sequence[PerceivedObstacle], indices: Sequence[int] | None = None
    ) -> PreparedObstacles:
        """Match every car to its lane (one vectorized projection per distinct lane).

        ``indices`` are the caller's indices of the cars (default ``0..n-1``).
        """
        n = len(obstacles)
        st = (
            np.array([np.asarray(o.state, dtype=float).reshape(4) for o in obstacles])
            if n
            else np.zeros((0, 4))
        )
        s0, d0 = np.zeros(n), np.zeros(n)
        direction, k_off = np.ones(n), np.zeros(n)
        lane_of = np.full(n, -1, dtype=np.int64)
        groups: dict[int, tuple[ReferenceLine, list[int]]] = {}
        for i, o in enumerate(obstacles):
            if o.lane is not None:
                groups.setdefault(id(o.lane), (o.lane, []))[1].append(i)
        lanes = [lane for lane, _ in groups.values()]
        rows = np.array([lane.segment_table.shape[0] for lane in lanes], dtype=np.int64)
        tables = np.zeros((len(lanes), int(rows.max()) if len(lanes) else 1, 9))
        for li, (lane, members) in enumerate(groups.values()):
            idx = np.asarray(members, dtype=np.intp)
            tables[li, : rows[li]] = lane.segment_table
            s_i, d_i = lane.to_frenet(st[idx, :2])
            s_i, d_i = np.atleast_1d(s_i), np.atleast_1d(d_i)
            _, _, th_lane, _ = lane.evaluate(s_i)
            s0[idx], d0[idx] = s_i, d_i
            direction[idx] = np.where(np.cos(st[idx, 3] - th_lane) >= 0.0, 1.0, -1.0)
            kappa = _max_curvature(lane)
            k_off[idx] = kappa / np.maximum(1e-3, 1.0 - kappa * np.abs(d_i))
            lane_of[idx] = li
        return cls(
            xy=st[:, :2].copy(),
            v=np.maximum(st[:, 2], 0.0),
            heading=st[:, 3].copy(),
            half_l=0.5 * np.array([float(o.length) for o in obstacles]),
            half_w=0.5 * np.array([float(o.width) for o in obstacles]),
            s0=s0,
            d0=d0,
            direction=direction,
            k_off=k_off,
            lane_of=lane_of,
            tables=tables,
            rows=rows,
            indices=np.arange(n, dtype=np.intp)
            if indices is None
            else np.asarray(indices, dtype=np.intp).reshape(n),
        )


@numba.njit(cache=True, nogil=True)
def _path_point(
    tables: FloatArray, rows: NDArray[np.int64], lane: int, s: float, d: float
) -> tuple[float, float]:
    """Point at arc length ``s`` (m) and offset ``d`` (m) of lane ``lane``."""
    x, y, th, _ = evaluate_point(tables[lane, : rows[lane]], s)
    return x - d * math.sin(th), y + d * math.cos(th)


@numba.njit(cache=True, nogil=True)
def _envelope_kernel(
    xy: FloatArray,
    v: FloatArray,
    heading: FloatArray,
    half_l: FloatArray,
    half_w: FloatArray,
    s0: FloatArray,
    d0: FloatArray,
    direction: FloatArray,
    k_off: FloatArray,
    lane_of: NDArray[np.int64],
    tables: FloatArray,
    rows: NDArray[np.int64],
    t0: FloatArray,
    t1: FloatArray,
    e_p: float,
    e_v: float,
    sin_h: float,
    brake: float,
    m: int,
    out: FloatArray,
) -> None:
    """Fill ``out`` (K, n * m, 4, 2) with the envelope rectangles (module docstring)."""
    n = v.shape[0]
    sl = (1.0, 1.0, -1.0, -1.0)
    sw = (-1.0, 1.0, 1.0, -1.0)
    for i in range(n):
        v_lo = max(v[i] - e_v, 0.0)
        hl, hw = half_l[i], half_w[i]
        for k in range(t0.shape[0]):
            tc = min(t0[k], v_lo / brake)
            tau_lo = v_lo * tc - 0.5 * brake * tc * tc - e_p - hl
            tau_hi = (v[i] + e_v) * t1[k] + e_p + hl
            step = (tau_hi - tau_lo) / m
            for j in range(m):
                ta = tau_lo + j * step
                tb = tau_lo + (j + 1) * step
                if lane_of[i] < 0:
                    c, s = math.cos(heading[i]), math.sin(heading[i])
                    ax, ay = xy[i, 0] + c * ta, xy[i, 1] + s * ta
                    bx, by = xy[i, 0] + c * tb, xy[i, 1] + s * tb
                    ang = heading[i]
                    # the path fans out by |tau| sin(e_theta) sideways
                    half = hw + e_p + (max(abs(ta), abs(tb)) + hl) * sin_h
                    length = step + 2.0 * hw * sin_h
                else:
                    la = lane_of[i]
                    ax, ay = _path_point(tables, rows, la, s0[i] + direction[i] * ta, d0[i])
                    bx, by = _path_point(tables, rows, la, s0[i] + direction[i] * tb, d0[i])
                    dist = math.hypot(bx - ax, by - ay)
                    ang = math.atan2(by - ay, bx - ax) if dist > 0.0 else heading[i]
                    # the arc leaves its chord by at most the sagitta, a car body of half
                    # length l/2 on it leaves the arc by (l/2)² kappa / 2, and the end caps
                    # turn by the chord's angle
                    kk = k_off[i]
                    half = hw + e_p + step * step * kk / 8.0 + 0.5 * hl * hl * kk
                    length = dist + 2.0 * half * math.sin(min(step * kk, 0.5 * math.pi))
                cx, cy = 0.5 * (ax + bx), 0.5 * (ay + by)
                ca, sa = math.cos(ang), math.sin(ang)
                col = i * m + j
                for q in range(4):
                    dl = 0.5 * length * sl[q]
                    dw = half * sw[q]
                    out[k, col, q, 0] = cx + dl * ca - dw * sa
                    out[k, col, q, 1] = cy + dl * sa + dw * ca


@numba.njit(cache=True, nogil=True)
def _any_overlap(rect: FloatArray, polys: FloatArray) -> bool:
    for p in range(polys.shape[0]):
        if not (edges_separate(rect, polys[p], 0.0) or edges_separate(polys[p], rect, 0.0)):
            return True
    return False


@numba.njit(cache=True, nogil=True)
def _ordered(a: FloatArray, b: FloatArray) -> bool:
    """Whether no ``a_k < 0`` and no ``b_k < a_k`` (NaNs pass, as with ``np.any``)."""
    for k in range(a.shape[0]):
        if a[k] < 0.0 or b[k] < a[k]:
            return False
    return True


def _times(t0: ArrayLike, t1: ArrayLike) -> tuple[FloatArray, FloatArray]:
    a = np.atleast_1d(np.asarray(t0, dtype=np.float64))
    b = np.atleast_1d(np.asarray(t1, dtype=np.float64))
    if a.shape != b.shape or a.ndim != 1 or not _ordered(a, b):
        raise ValueError("need 1-D t0, t1 of one shape with 0 <= t0 <= t1")
    return a, b


def _run_kernel(
    prep: PreparedObstacles, t0: FloatArray, t1: FloatArray, model: EnvelopeModel
) -> FloatArray:
    m = int(model.pieces)
    out = np.empty((t0.size, prep.n * m, 4, 2))
    if prep.n:
        _envelope_kernel(
            prep.xy,
            prep.v,
            prep.heading,
            prep.half_l,
            prep.half_w,
            prep.s0,
            prep.d0,
            prep.direction,
            prep.k_off,
            prep.lane_of,
            prep.tables,
            prep.rows,
            t0,
            t1,
            # a per-axis position error of e has norm <= e sqrt(2), in any frame
            math.sqrt(2.0) * model.position_accuracy,
            model.speed_accuracy,
            math.sin(model.heading_accuracy),
            model.brake,
            m,
            out,
        )
    return out


def _prepared(obstacles: Sequence[PerceivedObstacle] | PreparedObstacles) -> PreparedObstacles:
    if isinstance(obstacles, PreparedObstacles):
        return obstacles
    return PreparedObstacles.from_obstacles(obstacles)


def envelope_polygons(
    obstacles: Sequence[PerceivedObstacle] | PreparedObstacles,
    t0: ArrayLike,
    t1: ArrayLike,
    model: EnvelopeModel,
) -> FloatArray:
    """Envelope rectangles of each car over the time intervals ``[t0_k, t1_k]``.

    Parameters
    ----------
    obstacles : sequence of PerceivedObstacle, or PreparedObstacles
        The ``n`` cars (perceived state, footprint, lane or ``None``).
    t0, t1 : array_like, shape (K,)
        Interval bounds, s after the perception time, ``0 <= t0 <= t1``.
    model : EnvelopeModel

    Returns
    -------
    ndarray, shape (K, n * model.pieces, 4, 2)
        Convex CCW rectangles, m; car ``i`` owns columns ``i*m .. i*m + m - 1``.
    """
    a, b = _times(t0, t1)
    return _run_kernel(_prepared(obstacles), a, b, model)


def envelope_overlaps(
    rect: ArrayLike,
    obstacles: Sequence[PerceivedObstacle] | PreparedObstacles,
    t0: float,
    t1: float,
    model: EnvelopeModel,
) -> bool:
    """Whether the convex CCW quadrilateral ``rect`` (4, 2) meets any car's envelope over
    ``[t0, t1]`` (exact separating-axis test; touching counts as meeting)."""
    a, b = _times(t0, t1)
    polys = _run_kernel(_prepared(obstacles), a, b, model)[0]
    r = np.ascontiguousarray(np.asarray(rect, dtype=np.float64).reshape(4, 2))
    return bool(_any_overlap(r, polys))
