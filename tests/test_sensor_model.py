"""The tube MPC at extreme noise stays on the road when its sensor model matches the noise.

In ``benchmarks/nominal_vs_tube.py --noise extreme`` the tube MPC (``ShieldConfig()``, the
paper's sensor accuracy: 0.1 rad of heading error) left the road in these five episodes: the
extreme preset's perceived heading is off by up to 0.4 rad, the shield turns the perceived heading
to the road's, and the true car drifts off (README, *Nominal vs tube MPC*;
``benchmarks/sensor_model.py``). With ``sensor_accuracy`` set to the preset's perception bound
the same episodes stay on the road, checked on the env's true state until 1.5 s past the time the
paper's sensor model left it.
"""

from __future__ import annotations

import gymnasium as gym
import pytest

import safe_tube_env  # noqa: F401  (registers the envs)
from safe_tube_env.agents import TubeMPCAgent
from safe_tube_env.envs.config import NOISE_PRESETS
from safe_tube_env.wrappers import ShieldConfig

# (scenario, seed, time the paper's sensor model left the road in s, on 1e33fe22ae74)
OFFROAD = [
    ("curve", 1005, 1.5),
    ("curve", 1008, 2.4),
    ("curve", 1039, 2.0),
    ("curve", 1040, 14.4),
    ("intersection", 1048, 4.3),
]


@pytest.mark.parametrize(
    ("scenario", "seed", "t_left"), OFFROAD, ids=[f"{s}-{n}" for s, n, _ in OFFROAD]
)
def test_matched_sensor_model_keeps_the_tube_mpc_on_the_road(
    scenario: str, seed: int, t_left: float
) -> None:
    env = gym.make("SafeTube-v0", scenario=scenario, noise="extreme")
    try:
        obs, _ = env.reset(seed=seed)
        cfg = ShieldConfig(sensor_accuracy=NOISE_PRESETS["extreme"].perception)
        agent = TubeMPCAgent(env, cfg)
        t = 0.0
        while t < t_left + 1.5:
            action, _ = agent.predict(obs)
            obs, _, term, trunc, info = env.step(action)
            t = float(info["time"])
            assert not info["offroad"], f"off the road at {t:.2f} s"
            assert not info["collision"], f"collision at {t:.2f} s"
            if term or trunc:
                break
    finally:
        env.close()
