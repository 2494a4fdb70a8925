"""Tube MPC at a stronger noise preset with the paper's and with the matching sensor model.

``TubeMPCAgent`` (GP-learned W) assumes a perception error bound, ``ShieldConfig.sensor_accuracy``
(default: the paper's ``(0.2 m, 0.2 m, 0.2 m/s, 0.1 rad)``). The stronger presets of
``SafeTube-v0`` scale the true perception error beyond it (``"extreme"``: 4x, a heading error of up
to 0.4 rad, a slowly varying bias), so ``nominal_vs_tube.py --noise extreme`` runs the shield with
a sensor model that under-states the error it meets. This script runs, on the same seeds, the tube
MPC with the default sensor model and with ``sensor_accuracy`` equal to the preset's perception
bound, and reports per scenario the collisions and off-road episodes (95 % Wilson intervals),
the minimum gap and the mean speed. Episodes are appended to the resumable
``<out>/episodes.jsonl`` as they finish; ``--backend dask|ray`` (and ``--address``) run them on
a cluster (``docs/distributed.md``), with the same records.

Usage::

    python benchmarks/sensor_model.py [--noise extreme] [--episodes 50] [--workers 2] \
        [--backend process]
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path
from typing import Any

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np

from safe_tube_env.evaluation import SCENARIOS, code_fingerprint, provenance, wilson_interval
from safe_tube_env.executors import add_backend_arguments, backend_from_args, run_sweep

SENSOR_MODELS = ("paper", "matched")


def _key(r: dict[str, Any]) -> tuple[str, str, int, str, int]:
    """What makes two episodes the same: scenario, noise, seed, sensor model, step budget."""
    return (r["scenario"], r["noise"], int(r["seed"]), r["sensor"], int(r["max_steps"]))


def run(job: dict[str, Any]) -> dict[str, Any]:
    """One tube-MPC episode; ``job``: scenario, noise, seed, sensor ("paper" or "matched")."""
    import gymnasium as gym

    import safe_tube_env  # noqa: F401  (registers the envs)
    from safe_tube_env.agents import TubeMPCAgent
    from safe_tube_env.envs.config import NOISE_PRESETS
    from safe_tube_env.wrappers import ShieldConfig

    if job["sensor"] not in SENSOR_MODELS:
        raise ValueError(f"sensor must be one of {SENSOR_MODELS}, got {job['sensor']!r}")
    env = gym.make("SafeTube-v0", scenario=job["scenario"], noise=job["noise"])
    obs, _ = env.reset(seed=job["seed"])
    if job["sensor"] == "paper":
        cfg = ShieldConfig()
    else:
        cfg = ShieldConfig(sensor_accuracy=NOISE_PRESETS[job["noise"]].perception)
    agent = TubeMPCAgent(env, cfg)
    t0 = time.perf_counter()
    collision = offroad = False
    min_gap = float("inf")
    speeds: list[float] = []
    offroad_time: float | None = None
    for _ in range(int(job["max_steps"])):
        action, _ = agent.predict(obs)
        obs, _, term, trunc, info = env.step(action)
        speeds.append(float(info["true_state"][2]))
        min_gap = min(min_gap, float(info["min_gap"]))
        collision |= bool(info["collision"])
        if info["offroad"] and not offroad:
            offroad, offroad_time = True, float(info["time"])
        if term or trunc:
            break
    env.close()
    return {
        **job,
        "steps": len(speeds),
        "collision": collision,
        "offroad": offroad,
        "offroad_time": offroad_time,
        "min_gap": min_gap,
        "mean_speed": float(np.mean(speeds)) if speeds else 0.0,
        "wall_s": time.perf_counter() - t0,
        "code": code_fingerprint(),
    }


def table(records: list[dict[str, Any]], noise: str) -> list[str]:
    """Markdown rows: scenario x sensor model."""
    lines = [
        f"| scenario | sensor model (noise `{noise}`) | episodes | collisions [95 % CI] | "
        "off-road [95 % CI] | min gap, worst (m) | mean speed (m/s) |",
        "|---|---|---:|---:|---:|---:|---:|",
    ]
    for scen in SCENARIOS:
        for sensor in SENSOR_MODELS:
            rs = [r for r in records if r["scenario"] == scen and r["sensor"] == sensor]
            if not rs:
                continue
            n = len(rs)
            nc = sum(r["collision"] for r in rs)
            no = sum(r["offroad"] for r in rs)
            cl, ch = wilson_interval(nc, n)
            ol, oh = wilson_interval(no, n)
            lines.append(
                f"| {scen} | {sensor} | {n} | {nc} [{cl:.3f}, {ch:.3f}] | {no} [{ol:.3f}, "
                f"{oh:.3f}] | {min(r['min_gap'] for r in rs):.2f} | "
                f"{np.mean([r['mean_speed'] for r in rs]):.2f} |"
            )
    return lines


def main(argv: list[str] | None = None) -> None:
    """Run the sweep (resuming from ``<out>/episodes.jsonl``) and write the report."""
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--noise", default="extreme", choices=("paper", "strong", "extreme"))
    ap.add_argument("--episodes", type=int, default=50, help="seeds per scenario")
    ap.add_argument("--first-seed", type=int, default=1000, help="nominal_vs_tube.py's first")
    ap.add_argument("--max-steps", type=int, default=300)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--out", type=Path, default=Path("benchmarks/results/sensor_model"))
    add_backend_arguments(ap)
    args = ap.parse_args(argv)
    if args.episodes < 1 or args.workers < 1:
        ap.error("--episodes and --workers must be >= 1")
    backend = backend_from_args(args)

    jobs = [
        {
            "scenario": scen,
            "noise": args.noise,
            "seed": args.first_seed + i,
            "sensor": sensor,
            "max_steps": args.max_steps,
        }
        for scen in SCENARIOS
        for i in range(args.episodes)
        for sensor in SENSOR_MODELS
    ]
    t0 = time.perf_counter()
    args.out.mkdir(parents=True, exist_ok=True)
    wanted = {_key(j) for j in jobs}
    records = run_sweep(run, jobs, args.out / "episodes.jsonl", _key, backend, code_fingerprint())
    records = sorted((r for r in records if _key(r) in wanted), key=_key)
    wall = time.perf_counter() - t0
    codes = sorted({r["code"] for r in records})
    lines = [
        f"# Tube MPC at noise `{args.noise}`: the paper's sensor model against the matching one",
        "",
        "Produced by `benchmarks/sensor_model.py` (one run, numbers as measured). `paper`: "
        "`ShieldConfig()` (sensor accuracy 0.2 m, 0.2 m, 0.2 m/s, 0.1 rad); `matched`: "
        f"`sensor_accuracy` = the `{args.noise}` preset's perception bound. Seeds "
        f"{args.first_seed}-{args.first_seed + args.episodes - 1} per scenario (those of "
        f"`nominal_vs_tube.py`), at most {args.max_steps} steps; wall {wall / 60:.1f} min on "
        f"{args.workers} workers ({backend.backend} backend); package sources "
        f"{', '.join(f'`{c}`' for c in codes)}; {provenance()}.",
        "",
        *table(records, args.noise),
        "",
    ]
    off = [r for r in records if r["offroad"]]
    if off:
        lines.append("Off-road episodes (scenario, sensor model, seed, time of leaving, s):")
        lines += [
            f"- {r['scenario']} / {r['sensor']} / {r['seed']}: {r['offroad_time']:.1f}" for r in off
        ]
        lines.append("")
    text = "\n".join(lines)
    print(text)
    (args.out / "results.md").write_text(text)
    (args.out / "episodes.json").write_text(json.dumps(records, indent=1))


if __name__ == "__main__":
    main()
