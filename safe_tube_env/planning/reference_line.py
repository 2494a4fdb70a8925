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

Pure numpy; imports no gymnasium.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike, NDArray

from safe_tube_env.dynamics import sinc

FloatArray = NDArray[np.float64]

__all__ = ["ReferenceLine", "Road", "Segment"]

_EXTENSION = 2000.0  # m of straight tangent added before the start and after the end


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

    def __reduce__(self) -> tuple[type, tuple[tuple[Segment, ...], tuple[float, float, float]]]:
        return (ReferenceLine, (self.segments, self.start))

    # ---------------------------------------------------------------- queries
    @property
    def length(self) -> float:
        """Arc length of the line without the straight extensions, m."""
        return float(sum(s.length for s in self.segments))

    def _index(self, s: FloatArray) -> NDArray[np.intp]:
        idx = np.searchsorted(self._s0, s, side="right") - 1
        return np.clip(idx, 0, len(self._s0) - 1)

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
        s = np.asarray(s, dtype=float)
        i = self._index(s)
        p0 = self._pose0[i]
        k = self._kappa[i]
        x, y, th = _arc_pose(p0[..., 0], p0[..., 1], p0[..., 2], k, s - self._s0[i])
        return x, y, th, k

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
        px = pts[..., 0, None]
        py = pts[..., 1, None]
        x0, y0, th0 = self._pose0[:, 0], self._pose0[:, 1], self._pose0[:, 2]
        k = self._kappa
        straight = k == 0.0
        k_safe = np.where(straight, 1.0, k)
        c0, s0 = np.cos(th0), np.sin(th0)
        # straight segments: projection on the tangent line
        sig_line = (px - x0) * c0 + (py - y0) * s0
        d_line = -(px - x0) * s0 + (py - y0) * c0
        # arcs: angle about the centre, measured from the start radius
        ux0, uy0 = s0 / k_safe, -c0 / k_safe
        ux, uy = px - (x0 - ux0), py - (y0 - uy0)
        ang = np.arctan2(ux0 * uy - uy0 * ux, ux0 * ux + uy0 * uy)
        sig_arc = ang / k_safe
        d_arc = 1.0 / k_safe - np.sign(k_safe) * np.hypot(ux, uy)
        sigma = np.where(straight, sig_line, sig_arc)
        d = np.where(straight, d_line, d_arc)
        lo = np.zeros_like(k)
        hi = self._len.copy()
        lo[0], hi[-1] = -np.inf, np.inf
        sig_c = np.clip(sigma, lo, hi)
        qx, qy, _ = _arc_pose(x0, y0, th0, k, np.clip(sig_c, -1e9, 1e9))
        dist2 = (px - qx) ** 2 + (py - qy) ** 2
        best = np.argmin(dist2, axis=-1)[..., None]
        s_out = np.take_along_axis(self._s0 + sig_c, best, axis=-1)[..., 0]
        d_out = np.take_along_axis(d, best, axis=-1)[..., 0]
        return s_out, d_out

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
