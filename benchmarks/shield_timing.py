"""Time per component of one shield step, and the QP time of every solver backend.

Runs ``TubeMPCShield`` (tube, GP-learned W) around a scripted, mildly aggressive policy (full
throttle with a slow steering sine) on the three paper scenarios and reports the median and p99
of each component (prediction, planning, IRIS, GP, Z, QP assembly, QP solve, backup check) and of
the whole step. Every MPC problem the shield solved is recorded and re-solved, in the same run,
with each qpsolvers backend (DAQP, proxsuite cold start, OSQP, Clarabel) through a fresh MPC of
the same configuration: the QP solve time per backend on the same problems and the agreement of
the applied input with DAQP's. Last, the step time with the plan rescue on and off
(``ShieldConfig.plan_rescue``) and with one time-invariant IRIS region against the
time-windowed faces (``ShieldConfig.iris_windows``), the two runs of each scenario and seed
back to back in this run.

All component statistics are pooled over every step of the run (median, p99 and max of the
per-step times). In the same run, the step time of ``highway-fast-v0`` with continuous actions
(random actions, seeded) is measured, and the shield's median step is reported as a share of it.

Usage::

    python benchmarks/shield_timing.py [--steps 300] [--seeds 2] [--highway-steps 300]
"""

from __future__ import annotations

import argparse
import os
import time
from pathlib import Path
from typing import Any

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import gymnasium as gym
import numpy as np

import safe_tube_env  # noqa: F401
from safe_tube_env.control.mpc import MPCConfig, TubeMPC
from safe_tube_env.provenance import with_provenance
from safe_tube_env.shield.candidate import StepSolver
from safe_tube_env.shield.types import FreeRegion
from safe_tube_env.wrappers import ShieldConfig, TubeMPCShield

COMPONENTS = (
    "prediction",
    "planning",
    "iris",
    "gp",
    "z",
    "qp_assembly",
    "qp_solve",
    "backup",
    "total",
)


def config_cost(
    steps: int, seeds: int, name: str, values: tuple[Any, Any], count: tuple[str, str] | None
) -> list[str]:
    """Shield step time with one ``ShieldConfig`` field at two values, same policy, same run.

    Each (scenario, seed) runs with both values, back to back (the order alternates, after an
    untimed warm-up episode). After the first step the two configurations decide differently,
    the two episodes differ, so the rows compare the cost per step of the two configurations on
    the same episode starts, not on the same steps. ``count``: (label, substring of the
    shield's reason) of the steps to count under the second value.
    """
    times: list[list[float]] = [[], []]
    counted = 0
    warm = TubeMPCShield(gym.make("SafeTube-v0", scenario="overtake", noise="paper"))
    warm.reset(seed=0)
    for _ in range(50):  # compiled kernels and solver set-up are not timed
        warm.step(np.array([1.0, 0.0], dtype=np.float32))
    warm.close()
    pair = 0
    for scen in ("overtake", "intersection", "curve"):
        for seed in range(seeds):
            pair += 1
            for i in (0, 1) if pair % 2 else (1, 0):  # alternate the order
                env = TubeMPCShield(
                    gym.make("SafeTube-v0", scenario=scen, noise="paper"),
                    config=ShieldConfig(**{name: values[i]}),
                )
                env.reset(seed=seed)
                for k in range(steps):
                    a = np.array([1.0, 0.3 * np.sin(0.05 * k)], dtype=np.float32)
                    _, _, term, trunc, info = env.step(a)
                    sh = info["shield"]
                    times[i].append(1e3 * float(sh["timings"].get("total", 0.0)))
                    counted += i == 1 and count is not None and count[1] in sh["reason"]
                    if term or trunc:
                        break
                env.close()
    a0, a1 = np.asarray(times[0]), np.asarray(times[1])
    note = f"; {counted} steps {count[0]}" if count is not None else ""
    return [
        f"## {name}: step time at {values[0]!r} and {values[1]!r} (same run, back to back)",
        "",
        f"{len(a0)} / {len(a1)} steps{note}.",
        "",
        f"| {name} | median ms | p99 ms (pooled) | max ms | mean ms |",
        "|---|---:|---:|---:|---:|",
        f"| {values[0]!r} | {np.median(a0):.3f} | {np.percentile(a0, 99):.3f} | {a0.max():.3f} "
        f"| {a0.mean():.3f} |",
        f"| {values[1]!r} | {np.median(a1):.3f} | {np.percentile(a1, 99):.3f} | {a1.max():.3f} "
        f"| {a1.mean():.3f} |",
        "",
        f"Ratio {values[1]!r} / {values[0]!r}: median {np.median(a1) / np.median(a0):.3f}, "
        f"p99 {np.percentile(a1, 99) / np.percentile(a0, 99):.3f}, "
        f"mean {a1.mean() / a0.mean():.3f}.",
        "",
    ]


def highway_fast_step_ms(steps: int, seed: int = 0) -> np.ndarray:
    """Per-step wall time (ms) of ``highway-fast-v0`` with continuous actions, random actions."""
    import highway_env  # noqa: F401  (registers the highway envs)

    env = gym.make("highway-fast-v0", config={"action": {"type": "ContinuousAction"}})
    env.reset(seed=seed)
    env.action_space.seed(seed)
    out = []
    for _ in range(steps):
        a = env.action_space.sample()
        t0 = time.perf_counter()
        _, _, term, trunc, _ = env.step(a)
        out.append(1e3 * (time.perf_counter() - t0))
        if term or trunc:
            env.reset()
    env.close()
    return np.asarray(out)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--steps", type=int, default=300)
    ap.add_argument("--seeds", type=int, default=2)
    ap.add_argument("--highway-steps", type=int, default=300, help="highway-fast-v0 steps")
    ap.add_argument("--out", type=Path, default=Path("benchmarks/results/shield_timing.md"))
    args = ap.parse_args()
    from safe_tube_env.evaluation import provenance

    load_start = os.getloadavg()[0]

    problems: list[tuple[Any, ...]] = []
    orig = StepSolver.solve

    def recording(
        self: StepSolver,
        x_ref: Any,
        target: Any = None,
        terminal: bool = False,
        region: Any = None,
    ) -> Any:
        X_c = self.region if region is None else region
        problems.append((self.setup.mpc, self.x.copy(), x_ref.copy(), X_c, self.W, target))
        return orig(self, x_ref, target, terminal, region)

    StepSolver.solve = recording  # type: ignore[method-assign]
    times: dict[str, list[float]] = {k: [] for k in COMPONENTS}
    statuses: dict[str, int] = {}
    for scen in ("overtake", "intersection", "curve"):
        for seed in range(args.seeds):
            env = TubeMPCShield(gym.make("SafeTube-v0", scenario=scen, noise="paper"))
            env.reset(seed=seed)
            for k in range(args.steps):
                a = np.array([1.0, 0.3 * np.sin(0.05 * k)], dtype=np.float32)
                _, _, term, trunc, info = env.step(a)
                sh = info["shield"]
                statuses[sh["status"]] = statuses.get(sh["status"], 0) + 1
                for c in COMPONENTS:
                    times[c].append(1e3 * float(sh["timings"].get(c, 0.0)))
                if term or trunc:
                    break
    StepSolver.solve = orig  # type: ignore[method-assign]
    hw = highway_fast_step_ms(args.highway_steps)

    lines = [
        "# Shield step timing (tube MPC, GP-learned W, paper noise)",
        "",
        f"{len(times['total'])} shield steps over overtake/intersection/curve "
        f"x {args.seeds} seeds; "
        f"statuses {statuses}. OPENBLAS_NUM_THREADS=1, 2-core machine (other jobs may run: "
        f"load average {load_start:.1f} at the start, {os.getloadavg()[0]:.1f} after the "
        f"timed steps). {provenance()}.",
        "",
        "Statistics pooled over all steps (not per episode).",
        "",
        "| component | median ms | p99 ms (pooled) | max ms | mean ms |",
        "|---|---:|---:|---:|---:|",
    ]
    for c in COMPONENTS:
        v = np.asarray(times[c])
        lines.append(
            f"| {c} | {np.median(v):.3f} | {np.percentile(v, 99):.3f} | {v.max():.3f} "
            f"| {v.mean():.3f} |"
        )
    tot = np.asarray(times["total"])
    lines += [
        f"| highway-fast-v0 step (continuous actions, random, {len(hw)} steps) "
        f"| {np.median(hw):.3f} | {np.percentile(hw, 99):.3f} | {hw.max():.3f} "
        f"| {hw.mean():.3f} |",
        "",
        f"Goal: total median <= 2 ms, p99 <= 5 ms pooled, and <= 0.065 of a highway-fast-v0 "
        f"step. Measured: median {np.median(tot):.2f} ms, p99 {np.percentile(tot, 99):.2f} ms, "
        f"max {tot.max():.2f} ms; shield median / highway-fast-v0 median step = "
        f"{np.median(tot) / np.median(hw):.3f} ({np.median(hw):.2f} ms).",
        "",
    ]

    print("\n".join(lines), flush=True)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(with_provenance("\n".join(lines) + "\n"))

    # --- every backend on the same recorded problems
    rng = np.random.default_rng(0)
    idx = rng.choice(len(problems), size=min(400, len(problems)), replace=False)
    from safe_tube_env.control.mpc import inputs_from_states

    solvers = ("daqp", "proxqp", "osqp", "clarabel")
    from tqdm import tqdm

    def resolve(s: str, which: Any) -> dict[str, Any]:
        out: dict[str, Any] = {"t": [], "u": [], "ok": 0}
        mpcs: dict[Any, TubeMPC] = {}
        for i in tqdm(which, desc=f"re-solve with {s}", unit="QP"):
            cfg, x, x_ref, X_c, W, target = problems[i]
            mcfg = MPCConfig(**{**cfg.__dict__, "solver": s})
            if id(cfg) not in mpcs:
                mpcs[id(cfg)] = TubeMPC(mcfg)
            m = mpcs[id(cfg)]
            m.reset()
            u_ref = inputs_from_states(x_ref, mcfg.dt, mcfg.wheelbase)
            u_ref = np.clip(u_ref, mcfg.u_lo, mcfg.u_hi)
            if isinstance(X_c, FreeRegion):
                sol = m.solve(
                    x,
                    x_ref,
                    u_ref,
                    X_c.polytope,
                    W=W,
                    u_target=target,
                    face_steps=X_c.face_steps,
                )
            else:
                sol = m.solve(x, x_ref, u_ref, X_c, W=W, u_target=target)
            out["t"].append(1e3 * sol.timings.get("solve_s", np.nan))
            out["u"].append(sol.u if sol.status == "ok" else None)
            out["ok"] += sol.status == "ok"
        return out

    # DAQP (exact active set) sorts the sample into feasible and infeasible QPs; every backend
    # is timed on the feasible ones, and on a few infeasible ones (time to give up)
    first = resolve("daqp", idx)
    feas = np.array([i for i, u in zip(idx, first["u"], strict=True) if u is not None])
    infeas = np.array([i for i, u in zip(idx, first["u"], strict=True) if u is None])[:5]
    res = {s: resolve(s, feas) for s in solvers}
    bad = {s: resolve(s, infeas) for s in solvers}
    lines += [
        f"## QP solve time per backend, the same recorded shield QPs ({len(idx)} sampled: "
        f"{len(feas)} feasible, {len(idx) - len(feas)} infeasible by DAQP)",
        "",
        "| backend | solved (feasible QPs) | median ms | p99 ms "
        "| max abs diff of applied u vs DAQP (both solved) "
        f"| time to give up on {len(infeas)} infeasible QPs, median / max ms |",
        "|---|---:|---:|---:|---:|---:|",
    ]
    for s in solvers:
        t = np.asarray(res[s]["t"])
        diffs = [
            float(np.max(np.abs(a - b)))
            for a, b in zip(res[s]["u"], res["daqp"]["u"], strict=True)
            if a is not None and b is not None
        ]
        tb = np.asarray(bad[s]["t"]) if bad[s]["t"] else np.array([np.nan])
        lines.append(
            f"| {s} | {res[s]['ok']}/{len(feas)} | {np.median(t):.3f} "
            f"| {np.percentile(t, 99):.3f} | "
            f"{(max(diffs) if diffs else float('nan')):.2e} "
            f"| {np.median(tb):.1f} / {np.max(tb):.1f} |"
        )
    lines += [
        "",
        *config_cost(
            args.steps,
            args.seeds,
            "plan_rescue",
            (False, True),
            ("rescued (tracking the plan)", "tracking the plan"),
        ),
        *config_cost(
            args.steps, args.seeds, "iris_windows", ((), ShieldConfig().iris_windows), None
        ),
    ]
    text = "\n".join(lines) + "\n"
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(with_provenance(text))
    print(text)


if __name__ == "__main__":
    t0 = time.perf_counter()
    main()
    print(f"wall {time.perf_counter() - t0:.0f} s")
