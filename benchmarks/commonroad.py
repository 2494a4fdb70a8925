"""The stack and the shield on recorded CommonRoad traffic (``safe-tube bench commonroad``).

Every scenario file of ``tests/data/commonroad/`` runs with six controllers: the full-stack
``TubeMPCAgent`` and ``NominalMPCAgent``, ``TubeMPCShield`` around a uniform-random and a
full-throttle (straight wheel) policy, and the two policies unshielded (for contrast), each with
``--seeds`` noise seeds. One JSON record per episode is appended to ``episodes.jsonl`` as it
finishes (a rerun skips the episodes already there for the same package sources), and
``results.md`` holds the table.

Prediction soundness against real drivers: every 0.1 s the prediction
(:func:`safe_tube_env.prediction.predict`) is made from the episode's perception, with the
widened traffic model the controllers use here
(:data:`~safe_tube_env.envs.commonroad_scenario.RECORDED_TRAFFIC_PREDICTION`) and with the
shield's default model; each recorded road user's *true* footprint at every env step of
``[t + (k-1) 0.1, t + k 0.1]`` (k = 1..5) must lie inside one polygon of that road user's step-k
occupancy (its four corners in one convex polygon: then the whole footprint is). A car-step is
*checked* when at least one earlier prediction covers it, and *violated* when any does not
contain it; the table reports violated / checked per scenario.

Usage::

    python benchmarks/commonroad.py --seeds 5 --noise paper
"""

from __future__ import annotations

import argparse
import datetime
import json
import sys
import time
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

import safe_tube_env  # noqa: F401  (registers SafeTube-v0)
from safe_tube_env.agents import NominalMPCAgent, TubeMPCAgent
from safe_tube_env.envs.commonroad_scenario import RECORDED_TRAFFIC_PREDICTION
from safe_tube_env.evaluation import code_fingerprint
from safe_tube_env.geometry.shapes import rectangle_corners
from safe_tube_env.prediction import PredictionConfig, predict
from safe_tube_env.shield import SafetyFilter, ShieldConfig
from safe_tube_env.wrappers import TubeMPCShield

ROOT = Path(__file__).resolve().parent.parent
DATA = ROOT / "tests" / "data" / "commonroad"
RESULTS = Path(__file__).resolve().parent / "results" / "commonroad"
CONTROLLERS = (
    "tube_agent",
    "nominal_agent",
    "shield_random",
    "shield_throttle",
    "random",
    "throttle",
)
PRED_DT, PRED_STEPS = 0.1, 5


def scenario_files() -> list[Path]:
    """The CommonRoad files shipped with the tests, sorted."""
    files = sorted(DATA.glob("*.xml"))
    if not files:
        raise FileNotFoundError(f"no CommonRoad files in {DATA}")
    return files


def _inside_convex(pts: np.ndarray, poly: np.ndarray, tol: float = 1e-9) -> bool:
    edge = np.roll(poly, -1, axis=0) - poly
    normal = np.stack((edge[:, 1], -edge[:, 0]), axis=-1)
    normal /= np.linalg.norm(normal, axis=-1, keepdims=True)
    dist = pts @ normal.T - np.einsum("ed,ed->e", poly, normal)
    return bool(np.all(dist <= tol))


class SoundnessMonitor:
    """Checks recorded road users against the occupancy predicted 0.1..0.5 s earlier."""

    def __init__(self, base: Any, config: PredictionConfig) -> None:
        self.base = base
        self.config = config
        self.every = round(PRED_DT / base.dt)
        self.pending: list[tuple[int, dict[int, np.ndarray]]] = []  # (step made, user -> polys)
        self.checked = 0
        self.violated = 0
        self.violations: list[dict[str, Any]] = []

    def observe(self, step: int, info: dict[str, Any]) -> None:
        """Check the current true footprints, then predict from the current perception."""
        base = self.base
        traffic = base.true_traffic
        states = traffic.states()
        sizes = traffic.sizes()
        present = traffic.present(traffic.n)
        for i in np.flatnonzero(present).tolist():
            fp = rectangle_corners(states[i, :2], states[i, 3], sizes[i, 0], sizes[i, 1])
            covered = False
            bad = False
            for made, polys in self.pending:
                if i not in polys:
                    continue
                lag = (step - made) * base.dt
                q = lag / PRED_DT
                if abs(q - round(q)) < 1e-9:  # an end of two steps: both cover it
                    ks = [k for k in (round(q), round(q) + 1) if 1 <= k <= PRED_STEPS]
                else:
                    ks = [k for k in (int(np.ceil(q)),) if 1 <= k <= PRED_STEPS]
                for k in ks:
                    covered = True
                    if not any(_inside_convex(fp, p) for p in polys[i][k - 1]):
                        bad = True
            if covered:
                self.checked += 1
                if bad:
                    self.violated += 1
                    if len(self.violations) < 20:
                        self.violations.append(
                            {"time": round(info["time"], 3), "user": int(traffic.users[i].id)}
                        )
        self.pending = [(m, p) for m, p in self.pending if (step - m) * base.dt < 0.5 + 1e-9]
        if step % self.every:
            return
        perception = info["perception"]
        ego = info["true_state"]
        dist = np.hypot(states[:, 0] - ego[0], states[:, 1] - ego[1])
        seen = np.flatnonzero(dist <= base.config.sensor_range).tolist()
        if len(seen) != len(perception.obstacles):
            raise RuntimeError("perceived obstacles do not match the road users in range")
        occ = predict(perception.obstacles, PRED_DT * PRED_STEPS, PRED_DT, self.config)
        polys = {i: occ.of_obstacle(j) for j, i in enumerate(seen) if present[i]}
        self.pending.append((step, polys))


def run_episode(path: Path, controller: str, seed: int, noise: str) -> dict[str, Any]:
    """One episode; returns its JSON record."""
    base_env = gym.make("SafeTube-v0", scenario="commonroad", scenario_file=path, noise=noise)
    env: Any = base_env
    agent: TubeMPCAgent | NominalMPCAgent | None = None
    cfg = ShieldConfig(prediction=RECORDED_TRAFFIC_PREDICTION)
    if controller.startswith("shield_"):
        env = TubeMPCShield(base_env, config=cfg)
    elif controller == "tube_agent":
        agent = TubeMPCAgent(base_env, config=cfg)
    elif controller == "nominal_agent":
        agent = NominalMPCAgent(base_env, config=cfg)
    base: Any = base_env.unwrapped
    default_filter = SafetyFilter(
        ShieldConfig(),
        dt=float(base.dt),
        wheelbase=float(base.config.wheelbase),
        u_low=base.action_scale.low,
        u_high=base.action_scale.high,
    )
    monitor = SoundnessMonitor(base, RECORDED_TRAFFIC_PREDICTION)
    monitor_default = SoundnessMonitor(base, default_filter.prediction_config)
    rng = np.random.default_rng(10_000 + seed)
    t0 = time.perf_counter()
    obs, info = env.reset(seed=seed)
    monitor.observe(0, info)
    monitor_default.observe(0, info)
    step = 0
    speeds = []
    interventions = 0
    statuses: dict[str, int] = {}
    term = trunc = False
    while not (term or trunc):
        if agent is not None:
            action, _ = agent.predict(obs)
        elif controller.endswith("random"):
            action = rng.uniform(-1.0, 1.0, 2).astype(np.float32)
        else:
            action = np.array([1.0, 0.0], dtype=np.float32)
        obs, _, term, trunc, info = env.step(action)
        step += 1
        monitor.observe(step, info)
        monitor_default.observe(step, info)
        speeds.append(float(info["true_state"][2]))
        if "shield" in info:
            interventions += bool(info["shield"]["intervened"])
            st = str(info["shield"]["status"])
            statuses[st] = statuses.get(st, 0) + 1
    goal = base._goal
    ep = base.commonroad
    return {
        "scenario_file": path.name,
        "benchmark_id": ep.scenario.benchmark_id,
        "tags": list(ep.scenario.tags),
        "controller": controller,
        "seed": seed,
        "noise": noise,
        "steps": step,
        "time": round(float(info["time"]), 4),
        "collision": bool(info["collision"]),
        "at_fault": bool(info.get("at_fault", False)),
        "offroad": bool(info["offroad"]),
        "goal_reached": goal.reached_at is not None,
        "goal_in_interval": goal.reached_in_interval_at is not None,
        "time_to_goal": (
            None
            if goal.reached_in_interval_at is None
            else goal.reached_in_interval_at * ep.time_step_size
        ),
        "mean_speed": float(np.mean(speeds)) if speeds else 0.0,
        "end_of_recording": bool(info.get("end_of_recording", False)),
        "pred_checked": monitor.checked,
        "pred_violated": monitor.violated,
        "pred_violations": monitor.violations,
        "pred_default_checked": monitor_default.checked,
        "pred_default_violated": monitor_default.violated,
        "pred_default_violations": monitor_default.violations,
        "interventions": interventions,
        "statuses": statuses,
        "wall_s": round(time.perf_counter() - t0, 2),
        "code": code_fingerprint(),
        "date": datetime.date.today().isoformat(),
    }


def _key(r: dict[str, Any]) -> tuple[str, str, int, str]:
    return (r["scenario_file"], r["controller"], int(r["seed"]), r["noise"])


def load_records(path: Path) -> list[dict[str, Any]]:
    """Records in the JSONL file (a truncated last line is skipped)."""
    if not path.exists():
        return []
    out = []
    for line in path.read_text().splitlines():
        try:
            out.append(json.loads(line))
        except json.JSONDecodeError:
            continue
    return out


def summarize(records: list[dict[str, Any]]) -> str:
    """Markdown table: one row per scenario file and controller."""
    rows = [
        "| scenario | controller | n | at-fault coll. | other coll. | off-road | goal in interval "
        "| goal at all | time to goal in interval s | mean speed m/s | pred. violations / checked "
        "(widened) | (default model) |",
        "|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    files = sorted({r["scenario_file"] for r in records})
    for f in files:
        for c in CONTROLLERS:
            rs = [r for r in records if r["scenario_file"] == f and r["controller"] == c]
            if not rs:
                continue
            n = len(rs)
            fault = sum(r["collision"] and r["at_fault"] for r in rs)
            other = sum(r["collision"] and not r["at_fault"] for r in rs)
            ttg = [r["time_to_goal"] for r in rs if r["time_to_goal"] is not None]
            chk = sum(r["pred_checked"] for r in rs)
            vio = sum(r["pred_violated"] for r in rs)
            chk0 = sum(r["pred_default_checked"] for r in rs)
            vio0 = sum(r["pred_default_violated"] for r in rs)
            ttg_s = f"{np.mean(ttg):.2f}" if ttg else "-"
            speed = np.mean([r["mean_speed"] for r in rs])
            rows.append(
                f"| {rs[0]['benchmark_id']} | {c} | {n} | {fault} | {other} "
                f"| {sum(r['offroad'] for r in rs)} | {sum(r['goal_in_interval'] for r in rs)} "
                f"| {sum(r['goal_reached'] for r in rs)} | {ttg_s} | {speed:.1f} "
                f"| {vio} / {chk} ({100.0 * vio / max(chk, 1):.2f} %) "
                f"| {vio0} / {chk0} ({100.0 * vio0 / max(chk0, 1):.2f} %) |"
            )
    return "\n".join(rows)


def main(argv: list[str] | None = None, prog: str | None = None) -> int:
    """Run the sweep (resumable) and write ``results.md``."""
    ap = argparse.ArgumentParser(prog=prog, description=__doc__.split("\n")[0])
    ap.add_argument("--seeds", type=int, default=5, help="noise seeds per file and controller")
    ap.add_argument("--noise", default="paper", choices=("none", "paper", "strong", "extreme"))
    ap.add_argument("--out", type=Path, default=RESULTS)
    ap.add_argument("--files", nargs="*", default=None, help="scenario file names (default all)")
    ap.add_argument("--controllers", nargs="*", default=list(CONTROLLERS), choices=CONTROLLERS)
    ap.add_argument(
        "--report-only", action="store_true", help="write results.md from the records, run none"
    )
    args = ap.parse_args(argv)
    out: Path = args.out
    out.mkdir(parents=True, exist_ok=True)
    path = out / "episodes.jsonl"
    code = code_fingerprint()
    records = [r for r in load_records(path) if r.get("code") == code]
    done = {_key(r) for r in records}
    files = [f for f in scenario_files() if args.files is None or f.name in args.files]
    with path.open("a") as fh:
        for seed in range(0 if args.report_only else args.seeds):
            for f in files:
                for c in args.controllers:
                    if (f.name, c, seed, args.noise) in done:
                        continue
                    rec = run_episode(f, c, seed, args.noise)
                    fh.write(json.dumps(rec) + "\n")
                    fh.flush()
                    records.append(rec)
                    print(
                        f"{f.name} {c} seed {seed}: coll {rec['collision']} "
                        f"(fault {rec['at_fault']}) off {rec['offroad']} goal "
                        f"{rec['goal_in_interval']}/{rec['goal_reached']} "
                        f"pred {rec['pred_violated']}/{rec['pred_checked']} {rec['wall_s']} s",
                        flush=True,
                    )
    seeds = sorted({int(r["seed"]) for r in records})
    wall = sum(float(r["wall_s"]) for r in records)
    header = (
        f"# CommonRoad benchmark\n\nDate {datetime.date.today().isoformat()}, code {code}, "
        f"noise {args.noise}, {len(seeds)} seeds per file and controller "
        f"({seeds[0] if seeds else '-'}..{seeds[-1] if seeds else '-'}), "
        f"{len(records)} episodes, {wall:.0f} s of episode wall time.\n\n"
    )
    (out / "results.md").write_text(header + summarize(records) + "\n")
    print(summarize(records))
    return 0


if __name__ == "__main__":
    sys.exit(main())
