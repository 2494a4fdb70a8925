"""Monte-Carlo soundness and tightness of the short-term reachable boxes (two-stage prediction).

For each case (a car at 10 m/s heading east, the brief's tightness case, and a diagonal car at
10 m/s heading 45°), samples ``--n`` trajectories of the obstacle model with
:func:`safe_tube_env.prediction.sample_obstacle_model` (random initial states in the perceived-state
uncertainty box, half at its vertices; piecewise-constant admissible controls switching every 10 ms,
half at the bounds; 1 ms integration) and checks, at every 1 ms sample inside each step interval
``[t_{k-1}, t_k]`` and for all four footprint corners, that the box of step ``k`` contains them.

Tightness per step, two ratios:

* ``box / hull``: box area over the area of the convex hull of all sampled footprint corners at
  times in the step (the brief's measure). An axis-aligned box cannot be tight against a
  fan-shaped reachable set, so this mostly measures the representation.
* ``box / bbox``: box area over the area of the samples' own axis-aligned bounding box: the
  over-approximation of our bound itself (1.0 = the box is exactly the reachable extent).

If commonroad-reach is installed the anchor ``/work/shared/anchors/reach/cr_reach_anchor.py`` is run
for the same initial uncertainty (point mass, no footprint) and its output is appended.

Usage: ``OPENBLAS_NUM_THREADS=1 python benchmarks/prediction_soundness.py [--n 20000]``.
Writes ``benchmarks/results/prediction_soundness.md`` and ``.json``.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
from scipy.spatial import ConvexHull

from safe_tube_env.geometry.shapes import rectangle_corners
from safe_tube_env.prediction import PredictionConfig, reachable_boxes, sample_obstacle_model

RESULTS = Path(__file__).resolve().parent / "results"
ANCHOR = Path("/work/shared/anchors/reach/cr_reach_anchor.py")
DT, STEPS, LENGTH, WIDTH = 0.1, 5, 5.0, 2.0


def evaluate(name: str, state: np.ndarray, cfg: PredictionConfig, n: int, seed: int) -> dict:
    t0 = time.perf_counter()
    lo, hi = reachable_boxes(state[None], np.array([LENGTH]), np.array([WIDTH]), STEPS, DT, cfg)
    t_box = time.perf_counter() - t0
    rng = np.random.default_rng(seed)
    inside_all = np.ones(0, dtype=bool)
    steps = []
    chunks = []
    for start in range(0, n, 5000):
        m = min(5000, n - start)
        times, traj = sample_obstacle_model(state, m, STEPS * DT, cfg, rng, switch_dt=0.01)
        chunks.append(rectangle_corners(traj[..., :2], traj[..., 3], LENGTH, WIDTH))
    corners = np.concatenate(chunks)  # (n, n_t, 4, 2)
    inside_all = np.ones(n, dtype=bool)
    for k in range(1, STEPS + 1):
        sel = (times >= (k - 1) * DT - 1e-12) & (times <= k * DT + 1e-12)
        pts = corners[:, sel]
        inside = np.all((pts >= lo[k - 1, 0] - 1e-9) & (pts <= hi[k - 1, 0] + 1e-9), axis=(1, 2, 3))
        inside_all &= inside
        flat = pts.reshape(-1, 2)
        area = float(np.prod(hi[k - 1, 0] - lo[k - 1, 0]))
        hull = float(ConvexHull(flat).volume)
        bbox = float(np.prod(flat.max(axis=0) - flat.min(axis=0)))
        steps.append(
            {
                "k": k,
                "interval": [round((k - 1) * DT, 3), round(k * DT, 3)],
                "sound_pct": 100.0 * float(inside.mean()),
                "box_area": area,
                "box_over_hull": area / hull,
                "box_over_bbox": area / bbox,
            }
        )
    return {
        "case": name,
        "state": state.tolist(),
        "n_traj": n,
        "sound_pct": 100.0 * float(inside_all.mean()),
        "box_time_ms": 1e3 * t_box,
        "steps": steps,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--n", type=int, default=20000)
    parser.add_argument("--no-anchor", action="store_true")
    args = parser.parse_args()
    cfg = PredictionConfig()
    cases = [
        ("east, 10 m/s", np.array([0.0, 0.0, 10.0, 0.0]), cfg),
        ("diagonal 45°, 10 m/s", np.array([0.0, 0.0, 10.0, np.pi / 4]), cfg),
        ("braking to stop, 2 m/s", np.array([0.0, 0.0, 2.0, 1.0]), cfg),
    ]
    results = [evaluate(name, st, c, args.n, i) for i, (name, st, c) in enumerate(cases)]
    lines = [
        "# Short-term prediction: Monte-Carlo soundness and tightness",
        "",
        f"Obstacle model: unicycle, a in [{cfg.a_min}, {cfg.a_max}] m/s², v in [0, {cfg.v_max}] "
        f"m/s, |omega| <= {cfg.omega_max} rad/s (a_lat_max = {cfg.a_lat_max}); perceived-state "
        f"uncertainty {cfg.state_uncertainty} on [px, py, v, theta]; "
        f"footprint {LENGTH} x {WIDTH} m; "
        f"{cfg.substeps} sub-steps per 0.1 s step. {args.n} trajectories per case, controls "
        "switching every 10 ms, checked every 1 ms in each step interval, all 4 corners.",
        "",
    ]
    for r in results:
        lines += [
            f"## {r['case']} — sound {r['sound_pct']:.3f} % of trajectories "
            f"(box computation {r['box_time_ms']:.2f} ms)",
            "",
            "| step | interval s | sound % | box m² | box / hull | box / bbox |",
            "|---:|---|---:|---:|---:|---:|",
        ]
        for s in r["steps"]:
            lines.append(
                f"| {s['k']} | {s['interval']} | {s['sound_pct']:.3f} | {s['box_area']:.2f} | "
                f"{s['box_over_hull']:.3f} | {s['box_over_bbox']:.4f} |"
            )
        lines.append("")
    if not args.no_anchor:
        try:
            import commonroad_reach  # noqa: F401

            out = subprocess.run(
                [sys.executable, str(ANCHOR)], capture_output=True, text=True, check=False
            )
            lines += ["## commonroad-reach anchor (point mass, no footprint)", "", "```"]
            lines += [out.stdout.strip(), "```", ""]
        except ImportError:
            lines += ["commonroad-reach not installed: anchor skipped.", ""]
    RESULTS.mkdir(exist_ok=True)
    (RESULTS / "prediction_soundness.md").write_text("\n".join(lines))
    (RESULTS / "prediction_soundness.json").write_text(json.dumps(results, indent=1))
    print("\n".join(lines))


if __name__ == "__main__":
    main()
