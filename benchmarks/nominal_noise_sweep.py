"""Where does the nominal MPC start to collide? Intersection, noise scaled beyond the presets.

Runs the full-stack nominal and tube MPC agents on the intersection scenario with the paper noise
scaled by 1, 4, 8 and 12 (perception bounds, control disturbance; the model mismatch stays), on
the same held-out seeds, in parallel, and prints collisions with their 95 % Wilson interval and
the worst true gap. Writes ``benchmarks/results/nominal_noise_sweep.md``.

Usage::

    python benchmarks/nominal_noise_sweep.py [--episodes 30] [--workers 2]
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import os
import time
from pathlib import Path
from typing import Any

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np

from safe_tube_env.provenance import with_provenance

FACTORS = (1.0, 4.0, 8.0, 12.0)


def _episode(job: tuple[float, str, int]) -> dict[str, Any]:
    import gymnasium as gym

    import safe_tube_env  # noqa: F401
    from safe_tube_env.agents import NominalMPCAgent, TubeMPCAgent
    from safe_tube_env.envs.config import NOISE_PRESETS

    factor, controller, seed = job
    env = gym.make(
        "SafeTube-v0", scenario="intersection", noise=NOISE_PRESETS["paper"].scaled(factor)
    )
    agent = TubeMPCAgent(env) if controller == "tube" else NominalMPCAgent(env)
    obs, info = env.reset(seed=seed)
    collision, gap = False, float("inf")
    for _ in range(300):
        action, _ = agent.predict(obs)
        obs, _, term, trunc, info = env.step(action)
        collision |= bool(info["collision"])
        gap = min(gap, float(info["min_gap"]))
        if term or trunc:
            break
    return {
        "factor": factor,
        "controller": controller,
        "seed": seed,
        "collision": collision,
        "min_gap": gap,
    }


def main() -> None:
    from tqdm import tqdm

    from safe_tube_env.evaluation import wilson_interval

    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--episodes", type=int, default=30)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--out", type=Path, default=Path("benchmarks/results/nominal_noise_sweep.md"))
    args = ap.parse_args()
    jobs = [
        (f, c, 1000 + i) for f in FACTORS for c in ("nominal", "tube") for i in range(args.episodes)
    ]
    t0 = time.perf_counter()
    with mp.get_context("spawn").Pool(args.workers) as pool:
        recs = list(tqdm(pool.imap_unordered(_episode, jobs), total=len(jobs), unit="ep"))
    lines = [
        "# Intersection: nominal vs tube MPC with the paper noise scaled",
        "",
        f"{args.episodes} episodes per cell (seeds 1000..{999 + args.episodes}), up to 300 steps; "
        f"perception bounds and control disturbance scaled, model mismatch unchanged; "
        f"{time.perf_counter() - t0:.0f} s wall, {args.workers} workers.",
        "",
        "| noise scale | controller | collisions [95% Wilson] | worst true gap m "
        "| mean min gap m |",
        "|---:|---|---|---:|---:|",
    ]
    for f in FACTORS:
        for c in ("nominal", "tube"):
            g = [r for r in recs if r["factor"] == f and r["controller"] == c]
            k = sum(r["collision"] for r in g)
            lo, hi = wilson_interval(k, len(g))
            gaps = [r["min_gap"] for r in g]
            lines.append(
                f"| {f:g}x | {c} | {k}/{len(g)} [{lo:.3f}, {hi:.3f}] | "
                f"{min(gaps):.2f} | {np.mean(gaps):.2f} |"
            )
    text = "\n".join(lines) + "\n"
    args.out.write_text(with_provenance(text))
    print(text)


if __name__ == "__main__":
    main()
