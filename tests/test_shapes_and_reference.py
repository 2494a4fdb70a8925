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
from safe_tube_env.road.reference_line import ReferenceLine, Road, Segment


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
    from safe_tube_env.road.reference_line import ReferenceLine, Road, Segment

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


# ------------------------------------------------ compiled projection / evaluation kernels
_LINES = (
    ReferenceLine([Segment(30.0), Segment(40.0, 1 / 35.0), Segment(25.0, -1 / 50.0)], (2, -1, 0.4)),
    ReferenceLine([Segment(100.0)]),
    ReferenceLine([Segment(10.0, 1 / 8.0), Segment(15.0, -1 / 12.0), Segment(40.0)], (-5, 3, -2)),
)


def _dense_samples(ref: ReferenceLine, ds: float, margin: float) -> tuple[np.ndarray, ...]:
    """Independent truth: integrate ``(cos theta, sin theta)`` with the known piecewise-linear
    heading (trapezoid rule, step ``ds``) from the start pose; returns ``s, x, y, theta``."""
    knots = np.concatenate(([0.0], np.cumsum([g.length for g in ref.segments])))
    kappas = np.array([g.curvature for g in ref.segments])
    x0, y0, th0 = ref.start

    def heading(s: np.ndarray) -> np.ndarray:
        i = np.clip(np.searchsorted(knots, s, side="right") - 1, 0, len(kappas) - 1)
        inside = (s >= 0.0) & (s <= knots[-1])
        base = th0 + np.concatenate(([0.0], np.cumsum(kappas * np.diff(knots))))
        th = base[i] + np.where(inside, kappas[i] * (s - knots[i]), 0.0)
        return np.where(s < 0.0, th0, np.where(s > knots[-1], base[-1], th))

    out = []
    for s in (np.arange(0.0, -margin - ds, -ds), np.arange(0.0, knots[-1] + margin + ds, ds)):
        th = heading(s)
        step = (
            np.diff(s)[:, None]
            * 0.5
            * (
                np.stack((np.cos(th[1:]), np.sin(th[1:])), -1)
                + np.stack((np.cos(th[:-1]), np.sin(th[:-1])), -1)
            )
        )
        xy = np.concatenate(([[x0, y0]], np.array([x0, y0]) + np.cumsum(step, axis=0)))
        out.append((s, xy[:, 0], xy[:, 1], th))
    back, fwd = out
    return tuple(np.concatenate((b[:0:-1], f)) for b, f in zip(back, fwd, strict=True))


@pytest.mark.parametrize("ref", _LINES)
def test_evaluate_matches_integrated_heading(ref: ReferenceLine) -> None:
    s, x, y, th = _dense_samples(ref, 1e-3, 50.0)
    pick = np.random.default_rng(3).choice(len(s), 3000)
    ex, ey, eth, ek = ref.evaluate(s[pick])
    np.testing.assert_allclose(ex, x[pick], atol=1e-6)
    np.testing.assert_allclose(ey, y[pick], atol=1e-6)
    np.testing.assert_allclose(eth, th[pick], atol=1e-12)
    # scalar path: numpy float64 scalars, bitwise equal to the array path
    for j in pick[:200]:
        one = ref.evaluate(float(s[j]))
        assert all(type(z) is np.float64 for z in one)
        assert one == tuple(z[pick == j][0] for z in (ex, ey, eth, ek))
    assert ref.evaluate(s[pick].reshape(30, 100))[0].shape == (30, 100)


@pytest.mark.parametrize("ref", _LINES)
def test_to_frenet_is_the_brute_force_closest_point(ref: ReferenceLine) -> None:
    ds = 2e-3
    s_bf, x_bf, y_bf, th_bf = _dense_samples(ref, ds, 120.0)
    rng = np.random.default_rng(4)
    lo, hi = np.array([x_bf.min(), y_bf.min()]), np.array([x_bf.max(), y_bf.max()])
    mid, half = 0.5 * (lo + hi), 0.5 * (hi - lo)
    # points around the line, far beyond both ends included (samples reach 120 m past them)
    pts = mid + rng.uniform(-0.6, 0.6, (300, 2)) * np.maximum(half, 20.0)
    s, d = ref.to_frenet(pts)
    checked = 0
    for p, sj, dj in zip(pts, s, d, strict=True):
        dist = np.hypot(x_bf - p[0], y_bf - p[1])
        j = int(np.argmin(dist))
        if j in (0, len(dist) - 1):
            continue  # closest point outside the sampled range
        near = s_bf[dist <= dist[j] + 1e-6]
        if np.ptp(near) > 1.0:
            continue  # (near-)tie between distant parts of the line
        checked += 1
        assert abs(sj - s_bf[j]) <= ds
        assert abs(abs(dj) - dist[j]) <= 1e-5
        if dist[j] > 1e-3:  # left of the tangent <=> d > 0
            t = np.array([np.cos(th_bf[j]), np.sin(th_bf[j])])
            cross = t[0] * (p[1] - y_bf[j]) - t[1] * (p[0] - x_bf[j])
            assert np.sign(cross) == np.sign(dj)
    assert checked > 250
    # one point: 0-d arrays, equal to the batched result; (..., k, 2) keeps the leading shape
    for p, sj, dj in zip(pts[:50], s[:50], d[:50], strict=True):
        s1, d1 = ref.to_frenet(p)
        assert s1.shape == () and d1.shape == () and s1 == sj and d1 == dj
    s3, d3 = ref.to_frenet(pts[:24].reshape(2, 3, 4, 2))
    assert s3.shape == d3.shape == (2, 3, 4)
    np.testing.assert_array_equal(s3.ravel(), s[:24])


@pytest.mark.parametrize("ref", _LINES)
def test_frenet_round_trip_far_ends_and_joints(ref: ReferenceLine) -> None:
    rng = np.random.default_rng(5)
    knots = np.concatenate(([0.0], np.cumsum([g.length for g in ref.segments])))
    kmax = max(abs(g.curvature) for g in ref.segments)
    dmax = 0.4 / kmax if kmax > 0 else 50.0
    s = np.concatenate(
        (
            rng.uniform(-1500.0, 0.0, 500),
            rng.uniform(ref.length, ref.length + 1500.0, 500),
            np.repeat(knots, 40) + rng.uniform(-1e-6, 1e-6, 40 * len(knots)),
        )
    )
    d = rng.uniform(-dmax, dmax, s.size)
    # beyond the ends the line is a straight tangent: far offsets, as long as the point is still
    # nearer to its tangent foot than to the rest of the line
    beyond = np.maximum(-s, s - ref.length)[:1000]
    d[:1000] = rng.uniform(-1.0, 1.0, 1000) * np.minimum(0.5 * beyond, 200.0)
    x, y, _ = ref.frenet_to_cartesian(s, d)
    s2, d2 = ref.to_frenet(np.stack((x, y), -1))
    np.testing.assert_allclose(s2[:1000], s[:1000], atol=1e-8)
    np.testing.assert_allclose(d2, d, atol=1e-8)
    # within ~1e-6 m of a joint two segments' closest points tie to rounding (their distances
    # differ by ~ds^2 / |d|), so s is only determined to ~sqrt(eps) |d|
    np.testing.assert_allclose(s2[1000:], s[1000:], atol=1e-6)


def test_reference_line_pickles_with_its_kernel_table() -> None:
    import pickle

    ref = _LINES[0]
    back = pickle.loads(pickle.dumps(ref))
    assert back == ref
    np.testing.assert_array_equal(back._table, ref._table)
    pts = np.random.default_rng(6).uniform(-20, 90, (50, 2))
    np.testing.assert_array_equal(back.to_frenet(pts)[0], ref.to_frenet(pts)[0])


def test_to_frenet_nan_and_bad_shapes() -> None:
    ref = _LINES[0]
    s, d = ref.to_frenet(np.array([[np.nan, 1.0], [3.0, 1.0]]))
    assert np.isnan(s[0]) and np.isnan(d[0]) and np.isfinite(s[1])
    s0, d0 = ref.to_frenet([np.nan, 0.0])
    assert np.isnan(s0) and np.isnan(d0)
    with pytest.raises(IndexError):
        ref.to_frenet(np.zeros((3, 1)))
