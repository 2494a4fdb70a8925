"""One benchmark episode: a scenario, a noise preset, a controller and a seed, run to a record.

:func:`run_episode` runs the full stack (or the paper's pipeline, or the planner oracle) in the
real env and returns a JSON-serializable record: safety, task and liveness metrics, step
statuses, tube containment, W coverage, loop times and, on request, the trajectory for figures.
"""

from __future__ import annotations

import math
import os
import time
from typing import Any

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np

from safe_tube_env.evaluation_oracles import PlannerOracle, oracle_heading_frame_table, target_xy
from safe_tube_env.provenance import code_fingerprint

__all__ = ["CONTROLLERS", "DEFAULT_MAX_STEPS", "run_episode"]

CONTROLLERS = (
    "nominal",
    "tube",
    "tube-oracle",
    "paper-nominal",
    "paper-tube",
    "planner-oracle",
)
"""Benchmark rows: the full stack (``nominal``, ``tube``, ``tube-oracle``: with the backup
layer); the paper's pipeline alone (``paper-*``: prediction, Frenet plan, IRIS, GP W and the
nominal or tube MPC, without the backup check and its continuation rules); and
``planner-oracle``, the upper bound of the task metrics: the same Frenet planner fed the true
ego and traffic states (no perception error), no shield (no backup check, no IRIS, no tube),
its plan tracked by the nominal MPC on the true state (EVALUATION ONLY)."""
DEFAULT_MAX_STEPS = 0  # steps per episode (0.05 s each); 0: the scenario's own duration


def run_episode(job: dict[str, Any]) -> dict[str, Any]:
    """Run one episode and return its record (JSON-serializable).

    ``job`` holds ``scenario``, ``noise``, ``controller`` and ``seed``, optionally ``max_steps``,
    ``trajectory`` and ``gp``: a :class:`~safe_tube_env.learning.GPConfig` for the shield's
    disturbance GP of the ``tube`` and ``paper-tube`` controllers (default: ``ShieldConfig``'s);
    the record then carries ``gp``, the fields that differ from the default's.
    """
    import gymnasium as gym

    import safe_tube_env  # noqa: F401  (registers the envs)
    from safe_tube_env.agents import NominalMPCAgent, TubeMPCAgent
    from safe_tube_env.control.mpc import error_in_tube
    from safe_tube_env.dynamics import KinematicBicycle
    from safe_tube_env.shield import PAPER_PIPELINE, replace_config
    from safe_tube_env.wrappers import ShieldConfig

    scenario, noise, controller, seed = (
        job["scenario"],
        job["noise"],
        job["controller"],
        job["seed"],
    )
    record_traj = bool(job.get("trajectory", False))
    env = gym.make("SafeTube-v0", scenario=scenario, noise=noise)
    base: Any = env.unwrapped
    obs, info = env.reset(seed=seed)
    gp_cfg = job.get("gp")
    gp_kw: dict[str, Any] = {} if gp_cfg is None else {"gp": gp_cfg}
    if gp_cfg is not None and controller not in ("tube", "paper-tube"):
        raise ValueError(f"job['gp'] is for the tube and paper-tube controllers, not {controller}")
    if controller == "nominal":
        agent: Any = NominalMPCAgent(env)
    elif controller == "tube":
        agent = TubeMPCAgent(env, ShieldConfig(**gp_kw))
    elif controller == "tube-oracle":
        agent = TubeMPCAgent(env, ShieldConfig(oracle_W=oracle_heading_frame_table(env)))
    elif controller in ("paper-nominal", "paper-tube"):
        cls = TubeMPCAgent if controller == "paper-tube" else NominalMPCAgent
        agent = cls(env, replace_config(PAPER_PIPELINE, **gp_kw))
    elif controller == "planner-oracle":
        agent = PlannerOracle(env)
    else:
        raise ValueError(f"controller must be one of {CONTROLLERS}, got {controller!r}")
    model = KinematicBicycle(float(base.config.wheelbase))
    t0 = time.perf_counter()
    n_steps = 0
    collision = offroad = False
    min_gap = float("inf")
    speeds: list[float] = []
    fallback = infeasible = continued = 0
    contained = checked = 0
    covered = cov_checked = 0
    timings: dict[str, list[float]] = {}
    pass_time: float | None = None
    from safe_tube_env.liveness import CRAWL_SPEED, road_ahead_clear, stall_runs

    live_t: list[float] = []
    live_v: list[float] = []
    live_clear: list[bool] = []
    traj: dict[str, list[Any]] = {
        k: [] for k in ("t", "perceived", "true", "target", "dist_true", "dist_perceived", "v")
    }
    traj["iris"] = []
    for k in ("status", "reason", "d_true", "d_perceived", "w_covered", "nearest_car", "ego_error"):
        traj[k] = []
    prev = None  # (result, perceived x, applied u)
    ref = info["perception"].road.reference
    max_steps = int(job.get("max_steps", DEFAULT_MAX_STEPS))
    n_budget = max_steps
    if n_budget <= 0:  # the scenario's own duration (the env truncates there)
        n_budget = math.ceil(base.spec_scenario.max_time / base.dt - 1e-9)
    for _ in range(n_budget):
        x_now = np.asarray(info["perception"].ego, dtype=float)
        step_covered: bool | None = None  # the last step's residual inside its W
        if prev is not None:
            res_p, x_p, u_p = prev
            sol = res_p.mpc
            if (
                agent.robust
                and sol is not None
                and res_p.status == "ok"
                and res_p.x_ref is not None
            ):
                checked += 1
                contained += error_in_tube(x_now, sol.xbar[1], sol.Z_local, res_p.x_ref[1, 3])
            pred = model.step(x_p, u_p, base.dt)
            moving = x_p[2] >= 0.5 and pred[2] > 0.0  # the filter's learning rule (crawling out)
            if agent.robust and res_p.W is not None and res_p.x_ref is not None and moving:
                r = x_now - pred
                r[3] = (r[3] + np.pi) % (2 * np.pi) - np.pi
                th = float(res_p.x_ref[0, 3])
                c, s = np.cos(th), np.sin(th)
                r_loc = np.array([c * r[0] + s * r[1], -s * r[0] + c * r[1], r[2], r[3]])
                cov_checked += 1
                inside = bool(np.all((r_loc >= res_p.W.lo - 1e-12) & (r_loc <= res_p.W.hi + 1e-12)))
                covered += inside
                step_covered = inside
        action, _ = agent.predict(obs)
        res = agent.last_result
        prev = (res, x_now, np.asarray(res.u, dtype=float).copy())
        for key, val in res.timings.items():
            timings.setdefault(key, []).append(float(val))
        fallback += res.status == "fallback"
        infeasible += res.status == "infeasible"
        continued += "continuation of the previous plan" in res.reason
        obs, _, term, trunc, info = env.step(action)
        n_steps += 1
        xt = info["true_state"]
        speeds.append(float(xt[2]))
        min_gap = min(min_gap, float(info["min_gap"]))
        collision |= bool(info["collision"])
        offroad |= bool(info["offroad"])
        tgt = target_xy(base)
        traffic = base.true_traffic  # evaluation reads the simulator's truth
        live_t.append(float(info["time"]))
        live_v.append(float(xt[2]))
        live_clear.append(
            float(xt[2]) >= CRAWL_SPEED  # only a crawling car's road needs the test
            or road_ahead_clear(
                xt,
                float(base.config.ego_length),
                float(base.config.ego_width),
                traffic.states(),
                traffic.sizes(),
                ref,
            )
        )
        if tgt is not None and pass_time is None:
            s_ego, _ = ref.to_frenet(np.asarray(xt[:2]))
            s_tgt, _ = ref.to_frenet(tgt)
            if float(s_ego) > float(s_tgt) + base.config.ego_length:
                pass_time = float(info["time"])
        if record_traj:
            p = info["perception"]
            traj["t"].append(float(info["time"]))
            traj["perceived"].append([float(v) for v in p.ego[:2]])
            traj["true"].append([float(v) for v in xt[:2]])
            traj["v"].append(float(xt[2]))
            traj["target"].append(None if tgt is None else [float(v) for v in tgt])
            traj["dist_true"].append(float(info["target_distance"]))
            dp = float("inf")
            if tgt is not None and p.obstacles:
                dists = [float(np.hypot(*(o.state[:2] - p.ego[:2]))) for o in p.obstacles]
                dp = min(dists, key=lambda d: abs(d - float(info["target_distance"])))
            traj["dist_perceived"].append(dp)
            if n_steps % 20 == 1 and res.iris_A.size:
                from safe_tube_env.geometry import HPolytope

                try:
                    verts = HPolytope(res.iris_A, res.iris_b).vertices()
                    traj["iris"].append(verts.tolist())
                except ValueError:
                    pass
            traj["status"].append(res.status)
            traj["reason"].append(res.reason)
            traj["d_true"].append(float(ref.to_frenet(np.asarray(xt[:2]))[1]))
            traj["d_perceived"].append(float(ref.to_frenet(np.asarray(p.ego[:2]))[1]))
            traj["w_covered"].append(step_covered)
            err = np.asarray(p.ego, dtype=float) - np.asarray(xt, dtype=float)
            err[3] = float(np.angle(np.exp(1j * err[3])))
            traj["ego_error"].append([float(e) for e in err])
            others = traffic.states()
            if len(others):
                dist = np.hypot(others[:, 0] - xt[0], others[:, 1] - xt[1])
                j = int(np.argmin(dist))
                traj["nearest_car"].append([float(dist[j]), float(others[j, 2])])
            else:
                traj["nearest_car"].append(None)
        if term or trunc:
            break
    wall = time.perf_counter() - t0
    env.close()
    runs = stall_runs(live_t, live_v, live_clear, float(base.dt))
    slow_clear = [v < CRAWL_SPEED and c for v, c in zip(live_v, live_clear, strict=True)]
    duration = float(live_t[-1]) if live_t else 0.0
    rec: dict[str, Any] = {
        "scenario": scenario,
        "noise": noise,
        "controller": controller,
        "seed": seed,
        "max_steps": max_steps,
        "steps": n_steps,
        "collision": collision,
        "offroad": offroad,
        "min_gap": min_gap,
        "mean_speed": float(np.mean(speeds)) if speeds else 0.0,
        "pass_time": pass_time,
        "passed": pass_time is not None,
        "duration_s": duration,
        "clear_standstill_s": float(base.dt) * sum(slow_clear),
        "stall_runs": [[a, b] for a, b in runs],
        "ended_stalled": bool(runs) and runs[-1][1] >= duration - 1e-6,
        "fallback_steps": fallback,
        "infeasible_steps": infeasible,
        "continuation_steps": continued,
        "w_outside_steps": cov_checked - covered,
        "containment": contained / checked if checked else None,
        "coverage": covered / cov_checked if cov_checked else None,
        "timing_ms": {k: 1e3 * float(np.median(v)) for k, v in timings.items()},
        "timing_p99_ms": 1e3 * float(np.percentile(timings.get("total", [0.0]), 99)),
        "step_ms": [round(1e3 * t, 4) for t in timings.get("total", [])],  # pooled stats
        "wall_s": wall,
        "code": code_fingerprint(),
    }
    if gp_cfg is not None:
        rec["gp"] = _gp_changes(gp_cfg)
    if record_traj:
        shield = getattr(agent, "filter", None)
        acc = getattr(getattr(shield, "config", None), "sensor_accuracy", None)
        traj["sensor_accuracy"] = [] if acc is None else [float(a) for a in acc]
        rec["trajectory"] = traj
    return rec


def _gp_changes(gp: Any) -> dict[str, Any]:
    """The fields of a GPConfig that differ from the shield's default, JSON-serializable."""
    import dataclasses

    from safe_tube_env.shield.config import SHIELD_GP

    out: dict[str, Any] = {}
    for f in dataclasses.fields(gp):
        val = getattr(gp, f.name)
        if val != getattr(SHIELD_GP, f.name):
            out[f.name] = list(val) if isinstance(val, tuple) else val
    return out
