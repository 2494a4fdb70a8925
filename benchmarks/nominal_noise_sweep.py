"""Where does the nominal MPC start to collide? Intersection, noise scaled beyond the presets.

Runs the full-stack nominal and tube MPC agents on the intersection scenario with the paper noise
scaled by 1, 4, 8 and 12 (perception bounds, control disturbance; the model mismatch stays), on
the same held-out seeds, in parallel, and prints collisions with their 95 % Wilson interval and
the worst true gap. Writes ``benchmarks/results/nominal_noise_sweep.md``; the episodes go to the
resumable ``nominal_noise_sweep.jsonl`` beside it as they finish. ``--backend dask|ray`` (and
``--address``) run the episodes on a cluster (``docs/distributed.md``), with the same records.

Usage::

    python benchmarks/nominal_noise_sweep.py [--episodes 30] [--workers 2] [--backend process]
"""

from __future__ import annotations

import argparse
import os
import time
from pathlib import Path
from typing import Any

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np

from safe_tube_env.provenance import with_provenance

FACTORS = (1.0, 4.0, 8.0, 12.0)


def _key(r: dict[str, Any]) -> tuple[float, str, int, int]:
    """What makes two episodes the same: noise factor, controller, seed, step budget."""
    return (float(r["factor"]), str(r["controller"]), int(r["seed"]), int(r["max_steps"]))


def episode(job: dict[str, Any]) -> dict[str, Any]:
    """One intersection episode; ``job``: factor, controller, seed, max_steps."""
    import gymnasium as gym

    import safe_tube_env  # noqa: F401
    from safe_tube_env.agents import NominalMPCAgent, TubeMPCAgent
    from safe_tube_env.envs.config import NOISE_PRESETS
    from safe_tube_env.evaluation import code_fingerprint

    factor, controller, seed = float(job["factor"]), str(job["controller"]), int(job["seed"])
    env = gym.make(
        "SafeTube-v0", scenario="intersection", noise=NOISE_PRESETS["paper"].scaled(factor)
    )
    agent = TubeMPCAgent(env) if controller == "tube" else NominalMPCAgent(env)
    obs, info = env.reset(seed=seed)
    collision, gap = False, float("inf")
    for _ in range(int(job["max_steps"])):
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
        "max_steps": int(job["max_steps"]),
        "collision": collision,
        "min_gap": gap,
        "code": code_fingerprint(),
    }


def main(argv: list[str] | None = None) -> None:
    """Run the sweep (resuming from the JSONL file) and write the Markdown table."""
    from safe_tube_env.evaluation import code_fingerprint, provenance, wilson_interval
    from safe_tube_env.executors import add_backend_arguments, backend_from_args, run_sweep

    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--episodes", type=int, default=30)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--max-steps", type=int, default=300)
    ap.add_argument("--out", type=Path, default=Path("benchmarks/results/nominal_noise_sweep.md"))
    add_backend_arguments(ap)
    args = ap.parse_args(argv)
    backend = backend_from_args(args)
    jobs = [
        {"factor": f, "controller": c, "seed": 1000 + i, "max_steps": args.max_steps}
        for f in FACTORS
        for c in ("nominal", "tube")
        for i in range(args.episodes)
    ]
    t0 = time.perf_counter()
    wanted = {_key(j) for j in jobs}
    recs = run_sweep(
        episode, jobs, args.out.with_suffix(".jsonl"), _key, backend, code_fingerprint()
    )
    recs = [r for r in recs if _key(r) in wanted]
    lines = [
        "# Intersection: nominal vs tube MPC with the paper noise scaled",
        "",
        f"{args.episodes} episodes per cell (seeds 1000..{999 + args.episodes}), up to "
        f"{args.max_steps} steps; perception bounds and control disturbance scaled, model "
        f"mismatch unchanged; {time.perf_counter() - t0:.0f} s wall, {args.workers} workers "
        f"({backend.backend} backend); {provenance()}.",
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
