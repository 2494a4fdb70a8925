"""SafeTube-v0: API conformance, determinism, noise bounds, scenario conflicts, rendering, errors."""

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
    o3, s3 = _rollout(6)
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
        tr = env.unwrapped._traffic.states()  # type: ignore[attr-defined]
        for ob in info["perception"].obstacles:
            obstacle_errs.append(np.min(np.abs(tr - ob.state).max(axis=1)))
        if term or trunc:
            break
    errs = np.abs(np.array(errs))
    assert np.all(errs <= bound + 1e-12)
    assert np.all(errs.max(axis=0) > 0.5 * bound)  # it is really noisy, on every component
    assert max(obstacle_errs) <= 0.2 + 1e-12 and max(obstacle_errs) > 0.0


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
