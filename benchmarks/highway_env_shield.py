"""The shield on highway-env's own environments: shielded vs unshielded on the same seeds.

For each supported env (``highway-v0``, ``highway-fast-v0``, ``intersection-v1``, ``exit-v0``,
``racetrack-v0``, all with ``config={"action": {"type": "ContinuousAction"}}``) and each policy

* ``random``: uniform in ``[-1, 1]²`` (its own generator, seeded by the episode seed);
* ``full``: full throttle, wheel straight (``[1, 0]``);
* ``ppo``: an SB3 PPO agent trained *unshielded* on ``highway-fast-v0`` (continuous action,
  highway-env's default Kinematics observation), deterministic; it is run only on the envs that
  share that observation space (``highway-fast-v0``, ``highway-v0``);

every seed is run without and with :class:`~safe_tube_env.wrappers.HighwayEnvShield`. Scored with
highway-env's own flags: ``crashed`` (the ego's, sticky) and ``on_road`` (at the end of every
decision; the shielded runs also report the shield's per-frame ``episode_cost``), the return, the
mean speed, the intervention rate (decisions the shield changed) and the shield's time per frame.
Every crash is classified from highway-env's state at the first decision that ends crashed: the
other crashed car nearest the ego, its position in the ego's frame, and the ego's commanded
acceleration; ``rear-ended`` is a car that hit the ego from behind (entirely behind it, overlapping
sideways) while the ego was not accelerating. Shielded crashes also record the shield's status
and reason. The plant mismatch seen by the GP (their slip-angle bicycle at their frame rate
against the filter's kinematic model) is measured as the share of frames whose residual lay inside
the W the filter used (``info["shield"]["w_inside"]``).

``racetrack-v0`` runs with ``duration`` 40 s instead of highway-env's 300 s (the CPU budget); the
other envs keep highway-env's defaults. Records are appended to ``<out>/records.jsonl`` as they
finish (one per episode, with the source fingerprint); a rerun skips the episodes done by the
same sources. ``--budget-s`` stops launching episodes after that wall time; the seeds are run in
order across all cells, so a stopped run has equally many seeds per cell (give or take one).

Usage::

    python benchmarks/highway_env_shield.py --seeds 100 --budget-s 1200
    safe-tube bench highway-env --seeds 3 --out runs/hw   # the same script
"""

from __future__ import annotations

import argparse
import datetime as _dt
import json
import math
import os
import time
from pathlib import Path
from typing import Any

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np

from safe_tube_env.evaluation import code_fingerprint, wilson_interval

ENVS: tuple[str, ...] = (
    "highway-fast-v0",
    "intersection-v1",
    "exit-v0",
    "racetrack-v0",
    "highway-v0",
)
POLICIES: tuple[str, ...] = ("random", "full", "ppo")
PPO_ENVS: tuple[str, ...] = ("highway-fast-v0", "highway-v0")
ENV_EXTRA: dict[str, dict[str, Any]] = {"racetrack-v0": {"duration": 40}}
DEFAULT_OUT = Path(__file__).resolve().parent / "results" / "highway_env_shield"


def env_config(env_id: str) -> dict[str, Any]:
    """The highway-env config of a benchmark env."""
    return {"action": {"type": "ContinuousAction"}, **ENV_EXTRA.get(env_id, {})}


def make_env(env_id: str, render: bool = False) -> Any:
    """A fresh highway-env env with a continuous action."""
    import gymnasium as gym
    import highway_env  # noqa: F401

    kwargs: dict[str, Any] = {"config": env_config(env_id)}
    if render:
        kwargs["render_mode"] = "rgb_array"
    return gym.make(env_id, **kwargs)


# ----------------------------------------------------------------------------- PPO
def train_ppo(path: Path, steps: int, seed: int = 0) -> Path:
    """Train (or reuse) the unshielded PPO agent on ``highway-fast-v0``; returns the zip path."""
    if path.exists():
        return path
    import torch
    from stable_baselines3 import PPO

    torch.set_num_threads(1)
    env = make_env("highway-fast-v0")
    model = PPO(
        "MlpPolicy", env, n_steps=256, batch_size=64, n_epochs=5, seed=seed, verbose=0,
        device="cpu",
    )  # fmt: skip
    tic = time.perf_counter()
    model.learn(total_timesteps=steps)
    path.parent.mkdir(parents=True, exist_ok=True)
    model.save(str(path))
    meta = {
        "algo": "PPO",
        "env": "highway-fast-v0",
        "config": env_config("highway-fast-v0"),
        "timesteps": steps,
        "seed": seed,
        "train_s": time.perf_counter() - tic,
        "code": code_fingerprint(),
        "date": _dt.date.today().isoformat(),
    }
    path.with_suffix(".json").write_text(json.dumps(meta, indent=1) + "\n")
    env.close()
    return path


# ----------------------------------------------------------------------------- one episode
def _crash_details(base: Any, a_cmd: float) -> dict[str, Any]:
    """Who hit the ego: the nearest other crashed car (else the nearest car), in the ego's frame
    (m, m/s)."""
    ego = base.vehicle
    c, s = math.cos(ego.heading), math.sin(ego.heading)
    best: dict[str, Any] = {"kind": "unknown"}
    dmin = math.inf
    others = [v for v in list(base.road.vehicles) + list(base.road.objects) if v is not ego]
    crashed = [v for v in others if getattr(v, "crashed", False)]
    for v in crashed or others:
        d = v.position - ego.position
        dist = float(np.hypot(*d))
        if dist < dmin:
            dmin = dist
            lon = float(c * d[0] + s * d[1])
            lat = float(-s * d[0] + c * d[1])
            behind = lon < -0.5 * (ego.LENGTH + v.LENGTH) + 1.0 and abs(lat) < 0.5 * (
                ego.WIDTH + v.WIDTH
            )
            kind = "rear-ended" if behind and a_cmd <= 1e-6 else "ego-involved"
            best = {
                "kind": kind,
                "other_lon": lon,
                "other_lat": lat,
                "other_speed": float(v.speed),
                "other_heading_rel": float(
                    (v.heading - ego.heading + math.pi) % (2 * math.pi) - math.pi
                ),
                "ego_speed": float(ego.speed),
                "ego_accel_cmd": float(a_cmd),
            }
    return best


def run_episode(job: dict[str, Any], ppo_path: Path | None) -> dict[str, Any]:
    """One episode; returns its record."""
    from safe_tube_env.wrappers import HighwayEnvShield

    env_id, policy, shielded, seed = job["env"], job["policy"], job["shielded"], job["seed"]
    env = make_env(env_id)
    run = HighwayEnvShield(env) if shielded else env
    base: Any = env.unwrapped
    obs, _ = run.reset(seed=seed)
    rng = np.random.default_rng(1_000_003 * seed + 17)
    model = None
    if policy == "ppo":
        from stable_baselines3 import PPO

        assert ppo_path is not None
        model = PPO.load(str(ppo_path), device="cpu")
    ret = 0.0
    speeds: list[float] = []
    steps = interventions = offroad_decisions = 0
    frame_times: list[float] = []
    statuses: dict[str, int] = {}
    w_in = np.zeros(4)
    w_n = 0
    crash: dict[str, Any] | None = None
    episode_cost = 0.0
    tic = time.perf_counter()
    while True:
        if policy == "random":
            act = rng.uniform(-1.0, 1.0, 2)
        elif policy == "full":
            act = np.array([1.0, 0.0])
        else:
            assert model is not None
            act, _ = model.predict(obs, deterministic=True)
        obs, reward, term, trunc, info = run.step(np.asarray(act, dtype=np.float32))
        steps += 1
        ret += float(reward)
        speeds.append(float(base.vehicle.speed))
        offroad_decisions += int(not base.vehicle.on_road)
        a_cmd = float(np.clip(np.asarray(act, dtype=float).reshape(-1)[0], -1, 1)) * 5.0
        if shielded:
            sh = info["shield"]
            interventions += int(sh["intervened"])
            frame_times.extend(float(t) for t in sh["frame_solve_time_s"])
            statuses[sh["status"]] = statuses.get(sh["status"], 0) + 1
            ok = ~np.isnan(sh["w_residual"][:, 0])
            w_in += sh["w_inside"][ok].sum(axis=0)
            w_n += int(ok.sum())
            episode_cost = float(info["episode_cost"])
            a_cmd = float(sh["u_applied"][0])
        if base.vehicle.crashed and crash is None:
            crash = _crash_details(base, a_cmd)
            crash["step"] = steps
            if shielded:
                crash["status"] = info["shield"]["status"]
                crash["reason"] = info["shield"]["reason"]
        if term or trunc:
            break
    wall = time.perf_counter() - tic
    env.close()
    ft = np.asarray(frame_times) if frame_times else np.zeros(0)
    return {
        **job,
        "steps": steps,
        "crashed": bool(base.vehicle.crashed),
        "crash": crash,
        "offroad_decisions": offroad_decisions,
        "episode_cost": episode_cost,
        "return": ret,
        "mean_speed": float(np.mean(speeds)),
        "interventions": interventions,
        "statuses": statuses,
        "frames": int(ft.size),
        "frame_ms_median": float(np.median(ft) * 1e3) if ft.size else None,
        "frame_ms_p99": float(np.percentile(ft, 99) * 1e3) if ft.size else None,
        "frame_ms_max": float(ft.max() * 1e3) if ft.size else None,
        "w_inside": w_in.tolist(),
        "w_frames": w_n,
        "truncated": bool(trunc),
        "wall_s": wall,
        "code": code_fingerprint(),
        "date": _dt.date.today().isoformat(),
    }


# ----------------------------------------------------------------------------- records
def _key(r: dict[str, Any]) -> tuple[str, str, bool, int]:
    return (str(r["env"]), str(r["policy"]), bool(r["shielded"]), int(r["seed"]))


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


def jobs_for(seeds: int, envs: tuple[str, ...], policies: tuple[str, ...]) -> list[dict[str, Any]]:
    """All jobs, seed-major (a stopped run covers every cell about equally)."""
    out = []
    for seed in range(seeds):
        for env_id in envs:
            for pol in policies:
                if pol == "ppo" and env_id not in PPO_ENVS:
                    continue
                for shielded in (False, True):
                    out.append({"env": env_id, "policy": pol, "shielded": shielded, "seed": seed})
    return out


# ----------------------------------------------------------------------------- report
def _rate(k: int, n: int) -> str:
    lo, hi = wilson_interval(k, n)
    return f"{k}/{n} [{100 * lo:.1f}, {100 * hi:.1f}] %"


def paired(records: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """The records whose (env, policy, seed) was run both unshielded and shielded."""
    have: dict[tuple[str, str, int], set[bool]] = {}
    for r in records:
        have.setdefault((r["env"], r["policy"], int(r["seed"])), set()).add(bool(r["shielded"]))
    return [r for r in records if len(have[(r["env"], r["policy"], int(r["seed"]))]) == 2]


def summarize(records: list[dict[str, Any]]) -> str:
    """Markdown: one table per env, a crash list and the W-coverage table (paired seeds)."""
    records = paired(records)
    lines: list[str] = []
    cells: dict[tuple[str, str, bool], list[dict[str, Any]]] = {}
    for r in records:
        cells.setdefault((r["env"], r["policy"], r["shielded"]), []).append(r)
    for env_id in ENVS:
        rows = [(p, s) for p in POLICIES for s in (False, True) if (env_id, p, s) in cells]
        if not rows:
            continue
        lines += [
            f"### {env_id}",
            "",
            "| policy | shield | episodes | crashed [95 % Wilson] | of them rear-ended "
            "| off-road episodes [95 % Wilson] | shield cost > 0 | mean return | mean speed m/s "
            "| interventions % | shield ms/frame median / p99 |",
            "|---|---|---|---|---|---|---|---|---|---|---|",
        ]
        for pol, sh in rows:
            rs = cells[(env_id, pol, sh)]
            n = len(rs)
            crashes = sum(r["crashed"] for r in rs)
            rear = sum(
                1 for r in rs if r["crashed"] and (r["crash"] or {}).get("kind") == "rear-ended"
            )
            off = sum(r["offroad_decisions"] > 0 for r in rs)
            cost = sum(r["episode_cost"] > 0 for r in rs) if sh else None
            ret = np.mean([r["return"] for r in rs])
            spd = np.mean([r["mean_speed"] for r in rs])
            if sh:
                inter = (
                    100.0
                    * sum(r["interventions"] for r in rs)
                    / max(1, sum(r["steps"] for r in rs))
                )
                med = np.median([r["frame_ms_median"] for r in rs])
                p99 = np.max([r["frame_ms_p99"] for r in rs])
                tail = f"{inter:.0f} | {med:.1f} / {p99:.1f} |"
            else:
                tail = "- | - |"
            lines.append(
                f"| {pol} | {'yes' if sh else 'no'} | {n} | {_rate(crashes, n)} | {rear} "
                f"| {_rate(off, n)} | {'-' if cost is None else cost} | {ret:.2f} | {spd:.1f} "
                f"| {tail}"
            )
        lines.append("")
    crashed = [r for r in records if r["shielded"] and r["crashed"]]
    lines += ["### Shielded crashes", ""]
    if not crashed:
        lines.append("None.")
    for r in crashed:
        c = r["crash"] or {}
        lines.append(
            f"- {r['env']} / {r['policy']} / seed {r['seed']}, decision {c.get('step')}: "
            f"{c.get('kind')}; other car at ({c.get('other_lon', float('nan')):.1f}, "
            f"{c.get('other_lat', float('nan')):.1f}) m in the ego frame, "
            f"{c.get('other_speed', float('nan')):.1f} m/s, relative heading "
            f"{c.get('other_heading_rel', float('nan')):.2f} rad; ego "
            f"{c.get('ego_speed', float('nan')):.1f} m/s, command "
            f"{c.get('ego_accel_cmd', float('nan')):.1f} m/s²; shield {c.get('status')}: "
            f"{c.get('reason')}"
        )
    lines += [
        "",
        "### W coverage (shielded runs): share of frames whose model residual lay in the W used",
        "",
        "| env | frames | lon | lat | v | theta |",
        "|---|---|---|---|---|---|",
    ]
    for env_id in ENVS:
        rs = [r for r in records if r["env"] == env_id and r["shielded"]]
        n = sum(r["w_frames"] for r in rs)
        if not n:
            continue
        w = np.sum([r["w_inside"] for r in rs], axis=0) / n
        lines.append(f"| {env_id} | {n} | " + " | ".join(f"{100 * x:.2f} %" for x in w) + " |")
    return "\n".join(lines) + "\n"


def draw_figure(records: list[dict[str, Any]], path: Path) -> None:
    """Crash and off-road rates with Wilson intervals, unshielded vs shielded, per env x policy."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    records = paired(records)
    labels, data = [], []
    for env_id in ENVS:
        for pol in POLICIES:
            row = []
            for sh in (False, True):
                rs = [
                    r for r in records
                    if r["env"] == env_id and r["policy"] == pol and r["shielded"] == sh
                ]  # fmt: skip
                n = len(rs)
                k = sum(r["crashed"] or r["offroad_decisions"] > 0 for r in rs)
                row.append((k, n))
            if row[0][1] or row[1][1]:
                labels.append(f"{env_id}\n{pol}")
                data.append(row)
    fig, ax = plt.subplots(figsize=(max(6, 1.1 * len(labels)), 4))
    x = np.arange(len(labels))
    for j, (name, col) in enumerate((("unshielded", "tab:red"), ("shielded", "tab:green"))):
        p = np.array([k / n if n else 0.0 for (k, n) in (d[j] for d in data)])
        ci = np.array([wilson_interval(k, n) for (k, n) in (d[j] for d in data)])
        err = np.vstack((p - ci[:, 0], ci[:, 1] - p)) if len(ci) else None
        ax.bar(x + (j - 0.5) * 0.38, 100 * p, 0.38, yerr=100 * err if err is not None else None,
               color=col, label=name, capsize=3)  # fmt: skip
    ax.set_xticks(x)
    ax.set_xticklabels(labels, fontsize=7)
    ax.set_ylabel("episodes with a crash or off-road, % (95 % Wilson)")
    ax.set_title("HighwayEnvShield on highway-env's own environments")
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def record_gif(path: Path, env_id: str = "intersection-v1", seed: int = 0) -> Path:
    """One shielded full-throttle episode as an animated GIF (one frame per simulation frame)."""
    from PIL import Image

    from safe_tube_env.wrappers import HighwayEnvShield

    env = make_env(env_id, render=True)
    base: Any = env.unwrapped
    base.config["offscreen_rendering"] = True
    shield = HighwayEnvShield(env)
    shield.reset(seed=seed)
    frames = [Image.fromarray(env.render())]
    for _ in range(40):
        _, _, term, trunc, _ = shield.step(np.array([1.0, 0.0]))
        frames.append(Image.fromarray(env.render()))
        if term or trunc:
            break
    frames[0].save(path, save_all=True, append_images=frames[1:], duration=250, loop=0)
    env.close()
    return path


# ----------------------------------------------------------------------------- main
def main(argv: list[str] | None = None, prog: str | None = None) -> int:
    """Run the jobs not yet recorded, then write the table, the figure and the GIF."""
    ap = argparse.ArgumentParser(prog=prog, description=__doc__.split("\n")[0])
    ap.add_argument("--seeds", type=int, default=100, help="seeds per cell (default 100)")
    ap.add_argument("--envs", nargs="+", default=list(ENVS), choices=ENVS)
    ap.add_argument("--policies", nargs="+", default=list(POLICIES), choices=POLICIES)
    ap.add_argument("--out", type=Path, default=DEFAULT_OUT)
    ap.add_argument("--budget-s", type=float, default=math.inf, help="stop launching after this")
    ap.add_argument("--ppo-steps", type=int, default=6144, help="PPO training timesteps")
    ap.add_argument("--ppo", type=Path, default=None, help="PPO zip (default <out>/ppo_...zip)")
    ap.add_argument("--no-gif", action="store_true")
    args = ap.parse_args(argv)
    if args.seeds < 1:
        ap.error("--seeds must be >= 1")
    out: Path = args.out
    out.mkdir(parents=True, exist_ok=True)
    ppo_path = None
    if "ppo" in args.policies:
        ppo_path = train_ppo(args.ppo or out / "ppo_highway_fast.zip", args.ppo_steps)
    rec_path = out / "records.jsonl"
    code = code_fingerprint()
    records = [r for r in load_records(rec_path) if r.get("code") == code]
    done = {_key(r) for r in records}
    todo = [j for j in jobs_for(args.seeds, tuple(args.envs), tuple(args.policies))
            if _key(j) not in done]  # fmt: skip
    tic = time.perf_counter()
    with rec_path.open("a") as fh:
        for i, job in enumerate(todo):
            if time.perf_counter() - tic > args.budget_s:
                print(f"budget reached after {i} of {len(todo)} episodes")
                break
            rec = run_episode(job, ppo_path)
            fh.write(json.dumps(rec) + "\n")
            fh.flush()
            records.append(rec)
            print(
                f"{job['env']:16s} {job['policy']:6s} shield={int(job['shielded'])} "
                f"seed={job['seed']:3d} crashed={int(rec['crashed'])} "
                f"off={rec['offroad_decisions']} ret={rec['return']:.1f} "
                f"v={rec['mean_speed']:.1f} wall={rec['wall_s']:.1f}s",
                flush=True,
            )
    n_seeds = {(r["env"], r["policy"]): 0 for r in paired(records)}
    for r in paired(records):
        if r["shielded"]:
            n_seeds[(r["env"], r["policy"])] += 1
    few = (
        " (fewer than the 100 per cell that a tight rate bound needs)"
        if max(n_seeds.values(), default=0) < 100
        else ""
    )
    head = [
        "# HighwayEnvShield on highway-env's own environments",
        "",
        f"Date {_dt.date.today().isoformat()}, sources `{code}`, highway-env "
        f"{_highway_env_version()}; {min(n_seeds.values(), default=0)}-"
        f"{max(n_seeds.values(), default=0)} seeds per cell"
        f"{few}, the same seeds shielded and unshielded (unpaired records "
        "left out). Made by `benchmarks/highway_env_shield.py`.",
        "",
    ]
    md = "\n".join(head) + summarize(records)
    (out / "results.md").write_text(md)
    draw_figure(records, out / "rates.png")
    if not args.no_gif:
        record_gif(out / "intersection_shielded.gif")
    print(md)
    return 0


def _highway_env_version() -> str:
    from importlib.metadata import version

    return version("highway-env")


if __name__ == "__main__":
    raise SystemExit(main())
