"""Tests of the two-stage prediction: soundness (Monte Carlo), exact interval helpers, Occupancy."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from safe_tube_env.geometry.shapes import rectangle_corners
from safe_tube_env.perception import PerceivedObstacle
from safe_tube_env.planning.reference_line import ReferenceLine, Segment
from safe_tube_env.prediction import (
    Occupancy,
    PredictionConfig,
    footprint_extent,
    interval_cos,
    predict,
    reachable_boxes,
    sample_obstacle_model,
)

DT = 0.1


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
    assert occ.polygons.shape == (30, 2, 4, 2)
    assert occ.short_term_steps == 5
    np.testing.assert_allclose(occ.times, DT * np.arange(1, 31))
    assert occ.at(1).shape == (2, 4, 2)
    assert occ.interval(3) == pytest.approx((0.2, 0.3))
    # short-term polygons are axis-aligned boxes
    box = occ.at(5)[0]
    assert np.allclose(box[0, 1], box[1, 1]) and np.allclose(box[1, 0], box[2, 0])
    # lane follower keeps its lateral offset (0.3) and moves at 8 m/s along the lane
    last = occ.at(30)[0]
    centre = last.mean(axis=0)
    assert centre[1] == pytest.approx(0.3, abs=1e-9)
    assert centre[0] == pytest.approx(10.0 + 8.0 * 2.95, abs=1e-6)
    # swept footprint covers the motion of the step: length 5 + 0.8
    assert np.ptp(last[:, 0]) == pytest.approx(5.8, abs=1e-9)
    # constant-velocity car goes straight north
    cv = occ.at(30)[1].mean(axis=0)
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
    u = occ.union(0.0, 0.25)  # steps [0, .1], [.1, .2], [.2, .3]
    assert u.shape == (3, 4, 2)
    np.testing.assert_array_equal(u, occ.polygons[:3, 0])
    assert occ.union(0.3, 0.3).shape == (2, 4, 2)  # both steps that contain t = 0.3
    assert occ.union(5.0, 6.0).shape == (0, 4, 2)
    with pytest.raises(ValueError, match="t0 <= t1"):
        occ.union(1.0, 0.5)
    empty = predict([], horizon=4.0, dt=DT)
    assert empty.polygons.shape == (40, 0, 4, 2)
    assert empty.union(0.0, 0.25).shape == (0, 4, 2)
    assert empty.n_obstacles == 0
    with pytest.raises(ValueError, match="step k"):
        empty.at(0)


def test_config_validation() -> None:
    with pytest.raises(ValueError, match="state_uncertainty"):
        PredictionConfig(state_uncertainty=(0.1, 0.1, -0.1, 0.1))
    with pytest.raises(ValueError, match="a_min <= a_max"):
        PredictionConfig(a_min=2.0, a_max=1.0)
    with pytest.raises(ValueError, match="substeps"):
        PredictionConfig(substeps=0)
    with pytest.raises(ValueError, match="dt"):
        predict([], horizon=1.0, dt=0.0)
    with pytest.raises(ValueError, match="shape"):
        Occupancy(polygons=np.zeros((2, 1, 3, 2)), times=np.zeros(2), dt=0.1, short_term_steps=0)
