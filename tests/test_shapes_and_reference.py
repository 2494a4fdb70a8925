"""Footprint/SAT helpers and the composite reference line, against independent truths."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.optimize import minimize

from safe_tube_env.geometry.shapes import (
    box_polygon,
    polygon_distance,
    polygon_distance_one_to_many,
    polygons_overlap,
    rectangle_corners,
)
from safe_tube_env.planning.reference_line import ReferenceLine, Road, Segment


def _qp_distance(p: np.ndarray, q: np.ndarray) -> float:
    """Distance as the QP min |P^T l - Q^T m| over simplex weights (independent of the formula)."""
    n, m = len(p), len(q)

    def f(z: np.ndarray) -> float:
        diff = z[:n] @ p - z[n:] @ q
        return float(diff @ diff)

    cons = [
        {"type": "eq", "fun": lambda z: np.sum(z[:n]) - 1.0},
        {"type": "eq", "fun": lambda z: np.sum(z[n:]) - 1.0},
    ]
    z0 = np.r_[np.full(n, 1.0 / n), np.full(m, 1.0 / m)]
    res = minimize(
        f,
        z0,
        method="SLSQP",
        bounds=[(0.0, 1.0)] * (n + m),
        constraints=cons,
        options={"ftol": 1e-14, "maxiter": 500},
    )
    return float(np.sqrt(max(res.fun, 0.0)))


def test_overlap_and_distance_on_random_rectangles() -> None:
    rng = np.random.default_rng(1)
    n = 400
    c1 = rng.uniform(-5, 5, (n, 2))
    c2 = rng.uniform(-5, 5, (n, 2))
    p = rectangle_corners(
        c1, rng.uniform(-np.pi, np.pi, n), rng.uniform(1, 5, n), rng.uniform(0.5, 2, n)
    )
    q = rectangle_corners(
        c2, rng.uniform(-np.pi, np.pi, n), rng.uniform(1, 5, n), rng.uniform(0.5, 2, n)
    )
    ov = polygons_overlap(p, q)
    # independent truth for overlap: some point of p inside q or vice versa, or edges cross --
    # checked by dense sampling of p's area against q's half-planes
    grid = np.linspace(0, 1, 41)
    for i in range(0, n, 8):
        u, v = np.meshgrid(grid, grid)
        pts = (
            p[i, 0]
            + u.reshape(-1, 1) * (p[i, 1] - p[i, 0])
            + v.reshape(-1, 1) * (p[i, 3] - p[i, 0])
        )
        e = np.roll(q[i], -1, axis=0) - q[i]
        normals = np.stack([e[:, 1], -e[:, 0]], -1)  # outward for CCW
        inside = np.all(((pts[:, None, :] - q[i][None]) * normals[None]).sum(-1) <= 1e-9, axis=1)
        if inside.any():
            assert ov[i]
    dist = polygon_distance(p, q)
    for i in range(0, n, 5):
        assert polygon_distance_one_to_many(p[i], q[i : i + 1])[0] == pytest.approx(
            dist[i], abs=1e-12
        )
    assert np.all(dist[ov] == 0.0)
    for i in np.flatnonzero(~ov)[:15]:
        assert dist[i] == pytest.approx(_qp_distance(p[i], q[i]), abs=1e-4)


def test_box_polygon_and_broadcast() -> None:
    boxes = box_polygon(np.array([[0.0, 0.0]]), np.array([[1.0, 2.0]]))
    assert boxes.shape == (1, 4, 2)
    car = rectangle_corners(np.array([0.5, 2.9]), 0.0, 4.0, 2.0)  # spans y in [1.9, 3.9]
    assert polygons_overlap(car[None], boxes)[0]
    shift = np.array([0.0, 0.6])
    assert not polygons_overlap(car[None] + shift, boxes)[0]  # spans [2.5, 4.5]
    assert polygon_distance(car + shift, boxes[0]) == pytest.approx(0.5)


def test_reference_line_round_trip_and_geometry() -> None:
    ref = ReferenceLine(
        [
            Segment(50.0),
            Segment(np.pi / 2 * 40.0, 1 / 40.0),
            Segment(30.0),
            Segment(20.0, -1 / 30.0),
        ],
        start=(1.0, 2.0, 0.3),
    )
    rng = np.random.default_rng(2)
    s = rng.uniform(-20, ref.length + 20, 2000)
    d = rng.uniform(-8, 8, 2000)
    x, y, _ = ref.frenet_to_cartesian(s, d)
    s2, d2 = ref.to_frenet(np.stack([x, y], -1))
    np.testing.assert_allclose(s2, s, atol=1e-9)
    np.testing.assert_allclose(d2, d, atol=1e-9)
    # heading is the derivative of position, curvature that of heading (finite differences)
    ss = np.linspace(1, ref.length - 1, 300)
    h = 1e-5
    _, _, th, k = ref.evaluate(ss)
    xp, yp, thp, _ = ref.evaluate(ss + h)
    xm, ym, thm, _ = ref.evaluate(ss - h)
    np.testing.assert_allclose(
        np.arctan2(yp - ym, xp - xm), np.arctan2(np.sin(th), np.cos(th)), atol=1e-6
    )
    np.testing.assert_allclose((thp - thm) / (2 * h), k, atol=1e-5)
    # the quarter circle turns the heading by pi/2
    assert ref.evaluate(50.0 + np.pi / 2 * 40.0)[2] == pytest.approx(0.3 + np.pi / 2)


def test_offset_line_is_parallel() -> None:
    ref = ReferenceLine([Segment(30.0), Segment(60.0, 1 / 50.0), Segment(40.0, -1 / 80.0)])
    left = ref.offset(4.0)
    pts = left.sample(0.5)
    _, d = ref.to_frenet(pts)
    np.testing.assert_allclose(d, 4.0, atol=1e-9)
    with pytest.raises(ValueError, match="centre"):
        ref.offset(60.0)


def test_road_band_and_offroad_polygons() -> None:
    ref = ReferenceLine([Segment(100.0)])
    road = Road(ref, lane_offsets=(0.0, 4.0), lane_width=4.0)
    assert road.d_min == -2.0 and road.d_max == 6.0
    car_in = rectangle_corners(np.array([10.0, 2.0]), 0.0, 5.0, 2.0)
    car_out = rectangle_corners(np.array([10.0, 5.5]), 0.0, 5.0, 2.0)
    assert road.is_on_road(car_in) and not road.is_on_road(car_out)
    polys = road.offroad_polygons(0.0, 40.0, ds=10.0, depth=5.0)
    assert len(polys) == 8
    assert not np.any(polygons_overlap(car_in[None], np.array(polys)))
    assert np.any(polygons_overlap(car_out[None], np.array(polys)))


def test_bad_segments() -> None:
    with pytest.raises(ValueError, match="length"):
        Segment(-1.0)
    with pytest.raises(ValueError, match="at least one"):
        ReferenceLine([])


def test_offroad_polygons_cover_the_offroad_band_on_a_tight_bend() -> None:
    """Every point just outside the road (both sides, sampled in the Frenet frame on a 30 m
    radius bend) lies in one of the quadrilaterals: the chords are pushed in by the sagitta."""
    from safe_tube_env.planning.reference_line import ReferenceLine, Road, Segment

    ref = ReferenceLine([Segment(20.0), Segment(60.0, 1.0 / 30.0), Segment(20.0)])
    road = Road(ref, lane_offsets=(0.0, 4.0), lane_width=4.0, shoulder=1.0)
    quads = road.offroad_polygons(0.0, 100.0, ds=8.0, depth=5.0)
    rng = np.random.default_rng(0)
    s = rng.uniform(0.5, 99.5, 4000)
    side = rng.random(4000) < 0.5
    off = rng.uniform(1e-3, 4.0, 4000)
    d = np.where(side, road.d_max + off, road.d_min - off)
    x, y, _ = ref.frenet_to_cartesian(s, d)
    pts = np.column_stack((x, y))
    inside = np.zeros(len(pts), dtype=bool)
    for q in quads:
        e = np.roll(q, -1, axis=0) - q
        cross = e[None, :, 0] * (pts[:, None, 1] - q[None, :, 1]) - e[None, :, 1] * (
            pts[:, None, 0] - q[None, :, 0]
        )
        inside |= np.all(cross >= -1e-9, axis=1) | np.all(cross <= 1e-9, axis=1)
    assert inside.all(), f"{(~inside).sum()} off-road points not covered"
