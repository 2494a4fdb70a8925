"""Tests of the two-stage prediction: soundness (Monte Carlo), tightness, exact interval helpers,
the Occupancy container and its per-obstacle hulls."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial import ConvexHull

from safe_tube_env.geometry.shapes import rectangle_corners
from safe_tube_env.perception import PerceivedObstacle
from safe_tube_env.prediction import (
    Occupancy,
    PredictionConfig,
    footprint_extent,
    interval_cos,
    predict,
    reachable_boxes,
    reachable_polygons,
    sample_obstacle_model,
)
from safe_tube_env.road.reference_line import ReferenceLine, Segment

DT = 0.1


def _inside(pts: np.ndarray, poly: np.ndarray, tol: float = 1e-9) -> np.ndarray:
    """Whether points (..., 2) lie in the CCW convex polygon (v, 2), ``tol`` m outside allowed."""
    edge = np.roll(poly, -1, axis=0) - poly
    normal = np.stack((edge[:, 1], -edge[:, 0]), axis=-1)  # outward for CCW
    normal /= np.linalg.norm(normal, axis=-1, keepdims=True)
    dist = pts @ normal.T - np.einsum("ed,ed->e", poly, normal)
    return np.all(dist <= tol, axis=-1)


def _union_area(polys: np.ndarray, res: float = 0.02) -> float:
    """Area of a union of convex CCW polygons (p, v, 2), m², by counting ``res`` grid cells."""
    lo = polys.reshape(-1, 2).min(axis=0)
    hi = polys.reshape(-1, 2).max(axis=0)
    xs = np.arange(lo[0] + 0.5 * res, hi[0], res)
    ys = np.arange(lo[1] + 0.5 * res, hi[1], res)
    grid = np.stack(np.meshgrid(xs, ys, indexing="ij"), axis=-1)
    hit = np.zeros(grid.shape[:2], dtype=bool)
    for poly in polys:
        hit |= _inside(grid, poly, tol=0.0)
    return float(hit.sum()) * res * res


def _check_soundness(state: np.ndarray, cfg: PredictionConfig, n_traj: int, seed: int) -> float:
    """Fraction of (trajectory, step) pairs whose footprint stays in the step's box."""
    length, width = 4.8, 1.9
    n_steps = 5
    lo, hi = reachable_boxes(state[None], np.array([length]), np.array([width]), n_steps, DT, cfg)
    times, traj = sample_obstacle_model(
        state, n_traj, n_steps * DT, cfg, np.random.default_rng(seed), switch_dt=0.01
    )
    corners = rectangle_corners(traj[..., :2], traj[..., 3], length, width)  # (n, n_t, 4, 2)
    inside = np.ones(n_traj, dtype=bool)
    for k in range(1, n_steps + 1):
        in_step = (times >= (k - 1) * DT - 1e-12) & (times <= k * DT + 1e-12)
        pts = corners[:, in_step]
        ok = np.all((pts >= lo[k - 1, 0] - 1e-9) & (pts <= hi[k - 1, 0] + 1e-9), axis=(1, 2, 3))
        inside &= ok
    return float(inside.mean())


@pytest.mark.parametrize(
    ("state", "cfg"),
    [
        (np.array([3.0, -1.0, 10.0, 0.3]), PredictionConfig()),
        (np.array([0.0, 0.0, 1.0, np.pi - 0.05]), PredictionConfig()),  # stops, heading wraps
        (
            np.array([0.0, 0.0, 12.0, -1.2]),
            PredictionConfig(omega_max=1.2, a_lat_max=4.0, v_max=12.5, a_min=-3.0, a_max=2.0),
        ),
    ],
)
def test_short_term_boxes_are_sound_monte_carlo(state: np.ndarray, cfg: PredictionConfig) -> None:
    assert _check_soundness(state, cfg, n_traj=700, seed=1) == 1.0


def _check_polygon_soundness(
    state: np.ndarray, cfg: PredictionConfig, n_traj: int, seed: int, shrink: float = 1.0
) -> tuple[float, float]:
    """Fractions of trajectories sound at every step for the split polygons.

    ``any``: at each step some polygon of the step contains the four footprint corners at every
    1 ms sample of the step interval (so, by convexity, the footprint over the interval). ``own``:
    the polygon of the trajectory's own heading subset does, the subset being recomputed from the
    documented partition (heading at the middle of the step, ``Th = theta0 +- (unc + omega_max
    t)``; only for ``a_lat_max = inf``, else reported as 1). ``shrink < 1`` scales the polygons
    about their centroids, to show that the check detects a bound that is too small.
    """
    length, width = 4.8, 1.9
    n_steps = 5
    polys, owner = reachable_polygons(state[None], length, width, n_steps, DT, cfg)
    assert polys.shape == (n_steps, cfg.splits, 4, 2)
    np.testing.assert_array_equal(owner, np.zeros(cfg.splits, dtype=np.int64))
    centre = polys.mean(axis=2, keepdims=True)
    polys = centre + shrink * (polys - centre)
    times, traj = sample_obstacle_model(
        state, n_traj, n_steps * DT, cfg, np.random.default_rng(seed), switch_dt=0.01
    )
    corners = rectangle_corners(traj[..., :2], traj[..., 3], length, width)  # (n, n_t, 4, 2)
    ok_any = np.ones(n_traj, dtype=bool)
    ok_own = np.ones(n_traj, dtype=bool)
    unc = cfg.state_uncertainty[3]
    for k in range(1, n_steps + 1):
        in_step = (times >= (k - 1) * DT - 1e-12) & (times <= k * DT + 1e-12)
        pts = corners[:, in_step].reshape(n_traj, -1, 2)
        inside = np.stack([_inside(pts, poly).all(axis=1) for poly in polys[k - 1]], axis=1)
        ok_any &= inside.any(axis=1)
        if np.isinf(cfg.a_lat_max):
            t_p = (k - 1) * DT + np.ceil(cfg.substeps / 2) * DT / cfg.substeps
            theta_p = traj[:, int(np.argmin(np.abs(times - t_p))), 3]
            lo = state[3] - unc - cfg.omega_max * t_p
            sub_width = 2.0 * (unc + cfg.omega_max * t_p) / cfg.splits
            j = np.clip(np.floor((theta_p - lo) / sub_width).astype(int), 0, cfg.splits - 1)
            ok_own &= inside[np.arange(n_traj), j]
    return float(ok_any.mean()), float(ok_own.mean())


@pytest.mark.parametrize(
    ("state", "cfg"),
    [
        (np.array([3.0, -1.0, 10.0, 0.3]), PredictionConfig()),
        (np.array([0.0, 0.0, 1.0, np.pi - 0.05]), PredictionConfig()),  # stops, heading wraps
        (np.array([0.0, 0.0, 4.0, 0.5]), PredictionConfig(omega_max=1.2)),  # wide heading fan
        (  # heading nearly unknown: subsets of about 1 rad, the whole circle covered
            np.array([1.0, 2.0, 6.0, -2.0]),
            PredictionConfig(state_uncertainty=(0.3, 0.1, 0.5, 2.5), omega_max=2.0),
        ),
        (np.array([2.0, 1.0, 10.0, np.pi / 4]), PredictionConfig(splits=3, frame="axis")),
        (
            np.array([0.0, 0.0, 12.0, -1.2]),
            PredictionConfig(omega_max=1.2, a_lat_max=4.0, v_max=12.5, a_min=-3.0, a_max=2.0),
        ),
    ],
)
def test_split_polygons_are_sound_monte_carlo(state: np.ndarray, cfg: PredictionConfig) -> None:
    # the claim of reachable_polygons: every trajectory stays, over each whole step interval, in
    # the rectangle of its own heading subset (hence in the union)
    assert _check_polygon_soundness(state, cfg, n_traj=600, seed=2) == (1.0, 1.0)


def test_soundness_check_detects_a_slightly_small_bound() -> None:
    # the Monte-Carlo check has the power to fail: polygons shrunk by 1 % about their centroids
    # lose trajectories (about 4 % of them), so the sides of the bound are nearly tight
    state = np.array([3.0, -1.0, 10.0, 0.3])
    ok_any, ok_own = _check_polygon_soundness(state, PredictionConfig(), 600, seed=2, shrink=0.99)
    assert ok_any < 0.99 and ok_own < 0.99


@pytest.mark.parametrize("heading", [0.0, np.pi / 4])
def test_split_polygons_meet_tightness_goal(heading: float) -> None:
    # union area of the step-5 polygons ([0.4, 0.5] s) over the area of the convex hull of the
    # sampled footprints in that interval, car at 10 m/s, default (paper-level) noise. The samples
    # lie in the reachable set, so their hull only grows with the sample size: with 2000
    # trajectories the ratio is an upper estimate of the benchmark's 10^4-sample value (1.11 /
    # 1.13 at 0° / 45°, benchmarks/results/prediction_soundness.md). The threshold is the
    # tightness goal, 1.15; the 2 cm raster's area error is below 0.2 %.
    state = np.array([0.0, 0.0, 10.0, heading])
    cfg = PredictionConfig()
    polys, _ = reachable_polygons(state[None], 5.0, 2.0, 5, DT, cfg)
    times, traj = sample_obstacle_model(
        state, 2000, 0.5, cfg, np.random.default_rng(11), switch_dt=0.01
    )
    sel = times >= 0.4 - 1e-12
    pts = rectangle_corners(traj[:, sel, :2], traj[:, sel, 3], 5.0, 2.0).reshape(-1, 2)
    hull = ConvexHull(pts[ConvexHull(pts).vertices]).volume
    ratio = _union_area(polys[4]) / hull
    assert 1.0 < ratio <= 1.15
    # the single axis-aligned box of the same model is far looser (1.41 / 1.96)
    box, _ = reachable_polygons(
        state[None], 5.0, 2.0, 5, DT, PredictionConfig(splits=1, frame="axis")
    )
    assert _union_area(box[4]) / hull > 1.35


def test_single_axis_split_reproduces_reachable_boxes() -> None:
    rng = np.random.default_rng(4)
    states = np.column_stack(
        (
            rng.uniform(-20.0, 20.0, 6),
            rng.uniform(-5.0, 5.0, 6),
            rng.uniform(0.0, 25.0, 6),
            rng.uniform(-np.pi, np.pi, 6),
        )
    )
    lengths, widths = rng.uniform(3.5, 6.0, 6), rng.uniform(1.6, 2.2, 6)
    for base in (PredictionConfig(), PredictionConfig(a_lat_max=3.0, omega_max=1.0, substeps=7)):
        cfg = PredictionConfig(
            splits=1,
            frame="axis",
            a_lat_max=base.a_lat_max,
            omega_max=base.omega_max,
            substeps=base.substeps,
        )
        polys, owner = reachable_polygons(states, lengths, widths, 5, DT, cfg)
        lo, hi = reachable_boxes(states, lengths, widths, 5, DT, cfg)
        corners = np.stack(
            (
                lo,
                np.stack((hi[..., 0], lo[..., 1]), -1),
                hi,
                np.stack((lo[..., 0], hi[..., 1]), -1),
            ),
            axis=-2,
        )  # CCW from the lower-left corner, (K, n, 4, 2)
        np.testing.assert_allclose(polys, corners, atol=1e-9)
        np.testing.assert_array_equal(owner, np.arange(6))


def test_split_polygons_are_ccw_rectangles_along_their_subset_heading() -> None:
    state = np.array([0.0, 0.0, 10.0, 0.4])
    cfg = PredictionConfig()
    polys, _ = reachable_polygons(state[None], 5.0, 2.0, 5, DT, cfg)
    edges = np.roll(polys, -1, axis=-2) - polys
    cross = edges[..., 0] * np.roll(edges, -1, axis=-2)[..., 1] - (
        edges[..., 1] * np.roll(edges, -1, axis=-2)[..., 0]
    )
    assert np.all(cross > 0.0)  # CCW, convex
    dots = np.einsum("...d,...d->...", edges, np.roll(edges, -1, axis=-2))
    np.testing.assert_allclose(dots, 0.0, atol=1e-9)  # right angles
    # first edge (back-right to front-right) points along the middle of the subset's headings
    axis_angle = np.arctan2(edges[..., 0, 1], edges[..., 0, 0])  # (K, m)
    t_p = (np.arange(1, 6) - 0.5) * DT
    half = 0.1 + cfg.omega_max * t_p
    m = cfg.splits
    mids = state[3] - half[:, None] + (2 * np.arange(m) + 1)[None, :] * half[:, None] / m
    np.testing.assert_allclose(axis_angle, mids, atol=1e-9)


def test_boxes_are_tight_against_sampled_extent() -> None:
    # box area over the area of the samples' own bounding box: measures our over-approximation
    cfg = PredictionConfig()
    state = np.array([0.0, 0.0, 10.0, 0.0])
    lo, hi = reachable_boxes(state[None], np.array([5.0]), np.array([2.0]), 5, DT, cfg)
    times, traj = sample_obstacle_model(state, 1500, 0.5, cfg, np.random.default_rng(3))
    corners = rectangle_corners(traj[..., :2], traj[..., 3], 5.0, 2.0)
    pts = corners[:, times >= 0.4 - 1e-12].reshape(-1, 2)
    ratio = np.prod(hi[-1, 0] - lo[-1, 0]) / np.prod(pts.max(axis=0) - pts.min(axis=0))
    assert 1.0 <= ratio < 1.05


def test_boxes_grow_and_cover_current_footprint() -> None:
    cfg = PredictionConfig()
    state = np.array([5.0, 2.0, 8.0, 0.7])
    lo, hi = reachable_boxes(state[None], np.array([4.0]), np.array([2.0]), 5, DT, cfg)
    fp = rectangle_corners(state[:2], state[3], 4.0, 2.0)
    assert np.all(fp >= lo[0, 0]) and np.all(fp <= hi[0, 0])
    # the position-uncertainty box is included at t = 0
    assert np.all(lo[0, 0] <= fp.min(axis=0) - 0.2 + 1e-12)
    assert np.all(np.diff(hi[:, 0, 0]) > 0.0)  # moves forward (cos 0.7 > 0)


@settings(max_examples=60, deadline=None)
@given(
    lo=st.floats(-10.0, 10.0),
    width=st.floats(0.0, 7.0),
)
def test_interval_cos_exact(lo: float, width: float) -> None:
    hi = lo + width
    grid = np.linspace(lo, hi, 20001)
    cmin, cmax = interval_cos(np.array(lo), np.array(hi))
    assert cmin <= np.cos(grid).min() + 1e-12 and cmax >= np.cos(grid).max() - 1e-12
    assert cmin >= np.cos(grid).min() - 1e-6 and cmax <= np.cos(grid).max() + 1e-6


@settings(max_examples=40, deadline=None)
@given(lo=st.floats(-4.0, 4.0), width=st.floats(0.0, 3.5), length=st.floats(0.5, 6.0))
def test_footprint_extent_exact(lo: float, width: float, length: float) -> None:
    th = np.linspace(lo, lo + width, 4001)
    corners = rectangle_corners(np.zeros((th.size, 2)), th, length, 1.8)
    hx, hy = footprint_extent(np.array(lo), np.array(lo + width), np.array(length), np.array(1.8))
    assert hx == pytest.approx(np.abs(corners[..., 0]).max(), abs=1e-5)
    assert hy == pytest.approx(np.abs(corners[..., 1]).max(), abs=1e-5)
    assert hx >= np.abs(corners[..., 0]).max() - 1e-12


def test_predict_shapes_and_stages() -> None:
    lane = ReferenceLine([Segment(100.0)])
    obs = [
        PerceivedObstacle(np.array([10.0, 0.3, 8.0, 0.05]), 5.0, 2.0, lane),
        PerceivedObstacle(np.array([30.0, -20.0, 5.0, np.pi / 2]), 4.5, 1.8, None),
    ]
    occ = predict(obs, horizon=3.0, dt=DT)
    m = PredictionConfig().splits
    assert occ.polygons.shape == (30, 2 * m, 4, 2)
    assert occ.n_obstacles == 2 and occ.n_polygons == 2 * m
    np.testing.assert_array_equal(occ.owner, np.repeat([0, 1], m))
    assert occ.short_term_steps == 5
    np.testing.assert_allclose(occ.times, DT * np.arange(1, 31))
    assert occ.at(1).shape == (2 * m, 4, 2)
    assert occ.of_obstacle(1).shape == (30, m, 4, 2)
    assert occ.interval(3) == pytest.approx((0.2, 0.3))
    # the short-term stage is reachable_polygons of the perceived states
    states = np.stack([o.state for o in obs])
    expected, _ = reachable_polygons(states, [5.0, 4.5], [2.0, 1.8], 5, DT, PredictionConfig())
    np.testing.assert_array_equal(occ.polygons[:5], expected)
    # with splits=1, frame="axis" the short-term polygons are the axis-aligned boxes
    occ1 = predict(obs, horizon=3.0, dt=DT, config=PredictionConfig(splits=1, frame="axis"))
    assert occ1.polygons.shape == (30, 2, 4, 2)
    box = occ1.at(5)[0]
    assert np.allclose(box[0, 1], box[1, 1]) and np.allclose(box[1, 0], box[2, 0])
    cfg1 = PredictionConfig(splits=1, frame="axis")
    lo, hi = reachable_boxes(states, np.array([5.0, 4.5]), np.array([2.0, 1.8]), 5, DT, cfg1)
    np.testing.assert_allclose(occ1.polygons[:5].min(axis=2), lo, atol=1e-9)
    np.testing.assert_allclose(occ1.polygons[:5].max(axis=2), hi, atol=1e-9)
    # long term: the particle footprint, the same on all m slots of an obstacle
    np.testing.assert_array_equal(occ.of_obstacle(0)[5:], occ.of_obstacle(0)[5:, :1].repeat(m, 1))
    np.testing.assert_array_equal(occ.polygons[5:, ::m], occ1.polygons[5:])
    # lane follower keeps its lateral offset (0.3) and moves at 8 m/s along the lane
    last = occ.of_obstacle(0)[29, 0]
    centre = last.mean(axis=0)
    assert centre[1] == pytest.approx(0.3, abs=1e-9)
    assert centre[0] == pytest.approx(10.0 + 8.0 * 2.95, abs=1e-6)
    # swept footprint covers the motion of the step: length 5 + 0.8
    assert np.ptp(last[:, 0]) == pytest.approx(5.8, abs=1e-9)
    # constant-velocity car goes straight north
    cv = occ.of_obstacle(1)[29, 0].mean(axis=0)
    assert cv == pytest.approx([30.0, -20.0 + 5.0 * 2.95], abs=1e-6)


def test_long_term_follows_curved_lane() -> None:
    lane = ReferenceLine([Segment(20.0), Segment(60.0, curvature=1.0 / 40.0)])
    s0 = 25.0
    x, y, th = lane.frenet_to_cartesian(s0, 0.0)
    obs = [PerceivedObstacle(np.array([float(x), float(y), 10.0, float(th)]), 5.0, 2.0, lane)]
    occ = predict(obs, horizon=3.0, dt=DT)
    centres = occ.polygons[occ.short_term_steps :, 0].mean(axis=1)
    s, d = lane.to_frenet(centres)
    assert np.all(np.abs(d) < 0.35)  # chord midpoints sit slightly inside the arc
    assert np.all(np.diff(s) > 0.9)


def test_union_and_empty() -> None:
    obs = [PerceivedObstacle(np.array([0.0, 0.0, 5.0, 0.0]), 4.0, 2.0)]
    occ = predict(obs, horizon=1.0, dt=DT)
    m = occ.n_polygons
    u = occ.union(0.0, 0.25)  # steps [0, .1], [.1, .2], [.2, .3]
    assert u.shape == (3 * m, 4, 2)
    np.testing.assert_array_equal(u, occ.polygons[:3].reshape(-1, 4, 2))
    np.testing.assert_array_equal(occ.union_owner(0.0, 0.25), np.zeros(3 * m))
    assert occ.union(0.3, 0.3).shape == (2 * m, 4, 2)  # both steps that contain t = 0.3
    assert occ.union(5.0, 6.0).shape == (0, 4, 2)
    with pytest.raises(ValueError, match="t0 <= t1"):
        occ.union(1.0, 0.5)
    empty = predict([], horizon=4.0, dt=DT)
    assert empty.polygons.shape == (40, 0, 4, 2)
    assert empty.union(0.0, 0.25).shape == (0, 4, 2)
    assert empty.n_obstacles == 0
    assert empty.obstacle_hulls(0.0, 0.5) == []
    with pytest.raises(ValueError, match="step k"):
        empty.at(0)


def test_select_and_owner_validation() -> None:
    obs = [
        PerceivedObstacle(np.array([0.0, 0.0, 5.0, 0.0]), 4.0, 2.0),
        PerceivedObstacle(np.array([20.0, 3.0, 8.0, 0.2]), 4.5, 1.8),
        PerceivedObstacle(np.array([-10.0, -3.0, 0.0, 1.0]), 5.0, 2.0),
    ]
    occ = predict(obs, horizon=1.0, dt=DT)
    sub = occ.select([2, 0])
    assert sub.n_obstacles == 2
    np.testing.assert_array_equal(sub.of_obstacle(0), occ.of_obstacle(2))
    np.testing.assert_array_equal(sub.of_obstacle(1), occ.of_obstacle(0))
    with pytest.raises(ValueError, match="distinct"):
        occ.select([1, 1])
    with pytest.raises(ValueError, match="every obstacle index"):
        Occupancy(np.zeros((1, 2, 4, 2)), np.ones(1), 0.1, 0, owner=np.array([0, 2]))
    with pytest.raises(ValueError, match="owner"):
        Occupancy(np.zeros((1, 2, 4, 2)), np.ones(1), 0.1, 0, owner=np.array([0.0, 1.0]))


def _turns(hull: np.ndarray) -> np.ndarray:
    """Cross products of consecutive edges of a closed polygon (> 0: strictly convex CCW)."""
    e = np.roll(hull, -1, axis=0) - hull
    f = np.roll(e, -1, axis=0)
    return e[:, 0] * f[:, 1] - e[:, 1] * f[:, 0]


def test_obstacle_hulls_contain_every_polygon_and_are_convex() -> None:
    lane = ReferenceLine([Segment(30.0), Segment(60.0, curvature=1.0 / 30.0)])
    x, y, th = lane.frenet_to_cartesian(25.0, 0.5)
    obs = [
        PerceivedObstacle(np.array([float(x), float(y), 12.0, float(th)]), 5.0, 2.0, lane),
        PerceivedObstacle(np.array([30.0, -20.0, 5.0, np.pi / 2]), 4.5, 1.8, None),
        PerceivedObstacle(np.array([-5.0, 4.0, 0.0, 2.5]), 4.0, 1.8, None),  # standing
    ]
    occ = predict(obs, horizon=2.0, dt=DT)
    for t0, t1 in ((0.0, 0.0), (0.0, 0.25), (0.0, 0.5), (0.35, 1.5), (1.95, 3.0)):
        hulls = occ.obstacle_hulls(t0, t1)
        polys, own = occ.union(t0, t1), occ.union_owner(t0, t1)
        assert len(hulls) == 3
        for i, hull in enumerate(hulls):
            pts = polys[own == i].reshape(-1, 2)
            assert hull.ndim == 2 and hull.shape[1] == 2 and hull.shape[0] >= 3
            assert np.all(_turns(hull) > 0.0)  # convex, CCW, no collinear vertex
            assert np.all(_inside(pts, hull, tol=1e-9))  # contains every polygon
            # and is the smallest such polygon: its vertices are polygon vertices, its area
            # is qhull's hull area of the points
            assert np.all(np.min(np.linalg.norm(hull[:, None] - pts[None], axis=-1), axis=1) == 0)
            assert _hull_area(hull) == pytest.approx(ConvexHull(pts).volume, rel=1e-9)
    # no step meets the window: empty hulls
    assert all(h.shape == (0, 2) for h in occ.obstacle_hulls(5.0, 6.0))
    # degenerate polygons: a point and a segment
    pts = np.zeros((1, 3, 4, 2))
    pts[0, 0] = [[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]]
    pts[0, 1] = [2.0, 2.0]
    pts[0, 2] = [[0.0, 0.0], [1.0, 1.0], [2.0, 2.0], [0.5, 0.5]]
    deg = Occupancy(pts, np.array([0.1]), 0.1, 1).obstacle_hulls(0.0, 0.1)
    np.testing.assert_array_equal(deg[0], [[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]])
    np.testing.assert_array_equal(deg[1], [[2.0, 2.0]])
    np.testing.assert_array_equal(deg[2], [[0.0, 0.0], [2.0, 2.0]])


def _hull_area(poly: np.ndarray) -> float:
    x, y = poly[:, 0], poly[:, 1]
    return 0.5 * float(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1)))


def test_config_validation() -> None:
    with pytest.raises(ValueError, match="state_uncertainty"):
        PredictionConfig(state_uncertainty=(0.1, 0.1, -0.1, 0.1))
    with pytest.raises(ValueError, match="a_min <= a_max"):
        PredictionConfig(a_min=2.0, a_max=1.0)
    with pytest.raises(ValueError, match="substeps"):
        PredictionConfig(substeps=0)
    with pytest.raises(ValueError, match="splits"):
        PredictionConfig(splits=0)
    with pytest.raises(ValueError, match="frame"):
        PredictionConfig(frame="body")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="dt"):
        predict([], horizon=1.0, dt=0.0)
    with pytest.raises(ValueError, match="shape"):
        Occupancy(polygons=np.zeros((2, 1, 3, 2)), times=np.zeros(2), dt=0.1, short_term_steps=0)


def _reference_long_term(obs: list[PerceivedObstacle], times: np.ndarray) -> np.ndarray:
    """Plain-python long-term stage, (T - 1, n, 4, 2): each particle moved along its lane with the
    lane's public Frenet maps (or at constant velocity), its footprint swept along each chord."""
    out = np.empty((times.size - 1, len(obs), 4, 2))
    for i, o in enumerate(obs):
        px, py, v, th = (float(u) for u in o.state)
        v = max(v, 0.0)
        pts, hds = [], []
        for t in times:
            if o.lane is None:
                pts.append((px + v * np.cos(th) * t, py + v * np.sin(th) * t))
                hds.append(th)
                continue
            s0, d0 = (float(u) for u in o.lane.to_frenet(np.array([px, py])))
            th_lane = float(o.lane.evaluate(s0)[2])
            sign = 1.0 if np.cos(th - th_lane) >= 0.0 else -1.0
            x, y, hd = (float(u) for u in o.lane.frenet_to_cartesian(s0 + sign * v * t, d0))
            pts.append((x, y))
            hds.append(hd if sign > 0.0 else hd + np.pi)
        for k in range(1, times.size):
            a, b = np.array(pts[k - 1]), np.array(pts[k])
            dist = float(np.linalg.norm(b - a))
            ang = np.arctan2(b[1] - a[1], b[0] - a[0]) if dist > 1e-9 else hds[k]
            out[k - 1, i] = rectangle_corners(0.5 * (a + b), ang, o.length + dist, o.width)
    return out


def test_compiled_long_term_matches_plain_python_simulation() -> None:
    curve = ReferenceLine([Segment(30.0), Segment(60.0, curvature=1.0 / 30.0), Segment(40.0)])
    straight = ReferenceLine([Segment(200.0)], start=(0.0, 3.5, 0.0))
    rng = np.random.default_rng(3)
    obs = []
    for lane in (curve, curve, straight, None, None):
        s = rng.uniform(-10.0, 120.0)
        x, y, th = (float(u) for u in curve.frenet_to_cartesian(s, rng.uniform(-1.0, 1.0)))
        th += rng.choice([0.0, np.pi]) + rng.uniform(-0.3, 0.3)  # either direction of travel
        v = rng.choice([0.0, rng.uniform(0.5, 20.0)])
        obs.append(PerceivedObstacle(np.array([x, y, v, th]), 4.5, 1.8, lane))
    occ = predict(obs, horizon=4.0, dt=DT)
    n_short = occ.short_term_steps
    expected = _reference_long_term(obs, DT * np.arange(n_short, occ.n_steps + 1))
    got = occ.polygons[n_short:].reshape(occ.n_steps - n_short, len(obs), -1, 4, 2)
    for j in range(got.shape[2]):
        np.testing.assert_allclose(got[:, :, j], expected, rtol=0.0, atol=1e-10)


def test_select_orders_polygons_by_new_index() -> None:
    rng = np.random.default_rng(5)
    owner = np.array([2, 0, 1, 2, 0, 3])
    polys = rng.normal(size=(3, owner.size, 4, 2))
    occ = Occupancy(polys, np.asarray(DT * np.arange(1, 4), dtype=float), DT, 1, owner=owner)
    sub = occ.select([3, 0, 2])
    np.testing.assert_array_equal(sub.owner, [0, 1, 1, 2, 2])
    np.testing.assert_array_equal(sub.polygons, polys[:, [5, 1, 4, 0, 3]])
    assert sub.select([]).polygons.shape == (3, 0, 4, 2)
    for bad in ([4], [-1], [0, 0]):
        with pytest.raises(ValueError, match="distinct indices"):
            occ.select(bad)
    with pytest.raises(ValueError, match="every obstacle index"):
        Occupancy(polys[:, :2], np.ones(3), DT, 0, owner=np.array([-1, 0]))
    with pytest.raises(ValueError, match="owner must be an integer"):
        Occupancy(polys[:, :2], np.ones(3), DT, 0, owner=np.array([True, False]))


def test_obstacle_hulls_match_qhull_on_random_points() -> None:
    rng = np.random.default_rng(7)
    for trial in range(30):
        pts = rng.normal(size=(2, 2, 4, 2))
        if trial % 3 == 0:  # many ties in x and exact duplicates
            pts = np.round(pts, 1)
        hull = Occupancy(pts, np.array([DT, 2 * DT]), DT, 0, owner=np.array([0, 0])).obstacle_hulls(
            0.0, 1.0
        )[0]
        flat = pts.reshape(-1, 2)
        qh = flat[ConvexHull(flat).vertices]
        assert hull.shape == qh.shape
        assert np.all(_turns(hull) > 0.0)
        assert _hull_area(hull) == pytest.approx(ConvexHull(flat).volume, rel=1e-12)
        assert {tuple(p) for p in hull} == {tuple(p) for p in qh}


def _assert_lane_following_inside(
    lane: ReferenceLine,
    x0: np.ndarray,
    acc: np.ndarray,
    extra: np.ndarray,
    polys: np.ndarray,
    fine: float,
) -> None:
    """Integrate cars that follow ``lane`` (yaw rate ``v kappa_path``) plus ``extra`` rad/s at
    constant acceleration ``acc`` from ``x0`` (n, 4) for 0.5 s, and assert that every footprint
    (5 x 2 m) lies in one of the polygons ``polys`` (K, m, 4, 2) of its step, every 10 steps."""
    n = x0.shape[0]
    px, py, v, theta = (x0[:, j].copy() for j in range(4))
    for step in range(1, round(0.5 / fine) + 1):
        s_c, d_c = lane.to_frenet(np.stack((px, py), axis=-1))
        kappa = lane.evaluate(s_c)[3]
        k_path = kappa / (1.0 - kappa * d_c)
        v_new = np.clip(v + acc * fine, 0.0, None)
        omega = 0.5 * (v + v_new) * k_path + extra
        mid = theta + 0.5 * omega * fine
        step_len = 0.5 * (v + v_new) * fine
        px, py = px + step_len * np.cos(mid), py + step_len * np.sin(mid)
        theta, v = theta + omega * fine, v_new
        k = min(int(np.ceil(step * fine / DT - 1e-9)), 5) - 1
        if step % 10:
            continue
        for q in range(n):
            corners = rectangle_corners(np.array([px[q], py[q]]), theta[q], 5.0, 2.0)
            # by convexity, a rectangle holding the 4 corners holds the footprint
            assert any(_inside(corners, poly, tol=1e-6).all() for poly in polys[k]), (step, q)


def test_lane_yaw_rate_bounds_closed_form() -> None:
    """Straight lane: exactly ``lane_yaw_rate``. Circular lane of radius R: ``lane_yaw_rate +
    v_hi / (R - |d|_window)``, above the lane-following yaw rate ``v / R`` of every reachable
    speed. No lane, or ``lane_yaw_rate=None``: ``omega_max``."""
    from safe_tube_env.prediction import lane_yaw_rate_bounds

    cfg = PredictionConfig(lane_yaw_rate=0.2)
    straight = ReferenceLine([Segment(500.0)])
    R = 80.0
    ring = ReferenceLine([Segment(30.0), Segment(0.5 * np.pi * R, 1.0 / R), Segment(100.0)])
    x, y, th, _ = ring.evaluate(60.0)
    on_straight = PerceivedObstacle(np.array([100.0, 0.0, 10.0, 0.0]), 5.0, 2.0, straight)
    on_ring = PerceivedObstacle(np.array([float(x), float(y), 15.0, float(th)]), 5.0, 2.0, ring)
    free = PerceivedObstacle(np.array([0.0, 0.0, 10.0, 0.0]), 5.0, 2.0, None)
    w = lane_yaw_rate_bounds([on_straight, on_ring, free], 0.5, cfg)
    assert w[0] == pytest.approx(0.2)
    v_hi = 15.0 + 0.2 + cfg.a_max * 0.5
    r = v_hi * 0.5 + np.hypot(0.2, 0.2)  # travel of the centre; d = 0 on the lane
    assert w[1] == pytest.approx(0.2 + v_hi / (R - r), rel=1e-6)
    assert w[1] > 0.2 + v_hi / R
    assert w[2] == cfg.omega_max
    np.testing.assert_array_equal(
        lane_yaw_rate_bounds([on_straight, on_ring], 0.5, PredictionConfig()), [0.5, 0.5]
    )
    with pytest.raises(ValueError, match="lane_yaw_rate"):
        PredictionConfig(lane_yaw_rate=-0.1)


def test_lane_relative_prediction_is_the_per_car_bound_and_sound_on_a_curve() -> None:
    """The short-term stage of :func:`predict` with ``lane_yaw_rate`` equals
    :func:`reachable_polygons` at each car's own ``omega_max``; the default is unchanged. Monte
    Carlo on a curved lane (R = 120 m): cars following the lane at offset d with any speed
    profile and any extra yaw rate within ``lane_yaw_rate`` stay inside the union of the
    predicted rectangles of each step."""
    from dataclasses import replace as dc_replace

    from safe_tube_env.prediction import lane_yaw_rate_bounds

    R = 120.0
    ring = ReferenceLine([Segment(20.0), Segment(0.5 * np.pi * R, 1.0 / R), Segment(100.0)])
    x, y, th, _ = ring.evaluate(40.0)
    car = PerceivedObstacle(np.array([float(x), float(y), 16.0, float(th)]), 5.0, 2.0, ring)
    other = PerceivedObstacle(np.array([0.0, 30.0, 5.0, 1.0]), 5.0, 2.0, None)
    cfg = PredictionConfig(lane_yaw_rate=0.15)
    occ = predict([car, other], horizon=0.5, dt=DT, config=cfg)
    w = lane_yaw_rate_bounds([car, other], 0.5, cfg)
    assert w[0] < 0.5 and w[1] == 0.5
    for i, ob in enumerate((car, other)):
        ref, _ = reachable_polygons(
            ob.state[None], 5.0, 2.0, 5, DT, dc_replace(cfg, omega_max=float(w[i]))
        )
        np.testing.assert_allclose(occ.polygons[:, i * cfg.splits : (i + 1) * cfg.splits], ref)
    base = predict([car, other], horizon=0.5, dt=DT)
    np.testing.assert_array_equal(
        base.polygons, predict([car, other], 0.5, DT, PredictionConfig(omega_max=0.5)).polygons
    )
    # Monte Carlo: lane following (yaw rate v kappa_path) plus a yaw rate within 0.15 rad/s
    rng = np.random.default_rng(3)
    n, fine = 400, 1e-3
    unc = np.asarray(cfg.state_uncertainty)
    x0 = car.state + unc * rng.uniform(-1.0, 1.0, size=(n, 4))
    x0[: n // 2] = car.state + unc * (rng.integers(0, 2, size=(n // 2, 4)) * 2.0 - 1.0)
    acc = rng.choice([cfg.a_min, cfg.a_max, 0.0], size=n)
    extra = rng.choice([-0.15, 0.15, 0.0], size=n)
    _assert_lane_following_inside(ring, x0, acc, extra, occ.polygons[:, : cfg.splits], fine)


def test_lane_heading_bounds_closed_form() -> None:
    """Straight lane (heading 0): the perceived ``theta -+ 0.1`` cut by ``0 -+ eps``. Circular
    lane: the lane's heading at the perceived arc length, widened by ``kappa r_s``. No lane, no
    ``lane_heading_error``, or a perception that contradicts the lane: the perceived interval."""
    from safe_tube_env.prediction import lane_heading_bounds

    eps = 0.05
    cfg = PredictionConfig(lane_heading_error=eps)
    straight = ReferenceLine([Segment(500.0)])
    R = 60.0
    ring = ReferenceLine([Segment(30.0), Segment(0.5 * np.pi * R, 1.0 / R), Segment(100.0)])
    x, y, th, _ = ring.evaluate(60.0)
    cars = [
        PerceivedObstacle(np.array([100.0, 0.5, 8.0, 0.08]), 5.0, 2.0, straight),
        PerceivedObstacle(np.array([float(x), float(y), 8.0, float(th) - 0.02]), 5.0, 2.0, ring),
        PerceivedObstacle(np.array([0.0, 0.0, 8.0, 0.08]), 5.0, 2.0, None),
        PerceivedObstacle(np.array([100.0, 0.0, 8.0, 0.3]), 5.0, 2.0, straight),  # contradicts
    ]
    lo, hi = lane_heading_bounds(cars, cfg)
    np.testing.assert_allclose([lo[0], hi[0]], [0.08 - 0.1, eps], atol=1e-12)
    e_p = np.hypot(0.2, 0.2)
    r_s = e_p / (1.0 - e_p / R)  # d = 0 on the ring
    half = eps + r_s / R
    np.testing.assert_allclose([lo[1], hi[1]], [float(th) - half, float(th) + half], atol=1e-9)
    np.testing.assert_allclose([lo[2], hi[2]], [0.08 - 0.1, 0.08 + 0.1], atol=1e-12)
    np.testing.assert_allclose([lo[3], hi[3]], [0.2, 0.4], atol=1e-12)
    lo0, hi0 = lane_heading_bounds(cars, PredictionConfig())
    np.testing.assert_allclose(hi0 - lo0, 0.2, atol=1e-12)
    with pytest.raises(ValueError, match="lane_heading_error"):
        PredictionConfig(lane_heading_error=-0.01)


def test_lane_heading_prediction_is_sound_on_a_curve_and_tighter() -> None:
    """:func:`predict` with ``lane_heading_error`` equals :func:`reachable_polygons` with the
    per-car heading intervals and yaw-rate bounds. Monte Carlo on a curved lane (R = 60 m): cars
    starting anywhere in the perceived box with a heading within ``eps`` of their lane's heading
    at their true position, then following the lane at any speed profile plus any extra yaw
    rate within ``lane_yaw_rate``, stay inside the union of each step's rectangles. The sets
    reach less far sideways, toward the side the perception errs to, than with the perceived
    heading alone."""
    from dataclasses import replace as dc_replace

    from safe_tube_env.prediction import lane_heading_bounds, lane_yaw_rate_bounds

    eps, yaw = 0.05, 0.15
    R = 60.0
    ring = ReferenceLine([Segment(20.0), Segment(0.5 * np.pi * R, 1.0 / R), Segment(100.0)])
    x, y, th, _ = ring.evaluate(40.0)
    # perceived 0.07 rad off the lane: the lane bound cuts one side of the perceived interval
    car = PerceivedObstacle(np.array([float(x), float(y), 12.0, float(th) + 0.07]), 5.0, 2.0, ring)
    cfg = PredictionConfig(lane_yaw_rate=yaw, lane_heading_error=eps)
    occ = predict([car], horizon=0.5, dt=DT, config=cfg)
    lo, hi = lane_heading_bounds([car], cfg)
    w = lane_yaw_rate_bounds([car], 0.5, cfg)
    ref, _ = reachable_polygons(
        car.state[None], 5.0, 2.0, 5, DT, dc_replace(cfg, omega_max=float(w[0])), heading=(lo, hi)
    )
    np.testing.assert_allclose(occ.polygons, ref)
    wide = predict([car], horizon=0.5, dt=DT, config=dc_replace(cfg, lane_heading_error=None))
    # sideways reach in the lane's frame at the car: the normal (-sin th, cos th)
    nrm = np.array([-np.sin(float(th)), np.cos(float(th))])
    reach = (occ.polygons[-1].reshape(-1, 2) - car.state[:2]) @ nrm
    reach_wide = (wide.polygons[-1].reshape(-1, 2) - car.state[:2]) @ nrm
    # (the other side has the same heading bound; the rectangles' orientations move with the
    # split of the narrower interval, by millimetres)
    assert reach.max() < reach_wide.max() - 0.5 and reach.min() >= reach_wide.min() - 0.02
    # Monte Carlo
    rng = np.random.default_rng(5)
    n, fine = 600, 1e-3
    unc = np.asarray(cfg.state_uncertainty)
    x0 = car.state + unc * rng.uniform(-1.0, 1.0, size=(n, 4))
    x0[: n // 2] = car.state + unc * (rng.integers(0, 2, size=(n // 2, 4)) * 2.0 - 1.0)
    s0, _ = ring.to_frenet(x0[:, :2])
    th_lane = ring.evaluate(s0)[2]
    rel = np.where(rng.random(n) < 0.5, rng.choice([-eps, eps], size=n), rng.uniform(-eps, eps, n))
    # the true heading: within eps of the lane and within the perception accuracy
    x0[:, 3] = np.clip(th_lane + rel, car.state[3] - unc[3], car.state[3] + unc[3])
    assert np.all(np.abs(x0[:, 3] - th_lane) <= eps + 1e-12)
    assert np.mean(np.abs(x0[:, 3] - th_lane) > eps - 1e-9) > 0.2  # the model's extremes
    acc = rng.choice([cfg.a_min, cfg.a_max, 0.0], size=n)
    extra = rng.choice([-yaw, yaw, 0.0], size=n)
    _assert_lane_following_inside(ring, x0, acc, extra, occ.polygons, fine)
