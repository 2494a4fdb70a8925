"""Planning time of the Frenet planner against the number of candidates (collision checks included).

Scene: a straight three-lane road, ego at 20 m/s in the middle lane, six cars around it (lead car,
cars in both adjacent lanes, a parked car, a crossing car), predicted with
:func:`safe_tube_env.prediction.predict` over 4 s at 0.1 s with the default
``PredictionConfig`` (6 obstacles x 40 steps: 5 reachable steps of ``splits`` heading-split
rectangles per obstacle + 35 particle footprints). The candidate count is varied through the
sampling density (terminal times x lateral targets x target speeds). Median over repetitions after
a warm-up.

If frenetix is installed, its peer-comparison script ``bench_frenetix.py`` (path:
``--frenetix-script`` or the environment variable ``SAFE_TUBE_FRENETIX_SCRIPT``) is run in
the same run (its candidate counts: 90 ... 5508 at level 0-3, without collision checks) and the
ratio to ours at a comparable count is printed.

Usage: ``OPENBLAS_NUM_THREADS=1 python benchmarks/planner.py [--reps 60] [--frenetix-script PATH
| --no-anchor]``.
Writes ``benchmarks/results/planner.md`` and ``benchmarks/results/planner.json``.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from safe_tube_env.perception import PerceivedObstacle
from safe_tube_env.planning import (
    FrenetPlanner,
    FrenetState,
    PlannerConfig,
    ReferenceLine,
    Road,
    Segment,
)
from safe_tube_env.prediction import predict
from safe_tube_env.provenance import with_provenance

RESULTS = Path(__file__).resolve().parent / "results"

# (terminal times, n_lateral, n_speeds): candidates = |T| * |D| * |V| (D, V include extra samples)
GRID = [
    ((3.0, 3.5, 4.0), 0, 8),
    ((3.0, 3.5, 4.0), 5, 14),
    ((3.0, 3.5, 4.0), 9, 20),
    ((3.0, 3.5, 4.0), 11, 25),
    ((3.0, 3.25, 3.5, 3.75, 4.0), 13, 28),
    ((3.0, 3.25, 3.5, 3.75, 4.0), 16, 32),
]


def scene() -> tuple[Road, FrenetState, list[PerceivedObstacle]]:
    ref = ReferenceLine([Segment(400.0)])
    road = Road(ref, lane_offsets=(-4.0, 0.0, 4.0), lane_width=4.0, speed_limit=25.0)
    ego = FrenetState(s=0.0, s_dot=20.0)
    obstacles = [
        PerceivedObstacle(np.array([35.0, 0.0, 12.0, 0.0]), 5.0, 2.0, ref),  # lead car
        PerceivedObstacle(np.array([10.0, 4.0, 22.0, 0.0]), 5.0, 2.0, ref),  # left lane
        PerceivedObstacle(np.array([-12.0, -4.0, 24.0, 0.0]), 5.0, 2.0, ref),  # right lane behind
        PerceivedObstacle(np.array([60.0, -4.0, 15.0, 0.0]), 5.0, 2.0, ref),  # right lane ahead
        PerceivedObstacle(np.array([110.0, 0.0, 0.0, 0.0]), 5.0, 2.0, ref),  # parked
        PerceivedObstacle(np.array([80.0, -25.0, 6.0, np.pi / 2]), 4.5, 1.8, None),  # crossing
    ]
    return road, ego, obstacles


def frenetix_script(path: Path | None) -> Path:
    """The frenetix peer script: ``path``, else ``$SAFE_TUBE_FRENETIX_SCRIPT`` (exits if absent)."""
    if path is None and os.environ.get("SAFE_TUBE_FRENETIX_SCRIPT"):
        path = Path(os.environ["SAFE_TUBE_FRENETIX_SCRIPT"])
    if path is None or not path.is_file():
        raise SystemExit(
            "planner: frenetix is installed but its peer script bench_frenetix.py was not found "
            f"({'no path given' if path is None else path}); pass --frenetix-script PATH, set "
            "SAFE_TUBE_FRENETIX_SCRIPT, or run with --no-anchor"
        )
    return path


def run_anchor(script: Path | None) -> list[tuple[int, float]]:
    """(candidates, serial median ms) per frenetix level, or [] if frenetix is not installed."""
    try:
        import frenetix  # noqa: F401
    except ImportError:
        return []
    script = frenetix_script(script)
    env = {**os.environ, "OPENBLAS_NUM_THREADS": "1"}
    out = subprocess.run(
        [sys.executable, str(script)], capture_output=True, text=True, env=env, check=False
    )
    rows = []
    for line in out.stdout.splitlines():
        m = re.search(r"-> (\d+) traj, serial\s*: median ([\d.]+) ms", line)
        if m:
            rows.append((int(m.group(1)), float(m.group(2))))
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--reps", type=int, default=60)
    parser.add_argument("--no-anchor", action="store_true")
    parser.add_argument("--frenetix-script", type=Path, default=None, help="bench_frenetix.py")
    args = parser.parse_args()
    load = os.getloadavg()
    road, ego, obstacles = scene()
    occ = predict(obstacles, horizon=4.0, dt=0.1)
    rows = []
    for times, n_lat, n_v in GRID:
        planner = FrenetPlanner(PlannerConfig(terminal_times=times, n_lateral=n_lat, n_speeds=n_v))
        plan = planner.plan(ego, occ, road, reference_speed=25.0)  # warm-up (and numba compile)
        ts, cpu = [], []
        for _ in range(args.reps):
            t0, c0 = time.perf_counter(), time.thread_time()
            plan = planner.plan(ego, occ, road, reference_speed=25.0)
            ts.append(time.perf_counter() - t0)
            cpu.append(time.thread_time() - c0)
        assert plan.candidates is not None
        counts = plan.candidates.counts()
        rows.append(
            {
                "candidates": plan.candidates.n,
                "median_ms": 1e3 * float(np.median(ts)),
                "p90_ms": 1e3 * float(np.percentile(ts, 90)),
                "cpu_median_ms": 1e3 * float(np.median(cpu)),
                "min_ms": 1e3 * float(np.min(ts)),
                "feasible": counts["ok"],
                "collision": counts["collision"],
                "plan_feasible": plan.feasible,
            }
        )
        r = rows[-1]
        print(
            f"{r['candidates']:5d} candidates: median {r['median_ms']:6.2f} ms "
            f"(p90 {r['p90_ms']:6.2f}, min {r['min_ms']:6.2f}, CPU {r['cpu_median_ms']:6.2f}), "
            f"feasible {r['feasible']}, "
            f"collision {r['collision']}",
            flush=True,
        )
    anchor = [] if args.no_anchor else run_anchor(args.frenetix_script)
    lines = [
        "# Frenet planner: planning time vs number of candidates",
        "",
        f"Scene: straight 3-lane road, ego at 20 m/s, 6 obstacles x {occ.n_steps} occupancy steps "
        f"({occ.short_term_steps} reachable steps with {occ.n_polygons // occ.n_obstacles} "
        "heading-split rectangles per obstacle, then particles), horizon 4 s at 0.1 s; "
        f"collision checks, limits, road and costs included. Median of {args.reps} runs, "
        "OPENBLAS_NUM_THREADS=1, 2 shared cores; 1-min load average before / after the run: "
        f"{load[0]:.2f} / {os.getloadavg()[0]:.2f} (other jobs share the cores: a load above 2 "
        "slows every timing). `CPU median` is the median of the thread's CPU time per plan "
        "(`time.thread_time`), which excludes the time the process waits for a core.",
        "",
        "| candidates | median ms | p90 ms | min ms | CPU median ms | feasible "
        "| rejected: collision |",
        "|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for r in rows:
        lines.append(
            f"| {r['candidates']} | {r['median_ms']:.2f} | {r['p90_ms']:.2f} | {r['min_ms']:.2f} "
            f"| {r['cpu_median_ms']:.2f} | {r['feasible']} | {r['collision']} |"
        )
    if not anchor:
        lines += [
            "",
            "frenetix is not installed in this run, so the peer script was not run (frenetix (C++) "
            "measured about 7 ms for 720 candidates without collision checks on this machine).",
        ]
    if anchor:
        lines += [
            "",
            "frenetix 0.4.0 (C++, anchor script, serial, 3 s horizon, **no** collision check), "
            "same run:",
            "",
            "| frenetix candidates | frenetix median ms | ours (nearest count) ms "
            "| ratio ours/frenetix |",
            "|---:|---:|---:|---:|",
        ]
        n_cands = np.array([r["candidates"] for r in rows])
        for n, ms in anchor:
            j = int(np.argmin(np.abs(np.log(n_cands / n))))
            # scale ours linearly to the same count for the ratio
            ours = rows[j]["median_ms"] * n / rows[j]["candidates"]
            lines.append(
                f"| {n} | {ms:.2f} | {ours:.2f} (scaled from {n_cands[j]}) | {ours / ms:.2f} |"
            )
            print(
                f"frenetix {n} candidates: {ms:.2f} ms; ours scaled {ours:.2f} ms, "
                f"ratio {ours / ms:.2f}"
            )
    RESULTS.mkdir(exist_ok=True)
    (RESULTS / "planner.md").write_text(with_provenance("\n".join(lines) + "\n"))
    (RESULTS / "planner.json").write_text(
        json.dumps(
            {"ours": rows, "frenetix": anchor, "load_avg": [load[0], os.getloadavg()[0]]}, indent=1
        )
    )
    print("\n".join(lines))


if __name__ == "__main__":
    main()
