"""Time the MPC QP per ``qpsolvers`` backend on the same problems, in one run.

Problems: straight and curved references (4-20 m/s, random heading), random initial errors, an
IRIS-like free region (a rotated lane box, 5.2-8 m wide, around the reference), half of them in
policy-target mode; both the nominal and the tube MPC. For each problem the QP is assembled once
and handed to every backend, so all backends solve identical QPs. Writes
``benchmarks/results/qp_solvers.md``.

Run: ``OPENBLAS_NUM_THREADS=1 python benchmarks/qp_solvers.py [--n 500]``.
"""

from __future__ import annotations

import argparse
import os
import platform
import time
from pathlib import Path

import numpy as np

from safe_tube_env.control import SOLVERS, MPCConfig, NominalMPC, TubeMPC, solve_qp
from safe_tube_env.dynamics import KinematicBicycle
from safe_tube_env.geometry import HPolytope
from safe_tube_env.provenance import with_provenance

W = (np.array([-0.02, -0.02, -0.02, -0.005]), np.array([0.02, 0.02, 0.02, 0.005]))


def problem(
    rng: np.random.Generator, cfg: MPCConfig, model: KinematicBicycle
) -> tuple[np.ndarray, np.ndarray, np.ndarray, HPolytope, np.ndarray | None]:
    """One random MPC problem (state, reference, region, optional target)."""
    n = cfg.horizon
    v = rng.uniform(4.0, 20.0)
    theta = rng.uniform(-np.pi, np.pi)
    delta = 0.0 if rng.random() < 0.5 else rng.uniform(-0.08, 0.08)
    ur = np.tile([0.0, delta], (n, 1))
    xr = [np.array([rng.uniform(-50, 50), rng.uniform(-50, 50), v, theta])]
    for k in range(n):
        xr.append(model.step(xr[-1], ur[k], cfg.dt))
    xr_a = np.array(xr)
    x = xr_a[0] + rng.normal(scale=[0.2, 0.2, 0.3, 0.03])
    c, s = np.cos(theta), np.sin(theta)
    rot = np.array([[c, -s], [s, c]])
    half = np.array([40.0, rng.uniform(2.6, 4.0)])
    A = np.vstack([rot.T, -rot.T])
    b = np.r_[half, half] + A @ (xr_a[0, :2] + rot @ [20.0, rng.uniform(-0.3, 0.3)])
    u_target = rng.uniform(cfg.u_lo, cfg.u_hi) if rng.random() < 0.5 else None
    return x, xr_a, ur, HPolytope(A, b), u_target


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--n", type=int, default=500, help="problems per controller")
    ap.add_argument("--reps", type=int, default=3, help="timed repetitions per QP (min taken)")
    ap.add_argument("--out", type=Path, default=Path(__file__).parent / "results" / "qp_solvers.md")
    args = ap.parse_args()
    cfg = MPCConfig()
    model = KinematicBicycle(cfg.wheelbase)
    rows = []
    for name, cls in (("nominal", NominalMPC), ("tube", TubeMPC)):
        rng = np.random.default_rng(0)
        mpc = cls(cfg)
        times: dict[str, list[float]] = {s: [] for s in SOLVERS}
        failures = dict.fromkeys(SOLVERS, 0)
        dev = dict.fromkeys(SOLVERS, 0.0)
        assembly, total, n_var, n_ineq = [], [], [], []
        n_ok = 0
        for _ in range(args.n):
            x, xr, ur, X, ut = problem(rng, cfg, model)
            mpc.reset()
            mpc.solve(x, xr, ur, X, W, u_target=ut)  # warm the tube cache (Z timed separately)
            t0 = time.perf_counter()
            sol = mpc.solve(x, xr, ur, X, W, u_target=ut)
            total.append(time.perf_counter() - t0)
            assembly.append(sol.timings["assembly_s"])
            if sol.status != "ok":
                continue
            n_ok += 1
            ws = mpc._ws  # the assembled QP of this problem
            n_var.append(ws.n_var)
            n_ineq.append(ws.n_ineq)
            z_ref = None
            for s in SOLVERS:
                best = np.inf
                res = None
                for _ in range(args.reps):
                    res = solve_qp(ws, s)
                    best = min(best, res.solve_s)
                assert res is not None
                if not res.found or res.x is None:
                    failures[s] += 1
                    continue
                times[s].append(best)
                if z_ref is None:
                    z_ref = res.x
                else:
                    dev[s] = max(dev[s], float(np.max(np.abs(res.x[:2] - z_ref[:2]))))
        for s in SOLVERS:
            t = np.array(times[s]) * 1e3
            rows.append((name, s, n_ok, failures[s], np.median(t), np.percentile(t, 99), dev[s]))
        a = np.array(assembly) * 1e3
        tt = np.array(total) * 1e3
        rows.append((name, "assembly", args.n, 0, np.median(a), np.percentile(a, 99), 0.0))
        rows.append(
            (name, "solve() total (daqp)", args.n, 0, np.median(tt), np.percentile(tt, 99), 0.0)
        )
        print(name, "QP size: vars", sorted(set(n_var)), "ineq", sorted(set(n_ineq)))
    lines = [
        "# QP backends for the MPC (benchmarks/qp_solvers.py)",
        "",
        f"{args.n} problems per controller (straight/curved references, random errors, lane-box",
        "free region, half in policy-target mode); every backend solves the same assembled QP;",
        f"time = min of {args.reps} calls through `qpsolvers.solve_qp` (its overhead included).",
        f"Machine: {platform.processor() or platform.machine()}, "
        f"OPENBLAS_NUM_THREADS={os.environ.get('OPENBLAS_NUM_THREADS', 'unset')}. "
        "Timings vary 30-50 % between runs here; compare within one run.",
        "",
        "| MPC | backend | QPs | failed | median ms | p99 ms | max |du0 - du0_daqp| |",
        "|---|---|---|---|---|---|---|",
    ]
    for name, s, n, f, med, p99, d in rows:
        lines.append(f"| {name} | {s} | {n} | {f} | {med:.3f} | {p99:.3f} | {d:.1e} |")
    lines.append("")
    args.out.write_text(with_provenance("\n".join(lines)))
    print("\n".join(lines))


if __name__ == "__main__":
    main()
