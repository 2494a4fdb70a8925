"""Composite reference line (straight and circular segments) and the road around it.

The reference line is the centre of the ego lane; it is the Frenet frame of the planner (Werling et
al. 2010) and the lane the environment builds from highway-env's lane classes. Every segment is a
constant-curvature arc (``kappa = 0`` is a straight), so one branch-free formula evaluates all of
them (the same ``sinc`` form as the ego model, DESIGN §5):

.. math::

    x(\\sigma) = x_0 + \\sigma \\cos(\\theta_0 + \\kappa\\sigma/2)
                  \\,\\mathrm{sinc}(\\kappa\\sigma/2),
    \\quad y(\\sigma) = y_0 + \\sigma \\sin(\\theta_0 + \\kappa\\sigma/2)
                  \\,\\mathrm{sinc}(\\kappa\\sigma/2),
    \\quad \\theta(\\sigma) = \\theta_0 + \\kappa\\sigma.

Conventions: ``s`` is arc length along the line (m), ``d`` the signed lateral offset, positive to
the left of the direction of travel (m). Beyond both ends the line continues as straight tangents,
so every point of the plane has Frenet coordinates.

The closest-point projection (:meth:`ReferenceLine.to_frenet`) and :meth:`ReferenceLine.evaluate`
run as compiled (numba) loops over the flattened points, with plain-float fast paths for one point;
they do the same arithmetic as the vectorized formulas above (straight segments project on the
tangent line, arcs by the angle about the centre, each clipped to its segment, the global closest
point wins).

Pure numpy + numba; imports no gymnasium.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numba
import numpy as np
from numpy.typing import ArrayLike, NDArray

from safe_tube_env.dynamics import sinc, sinc_scalar

FloatArray = NDArray[np.float64]

__all__ = ["ReferenceLine", "Road", "Segment", "evaluate_point", "project_point"]

_EXTENSION = 2000.0  # m of straight tangent added before the start and after the end
_F64: Any = np.float64  # 0-d results of evaluate() are numpy float64 scalars

# columns of ReferenceLine.segment_table, one row per segment of the internal chain
_X0, _Y0, _TH0, _K, _LO, _HI, _S0, _C0, _SN0 = range(9)


@dataclass(frozen=True)
class Segment:
    """A constant-curvature piece of a reference line.

    Parameters
    ----------
    length : float
        Arc length, m (> 0).
    curvature : float, optional
        Signed curvature, 1/m; positive turns left, 0 is a straight.
    """

    length: float
    curvature: float = 0.0

    def __post_init__(self) -> None:
        if not np.isfinite(self.length) or self.length <= 0.0:
            raise ValueError(f"segment length must be positive and finite, got {self.length!r}")
        if not np.isfinite(self.curvature):
            raise ValueError(f"segment curvature must be finite, got {self.curvature!r}")


def _arc_pose(
    x0: FloatArray | float,
    y0: FloatArray | float,
    th0: FloatArray | float,
    kappa: FloatArray | float,
    sigma: FloatArray | float,
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """End pose ``(x, y, theta)`` after arc length ``sigma`` (m) on an arc of curvature ``kappa``
    (1/m) from ``(x0, y0, th0)`` (m, m, rad), branch-free at ``kappa = 0``; arrays broadcast."""
    kappa = np.asarray(kappa, dtype=float)
    sigma = np.asarray(sigma, dtype=float)
    half = 0.5 * kappa * sigma
    r = sigma * sinc(half)
    return x0 + r * np.cos(th0 + half), y0 + r * np.sin(th0 + half), th0 + kappa * sigma


@numba.njit(cache=True, nogil=True)
def project_point(table: FloatArray, px: float, py: float) -> tuple[float, float]:
    """Frenet ``(s, d)`` (m) of the point ``(px, py)`` (m): the global closest point.

    ``table`` is :attr:`ReferenceLine.segment_table`, shape (m, 9). Ties and NaNs resolve like
    ``np.argmin`` (the first minimum; the first NaN distance if any).
    """
    m = table.shape[0]
    best = 0.0
    s_out = 0.0
    d_out = 0.0
    for i in range(m):
        x0 = table[i, 0]
        y0 = table[i, 1]
        th0 = table[i, 2]
        k = table[i, 3]
        c0 = table[i, 7]
        sn0 = table[i, 8]
        if k == 0.0:
            sig = (px - x0) * c0 + (py - y0) * sn0
            d = -(px - x0) * sn0 + (py - y0) * c0
        else:
            ux0 = sn0 / k
            uy0 = -c0 / k
            ux = px - (x0 - ux0)
            uy = py - (y0 - uy0)
            ang = math.atan2(ux0 * uy - uy0 * ux, ux0 * ux + uy0 * uy)
            sig = ang / k
            d = 1.0 / k - math.copysign(1.0, k) * math.hypot(ux, uy)
        # clip to [lo, hi] like np.clip (NaN stays NaN)
        sig_c = sig
        if sig_c < table[i, 4]:
            sig_c = table[i, 4]
        if sig_c > table[i, 5]:
            sig_c = table[i, 5]
        sq = sig_c
        if sq < -1e9:
            sq = -1e9
        if sq > 1e9:
            sq = 1e9
        half = 0.5 * k * sq
        r = sq * sinc_scalar(half)
        qx = x0 + r * math.cos(th0 + half)
        qy = y0 + r * math.sin(th0 + half)
        dist2 = (px - qx) ** 2 + (py - qy) ** 2
        if i == 0 or dist2 < best or (dist2 != dist2 and best == best):
            best = dist2
            s_out = table[i, 6] + sig_c
            d_out = d
    return s_out, d_out


@numba.njit(cache=True, nogil=True)
def _project_points(
    table: FloatArray, px: FloatArray, py: FloatArray
) -> tuple[FloatArray, FloatArray]:
    """:func:`project_point` over flat arrays ``px, py``, shape (n,); returns ``s, d``, (n,)."""
    n = px.shape[0]
    s = np.empty(n)
    d = np.empty(n)
    for j in range(n):
        s[j], d[j] = project_point(table, px[j], py[j])
    return s, d


@numba.njit(cache=True, nogil=True)
def _segment_index(table: FloatArray, s: float) -> int:
    """``clip(searchsorted(s0, s, side="right") - 1, 0, m - 1)`` (NaN sorts last)."""
    lo = 0
    hi = table.shape[0]
    while lo < hi:
        mid = (lo + hi) // 2
        if s < table[mid, 6]:
            hi = mid
        else:
            lo = mid + 1
    return min(max(lo - 1, 0), table.shape[0] - 1)


@numba.njit(cache=True, nogil=True)
def evaluate_point(table: FloatArray, s: float) -> tuple[float, float, float, float]:
    """Pose ``(x, y, theta)`` (m, m, rad) and curvature (1/m) at arc length ``s`` (m)."""
    i = _segment_index(table, s)
    k = table[i, 3]
    th0 = table[i, 2]
    sigma = s - table[i, 6]
    half = 0.5 * k * sigma
    r = sigma * sinc_scalar(half)
    return (
        table[i, 0] + r * math.cos(th0 + half),
        table[i, 1] + r * math.sin(th0 + half),
        th0 + k * sigma,
        k,
    )


@numba.njit(cache=True, nogil=True)
def _evaluate_points(
    table: FloatArray, s: FloatArray
) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
    """:func:`evaluate_point` over a flat array ``s``, shape (n,); four arrays of shape (n,)."""
    n = s.shape[0]
    x = np.empty(n)
    y = np.empty(n)
    th = np.empty(n)
    k = np.empty(n)
    for j in range(n):
        x[j], y[j], th[j], k[j] = evaluate_point(table, s[j])
    return x, y, th, k


@dataclass(frozen=True)
class ReferenceLine:
    """A G1-continuous chain of straight and circular segments.

    Parameters
    ----------
    segments : sequence of Segment
        The pieces, in the direction of travel.
    start : array_like, shape (3,), optional
        Start pose ``[x, y, theta]`` (m, m, rad). Default the origin heading east.
    """

    segments: tuple[Segment, ...]
    start: tuple[float, float, float] = (0.0, 0.0, 0.0)
    _s0: FloatArray = field(init=False, repr=False, compare=False)
    _pose0: FloatArray = field(init=False, repr=False, compare=False)
    _kappa: FloatArray = field(init=False, repr=False, compare=False)
    _len: FloatArray = field(init=False, repr=False, compare=False)
    _table: FloatArray = field(init=False, repr=False, compare=False)

    def __init__(self, segments: Sequence[Segment], start: ArrayLike = (0.0, 0.0, 0.0)) -> None:
        segs = tuple(segments)
        if not segs:
            raise ValueError("a reference line needs at least one segment")
        st = np.asarray(start, dtype=float).reshape(-1)
        if st.shape != (3,) or not np.all(np.isfinite(st)):
            raise ValueError(f"start must be a finite [x, y, theta], got {start!r}")
        object.__setattr__(self, "segments", segs)
        object.__setattr__(self, "start", (float(st[0]), float(st[1]), float(st[2])))
        # internal chain: straight extension, the segments, straight extension
        lengths = [_EXTENSION] + [s.length for s in segs] + [_EXTENSION]
        kappas = [0.0] + [s.curvature for s in segs] + [0.0]
        poses = np.zeros((len(lengths), 3))
        poses[0] = (
            st[0] - _EXTENSION * np.cos(st[2]),
            st[1] - _EXTENSION * np.sin(st[2]),
            st[2],
        )
        for i in range(1, len(lengths)):
            x, y, th = _arc_pose(
                poses[i - 1, 0], poses[i - 1, 1], poses[i - 1, 2], kappas[i - 1], lengths[i - 1]
            )
            poses[i] = (x, y, th)
        s0 = np.concatenate(([-_EXTENSION], np.cumsum(lengths)[:-1] - _EXTENSION))
        object.__setattr__(self, "_s0", s0)
        object.__setattr__(self, "_pose0", poses)
        object.__setattr__(self, "_kappa", np.asarray(kappas))
        object.__setattr__(self, "_len", np.asarray(lengths))
        # per segment: x0, y0, th0, kappa, clip range [lo, hi] of sigma, s0, cos th0, sin th0
        table = np.empty((len(lengths), 9))
        table[:, _X0 : _TH0 + 1] = poses
        table[:, _K] = kappas
        table[:, _LO] = 0.0
        table[:, _HI] = lengths
        table[0, _LO] = -np.inf
        table[-1, _HI] = np.inf
        table[:, _S0] = s0
        table[:, _C0] = np.cos(poses[:, 2])
        table[:, _SN0] = np.sin(poses[:, 2])
        table.setflags(write=False)
        object.__setattr__(self, "_table", table)

    def __reduce__(self) -> tuple[type, tuple[tuple[Segment, ...], tuple[float, float, float]]]:
        return (ReferenceLine, (self.segments, self.start))

    # The internal chain: a straight extension, the segments, a straight extension. These give
    # the compiled kernels (prediction, planning, env) its arrays; they are the stored arrays,
    # not copies, and must not be written to.
    @property
    def segment_table(self) -> FloatArray:
        """Read-only table of the internal chain, one row per piece, shape (m, 9).

        Columns ``x0, y0, th0, kappa, lo, hi, s0, cos th0, sin th0``: the piece's start pose,
        curvature, clip range of the arc parameter (``-inf`` / ``inf`` on the extensions), start
        arc length and the cosine and sine of its start heading; the ``table`` argument of
        :func:`evaluate_point` and :func:`project_point`.
        """
        return self._table

    @property
    def segment_starts(self) -> FloatArray:
        """Arc length at the start of each piece of the internal chain, shape (m,), m."""
        return self._s0

    @property
    def segment_poses(self) -> FloatArray:
        """Start pose ``[x, y, theta]`` of each piece of the internal chain, shape (m, 3)."""
        return self._pose0

    @property
    def segment_curvatures(self) -> FloatArray:
        """Curvature of each piece of the internal chain, shape (m,), 1/m."""
        return self._kappa

    @property
    def segment_lengths(self) -> FloatArray:
        """Length of each piece of the internal chain, shape (m,), m (the extensions included)."""
        return self._len

    # ---------------------------------------------------------------- queries
    @property
    def length(self) -> float:
        """Arc length of the line without the straight extensions, m."""
        return float(sum(s.length for s in self.segments))

    def evaluate(self, s: ArrayLike) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
        """Pose and curvature at arc lengths ``s``.

        Parameters
        ----------
        s : array_like, shape (...)
            Arc length, m (any real; beyond the ends the line is a straight tangent).

        Returns
        -------
        x, y, theta, kappa : ndarray, shape (...)
            Position (m), heading (rad, continuous, not wrapped) and curvature (1/m).
        """
        if type(s) is float or type(s) is int or type(s) is np.float64:
            x, y, th, k = evaluate_point(self._table, float(s))
            return _F64(x), _F64(y), _F64(th), _F64(k)
        arr = np.asarray(s, dtype=float)
        if arr.ndim == 0:
            x, y, th, k = evaluate_point(self._table, float(arr))
            return _F64(x), _F64(y), _F64(th), _F64(k)
        xs, ys, ths, ks = _evaluate_points(self._table, np.array(arr, dtype=np.float64).ravel())
        shape = arr.shape
        return xs.reshape(shape), ys.reshape(shape), ths.reshape(shape), ks.reshape(shape)

    def frenet_to_cartesian(
        self, s: ArrayLike, d: ArrayLike
    ) -> tuple[FloatArray, FloatArray, FloatArray]:
        """Map Frenet coordinates to the plane.

        Parameters
        ----------
        s, d : array_like, shape (...)
            Arc length and left lateral offset, m.

        Returns
        -------
        x, y : ndarray, shape (...)
            Position, m.
        theta : ndarray, shape (...)
            Heading of the reference at ``s``, rad.
        """
        x, y, th, _ = self.evaluate(s)
        d = np.asarray(d, dtype=float)
        return x - d * np.sin(th), y + d * np.cos(th), th

    def to_frenet(self, xy: ArrayLike) -> tuple[FloatArray, FloatArray]:
        """Project points onto the line (global closest point over all segments).

        Parameters
        ----------
        xy : array_like, shape (..., 2)
            Points, m.

        Returns
        -------
        s, d : ndarray, shape (...)
            Arc length of the closest point and signed left offset, m.
        """
        pts = np.asarray(xy, dtype=float)
        if pts.ndim == 1:
            s, d = project_point(self._table, float(pts[0]), float(pts[1]))
            return np.array(s), np.array(d)
        return self.project_xy(pts[..., 0], pts[..., 1])

    def project_xy(self, px: FloatArray, py: FloatArray) -> tuple[FloatArray, FloatArray]:
        """:meth:`to_frenet` of the points ``(px, py)`` given as separate coordinate arrays.

        Parameters
        ----------
        px, py : ndarray of float, shape (...)
            Coordinates, m, of one shape.

        Returns
        -------
        s, d : ndarray, shape (...)
            Arc length and signed lateral offset (positive left), m.
        """
        shape = px.shape
        # fresh contiguous copies (also of read-only / broadcast views, which numba warns about)
        s, d = _project_points(
            self._table,
            np.array(px, dtype=np.float64).ravel(),
            np.array(py, dtype=np.float64).ravel(),
        )
        return s.reshape(shape), d.reshape(shape)

    def offset(self, d: float) -> ReferenceLine:
        """The parallel curve at lateral offset ``d`` (m, positive left).

        The offset of an arc of curvature ``kappa`` and length ``l`` is an arc of curvature
        ``kappa / (1 - kappa d)`` and length ``l (1 - kappa d)``.

        Raises
        ------
        ValueError
            If ``d`` reaches the centre of curvature of a segment (``kappa d >= 1``).
        """
        segs = []
        for seg in self.segments:
            scale = 1.0 - seg.curvature * d
            if scale <= 0.0:
                raise ValueError(
                    f"offset {d} m passes the centre of a segment of radius {1.0 / seg.curvature} m"
                )
            segs.append(Segment(seg.length * scale, seg.curvature / scale))
        x0, y0, th0 = self.start
        return ReferenceLine(segs, (x0 - d * np.sin(th0), y0 + d * np.cos(th0), th0))

    def sample(self, ds: float = 1.0) -> FloatArray:
        """Points along the line at spacing ``ds`` (m), shape (n, 2), for drawing."""
        s = np.linspace(0.0, self.length, max(2, int(np.ceil(self.length / ds)) + 1))
        x, y, _, _ = self.evaluate(s)
        return np.stack((x, y), axis=-1)


@dataclass(frozen=True)
class Road:
    """A multi-lane road around a reference line.

    Parameters
    ----------
    reference : ReferenceLine
        Centre of the ego lane (the Frenet frame).
    lane_offsets : tuple of float
        Lateral offsets ``d`` of all lane centres from the reference, m (the ego lane is 0).
    lane_width : float
        Width of every lane, m.
    speed_limit : float
        Legal speed, m/s.
    shoulder : float
        Width of the paved shoulder beyond each outer lane edge, m: the drivable area (and the
        off-road test) extends that far past the outer lane markings (default 0).
    """

    reference: ReferenceLine
    lane_offsets: tuple[float, ...] = (0.0,)
    lane_width: float = 4.0
    speed_limit: float = 30.0
    shoulder: float = 0.0

    def __post_init__(self) -> None:
        if self.lane_width <= 0.0 or not np.isfinite(self.lane_width):
            raise ValueError(f"lane_width must be positive, got {self.lane_width!r}")
        if self.shoulder < 0.0 or not np.isfinite(self.shoulder):
            raise ValueError(f"shoulder must be a finite width >= 0 m, got {self.shoulder!r}")
        if not self.lane_offsets:
            raise ValueError("a road needs at least one lane")

    @property
    def d_min(self) -> float:
        """Right edge of the drivable area, as a Frenet offset, m."""
        return min(self.lane_offsets) - 0.5 * self.lane_width - self.shoulder

    @property
    def d_max(self) -> float:
        """Left edge of the drivable area, as a Frenet offset, m."""
        return max(self.lane_offsets) + 0.5 * self.lane_width + self.shoulder

    def is_on_road(self, corners: ArrayLike) -> NDArray[np.bool_]:
        """Whether every corner of each footprint lies inside the drivable band.

        Parameters
        ----------
        corners : array_like, shape (..., k, 2)
            Footprint vertices, m.

        Returns
        -------
        ndarray of bool, shape (...)
        """
        _, d = self.reference.to_frenet(corners)
        return np.all((d >= self.d_min) & (d <= self.d_max), axis=-1)

    def offroad_polygons(
        self, s0: float, s1: float, ds: float = 4.0, depth: float = 30.0
    ) -> list[FloatArray]:
        """Convex quadrilaterals covering the area just outside the road between ``s0`` and ``s1``.

        Used as obstacles for IRIS so that the convex free region stays on the road. Each
        quadrilateral's road-side edge is a chord of the road edge; on the inner side of a bend
        a chord runs outside the edge by up to the sagitta ``ds² |kappa_e| / 8``
        (``kappa_e`` the edge curvature), so the road-side points are moved that far toward the
        road: the quadrilaterals cover the whole off-road band (sound for IRIS).

        Parameters
        ----------
        s0, s1 : float
            Arc-length window, m.
        ds : float, optional
            Length of each quadrilateral along the road, m.
        depth : float, optional
            How far each quadrilateral extends away from the road edge, m.

        Returns
        -------
        list of ndarray, shape (4, 2)
        """
        n = max(1, int(np.ceil((s1 - s0) / ds)))
        s = np.linspace(s0, s1, n + 1)
        step = (s1 - s0) / n
        kappa = float(np.max(np.abs(self.reference._kappa)))
        out: list[FloatArray] = []
        for edge, sign in ((self.d_max, 1.0), (self.d_min, -1.0)):
            # curvature of the edge offset curve is kappa / (1 - kappa d); its chord sagitta
            k_edge = kappa / max(1e-3, 1.0 - kappa * abs(edge))
            chord = step * (1.0 + kappa * abs(edge))  # edge arc length of one piece
            sag = chord * chord * k_edge / 8.0
            xi, yi, _ = self.reference.frenet_to_cartesian(s, np.full_like(s, edge - sign * sag))
            xo, yo, _ = self.reference.frenet_to_cartesian(s, np.full_like(s, edge + sign * depth))
            for j in range(n):
                quad = np.array(
                    [[xi[j], yi[j]], [xi[j + 1], yi[j + 1]], [xo[j + 1], yo[j + 1]], [xo[j], yo[j]]]
                )
                out.append(quad)
        return out
