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
import functools
import json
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

SCENARIOS = ("overtake", "intersection", "curve")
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
NOISES = ("paper", "strong", "extreme")


# ----------------------------------------------------------------------------- provenance
@functools.lru_cache(maxsize=1)
def code_fingerprint() -> str:
    """SHA-256 (first 12 hex digits) of the package's Python sources, to tie results to code.

    Computed once per process (at the first call, normally right after import), so that
    records of a long run carry the sources the process runs even if files are edited
    meanwhile.
    """
    import hashlib

    import safe_tube_env

    root = Path(safe_tube_env.__file__).parent
    h = hashlib.sha256()
    for f in sorted(root.rglob("*.py")):
        h.update(str(f.relative_to(root)).encode())
        h.update(f.read_bytes())
    return h.hexdigest()[:12]


def provenance() -> str:
    """``"sources <fingerprint>, measured <UTC date and time>"``: the line results files carry."""
    import datetime

    now = datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%d %H:%M UTC")
    return f"sources `{code_fingerprint()}`, measured {now}"


def pooled_step_times(records: list[dict[str, Any]]) -> np.ndarray | None:
    """Every per-step loop time (ms) of the records, pooled; None if a record lacks them.

    Records written before the per-step times were kept (no ``step_ms``) cannot be pooled,
    and a table built from them says so instead of showing a median of per-episode p99s.
    """
    if not records or any("step_ms" not in r for r in records):
        return None
    return np.asarray([t for r in records for t in r["step_ms"]], dtype=float)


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


# ----------------------------------------------------------------------------- one episode
def oracle_heading_frame_table(
    env: Any, v_max: float | None = None, v_step: float = 2.5, frame_tilt: float = 0.25
) -> tuple[tuple[float, ...], ...]:
    """EVALUATION ONLY: the true bound of the perceived residual, heading frame, speed-banded.

    Same decomposition as :func:`safe_tube_env.envs.safe_tube_env.oracle_residual_bound` (plant
    mismatch, perception-error sensitivity and the change of the error), but the position part
    ``R(theta) D`` is expressed in the frame of the MPC's reference heading, which lies within
    ``frame_tilt`` rad of the perceived heading ``theta + n_theta``: the longitudinal and
    lateral halfwidths are the maxima of ``|R(phi - n_theta) D|`` componentwise over
    ``phi in [-frame_tilt, frame_tilt]`` (the rotation of ``D`` by ``-n_theta`` is exact, the
    tilt is sampled on 9 angles and the maxima inflated by 2 %). Row ``j`` bounds the residual
    for true speeds in the band ``[v_hi_{j-1}, v_hi_j]`` (``v_hi_{-1} = 0``). The speed residual
    of transitions whose nominal prediction stops at ``v = 0`` (braking while standing) is left
    out: the filter does not learn from them either (a standing car's perceived speed is its
    perception error, not a disturbance of the motion).

    Returns
    -------
    tuple of rows ``(v_hi, h_lon, h_lat, h_v, h_theta)`` (m/s, m, m, m/s, rad per step)
    """
    from safe_tube_env.envs.safe_tube_env import oracle_grid, oracle_models

    base = env.unwrapped
    noise, config = base.oracle_noise(), base.config
    dt = config.dt
    model, plant, _, change = oracle_models(noise, config)
    vm = float(base.reference_speed + 3.0 if v_max is None else v_max)
    NV, NTH, u_nom, u_true = oracle_grid(noise, config, n_accel=13, n_steer=15, n_heading=5)
    zeros = np.zeros_like(NV)
    tilts = np.linspace(-frame_tilt, frame_tilt, 9)
    rows = []
    worst = np.zeros(4)
    v_edges = np.arange(v_step, vm + v_step, v_step)
    v_lo = 0.0
    for v_hi in v_edges:
        worst = np.zeros(4)
        for v in np.linspace(v_lo, v_hi, 9):
            x_true = np.stack((zeros, zeros, np.full_like(NV, v), zeros), axis=-1)
            x_perc = np.stack((zeros, zeros, v + NV, NTH), axis=-1)
            xp = plant.step(x_true, u_true, dt)
            f = model.step(x_perc, u_nom, dt)
            D = xp[:, :2] - f[:, :2]  # true-frame (heading 0) position residual
            for phi in tilts:
                ang = -(NTH + phi)  # into the frame of heading n_theta + phi
                c, s = np.cos(ang), np.sin(ang)
                lon = np.abs(c * D[:, 0] - s * D[:, 1])
                lat = np.abs(s * D[:, 0] + c * D[:, 1])
                worst[0] = max(worst[0], float(lon.max()))
                worst[1] = max(worst[1], float(lat.max()))
            # transitions whose nominal prediction is clamped at standstill (braking while
            # stopped) are not learned from and not bounded: see SafetyFilter (standstill)
            moving = (v + NV >= 0.5) & (f[:, 2] > 0.0)
            dv = np.abs(xp[moving, 2] - f[moving, 2] + NV[moving])
            worst[2] = max(worst[2], float(dv.max(initial=0.0)))
            worst[3] = max(worst[3], float(np.abs(xp[:, 3] - f[:, 3] + NTH).max()))
        h = 1.02 * worst + change + 1e-12
        rows.append((float(v_hi), *(float(q) for q in h)))
        v_lo = float(v_hi)
    return tuple(rows)


def _target_xy(base: Any) -> np.ndarray | None:
    """EVALUATION ONLY: the true position of the scenario's target car (None if there is none)."""
    traffic = base._traffic  # evaluation reads the simulator's truth
    idx = [i for i, c in enumerate(traffic.cars) if c.spec.is_target]
    if not idx:
        return None
    return np.asarray(traffic.states()[idx[0], :2], dtype=float)


class _PlannerOracle:
    """EVALUATION ONLY: the ``planner-oracle`` controller (see :data:`CONTROLLERS`).

    The full-stack filter with the nominal MPC, the backup check off and a zero sensor
    accuracy, fed a perception built from the simulator's true ego and traffic states (the cars
    within the sensor range, as the env perceives them). SB3-style ``predict`` like the agents.
    """

    robust = False

    def __init__(self, env: Any) -> None:
        from safe_tube_env.shield import SafetyFilter
        from safe_tube_env.wrappers import ShieldConfig

        base = env.unwrapped
        self.env = env
        self.action_scale = base.action_scale
        cfg = ShieldConfig(robust=False, backup_check=False, sensor_accuracy=(0.0,) * 4)
        self.filter = SafetyFilter(
            cfg,
            dt=float(base.dt),
            wheelbase=float(base.config.wheelbase),
            u_low=self.action_scale.low,
            u_high=self.action_scale.high,
        )
        self.last_result: Any = None

    def _true_perception(self) -> Any:
        from dataclasses import replace

        from safe_tube_env.perception import PerceivedObstacle

        base = self.env.unwrapped
        p = base.perception
        traffic = base._traffic
        x = np.asarray(base._x, dtype=float)
        states = traffic.states()
        sizes = traffic.sizes()
        seen = np.flatnonzero(
            np.hypot(states[:, 0] - x[0], states[:, 1] - x[1]) <= base.config.sensor_range
        )
        obstacles = tuple(
            PerceivedObstacle(
                state=states[i].copy(),
                length=float(sizes[i, 0]),
                width=float(sizes[i, 1]),
                lane=traffic.lane_of(int(i)),
            )
            for i in seen
        )
        return replace(p, ego=x.copy(), obstacles=obstacles)

    def predict(self, observation: Any, **_: Any) -> tuple[np.ndarray, None]:
        """The normalized action of the plan-tracking nominal MPC on the true state."""
        p = self._true_perception()
        if p.time <= 0.0:
            self.filter.reset()
        res = self.filter.project(p, None)
        self.last_result = res
        return self.action_scale.to_normalized(res.u).astype(np.float32), None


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
        agent = _PlannerOracle(env)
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
    for k in ("status", "reason", "d_true", "d_perceived", "w_covered", "nearest_car"):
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
        tgt = _target_xy(base)
        traffic = base._traffic  # evaluation reads the simulator's truth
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
    """Episodes already in the JSONL file (a truncated last line is skipped)."""
    if not path.exists():
        return []
    out = []
    for line in path.read_text().splitlines():
        try:
            out.append(json.loads(line))
        except json.JSONDecodeError:
            continue
    return out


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
                pooled = pooled_step_times(g)
                if pooled is not None and pooled.size:
                    loop = (
                        f"{np.median(pooled):.2f} | {np.percentile(pooled, 99):.2f} | "
                        f"{pooled.max():.2f}"
                    )
                else:
                    loop = "- | - | -"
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


if __name__ == "__main__":
    sys.exit(main())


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
            pooled = pooled_step_times(g)
            if pooled is not None and pooled.size:
                loop = (
                    f"{np.median(pooled):.2f} | {np.percentile(pooled, 99):.2f} | "
                    f"{pooled.max():.2f}"
                )
            else:
                loop = "- | - | -"
            lines.append(
                f"| {noise} | {ctrl} | {n} | {col} [{c_lo:.3f}, {c_hi:.3f}] | "
                f"{off} [{o_lo:.3f}, {o_hi:.3f}] | {100 * inf / steps:.2f} | "
                f"{100 * fb / steps:.2f} | {100 * cont / steps:.2f} | "
                f"{np.mean([r['mean_speed'] for r in g]):.2f} | "
                f"{(f'{100 * np.mean(cov):.2f}' if cov else '-')} | {w_out} | {loop} |"
            )
    return "\n".join(lines) + "\n"
