"""Figures of the paper's maneuvers: the curve overtake's speed, the overtake, the crossing.

One episode per scenario (paper noise) with the tube-MPC stack, the nominal MPC and the
``planner-oracle`` upper bound (:data:`safe_tube_env.evaluation.CONTROLLERS`), each the
scenario's own duration. Writes, under ``--out`` (default ``benchmarks/results/maneuvers``):

* ``velocity_curve.png``: true speed over time in the curve (the paper: about 15 m/s while
  passing the 6 m/s car, then up to the 20 m/s reference), with the time the target was passed;
* ``trajectory_overtake.png``: the ego's true and perceived paths on the straight road with the
  slow car (red) and the next-lane traffic (grey), positions marked every 2 s;
* ``distance_intersection.png``: perceived and true distance to the crossing car, with the
  3.5 m safe distance;
* ``maneuvers.md``: the numbers behind the figures (date and source fingerprint).

With ``--ablation N`` it instead runs the tube-MPC stack with the fixes of
``docs/maneuvers.md`` off (:data:`BEFORE`) and on (the defaults) on ``N`` seeds per scenario and
writes ``ablation.md`` (target passed, median time to pass, clear-road stalls, collisions).

With ``--tables DIR [DIR ...]`` it merges the ``episodes.jsonl`` of benchmark runs
(``benchmarks/nominal_vs_tube.py``) and writes ``results.md``: the tables of
:func:`safe_tube_env.evaluation.summarize` with the task metrics and the stall scan.

With ``--log SCENARIO SEED`` it prints the tube MPC's decisions per step instead (the
diagnosis of ``docs/maneuvers.md``): the true Frenet position and speed, the gap to the target,
the chosen plan's final offset ``d_T`` and speed ``v_T``, the planner's candidates per
rejection reason, and the filter's status and reason.

Usage::

    python benchmarks/maneuvers.py --log curve 882000 --noise none
    python benchmarks/maneuvers.py --out benchmarks/results/maneuvers
    python benchmarks/maneuvers.py --ablation 3 --noise paper
    python benchmarks/maneuvers.py --tables benchmarks/results/maneuvers/bench*
"""

from __future__ import annotations

import argparse
import datetime as dt
import os
import sys
from pathlib import Path
from typing import Any

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import gymnasium as gym
import numpy as np

import safe_tube_env  # noqa: F401  (registers the envs)
from safe_tube_env.agents import NominalMPCAgent, TubeMPCAgent
from safe_tube_env.evaluation import code_fingerprint
from safe_tube_env.evaluation_oracles import PlannerOracle
from safe_tube_env.liveness import CRAWL_SPEED, road_ahead_clear, stall_runs
from safe_tube_env.wrappers import ShieldConfig

BEFORE = ShieldConfig(
    plan_continuity=False,
    lane_change_backups=False,
    hold_beside_in_lane=False,
    nonnegative_speed=False,
)
"""The filter before the maneuver fixes (every switch of docs/maneuvers.md off)."""

LABELS = {"tube": "tube MPC", "nominal": "nominal MPC", "planner-oracle": "planner oracle"}
COLORS = {"tube": "tab:blue", "nominal": "tab:orange", "planner-oracle": "tab:gray"}


def record(
    scenario: str,
    controller: str,
    seed: int,
    noise: str = "paper",
    config: ShieldConfig | None = None,
) -> dict[str, Any]:
    """One episode of the scenario's own duration, with every car's true state per step.

    ``config`` is the tube MPC's filter configuration (default: the defaults).
    """
    env = gym.make("SafeTube-v0", scenario=scenario, noise=noise)
    obs, info = env.reset(seed=seed)
    base: Any = env.unwrapped
    if controller == "tube":
        agent: Any = TubeMPCAgent(env, config)
    elif controller == "nominal":
        agent = NominalMPCAgent(env)
    elif controller == "planner-oracle":
        agent = PlannerOracle(env)
    else:
        raise ValueError(f"controller must be one of {tuple(LABELS)}, got {controller!r}")
    ref = info["perception"].road.reference
    target = next(i for i, c in enumerate(base.true_traffic.cars) if c.spec.is_target)
    out: dict[str, list[Any]] = {
        k: [] for k in ("t", "true", "perceived", "v", "cars", "d_true", "d_perceived")
    }
    pass_time = None
    collision = False
    clear: list[bool] = []
    while True:
        action, _ = agent.predict(obs)
        obs, _, term, trunc, info = env.step(action)
        xt = np.asarray(info["true_state"], dtype=float)
        p = info["perception"]
        cars = base.true_traffic.states()  # evaluation reads the simulator's truth
        out["t"].append(float(info["time"]))
        out["true"].append(xt[:2].tolist())
        out["perceived"].append(np.asarray(p.ego[:2], dtype=float).tolist())
        out["v"].append(float(xt[2]))
        out["cars"].append(cars[:, :2].tolist())
        out["d_true"].append(float(info["target_distance"]))
        tgt = cars[target, :2]
        dp = float("inf")
        if p.obstacles:  # the perceived car nearest the true target
            near = min(p.obstacles, key=lambda o: float(np.hypot(*(o.state[:2] - tgt))))
            dp = float(np.hypot(*(near.state[:2] - p.ego[:2])))
        out["d_perceived"].append(dp)
        collision |= bool(info["collision"]) or bool(info["offroad"])
        clear.append(
            xt[2] >= CRAWL_SPEED
            or road_ahead_clear(
                xt,
                base.config.ego_length,
                base.config.ego_width,
                base.true_traffic.states(),
                base.true_traffic.sizes(),
                ref,
            )
        )
        if pass_time is None:
            s_e = float(ref.to_frenet(xt[:2])[0])
            s_t = float(ref.to_frenet(tgt)[0])
            if s_e > s_t + base.config.ego_length:
                pass_time = float(info["time"])
        if term or trunc:
            break
    env.close()
    rec: dict[str, Any] = {k: np.asarray(v, dtype=float) for k, v in out.items()}
    rec.update(pass_time=pass_time, collision=collision, target=target, seed=seed)
    rec["stalls"] = stall_runs(rec["t"], rec["v"], clear, float(base.dt))
    return rec


def log_decisions(scenario: str, seed: int, noise: str, every: int = 10) -> None:
    """Print the tube MPC's decisions every ``every`` steps and on every step not ``ok``."""
    env = gym.make("SafeTube-v0", scenario=scenario, noise=noise)
    obs, info = env.reset(seed=seed)
    base: Any = env.unwrapped
    agent = TubeMPCAgent(env)
    ref = info["perception"].road.reference
    target = next(i for i, c in enumerate(base.true_traffic.cars) if c.spec.is_target)
    k = 0
    while True:
        action, _ = agent.predict(obs)
        res = agent.last_result
        assert res is not None and res.plan is not None
        obs, _, term, trunc, info = env.step(action)
        if k % every == 0 or res.status != "ok":
            xt = info["true_state"]
            s, d = (float(z) for z in ref.to_frenet(np.asarray(xt[:2])))
            s_t = float(ref.to_frenet(base.true_traffic.states()[target, :2])[0])
            plan = res.plan
            counts = plan.candidates.counts() if plan.candidates is not None else {}
            rejected = {n: c for n, c in counts.items() if n != "ok" and c}
            print(
                f"t={info['time']:5.2f} s={s:6.1f} d={d:5.2f} v={xt[2]:5.2f} "
                f"target ahead {s_t - s:6.1f} m | plan d_T={plan.d[-1]:5.2f} "
                f"v_T={plan.s_dot[-1]:4.1f} ok={counts.get('ok', 0)} rejected={rejected} | "
                f"{res.status} {res.reason}"
            )
        k += 1
        if term or trunc:
            break
    env.close()


def ablation(out: Path, n_seeds: int, noise: str, seed0: int = 882000) -> str:
    """Tube MPC before (:data:`BEFORE`) and after the fixes, ``n_seeds`` seeds per scenario."""
    rows = [
        f"# Ablation of the maneuver fixes (tube MPC, noise {noise!r})",
        "",
        f"{dt.date.today().isoformat()}, sources {code_fingerprint()}; seeds "
        f"{seed0}..{seed0 + n_seeds - 1}, each scenario's own duration; "
        f"`python benchmarks/maneuvers.py --ablation {n_seeds} --noise {noise}`.",
        "",
        "| scenario | filter | passed | median time to pass s | episodes with a stall | "
        "collision or off-road |",
        "|---|---|---:|---:|---:|---:|",
    ]
    for scen in ("overtake", "curve", "intersection"):
        for name, cfg in (("before (switches off)", BEFORE), ("after (defaults)", None)):
            recs = [record(scen, "tube", seed0 + i, noise, cfg) for i in range(n_seeds)]
            times = [r["pass_time"] for r in recs if r["pass_time"] is not None]
            rows.append(
                f"| {scen} | {name} | {len(times)}/{n_seeds} | "
                f"{(f'{np.median(times):.1f}' if times else '-')} | "
                f"{sum(bool(r['stalls']) for r in recs)}/{n_seeds} | "
                f"{sum(bool(r['collision']) for r in recs)}/{n_seeds} |"
            )
            print(rows[-1], flush=True)
    text = "\n".join(rows) + "\n"
    (out / f"ablation_{noise}.md").write_text(text)
    return text


def _speed_summary(rec: dict[str, Any]) -> str:
    t, v = rec["t"], rec["v"]
    pt = rec["pass_time"]
    if pt is None:
        return f"target not passed, mean speed {v.mean():.1f} m/s, final {v[-1]:.1f} m/s"
    during = v[(t >= pt - 2.0) & (t <= pt)]
    return (
        f"passed at {pt:.2f} s at {np.interp(pt, t, v):.1f} m/s (mean {during.mean():.1f} m/s "
        f"over the 2 s before), final speed {v[-1]:.1f} m/s, max {v.max():.1f} m/s"
    )


def main(argv: list[str] | None = None) -> int:
    """Run the episodes and write the figures and ``maneuvers.md``."""
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", type=Path, default=Path("benchmarks/results/maneuvers"))
    ap.add_argument("--curve-seed", type=int, default=882000)
    ap.add_argument("--overtake-seed", type=int, default=882000)
    ap.add_argument("--intersection-seed", type=int, default=0)
    ap.add_argument(
        "--controllers", nargs="+", default=list(LABELS), choices=list(LABELS), help="rows"
    )
    ap.add_argument("--ablation", type=int, default=0, help="seeds per scenario (0: figures)")
    ap.add_argument("--noise", default="paper", help="noise preset of the ablation")
    ap.add_argument("--tables", nargs="+", type=Path, default=None, help="benchmark run dirs")
    ap.add_argument("--log", nargs=2, metavar=("SCENARIO", "SEED"), default=None)
    args = ap.parse_args(argv)
    if args.log:
        log_decisions(args.log[0], int(args.log[1]), args.noise)
        return 0
    if args.tables:
        from safe_tube_env.evaluation import load_records, summarize

        records = [r for d in args.tables for r in load_records(d / "episodes.jsonl")]
        codes = sorted({str(r["code"]) for r in records})
        wall = sum(float(r["wall_s"]) for r in records)
        header = (
            "# Maneuvers benchmark: task metrics\n\n"
            f"{dt.date.today().isoformat()}; {len(records)} episodes, each the scenario's own "
            f"duration, 1 worker, {wall / 60:.0f} min of episode wall time; sources "
            f"{', '.join(codes)}; runs: {', '.join(d.name for d in args.tables)}.\n\n"
        )
        args.out.mkdir(parents=True, exist_ok=True)
        (args.out / "results.md").write_text(header + summarize(records))
        print(header + summarize(records))
        return 0
    if args.ablation > 0:
        args.out.mkdir(parents=True, exist_ok=True)
        print(ablation(args.out, args.ablation, args.noise))
        return 0
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    args.out.mkdir(parents=True, exist_ok=True)
    lines = [
        "# Maneuvers (paper noise)",
        "",
        f"{dt.date.today().isoformat()}, sources {code_fingerprint()}; "
        "`python benchmarks/maneuvers.py`.",
        "",
    ]

    # curve: velocity profile
    fig, ax = plt.subplots(figsize=(8, 3.6))
    lines += [f"## Curve (seed {args.curve_seed})", ""]
    for c in args.controllers:
        rec = record("curve", c, args.curve_seed)
        ax.plot(rec["t"], rec["v"], color=COLORS[c], label=LABELS[c])
        if rec["pass_time"] is not None:
            ax.axvline(rec["pass_time"], color=COLORS[c], ls=":", lw=1)
        lines.append(f"* {LABELS[c]}: {_speed_summary(rec)}, collision {rec['collision']}")
    ax.axhline(6.0, color="tab:red", lw=1, ls="--", label="target car (6 m/s)")
    ax.axhline(20.0, color="k", lw=1, ls="--", label="reference (20 m/s)")
    ax.set_xlabel("t [s]")
    ax.set_ylabel("true speed [m/s]")
    ax.set_title("curve: overtaking the 6 m/s car (dotted: target passed)")
    ax.legend(fontsize=8, loc="lower right")
    fig.tight_layout()
    fig.savefig(args.out / "velocity_curve.png", dpi=110)
    plt.close(fig)

    # overtake: trajectory with the next-lane traffic
    lines += ["", f"## Overtake (seed {args.overtake_seed})", ""]
    rec = record("overtake", "tube", args.overtake_seed)
    lines.append(f"* tube MPC: {_speed_summary(rec)}, collision {rec['collision']}")
    fig, ax = plt.subplots(figsize=(12, 3.4))
    cars = rec["cars"]  # (T, n, 2)
    x_max = float(rec["true"][:, 0].max()) + 30.0
    for j in range(cars.shape[1]):
        col = "tab:red" if j == rec["target"] else "0.55"
        keep = cars[:, j, 0] <= x_max
        ax.plot(cars[keep, j, 0], cars[keep, j, 1], color=col, lw=1.2)
    ax.plot(rec["perceived"][:, 0], rec["perceived"][:, 1], color="purple", lw=0.8,
            label="perceived ego")  # fmt: skip
    ax.plot(rec["true"][:, 0], rec["true"][:, 1], color="tab:blue", lw=1.6, label="true ego")
    for k in range(0, len(rec["t"]), 40):  # every 2 s
        ax.plot(*rec["true"][k], "o", color="tab:blue", ms=4)
        ax.annotate(f"{rec['t'][k]:.0f}", rec["true"][k], fontsize=7, xytext=(0, -10),
                    textcoords="offset points", ha="center")  # fmt: skip
        for j in range(cars.shape[1]):
            if cars[k, j, 0] <= x_max:
                col = "tab:red" if j == rec["target"] else "0.55"
                ax.plot(*cars[k, j], "s", color=col, ms=4)
    for y in (-2.0, 2.0, 6.0):
        ax.axhline(y, color="k", lw=0.6, ls="--" if y == 2.0 else "-")
    ax.plot([], [], color="tab:red", label="slow car (8 m/s)")
    ax.plot([], [], color="0.55", label="next-lane traffic, parked car")
    ax.set_ylim(-3.5, 8.0)
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_title("overtake, tube MPC (markers every 2 s, labels in s)")
    ax.legend(fontsize=7, loc="upper left", ncol=4)
    fig.tight_layout()
    fig.savefig(args.out / "trajectory_overtake.png", dpi=110)
    plt.close(fig)

    # intersection: perceived and true distance to the crossing car
    lines += ["", f"## Intersection (seed {args.intersection_seed})", ""]
    fig, ax = plt.subplots(figsize=(8, 3.6))
    for c in [c for c in args.controllers if c != "planner-oracle"]:
        rec = record("intersection", c, args.intersection_seed)
        ax.plot(rec["t"], rec["d_true"], color=COLORS[c], label=f"{LABELS[c]}: true")
        ax.plot(rec["t"], rec["d_perceived"], "--", color=COLORS[c],
                label=f"{LABELS[c]}: perceived")  # fmt: skip
        lines.append(
            f"* {LABELS[c]}: min true distance {rec['d_true'].min():.2f} m, "
            f"{_speed_summary(rec).replace('passed', 'crossed')}, collision {rec['collision']}"
        )
    ax.axhline(3.5, color="k", lw=1, ls=":", label="3.5 m safe distance")
    ax.set_ylim(0.0, 45.0)
    ax.set_xlabel("t [s]")
    ax.set_ylabel("distance to the crossing car [m]")
    ax.set_title("intersection: perceived and true distance")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(args.out / "distance_intersection.png", dpi=110)
    plt.close(fig)

    lines.append("")
    (args.out / "maneuvers.md").write_text("\n".join(lines))
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())
