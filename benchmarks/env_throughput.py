"""Raw environment throughput: SafeTube scenarios vs highway-env's ``highway-fast-v0``, one run.

Prints steps/s of every SafeTube scenario and of ``highway-fast-v0`` (random actions, no rendering),
and the ratio SafeTube / highway-fast (goal: >= 40x). Results go to
``benchmarks/results/env_throughput.md``.

Usage: ``python benchmarks/env_throughput.py [--seconds 5]``
"""

from __future__ import annotations

import argparse
import os
import time
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import gymnasium as gym  # noqa: E402
import numpy as np  # noqa: E402

import safe_tube_env  # noqa: E402, F401

RESULTS = Path(__file__).resolve().parent / "results"


def steps_per_second(env: gym.Env, seconds: float, seed: int = 0) -> float:
    """Steps/s of ``env`` under uniformly random actions, resetting at episode ends."""
    env.action_space.seed(seed)
    env.reset(seed=seed)
    n = 0
    t0 = time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        _, _, term, trunc, _ = env.step(env.action_space.sample())
        n += 1
        if term or trunc:
            env.reset()
    return n / (time.perf_counter() - t0)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=5.0, help="wall time per env, s")
    args = parser.parse_args()

    import highway_env  # noqa: F401  (registers highway-fast-v0)

    rows = []
    hw = steps_per_second(gym.make("highway-fast-v0"), args.seconds)
    for scenario in ("overtake", "intersection", "curve", "random"):
        env = gym.make("SafeTube-v0", scenario=scenario, noise="paper").unwrapped
        sps = steps_per_second(env, args.seconds)
        rows.append((scenario, sps, sps / hw))
    lines = [
        "| env | steps/s | ratio vs highway-fast-v0 |",
        "|---|---:|---:|",
        f"| highway-fast-v0 | {hw:.1f} | 1.0 |",
        *(f"| SafeTube {s} | {v:.0f} | {r:.1f}x |" for s, v, r in rows),
    ]
    text = "\n".join(lines)
    print(text)
    print(f"min ratio: {min(r for _, _, r in rows):.1f}x (goal >= 40x)")
    RESULTS.mkdir(exist_ok=True)
    (RESULTS / "env_throughput.md").write_text(
        "# Environment throughput (random actions, no rendering, one run)\n\n" + text + "\n"
    )


if __name__ == "__main__":
    main()
