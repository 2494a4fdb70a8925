"""SafeTube-v0: API, determinism, noise, scenario conflicts, rendering, errors, fast paths."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
from conftest import lane_keeper
from gymnasium.utils.env_checker import check_env

import safe_tube_env  # noqa: F401  (registers the ids)
from safe_tube_env.envs import SCENARIOS, EnvConfig, NoiseConfig, SafeTubeEnv

SCENARIO_IDS = {
    "overtake": "SafeTube-Overtake-v0",
    "intersection": "SafeTube-Intersection-v0",
    "curve": "SafeTube-Curve-v0",
    "random": "SafeTube-Random-v0",
}


@pytest.mark.parametrize("scenario", SCENARIOS)
def test_gymnasium_and_sb3_check_env(scenario: str) -> None:
    from stable_baselines3.common.env_checker import check_env as sb3_check_env

    env = gym.make("SafeTube-v0", scenario=scenario, noise="paper")
    check_env(env.unwrapped, skip_render_check=True)
    sb3_check_env(SafeTubeEnv(scenario=scenario), warn=True)
    env2 = gym.make(SCENARIO_IDS[scenario])
    assert env2.unwrapped.scenario == scenario  # type: ignore[attr-defined]


def test_make_without_import_by_module_prefix() -> None:
    env = gym.make("safe_tube_env:SafeTube-v0", scenario="curve")
    obs, info = env.reset(seed=0)
    assert env.observation_space.contains(obs)
    assert info["perception"].ego.shape == (4,)


def _rollout(seed: int, n: int = 60, scenario: str = "random") -> tuple[np.ndarray, np.ndarray]:
    env = gym.make("SafeTube-v0", scenario=scenario, noise="paper")
    obs, _ = env.reset(seed=seed)
    rng = np.random.default_rng(123)
    obs_hist, states = [obs], []
    for _ in range(n):
        obs, _, term, trunc, info = env.step(rng.uniform(-1, 1, 2).astype(np.float32))
        obs_hist.append(obs)
        states.append(info["true_state"])
        if term or trunc:
            break
    return np.array(obs_hist), np.array(states)


def test_determinism_and_seed_dependence() -> None:
    o1, s1 = _rollout(5)
    o2, s2 = _rollout(5)
    o3, _ = _rollout(6)
    np.testing.assert_array_equal(o1, o2)
    np.testing.assert_array_equal(s1, s2)
    assert o1.shape != o3.shape or not np.array_equal(o1, o3)


@pytest.mark.parametrize("scenario", ["overtake", "curve"])
def test_perception_error_bounded_and_nonzero(scenario: str) -> None:
    env = gym.make("SafeTube-v0", scenario=scenario, noise="paper")
    _, info = env.reset(seed=1)
    bound = np.array([0.2, 0.2, 0.2, 0.1])
    errs = []
    obstacle_errs = []
    for _ in range(150):
        _, _, term, trunc, info = env.step(np.array([0.3, 0.0], np.float32))
        e = info["perception"].ego - info["true_state"]
        e[3] = (e[3] + np.pi) % (2 * np.pi) - np.pi
        errs.append(e)
        tr = env.unwrapped.true_traffic.states()  # type: ignore[attr-defined]
        for ob in info["perception"].obstacles:
            obstacle_errs.append(np.min(np.abs(tr - ob.state).max(axis=1)))
        if term or trunc:
            break
    errs = np.abs(np.array(errs))
    assert np.all(errs <= bound + 1e-12)
    assert np.all(errs.min(axis=0) > 0.0)  # it is really noisy, on every component and step
    assert max(obstacle_errs) <= 0.2 + 1e-12 and max(obstacle_errs) > 0.0


@pytest.mark.parametrize("scenario", ["overtake", "random"])
def test_perception_error_is_a_bounded_slow_walk(scenario: str) -> None:
    """Per step the error moves by at most rate * bound, stays in the bound, and is not zero."""
    env = gym.make("SafeTube-v0", scenario=scenario, noise="paper")
    base = env.unwrapped
    nz = base.oracle_noise()  # type: ignore[attr-defined]
    bound = np.asarray(nz.perception)
    rate = nz.perception_rate
    assert rate is not None and 0.0 < rate < 1.0  # a slow walk, not white noise
    rng = np.random.default_rng(0)
    ego_err, car_err = [], []
    for seed in range(2):
        _, info = env.reset(seed=seed)
        errs_ep, cars_ep = [], []
        for _ in range(300):
            e = info["perception"].ego - info["true_state"]
            e[3] = (e[3] + np.pi) % (2 * np.pi) - np.pi
            errs_ep.append(e)
            # obstacles in spec order: the env perceives every car in sensor range
            tr = base.true_traffic.states()  # type: ignore[attr-defined]
            row = np.full((len(tr), 4), np.nan)
            for ob in info["perception"].obstacles:
                i = int(np.argmin(np.abs(tr - ob.state).max(axis=1)))
                row[i] = ob.state - tr[i]
            cars_ep.append(row)
            _, _, term, trunc, info = env.step(rng.uniform(-0.3, 1.0, 2).astype(np.float32))
            if term or trunc:
                break
        ego_err.append(np.array(errs_ep))
        car_err.append(np.array(cars_ep))
    for errs in ego_err + car_err:
        flat = errs.reshape(-1, 4)
        flat = flat[~np.isnan(flat).any(axis=1)]
        assert np.all(np.abs(flat) <= bound + 1e-12)
        steps = np.diff(errs, axis=0).reshape(-1, 4)
        steps = steps[~np.isnan(steps).any(axis=1)]
        assert len(steps) > 20
        assert np.all(np.abs(steps) <= rate * bound + 1e-12)
        assert np.all(np.abs(steps).max(axis=0) > 0.5 * rate * bound)  # it really moves
    ego = np.concatenate(ego_err)
    assert np.all(np.abs(ego).mean(axis=0) > 0.05 * bound)  # not zero


def _residual(x_next: np.ndarray, pred: np.ndarray) -> np.ndarray:
    r = x_next - pred
    r[..., 3] = (r[..., 3] + np.pi) % (2 * np.pi) - np.pi
    return r


@pytest.mark.parametrize("noise", ["paper", "strong"])
def test_oracle_disturbance_bound_covers_random_points_of_the_box(noise: str) -> None:
    """|x̃⁺ - f(x̃, u)| <= bound at random states, commands, disturbances and errors."""
    env = SafeTubeEnv(noise=noise)
    bound = env.oracle_disturbance_bound()
    assert bound.shape == (4,) and np.all(np.isfinite(bound)) and np.all(bound > 0)
    nz = env.oracle_noise()
    cfg = env.config
    b = np.asarray(nz.perception)
    rng = np.random.default_rng(1)
    n = 200_000
    v = np.where(rng.uniform(size=n) < 0.3, rng.uniform(0, 1.0, n), rng.uniform(0, cfg.v_max, n))
    x = np.stack(
        [rng.uniform(-50, 50, n), rng.uniform(-50, 50, n), v, rng.uniform(-np.pi, np.pi, n)], -1
    )
    u = np.stack(
        [
            rng.uniform(cfg.action.a_min, cfg.action.a_max, n),
            rng.uniform(-cfg.action.delta_max, cfg.action.delta_max, n),
        ],
        -1,
    )
    q = n // 4  # a quarter on the corners of the actuator box
    u[:q] = np.where(rng.uniform(size=(q, 2)) < 0.5, cfg.action.low, cfg.action.high)
    w = rng.choice([-1.0, 1.0], (n, 2)) * np.asarray(nz.control)
    err = rng.choice([-1.0, 1.0], (n, 4)) * b
    err[n // 2 :] = rng.uniform(-1, 1, (n - n // 2, 4)) * b
    assert nz.perception_rate is not None
    step = rng.uniform(-1, 1, (n, 4)) * nz.perception_rate * b
    err_next = np.clip(err + step, -b, b)
    u_true = np.stack([nz.accel_gain * u[:, 0], nz.steer_gain * u[:, 1]], -1) + w
    x_next = env._plant.step(x, u_true, cfg.dt)
    r = _residual(x_next + err_next, env.model.step(x + err, u, cfg.dt))
    assert np.all(np.isfinite(r))
    assert np.all(np.abs(r) <= bound), (np.abs(r).max(axis=0), bound)
    assert np.all(np.abs(r).max(axis=0) > 0.8 * bound)  # and it is not loose on random points


@pytest.mark.parametrize("noise", ["paper", "strong"])
def test_oracle_disturbance_bound_covers_every_env_residual(noise: str) -> None:
    """Monte Carlo on rollouts: every residual of perceived states is inside ±oracle bound."""
    env = gym.make("SafeTube-v0", scenario="overtake", noise=noise)
    base = env.unwrapped
    bound = base.oracle_disturbance_bound()  # type: ignore[attr-defined]
    model, scale, dt = base.model, base.action_scale, base.dt  # type: ignore[attr-defined]
    rng = np.random.default_rng(2)
    res = []
    for ep in range(4):
        _, info = env.reset(seed=ep)
        v_goal = 0.0
        for k in range(400):
            x = info["perception"].ego.copy()
            if ep % 2 == 0:  # random commands: slow, many stops and restarts
                act = rng.uniform(-1, 1, 2)
            else:  # speed cycles 0 -> up to 28 m/s -> full stop, lane keeping with jitter
                if k % 120 == 0:
                    v_goal = float(rng.uniform(10.0, 28.0)) if v_goal == 0.0 else 0.0
                a = np.clip(v_goal - x[2], -6.0, 3.0) if v_goal > 0 else -6.0
                act = scale.to_normalized([a, 0.0]) + rng.uniform(-0.2, 0.2, 2)
            act = np.clip(act, -1, 1).astype(np.float32)
            _, _, term, trunc, info = env.step(act)
            res.append(_residual(info["perception"].ego, model.step(x, scale.to_physical(act), dt)))
            assert info["true_state"][2] <= base.config.v_max  # type: ignore[attr-defined]
            if term or trunc:
                break
    r = np.abs(np.array(res))
    assert len(r) > 1000
    assert np.all(r <= bound), (r.max(axis=0), bound)
    # not loose where the rollouts excite it (lateral position along the x-aligned road, speed)
    assert r[:, :2].max() > 0.3 * bound[0] and r[:, 2].max() > 0.3 * bound[2]


def test_no_noise_preset_is_exact() -> None:
    env = gym.make("SafeTube-v0", scenario="curve", noise="none")
    env.reset(seed=0)
    for _ in range(20):
        _, _, _, _, info = env.step(np.array([0.2, 0.1], np.float32))
        np.testing.assert_array_equal(info["perception"].ego, info["true_state"])


@pytest.mark.parametrize("seed", range(4))
@pytest.mark.parametrize("noise", ["none", "paper"])
def test_intersection_forces_a_conflict(seed: int, noise: str) -> None:
    env = gym.make("SafeTube-v0", scenario="intersection", noise=noise)
    _, info = env.reset(seed=seed)
    scale = env.unwrapped.action_scale  # type: ignore[attr-defined]
    min_gap = np.inf
    for _ in range(240):
        v = info["perception"].ego[2]
        u = np.array([np.clip(25.0 - v, -6.0, 3.0), 0.0])
        _, _, term, trunc, info = env.step(scale.to_normalized(u).astype(np.float32))
        min_gap = min(min_gap, info["min_gap"])
        if term or trunc:
            break
    assert min_gap < 1.0


@pytest.mark.parametrize("seed", range(3))
def test_overtake_lane_keeper_without_braking_hits_the_lead(seed: int) -> None:
    env = gym.make("SafeTube-v0", scenario="overtake", noise="paper")
    obs, _ = env.reset(seed=seed)
    for _ in range(400):
        obs, _, term, trunc, info = env.step(lane_keeper(obs))
        if term or trunc:
            break
    assert info["collision"] and info["cost"] == 1.0 and term


def test_lane_keeper_follows_the_curve_until_the_lead() -> None:
    env = gym.make("SafeTube-v0", scenario="curve", noise="paper")
    obs, info = env.reset(seed=0)
    for _ in range(400):
        obs, _, term, trunc, info = env.step(lane_keeper(obs, throttle=0.0))
        assert not info["offroad"]
        if term or trunc:
            break
    assert info["perception"].ego[3] > 0.5  # it turned left with the road


def test_reward_components_and_info_fields() -> None:
    env = gym.make("SafeTube-v0", scenario="overtake")
    env.reset(seed=0)
    _, r, _, _, info = env.step(np.zeros(2, np.float32))
    assert set(info["rewards"]) == {"progress", "lane", "comfort", "collision", "offroad"}
    assert r == pytest.approx(sum(info["rewards"].values()))
    for key in ("perception", "true_state", "collision", "min_gap", "cost"):
        assert key in info
    assert info["min_gap"] > 0


@pytest.mark.parametrize("scenario", ["overtake", "intersection", "curve"])
def test_rgb_frame_is_not_blank(scenario: str) -> None:
    env = gym.make("SafeTube-v0", scenario=scenario, render_mode="rgb_array")
    env.reset(seed=0)
    for _ in range(10):
        env.step(np.array([0.5, 0.0], np.float32))
    frame = env.render()
    assert isinstance(frame, np.ndarray)
    assert frame.shape == (450, 900, 3) and frame.dtype == np.uint8
    colors = {tuple(c) for c in frame.reshape(-1, 3)[::7]}
    assert len(colors) >= 4  # road grey, lane markings, ego colours, cars
    assert np.all(frame == 255, axis=-1).sum() > 200  # lane markings drawn by highway-env
    # the true ego (blue) and another car (red) are drawn
    blue = np.all(frame == (40, 90, 230), axis=-1).sum()
    red = np.all(frame == (220, 40, 40), axis=-1).sum()
    assert blue > 50 and (red > 50 or scenario == "intersection")
    env.close()


def test_action_scale_zero_is_zero_and_piecewise_linear() -> None:
    env = SafeTubeEnv()
    sc = env.action_scale
    np.testing.assert_array_equal(sc.to_physical([0.0, 0.0]), [0.0, 0.0])
    np.testing.assert_allclose(sc.to_physical([1.0, -1.0]), [3.0, -0.5])
    np.testing.assert_allclose(sc.to_physical([-1.0, 1.0]), [-6.0, 0.5])
    a = np.random.default_rng(0).uniform(-1, 1, (100, 2))
    np.testing.assert_allclose(sc.to_normalized(sc.to_physical(a)), a, atol=1e-12)


@pytest.mark.parametrize("bad", [[np.nan, 0.0], [0.0, np.inf], [-np.inf, 1.0]])
def test_non_finite_action_raises(bad: list[float]) -> None:
    env = gym.make("SafeTube-v0")
    env.reset(seed=0)
    with pytest.raises(ValueError, match="finite"):
        env.step(np.array(bad, np.float32))


def test_unknown_names_and_bad_config_raise() -> None:
    with pytest.raises(ValueError, match="overtake"):
        gym.make("SafeTube-v0", scenario="roundabout")
    with pytest.raises(ValueError, match="paper"):
        gym.make("SafeTube-v0", noise="loud")
    with pytest.raises(ValueError, match="dt"):
        EnvConfig(dt=0.0)
    with pytest.raises(ValueError, match="dt"):
        EnvConfig(dt=-0.1)
    with pytest.raises(ValueError, match="non-negative"):
        NoiseConfig(perception=(-0.1, 0.0, 0.0, 0.0))
    with pytest.raises(ValueError, match="rgb_array"):
        SafeTubeEnv(render_mode="video")


# ----------------------------------------------------------------- fast paths vs references
@pytest.mark.parametrize("scenario", SCENARIOS)
def test_compiled_traffic_reproduces_highway_env(scenario: str) -> None:
    """The compiled IDM kernel moves the cars like highway-env's own vehicle objects."""
    from safe_tube_env.dynamics import KinematicBicycle
    from safe_tube_env.envs.scenarios import build_scenario
    from safe_tube_env.envs.traffic import Traffic

    model = KinematicBicycle(2.7)
    for seed in range(4):
        spec = build_scenario(scenario, np.random.default_rng(seed))
        fast = Traffic(spec, np.random.default_rng(0), backend="compiled")
        ref = Traffic(spec, np.random.default_rng(0), backend="highway-env")
        assert (fast.backend, ref.backend) == ("compiled", "highway-env")
        rng = np.random.default_rng(seed)
        x = np.array(spec.ego_start, dtype=float)
        for k in range(400):  # the ego drives by, so the drivers react to it as well
            x = model.step(x, [rng.uniform(-2.0, 3.0), rng.uniform(-0.05, 0.05)], 0.05)
            for t in (fast, ref):
                t.set_ego(x)
                t.step(0.05, decide=k % 2 == 0)
            np.testing.assert_allclose(fast.states(), ref.states(), rtol=0, atol=1e-9)
            for i in range(len(spec.cars)):
                assert fast.lane_of(i) == ref.lane_of(i)
        moved = np.abs(fast.states() - Traffic(spec, np.random.default_rng(0)).states()).max()
        assert moved > 1.0 or all(c.kind == "parked" for c in spec.cars)


def test_compiled_traffic_refuses_lane_changes_and_auto_falls_back() -> None:
    from safe_tube_env.envs.scenarios import ScenarioSpec, TrafficCar, build_scenario
    from safe_tube_env.envs.traffic import Traffic

    base = build_scenario("overtake", np.random.default_rng(0))
    cars = (TrafficCar("main", 0, 40.0, 10.0, lane_change=True),)
    spec = ScenarioSpec(base.name, base.roads, base.ego_start, 25.0, cars, 10.0)
    with pytest.raises(ValueError, match="MOBIL"):
        Traffic(spec, np.random.default_rng(0), backend="compiled")
    assert Traffic(spec, np.random.default_rng(0)).backend == "highway-env"
    with pytest.raises(ValueError, match="backend"):
        Traffic(spec, np.random.default_rng(0), backend="sumo")


@pytest.mark.parametrize("scenario", SCENARIOS)
def test_env_with_compiled_traffic_equals_env_with_highway_env_traffic(scenario: str) -> None:
    """Whole episodes agree between the two traffic backends (same seed, same actions)."""
    runs = []
    for backend in ("compiled", "highway-env"):
        env = SafeTubeEnv(scenario=scenario, noise="paper")
        env._traffic_backend = backend
        obs, info = env.reset(seed=3)
        rng = np.random.default_rng(0)
        hist = [obs]
        for _ in range(150):
            obs, r, term, trunc, info = env.step(rng.uniform(-0.5, 1.0, 2).astype(np.float32))
            hist.append(np.concatenate([obs, [r, info["min_gap"]], info["true_state"]]))
            if term or trunc:
                break
        runs.append(np.concatenate([np.ravel(h) for h in hist]))
    assert runs[0].shape == runs[1].shape
    np.testing.assert_allclose(runs[0], runs[1], rtol=1e-6, atol=1e-6)


def test_contact_kernel_matches_the_numpy_geometry() -> None:
    """Gaps, overlap, off-road and Frenet terms of the compiled kernel vs the numpy helpers."""
    from safe_tube_env.envs.kernels import ego_contacts, reference_arrays
    from safe_tube_env.envs.scenarios import build_scenario
    from safe_tube_env.geometry.shapes import polygon_distance, rectangle_corners

    rng = np.random.default_rng(0)
    n_hit = n_off = 0
    for scenario in ("curve", "random", "overtake"):
        for seed in range(5):
            road = build_scenario(scenario, np.random.default_rng(seed)).ego_road
            ref = road.reference
            arrays = reference_arrays(ref)
            for _ in range(40):
                s = rng.uniform(-20.0, ref.length + 20.0)
                xr, yr, th, _ = ref.evaluate(s)
                d = rng.uniform(road.d_min - 3.0, road.d_max + 3.0)
                x = np.array(
                    [
                        xr - d * np.sin(th),
                        yr + d * np.cos(th),
                        rng.uniform(0, 20),
                        th + rng.normal(0, 0.3),
                    ]
                )
                xp = x + rng.uniform(-0.2, 0.2, 4)
                m = int(rng.integers(0, 5))
                cars = np.column_stack(
                    [
                        x[:2] + rng.normal(0, 6.0, (m, 2)),
                        rng.uniform(0, 9, m),
                        rng.uniform(-np.pi, np.pi, m),
                    ]
                )
                sizes = np.column_stack([rng.uniform(3, 6, m), rng.uniform(1.5, 2.5, m)])
                out = ego_contacts(x, xp, 5.0, 2.0, cars, sizes, *arrays, road.d_min, road.d_max)
                ego = rectangle_corners(x[:2], x[3], 5.0, 2.0)
                if m:
                    gaps = polygon_distance(
                        ego, rectangle_corners(cars[:, :2], cars[:, 3], sizes[:, 0], sizes[:, 1])
                    )
                    assert out[0] == float(np.any(gaps <= 0.0))
                    assert out[1] == pytest.approx(gaps.min(), abs=1e-9)
                    n_hit += int(out[0])
                else:
                    assert out[0] == 0.0 and out[1] == np.inf
                assert out[2] == float(not road.is_on_road(ego))
                n_off += int(out[2])
                (s_t, s_p), (d_t, d_p) = ref.to_frenet(np.stack([x[:2], xp[:2]]))
                _, _, th_ref, kap = ref.evaluate(np.array([s_t, s_p, s_p + 20.0]))
                np.testing.assert_allclose(
                    out[3:], [s_t, d_t, th_ref[0], d_p, th_ref[1], kap[1], kap[2]], atol=1e-9
                )
    assert n_hit > 10 and n_off > 10  # both branches were exercised


@pytest.mark.parametrize("backend", ["compiled", "highway-env"])
def test_idm_car_braking_behind_a_parked_car_stops_and_never_reverses(backend: str) -> None:
    """An IDM car closing on a parked car brakes to a stop; its speed never goes below 0.

    The situation of the soak run's seed 98: an IDM car at 9.5 m/s, 10 m behind a parked car.
    highway-env's own speed floor (``Vehicle.MIN_SPEED`` = -40 m/s) let it overshoot into reverse
    (-1.3 m/s) and back into the ego stopped behind it. Truth: a car that stops stays put, so its
    position never decreases along the lane.
    """
    from safe_tube_env.envs.scenarios import ScenarioSpec, TrafficCar, build_scenario
    from safe_tube_env.envs.traffic import Traffic

    base = build_scenario("overtake", np.random.default_rng(0))
    cars = (
        TrafficCar("main", 0, 18.3, 9.5, kind="idm", target_speed=9.5),
        TrafficCar("main", 0, 33.4, 0.0, kind="parked", target_speed=0.0),
    )
    spec = ScenarioSpec(base.name, base.roads, base.ego_start, 10.0, cars, 10.0)
    traffic = Traffic(spec, np.random.default_rng(0), backend=backend)
    assert traffic.backend == backend
    traffic.set_ego(np.array([-100.0, 0.0, 0.0, 0.0]))  # far behind: only the parked car matters
    x_prev = traffic.states()[0, 0]
    speeds = []
    for k in range(200):
        traffic.step(0.05, decide=k % 2 == 0)
        x, _, v, _ = traffic.states()[0]
        speeds.append(v)
        assert v >= 0.0
        assert x >= x_prev - 1e-12
        x_prev = x
    assert min(speeds) == 0.0  # it did brake to a standstill (the case the floor is for)
    assert traffic.states()[0, 0] + 2.5 < 33.4 - 2.5  # and stopped short of the parked car


def test_random_scenario_spawns_no_car_inside_the_egos_stopping_distance() -> None:
    """Every car spawned ahead in the ego's lane leaves room to stop (simulated braking).

    The ego (bicycle model) keeps its start speed for ``SPAWN_REACTION`` s, then brakes at
    ``SPAWN_BRAKE``; its front bumper must stop at least ``SPAWN_MARGIN`` m behind the rear of
    a car parked where the car spawned. The old generator put cars 12 m ahead of an ego at up
    to 12 m/s (stopping distance up to 24 m).
    """
    from safe_tube_env.dynamics import KinematicBicycle
    from safe_tube_env.envs.scenarios import (
        SPAWN_BRAKE,
        SPAWN_MARGIN,
        SPAWN_REACTION,
        build_scenario,
        spawn_clearance,
    )

    model = KinematicBicycle(2.7)
    dt = 0.01
    checked = 0
    for seed in range(400):
        spec = build_scenario("random", np.random.default_rng(seed))
        if len(spec.roads) > 1:
            continue  # the crossing family: its extra cars are in the other lane
        v0 = spec.ego_start[2]
        x = np.array([0.0, 0.0, v0, 0.0])
        t = 0.0
        while x[2] > 0.0:
            a = 0.0 if t < SPAWN_REACTION else -SPAWN_BRAKE
            x = model.step(x, np.array([a, 0.0]), dt)
            t += dt
        front = x[0] + 2.5
        for car in spec.cars:
            if car.road == "main" and car.lane == 0:
                checked += 1
                assert car.s - 2.5 - front >= SPAWN_MARGIN - 0.05, (seed, v0, car.s)
    assert checked > 100
    with pytest.raises(ValueError, match="v0"):
        spawn_clearance(-1.0)


@pytest.mark.parametrize("backend", ["compiled", "highway-env"])
def test_idm_driver_sees_a_car_standing_past_the_join_of_two_segments(backend: str) -> None:
    """An IDM car at 11.5 m/s on a curve, 18 m behind the ego, which stands 6 m past the join of
    the curve and the straight after it (validation seed 2000033 in miniature). highway-env's
    own ``IDMVehicle`` (the reference, stepped here too) sees the ego only once it crosses the
    join and runs into it; ours looks ahead along the road and stops behind it. Both of our
    backends agree."""
    from highway_env.vehicle.behavior import IDMVehicle

    from safe_tube_env.envs.scenarios import RoadSpec, ScenarioSpec, TrafficCar
    from safe_tube_env.envs.traffic import Traffic
    from safe_tube_env.road.reference_line import ReferenceLine, Road, Segment

    radius = 90.0
    ref = ReferenceLine([Segment(40.0), Segment(60.0, 1.0 / radius), Segment(150.0)])
    road = Road(ref, lane_offsets=(0.0, 4.0), lane_width=4.0, speed_limit=25.0, shoulder=1.0)
    x, y, th, _ = ref.evaluate(100.0 + 6.0)  # the join of the curve and the straight: s = 100
    ego = np.array([float(x), float(y), 0.0, float(th)])
    car = TrafficCar("main", 0, 106.0 - 18.0, 11.5, target_speed=11.5)
    spec = ScenarioSpec("join", (RoadSpec("main", road),), tuple(ego), 10.0, (car,), 10.0)

    def closest(traffic: Traffic, blind: bool) -> float:
        if blind:  # highway-env's own driver in place of ours, same state
            old = traffic.cars[0].vehicle
            assert old is not None
            veh = IDMVehicle(
                traffic.road, old.position, heading=old.heading, speed=old.speed,
                target_speed=11.5,
            )  # fmt: skip
            traffic.road.vehicles[traffic.road.vehicles.index(old)] = veh
            traffic.cars[0] = type(traffic.cars[0])(traffic.cars[0].spec, veh, traffic.cars[0].line)
        gap = np.inf
        for k in range(160):  # 8 s
            traffic.set_ego(ego)
            traffic.step(0.05, decide=k % 2 == 0)
            gap = min(gap, float(np.hypot(*(traffic.states()[0, :2] - ego[:2]))))
        return gap

    ours = Traffic(spec, np.random.default_rng(0), backend=backend)
    assert closest(ours, blind=False) > 5.0 + 1.0  # stops behind (centre distance > length)
    if backend == "highway-env":
        blind = Traffic(spec, np.random.default_rng(0), backend="highway-env")
        assert closest(blind, blind=True) < 5.0  # highway-env's own driver runs into it
    else:  # the compiled kernel moves the car like our highway-env driver
        runs = [
            Traffic(spec, np.random.default_rng(0), backend=b) for b in ("compiled", "highway-env")
        ]
        for k in range(160):
            for t in runs:
                t.set_ego(ego)
                t.step(0.05, decide=k % 2 == 0)
            np.testing.assert_allclose(runs[0].states(), runs[1].states(), rtol=0, atol=1e-9)
