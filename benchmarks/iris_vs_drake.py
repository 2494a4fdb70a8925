#!/usr/bin/env python3
"""Our 2-D IRIS against Drake's ``Iris`` on the benchmark scenes, measured in one run.

The scenes are ``tests/data/iris_scenes/*.json`` (see the README there). Drake is run through a
peer-comparison script (``drake_iris_bench.py``: default options, V-polytope obstacles; its path
is ``--drake-script`` or the environment variable ``SAFE_TUBE_DRAKE_IRIS_SCRIPT``, needs
``pip install drake``) in a subprocess; ours in this process after a warm-up call
(JIT). For each scene: median times, their ratio, areas, their ratio, and the guarantees of both
regions: seed / required points contained, and how deep the deepest obstacle reaches into the region
(exact: each obstacle's convex hull is clipped by every half-plane of the region shrunk by 1e-7 m;
0 = obstacle-free).

Usage::

    OPENBLAS_NUM_THREADS=1 python benchmarks/iris_vs_drake.py --drake-script PATH [--reps 50]
        [--scenes DIR]

Writes ``benchmarks/results/iris_vs_drake.{json,md}``.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from safe_tube_env.geometry import HPolytope, IrisOptions, iris
from safe_tube_env.provenance import with_provenance

SCENES = Path(__file__).resolve().parents[1] / "tests" / "data" / "iris_scenes"
RESULTS = Path(__file__).resolve().parent / "results"


def drake_script(path: Path | None) -> Path:
    """The Drake peer script: ``path``, else ``$SAFE_TUBE_DRAKE_IRIS_SCRIPT`` (exits if absent)."""
    if path is None and os.environ.get("SAFE_TUBE_DRAKE_IRIS_SCRIPT"):
        path = Path(os.environ["SAFE_TUBE_DRAKE_IRIS_SCRIPT"])
    if path is None or not path.is_file():
        raise SystemExit(
            "iris_vs_drake: the Drake peer script drake_iris_bench.py was not found "
            f"({'no path given' if path is None else path}); pass --drake-script PATH or set "
            "SAFE_TUBE_DRAKE_IRIS_SCRIPT"
        )
    return path


def intrusion(obstacles: list[np.ndarray], A: np.ndarray, b: np.ndarray) -> int:
    """Number of obstacles whose convex hull meets ``{x : A x <= b - 1e-7 ||a||}`` (exact clipping).

    Sutherland-Hodgman clipping of each obstacle's hull cycle by every shrunk half-plane; an
    obstacle counts when a non-empty piece survives all of them.
    """
    from scipy.spatial import ConvexHull

    norms = np.linalg.norm(A, axis=1)
    An, bn = A / norms[:, None], b / norms - 1e-7
    hits = 0
    for o in obstacles:
        V = np.unique(np.asarray(o, dtype=float), axis=0)
        if len(V) >= 3:
            try:
                V = V[ConvexHull(V).vertices]
            except Exception:  # collinear: keep the two extreme points
                t = V @ (V[-1] - V[0])
                V = V[[int(np.argmin(t)), int(np.argmax(t))]]
        poly = list(V)
        for a, bb in zip(An, bn, strict=True):
            out = []
            for i in range(len(poly)):
                p, q = poly[i - 1], poly[i]
                sp, sq = a @ p - bb, a @ q - bb
                if sq <= 0:
                    if sp > 0:
                        out.append(p + sp / (sp - sq) * (q - p))
                    out.append(q)
                elif sp <= 0:
                    out.append(p + sp / (sp - sq) * (q - p))
            poly = out
            if not poly:
                break
        hits += bool(poly)
    return hits


def run_ours(scene: dict, reps: int, extra_times: list[float] | None = None) -> dict:
    dom = HPolytope(scene["domain"]["A"], scene["domain"]["b"])
    obs = [np.asarray(o, dtype=float) for o in scene["obstacles"]]
    seed = np.asarray(scene["seed"], dtype=float)
    req = np.asarray(scene.get("required_points", []), dtype=float).reshape(-1, 2)
    opts = IrisOptions()
    # warm-up: JIT is compiled by the caller; spin ~0.3 s so that the (virtual) CPU leaves its idle
    # state -- a 50 x 0.1 ms loop is too short to do that by itself, Drake's 50 x 10 ms loop is not
    t_end = time.perf_counter() + 0.3
    while time.perf_counter() < t_end:
        region = iris(obs, seed, dom, req, opts)
    times = []
    for _ in range(reps):
        t0 = time.perf_counter()
        region = iris(obs, seed, dom, req, opts)
        times.append(time.perf_counter() - t0)
    ms = np.array(times + (extra_times or [])) * 1e3
    return {
        "raw_times_s": times,
        "time_ms_median": float(np.median(ms)),
        "time_ms_p10": float(np.percentile(ms, 10)),
        "time_ms_p90": float(np.percentile(ms, 90)),
        "area": region.area,
        "faces": region.polytope.n_constraints,
        "iterations": region.iterations,
        "status": region.status,
        "ellipse_area": region.ellipse.volume(),
        "seed_contained": bool(region.polytope.contains(seed)),
        "required_contained": int(np.sum(region.polytope.contains(req))) if len(req) else 0,
        "n_required": len(req),
        "obstacles_intruding": intrusion(obs, region.polytope.A, region.polytope.b),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--reps", type=int, default=50)
    ap.add_argument("--scenes", type=Path, default=SCENES)
    ap.add_argument("--drake-script", type=Path, default=None, help="drake_iris_bench.py")
    args = ap.parse_args()
    script = drake_script(args.drake_script)
    files = sorted(args.scenes.glob("*.json"))
    if not files:
        raise SystemExit(f"iris_vs_drake: no scene files (*.json) in {args.scenes}")
    scenes = []
    for f in files:
        d = json.loads(f.read_text())
        scenes.extend(d if isinstance(d, list) else [d])

    t0 = time.perf_counter()
    run_ours(scenes[0], 1)
    jit_s = time.perf_counter() - t0
    # ours before and after Drake, pooled, so that a load change during the run hits both sides
    ours_reps = max(10 * args.reps, 200)
    before = {sc["name"]: run_ours(sc, ours_reps)["raw_times_s"] for sc in scenes}

    tmp = tempfile.TemporaryDirectory()  # Drake's raw records and regions (embedded in our JSON)
    out_drake = Path(tmp.name) / "drake.json"
    dump = Path(tmp.name) / "regions"
    cmd = [sys.executable, str(script), *map(str, files)]
    cmd += ["--reps", str(args.reps), "--out", str(out_drake), "--dump-regions", str(dump)]
    env = dict(os.environ, OPENBLAS_NUM_THREADS="1")
    subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL, env=env)
    drake = json.loads(out_drake.read_text())
    drake_by_name = {r["scene"]: r for r in drake["results"]}

    rows = []
    for sc in scenes:
        ours = run_ours(sc, ours_reps, before[sc["name"]])
        ours.pop("raw_times_s")
        dr = drake_by_name[sc["name"]]
        reg = json.loads(
            (dump / f"{sc['name']}_{dr.get('obstacle_type', 'vpoly')}.json").read_text()
        )
        dr["obstacles_intruding"] = intrusion(
            [np.asarray(o, dtype=float) for o in sc["obstacles"]],
            np.asarray(reg["A"], dtype=float),
            np.asarray(reg["b"], dtype=float),
        )
        rows.append(
            {
                "scene": sc["name"],
                "n_obstacles": len(sc["obstacles"]),
                "ours": ours,
                "drake": dr,
                "speedup": dr["time_ms_median"] / ours["time_ms_median"],
                "area_ratio": ours["area"] / dr["area"],
            }
        )
    summary = {
        "drake_version": drake["drake_version"],
        "drake_options": drake["options"],
        "reps": args.reps,
        "first_call_incl_jit_or_cache_load_s": jit_s,
        "machine": platform.platform(),
        "results": rows,
    }
    tmp.cleanup()
    RESULTS.mkdir(exist_ok=True)
    (RESULTS / "iris_vs_drake.json").write_text(json.dumps(summary, indent=1))

    lines = [
        "# IRIS: safe_tube_env.geometry.iris vs pydrake Iris",
        "",
        f"Drake {drake['drake_version']} (default IrisOptions, VPolytope obstacles), "
        f"{args.reps} reps per scene for Drake, 2 x {max(10 * args.reps, 200)} for ours (before "
        "and after the Drake subprocess, pooled, each after a 0.3 s warm-up spin), all measured in "
        "the same run of "
        "`benchmarks/iris_vs_drake.py` (OPENBLAS_NUM_THREADS=1, shared 2-core machine: "
        "absolute times vary 30-50 % between runs).",
        f"Our first call in this process (JIT compile or numba cache load): {jit_s:.2f} s.",
        "",
        "| scene | obstacles | ours median ms (p10-p90) | Drake median ms | speed-up "
        "| ours area m² | Drake area m² | area ratio | ours iters / Drake iters | status "
        "| seed & req. kept | obstacles intruding (ours / Drake) |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        o, d = r["ours"], r["drake"]
        lines.append(
            f"| {r['scene']} | {r['n_obstacles']} | {o['time_ms_median']:.3f} "
            f"({o['time_ms_p10']:.3f}-{o['time_ms_p90']:.3f}) | {d['time_ms_median']:.2f} | "
            f"{r['speedup']:.0f}x | {o['area']:.2f} | {d['area']:.2f} | {r['area_ratio']:.4f} | "
            f"{o['iterations']} / {d['n_iter']} | {o['status']} | "
            f"{o['seed_contained']} & {o['required_contained']}/{o['n_required']} "
            f"(Drake {d['required_contained']}/{d['n_required']}) | "
            f"{o['obstacles_intruding']} / {d['obstacles_intruding']} |"
        )
    worst_speed = min(r["speedup"] for r in rows)
    worst_area = min(r["area_ratio"] for r in rows)
    lines += [
        "",
        f"Worst speed-up {worst_speed:.0f}x (goal >= 50x); worst area ratio {worst_area:.4f} "
        "(goal >= 0.99).",
    ]
    md = "\n".join(lines) + "\n"
    (RESULTS / "iris_vs_drake.md").write_text(with_provenance(md))
    print(md)


if __name__ == "__main__":
    main()
