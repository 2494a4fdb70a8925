"""The backup check's long-term envelope against a Monte-Carlo sample of its traffic model."""

from __future__ import annotations

import numpy as np
import pytest

from safe_tube_env.backup_envelope import (
    EnvelopeModel,
    PreparedObstacles,
    braking_travel,
    envelope_overlaps,
    envelope_polygons,
)
from safe_tube_env.geometry.shapes import polygons_overlap, rectangle_corners
from safe_tube_env.perception import PerceivedObstacle
from safe_tube_env.road.reference_line import ReferenceLine, Segment


def test_braking_travel_matches_a_fine_integration() -> None:
    brake, dt = 6.0, 1e-4
    for v0 in (0.0, 3.0, 17.5):
        v, s = v0, 0.0
        ts = np.arange(0.0, 5.0 + dt / 2, dt)
        sim = np.empty_like(ts)
        for k in range(ts.size):
            sim[k] = s
            s += max(v, 0.0) * dt - 0.5 * brake * dt * dt * (v > 0)
            v = max(v - brake * dt, 0.0)
        closed = braking_travel(v0, brake, ts)
        assert np.max(np.abs(closed - sim)) < 5e-3


def _inside_any(points: np.ndarray, polys: np.ndarray) -> np.ndarray:
    """Whether each point lies in some CCW convex polygon (half-plane test)."""
    edges = np.roll(polys, -1, axis=1) - polys  # (P, 4, 2)
    rel = points[:, None, None, :] - polys[None]  # (n, P, 4, 2)
    cross = edges[None, ..., 0] * rel[..., 1] - edges[None, ..., 1] * rel[..., 0]
    return np.any(np.all(cross >= -1e-9, axis=-1), axis=-1)


def _footprint_points(x: float, y: float, th: float, length: float, width: float) -> np.ndarray:
    u = np.linspace(-0.5, 0.5, 7)
    g = np.stack(np.meshgrid(u * length, u * width), -1).reshape(-1, 2)
    c, s = np.cos(th), np.sin(th)
    return np.stack((x + c * g[:, 0] - s * g[:, 1], y + s * g[:, 0] + c * g[:, 1]), -1)


@pytest.mark.parametrize("curvature", [0.0, 1.0 / 60.0, -1.0 / 40.0])
def test_lane_envelope_contains_every_sampled_footprint(curvature: float) -> None:
    """Sample true cars of the model (lane kept, speed within the accuracy, braking at most
    ``brake``, perceived with bounded errors); every footprint point must be covered."""
    rng = np.random.default_rng(1)
    lane = ReferenceLine([Segment(20.0), Segment(120.0, curvature), Segment(200.0)])
    model = EnvelopeModel(position_accuracy=0.2, speed_accuracy=0.2, brake=6.0, pieces=6)
    t0 = np.array([0.4, 1.5, 3.0, 0.0])
    t1 = np.array([0.5, 1.6, 3.1, 6.0])
    checked = 0
    for _ in range(60):
        s_true, d_true = rng.uniform(5.0, 40.0), rng.uniform(-0.5, 0.5)
        v_true = rng.uniform(0.0, 15.0)
        x, y, th = lane.frenet_to_cartesian(s_true, d_true)
        err = rng.uniform(-0.2, 0.2, size=2)
        state = np.array(
            [float(x) + err[0], float(y) + err[1], max(v_true + rng.uniform(-0.2, 0.2), 0.0), th]
        )
        ob = PerceivedObstacle(state=state, length=4.5, width=1.9, lane=lane)
        polys = envelope_polygons([ob], t0, t1, model)
        # a random braking profile: piecewise-constant deceleration in [0, brake]
        dt = 0.01
        times = np.arange(0.0, 6.0 + dt / 2, dt)
        decel = np.repeat(rng.uniform(0.0, 6.0, size=times.size // 50 + 1), 50)[: times.size]
        v, s = v_true, s_true
        for k, t in enumerate(times):
            for j in np.flatnonzero((t0 <= t + 1e-12) & (t <= t1 + 1e-12)):
                px, py, pth = lane.frenet_to_cartesian(s, d_true)
                pts = _footprint_points(float(px), float(py), float(pth), 4.5, 1.9)
                assert np.all(_inside_any(pts, polys[j])), (t, j, curvature)
                checked += 1
            s += v * dt
            v = max(v - decel[k] * dt, 0.0)
    assert checked > 1000


def test_constant_velocity_envelope_contains_headings_within_the_accuracy() -> None:
    rng = np.random.default_rng(2)
    model = EnvelopeModel(heading_accuracy=0.1)
    for _ in range(50):
        th_true = rng.uniform(-np.pi, np.pi)
        v = rng.uniform(0.0, 12.0)
        p0 = rng.uniform(-10.0, 10.0, size=2)
        th_hat = th_true + rng.uniform(-0.1, 0.1)
        state = np.array([*(p0 + rng.uniform(-0.2, 0.2, 2)), v + rng.uniform(-0.2, 0.2), th_hat])
        ob = PerceivedObstacle(
            state=np.maximum(state, [-np.inf, -np.inf, 0.0, -np.inf]), length=5.0, width=2.0
        )
        polys = envelope_polygons([ob], [2.0], [2.5], model)[0]
        for t in np.linspace(2.0, 2.5, 6):
            c = p0 + v * t * np.array([np.cos(th_true), np.sin(th_true)])
            pts = _footprint_points(c[0], c[1], th_true, 5.0, 2.0)
            assert np.all(_inside_any(pts, polys))


def test_envelope_is_not_the_whole_plane() -> None:
    """A leader at 10 m/s ahead: over [1, 1.1] s the envelope spans the braking range only."""
    lane = ReferenceLine([Segment(300.0)])
    ob = PerceivedObstacle(np.array([50.0, 0.0, 10.0, 0.0]), 5.0, 2.0, lane)
    polys = envelope_polygons([ob], [1.0], [1.1], EnvelopeModel())[0]
    x = polys[..., 0]
    e = np.sqrt(2.0) * 0.2
    assert x.min() == pytest.approx(50.0 + braking_travel(9.8, 6.0, 1.0) - e - 2.5, abs=1e-9)
    assert x.max() == pytest.approx(50.0 + 10.2 * 1.1 + e + 2.5, abs=1e-9)
    assert np.abs(polys[..., 1]).max() == pytest.approx(1.0 + e, abs=1e-9)


def test_envelope_rejects_bad_input() -> None:
    ob = PerceivedObstacle(np.array([0.0, 0.0, 1.0, 0.0]), 5.0, 2.0)
    with pytest.raises(ValueError, match="t0 <= t1"):
        envelope_polygons([ob], [1.0], [0.5], EnvelopeModel())
    with pytest.raises(ValueError, match="brake"):
        EnvelopeModel(brake=0.0)
    with pytest.raises(ValueError, match="pieces"):
        EnvelopeModel(pieces=0)
    assert rectangle_corners(np.zeros(2), 0.0, 1.0, 1.0).shape == (4, 2)


def test_prepared_subset_gives_the_same_envelope_as_the_full_set() -> None:
    lane_a = ReferenceLine([Segment(50.0), Segment(80.0, 1.0 / 70.0)])
    lane_b = ReferenceLine([Segment(300.0)], start=(0.0, 4.0, 0.0))
    obs = [
        PerceivedObstacle(np.array([10.0, 0.3, 8.0, 0.05]), 5.0, 2.0, lane_a),
        PerceivedObstacle(np.array([30.0, 4.0, 3.0, np.pi]), 4.0, 1.8, lane_b),
        PerceivedObstacle(np.array([20.0, -9.0, 6.0, 1.2]), 5.0, 2.0),
        PerceivedObstacle(np.array([60.0, 0.0, 12.0, 0.0]), 5.0, 2.0, lane_a),
    ]
    model = EnvelopeModel(pieces=4)
    prep = PreparedObstacles.from_obstacles(obs, indices=[3, 5, 7, 9])
    full = envelope_polygons(prep, [0.5, 2.0], [0.6, 3.0], model)
    rows = [3, 1, 2]
    sub = prep.subset(rows)
    assert list(sub.indices) == [9, 5, 7]
    part = envelope_polygons(sub, [0.5, 2.0], [0.6, 3.0], model)
    cols = np.concatenate([np.arange(4 * r, 4 * r + 4) for r in rows])
    np.testing.assert_allclose(part, full[:, cols], atol=1e-12)
    np.testing.assert_allclose(
        envelope_polygons([obs[r] for r in rows], [0.5, 2.0], [0.6, 3.0], model), part, atol=1e-12
    )


def test_envelope_overlaps_agrees_with_the_exact_polygon_test() -> None:
    """The compiled rest check against shapes.polygons_overlap on random rectangles."""
    rng = np.random.default_rng(5)
    lane = ReferenceLine([Segment(40.0), Segment(60.0, 1.0 / 50.0), Segment(100.0)])
    model = EnvelopeModel()
    agree = hits = 0
    for _ in range(300):
        ob = PerceivedObstacle(
            np.array([rng.uniform(0, 40), rng.uniform(-2, 2), rng.uniform(0, 12), 0.1]),
            5.0,
            2.0,
            lane if rng.uniform() < 0.7 else None,
        )
        rect = rectangle_corners(
            rng.uniform([-10, -15], [90, 25]), rng.uniform(-np.pi, np.pi), 5.6, 2.6
        )
        t0 = rng.uniform(0.0, 4.0)
        polys = envelope_polygons([ob], [t0], [t0 + 6.0], model)[0]
        exact = bool(np.any(polygons_overlap(rect[None], polys)))
        assert envelope_overlaps(rect, [ob], t0, t0 + 6.0, model) == exact
        agree += 1
        hits += exact
    assert agree == 300 and 20 < hits < 280  # both verdicts occur
