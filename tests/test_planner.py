"""Tests of the Frenet planner on the reference situations (Werling et al. 2010)."""

from __future__ import annotations

import numpy as np
import pytest

from safe_tube_env.geometry.shapes import polygons_overlap, rectangle_corners
from safe_tube_env.perception import PerceivedObstacle
from safe_tube_env.planning import (
    REJECTION_REASONS,
    FrenetPlanner,
    FrenetState,
    Plan,
    PlannerConfig,
    ReferenceLine,
    Road,
    Segment,
    emergency_stop_plan,
    first_conflict_steps,
    frenet_to_cartesian,
)
from safe_tube_env.prediction import Occupancy, predict

STRAIGHT = ReferenceLine([Segment(600.0)])
TWO_LANES = Road(STRAIGHT, lane_offsets=(0.0, 4.0), lane_width=4.0, speed_limit=30.0)
PLANNER = FrenetPlanner()


def _collides(plan: Plan, occ: Occupancy, length: float = 5.0, width: float = 2.0) -> bool:
    """Independent check with the exact batched SAT of geometry.shapes."""
    fp = rectangle_corners(np.stack((plan.x, plan.y), -1), plan.theta, length, width)
    for k in range(1, plan.t.size):
        for step in (k, k + 1):
            if step <= occ.n_steps and np.any(polygons_overlap(fp[k], occ.at(step))):
                return True
    return False


def test_straight_road_keeps_lane_and_reference_speed() -> None:
    ego = FrenetState(s=10.0, s_dot=12.0)
    plan = PLANNER.plan(ego, predict([], 4.0, 0.1), TWO_LANES, reference_speed=20.0)
    assert plan.feasible and not plan.emergency
    np.testing.assert_allclose(plan.d, 0.0, atol=1e-9)
    np.testing.assert_allclose(plan.y, 0.0, atol=1e-9)
    assert plan.v[-1] == pytest.approx(20.0)
    assert np.all(np.diff(plan.v) >= -1e-9)
    assert plan.t.shape == (41,) and plan.states().shape == (41, 4)
    # plan arrays are consistent with the Frenet frame
    c = frenet_to_cartesian(STRAIGHT, plan.s, plan.s_dot, plan.s_ddot, plan.d, plan.d_dot, 0.0)
    np.testing.assert_allclose(c.x, plan.x)
    cands = plan.candidates
    assert cands is not None and cands.reason_names == REJECTION_REASONS
    assert cands.cost[plan.best_index] == pytest.approx(plan.cost)
    assert np.all(np.isinf(cands.cost[cands.reason != 0]))
    assert np.all(plan.cost <= cands.cost)


def test_blocked_lane_changes_lane() -> None:
    parked = PerceivedObstacle(np.array([45.0, 0.0, 0.0, 0.0]), 5.0, 2.0, STRAIGHT)
    occ = predict([parked], 4.0, 0.1)
    ego = FrenetState(s=0.0, s_dot=15.0)
    plan = PLANNER.plan(ego, occ, TWO_LANES, reference_speed=15.0)
    assert plan.feasible
    assert plan.d[-1] == pytest.approx(4.0)
    assert plan.v[-1] == pytest.approx(15.0)
    assert not _collides(plan, occ)
    counts = plan.candidates.counts() if plan.candidates else {}
    assert counts["collision"] > 0  # staying in lane at speed is rejected


def test_crossing_car_yields_or_swerves_without_collision() -> None:
    # a car crossing the road ahead, perpendicular, at 5 m/s: it reaches the ego lane at t = 3 s,
    # when the ego at constant 10 m/s would be there too
    crossing = PerceivedObstacle(np.array([30.0, -15.0, 5.0, np.pi / 2]), 4.5, 1.8, None)
    occ = predict([crossing], 4.0, 0.1)
    ego = FrenetState(s=0.0, s_dot=10.0)
    straight = PLANNER.plan(ego, None, TWO_LANES, reference_speed=10.0)
    assert _collides(straight, occ)  # the situation needs a reaction
    plan = PLANNER.plan(ego, occ, TWO_LANES, reference_speed=10.0)
    assert plan.feasible
    assert not _collides(plan, occ)
    assert plan.v.min() < 9.0 or np.abs(plan.d).max() > 1.0


def test_curved_road_follows_curve_in_closed_loop() -> None:
    ref = ReferenceLine([Segment(20.0), Segment(120.0, curvature=1.0 / 60.0), Segment(60.0)])
    road = Road(ref, lane_offsets=(0.0, 3.5), lane_width=3.5, speed_limit=15.0)
    ego = FrenetState(s=0.0, s_dot=12.0, d=0.3)
    for _ in range(24):  # 12 s of receding-horizon execution (0.5 s per cycle)
        plan = PLANNER.plan(ego, None, road, reference_speed=15.0)
        assert plan.feasible
        _, _, th_ref, _ = ref.evaluate(plan.s)
        assert np.all(np.cos(plan.theta - th_ref) > np.cos(0.15))
        assert np.all(np.abs(plan.d) <= 0.3 + 1e-9)  # never drifts out of the lane
        ego = plan.frenet_state(5)
    assert float(ego.s) > 140.0  # through the whole 120 m arc
    assert abs(float(ego.d)) < 0.05  # converged to the lane centre
    assert ego.s_dot == pytest.approx(15.0, abs=0.1)


def test_all_rejected_returns_flagged_emergency_plan() -> None:
    # a wall of parked cars across both lanes, too close to stop comfortably
    wall = [
        PerceivedObstacle(np.array([12.0, y, 0.0, np.pi / 2]), 8.0, 2.0, None) for y in (-0.5, 4.5)
    ]
    occ = predict(wall, 4.0, 0.1)
    ego = FrenetState(s=0.0, s_dot=20.0)
    plan = PLANNER.plan(ego, occ, TWO_LANES, reference_speed=20.0)
    assert not plan.feasible and plan.emergency
    assert plan.candidates is not None and not np.any(plan.candidates.reason == 0)
    assert plan.a[1] == pytest.approx(PLANNER.config.a_min)
    assert plan.reason == REJECTION_REASONS.index("collision")


def test_emergency_stop_plan_brakes_in_lane() -> None:
    ego = FrenetState(s=5.0, s_dot=20.0, d=0.6, d_dot=0.5)
    plan = emergency_stop_plan(ego, TWO_LANES)
    assert plan.emergency and plan.feasible
    t_stop = 20.0 / 8.0
    assert plan.v[plan.t > t_stop + 1e-9] == pytest.approx(0.0, abs=1e-9)
    assert plan.s[-1] == pytest.approx(5.0 + 20.0**2 / 16.0)
    assert plan.d[-1] == pytest.approx(0.0, abs=1e-9)  # back to the lane centre
    assert np.all(np.abs(plan.kappa[plan.v > 1.0]) < 0.2)
    slow = emergency_stop_plan(FrenetState(s=0.0, s_dot=0.5, d=1.0), TWO_LANES)
    np.testing.assert_allclose(slow.d, 1.0)


def test_emergency_stop_plan_keeps_speed_for_the_cruise_time_then_brakes() -> None:
    """Closed form: s = s0 + v0 t for t <= T_c, then s0 + v0 T_c + v0 tb - 4 tb² (a_min = -8)
    until the stop; the offset is held."""
    ego = FrenetState(s=5.0, s_dot=12.0, d=0.6)
    plan = emergency_stop_plan(ego, TWO_LANES, cruise_time=1.5)
    assert plan.emergency and plan.feasible
    tb = np.clip(plan.t - 1.5, 0.0, 12.0 / 8.0)
    s_true = 5.0 + 12.0 * np.minimum(plan.t, 1.5) + 12.0 * tb - 4.0 * tb**2
    np.testing.assert_allclose(plan.s, s_true, atol=1e-9)
    np.testing.assert_allclose(plan.s_dot, np.maximum(12.0 - 8.0 * (plan.t - 1.5).clip(0), 0.0))
    np.testing.assert_allclose(plan.d, 0.6)
    with pytest.raises(ValueError, match="cruise_time"):
        emergency_stop_plan(ego, TWO_LANES, cruise_time=-1.0)


def test_emergency_stop_plan_accelerates_through_the_cruise_time_then_brakes() -> None:
    """Closed form with ``cruise_accel = a``: s = s0 + v0 t + a t²/2 and s_dot = v0 + a t for
    t <= T_c, then braking at a_min = -8 from v1 = v0 + a T_c; s_dot is the finite difference
    of s; ``cruise_accel = 0`` gives the keep-speed plan exactly; the speed stops growing at
    ``v_max``."""
    ego = FrenetState(s=5.0, s_dot=12.0, d=0.6)
    a, tc = 2.5, 1.5
    plan = emergency_stop_plan(ego, TWO_LANES, cruise_time=tc, cruise_accel=a)
    assert plan.emergency and plan.feasible
    v1 = 12.0 + a * tc
    ta = np.minimum(plan.t, tc)
    tb = np.clip(plan.t - tc, 0.0, v1 / 8.0)
    s_true = 5.0 + 12.0 * ta + 0.5 * a * ta**2 + v1 * tb - 4.0 * tb**2
    np.testing.assert_allclose(plan.s, s_true, atol=1e-9)
    v_true = np.where(plan.t < tc, 12.0 + a * plan.t, np.maximum(v1 - 8.0 * (plan.t - tc), 0.0))
    np.testing.assert_allclose(plan.s_dot, v_true, atol=1e-9)
    mid = 0.5 * (plan.s_dot[1:] + plan.s_dot[:-1])  # exact for piecewise-linear speed
    kinks = np.zeros(len(mid), dtype=bool)
    for t_k in (tc, tc + v1 / 8.0):  # end of the acceleration, the stop
        kinks |= (plan.t[:-1] < t_k - 1e-9) & (plan.t[1:] > t_k + 1e-9)
    np.testing.assert_allclose((np.diff(plan.s) / np.diff(plan.t))[~kinks], mid[~kinks])
    np.testing.assert_allclose(plan.d, 0.6)
    keep = emergency_stop_plan(ego, TWO_LANES, cruise_time=tc)
    same = emergency_stop_plan(ego, TWO_LANES, cruise_time=tc, cruise_accel=0.0)
    np.testing.assert_array_equal(same.states(), keep.states())
    fast = emergency_stop_plan(
        FrenetState(s=0.0, s_dot=33.0),
        TWO_LANES,
        PlannerConfig(v_max=35.0),
        cruise_time=3.0,
        cruise_accel=2.0,
    )
    assert fast.feasible and fast.s_dot.max() == pytest.approx(35.0)
    # braking from the capped speed: 35 m/s after 1 s, kept to t = 3 s
    assert fast.s[np.isclose(fast.t, 3.0)][0] == pytest.approx(33.0 + 1.0 + 35.0 * 2.0)
    with pytest.raises(ValueError, match="cruise_accel"):
        emergency_stop_plan(ego, TWO_LANES, cruise_time=tc, cruise_accel=-1.0)


def test_config_validation_and_dt_mismatch() -> None:
    with pytest.raises(ValueError, match="multiple of dt"):
        PlannerConfig(terminal_times=(3.05,))
    with pytest.raises(ValueError, match="a_min < 0 < a_max"):
        PlannerConfig(a_min=1.0)
    with pytest.raises(ValueError, match="k_obs"):
        PlannerConfig(k_obs=-1.0)
    occ = predict([PerceivedObstacle(np.array([40.0, 0.0, 0.0, 0.0]), 5.0, 2.0)], 4.0, 0.2)
    with pytest.raises(ValueError, match="differs from the planner step"):
        PLANNER.plan(FrenetState(s=0.0, s_dot=10.0), occ, TWO_LANES)


def test_fused_kernel_matches_numpy_reference() -> None:
    from safe_tube_env.planning.candidates import check_arrays, evaluate_candidates
    from safe_tube_env.planning.frenet import frenet_to_cartesian_arrays

    cfg = PlannerConfig()
    rng = np.random.default_rng(5)
    ref = ReferenceLine([Segment(30.0), Segment(80.0, curvature=1.0 / 25.0)])
    road = Road(ref, lane_offsets=(0.0, 3.5), lane_width=3.5)
    n_T, n_V, n_D, n_t = 2, 5, 4, 12
    s = np.cumsum(rng.uniform(0.0, 3.0, size=(n_T, n_V, n_t)), axis=-1)
    s_dot = rng.uniform(-0.5, 36.0, size=(n_T, n_V, n_t))
    s_ddot = rng.uniform(-9.0, 5.0, size=(n_T, n_V, n_t))
    d = rng.uniform(-2.5, 5.5, size=(n_T, n_D, n_t))
    d_dot = rng.uniform(-2.0, 2.0, size=(n_T, n_D, n_t))
    d_ddot = rng.uniform(-2.0, 2.0, size=(n_T, n_D, n_t))
    rx, ry, rth, rk = ref.evaluate(s)
    kin = [cfg.v_max, cfg.a_min, cfg.a_max, cfg.kappa_max, cfg.curvature_min_speed]
    limits = np.array([*kin, road.d_min, road.d_max, 1e-6])
    x, y, theta, reason = evaluate_candidates(
        rx, ry, rth, rk, s_dot, s_ddot, d, d_dot, d_ddot, limits, 2.5, 1.0
    )
    lon = (slice(None), None, slice(None), slice(None))
    lat = (slice(None), slice(None), None, slice(None))
    c = frenet_to_cartesian_arrays(
        rx[lon],
        ry[lon],
        rth[lon],
        rk[lon],
        s_dot[lon],
        s_ddot[lon],
        d[lat],
        d_dot[lat],
        d_ddot[lat],
    )
    shape = (n_T, n_D, n_V, n_t)

    def flat(z: np.ndarray) -> np.ndarray:
        return np.broadcast_to(z, shape).reshape(-1, n_t)

    np.testing.assert_allclose(x, flat(c.x))
    np.testing.assert_allclose(y, flat(c.y))
    np.testing.assert_allclose(theta, flat(c.theta))
    expected = check_arrays(
        cfg,
        road,
        2.5,
        1.0,
        flat(s_dot[lon]),
        flat(d[lat]),
        flat(c.v),
        flat(c.a),
        flat(c.kappa),
        flat(c.theta - rth[lon]),
    )
    np.testing.assert_array_equal(reason, expected)
    assert len(set(reason.tolist())) >= 3  # several rejection reasons exercised


def test_collision_kernel_matches_brute_force_on_split_occupancy() -> None:
    from safe_tube_env.planning.collision import collision_and_clearance, occupancy_arrays

    rng = np.random.default_rng(8)
    obs = [
        PerceivedObstacle(np.array([25.0, 0.0, 8.0, 0.0]), 5.0, 2.0, STRAIGHT),
        PerceivedObstacle(np.array([40.0, 4.0, 0.0, 0.3]), 4.5, 1.8, None),
        PerceivedObstacle(np.array([60.0, -12.0, 6.0, np.pi / 2]), 4.5, 1.8, None),
        PerceivedObstacle(np.array([8.0, 3.5, 12.0, -0.1]), 5.0, 2.0, None),
    ]
    occ = predict(obs, 4.0, 0.1)
    # interleave the owners, to exercise the kernel's grouping by obstacle
    perm = rng.permutation(occ.n_polygons)
    assert occ.owner is not None
    mixed = Occupancy(
        occ.polygons[:, perm], occ.times, occ.dt, occ.short_term_steps, owner=occ.owner[perm]
    )
    n, n_t = 400, 41
    t = 0.1 * np.arange(n_t)
    x = rng.uniform(-10.0, 50.0, (n, 1)) + rng.uniform(0.0, 20.0, (n, 1)) * t
    y = np.broadcast_to(rng.uniform(-6.0, 10.0, (n, 1)), (n, n_t)).copy()
    theta = np.broadcast_to(rng.uniform(-0.3, 0.3, (n, 1)), (n, n_t)).copy()
    arr = occupancy_arrays(mixed, 0.1)
    assert arr.group_start[0, -1] == occ.n_polygons  # short term: all distinct rectangles
    assert arr.group_start[-1, -1] == len(obs)  # long term: one footprint per obstacle
    collide, s_obs = collision_and_clearance(
        x,
        y,
        theta,
        np.ones(n, dtype=np.bool_),
        2.5,
        1.0,
        arr.polygons,
        arr.normals,
        arr.centres,
        arr.radii,
        arr.group_start,
        arr.group_centre,
        arr.group_radius,
        arr.group_spread,
        0.0,
        0.5,
    )
    # brute force with the batched SAT of geometry.shapes on the original occupancy
    fp = rectangle_corners(np.stack((x, y), -1), theta, 5.0, 2.0)  # (n, n_t, 4, 2)
    hit = np.zeros(n, dtype=bool)
    cost = np.zeros(n)
    for k in range(1, n_t):
        for step in (k, k + 1):
            if step <= occ.n_steps:
                hit |= polygons_overlap(fp[:, k, None], occ.at(step)[None]).any(axis=1)
        centres = occ.at(k).mean(axis=1)
        dist = np.linalg.norm(np.stack((x[:, k], y[:, k]), -1)[:, None] - centres[None], axis=-1)
        cost += 1.0 / np.maximum(dist.min(axis=1), 0.5)
    np.testing.assert_array_equal(collide, hit)
    # the kernel stops at the first hit: the cost is only defined for collision-free candidates
    np.testing.assert_allclose(s_obs[~hit], cost[~hit], rtol=1e-12)
    assert 0 < hit.sum() < n


def _plans_equal(p: Plan, q: Plan) -> None:
    for name in ("t", "x", "y", "v", "theta", "kappa", "a", "s", "s_dot", "s_ddot", "d"):
        np.testing.assert_array_equal(getattr(p, name), getattr(q, name))
    np.testing.assert_array_equal(p.d_dot, q.d_dot)
    np.testing.assert_array_equal(p.d_ddot, q.d_ddot)
    assert (p.feasible, p.emergency, p.reason, p.best_index) == (
        q.feasible,
        q.emergency,
        q.reason,
        q.best_index,
    )
    assert p.cost == q.cost or (np.isinf(p.cost) and np.isinf(q.cost))
    if p.candidates is not None:
        assert q.candidates is not None
        np.testing.assert_array_equal(p.candidates.reason, q.candidates.reason)
        np.testing.assert_array_equal(p.candidates.cost, q.candidates.cost)


def test_cached_occupancy_gives_the_same_plans_as_a_fresh_one() -> None:
    from safe_tube_env.planning.collision import occupancy_arrays

    obs = [
        PerceivedObstacle(np.array([45.0, 0.0, 0.0, 0.0]), 5.0, 2.0, STRAIGHT),
        PerceivedObstacle(np.array([25.0, 4.0, 9.0, 0.0]), 5.0, 2.0, STRAIGHT),
    ]
    occ = predict(obs, 4.0, 0.1)
    ego = FrenetState(s=0.0, s_dot=15.0, d=0.4)

    def fresh() -> Occupancy:  # equal contents, new objects (never cached)
        return Occupancy(
            occ.polygons.copy(), occ.times, occ.dt, occ.short_term_steps, owner=occ.owner
        )

    first = PLANNER.plan(ego, occ, TWO_LANES, reference_speed=15.0)
    assert any(entry[0] is occ for entry in PLANNER.occupancy_cache.entries)
    cached = PLANNER.plan(ego, occ, TWO_LANES, reference_speed=15.0)
    _plans_equal(first, cached)
    _plans_equal(cached, PLANNER.plan(ego, fresh(), TWO_LANES, reference_speed=15.0))
    for k in range(6):  # stop plans, alternating cached and fresh occupancies
        e = FrenetState(s=2.0 * k, s_dot=8.0 + 2.0 * k, d=0.3 * k)
        _plans_equal(
            emergency_stop_plan(e, TWO_LANES, occupancy=occ),
            emergency_stop_plan(e, TWO_LANES, occupancy=fresh()),
        )
    # the cache is keyed on identity: another occupancy (here: no obstacle ahead) is not confused
    other = predict(obs[1:], 4.0, 0.1)
    for _ in range(2):
        assert PLANNER.plan(ego, other, TWO_LANES, reference_speed=15.0).d[-1] == pytest.approx(
            PLANNER.plan(ego, None, TWO_LANES, reference_speed=15.0).d[-1]
        )
    assert len(PLANNER.occupancy_cache.entries) <= PLANNER.occupancy_cache.size
    # the dt check also holds for a cached occupancy
    with pytest.raises(ValueError, match="differs from the planner step"):
        occupancy_arrays(occ, 0.2, PLANNER.occupancy_cache)


def _random_obstacles(rng: np.random.Generator, n_max: int) -> list[PerceivedObstacle]:
    """1..n_max cars ahead of and around a car at the origin, without lanes."""
    return [
        PerceivedObstacle(
            np.array(
                [
                    rng.uniform(5.0, 60.0),
                    rng.uniform(-3.0, 6.0),
                    rng.uniform(0.0, 10.0),
                    rng.uniform(-np.pi, np.pi),
                ]
            ),
            rng.uniform(3.5, 6.0),
            rng.uniform(1.6, 2.2),
            None,
        )
        for _ in range(int(rng.integers(1, n_max + 1)))
    ]


def test_emergency_stop_collision_verdict_matches_brute_force() -> None:
    rng = np.random.default_rng(11)
    n_hit = 0
    for _ in range(40):
        obs = _random_obstacles(rng, 6)
        occ = predict(obs, 4.0, 0.1)
        ego = FrenetState(s=0.0, s_dot=rng.uniform(0.0, 25.0), d=rng.uniform(-0.8, 4.5))
        length, width = rng.uniform(4.0, 7.0), rng.uniform(1.8, 2.6)
        plan = emergency_stop_plan(
            ego, TWO_LANES, occupancy=occ, ego_length=length, ego_width=width
        )
        free = emergency_stop_plan(ego, TWO_LANES, ego_length=length, ego_width=width)
        for name in ("x", "y", "theta", "v", "d", "s"):
            np.testing.assert_array_equal(getattr(plan, name), getattr(free, name))
        hit = _collides(plan, occ, length, width)
        if free.feasible:
            assert plan.feasible == (not hit)
            assert plan.reason == (REJECTION_REASONS.index("collision") if hit else 0)
            n_hit += hit
        else:
            assert plan.reason == free.reason
    assert 0 < n_hit < 40  # both verdicts exercised


def _static_boxes(boxes: list[tuple[float, float, float, float]], n_steps: int) -> Occupancy:
    """Cars standing still (centre x, y, length, width), one polygon per car and step."""
    rects = np.stack([rectangle_corners(np.array([x, y]), 0.0, ln, w) for x, y, ln, w in boxes])
    return Occupancy(
        polygons=np.repeat(rects[None], n_steps, axis=0),
        times=0.1 * np.arange(1, n_steps + 1, dtype=np.float64),
        dt=0.1,
        short_term_steps=5,
    )


def test_first_conflict_steps_match_the_closed_form_on_standing_cars() -> None:
    # keep 10 m/s along the lane for the whole 4 s: the front is at 10 t + L / 2
    ego = FrenetState(s=0.0, s_dot=10.0, d=0.0)
    plan = emergency_stop_plan(ego, TWO_LANES, cruise_time=4.0)
    n_t = plan.t.size
    np.testing.assert_allclose(plan.x, 10.0 * plan.t, atol=1e-9)
    length, width = 5.0, 2.0
    # ahead in the lane, its rear at 23.3 m; in the next lane; overlapping at the start
    occ = _static_boxes([(25.8, 0.0, 5.0, 2.0), (40.0, 4.0, 5.0, 2.0), (2.0, 0.5, 4.0, 2.0)], 40)
    got = first_conflict_steps(plan, occ, length, width)
    # the footprint at t_k meets a standing car (the same set in steps k and k + 1) once
    # 10 t_k + 2.5 >= 23.3, i.e. t_k >= 2.08 s: k = 21
    k_ahead = int(np.ceil((25.8 - 2.5 - 0.5 * length) / (10.0 * 0.1)))
    assert got.tolist() == [k_ahead, n_t, 1]
    assert got.dtype == np.int64


def test_first_conflict_steps_match_brute_force_per_obstacle() -> None:
    rng = np.random.default_rng(5)
    n_met = 0
    for _ in range(25):
        obs = _random_obstacles(rng, 5)
        occ = predict(obs, 4.0, 0.1)
        ego = FrenetState(s=0.0, s_dot=rng.uniform(0.0, 20.0), d=rng.uniform(-0.8, 4.5))
        length, width = rng.uniform(4.0, 7.0), rng.uniform(1.8, 2.6)
        plan = emergency_stop_plan(
            ego, TWO_LANES, ego_length=length, ego_width=width, cruise_time=rng.uniform(0, 3)
        )
        got = first_conflict_steps(plan, occ, length, width)
        fp = rectangle_corners(np.stack((plan.x, plan.y), -1), plan.theta, length, width)
        for i in range(occ.n_obstacles):
            polys = occ.of_obstacle(i)
            first = plan.t.size
            for k in range(1, plan.t.size):
                steps = [j for j in (k, k + 1) if j <= occ.n_steps]
                if any(np.any(polygons_overlap(fp[k], polys[j - 1])) for j in steps):
                    first = k
                    break
            assert got[i] == first
            n_met += first < plan.t.size
        # all obstacles together: the plan collides iff one obstacle is met
        assert _collides(plan, occ, length, width) == bool(np.any(got < plan.t.size))
    assert n_met > 5


def test_emergency_stop_plan_matches_numpy_formulas() -> None:
    from safe_tube_env.planning.candidates import check_arrays
    from safe_tube_env.planning.frenet import frenet_to_cartesian_arrays
    from safe_tube_env.planning.polynomials import polyval, quintic_coefficients

    cfg = PlannerConfig()
    ref = ReferenceLine([Segment(30.0), Segment(80.0, curvature=1.0 / 40.0)])
    road = Road(ref, lane_offsets=(0.0, 3.5), lane_width=3.5)
    for ego in (
        FrenetState(s=3.0, s_dot=18.0, s_ddot=-1.0, d=0.9, d_dot=0.4, d_ddot=-0.2),
        FrenetState(s=1.0, s_dot=6.0, d=2.9, d_dot=-0.3),  # stops within 10 m: holds d
        FrenetState(s=0.0, s_dot=-0.5, d=1.0),  # reversing input: treated as standing
    ):
        plan = emergency_stop_plan(ego, road, cfg)
        t = cfg.dt * np.arange(cfg.n_steps + 1)
        v0 = max(ego.s_dot, 0.0)
        tc = np.minimum(t, v0 / -cfg.a_min)
        sigma = v0 * tc + 0.5 * cfg.a_min * tc**2
        s_dot = np.maximum(v0 + cfg.a_min * t, 0.0)
        s_ddot = np.where(t < v0 / -cfg.a_min, cfg.a_min, 0.0)
        s_end = 0.5 * v0 * v0 / -cfg.a_min
        if v0 >= 1.0 and s_end >= 10.0:
            dp0 = ego.d_dot / v0
            dpp0 = (ego.d_ddot - dp0 * ego.s_ddot) / v0**2
            d_lane = 0.0 if abs(float(ego.d)) < abs(float(ego.d) - 3.5) else 3.5
            c = quintic_coefficients(ego.d, dp0, dpp0, d_lane, 0.0, 0.0, s_end)
            sg = np.minimum(sigma, s_end)
            d = polyval(c, sg)
            d_dot = polyval(c, sg, 1) * s_dot
            d_ddot = polyval(c, sg, 2) * s_dot**2 + polyval(c, sg, 1) * s_ddot
        else:
            d, d_dot, d_ddot = np.full(t.shape, ego.d), np.zeros(t.shape), np.zeros(t.shape)
        rx, ry, rth, rk = ref.evaluate(ego.s + sigma)
        cart = frenet_to_cartesian_arrays(rx, ry, rth, rk, s_dot, s_ddot, d, d_dot, d_ddot)
        for name, want in (
            ("t", t),
            ("s", ego.s + sigma),
            ("s_dot", s_dot),
            ("s_ddot", s_ddot),
            ("d", d),
            ("d_dot", d_dot),
            ("d_ddot", d_ddot),
            ("x", cart.x),
            ("y", cart.y),
            ("v", cart.v),
            ("theta", cart.theta),
            ("a", cart.a),
            ("kappa", cart.kappa),
        ):
            np.testing.assert_allclose(getattr(plan, name), want, rtol=1e-12, atol=1e-12)
        reason = check_arrays(
            cfg, road, 2.5, 1.0, s_dot[None], d[None], cart.v[None], cart.a[None],
            cart.kappa[None], (cart.theta - rth)[None], check_acceleration=False,
        )  # fmt: skip
        assert plan.reason == int(reason[0])
        assert plan.emergency and np.isinf(plan.cost) and plan.candidates is None


def test_candidate_profiles_match_polynomials() -> None:
    from safe_tube_env.planning.candidates import candidate_profiles
    from safe_tube_env.planning.polynomials import (
        jerk_cost,
        polyval,
        quartic_coefficients,
        quintic_coefficients,
    )

    planner = FrenetPlanner()
    ego = FrenetState(s=4.0, s_dot=11.0, s_ddot=0.7, d=0.8, d_dot=-0.3, d_ddot=0.2)
    d_t, v_t = planner.sample_targets(ego, TWO_LANES, 2.0, 14.0)
    lanes = np.array([0.0, 4.0])
    w = np.array([0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 14.0])
    T = planner._T
    lat, lon, c_lat, c_lon = candidate_profiles(
        float(ego.s), float(ego.s_dot), float(ego.s_ddot),
        float(ego.d), float(ego.d_dot), float(ego.d_ddot), T, d_t, v_t,
        planner._lat_basis, planner._lon_basis, planner._rest, lanes, w,
    )  # fmt: skip
    tau = np.minimum(planner._t[None, :], T[:, None])[:, None, :]
    qc = quintic_coefficients(ego.d, ego.d_dot, ego.d_ddot, d_t[None, :], 0.0, 0.0, T[:, None])
    lc = quartic_coefficients(ego.s, ego.s_dot, ego.s_ddot, v_t[None, :], 0.0, T[:, None])
    for r in range(3):
        np.testing.assert_allclose(lat[r], polyval(qc[:, :, None], tau, r), atol=1e-10)
    rest = planner._t[None, None, :] - tau
    np.testing.assert_allclose(lon[0], polyval(lc[:, :, None], tau) + v_t[:, None] * rest)
    np.testing.assert_allclose(lon[1], polyval(lc[:, :, None], tau, 1), atol=1e-10)
    np.testing.assert_allclose(lon[2], polyval(lc[:, :, None], tau, 2), atol=1e-10)
    lane2 = np.min((d_t[:, None] - lanes) ** 2, axis=1)
    want_lat = 0.1 * jerk_cost(qc, T[:, None]) + 0.2 * T[:, None] + 0.3 * (d_t - 0.6) ** 2
    np.testing.assert_allclose(c_lat, want_lat + 0.4 * lane2, rtol=1e-12)
    want_lon = 0.1 * jerk_cost(lc, T[:, None]) + 0.2 * T[:, None] + 0.5 * (14.0 - v_t) ** 2
    np.testing.assert_allclose(c_lon, want_lon, rtol=1e-12)


def test_sampling_helpers_match_numpy() -> None:
    from safe_tube_env.planning.candidates import linspace, unique_sorted, unique_sorted_list

    rng = np.random.default_rng(2)
    for n in (1, 2, 3, 7, 9):
        lo, hi = rng.uniform(-5.0, 5.0, 2)
        for a, b in ((lo, hi), (lo, lo), (0.0, hi)):
            np.testing.assert_array_equal(linspace(a, b, n), np.linspace(a, b, n))
    for _ in range(20):
        vals = np.round(rng.uniform(-3.0, 3.0, 12), 1) + rng.uniform(0.0, 0.06, 12)
        np.testing.assert_array_equal(
            unique_sorted_list(list(vals), 0.05), unique_sorted(vals, 0.05)
        )
