"""Nominal MPC vs tube MPC (GP-learned W, oracle W) on the paper's scenarios (the benchmark core).

Every (scenario, noise preset, controller, seed) episode is run with the full stack (prediction,
Frenet plan, IRIS, GP, MPC) and appended to ``<out>/episodes.jsonl`` as soon as it finishes, so a
rerun resumes where it stopped. Episodes run in parallel processes with a progress bar. At the end
the script prints a Markdown table per scenario x noise x controller (collision rate with its 95 %
Wilson interval, gaps, speed, fallback steps, tube containment, W coverage, loop time) and writes
it to ``<out>/results.md``; with ``--figures`` it also draws, in the paper's style, a trajectory
plot per scenario (perceived ego purple, true ego blue, target red, IRIS regions green), the
perceived and actual distance to the target in the intersection with the 3.5 m safe distance, the
velocity profiles, and (``--gif``) one animated episode per scenario with the shield's overlays.

Usage::

    python benchmarks/nominal_vs_tube.py --episodes 3 --workers 2 --out benchmarks/results/nvt
    safe-tube bench nominal-vs-tube --episodes 3 --workers 2
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np

if TYPE_CHECKING:
    from safe_tube_env.executors import BackendConfig

from safe_tube_env.evaluation_episode import CONTROLLERS, DEFAULT_MAX_STEPS, run_episode
from safe_tube_env.evaluation_oracles import (  # noqa: F401  (re-exported)
    PlannerOracle,
    oracle_heading_frame_table,
)
from safe_tube_env.provenance import code_fingerprint, provenance

SCENARIOS = ("overtake", "intersection", "curve")
NOISES = ("paper", "strong", "extreme")


def pooled_step_times(records: list[dict[str, Any]]) -> np.ndarray | None:
    """Every per-step loop time (ms) of the records, pooled; None if a record lacks them.

    Records written before the per-step times were kept (no ``step_ms``) cannot be pooled,
    and a table built from them says so instead of showing a median of per-episode p99s.
    """
    if not records or any("step_ms" not in r for r in records):
        return None
    return np.asarray([t for r in records for t in r["step_ms"]], dtype=float)


def loop_time_cells(records: list[dict[str, Any]]) -> str:
    """Three Markdown cells: median, p99 and max of the records' pooled per-step loop times, ms.

    Parameters
    ----------
    records : list of dict
        Episode records (:func:`run_episode`).

    Returns
    -------
    str
        ``"<median> | <p99> | <max>"`` to two decimals, or ``"- | - | -"`` when the times cannot
        be pooled (:func:`pooled_step_times`) or there are none.
    """
    pooled = pooled_step_times(records)
    if pooled is not None and pooled.size:
        return f"{np.median(pooled):.2f} | {np.percentile(pooled, 99):.2f} | {pooled.max():.2f}"
    return "- | - | -"


def sources_cell(records: list[dict[str, Any]], current: str) -> str:
    """Table cell naming the sources of ``records``; a group older than ``current`` says so."""
    codes = sorted({str(r.get("code", "?")) for r in records})
    names = ", ".join(f"`{c}`" for c in codes)
    return names if codes == [current] else f"{names} (**older than the sources `{current}`**)"


# ----------------------------------------------------------------------------- statistics
def wilson_interval(k: int, n: int, z: float = 1.959964) -> tuple[float, float]:
    """95 % Wilson score interval of a binomial proportion ``k / n`` (``(0, 1)`` for n = 0)."""
    if n == 0:
        return 0.0, 1.0
    p = k / n
    den = 1.0 + z * z / n
    centre = (p + z * z / (2 * n)) / den
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / den
    return max(0.0, centre - half), min(1.0, centre + half)


# ----------------------------------------------------------------------------- running
def _key(r: dict[str, Any]) -> tuple[str, str, str, int, int | None]:
    """What makes two episodes the same: scenario, noise, controller, seed and step budget.

    A record without ``max_steps`` (written before the budget was recorded) matches no job, so
    a rerun with any ``--max-steps`` redoes it instead of reusing an episode of unknown length.
    """
    ms = r.get("max_steps")
    return (
        r["scenario"],
        r["noise"],
        r["controller"],
        int(r["seed"]),
        None if ms is None else int(ms),
    )


def load_records(path: Path) -> list[dict[str, Any]]:
    """Episodes already in the JSONL file (a truncated last line is skipped).

    :func:`safe_tube_env.executors.load_jsonl` on the episodes file.
    """
    from safe_tube_env.executors import load_jsonl

    return load_jsonl(path)


def run_jobs(
    jobs: list[dict[str, Any]],
    path: Path,
    workers: int,
    backend: BackendConfig | None = None,
) -> list[dict[str, Any]]:
    """Run the jobs not yet in ``path`` (in parallel) and append each record as it finishes.

    A job is done when ``path`` holds a record with the same scenario, noise, controller, seed
    and ``max_steps`` (a job without ``max_steps`` means :data:`DEFAULT_MAX_STEPS`), so a rerun
    with another step budget runs its own episodes. Records made by other package sources
    (their ``code`` differs from :func:`code_fingerprint`) do not count as done: they are moved
    to ``<path>.stale`` and their jobs rerun, so the file always describes the current code.
    ``backend`` says where the episodes run (default: ``workers`` local processes); the
    records do not depend on it (:mod:`safe_tube_env.executors`).
    """
    from safe_tube_env.executors import BackendConfig, run_sweep

    jobs = [{"max_steps": DEFAULT_MAX_STEPS, **j} for j in jobs]  # the key needs the budget
    cfg = backend if backend is not None else BackendConfig(workers=max(1, workers))
    # each local worker fingerprints the sources it imported, before running any episode
    return run_sweep(
        run_episode, jobs, path, _key, cfg, code_fingerprint(), initializer=code_fingerprint
    )


# ----------------------------------------------------------------------------- reporting
def summarize(records: list[dict[str, Any]], current: str | None = None) -> str:
    """Markdown tables, one per scenario, one row per noise x controller.

    Besides safety (collisions, off-road, gaps) and tracking, each row has the task metrics:
    the target passed (intersection: the crossing passed) with its 95 % Wilson interval and the
    median time to pass; the clear-road standstill (true speed below
    :data:`~safe_tube_env.liveness.CRAWL_SPEED` while the road ahead is clear,
    :func:`~safe_tube_env.liveness.road_ahead_clear`), mean seconds per episode; the episodes
    with a stall (such a standstill of at least 1 s) and those that end in one. A table of the
    stalls found (:func:`~safe_tube_env.liveness.find_stalls`) follows.

    Loop times are pooled over every step of the row's episodes (median, p99, max of the
    per-step times; ``-`` for records without per-step times). The last column names the
    sources the row was measured with and flags a row older than ``current`` (default: the
    fingerprint of the sources now, :func:`code_fingerprint`).
    """
    from safe_tube_env.liveness import find_stalls

    current = code_fingerprint() if current is None else current
    lines = []
    for scen in SCENARIOS:
        rows = [r for r in records if r["scenario"] == scen]
        if not rows:
            continue
        lines += [
            f"### {scen}",
            "",
            "| noise | controller | episodes | collisions | collision rate [95% Wilson] | "
            "off-road | mean min gap m | min gap m | mean speed m/s | "
            "passed target [95% Wilson] | median time to pass s | clear-road standstill s | "
            "stalled episodes | ended stalled | "
            "fallback+infeasible steps % | tube containment % | W coverage % | "
            "loop median ms | loop p99 ms (pooled) | loop max ms | sources |",
            "|---|---|---:|---:|---|---:|---:|---:|---:|---|---:|---:|---:|---:|---:|---:|---:|"
            "---:|---:|---:|---|",
        ]
        for noise in NOISES:
            for ctrl in CONTROLLERS:
                g = [r for r in rows if r["noise"] == noise and r["controller"] == ctrl]
                if not g:
                    continue
                n = len(g)
                k = sum(r["collision"] for r in g)
                lo, hi = wilson_interval(k, n)
                off = sum(r["offroad"] for r in g)
                gaps = [r["min_gap"] for r in g]
                passes = [r["pass_time"] for r in g if r["pass_time"] is not None]
                steps = sum(r["steps"] for r in g)
                fb = sum(r["fallback_steps"] + r["infeasible_steps"] for r in g)
                cont = [r["containment"] for r in g if r["containment"] is not None]
                cov = [r["coverage"] for r in g if r["coverage"] is not None]
                p_lo, p_hi = wilson_interval(len(passes), n)
                passed = f"{len(passes)}/{n} [{p_lo:.2f}, {p_hi:.2f}]"
                live = [r for r in g if "stall_runs" in r]
                if live:
                    standstill = f"{np.mean([r['clear_standstill_s'] for r in live]):.2f}"
                    stalled = f"{sum(bool(r['stall_runs']) for r in live)}/{len(live)}"
                    ended = f"{sum(bool(r['ended_stalled']) for r in live)}/{len(live)}"
                else:
                    standstill = stalled = ended = "-"
                loop = loop_time_cells(g)
                lines.append(
                    f"| {noise} | {ctrl} | {n} | {k} | {k / n:.3f} [{lo:.3f}, {hi:.3f}] | {off} | "
                    f"{np.mean(gaps):.2f} | {np.min(gaps):.2f} | "
                    f"{np.mean([r['mean_speed'] for r in g]):.2f} | {passed} | "
                    f"{(f'{np.median(passes):.1f}' if passes else '-')} | "
                    f"{standstill} | {stalled} | {ended} | "
                    f"{100 * fb / max(steps, 1):.1f} | "
                    f"{(f'{100 * np.mean(cont):.2f}' if cont else '-')} | "
                    f"{(f'{100 * np.mean(cov):.2f}' if cov else '-')} | "
                    f"{loop} | {sources_cell(g, current)} |"
                )
        lines.append("")
    stalls = find_stalls([r for r in records if "stall_runs" in r])
    lines += [
        "### Stalls (clear-road standstill of at least 1 s)",
        "",
        f"{len(stalls)} found"
        + (" (the first 20, longest first):" if len(stalls) > 20 else ("." if not stalls else ":")),
        "",
    ]
    if stalls:
        lines += [
            "| scenario | noise | controller | seed | from s | to s | until the end |",
            "|---|---|---|---:|---:|---:|---|",
        ]
        for st in sorted(stalls, key=lambda z: -z.duration)[:20]:
            lines.append(
                f"| {st.scenario} | {st.noise} | {st.controller} | {st.seed} | "
                f"{st.t_start:.2f} | {st.t_end:.2f} | {'yes' if st.at_end else 'no'} |"
            )
        lines.append("")
    comp = [r for r in records if r["controller"] not in ("nominal", "planner-oracle")]
    if comp:
        keys = sorted({k for r in comp for k in r["timing_ms"]})
        lines += [
            "### Loop time per component (median over episodes of the per-episode median, ms)",
            "",
        ]
        lines += ["| component | " + " | ".join(keys) + " |", "|---|" + "---:|" * len(keys)]
        for ctrl in CONTROLLERS:
            g = [r for r in records if r["controller"] == ctrl]
            if g:
                vals = [np.median([r["timing_ms"].get(k, np.nan) for r in g]) for k in keys]
                lines.append(f"| {ctrl} | " + " | ".join(f"{v:.3f}" for v in vals) + " |")
        lines.append("")
    return "\n".join(lines)


from safe_tube_env.figures import draw_figures  # noqa: E402  (re-exported)


def closest_call_seeds(records: list[dict[str, Any]]) -> dict[str, int]:
    """Per scenario, the seed of the paper-noise nominal episode with the smallest true gap."""
    out: dict[str, int] = {}
    for scen in SCENARIOS:
        g = [
            r
            for r in records
            if r["scenario"] == scen and r["noise"] == "paper" and r["controller"] == "nominal"
        ]
        if g:
            out[scen] = int(min(g, key=lambda r: r["min_gap"])["seed"])
    return out


def record_gif(scenario: str, path: Path, max_steps: int, every: int = 3, seed: int = 0) -> Path:
    """One tube-MPC episode rendered with the shield overlays, as an animated GIF."""
    import gymnasium as gym
    from PIL import Image

    import safe_tube_env  # noqa: F401
    from safe_tube_env.agents import TubeMPCAgent
    from safe_tube_env.wrappers import draw_certificate

    env = gym.make("SafeTube-v0", scenario=scenario, noise="paper", render_mode="rgb_array")
    agent = TubeMPCAgent(env)
    obs, _ = env.reset(seed=seed)
    frames = []
    for k in range(max_steps):
        action, _ = agent.predict(obs)
        assert agent.last_result is not None
        base: Any = env.unwrapped
        draw_certificate(base.overlay, agent.last_result)
        obs, _, term, trunc, _ = env.step(action)
        if k % every == 0:
            frame: Any = env.render()
            frames.append(Image.fromarray(frame))
        if term or trunc:
            break
    env.close()
    frames[0].save(path, save_all=True, append_images=frames[1:], duration=50 * every, loop=0)
    return path


def main(argv: list[str] | None = None, prog: str | None = None) -> int:
    """Command-line entry (also used by ``safe-tube bench nominal-vs-tube``, ``prog`` its name)."""
    ap = argparse.ArgumentParser(prog=prog, description=__doc__.split("\n")[0])
    ap.add_argument(
        "--episodes", type=int, default=3, help="seeds per scenario x noise x controller"
    )
    ap.add_argument("--workers", type=int, default=max(1, (os.cpu_count() or 2)))
    ap.add_argument("--out", type=Path, default=Path("benchmarks/results/nominal_vs_tube"))
    ap.add_argument("--scenarios", nargs="+", default=list(SCENARIOS), choices=SCENARIOS)
    ap.add_argument("--noise", nargs="+", default=["paper"], choices=NOISES)
    ap.add_argument("--controllers", nargs="+", default=list(CONTROLLERS), choices=CONTROLLERS)
    ap.add_argument(
        "--max-steps", type=int, default=DEFAULT_MAX_STEPS, help="steps per episode (0.05 s each)"
    )
    ap.add_argument(
        "--seed-offset", type=int, default=1000, help="first seed (held out from tests)"
    )
    ap.add_argument("--figures", action=argparse.BooleanOptionalAction, default=True)
    ap.add_argument("--gif", action="store_true", help="also write one GIF per scenario")
    from safe_tube_env.executors import add_backend_arguments, backend_from_args

    add_backend_arguments(ap)
    args = ap.parse_args(argv)
    if args.episodes < 1:
        ap.error("--episodes must be >= 1")
    args.out.mkdir(parents=True, exist_ok=True)
    jobs = [
        {
            "scenario": s,
            "noise": n,
            "controller": c,
            "seed": args.seed_offset + i,
            "max_steps": args.max_steps,
        }
        for s in args.scenarios
        for n in args.noise
        for c in args.controllers
        for i in range(args.episodes)
    ]
    t0 = time.perf_counter()
    backend = backend_from_args(args)
    records = run_jobs(jobs, args.out / "episodes.jsonl", args.workers, backend)
    wanted = {_key(j) for j in jobs}
    records = [r for r in records if _key(r) in wanted]
    layers = layer_table(records)
    table = summarize(records) + "\n### What each layer buys (all scenarios)\n\n" + layers
    length = (
        f"up to {args.max_steps} steps (0.05 s) each"
        if args.max_steps > 0
        else "each for its scenario's own duration (steps of 0.05 s)"
    )
    header = (
        f"# Nominal vs tube MPC\n\n{len(records)} episodes, {length}, "
        f"seeds {args.seed_offset}..{args.seed_offset + args.episodes - 1}, "
        f"{args.workers} workers ({backend.backend} backend), "
        f"{time.perf_counter() - t0:.0f} s wall for the episodes run now (records already in "
        f"the folder are kept); {provenance()}.\n\n"
    )
    (args.out / "results.md").write_text(header + table)
    print(header + table)
    if args.figures:
        seeds = closest_call_seeds(records)
        files = draw_figures(args.out, args.max_steps, args.gif, seeds)
        print("figures:", ", ".join(str(f) for f in files))
    return 0


def layer_table(records: list[dict[str, Any]]) -> str:
    """What each layer buys: one row per noise x controller over all scenarios (Markdown).

    Columns: episodes; collisions and off-road episodes with 95 % Wilson intervals; the share
    of steps that were ``infeasible`` (no certified QP: braking), ``fallback`` and solved by
    the continuation; the mean speed; the W coverage and the steps whose residual left W; and
    the loop time per step, median, p99 and max pooled over every step of the row's episodes.
    """
    lines = [
        "| noise | controller | episodes | collisions [95% Wilson] | off-road [95% Wilson] | "
        "infeasible steps % | fallback steps % | continuation steps % | mean speed m/s | "
        "W coverage % | steps outside W | loop median ms | loop p99 ms | loop max ms |",
        "|---|---|---:|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for noise in NOISES:
        for ctrl in CONTROLLERS:
            g = [r for r in records if r["noise"] == noise and r["controller"] == ctrl]
            if not g:
                continue
            n = len(g)
            col = sum(bool(r["collision"]) for r in g)
            off = sum(bool(r["offroad"]) for r in g)
            c_lo, c_hi = wilson_interval(col, n)
            o_lo, o_hi = wilson_interval(off, n)
            steps = max(sum(r["steps"] for r in g), 1)
            inf = sum(r["infeasible_steps"] for r in g)
            fb = sum(r["fallback_steps"] for r in g)
            cont = sum(r.get("continuation_steps", 0) for r in g)
            cov = [r["coverage"] for r in g if r["coverage"] is not None]
            w_out = sum(r.get("w_outside_steps", 0) for r in g)
            loop = loop_time_cells(g)
            lines.append(
                f"| {noise} | {ctrl} | {n} | {col} [{c_lo:.3f}, {c_hi:.3f}] | "
                f"{off} [{o_lo:.3f}, {o_hi:.3f}] | {100 * inf / steps:.2f} | "
                f"{100 * fb / steps:.2f} | {100 * cont / steps:.2f} | "
                f"{np.mean([r['mean_speed'] for r in g]):.2f} | "
                f"{(f'{100 * np.mean(cov):.2f}' if cov else '-')} | {w_out} | {loop} |"
            )
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    sys.exit(main())
