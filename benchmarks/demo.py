"""Quickstart demo: drive a simple scripted controller through each scenario and save a picture.

The controller tracks the reference speed with a P law and keeps the lane with a P law on heading
error and lateral offset; it brakes when a perceived car is close ahead in its lane. It is a
stand-in until the full-stack agents land; it is not safe. One PNG per scenario is written to
``benchmarks/results/demo_<scenario>.png``.
"""

from __future__ import annotations

import os
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import gymnasium as gym
import numpy as np

import safe_tube_env  # noqa: F401

RESULTS = Path(__file__).resolve().parent / "results"


def scripted_action(obs: np.ndarray, env: gym.Env) -> np.ndarray:
    """Speed tracking + lane keeping + naive braking on the observation (normalized action)."""
    v, v_ref = 20.0 * obs[0], 20.0 * obs[1]
    a = np.clip(0.8 * (v_ref - v), -6.0, 3.0)
    for i in range(5):
        base = 9 + 7 * i
        present, fwd, left = obs[base], 50.0 * obs[base + 1], 50.0 * obs[base + 2]
        if present and 0.0 < fwd < 8.0 + 1.5 * v and abs(left) < 2.5:
            a = -6.0
    steer = np.clip(-1.2 * obs[2] - 0.25 * 4.0 * obs[4], -1.0, 1.0) * 0.5
    scale = env.unwrapped.action_scale  # type: ignore[attr-defined]
    return scale.to_normalized(np.array([a, steer])).astype(np.float32)


def main() -> None:
    import PIL.Image

    RESULTS.mkdir(exist_ok=True)
    print(f"{'scenario':<14}{'steps':>6}{'collision':>11}{'min gap [m]':>13}{'mean v [m/s]':>14}")
    for scenario in ("overtake", "intersection", "curve"):
        env = gym.make("SafeTube-v0", scenario=scenario, noise="paper", render_mode="rgb_array")
        obs, info = env.reset(seed=0)
        speeds, gaps, n, frame = [], [], 0, None
        collided = False
        for n in range(1, 400):
            obs, _, term, trunc, info = env.step(scripted_action(obs, env))
            speeds.append(info["true_state"][2])
            gaps.append(info["min_gap"])
            collided |= info["collision"]
            if n == 80:
                frame = env.render()
            if term or trunc:
                break
        if frame is None:
            frame = env.render()
        assert isinstance(frame, np.ndarray)
        PIL.Image.fromarray(frame).save(RESULTS / f"demo_{scenario}.png")
        print(f"{scenario:<14}{n:>6}{collided!s:>11}{min(gaps):>13.2f}{np.mean(speeds):>14.2f}")
        env.close()
    print(f"pictures written to {RESULTS}/demo_*.png")


if __name__ == "__main__":
    main()
