"""Monte-Carlo soundness and tightness of the short-term reachable occupancy (two-stage prediction).

Two cases, a car at 10 m/s heading east (0°) and one heading 45° (the brief's tightness cases), and
two modes in the same run:

* ``old``: one axis-aligned box per obstacle and step (``PredictionConfig(splits=1,
  frame="axis")``, identical to :func:`~safe_tube_env.prediction.reachable_boxes`);
* ``new``: the default ``PredictionConfig()`` (``splits`` heading subsets, partitioned by the
  heading at the middle of each step, each a rectangle in its heading frame, see
  :func:`~safe_tube_env.prediction.reachable_polygons`);

plus, for the last step only, a sweep over ``splits`` and ``frame`` to show where the default
comes from.

Soundness: ``--n`` trajectories of the obstacle model are sampled with
:func:`~safe_tube_env.prediction.sample_obstacle_model` (random initial states in the
perceived-state uncertainty box, half at its vertices; piecewise-constant admissible controls
switching every 10 ms, half at the bounds; 1 ms integration). A (trajectory, step) pair is sound
when ONE polygon of the step contains all four footprint corners at every 1 ms sample of
``[t_{k-1}, t_k]`` (by convexity it then contains the whole footprint over the interval, so the
footprint is in the union). Two variants are reported: ``any`` (some polygon of the step does it)
and ``subset`` (the polygon of the trajectory's own subset, picked from its heading at the
partition time, the middle of the step, does it: the claim of the bound). A trajectory is sound
when all its steps are.

Tightness per step: ``union / hull``, the area of the union of the step's polygons over the area
of the convex hull of all sampled footprint corners at times in the step. shapely is not installed,
so the union area is computed by rasterization: the fraction of a 1 cm grid (cell centres) inside
at least one polygon, times the cell area. The rasterized area of the single box is compared to its
exact area (``raster err``) to show the error of the method (well below 0.1 %).

``predict()`` time: median over repetitions of ``predict`` for 6 obstacles (horizon 4 s at 0.1 s,
5 short-term steps), after a warm-up call (numba kernels cached).

Usage: ``OPENBLAS_NUM_THREADS=1 python benchmarks/prediction_soundness.py [--n 10000]``.
Writes ``benchmarks/results/prediction_soundness.md`` and ``.json``.
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path
from typing import Literal

import numpy as np
from scipy.spatial import ConvexHull

from safe_tube_env.geometry.shapes import rectangle_corners
from safe_tube_env.perception import PerceivedObstacle
from safe_tube_env.prediction import (
    PredictionConfig,
    predict,
    reachable_polygons,
    sample_obstacle_model,
)
from safe_tube_env.provenance import with_provenance
from safe_tube_env.road.reference_line import ReferenceLine, Segment

RESULTS = Path(__file__).resolve().parent / "results"
DT, STEPS, LENGTH, WIDTH = 0.1, 5, 5.0, 2.0
CHUNK = 1000
RES = 0.01  # raster cell, m
MODES = {"old": PredictionConfig(splits=1, frame="axis"), "new": PredictionConfig()}
FRAMES: tuple[Literal["axis", "heading"], ...] = ("axis", "heading")
SWEEP = [(m, f) for f in FRAMES for m in (1, 2, 3, 4, 5, 6, 8)]
GOAL = 1.15  # union / hull at step 5 (0.5 s), the tightness goal


def inside_convex(pts: np.ndarray, poly: np.ndarray, tol: float = 1e-9) -> np.ndarray:
    """Whether points (..., 2) lie in a CCW convex polygon (4, 2) (``tol`` m outside allowed)."""
    edge = np.roll(poly, -1, axis=0) - poly
    normal = np.stack((edge[:, 1], -edge[:, 0]), axis=-1)  # outward for CCW
    normal /= np.linalg.norm(normal, axis=-1, keepdims=True)
    dist = np.einsum("...d,ed->...e", pts, normal) - np.einsum("ed,ed->e", poly, normal)
    return np.all(dist <= tol, axis=-1)


def union_area(polys: np.ndarray) -> float:
    """Area of a union of convex CCW polygons (p, 4, 2) by rasterization on a RES grid, m²."""
    lo = polys.reshape(-1, 2).min(axis=0)
    hi = polys.reshape(-1, 2).max(axis=0)
    xs = np.arange(lo[0] + 0.5 * RES, hi[0], RES)
    ys = np.arange(lo[1] + 0.5 * RES, hi[1], RES)
    grid = np.stack(np.meshgrid(xs, ys, indexing="ij"), axis=-1)
    hit = np.zeros(grid.shape[:2], dtype=bool)
    for p in polys:
        hit |= inside_convex(grid, p, tol=0.0)
    return float(hit.sum()) * RES * RES


def polygon_area(poly: np.ndarray) -> float:
    x, y = poly[:, 0], poly[:, 1]
    return 0.5 * float(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1)))


def partition_time(cfg: PredictionConfig, k: int) -> float:
    """Time at which step k's trajectories are partitioned: the sub-step boundary mid-step, s."""
    return (k - 1) * DT + float(np.ceil(cfg.substeps / 2)) * DT / cfg.substeps


def subset_index(
    theta_p: np.ndarray, state: np.ndarray, cfg: PredictionConfig, k: int
) -> np.ndarray:
    """Subset of each sample at step k from its heading at the partition time t_p.

    Recomputed from the documented partition (``a_lat_max = inf``: ``Th(t) = theta0 +- (unc +
    omega_max t)``, cut into ``splits`` equal parts), not taken from the implementation.
    """
    assert not np.isfinite(cfg.a_lat_max)
    spread = cfg.omega_max * partition_time(cfg, k)
    lo = state[3] - cfg.state_uncertainty[3] - spread
    width = (2.0 * (cfg.state_uncertainty[3] + spread)) / cfg.splits
    return np.clip(np.floor((theta_p - lo) / width).astype(int), 0, cfg.splits - 1)


def evaluate(name: str, state: np.ndarray, n: int, seed: int) -> dict:
    cfgs = dict(MODES)
    cfgs.update({f"m={m} {f}": PredictionConfig(splits=m, frame=f) for m, f in SWEEP})
    polys = {
        key: reachable_polygons(state[None], np.array([LENGTH]), np.array([WIDTH]), STEPS, DT, c)[0]
        for key, c in cfgs.items()
    }
    rng = np.random.default_rng(seed)
    base = MODES["old"]
    ok_any = {key: np.ones((n, STEPS), dtype=bool) for key in MODES}
    ok_sub = {key: np.ones((n, STEPS), dtype=bool) for key in MODES}
    hull_pts: list[list[np.ndarray]] = [[] for _ in range(STEPS)]
    for start in range(0, n, CHUNK):
        m_chunk = min(CHUNK, n - start)
        times, traj = sample_obstacle_model(state, m_chunk, STEPS * DT, base, rng, switch_dt=0.01)
        rows = slice(start, start + m_chunk)
        for k in range(1, STEPS + 1):
            sel = (times >= (k - 1) * DT - 1e-12) & (times <= k * DT + 1e-12)
            pts = rectangle_corners(traj[:, sel, :2], traj[:, sel, 3], LENGTH, WIDTH)
            flat = pts.reshape(-1, 2)
            hull_pts[k - 1].append(flat[ConvexHull(flat).vertices])
            for key, cfg in MODES.items():
                inside = np.stack(
                    [inside_convex(pts, p).all(axis=(1, 2)) for p in polys[key][k - 1]], axis=1
                )  # (m_chunk, n_polys)
                ok_any[key][rows, k - 1] = inside.any(axis=1)
                i_p = int(np.argmin(np.abs(times - partition_time(cfg, k))))
                j = subset_index(traj[:, i_p, 3], state, cfg, k)
                ok_sub[key][rows, k - 1] = inside[np.arange(m_chunk), j]
    steps = []
    for k in range(1, STEPS + 1):
        pts = np.concatenate(hull_pts[k - 1])
        hull = float(ConvexHull(pts).volume)
        row: dict = {"k": k, "interval": [round((k - 1) * DT, 3), round(k * DT, 3)]}
        row["hull_area"] = hull
        box = polys["old"][k - 1, 0]
        row["raster_err_pct"] = 100.0 * (union_area(box[None]) / polygon_area(box) - 1.0)
        for key in MODES:
            area = union_area(polys[key][k - 1])
            row[key] = {
                "sound_any_pct": 100.0 * float(ok_any[key][:, k - 1].mean()),
                "sound_subset_pct": 100.0 * float(ok_sub[key][:, k - 1].mean()),
                "union_area": area,
                "union_over_hull": area / hull,
            }
        if k == STEPS:
            row["sweep"] = {
                key: union_area(polys[key][k - 1]) / hull for key in cfgs if key not in MODES
            }
        steps.append(row)
    return {
        "case": name,
        "state": state.tolist(),
        "n_traj": n,
        "sound_pct": {
            key: {
                "any": 100.0 * float(ok_any[key].all(axis=1).mean()),
                "subset": 100.0 * float(ok_sub[key].all(axis=1).mean()),
            }
            for key in MODES
        },
        "steps": steps,
    }


def time_predict(reps: int = 2000) -> dict:
    rng = np.random.default_rng(7)
    obs = [
        PerceivedObstacle(
            np.array([rng.uniform(-50, 50), rng.uniform(-10, 10), rng.uniform(0, 25), th]),
            4.8,
            1.9,
            None,
        )
        for th in rng.uniform(-np.pi, np.pi, 6)
    ]
    lane = ReferenceLine([Segment(200.0)], start=(-100.0, 0.0, 0.0))
    lane_obs = [PerceivedObstacle(o.state, o.length, o.width, lane) for o in obs]
    out = {}
    for key, cfg in MODES.items():
        predict(obs, horizon=4.0, dt=DT, config=cfg)  # warm-up (numba cache load)
        ts, cpu, tl = [], [], []
        for _ in range(reps):
            t0, c0 = time.perf_counter(), time.thread_time()
            predict(obs, horizon=4.0, dt=DT, config=cfg)
            ts.append(time.perf_counter() - t0)
            cpu.append(time.thread_time() - c0)
            t0 = time.perf_counter()
            predict(lane_obs, horizon=4.0, dt=DT, config=cfg)
            tl.append(time.perf_counter() - t0)
        states = np.stack([o.state for o in obs])
        ls, ws = np.full(6, 4.8), np.full(6, 1.9)
        tr = []
        for _ in range(reps):
            t0 = time.perf_counter()
            reachable_polygons(states, ls, ws, STEPS, DT, cfg)
            tr.append(time.perf_counter() - t0)
        out[key] = {
            "predict_ms": 1e3 * float(np.median(ts)),
            "predict_cpu_ms": 1e3 * float(np.median(cpu)),
            "predict_lanes_ms": 1e3 * float(np.median(tl)),
            "short_ms": 1e3 * float(np.median(tr)),
        }
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--n", type=int, default=10000)
    args = parser.parse_args()
    new = MODES["new"]
    cases = [
        ("east 0°, 10 m/s", np.array([0.0, 0.0, 10.0, 0.0])),
        ("diagonal 45°, 10 m/s", np.array([0.0, 0.0, 10.0, np.pi / 4])),
    ]
    t_start = time.perf_counter()
    results = [evaluate(name, st, args.n, i) for i, (name, st) in enumerate(cases)]
    load = (os.getloadavg()[0], 0.0)
    timing = time_predict()
    load = (load[0], os.getloadavg()[0])
    elapsed = time.perf_counter() - t_start
    lines = [
        "# Short-term prediction: Monte-Carlo soundness and tightness",
        "",
        f"Obstacle model: unicycle, a in [{new.a_min}, {new.a_max}] m/s², v in [0, {new.v_max}] "
        f"m/s, |omega| <= {new.omega_max} rad/s (a_lat_max = {new.a_lat_max}); perceived-state "
        f"uncertainty {new.state_uncertainty} on [px, py, v, theta]; footprint {LENGTH} x "
        f"{WIDTH} m; {new.substeps} sub-steps per 0.1 s step. {args.n} trajectories per case, "
        "controls switching every 10 ms, checked every 1 ms in each step interval, all 4 corners.",
        "",
        "Modes: **old** = one axis-aligned box per step (`splits=1, frame='axis'`); **new** = "
        f"default `PredictionConfig()` (`splits={new.splits}, frame='{new.frame}'`: "
        f"{new.splits} heading-subset rectangles per step, trajectories partitioned by their "
        "heading at the middle of the step, each rectangle in its subset's heading frame).",
        "",
        "Goal: new union / hull <= "
        f"{GOAL} at step 5 ([0.4, 0.5] s): "
        + ", ".join(
            f"{r['case']} {r['steps'][-1]['new']['union_over_hull']:.3f} "
            f"({'met' if r['steps'][-1]['new']['union_over_hull'] <= GOAL else 'NOT met'})"
            for r in results
        )
        + ".",
        "",
        "Sound: % of trajectories for which, at every step, ONE polygon of the step contains all "
        "4 corners at all 1 ms samples of the step interval (`any`), resp. the polygon of the "
        "trajectory's own heading subset does (`subset`). union / hull: area of the union of the "
        "step's polygons (rasterized, 1 cm grid; `raster err` = error of that method on the "
        "single box, exact area known) over the area of the convex hull of the sampled "
        "footprints in the step interval.",
        "",
    ]
    for r in results:
        sp = r["sound_pct"]
        lines += [
            f"## {r['case']} — sound: old {sp['old']['any']:.3f} % (subset "
            f"{sp['old']['subset']:.3f} %), new {sp['new']['any']:.3f} % (subset "
            f"{sp['new']['subset']:.3f} %)",
            "",
            "| step | interval s | hull m² | old m² | old union/hull | new m² | new union/hull "
            "| new sound % (any / subset) | raster err % |",
            "|---:|---|---:|---:|---:|---:|---:|---:|---:|",
        ]
        for s in r["steps"]:
            o, w = s["old"], s["new"]
            lines.append(
                f"| {s['k']} | {s['interval']} | {s['hull_area']:.2f} | {o['union_area']:.2f} | "
                f"{o['union_over_hull']:.3f} | {w['union_area']:.2f} | {w['union_over_hull']:.3f} "
                f"| {w['sound_any_pct']:.3f} / {w['sound_subset_pct']:.3f} "
                f"| {s['raster_err_pct']:+.3f} |"
            )
        lines.append("")
    lines += [
        "## Sweep at step 5 ([0.4, 0.5] s): union / hull by splits and frame",
        "",
        "| case | " + " | ".join(f"m={m} {f}" for m, f in SWEEP) + " |",
        "|---|" + "---:|" * len(SWEEP),
    ]
    for r in results:
        sw = r["steps"][-1]["sweep"]
        lines.append(
            f"| {r['case']} | " + " | ".join(f"{sw[f'm={m} {f}']:.3f}" for m, f in SWEEP) + " |"
        )
    lines += [
        "",
        "## predict() time, 6 obstacles, horizon 4 s at 0.1 s (median of 2000 calls)",
        "",
        "Obstacles at random poses and speeds (0-25 m/s), constant-velocity long-term particles; "
        "`with lanes`: the same six cars all following one straight lane (lane projection in the "
        "long-term stage); `CPU`: the thread's CPU time (`time.thread_time`), which excludes time "
        "spent waiting for a core.",
        "",
        "| mode | predict() ms | predict() CPU ms | predict() with lanes ms "
        "| short-term stage only ms |",
        "|---|---:|---:|---:|---:|",
    ]
    for key, t in timing.items():
        lines.append(
            f"| {key} | {t['predict_ms']:.3f} | {t['predict_cpu_ms']:.3f} "
            f"| {t['predict_lanes_ms']:.3f} | {t['short_ms']:.3f} |"
        )
    lines += [
        "",
        f"1-min load average before / after the timing: {load[0]:.2f} / {load[1]:.2f} (2 shared "
        "cores; other jobs running at the same time slow the timings when it exceeds 2).",
        "",
        f"Benchmark wall time {elapsed:.0f} s.",
        "",
    ]
    RESULTS.mkdir(exist_ok=True)
    (RESULTS / "prediction_soundness.md").write_text(with_provenance("\n".join(lines)))
    (RESULTS / "prediction_soundness.json").write_text(
        json.dumps({"cases": results, "timing": timing, "load_avg": list(load)}, indent=1)
    )
    print("\n".join(lines))


if __name__ == "__main__":
    main()
