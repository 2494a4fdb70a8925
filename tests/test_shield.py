"""The safety shield wrapper and the full-stack MPC agents, on the real env (no mocks)."""

from __future__ import annotations

import copy
import pickle
from typing import Any, cast

import gymnasium as gym
import numpy as np
import pytest

import safe_tube_env  # noqa: F401  (registers the envs)
from safe_tube_env.agents import NominalMPCAgent, TubeMPCAgent
from safe_tube_env.backup_envelope import envelope_polygons
from safe_tube_env.control.mpc import TubeMPC, error_in_tube
from safe_tube_env.envs.safe_tube_env import SafeTubeEnv
from safe_tube_env.geometry import HPolytope
from safe_tube_env.geometry.shapes import polygons_overlap, rectangle_corners
from safe_tube_env.learning import DisturbanceBound
from safe_tube_env.perception import PerceivedObstacle, Perception
from safe_tube_env.planning.frenet_planner import emergency_stop_plan
from safe_tube_env.prediction import predict
from safe_tube_env.road.reference_line import ReferenceLine, Road, Segment
from safe_tube_env.shield.backups import (
    backup_occupancy,
    brake_in_lane_input,
    braking_config,
    frenet_state,
    tail_is_clear,
)
from safe_tube_env.shield.candidate import StepSolver
from safe_tube_env.shield.region import (
    OffroadCache,
    footprint_points,
    iris_region,
    iris_time_edges,
    nominal_heading_state,
    reference,
)
from safe_tube_env.shield.rules import continued_maneuver
from safe_tube_env.shield.state import CommittedBackup
from safe_tube_env.shield.types import FreeRegion
from safe_tube_env.wrappers import SafetyFilter, ShieldConfig, TubeMPCShield


def _shielded(scenario: str = "intersection", robust: bool = True) -> TubeMPCShield:
    return TubeMPCShield(gym.make("SafeTube-v0", scenario=scenario, noise="paper"), robust=robust)


def _run(env: gym.Env, actions: list[np.ndarray], seed: int = 3) -> list[dict]:
    env.reset(seed=seed)
    infos = []
    for a in actions:
        _, _, term, trunc, info = env.step(a)
        infos.append(info)
        if term or trunc:
            break
    return infos


def test_shield_info_and_applied_action_are_consistent() -> None:
    env = _shielded()
    infos = _run(env, [np.array([1.0, 0.0], dtype=np.float32)] * 30)
    scale = cast(SafeTubeEnv, env.unwrapped).action_scale
    for info in infos:
        sh = info["shield"]
        assert sh["status"] in ("ok", "fallback", "infeasible")
        u = sh["u_applied"]
        assert np.all(np.isfinite(u))
        assert np.all(u >= scale.low - 1e-9) and np.all(u <= scale.high + 1e-9)
        np.testing.assert_allclose(scale.to_physical(sh["action_applied"]), u, atol=1e-5)
        assert "cost" in info
        cert = sh["certificate"]
        assert cert.iris_A.shape == (cert.iris_b.size, 2)
        assert cert.xbar is not None or sh["status"] == "infeasible"
        if sh["intervened"]:
            assert sh["correction"] > 1e-3
    assert any(i["shield"]["status"] == "ok" for i in infos)


@pytest.mark.parametrize(
    "bad",
    [
        np.array([np.nan, 0.0]),
        np.array([0.0, np.inf]),
        np.array([3.0, 0.0]),
        np.array([0.1, 0.2, 0.3]),
    ],
)
def test_invalid_actions_are_replaced_and_flagged(bad: np.ndarray) -> None:
    env = _shielded()
    env.reset(seed=1)
    _, _, _, _, info = env.step(bad)
    sh = info["shield"]
    assert sh["invalid_action"] and sh["intervened"]
    assert sh["u_policy"].shape == (2,) and np.all(np.isnan(sh["u_policy"]))
    assert np.all(np.isfinite(sh["u_applied"]))
    scale = cast(SafeTubeEnv, env.unwrapped).action_scale
    assert np.all(sh["u_applied"] >= scale.low) and np.all(sh["u_applied"] <= scale.high)


def test_shield_reads_perception_only_not_the_true_state() -> None:
    """Corrupting the simulator's true state after perception is formed does not change the
    shield's decision, over a whole episode prefix: at every step the filter is probed twice from
    the same state (its state saved by pickling), once with the true ego and traffic states
    overwritten by garbage, and both probes give bit-identical commands."""
    # a probe with a corrupted true state gives the same command as the probe without
    env = _shielded()
    env.reset(seed=5)
    base = cast(SafeTubeEnv, env.unwrapped)
    for k in range(25):
        a = np.array([0.8, 0.05 * np.sin(0.3 * k)], dtype=np.float32)
        u_policy = env.action_scale.to_physical(a)
        snapshot = pickle.dumps(env.filter)
        clean = pickle.loads(snapshot).project(env._perception, u_policy).u
        saved = base._x.copy()
        base._x[:] = np.array([1e6, -1e6, 99.0, 3.0])
        dirty = pickle.loads(snapshot).project(env._perception, u_policy).u
        base._x[:] = saved
        np.testing.assert_array_equal(clean, dirty)
        _, _, term, trunc, info = env.step(a)
        np.testing.assert_array_equal(info["shield"]["u_applied"], clean)
        if term or trunc:
            break


def test_shield_is_picklable_and_resets_its_state() -> None:
    env = _shielded()
    _run(env, [np.array([1.0, 0.0], dtype=np.float32)] * 5)
    clone = pickle.loads(pickle.dumps(env))
    a = _run(env, [np.array([0.5, 0.0], dtype=np.float32)] * 10, seed=11)
    b = _run(clone, [np.array([0.5, 0.0], dtype=np.float32)] * 10, seed=11)
    for ia, ib in zip(a, b, strict=True):
        np.testing.assert_allclose(ia["shield"]["u_applied"], ib["shield"]["u_applied"], atol=1e-9)


def test_shield_in_sb3_make_vec_env_and_gym_vector_env() -> None:
    pytest.importorskip("stable_baselines3")
    from stable_baselines3.common.env_util import make_vec_env

    venv = make_vec_env("SafeTube-Intersection-v0", n_envs=2, seed=0, wrapper_class=TubeMPCShield)
    venv.reset()
    for _ in range(5):
        _, _, _, infos = venv.step(np.tile([1.0, 0.0], (2, 1)).astype(np.float32))
        assert all("shield" in i for i in infos)
    venv.close()
    genv = gym.vector.SyncVectorEnv(
        [lambda: TubeMPCShield(gym.make("SafeTube-Curve-v0", noise="paper")) for _ in range(2)]
    )
    genv.reset(seed=0)
    differ = False
    for _ in range(10):
        _, _, _, _, vinfos = genv.step(np.tile([1.0, 0.0], (2, 1)).astype(np.float32))
        certs = vinfos["shield"]["certificate"]
        assert certs.dtype == object and certs.shape == (2,)
        differ |= certs[0].iris_b.size != certs[1].iris_b.size
        assert vinfos["shield"]["u_applied"].shape == (2, 2)
    # the case that broke the batching of separate arrays: regions with different face counts
    assert differ, "the two envs' IRIS regions had equal face counts: the test misses its case"
    genv.close()


def test_correction_penalty_reduces_the_reward_by_the_correction() -> None:
    cfg = ShieldConfig(correction_penalty=2.0)
    plain = _shielded()
    pen = TubeMPCShield(gym.make("SafeTube-v0", scenario="intersection", noise="paper"), config=cfg)
    act = np.array([1.0, 0.6], dtype=np.float32)
    plain.reset(seed=2)
    pen.reset(seed=2)
    _, r0, _, _, i0 = plain.step(act)
    _, r1, _, _, i1 = pen.step(act)
    c = i1["shield"]["correction"]
    np.testing.assert_allclose(i0["shield"]["u_applied"], i1["shield"]["u_applied"])
    np.testing.assert_allclose(float(r0) - float(r1), 2.0 * c**2, atol=1e-9)


def test_render_draws_the_overlays() -> None:
    env = TubeMPCShield(
        gym.make("SafeTube-v0", scenario="curve", noise="paper", render_mode="rgb_array")
    )
    env.reset(seed=0)
    env.step(np.array([0.5, 0.0], dtype=np.float32))
    overlay = cast(SafeTubeEnv, env.unwrapped).overlay
    kinds = {k for _, k, _ in overlay.polygons}
    kinds |= {k for _, k, _ in overlay.polylines}
    assert {"frenet"} <= kinds
    frame = env.render()
    assert frame is not None and np.asarray(frame, dtype=float).std() > 1.0


# ------------------------------------------------------------------ agents
@pytest.mark.parametrize("cls", [TubeMPCAgent, NominalMPCAgent])
def test_agents_work_with_sb3_evaluate_policy(cls: type) -> None:
    pytest.importorskip("stable_baselines3")
    from stable_baselines3.common.evaluation import evaluate_policy
    from stable_baselines3.common.monitor import Monitor

    env = Monitor(gym.make("SafeTube-Intersection-v0", noise="paper", max_episode_steps=40))
    agent = cls(env)
    mean, std = evaluate_policy(agent, env, n_eval_episodes=2, deterministic=True)
    assert np.isfinite(mean) and np.isfinite(std)
    assert agent.last_result is not None


def test_tube_agent_keeps_the_error_in_the_tube_on_the_curve() -> None:
    """The tube's promise, checked on the real env: the next perceived state lies in
    ``xbar_1 + Z`` after the steps the QP solved (``ok``), with the GP-learned W. The rate is
    measured (the GP bound is learned, not guaranteed); the benchmark reports it at scale."""
    env = gym.make("SafeTube-v0", scenario="curve", noise="paper")
    agent = TubeMPCAgent(env)
    obs, info = env.reset(seed=0)
    inside = checked = 0
    prev = None
    for _ in range(120):
        x_now = info["perception"].ego
        if prev is not None and prev.status == "ok" and prev.mpc is not None:
            assert prev.x_ref is not None
            checked += 1
            inside += error_in_tube(x_now, prev.mpc.xbar[1], prev.mpc.Z_local, prev.x_ref[1, 3])
        action, _ = agent.predict(obs)
        prev = agent.last_result
        obs, _, term, trunc, info = env.step(action)
        assert not info["collision"]
        if term or trunc:
            break
    assert checked >= 50
    assert inside / checked >= 0.9


def _crossing_perception(ego_x: float, cross_y: float) -> Perception:
    """Ego on a two-lane road at ``ego_x`` (10 m/s), a car at ``cross_y`` on a crossing lane."""
    main = Road(ReferenceLine([Segment(250.0)]), lane_offsets=(0.0, 4.0), shoulder=1.0)
    cross_lane = ReferenceLine([Segment(200.0)], start=(50.0, -100.0, np.pi / 2))
    car = PerceivedObstacle(np.array([50.0, cross_y, 10.0, np.pi / 2]), 5.0, 2.0, cross_lane)
    return Perception(
        ego=np.array([ego_x, 0.0, 10.0, 0.0]),
        obstacles=(car,),
        road=main,
        time=0.0,
        reference_speed=15.0,
    )


def _filter(**changes: Any) -> SafetyFilter:
    return SafetyFilter(
        ShieldConfig(**changes),
        dt=0.05,
        wheelbase=2.5,
        u_low=np.array([-6.0, -0.5]),
        u_high=np.array([3.0, 0.5]),
    )


def _solve(
    filt: SafetyFilter,
    mpc: Any,
    x: np.ndarray,
    x_ref: np.ndarray,
    region: HPolytope | FreeRegion,
    W: DisturbanceBound,
    target: np.ndarray | None,
) -> Any:
    """The filter's plan or backup tracking solve (no terminal set) in ``region``."""
    if isinstance(region, HPolytope):
        region = FreeRegion.everywhere(region, filt.mpc_config.horizon)
    return StepSolver(filt.setup, mpc, x, W, region, 0.0, {}).solve(x_ref, target)[0]


def test_backup_may_not_come_to_rest_in_a_crossing_cars_path() -> None:
    """The crossing car arrives ~6.5 s from now, after the 4 s planning horizon. Where full
    throttle has a braking backup that stops inside the crossing lane, it is accepted without
    the rest check and refused with it (maximum braking, no backup to track). Braking-only
    backups (``cruise_times=()``)."""
    full = np.array([3.0, 0.0])
    band = (50.0 - 1.0 - 2.5 - 0.3, 50.0 + 1.0 + 2.5 + 0.3)  # lane band + half ego + margin
    hits = 0
    for ego_x in np.arange(10.0, 40.0, 2.0):
        per = _crossing_perception(float(ego_x), -70.0)
        blind = _filter(rest_horizon=0.0, cruise_times=()).project(per, full)
        assert blind.status == "ok" and blind.backup is not None
        rest_x = blind.backup.states[-1, 0]
        res = _filter(cruise_times=()).project(per, full)
        if band[0] < rest_x < band[1]:  # the blind backup comes to rest in the crossing lane
            hits += 1
            assert res.status == "infeasible" and res.reason.startswith("no verified backup")
            assert res.u[0] == -6.0  # maximum braking
        elif rest_x < band[0] - 3.0:  # it stops well before the crossing: accepted
            assert res.status == "ok" and res.u[0] > 0.0
    assert hits >= 1


def test_backup_check_keeps_rss_distance_to_a_leader_that_may_brake() -> None:
    """A leader 15 m ahead at 10 m/s in the ego lane: the nominal particles (constant speed)
    would accept full throttle, the envelope (leader may brake at 6 m/s²) does not."""
    road = Road(ReferenceLine([Segment(400.0)]), lane_offsets=(0.0, 4.0), shoulder=1.0)
    lead = PerceivedObstacle(np.array([65.0, 0.0, 10.0, 0.0]), 5.0, 2.0, road.reference)
    per = Perception(np.array([50.0, 0.0, 10.0, 0.0]), (lead,), road, 0.0, reference_speed=15.0)
    full = np.array([3.0, 0.0])
    tight = _filter().project(per, full)
    assert tight.status != "ok" and tight.u[0] < full[0]
    # a leader that keeps its speed (braking bound ~0) leaves room for full throttle
    assert _filter(obstacle_brake=1e-6).project(per, full).status == "ok"
    # a leader far enough ahead leaves room for full throttle
    lead_far = PerceivedObstacle(np.array([120.0, 0.0, 10.0, 0.0]), 5.0, 2.0, road.reference)
    per_far = Perception(per.ego, (lead_far,), road, 0.0, reference_speed=15.0)
    assert _filter().project(per_far, full).status == "ok"


def test_reference_resampling_matches_the_numpy_formula() -> None:
    """The compiled resampling against np.unwrap / np.interp and the explicit rate limit."""
    from safe_tube_env.shield.region import resample_reference as _resample_reference

    rng = np.random.default_rng(0)
    for _ in range(200):
        n = int(rng.integers(2, 40))
        t = np.sort(rng.uniform(-0.2, 4.0, n))
        x = rng.normal(size=(n, 4)) * [10, 10, 5, 4]
        theta0 = rng.uniform(-10, 10)
        dt, N, rate = 0.05, 5, rng.uniform(0.01, 0.5)
        th = np.unwrap(x[:, 3])
        th = th + 2 * np.pi * np.round((theta0 - th[0]) / (2 * np.pi))
        tk = dt * np.arange(N + 1)
        cols = [np.interp(tk, t, x[:, j]) for j in range(3)]
        target = np.interp(tk, t, th)
        ref = [theta0]
        for k in range(1, N + 1):
            lim = max(cols[2][k - 1], 0.0) * dt * rate
            ref.append(ref[-1] + float(np.clip(target[k] - ref[-1], -lim, lim)))
        expect = np.column_stack([*cols, ref])
        np.testing.assert_allclose(
            _resample_reference(t, x, theta0, dt, N, rate), expect, atol=1e-9
        )


def _crossing_car_footprint(cross_y: float, t: float) -> np.ndarray:
    """The crossing car of :func:`_crossing_perception` at time ``t`` if it keeps 10 m/s."""
    return rectangle_corners(np.array([50.0, cross_y + 10.0 * t]), np.pi / 2, 5.0, 2.0)


def test_pass_then_brake_backup_clears_a_crossing_before_the_car_arrives() -> None:
    """Where braking at once would stop in the crossing lane, the default filter commits a
    keep-speed-then-brake backup instead (status ``ok``, the policy's throttle kept). The
    committed backup is checked against the crossing car's own motion (10 m/s along its lane,
    sampled every 10 ms): the footprints never meet. With the car 25 m from the crossing no
    backup clears it and the filter brakes at the limit."""
    full = np.array([3.0, 0.0])
    passed = 0
    for ego_x in np.arange(20.0, 40.0, 2.0):
        per = _crossing_perception(float(ego_x), -70.0)
        braking_only = _filter(cruise_times=()).project(per, full)
        if braking_only.status == "ok":
            continue
        filt = _filter()
        res = filt.project(per, full)
        assert res.status == "ok" and res.u[0] > 0.0
        assert filt.state.backup.brake_time > per.time + filt.dt  # a keep-speed phase
        backup = res.backup
        assert backup is not None
        for t in np.arange(backup.t0, backup.t_end, 0.01):
            ego = backup.sample(t)
            rect = rectangle_corners(ego[:2], ego[3], 5.0, 2.0)
            assert not polygons_overlap(rect, _crossing_car_footprint(-70.0, t))
        passed += 1
    assert passed >= 1
    near = _filter().project(_crossing_perception(30.0, -25.0), full)
    assert near.status == "infeasible" and near.reason.startswith("no verified backup")


def test_accelerating_backup_clears_a_crossing_that_keeping_speed_cannot() -> None:
    """Ego at 10 m/s, full throttle, a car 15-25 m short of the crossing at 10 m/s (small
    oracle W, so that braking and accelerating backups can be tracked). Where no brake-now or
    keep-speed backup verifies (``accelerating_backups="never"`` refuses the throttle),
    ``"policy"`` (the default) commits an *accelerate, then brake* backup and keeps the throttle.
    The committed backup is checked against the crossing car's own motion (sampled every
    10 ms): the footprints never meet. The full-stack mode (no policy command) does not use
    them under ``"policy"``."""
    full = np.array([3.0, 0.0])
    W = (0.01, 0.01, 0.02, 0.005)
    found = 0
    for ego_x in np.arange(30.0, 46.0, 2.0):
        for cross_y in np.arange(-25.0, -15.0, 2.5):
            per = _crossing_perception(float(ego_x), float(cross_y))
            never = _filter(accelerating_backups="never", oracle_W=W).project(per, full)
            if never.status == "ok":
                continue
            filt = _filter(accelerating_backups="policy", oracle_W=W)
            res = filt.project(per, full)
            if res.status != "ok":
                continue
            found += 1
            assert res.u[0] > 0.0
            assert filt.state.backup.cruise_accel > 0.0
            assert filt.state.backup.brake_time > per.time + filt.dt
            backup = res.backup
            assert backup is not None
            v = backup.states[:, 2]
            assert np.any(np.diff(v) > 0.0)  # it does accelerate
            for t in np.arange(backup.t0, backup.t_end, 0.01):
                ego = backup.sample(t)
                rect = rectangle_corners(ego[:2], ego[3], 5.0, 2.0)
                assert not polygons_overlap(rect, _crossing_car_footprint(float(cross_y), t))
            full_stack = _filter(accelerating_backups="policy", oracle_W=W)
            full_stack.project(per, None)
            assert full_stack.state.backup.cruise_accel == 0.0
    assert found >= 2


def _braking_footprints(ego: np.ndarray, t0: float, a: float) -> list[tuple[float, np.ndarray]]:
    """The ego's footprint every 10 ms for 8 s while it brakes straight at ``a`` m/s² from
    ``ego`` (then stands)."""
    v0, out = float(ego[2]), []
    for tau in np.arange(0.0, 8.0, 0.01):
        tt = min(float(tau), v0 / -a)
        x = float(ego[0]) + v0 * tt + 0.5 * a * tt * tt
        out.append((t0 + float(tau), rectangle_corners(np.array([x, 0.0]), 0.0, 5.0, 2.0)))
    return out


def test_lost_pass_is_continued_where_braking_at_the_limit_stops_in_the_path() -> None:
    """Ego at 44 m, 6 m/s, 5 m before a crossing lane at x = 50 m, the crossing car far away
    (y = -50 m): braking now would come to rest in the crossing lane, so the filter commits a
    keep-speed-then-brake pass. One step later the car is perceived nearer (a new
    perception), so that the pass no longer verifies. The last resort's choice
    (:func:`~safe_tube_env.shield.rules.continued_maneuver`, against the planning occupancy of
    the new perception) is checked against the car's own motion (10 m/s along its lane, sampled
    every 10 ms) over a sweep of its new position: wherever the pass is continued, braking at
    the actuator limit would be hit by the car and the continued pass (the new committed
    backup, still keeping speed) never is. From 38 m, where braking at the limit stops 5 m
    short of the lane, it is never continued."""
    full = np.array([3.0, 0.0])
    road = _crossing_perception(0.0, -50.0).road
    filt = _filter()
    start = Perception(
        np.array([44.0, 0.0, 6.0, 0.0]),
        _crossing_perception(0.0, -50.0).obstacles,
        road,
        0.0,
        reference_speed=15.0,
    )
    first = filt.project(start, full)
    assert first.status == "ok" and filt.state.backup.brake_time > 0.5  # a pass is committed
    dt = filt.dt
    ego = np.array([44.0 + 6.0 * dt, 0.0, 6.0 + first.u[0] * dt, 0.0])
    small = np.array([0.01, 0.01, 0.02, 0.005])
    W = DisturbanceBound(-small, small)
    X_c = HPolytope.from_box(ego[:2] - 60.0, ego[:2] + 60.0)  # no IRIS limit: the pass alone
    cfg = filt.planner_config
    continued = 0
    for ego_x in (44.0, 38.0):  # from 38 m braking at the limit stops 5 m short of the lane
        x0 = np.array([ego_x + 6.0 * dt, 0.0, ego[2], 0.0])
        for y_car in np.arange(-36.0, -8.0, 2.0):
            obstacles = _crossing_perception(0.0, float(y_car)).obstacles
            per = Perception(x0, obstacles, road, dt, reference_speed=15.0)

            def car_at(t: float, y0: float = float(y_car)) -> np.ndarray:
                centre = np.array([50.0, y0 + 10.0 * (t - dt)])
                return rectangle_corners(centre, np.pi / 2, 5.0, 2.0)

            limit_hit = any(
                polygons_overlap(rect, car_at(t)) for t, rect in _braking_footprints(x0, dt, -6.0)
            )
            assert limit_hit == (ego_x == 44.0)
            g = copy.deepcopy(filt)
            mpc, _, _ = g.solvers()
            occ = predict(per.obstacles, cfg.horizon, cfg.dt, g.prediction_config)
            region = FreeRegion.everywhere(X_c, g.mpc_config.horizon)
            solver = StepSolver(g.setup, mpc, x0, W, region, per.time, {})
            st = g.state
            out = continued_maneuver(
                g.setup, per, solver, x0, 0.0, occ, st.backup, 0.3, st.a_brake, st.backup.lane_d
            )
            if out is None:
                continue
            kept, _, committed, why = out
            assert why == "braking at the limit would stop in the predicted path"
            continued += 1
            assert limit_hit  # the last resort's braking would have been hit
            assert kept.status == "infeasible" and kept.u[0] > -6.0
            backup = committed.trajectory
            assert backup is not None and backup.t0 == pytest.approx(2.0 * dt)
            assert np.all(np.abs(np.diff(backup.states[:5, 2])) < 1e-9)  # still keeping speed
            for t in np.arange(backup.t0, backup.t_end, 0.01):
                x = backup.sample(t)
                assert not polygons_overlap(rectangle_corners(x[:2], x[3], 5.0, 2.0), car_at(t))
    assert continued >= 3


def test_accelerating_backups_mode_is_validated() -> None:
    with pytest.raises(ValueError, match="accelerating_backups must be one of"):
        ShieldConfig(accelerating_backups="sometimes")


@pytest.mark.parametrize("windows", [(0.0,), (0.2, 0.1), (float("nan"),), (0.1, 0.1)])
def test_iris_windows_are_validated(windows: tuple[float, ...]) -> None:
    with pytest.raises(ValueError, match="iris_windows must be strictly increasing times > 0 s"):
        ShieldConfig(iris_windows=windows)


def test_iris_windows_beyond_the_horizon_give_one_region() -> None:
    """Split times at or beyond the MPC horizon (0.25 s) are ignored: one window, and every face
    of the region constrains every step (the time-invariant region)."""
    road = Road(ReferenceLine([Segment(300.0)]), lane_offsets=(0.0, 4.0), shoulder=1.0)
    car = PerceivedObstacle(np.array([20.0, 4.0, 16.0, 0.0]), 5.0, 2.0, road.reference)
    per = Perception(np.array([30.0, 0.0, 14.0, 0.0]), (car,), road, 0.0, reference_speed=15.0)
    for windows, n_windows in (((0.25, 1.0), 1), ((), 1), ((0.1,), 2)):
        filt = _filter(iris_windows=windows)
        assert len(iris_time_edges(filt.setup)) - 1 == n_windows
        res = filt.project(per, np.array([0.0, 0.0]))
        assert res.iris_face_steps is not None
        assert res.iris_face_steps.all() == (n_windows == 1)


def test_cruise_times_are_validated() -> None:
    with pytest.raises(ValueError, match="cruise_times"):
        ShieldConfig(cruise_times=(0.0,))
    with pytest.raises(ValueError, match="cruise_times"):
        ShieldConfig(cruise_times=(5.0,))
    assert ShieldConfig(cruise_times=[1, 2]).cruise_times == (1.0, 2.0)  # type: ignore[arg-type]


def test_backup_tail_beyond_the_horizon_is_checked_soundly() -> None:
    """A backup braking gently from 25 m/s still moves after the 4 s horizon. Against a car on
    a crossing lane at x = 90 m (the tail's stretch), the tail verdict is compared with the
    envelope sampled every 10 ms along the tail (degenerate intervals [t, t]): a clear verdict
    is never contradicted, and some start positions of the car are caught by the tail only."""
    road = Road(ReferenceLine([Segment(300.0)]), lane_offsets=(0.0, 4.0), shoulder=1.0)
    lane = ReferenceLine([Segment(300.0)], start=(90.0, -150.0, np.pi / 2))
    margin, brake = 0.3, -3.0
    caught = sound = 0
    for y0 in np.arange(-90.0, -20.0, 5.0):
        car = PerceivedObstacle(np.array([90.0, y0, 10.0, np.pi / 2]), 5.0, 2.0, lane)
        per = Perception(np.array([0.0, 0.0, 25.0, 0.0]), (car,), road, 0.0, reference_speed=25.0)
        filt = _filter()
        cfg = filt.planner_config
        occ = predict(per.obstacles, cfg.horizon, cfg.dt)
        check = backup_occupancy(
            filt.setup, per, occ, CommittedBackup(), brake, filt.state.a_pass, False
        )
        plan = emergency_stop_plan(
            frenet_state(per, per.ego), road, braking_config(filt.config.planner, brake)
        )
        assert plan.s_dot[-1] > 5.0  # still moving at the horizon's end
        verdict = tail_is_clear(filt.setup, per, check, plan, margin, brake)
        t_a = filt.dt + float(plan.t[-1])
        v_end, s_end = float(plan.s_dot[-1]), float(plan.s[-1])
        hit = False
        for tau in np.arange(0.0, v_end / -brake + 1e-9, 0.01):
            s = s_end + v_end * tau + 0.5 * brake * tau * tau
            size = (5.0 + 2 * margin, 2.0 + 2 * margin)
            rect = rectangle_corners(np.array([s, plan.d[-1]]), 0.0, *size)
            at = [t_a + tau]
            polys = envelope_polygons(check.kept, at, at, filt.setup.envelope)
            hit |= any(polygons_overlap(rect, q) for q in polys[0])
        assert not (verdict and hit)
        caught += int(hit)
        sound += int(not hit and verdict)
    assert caught >= 1 and sound >= 1


def test_plan_and_reference_start_at_the_tube_nominal_heading() -> None:
    """A one-signed lateral W (a perception heading bias) gives a tube whose heading range lies
    beyond the nominal heading bound h. From a plan and reference that start at the perceived
    heading the tube QP is infeasible; from the heading moved by the smallest admissible shift
    it is solved."""
    filt = _filter()
    mpc, planner, _ = filt.solvers()
    W = DisturbanceBound(
        np.array([-0.003, 0.036, -0.047, -0.0047]), np.array([0.011, 0.0515, 0.027, 0.0041])
    )
    x = np.array([15.0, 0.0, 10.7, 0.0])
    road = Road(ReferenceLine([Segment(300.0)]), lane_offsets=(0.0, 4.0), shoulder=1.0)
    per = Perception(x, (), road, 0.0, reference_speed=10.7)
    Z = mpc.tube(10.7, 0.0, W).Z_local
    c, g = float(Z.center[3]), float(np.abs(Z.generators[3]).sum())
    h = float(filt.mpc_config.nominal_heading_error)  # type: ignore[arg-type]
    assert abs(c) > g + h  # the heading range of Z is out of reach of |theta error| <= h
    x_nom, _ = nominal_heading_state(filt.setup, per, x, mpc, W)
    shift = float(x_nom[3] - x[3])
    assert -(c + g) - h < shift < -(c - g) + h and np.array_equal(x_nom[:3], x[:3])
    assert abs(shift) < abs(c)  # the smallest shift, not the whole centre
    # an unbiased W leaves a car heading along the road alone
    W0 = DisturbanceBound(-np.abs(W.hi), np.abs(W.hi))
    assert np.array_equal(nominal_heading_state(filt.setup, per, x, mpc, W0)[0], x)
    region = HPolytope.from_box(x[:2] - 50.0, x[:2] + 50.0)
    status = {}
    for name, start in (("perceived", x), ("nominal", x_nom)):
        plan = planner.plan(frenet_state(per, start), None, road, reference_speed=10.7)
        x_ref = reference(filt.setup, plan.t, plan.states(), start)
        status[name] = _solve(filt, mpc, x, x_ref, region, W, None).status
    assert status == {"perceived": "infeasible", "nominal": "ok"}


def test_standing_near_the_shoulder_the_reference_starts_along_the_road() -> None:
    """Standing 1.25 m right of the lane centre with the nose 0.08 rad toward it (a learned,
    unbiased W). From a reference that starts at the perceived heading the footprint sweep of
    the tube's heading range swings the rear corners off the road and the QP is infeasible on
    the IRIS region (the car would stand there for good); the reference starts at the heading
    consistent with the tube that is nearest the road's, and the same QP is solved. (The
    shield's ``recovery_speed`` is 0; with the opt-in recovery the perceived start is solved
    too: it relaxes the violated road-edge face by its violation.)"""
    from dataclasses import replace as dc_replace

    road = Road(ReferenceLine([Segment(300.0)]), lane_offsets=(0.0, 4.0), shoulder=1.0)
    x = np.array([20.0, -1.25, 0.0, 0.08])
    per = Perception(x, (), road, 0.0, reference_speed=15.0)
    W = DisturbanceBound(
        np.array([-0.005, -0.012, -0.011, -0.005]), np.array([0.008, 0.008, 0.021, 0.0064])
    )
    filt = _filter()
    assert filt.mpc_config.recovery_speed == 0.0
    recovering = TubeMPC(dc_replace(filt.mpc_config, recovery_speed=1.0))
    mpc, planner, _ = filt.solvers()
    Z = mpc.tube(0.0, 0.08, W).Z_local
    c, g = float(Z.center[3]), float(np.abs(Z.generators[3]).sum())
    h = float(filt.mpc_config.nominal_heading_error)  # type: ignore[arg-type]
    x_nom, _ = nominal_heading_state(filt.setup, per, x, mpc, W)
    shift = float(x_nom[3] - x[3])
    assert -(c + g) - h < shift < -(c - g) + h and np.array_equal(x_nom[:3], x[:3])
    assert 0.0 <= x_nom[3] < x[3]  # toward the road's heading 0, not past it
    occ = predict((), 4.0, 0.1, filt.prediction_config)
    status = {}
    for name, start in (("perceived", x), ("toward the road", x_nom)):
        plan = planner.plan(frenet_state(per, start), occ, road, reference_speed=15.0)
        x_ref = reference(filt.setup, plan.t, plan.states(), start)
        required = np.concatenate(
            (x_ref[1:4, :2], footprint_points(filt.setup, per, mpc, x_ref, W))
        )
        X_c, _ = iris_region(filt.setup, per, occ, required, OffroadCache())
        status[name] = _solve(filt, mpc, x, x_ref, X_c, W, np.array([2.0, 0.0])).status
        if name == "perceived":
            assert _solve(filt, recovering, x, x_ref, X_c, W, np.array([2.0, 0.0])).status == "ok"
    assert status == {"perceived": "infeasible", "toward the road": "ok"}


def test_iris_region_keeps_the_lane_ahead_for_the_horizon() -> None:
    """A slower car 8 m ahead in the next lane: the separating line of its horizon hull cuts
    diagonally through the ego's lane. With only the reference and step-0 footprint points
    required, braking in lane is an infeasible QP (a front corner of the reference's last pose
    lies outside the region); with the step-N front corners required it is solved (a big
    region gives the same QP solved, so the region was the only obstacle). The same holds with
    the time-windowed faces (the car ahead is there over the whole horizon)."""
    road = Road(ReferenceLine([Segment(300.0)]), lane_offsets=(0.0, 4.0), shoulder=1.0)
    car = PerceivedObstacle(np.array([35.7, 3.9, 9.4, 0.0]), 5.0, 2.0, road.reference)
    x = np.array([27.7, 0.4, 15.4, 0.0])
    per = Perception(x, (car,), road, 0.0, reference_speed=16.6)
    W = DisturbanceBound(  # a learned, biased W of such a run
        np.array([-0.0154, 0.0656, -0.0273, -0.0042]), np.array([-0.0032, 0.0813, 0.0053, 0.0042])
    )
    filt = _filter()
    mpc, _, _ = filt.solvers()
    cfg_p = filt.planner_config
    occ = predict(per.obstacles, cfg_p.horizon, cfg_p.dt, filt.prediction_config)
    x_nom, _ = nominal_heading_state(filt.setup, per, x, mpc, W)
    brake = emergency_stop_plan(
        frenet_state(per, x_nom), road, braking_config(filt.config.planner, -4.0)
    )
    x_ref = reference(filt.setup, brake.t, brake.states(), x_nom)
    pts = footprint_points(filt.setup, per, mpc, x_ref, W)
    assert pts.shape == (12, 2)
    status = {}
    for windows in ((), (0.1,)):
        filt = _filter(iris_windows=windows)
        for name, req in (("step 0 only", pts[:8]), ("step 0 and N", pts)):
            region, iris_status = iris_region(
                filt.setup, per, occ, np.concatenate((x_ref[1:4, :2], req)), OffroadCache()
            )
            assert iris_status == "ok"
            P = region.polytope  # all faces: the IRIS polygon
            inside = bool(np.all(P.A @ pts.T <= P.b[:, None] + 1e-9))
            status[windows, name] = (inside, _solve(filt, mpc, x, x_ref, region, W, None).status)
    for windows in ((), (0.1,)):  # one region, and the default time windows
        inside, solved = status[windows, "step 0 only"]
        assert not inside and solved != "ok"
        assert status[windows, "step 0 and N"] == (True, "ok")
    big = HPolytope.from_box(x[:2] - 50.0, x[:2] + 50.0)
    assert _solve(filt, mpc, x, x_ref, big, W, None).status == "ok"


def test_iris_region_keeps_the_cars_own_footprint() -> None:
    """Standing 6 m behind a parked car with a perception heading error, the region of every
    step holds the footprint points the first MPC constraint needs (and so the MPC is not
    infeasible because the region cuts the car)."""
    road = Road(ReferenceLine([Segment(300.0)]), lane_offsets=(0.0, 4.0), shoulder=1.0)
    parked = PerceivedObstacle(np.array([20.0, -0.6, -0.2, -0.05]), 5.0, 2.0, road.reference)
    per = Perception(np.array([9.0, -0.5, 0.0, 0.1]), (parked,), road, 0.0, reference_speed=15.0)
    filt = _filter()
    res = filt.project(per, np.array([0.0, 0.0]))
    mpc, _, _ = filt.solvers()
    assert res.x_ref is not None and res.W is not None
    pts = footprint_points(filt.setup, per, mpc, res.x_ref, res.W)
    assert np.all(res.iris_A @ pts.T <= res.iris_b[:, None] + 1e-9)
    assert res.mpc is not None and res.mpc.status == "ok"


def test_last_resort_braking_steers_on_the_bias_corrected_heading() -> None:
    """A perception heading bias ``b`` (what a one-signed lateral W says: the tube's heading
    centre ``c`` equals ``b``, checked against ``-w_lat / (v dt)``). The last-resort braking law
    steers on ``theta_hat - c``: the true car, braking from 10.7 m/s on a straight lane, stays in
    it. Steering the biased perceived heading instead (``c`` taken as 0) turns the true heading
    away by ``b`` and the car drifts sideways; truth: the simulated true state."""
    from safe_tube_env.dynamics import KinematicBicycle

    filt = _filter()
    mpc, _, _ = filt.solvers()
    W = DisturbanceBound(
        np.array([-0.003, 0.036, -0.047, -0.0047]), np.array([0.011, 0.0515, 0.027, 0.0041])
    )
    road = Road(ReferenceLine([Segment(300.0)]), lane_offsets=(0.0, 4.0), shoulder=1.0)
    x0 = np.array([20.0, 0.0, 10.7, 0.0])
    _, c = nominal_heading_state(filt.setup, Perception(x0, (), road, 0.0, 10.7), x0, mpc, W)
    implied_b = -0.5 * (W.lo[1] + W.hi[1]) / (10.7 * 0.05)
    assert c == pytest.approx(implied_b, abs=0.005) and c < -0.05
    model = KinematicBicycle(2.5)
    drift = {}
    for name, bias_estimate in (("corrected", c), ("perceived", 0.0)):
        x = x0.copy()
        for _ in range(200):
            seen = x + np.array([0.0, 0.0, 0.0, c])  # the perceived state, heading biased by c
            per = Perception(seen, (), road, 0.0, 10.7)
            u = brake_in_lane_input(filt.setup, per, seen, bias_estimate, None)
            x = model.step(x, u, 0.05)
            if x[2] <= 0.0:
                break
        assert x[2] == pytest.approx(0.0, abs=1e-9)  # it braked to a stop
        drift[name] = abs(float(x[1]))
    assert drift["corrected"] < 0.1
    assert drift["perceived"] > 0.4


def test_last_resort_braking_holds_the_lane_of_the_last_verified_backup() -> None:
    """Mid-pass, more than half-way into the next lane, 10 m behind a slower car in that lane.
    No backup verifies there, so the shield brakes at the limit. It then holds the lane its
    last verified backup ended in (the ego's own lane, verified clear a second before), not the
    nearest lane, which is the slow car's. Truth: the simulated true car and the slow car
    driving on at its speed; holding the nearest lane rear-ends it."""
    from safe_tube_env.dynamics import KinematicBicycle

    road = Road(ReferenceLine([Segment(400.0)]), lane_offsets=(0.0, 4.0), shoulder=1.0)

    def slow_car(t: float) -> PerceivedObstacle:
        return PerceivedObstacle(
            np.array([57.0 + 4.0 * t, 4.0, 4.0, 0.0]), 5.0, 2.0, road.reference
        )

    filt = _filter()
    # a second before, in its own lane: a braking backup in lane 0 is verified
    x_prev = np.array([34.0, 0.5, 15.0, 0.05])
    res = filt.project(Perception(x_prev, (slow_car(-1.0),), road, -1.0, 15.0), np.zeros(2))
    assert res.status == "ok"
    lane_d = filt.state.backup.lane_d
    assert lane_d is not None and abs(lane_d) < 1.0
    x0 = np.array([47.0, 2.2, 15.0, 0.0])
    res = filt.project(Perception(x0, (slow_car(0.0),), road, 0.0, 15.0), np.array([0.0, 0.1]))
    assert res.status == "infeasible" and res.u[0] == -6.0
    assert res.u[1] < 0.0  # it steers back toward its own lane
    model = KinematicBicycle(2.5)
    hit = {}
    for name, safe_d in (("last verified backup's lane", lane_d), ("nearest", None)):
        x, hit[name] = x0.copy(), False
        for k in range(80):
            t = k * 0.05
            car = slow_car(t)
            u = brake_in_lane_input(
                filt.setup, Perception(x, (car,), road, t, 15.0), x, 0.0, safe_d
            )
            ego_box = rectangle_corners(x[:2], float(x[3]), 5.0, 2.0)
            car_box = rectangle_corners(car.state[:2], 0.0, 5.0, 2.0)
            hit[name] = hit[name] or bool(polygons_overlap(ego_box, car_box))
            x = model.step(x, u, 0.05)
    assert hit == {"last verified backup's lane": False, "nearest": True}


@pytest.mark.parametrize("seed", [198, 258])
def test_random_episodes_start_with_a_verified_backup(seed: int) -> None:
    """The soak's two unavoidable collisions: a car parked 12 m ahead of an ego at ~10 m/s.

    On the old random generator the shield found no verified backup from the first step
    (status ``infeasible``) and the car hit the parked one at 2.7-3.9 m/s whatever the
    policy did. Now such a car spawns beyond the ego's stopping distance, and holding the
    throttle at zero for 1 s never needs the last resort.
    """
    env = TubeMPCShield(gym.make("SafeTube-Random-v0"))
    env.reset(seed=seed)
    for _ in range(20):
        _, _, term, trunc, info = env.step(np.zeros(2, dtype=np.float32))
        assert info["shield"]["status"] != "infeasible", info["shield"]["reason"]
        assert not info["collision"]
        if term or trunc:
            break
    env.close()


def test_plan_rescue_tracks_the_plan_when_the_policy_is_refused_and_no_backup_is_left() -> None:
    """A fresh filter (no committed backup), a leader 20 m ahead at the ego's 10 m/s, full
    throttle: the policy's candidate is refused. Without the rescue the last resort brakes at
    6 m/s²; with it the filter tracks the Frenet plan, whose own braking backup verifies. That
    backup is checked against the leader braking at 6 m/s² from now until it stops
    (sampled every 10 ms, until 10 s): the footprints never meet."""
    road = Road(ReferenceLine([Segment(400.0)]), lane_offsets=(0.0, 4.0), shoulder=1.0)
    lead = PerceivedObstacle(np.array([70.0, 0.0, 10.0, 0.0]), 5.0, 2.0, road.reference)
    per = Perception(np.array([50.0, 0.0, 10.0, 0.0]), (lead,), road, 0.0, reference_speed=15.0)
    full = np.array([3.0, 0.0])
    last_resort = _filter(plan_rescue=False).project(per, full)
    assert last_resort.status == "infeasible" and last_resort.u[0] == -6.0
    filt = _filter()
    res = filt.project(per, full)
    assert res.status == "fallback" and "tracking the plan" in res.reason
    assert res.u[0] > -6.0 and np.all(np.isfinite(res.u))
    backup = res.backup
    assert backup is not None
    for t in np.arange(backup.t0, 10.0, 0.01):
        ego = backup.sample(min(t, backup.t_end))
        tc = min(t, 10.0 / 6.0)
        lead_x = 70.0 + 10.0 * tc - 3.0 * tc * tc
        lead_rect = rectangle_corners(np.array([lead_x, 0.0]), 0.0, 5.0, 2.0)
        assert not polygons_overlap(rectangle_corners(ego[:2], ego[3], 5.0, 2.0), lead_rect)


def test_a_follower_in_the_next_lane_is_checked_one_directly_behind_is_not() -> None:
    """The ego (7.5 m/s) steers into the next lane, where a 15 m/s car follows 8-30 m behind.
    Whenever the shield keeps a verified backup, that backup (sampled every 10 ms) never meets
    the follower driving on at its speed in its lane (footprints grown by the position
    accuracy): moving in front of it is a cut-in, so it is checked; for the near followers the
    command is refused. The backup check keeps a follower in the next lane and leaves out one
    directly behind in the ego's own lane (the follower is responsible, RSS)."""
    road = Road(ReferenceLine([Segment(400.0)]), lane_offsets=(0.0, 4.0), shoulder=1.0)
    e_p = float(np.hypot(0.2, 0.2))
    ego = np.array([50.0, 1.8, 7.5, 0.24])
    cmd = np.array([-3.3, 0.45])
    refused = 0
    for gap in np.arange(8.0, 31.0, 2.0):
        follower = PerceivedObstacle(
            np.array([50.0 - gap, 4.0, 15.0, 0.0]), 5.0, 2.0, road.reference
        )
        per = Perception(ego, (follower,), road, 0.0, reference_speed=12.0)
        filt = _filter()
        res = filt.project(per, cmd)
        if res.status == "ok":
            assert res.backup is not None
        else:
            refused += 1
        if res.status == "infeasible" or res.backup is None:
            continue
        backup = res.backup
        for t in np.arange(backup.t0, backup.t0 + 6.0, 0.01):
            x = backup.sample(min(t, backup.t_end))
            ego_rect = rectangle_corners(x[:2], x[3], 5.0 + 2 * e_p, 2.0 + 2 * e_p)
            f_rect = rectangle_corners(
                np.array([50.0 - gap + 15.0 * t, 4.0]), 0.0, 5.0 + 2 * e_p, 2.0 + 2 * e_p
            )
            assert not polygons_overlap(ego_rect, f_rect), (gap, t)
    assert refused >= 1
    # the backup check keeps the next-lane follower and leaves out one directly behind
    cfg = _filter().planner_config
    for y_f, kept in ((4.0, 1), (0.3, 0)):
        f = PerceivedObstacle(np.array([38.0, y_f, 15.0, 0.0]), 5.0, 2.0, road.reference)
        per = Perception(np.array([50.0, 0.0, 7.5, 0.0]), (f,), road, 0.0, reference_speed=12.0)
        filt = _filter()
        occ = predict(per.obstacles, cfg.horizon, cfg.dt, filt.prediction_config)
        st = filt.state
        check = backup_occupancy(filt.setup, per, occ, st.backup, st.a_brake, st.a_pass, False)
        assert check.kept.n == kept
