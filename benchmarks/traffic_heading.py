"""How far the env's traffic heads away from its lane: the evidence for ``LANE_HEADING_ERROR``.

The shield's short-term prediction bounds a lane-matched car's heading by its lane's heading
plus/minus ``lane_heading_error`` (``safe_tube_env.shield.LANE_HEADING_ERROR``),
a traffic-model assumption like ``LANE_YAW_RATE``. This script measures the true quantity: for
every car (standing ones too) at every step, ``|wrap(theta - theta_lane(s))|`` with ``s``
the arc length of its true position on the lane the perception matches it to (the env's
``Traffic.lane_of``). The ego drives uniformly random actions (the traffic reacts to it). Episodes:
``SafeTube-Random-v0`` and each paper scenario, seeds from 5000. Results go to
``benchmarks/results/traffic_heading.md`` and ``.json``.

Usage: ``python benchmarks/traffic_heading.py [--random-episodes 150] [--scenario-episodes 20]``
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time
from pathlib import Path
from typing import Any

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import gymnasium as gym
import numpy as np
from tqdm import tqdm

import safe_tube_env  # noqa: F401  (registers the envs)
from safe_tube_env.evaluation import code_fingerprint
from safe_tube_env.shield import LANE_HEADING_ERROR

RESULTS = Path(__file__).resolve().parent / "results"


def relative_headings(env_id: str, episodes: int, seed0: int) -> tuple[np.ndarray, dict[str, Any]]:
    """Relative headings (rad) of every car at every step, and where the largest was.

    Returns
    -------
    rel : ndarray, shape (n_samples,)
        ``|wrap(theta - theta_lane(s))|``, rad.
    worst : dict
        Episode seed, step, car index, speed and lateral offset of the largest sample.
    """
    env = gym.make(env_id)
    out: list[float] = []
    worst: dict[str, Any] = {"rel": -1.0}
    for ep in tqdm(range(episodes), desc=env_id, leave=False):
        seed = seed0 + ep
        env.reset(seed=seed)
        base: Any = env.unwrapped
        rng = np.random.default_rng(seed)
        done, k = False, 0
        while not done:
            act = rng.uniform(-1.0, 1.0, 2).astype(np.float32)
            _, _, term, trunc, _ = env.step(act)
            done, k = term or trunc, k + 1
            traffic = base.true_traffic
            states = traffic.states()
            for i in range(len(states)):
                lane = traffic.lane_of(i)
                s, d = lane.to_frenet(states[i, :2])
                theta_lane = float(lane.evaluate(float(s))[2])
                rel = abs((float(states[i, 3]) - theta_lane + np.pi) % (2.0 * np.pi) - np.pi)
                out.append(rel)
                if rel > worst["rel"]:
                    worst = {
                        "rel": rel,
                        "seed": seed,
                        "step": k,
                        "car": i,
                        "speed": float(states[i, 2]),
                        "offset": float(d),
                    }
    env.close()
    return np.asarray(out), worst


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--random-episodes", type=int, default=150)
    parser.add_argument("--scenario-episodes", type=int, default=20)
    parser.add_argument("--seed", type=int, default=5000, help="first episode seed")
    args = parser.parse_args()
    t0 = time.perf_counter()
    runs = [("SafeTube-Random-v0", args.random_episodes)] + [
        (f"SafeTube-{name}-v0", args.scenario_episodes)
        for name in ("Overtake", "Intersection", "Curve")
    ]
    rows = []
    every = []
    for env_id, n in runs:
        rel, worst = relative_headings(env_id, n, args.seed)
        every.append(rel)
        rows.append(
            {
                "env": env_id,
                "episodes": n,
                "samples": int(rel.size),
                "q50": float(np.quantile(rel, 0.5)),
                "q99": float(np.quantile(rel, 0.99)),
                "q999": float(np.quantile(rel, 0.999)),
                "max": float(rel.max()),
                "worst": worst,
            }
        )
    allrel = np.concatenate(every)
    total = {
        "samples": int(allrel.size),
        "q999": float(np.quantile(allrel, 0.999)),
        "max": float(allrel.max()),
    }
    meta = {
        "code": code_fingerprint(),
        "wall_s": time.perf_counter() - t0,
        "platform": platform.platform(),
        "lane_heading_error": LANE_HEADING_ERROR,
    }
    RESULTS.mkdir(exist_ok=True)
    (RESULTS / "traffic_heading.json").write_text(
        json.dumps({"meta": meta, "rows": rows, "total": total}, indent=2)
    )
    lines = [
        "# Traffic heading relative to its lane",
        "",
        "Produced by `benchmarks/traffic_heading.py` (one run, numbers as measured). Every car",
        "(standing ones too) at every 0.05 s step, `|wrap(theta - theta_lane(s))|` at its true",
        "state, on the lane the perception matches it to; the ego drives uniformly random actions.",
        f"Package sources `{meta['code']}`, {meta['wall_s']:.0f} s wall.",
        "",
        "| env | episodes | samples | median rad | 99 % rad | 99.9 % rad | max rad |",
        "|---|---:|---:|---:|---:|---:|---:|",
    ]
    for r in rows:
        lines.append(
            f"| {r['env']} | {r['episodes']} | {r['samples']:,} | {r['q50']:.4f} | "
            f"{r['q99']:.4f} | {r['q999']:.4f} | {r['max']:.4f} |"
        )
    lines += [
        f"| all | | {total['samples']:,} | | | {total['q999']:.4f} | **{total['max']:.4f}** |",
        "",
        f"`LANE_HEADING_ERROR` = {LANE_HEADING_ERROR} rad: "
        f"{LANE_HEADING_ERROR / total['max']:.2f} x the largest sample.",
        "",
        "Largest sample per env (seed, step, car, speed m/s, lateral offset m):",
        "",
    ]
    for r in rows:
        w = r["worst"]
        lines.append(
            f"- {r['env']}: {w['rel']:.4f} rad, seed {w['seed']}, step {w['step']}, car "
            f"{w['car']}, {w['speed']:.2f} m/s, offset {w['offset']:+.3f} m"
        )
    text = "\n".join(lines) + "\n"
    (RESULTS / "traffic_heading.md").write_text(text)
    print(text)


if __name__ == "__main__":
    main()
