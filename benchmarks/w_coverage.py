"""Does W cover what the loop meets? The shield's default GP against the input-conditioned,
closed-loop-calibrated one, on the same seeds in one run.

Every (scenario, controller, seed) episode is run twice, at paper noise: with the default
:data:`~safe_tube_env.shield.config.SHIELD_GP` (a state-only GP, ``[v, theta]`` inputs, online
split-conformal width at 0.9975 per output, ``c = 3`` sigmas until the window of scores is long
enough), and with :func:`calibrated_gp`: the GP conditioned on the input as well
(``input_features=(0, 1)``, ``W`` the hull over the inputs the step may apply,
``ShieldConfig.w_input_memory``) with the closed-loop calibration width of
``benchmarks/data/w_calibration.json`` (``calibration_prior``, written by
``benchmarks/w_calibration.py`` from seeds 990000+) until the online quantile is defined, and
the coverage-controlled width above it (``calibration_step``: a miss widens that output's box
at once). Controllers: the full stack's tube MPC (``tube``) and the paper's
pipeline alone (``paper-tube``). Records go to ``--out`` (JSON lines, one per episode; a rerun
resumes); the Markdown table (W coverage mean and worst episode, steps outside W, mean speed and
its ratio to the default on the same seeds, time to pass the target, collisions and off-road)
is printed and written next to it.

Usage::

    PYTHONPATH=. python benchmarks/w_coverage.py --seeds 8
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import time
from pathlib import Path
from typing import Any

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np

from safe_tube_env.evaluation import code_fingerprint, provenance, run_episode
from safe_tube_env.learning import GPConfig
from safe_tube_env.shield.config import SHIELD_GP

SCENARIOS = ("overtake", "intersection", "curve")
CONTROLLERS = ("tube", "paper-tube")
SEED0 = 883000
CALIBRATION_FILE = Path(__file__).parent / "data" / "w_calibration.json"


CALIBRATION_STEP = 2.0
"""``GPConfig.calibration_step`` of the option, sigmas (chosen on calibration seeds 990000+)."""


def calibrated_gp(path: Path = CALIBRATION_FILE) -> GPConfig:
    """The shield GP conditioned on the input, with the closed-loop calibration width of
    ``path`` (its quantiles per output, at its level) until the online quantile is defined,
    and the coverage-controlled width (step :data:`CALIBRATION_STEP`) above it."""
    data = json.loads(path.read_text())
    if abs(float(data["level"]) - SHIELD_GP.calibration_level) > 1e-12:
        raise ValueError(f"{path}: level {data['level']} != {SHIELD_GP.calibration_level}")
    return dataclasses.replace(
        SHIELD_GP,
        input_features=tuple(data["input_features"]),
        calibration_prior=tuple(float(q) for q in data["quantiles"]),
        calibration_step=CALIBRATION_STEP,
    )


def _fmt_pct(vals: list[float]) -> str:
    return f"{100 * np.mean(vals):.2f} % ({100 * min(vals):.2f} %)" if vals else "-"


def table(records: list[dict[str, Any]], seeds: list[int]) -> str:
    """The Markdown table: one row per scenario x controller x GP."""
    lines = [
        "| scenario | controller | W | W coverage, mean (worst) | steps outside W | "
        "mean speed | speed ratio | time to pass the target | collisions | off-road |",
        "|---|---|---|---|---:|---:|---:|---|---:|---:|",
    ]
    by = {(r["scenario"], r["controller"], r["way"], r["seed"]): r for r in records}
    for scen in SCENARIOS:
        for ctrl in CONTROLLERS:
            base = [by.get((scen, ctrl, "default", s)) for s in seeds]
            for way in ("default", "input-calibrated"):
                g = [by.get((scen, ctrl, way, s)) for s in seeds]
                if any(r is None for r in g):
                    continue
                rs = [r for r in g if r is not None]
                cov = [r["coverage"] for r in rs if r["coverage"] is not None]
                speed = float(np.mean([r["mean_speed"] for r in rs]))
                ratio = "-"
                if all(b is not None for b in base):
                    b_speed = float(np.mean([b["mean_speed"] for b in base if b is not None]))
                    ratio = f"{speed / b_speed:.3f}x"
                passes = [r["pass_time"] for r in rs if r["pass_time"] is not None]
                if scen == "overtake" or passes:
                    pt = (
                        f"{min(passes):.1f}-{max(passes):.1f} s ({len(passes)}/{len(rs)})"
                        if passes
                        else f"- (0/{len(rs)})"
                    )
                else:
                    pt = "-"
                lines.append(
                    f"| {scen} | {ctrl} | {way} | {_fmt_pct(cov)} | "
                    f"{sum(r['w_outside_steps'] for r in rs)} | {speed:.2f} m/s | {ratio} | {pt} | "
                    f"{sum(r['collision'] for r in rs)} | {sum(r['offroad'] for r in rs)} |"
                )
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seeds", type=int, default=8, help="seeds per scenario (from 883000)")
    ap.add_argument("--scenarios", nargs="+", default=list(SCENARIOS), choices=SCENARIOS)
    ap.add_argument("--controllers", nargs="+", default=list(CONTROLLERS), choices=CONTROLLERS)
    ap.add_argument("--calibration", type=Path, default=CALIBRATION_FILE)
    ap.add_argument("--out", type=Path, default=Path("runs/w_coverage/episodes.jsonl"))
    args = ap.parse_args(argv)
    seeds = [SEED0 + i for i in range(args.seeds)]
    ways: dict[str, GPConfig | None] = {
        "default": None,
        "input-calibrated": calibrated_gp(args.calibration),
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    code = code_fingerprint()
    done: dict[tuple[str, str, str, int], dict[str, Any]] = {}
    if args.out.exists():
        for line in args.out.read_text().splitlines():
            r = json.loads(line)
            if r.get("code") == code:
                done[(r["scenario"], r["controller"], r["way"], r["seed"])] = r
    t0 = time.perf_counter()
    with args.out.open("a") as fh:
        for scen in args.scenarios:
            for ctrl in args.controllers:
                for seed in seeds:
                    for way, gp in ways.items():
                        key = (scen, ctrl, way, seed)
                        if key in done:
                            continue
                        job: dict[str, Any] = {
                            "scenario": scen,
                            "noise": "paper",
                            "controller": ctrl,
                            "seed": seed,
                        }
                        if gp is not None:
                            job["gp"] = gp
                        rec = run_episode(job)
                        rec["way"] = way
                        rec.pop("step_ms", None)
                        done[key] = rec
                        fh.write(json.dumps(rec) + "\n")
                        fh.flush()
                        print(
                            f"{scen} {ctrl} {seed} {way}: coverage {rec['coverage']:.4f}, "
                            f"{rec['w_outside_steps']} outside, {rec['mean_speed']:.2f} m/s, "
                            f"collision {rec['collision']}, off-road {rec['offroad']}",
                            flush=True,
                        )
    cal = json.loads(args.calibration.read_text())
    header = (
        f"# W coverage: default GP vs input-conditioned, closed-loop calibrated GP\n\n"
        f"Paper noise, seeds {seeds[0]}..{seeds[-1]} per scenario, each episode both ways; "
        f"calibration step {CALIBRATION_STEP} sigmas, "
        f"calibration prior {tuple(cal['quantiles'])} sigmas (level {cal['level']}, seeds "
        f"{cal['seeds'][0]}..{cal['seeds'][1]}); {time.perf_counter() - t0:.0f} s wall; "
        f"{provenance()}.\n\n"
    )
    text = header + table(list(done.values()), seeds)
    (args.out.parent / "results.md").write_text(text)
    print("\n" + text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
