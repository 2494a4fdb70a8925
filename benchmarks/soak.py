"""Soak run: many shielded steps over random scenarios, no exception, flat memory.

``TubeMPCShield`` (tube, GP-learned W) around ``SafeTube-Random-v0`` (noise ``paper``) is driven
by a random policy: a uniform action in ``[-1, 1]²``, held for a random 1–20 steps (so the car
really accelerates, brakes and swerves instead of jittering around zero). Episodes are reset with
seeds ``seed, seed + 1, ...``. Every ``--sample-every`` steps the script runs ``gc.collect()`` and
samples the process RSS (``/proc/self/statm``) and, with ``--tracemalloc``, the Python heap
traced by :mod:`tracemalloc`; it reports the slope of a least-squares line through the samples
after the warm-up (the first ``--warmup`` steps: JIT loading, solver and cache set-up). Any
exception from the shield or the env is recorded (type, message, step, episode seed) and the run
continues with the next episode; the run passes with 0 exceptions and an RSS slope below
``--max-slope`` MB per 10^5 steps.

Usage::

    python benchmarks/soak.py                       # 10^5 steps (~10 min on 2 cores)
    python benchmarks/soak.py --steps 5000 --out runs/soak.md
"""

from __future__ import annotations

import argparse
import gc
import json
import os
import platform
import sys
import time
import traceback
from collections import Counter
from pathlib import Path
from typing import Any

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import gymnasium as gym
import numpy as np
from numpy.typing import NDArray

import safe_tube_env  # noqa: F401  (registers the envs)
from safe_tube_env.evaluation import code_fingerprint
from safe_tube_env.shield import BACKUP_MODES
from safe_tube_env.wrappers import ShieldConfig, TubeMPCShield

_PAGE = os.sysconf("SC_PAGE_SIZE") if hasattr(os, "sysconf") else 4096


def rss_mb() -> float:
    """Resident set size of this process, MB (Linux ``/proc``; ``ru_maxrss`` elsewhere)."""
    try:
        with open("/proc/self/statm") as fh:
            return int(fh.read().split()[1]) * _PAGE / 2**20
    except OSError:  # pragma: no cover - non-Linux fallback (peak, not current)
        import resource

        peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
        return peak / (2**20 if sys.platform == "darwin" else 2**10)


def slope_per_1e5(steps: NDArray[np.float64], values: NDArray[np.float64]) -> float:
    """Least-squares slope of ``values`` against ``steps``, per 10^5 steps (NaN if < 2 points)."""
    if len(steps) < 2:
        return float("nan")
    return float(np.polyfit(steps, values, 1)[0] * 1e5)


def run(
    n_steps: int,
    sample_every: int,
    seed: int,
    noise: str,
    use_tracemalloc: bool,
    progress: bool = True,
    accelerating_backups: str = ShieldConfig().accelerating_backups,
) -> dict[str, Any]:
    """Run the soak loop and return its record (samples, counts, timings, exceptions).

    ``accelerating_backups`` is :attr:`ShieldConfig.accelerating_backups` (one of
    :data:`~safe_tube_env.shield.BACKUP_MODES`).
    """
    import tracemalloc

    from tqdm import tqdm

    if use_tracemalloc:
        tracemalloc.start()
    env = TubeMPCShield(
        gym.make("SafeTube-Random-v0", noise=noise),
        config=ShieldConfig(accelerating_backups=accelerating_backups),
    )
    rng = np.random.default_rng(seed)
    solve_times = np.full(n_steps, np.nan)
    statuses: Counter[str] = Counter()
    counts = Counter[str]()
    exceptions: list[dict[str, Any]] = []
    samples: list[dict[str, float]] = []
    events: list[dict[str, Any]] = []

    def sample(step: int) -> None:
        gc.collect()
        row = {"step": float(step), "rss_mb": rss_mb(), "wall_s": time.perf_counter() - t0}
        if use_tracemalloc:
            row["traced_mb"] = tracemalloc.get_traced_memory()[0] / 2**20
        samples.append(row)

    episode_seed = seed
    need_reset = True
    action = np.zeros(2, dtype=np.float32)
    hold = 0
    t0 = time.perf_counter()
    sample(0)
    bar = tqdm(total=n_steps, desc="soak", unit="step", mininterval=1.0, disable=not progress)
    step = 0
    while step < n_steps:
        try:
            if need_reset:
                env.reset(seed=episode_seed)
                counts["episodes"] += 1
                need_reset = False
            if hold <= 0:
                action = rng.uniform(-1.0, 1.0, 2).astype(np.float32)
                hold = int(rng.integers(1, 21))
            hold -= 1
            _, _, term, trunc, info = env.step(action)
        except Exception as exc:  # recorded and reported: the soak must show 0 of these
            exceptions.append(
                {
                    "step": step,
                    "episode_seed": episode_seed,
                    "type": type(exc).__name__,
                    "message": str(exc)[:500],
                    "traceback": traceback.format_exc(limit=8)[-2000:],
                }
            )
            episode_seed += 1
            need_reset = True
            step += 1
            bar.update(1)
            continue
        sh = info["shield"]
        statuses[sh["status"]] += 1
        counts["interventions"] += int(sh["intervened"])
        counts["invalid_actions"] += int(sh["invalid_action"])
        counts["collisions"] += int(info["collision"])
        counts["offroads"] += int(info["offroad"])
        if (info["collision"] or info["offroad"]) and len(events) < 100:
            events.append(
                {
                    "step": step,
                    "episode_seed": episode_seed,
                    "kind": "collision" if info["collision"] else "offroad",
                    "time": float(info["time"]),
                    "status": sh["status"],
                    "reason": sh["reason"],
                }
            )
        solve_times[step] = sh["solve_time_s"]
        step += 1
        bar.update(1)
        if term or trunc:
            episode_seed += 1
            need_reset = True
        if step % sample_every == 0:
            sample(step)
            bar.set_postfix(rss=f"{samples[-1]['rss_mb']:.0f}MB", exc=len(exceptions))
    bar.close()
    wall = time.perf_counter() - t0
    if samples[-1]["step"] != n_steps:
        sample(n_steps)
    env.close()
    if use_tracemalloc:
        tracemalloc.stop()
    st = solve_times[np.isfinite(solve_times)]
    return {
        "steps": n_steps,
        "seed": seed,
        "noise": noise,
        "accelerating_backups": accelerating_backups,
        "wall_s": wall,
        "steps_per_s": n_steps / wall,
        "statuses": dict(statuses),
        "counts": dict(counts),
        "exceptions": exceptions,
        "events": events,
        "samples": samples,
        "solve_ms": {
            "median": 1e3 * float(np.median(st)) if st.size else float("nan"),
            "p99": 1e3 * float(np.percentile(st, 99)) if st.size else float("nan"),
            "max": 1e3 * float(np.max(st)) if st.size else float("nan"),
        },
    }


def analyse(rec: dict[str, Any], warmup: int, max_slope: float) -> dict[str, Any]:
    """Memory slopes after the warm-up and the pass/fail verdict."""
    s = rec["samples"]
    steps = np.array([r["step"] for r in s])
    rss = np.array([r["rss_mb"] for r in s])
    post = steps >= warmup
    out: dict[str, Any] = {
        "warmup_steps": warmup,
        "max_slope_mb_per_1e5": max_slope,
        "rss_start_mb": float(rss[0]),
        "rss_after_warmup_mb": float(rss[post][0]) if post.any() else float("nan"),
        "rss_end_mb": float(rss[-1]),
        "rss_max_mb": float(rss.max()),
        "rss_slope_mb_per_1e5": slope_per_1e5(steps[post], rss[post]),
        "rss_slope_all_mb_per_1e5": slope_per_1e5(steps, rss),
    }
    half = steps >= steps[-1] / 2
    out["rss_slope_second_half_mb_per_1e5"] = slope_per_1e5(steps[half], rss[half])
    if "traced_mb" in s[0]:
        tr = np.array([r["traced_mb"] for r in s])
        out["traced_slope_mb_per_1e5"] = slope_per_1e5(steps[post], tr[post])
        out["traced_end_mb"] = float(tr[-1])
    slope = out["rss_slope_mb_per_1e5"]
    out["memory_flat"] = bool(np.isfinite(slope) and slope <= max_slope)
    out["no_exception"] = not rec["exceptions"]
    out["passed"] = out["memory_flat"] and out["no_exception"]
    return out


def markdown(rec: dict[str, Any], ana: dict[str, Any], meta: dict[str, Any]) -> str:
    """The results page."""
    n = rec["steps"]
    st = rec["statuses"]
    c = rec["counts"]
    ok_steps = sum(st.values())
    lines = [
        "# Soak run: TubeMPCShield on SafeTube-Random-v0",
        "",
        "Produced by `benchmarks/soak.py` (one run, numbers as measured).",
        "",
        f"- {n:,} shielded steps (tube shield, GP-learned W, noise `{rec['noise']}`, "
        f"accelerating backups `{rec.get('accelerating_backups', 'never')}`), random "
        "actions (uniform in [-1, 1]², each held 1–20 steps), "
        f"{c.get('episodes', 0)} episodes with seeds {rec['seed']}–"
        f"{rec['seed'] + c.get('episodes', 1) - 1}.",
        f"- Wall {rec['wall_s'] / 60:.1f} min ({rec['steps_per_s']:.0f} steps/s) on "
        f"{meta['cpus']} CPUs shared with other jobs (load average {meta['load_start']:.1f} at "
        f"start, {meta['load_end']:.1f} at end); tracemalloc "
        f"{'on' if meta['tracemalloc'] else 'off'}; package sources `{meta['code']}` "
        "(SHA-256 of `safe_tube_env/**/*.py`, 12 digits).",
        f"- **Verdict: {'PASS' if ana['passed'] else 'FAIL'}** — exceptions: "
        f"{len(rec['exceptions'])}; RSS slope after the {ana['warmup_steps']:,}-step warm-up: "
        f"{ana['rss_slope_mb_per_1e5']:+.2f} MB per 10^5 steps (threshold "
        f"{ana['max_slope_mb_per_1e5']:.1f}).",
        *(
            []
            if meta["code"] == meta["code_at_end"]
            else [
                f"- **WARNING**: the package sources changed during the run (now "
                f"`{meta['code_at_end']}`); the loaded modules are those of the start."
            ]
        ),
        "",
        f"## Memory (RSS after `gc.collect()`, sampled every {meta['sample_every']:,} steps)",
        "",
        "| quantity | value |",
        "|---|---:|",
        f"| RSS at start | {ana['rss_start_mb']:.1f} MB |",
        f"| RSS after warm-up | {ana['rss_after_warmup_mb']:.1f} MB |",
        f"| RSS at end | {ana['rss_end_mb']:.1f} MB |",
        f"| RSS max | {ana['rss_max_mb']:.1f} MB |",
        f"| slope after warm-up | {ana['rss_slope_mb_per_1e5']:+.2f} MB / 10^5 steps |",
        f"| slope, second half | {ana['rss_slope_second_half_mb_per_1e5']:+.2f} MB / 10^5 steps |",
        f"| slope, all samples | {ana['rss_slope_all_mb_per_1e5']:+.2f} MB / 10^5 steps |",
    ]
    if "traced_slope_mb_per_1e5" in ana:
        lines += [
            f"| tracemalloc heap at end | {ana['traced_end_mb']:.1f} MB |",
            f"| tracemalloc slope after warm-up | {ana['traced_slope_mb_per_1e5']:+.2f} MB / "
            "10^5 steps |",
        ]
    lines += [
        "",
        "| step | RSS (MB) | wall (s) |",
        "|---:|---:|---:|",
        *[
            f"| {int(r['step']):,} | {r['rss_mb']:.1f} | {r['wall_s']:.0f} |"
            for r in rec["samples"]
        ],
        "",
        "## Shield statuses and events",
        "",
        "| quantity | count | share of steps |",
        "|---|---:|---:|",
        *[
            f"| status `{k}` | {st.get(k, 0):,} | {100 * st.get(k, 0) / max(ok_steps, 1):.1f} % |"
            for k in ("ok", "fallback", "infeasible")
        ],
        f"| interventions | {c.get('interventions', 0):,} | "
        f"{100 * c.get('interventions', 0) / max(ok_steps, 1):.1f} % |",
        f"| invalid actions | {c.get('invalid_actions', 0):,} | – |",
        f"| collisions (true state) | {c.get('collisions', 0):,} | – |",
        f"| off-road (true state) | {c.get('offroads', 0):,} | – |",
        f"| exceptions | {len(rec['exceptions'])} | – |",
        "",
        f"Shield step time: median {rec['solve_ms']['median']:.2f} ms, p99 "
        f"{rec['solve_ms']['p99']:.2f} ms, max {rec['solve_ms']['max']:.1f} ms.",
    ]
    if rec["events"]:
        lines += [
            "",
            "## Collisions and off-road excursions with the shield on",
            "",
            "| step | episode seed | kind | t in episode (s) | shield status | reason |",
            "|---:|---:|---|---:|---|---|",
            *[
                f"| {e['step']:,} | {e['episode_seed']} | {e['kind']} | {e['time']:.2f} | "
                f"{e['status']} | {e['reason']} |"
                for e in rec["events"]
            ],
        ]
    if rec["exceptions"]:
        lines += ["", "## Exceptions", ""]
        for e in rec["exceptions"][:20]:
            lines.append(
                f"- step {e['step']}, episode seed {e['episode_seed']}: `{e['type']}`: "
                f"{e['message']}"
            )
    return "\n".join(lines) + "\n"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--steps", type=int, default=100_000)
    ap.add_argument("--sample-every", type=int, default=5_000)
    ap.add_argument("--warmup", type=int, default=None, help="default: 2 samples (10^4 steps)")
    ap.add_argument("--max-slope", type=float, default=5.0, help="MB per 10^5 steps")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--noise", default="paper")
    ap.add_argument("--tracemalloc", action="store_true", help="also trace the Python heap")
    ap.add_argument("--out", type=Path, default=Path("benchmarks/results/soak.md"))
    ap.add_argument("--no-progress", action="store_true")
    ap.add_argument(
        "--accelerating-backups",
        choices=BACKUP_MODES,
        default=ShieldConfig().accelerating_backups,
        help="ShieldConfig.accelerating_backups (default: the shield's default, %(default)s)",
    )
    args = ap.parse_args()
    if args.steps < 1 or args.sample_every < 1:
        ap.error("--steps and --sample-every must be positive")
    warmup = args.warmup if args.warmup is not None else min(2 * args.sample_every, args.steps // 2)
    load_start = os.getloadavg()[0]
    code = code_fingerprint()
    rec = run(
        args.steps,
        args.sample_every,
        args.seed,
        args.noise,
        args.tracemalloc,
        progress=not args.no_progress,
        accelerating_backups=args.accelerating_backups,
    )
    ana = analyse(rec, warmup, args.max_slope)
    meta = {
        "cpus": os.cpu_count(),
        "platform": platform.platform(),
        "load_start": load_start,
        "load_end": os.getloadavg()[0],
        "tracemalloc": args.tracemalloc,
        "sample_every": args.sample_every,
        "code": code,
        "code_at_end": code_fingerprint.__wrapped__(),  # the files now (uncached)
    }
    md = markdown(rec, ana, meta)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(md)
    args.out.with_suffix(".json").write_text(
        json.dumps({"meta": meta, "analysis": ana, **rec}, indent=1)
    )
    print(md)
    sys.exit(0 if ana["passed"] else 1)


if __name__ == "__main__":
    main()
