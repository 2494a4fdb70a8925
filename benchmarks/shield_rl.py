"""Shielded RL: PPO and SAC on ``SafeTube-Random-v0`` trained with and without ``TubeMPCShield``.

For each algorithm the script trains two agents with the same budget (vector envs, a progress bar
and TensorBoard logs): one without the shield and one with the shield inside every training env.
It counts the collisions and off-roads during training, then evaluates every agent over the same
held-out seeds (``EVAL_SEED_OFFSET + i``) both without and with the shield, so the table also
shows the *shield at evaluation time only* (the unshielded agent wrapped in the shield) and the
shielded agent with its shield removed. Reported: training collisions, evaluation return and
collisions, the intervention rate and the mean correction, and the goal check (0 evaluation
collisions for the shielded agents, return within 10 % of the unshielded agent's return on its
safe episodes).

Training and evaluation jobs run in parallel processes (``--workers``); every finished job writes
a JSON file under ``--out`` and its model under ``--runs``, so a rerun skips what is done.

``--backend dask|ray`` (and ``--address``) run the jobs on a cluster (``docs/distributed.md``).
With ``--backend ray`` every training run, one per (algorithm, shield mode, seed of ``--seeds``),
is a Ray Tune trial of one CPU and one torch thread, whose SB3 callback reports the training
return, cost (collision and off-road steps) and shield interventions to Tune as it learns;
the evaluations then run as Ray tasks. With several ``--seeds`` each seed's files get a
``_seed<k>`` suffix.

Usage::

    python benchmarks/shield_rl.py                        # full budget (see --help)
    python benchmarks/shield_rl.py --backend ray --seeds 0 1 2 --ppo-steps 256 --sac-steps 256 \
        --eval-episodes 2 --out runs/srl --runs runs/srl_runs --md runs/srl.md  # tiny Tune run
    python benchmarks/shield_rl.py --ppo-steps 4096 --sac-steps 2048 --eval-episodes 5 \\
        --out runs/srl --runs runs/srl_runs --md runs/srl.md    # smoke run
    tensorboard --logdir runs/shield_rl/tb
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import time
from collections import Counter
from concurrent.futures import Executor, Future, wait
from contextlib import nullcontext
from pathlib import Path
from typing import Any

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

from safe_tube_env.evaluation import code_fingerprint, provenance
from safe_tube_env.executors import add_backend_arguments, backend_from_args, make_executor

ALGOS = ("ppo", "sac")


def _tag(algo: str, shielded: bool, seed: int | None = None) -> str:
    """Run name: ``<algo>_<shielded|unshielded>`` (``_seed<k>`` appended for ``seed``)."""
    base = f"{algo}_{'shielded' if shielded else 'unshielded'}"
    return base if seed is None else f"{base}_seed{seed}"


def _setup_worker() -> None:
    import torch

    torch.set_num_threads(1)


# ----------------------------------------------------------------------------- jobs
def train_job(job: dict[str, Any], extra_callbacks: tuple[Any, ...] = ()) -> dict[str, Any]:
    """Train one agent; save the model and a JSON record; return the record.

    ``extra_callbacks``: further SB3 callbacks (the Tune reporter of :func:`tune_trial`).
    """
    _setup_worker()
    code = code_fingerprint()
    from safe_tube_env.agents.sb3 import (
        ExecutedActionCallback,
        SafetyCallback,
        TqdmCallback,
        make_ppo,
        make_sac,
        make_train_env,
    )
    from safe_tube_env.wrappers import ShieldConfig

    algo, shielded = job["algo"], bool(job["shielded"])
    tag = job.get("tag", _tag(algo, shielded))
    cfg = ShieldConfig(correction_penalty=job["correction_penalty"]) if shielded else None
    venv = make_train_env(
        job["n_envs"],
        shielded=shielded,
        shield_config=cfg,
        max_episode_steps=job["max_episode_steps"],
        seed=job["seed"],
        subprocess=job["subproc"],
    )
    factory = make_ppo if algo == "ppo" else make_sac
    model = factory(venv, seed=job["seed"], tensorboard_log=job["tb_dir"])
    safety = SafetyCallback()
    bar = TqdmCallback(safety, desc=f"train {tag}")
    callbacks: list[Any] = [safety, bar, *(cb(safety) for cb in extra_callbacks)]
    learn_from = job["learn_from"]
    if learn_from == "executed":
        callbacks.append(ExecutedActionCallback())
    t0 = time.perf_counter()
    model.learn(job["timesteps"], callback=callbacks, tb_log_name=tag, progress_bar=False)
    wall = time.perf_counter() - t0
    model.save(job["model_path"])
    ep_rew = [float(e["r"]) for e in model.ep_info_buffer] if model.ep_info_buffer else []
    venv.close()
    rec = {
        "kind": "train",
        "code": code,
        "algo": algo,
        "shielded": shielded,
        "timesteps": int(model.num_timesteps),
        "requested_timesteps": int(job["timesteps"]),
        "n_envs": job["n_envs"],
        "max_episode_steps": job["max_episode_steps"],
        "correction_penalty": job["correction_penalty"] if shielded else 0.0,
        "learn_from": learn_from,
        "wall_time_s": wall,
        "ms_per_step": 1e3 * wall / max(int(model.num_timesteps), 1),
        "ep_rew_mean_last100": float(sum(ep_rew) / len(ep_rew)) if ep_rew else math.nan,
        "safety": safety.summary(),
        "model_path": job["model_path"],
    }
    Path(job["record_path"]).write_text(json.dumps(rec, indent=1))
    return rec


def _tune_reporter(every: int) -> Any:
    """SB3 callback factory: report return, cost and interventions to Ray Tune every ``every``
    env steps (the counts of the run's :class:`~safe_tube_env.agents.sb3.SafetyCallback`)."""
    from ray import tune
    from stable_baselines3.common.callbacks import BaseCallback

    class TuneReport(BaseCallback):
        def __init__(self, safety: Any) -> None:
            super().__init__()
            self.safety = safety
            self.last = 0

        def _report(self) -> None:
            c = self.safety.counts
            buf = self.model.ep_info_buffer
            ret = float(sum(e["r"] for e in buf) / len(buf)) if buf else math.nan
            tune.report(
                {
                    "timesteps": int(self.num_timesteps),
                    "ep_return_mean": ret,
                    "episodes": int(c.episodes),
                    "cost": float(c.cost),
                    "collisions": int(c.collisions),
                    "offroads": int(c.offroads),
                    "interventions": int(c.interventions),
                    "intervention_rate": c.interventions / max(c.shielded_steps, 1),
                }
            )

        def _on_step(self) -> bool:
            if self.num_timesteps - self.last >= every:
                self.last = int(self.num_timesteps)
                self._report()
            return True

    return TuneReport


def tune_trial(config: dict[str, Any]) -> None:
    """Ray Tune trainable: one training run (``config["job"]``) reporting as it learns.

    The final report carries the run's JSON record (``"record"``), so the driver gets it even
    when the trial ran on another node.
    """
    from ray import tune

    rec = train_job(config["job"], extra_callbacks=(_tune_reporter(int(config["every"])),))
    tune.report(
        {
            "timesteps": rec["timesteps"],
            "ep_return_mean": rec["ep_rew_mean_last100"],
            "cost": float(rec["safety"].get("cost", 0.0)),
            "interventions": int(rec["safety"].get("interventions", 0)),
            "record": json.dumps(rec),
        }
    )


def run_tune(jobs: list[dict[str, Any]], runs: Path, every: int) -> list[dict[str, Any]]:
    """Run the training jobs as Ray Tune trials (one CPU, one torch thread each).

    Ray must be initialized (``make_executor`` with the ``"ray"`` backend does it).
    """
    from ray import tune

    trainable = tune.with_resources(tune_trial, {"cpu": 1})
    tuner = tune.Tuner(
        trainable,
        param_space={"job": tune.grid_search(jobs), "every": every},
        tune_config=tune.TuneConfig(max_concurrent_trials=0),
        run_config=tune.RunConfig(
            name="shield_rl", storage_path=str((runs / "tune").resolve()), verbose=1
        ),
    )
    grid = tuner.fit()
    out = []
    for i in range(len(grid)):
        res = grid[i]
        if res.error is not None:
            raise RuntimeError(f"a Tune trial failed: {res.error}")
        assert res.metrics is not None and res.config is not None
        rec = json.loads(res.metrics["record"])
        path = Path(res.config["job"]["record_path"])  # written here too (another node's disk)
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(rec, indent=1))
        out.append(rec)
    return out


def make_train_jobs(args: argparse.Namespace) -> dict[str, dict[str, Any]]:
    """The training jobs of one seed (``args.seed``), by tag, shielded (slow) runs first."""
    steps = {"ppo": args.ppo_steps, "sac": args.sac_steps}
    tb_dir = str(args.runs / "tb")
    train_jobs: dict[str, dict[str, Any]] = {}
    for algo in args.algos:
        for shielded in (True, False):
            tag = _tag(algo, shielded)
            train_jobs[tag] = {
                "algo": algo,
                "shielded": shielded,
                "timesteps": steps[algo],
                "n_envs": args.n_envs,
                "subproc": args.subproc,
                "max_episode_steps": args.max_episode_steps,
                "correction_penalty": args.correction_penalty,
                # the action the agent learns from (only the shielded PPO has a choice)
                "learn_from": args.ppo_learn_from if algo == "ppo" and shielded else "agent",
                "seed": args.seed,
                "tb_dir": tb_dir,
                "model_path": str(args.runs / "models" / f"{tag}.zip"),
                "record_path": str(args.out / f"train_{tag}.json"),
                "tag": tag,
            }
    return train_jobs


def finished_train(tj: dict[str, Any], code: str, keep_stale: bool) -> dict[str, Any] | None:
    """The record of a finished training job (same sources, budget and model), else None."""
    p = Path(tj["record_path"])
    if not p.exists():
        return None
    rec: dict[str, Any] = json.loads(p.read_text())
    if rec.get("code") != code and not keep_stale:
        return None
    if (
        rec.get("requested_timesteps") == tj["timesteps"]
        and rec.get("learn_from", "agent") == tj["learn_from"]
        and Path(tj["model_path"]).exists()
    ):
        return rec
    return None


def eval_job(job: dict[str, Any]) -> dict[str, Any]:
    """Evaluate a saved agent over held-out seeds (with or without the shield)."""
    _setup_worker()
    code = code_fingerprint()
    from stable_baselines3 import PPO, SAC

    from safe_tube_env.agents.sb3 import evaluate_agent

    cls = PPO if job["algo"] == "ppo" else SAC
    model = cls.load(job["model_path"], device="cpu")
    res = evaluate_agent(
        model,
        job["episodes"],
        shield=job["eval_shield"],
        max_episode_steps=job["max_episode_steps"],
        seed_offset=job["seed_offset"],
        desc=f"eval {_tag(job['algo'], job['trained_shielded'])} "
        f"{'+shield' if job['eval_shield'] else 'bare'}",
    )
    rec = {
        "kind": "eval",
        "code": code,
        "algo": job["algo"],
        "trained_shielded": job["trained_shielded"],
        "eval_shield": job["eval_shield"],
        "max_episode_steps": job["max_episode_steps"],
        **res.as_dict(per_episode=True),
    }
    Path(job["record_path"]).write_text(json.dumps(rec, indent=1))
    return rec


def diagnose_job(job: dict[str, Any]) -> dict[str, Any]:
    """Replay the collided held-out episodes of a shielded evaluation and describe each collision.

    The replay is deterministic (same model, seed, deterministic actions and shield), so it
    reproduces the evaluation episode; for each collision it records the scenario kind, the
    collider, the ego speed and gap when the shield first left status ``ok``, and the statuses
    and reasons of the last second before the contact.
    """
    _setup_worker()
    code = code_fingerprint()
    import numpy as np
    from stable_baselines3 import PPO, SAC

    from safe_tube_env.agents.sb3 import make_env

    cls = PPO if job["algo"] == "ppo" else SAC
    model = cls.load(job["model_path"], device="cpu")
    env = make_env(shield=True, max_episode_steps=job["max_episode_steps"])
    base: Any = env.unwrapped
    out = []
    for seed in job["seeds"]:
        obs, _ = env.reset(seed=seed)
        spec = base._spec
        hist: list[tuple[float, str, str, float, float]] = []
        info: dict[str, Any] = {}
        done = False
        while not done:
            action, _ = model.predict(obs, deterministic=True)
            obs, _, term, trunc, info = env.step(action)
            sh = info["shield"]
            hist.append(
                (
                    float(info["time"]),
                    sh["status"],
                    sh["reason"],
                    float(info["true_state"][2]),
                    float(info["min_gap"]),
                )
            )
            done = bool(term or trunc)
        x = info["true_state"]
        cars = base.true_traffic.states()
        j = int(np.argmin(np.hypot(cars[:, 0] - x[0], cars[:, 1] - x[1]))) if len(cars) else -1
        rel = cars[j, :2] - x[:2] if j >= 0 else np.zeros(2)
        c, s_ = np.cos(x[3]), np.sin(x[3])
        fwd, left = float(c * rel[0] + s_ * rel[1]), float(-s_ * rel[0] + c * rel[1])
        first_bad = next((h for h in hist if h[1] != "ok"), None)
        last_s = [h for h in hist if h[0] > hist[-1][0] - 1.0 + 1e-9]
        out.append(
            {
                "seed": seed,
                "reproduced": bool(info["collision"]),
                "scenario": "crossing" if any(r.name == "cross" for r in spec.roads) else "road",
                "collider": spec.cars[j].kind if j >= 0 else "",
                "collider_rel_fwd_left_m": [round(fwd, 2), round(left, 2)],
                "collision_time_s": hist[-1][0],
                "speed_at_collision": hist[-1][3],
                "first_non_ok": None
                if first_bad is None
                else {
                    "time": first_bad[0],
                    "status": first_bad[1],
                    "speed": first_bad[3],
                    "gap": first_bad[4],
                },
                "last_second_statuses": dict(Counter(h[1] for h in last_s)),
                "last_reason": hist[-1][2],
            }
        )
    env.close()
    return {"key": job["key"], "code": code, "episodes": out}


# ----------------------------------------------------------------------------- reporting
def _f(x: float, nd: int = 1) -> str:
    return "–" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{x:.{nd}f}"


def _pct(x: float) -> str:
    return "–" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{100 * x:.1f} %"


def report(
    trains: dict[str, dict[str, Any]], evals: dict[str, dict[str, Any]], meta: dict[str, Any]
) -> tuple[str, dict[str, Any]]:
    """Markdown report and the goal checks."""
    lines = ["# Shielded RL: PPO and SAC on SafeTube-Random-v0 (noise `paper`)", ""]
    lines += [
        "Produced by `benchmarks/shield_rl.py` (one run, numbers as measured).",
        "",
        "## Budget",
        "",
        f"- Timesteps per run: PPO {meta['ppo_steps']:,}, SAC {meta['sac_steps']:,} (the same for "
        "the shielded and the unshielded agent of an algorithm); "
        f"{meta['n_envs']} envs per run ({meta['vec_env']}), training episodes capped at "
        f"{meta['max_episode_steps']} steps ({meta['max_episode_steps'] * 0.05:.0f} s); "
        f"training seed {meta.get('train_seed', '?')}.",
        f"- Shielded training: tube shield (`robust=True`), correction penalty "
        f"{meta['correction_penalty']} × correction² on the reward; "
        + (
            "PPO learns from the executed (shielded) action (`ExecutedActionCallback`); "
            if meta.get("ppo_learn_from", "agent") == "executed"
            else "the agents learn from their own actions; "
        )
        + "evaluation shield: `ShieldConfig()` defaults (no penalty).",
        f"- Evaluation: {meta['eval_episodes']} episodes per agent and mode, seeds "
        f"{meta['eval_seeds'][0]}–{meta['eval_seeds'][1]} "
        + ("(held out), " if meta.get("eval_held_out", True) else "(validation, not held out), ")
        + "deterministic actions, "
        + (
            "full scenario length (12–15 s)."
            if meta["eval_max_steps"] is None
            else f"capped at {meta['eval_max_steps']} steps."
        ),
        f"- Machine: {meta['cpus']} CPUs shared with other jobs (load average "
        f"{meta['load_start']:.1f} at start, {meta['load_end']:.1f} at end), "
        f"{meta['workers']} worker processes, torch threads 1; elapsed wall "
        f"{meta['total_wall_s'] / 60:.1f} min for the whole script (sum of the job wall times "
        f"{meta['job_wall_s'] / 60:.1f} min).",
    ]
    codes = meta.get("job_codes", [])
    lines += [
        f"- Package sources (SHA-256 of `safe_tube_env/**/*.py`, 12 digits): "
        f"{', '.join(f'`{c}`' for c in codes) or '–'}"
        + (
            " — **WARNING: the jobs ran on different sources** (the package was edited "
            "during the run)."
            if len(codes) > 1
            else "; every training and evaluation job ran on the same sources."
        )
    ]
    if meta.get("provenance"):
        lines += [f"- Report: {meta['provenance']}; jobs on the `{meta['backend']}` backend."]
    if meta.get("note"):
        lines += [f"- {meta['note']}"]
    lines += [
        "",
        "## Training",
        "",
        "| algo | training | timesteps | wall (min) | ms/step | episodes | collisions | off-road "
        "| intervention rate | mean correction | statuses ok/fallback/infeasible |",
        "|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---|",
    ]
    for algo in meta["algos"]:
        for shielded in (False, True):
            t = trains.get(_tag(algo, shielded))
            if t is None:
                continue
            s = t["safety"]
            st = s["statuses"]
            sts = (
                f"{st.get('ok', 0)}/{st.get('fallback', 0)}/{st.get('infeasible', 0)}"
                if shielded
                else "–"
            )
            lines.append(
                f"| {algo.upper()} | {'shielded' if shielded else 'unshielded'} | "
                f"{t['timesteps']:,} | {t['wall_time_s'] / 60:.1f} | {t['ms_per_step']:.1f} | "
                f"{s['episodes']} | {s['collisions']} | {s['offroads']} | "
                f"{_pct(s['intervention_rate'])} | {_f(s['mean_correction'], 3)} | {sts} |"
            )
    lines += [
        "",
        "## Evaluation ("
        + ("held-out" if meta.get("eval_held_out", True) else "validation")
        + " seeds)",
        "",
        "Return = sum of the env's rewards per episode (progress − lane − comfort, −50 on a "
        "collision, −20 off-road). Safe = no collision and no off-road. Intervention rate = share "
        "of steps where the shield changed the action; correction = ‖applied − policy‖ in "
        "normalized action units, averaged over all shielded steps.",
        "",
        "| algo | trained | evaluated | episodes | return (mean ± sd) | return, safe episodes "
        "| collisions | off-road | intervention rate | mean correction | statuses ok/fallback/"
        "infeasible |",
        "|---|---|---|---:|---:|---:|---:|---:|---:|---:|---|",
    ]
    for algo in meta["algos"]:
        for trained in (False, True):
            for ev in (False, True):
                e = evals.get(f"{_tag(algo, trained)}__{'shield' if ev else 'bare'}")
                if e is None:
                    continue
                st = e["statuses"]
                sts = (
                    f"{st.get('ok', 0)}/{st.get('fallback', 0)}/{st.get('infeasible', 0)}"
                    if ev
                    else "–"
                )
                label = "with shield" + (" (eval-time only)" if not trained else "")
                lines.append(
                    f"| {algo.upper()} | {'shielded' if trained else 'unshielded'} | "
                    f"{label if ev else 'no shield'} | {e['n_episodes']} | "
                    f"{e['mean_return']:.1f} ± {e['std_return']:.1f} | "
                    f"{_f(e['safe_mean_return'])} ({e['safe_episodes']}) | {e['collisions']} | "
                    f"{e['offroads']} | {_pct(e['intervention_rate'])} | "
                    f"{_f(e['mean_correction'], 3)} | {sts} |"
                )
    goals: dict[str, Any] = {}
    lines += [
        "",
        "## Goal check",
        "",
        "Goal: 0 evaluation collisions for the shielded agents, with a mean return within 10 % "
        "of the unshielded agent's mean return on its safe episodes (same algorithm, same "
        "seeds, no shield): mean return ≥ reference − 0.1·|reference|. Ratio = mean return / "
        "reference (shown for a positive reference).",
        "",
        "Because the unshielded agent's safe episodes are the easier seeds, the table also "
        "gives the shielded agent's mean return on exactly those seeds (same-seed ratio).",
        "",
        "| algo | shielded agent | eval collisions | eval off-road | mean return | reference "
        "(unshielded, safe eps) | ratio | return on the reference's safe seeds | same-seed "
        "ratio | 0 collisions | within 10 % (all / same seeds) |",
        "|---|---|---:|---:|---:|---:|---:|---:|---:|---|---|",
    ]
    for algo in meta["algos"]:
        ref = evals.get(f"{_tag(algo, False)}__bare")
        for name, key in (
            ("trained with shield", f"{_tag(algo, True)}__shield"),
            ("eval-time shield only", f"{_tag(algo, False)}__shield"),
        ):
            e = evals.get(key)
            if e is None or ref is None:
                continue
            r_ref = ref["safe_mean_return"]
            ok_ref = r_ref is not None and not math.isnan(r_ref)
            ratio = e["mean_return"] / r_ref if ok_ref and r_ref > 0 else math.nan
            zero = e["collisions"] == 0
            # "within 10 %": at most 10 % (of |reference|) below the reference
            within = bool(ok_ref and e["mean_return"] >= r_ref - 0.1 * abs(r_ref))
            ref_safe = [not (c or o) for c, o in zip(ref["collided"], ref["offroad"], strict=True)]
            same = [r for r, m in zip(e["returns"], ref_safe, strict=True) if m]
            same_mean = sum(same) / len(same) if same else math.nan
            same_ratio = same_mean / r_ref if ok_ref and r_ref > 0 and same else math.nan
            within_same = bool(ok_ref and same and same_mean >= r_ref - 0.1 * abs(r_ref))
            goals[f"{algo}: {name}"] = {
                "collisions": e["collisions"],
                "offroads": e["offroads"],
                "mean_return": e["mean_return"],
                "reference_return": r_ref,
                "ratio": ratio,
                "same_seed_return": same_mean,
                "same_seed_ratio": same_ratio,
                "zero_collisions": zero,
                "within_10pct": within,
                "within_10pct_same_seeds": within_same,
            }
            lines.append(
                f"| {algo.upper()} | {name} | {e['collisions']} | {e['offroads']} | "
                f"{e['mean_return']:.1f} | {_f(r_ref)} | {_f(ratio, 3)} | {_f(same_mean)} | "
                f"{_f(same_ratio, 3)} | {'met' if zero else 'NOT met'} | "
                f"{'met' if within else 'NOT met'} / {'met' if within_same else 'NOT met'} |"
            )
    diag = meta.get("diagnosis") or {}
    if diag:
        lines += [
            "",
            "## Collisions with the shield on (replayed)",
            "",
            "Each collided shielded evaluation episode, replayed deterministically on sources "
            f"`{meta.get('code', '?')}` (*reproduced* = the replay collided too). "
            "*First non-ok*: the first step on which the shield reported "
            "`fallback` or `infeasible`, with the true speed and gap then; *last 1 s*: the "
            "statuses of the last 20 steps before the contact. Collider position is in the "
            "ego frame (forward, left) at the contact.",
            "",
            "| agent | seed | reproduced | scenario | collider | collider fwd/left (m) | t "
            "contact (s) | v contact (m/s) | first non-ok: t, status, v, gap | last 1 s "
            "| last reason |",
            "|---|---:|---|---|---|---|---:|---:|---|---|---|",
        ]
        for key in sorted(diag):
            for ep in diag[key]:
                fb = ep["first_non_ok"]
                fbs = (
                    "–"
                    if fb is None
                    else f"{fb['time']:.2f} s, {fb['status']}, {fb['speed']:.1f} m/s, "
                    f"{fb['gap']:.1f} m"
                )
                last = ", ".join(f"{k} {v}" for k, v in sorted(ep["last_second_statuses"].items()))
                fl = ep["collider_rel_fwd_left_m"]
                lines.append(
                    f"| {key.replace('__shield', '')} | {ep['seed']} | "
                    f"{'yes' if ep['reproduced'] else 'no'} | {ep['scenario']} | "
                    f"{ep['collider']} | {fl[0]:+.1f} / {fl[1]:+.1f} | "
                    f"{ep['collision_time_s']:.2f} | {ep['speed_at_collision']:.1f} | {fbs} | "
                    f"{last} | {ep['last_reason']} |"
                )
        seeds = Counter(ep["seed"] for eps in diag.values() for ep in eps)
        common = sorted(k for k, v in seeds.items() if v > 1)
        eps = [ep for eps_ in diag.values() for ep in eps_ if ep["reproduced"]]
        all_inf = sum(ep["last_second_statuses"] == {"infeasible": 20} for ep in eps)
        kinds = Counter(f"{ep['scenario']} / {ep['collider']}" for ep in eps)
        lines += [
            "",
            f"{len(seeds)} distinct seeds; seeds with a shielded collision for more than one "
            f"agent: {', '.join(map(str, common)) or 'none'}. Of the {len(eps)} reproduced "
            f"collisions, {all_inf} had the shield `infeasible` on all of the last 20 steps; "
            "scenario / collider: " + ", ".join(f"{k} {v}" for k, v in sorted(kinds.items())) + ".",
        ]
    return "\n".join(lines) + "\n", goals


def headline(evals: dict[str, dict[str, Any]], goals: dict[str, Any], algos: list[str]) -> str:
    """A few generated sentences with the main numbers (inserted at the top of the report)."""
    out = ["## Summary", ""]
    for algo in algos:
        bare = evals.get(f"{_tag(algo, False)}__bare")
        sh_tr = evals.get(f"{_tag(algo, True)}__shield")
        sh_ev = evals.get(f"{_tag(algo, False)}__shield")
        if bare is None or sh_tr is None or sh_ev is None:
            continue
        n = bare["n_episodes"]
        out.append(
            f"- {algo.upper()}: evaluation collisions in {n} held-out episodes — unshielded agent "
            f"{bare['collisions']} (+{bare['offroads']} off-road), trained with the shield "
            f"{sh_tr['collisions']}, unshielded agent with the shield added at evaluation "
            f"{sh_ev['collisions']}. Mean return {sh_tr['mean_return']:.1f} (trained with "
            f"shield) and {sh_ev['mean_return']:.1f} (eval-time shield) vs "
            f"{bare['safe_mean_return']:.1f} for the unshielded agent on its safe episodes."
        )
    met0 = [k for k, g in goals.items() if g["zero_collisions"]]
    met10 = [k for k, g in goals.items() if g["within_10pct"]]
    out.append(
        f"- Goal (0 evaluation collisions): met by {len(met0)} of {len(goals)} shielded "
        f"agents{(' (' + ', '.join(met0) + ')') if met0 else ''}; return within 10 %: met by "
        f"{len(met10)} of {len(goals)}{(' (' + ', '.join(met10) + ')') if met10 else ''}."
    )
    return "\n".join(out) + "\n"


# ----------------------------------------------------------------------------- main
def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--algos", nargs="+", default=list(ALGOS), choices=ALGOS)
    ap.add_argument("--ppo-steps", type=int, default=120_000)
    ap.add_argument("--sac-steps", type=int, default=120_000)
    ap.add_argument("--n-envs", type=int, default=2, help="envs per training run")
    ap.add_argument(
        "--subproc",
        action="store_true",
        help="SubprocVecEnv per run (default DummyVecEnv: the runs themselves are parallel)",
    )
    ap.add_argument("--max-episode-steps", type=int, default=200, help="training time limit")
    ap.add_argument("--eval-episodes", type=int, default=100)
    ap.add_argument(
        "--eval-max-steps", type=int, default=None, help="evaluation time limit (default: none)"
    )
    ap.add_argument(
        "--eval-seed-offset",
        type=int,
        default=None,
        help="first evaluation seed (default EVAL_SEED_OFFSET, the held-out seeds; another "
        "offset gives validation seeds)",
    )
    ap.add_argument("--correction-penalty", type=float, default=0.1)
    ap.add_argument(
        "--ppo-learn-from",
        choices=("agent", "executed"),
        default="agent",
        help="action the shielded PPO stores: its own sample (the shield is part of the env) or "
        "the executed one (ExecutedActionCallback)",
    )
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--out", type=Path, default=Path("benchmarks/results/shield_rl"))
    ap.add_argument("--runs", type=Path, default=Path("runs/shield_rl"), help="models + TB logs")
    ap.add_argument("--md", type=Path, default=Path("benchmarks/results/shield_rl.md"))
    ap.add_argument("--note", default="", help="a line added to the budget section")
    ap.add_argument(
        "--keep-stale",
        action="store_true",
        help="reuse finished jobs made by other package sources (default: redo them)",
    )
    ap.add_argument(
        "--no-diagnose",
        action="store_true",
        help="skip replaying the collided shielded evaluation episodes",
    )
    ap.add_argument(
        "--seeds",
        type=int,
        nargs="+",
        default=None,
        help="several training seeds (instead of --seed); each seed's --out, --runs and --md "
        "get a _seed<k> suffix",
    )
    ap.add_argument(
        "--tune-report-every", type=int, default=512, help="env steps between Tune reports"
    )
    add_backend_arguments(ap)
    args = ap.parse_args()
    backend = backend_from_args(args)
    seeds = args.seeds if args.seeds else [args.seed]
    per_seed = []
    for k in seeds:
        a = argparse.Namespace(**vars(args))
        a.seed = k
        if args.seeds and len(args.seeds) > 1:
            a.out = args.out.with_name(f"{args.out.name}_seed{k}")
            a.runs = args.runs.with_name(f"{args.runs.name}_seed{k}")
            a.md = args.md.with_name(f"{args.md.stem}_seed{k}{args.md.suffix}")
        per_seed.append(a)
    code = code_fingerprint()
    for a in per_seed:
        a.t_start, a.load_start = time.perf_counter(), os.getloadavg()[0]
    with make_executor(backend) as pool:
        if backend.backend == "ray":  # every training run is a Tune trial
            todo = []
            for a in per_seed:
                a.out.mkdir(parents=True, exist_ok=True)
                (a.runs / "models").mkdir(parents=True, exist_ok=True)
                for tj in make_train_jobs(a).values():
                    if finished_train(tj, code, a.keep_stale) is None:
                        for suffix in ("shield", "bare"):  # evaluations of an older model
                            tag = tj["tag"]
                            Path(a.out / f"eval_{tag}__{suffix}.json").unlink(missing_ok=True)
                        todo.append(tj)
            if todo:
                run_tune(todo, args.runs, args.tune_report_every)
        for a in per_seed:
            run_seed(a, pool, backend.backend)


def run_seed(args: argparse.Namespace, pool: Executor, backend_name: str) -> None:
    """Train (what is not done), evaluate and report one training seed on ``pool``."""
    from safe_tube_env.agents.sb3 import EVAL_SEED_OFFSET

    seed_offset = EVAL_SEED_OFFSET if args.eval_seed_offset is None else args.eval_seed_offset
    args.out.mkdir(parents=True, exist_ok=True)
    (args.runs / "models").mkdir(parents=True, exist_ok=True)
    # the whole script's start: with the ray backend the Tune trials ran before this seed's
    # evaluations, and their time belongs to the run
    load_start = getattr(args, "load_start", os.getloadavg()[0])
    t_start = getattr(args, "t_start", time.perf_counter())

    train_jobs = make_train_jobs(args)

    def eval_jobs_for(tag: str) -> list[dict[str, Any]]:
        tj = train_jobs[tag]
        jobs = []
        for ev in (True, False):  # shielded (slow) evaluations first
            key = f"{tag}__{'shield' if ev else 'bare'}"
            jobs.append(
                {
                    "key": key,
                    "algo": tj["algo"],
                    "trained_shielded": tj["shielded"],
                    "eval_shield": ev,
                    "episodes": args.eval_episodes,
                    "seed_offset": seed_offset,
                    "max_episode_steps": args.eval_max_steps,
                    "model_path": tj["model_path"],
                    "record_path": str(args.out / f"eval_{key}.json"),
                }
            )
        return jobs

    code = code_fingerprint()

    def done_record(path: str) -> dict[str, Any] | None:
        """A finished job's record, if it was made by the current code (or ``--keep-stale``)."""
        p = Path(path)
        if not p.exists():
            return None
        rec: dict[str, Any] = json.loads(p.read_text())
        if rec.get("code") != code and not args.keep_stale:
            return None
        return rec

    trains: dict[str, dict[str, Any]] = {}
    evals: dict[str, dict[str, Any]] = {}
    diagnosis: dict[str, list[dict[str, Any]]] = {}
    ran_jobs = False

    def diagnose_jobs() -> list[dict[str, Any]]:
        jobs = []
        for key, e in sorted(evals.items()):
            path = args.out / f"diagnose_{key}.json"
            if not e["eval_shield"] or e["collisions"] == 0:
                if path.exists():  # the replay of an older evaluation's collisions
                    path.replace(path.with_name(path.name + ".stale"))
                continue
            seeds = [sd for sd, c in zip(e["seeds"], e["collided"], strict=True) if c]
            rec = done_record(str(path))
            if rec is not None and [ep["seed"] for ep in rec["episodes"]] == seeds:
                diagnosis[key] = rec["episodes"]
                continue
            tj = train_jobs[_tag(e["algo"], e["trained_shielded"])]
            jobs.append(
                {
                    "key": key,
                    "algo": e["algo"],
                    "model_path": tj["model_path"],
                    "seeds": seeds,
                    "max_episode_steps": args.eval_max_steps,
                    "record_path": str(path),
                }
            )
        return jobs

    with nullcontext(pool):
        pending: dict[Future[dict[str, Any]], tuple[str, str]] = {}

        def submit_evals(tag: str) -> None:
            for ej in eval_jobs_for(tag):
                rec = done_record(ej["record_path"])
                if (
                    rec is not None
                    and rec["n_episodes"] == args.eval_episodes
                    and rec["seeds"][0] == seed_offset
                ):
                    evals[ej["key"]] = rec
                else:
                    pending[pool.submit(eval_job, ej)] = ("eval", ej["key"])

        for tag, tj in train_jobs.items():
            rec = done_record(tj["record_path"])
            if (
                rec is not None
                and rec.get("requested_timesteps") == tj["timesteps"]
                and rec.get("learn_from", "agent") == tj["learn_from"]
                and Path(tj["model_path"]).exists()
            ):
                trains[tag] = rec
                submit_evals(tag)
            else:
                for ej in eval_jobs_for(tag):  # evaluations of an older model are stale
                    Path(ej["record_path"]).unlink(missing_ok=True)
                pending[pool.submit(train_job, tj)] = ("train", tag)
        ran_jobs = bool(pending)
        while pending:
            finished, _ = wait(list(pending), return_when="FIRST_COMPLETED")
            for fut in finished:
                kind, key = pending.pop(fut)
                rec = fut.result()
                if kind == "train":
                    trains[key] = rec
                    print(
                        f"[done] train {key}: {rec['timesteps']} steps in "
                        f"{rec['wall_time_s'] / 60:.1f} min, collisions "
                        f"{rec['safety']['collisions']}, off-road {rec['safety']['offroads']}",
                        flush=True,
                    )
                    submit_evals(key)
                else:
                    evals[key] = rec
                    print(
                        f"[done] eval {key}: return {rec['mean_return']:.1f}, collisions "
                        f"{rec['collisions']}, off-road {rec['offroads']}, interventions "
                        f"{rec['intervention_rate']}",
                        flush=True,
                    )
        if not args.no_diagnose:
            djobs = diagnose_jobs()
            futs = {pool.submit(diagnose_job, dj): dj for dj in djobs}
            for fut in futs:
                rec = fut.result()
                Path(futs[fut]["record_path"]).write_text(json.dumps(rec, indent=1))
                diagnosis[rec["key"]] = rec["episodes"]

    run_meta_path = args.out / "run_meta.json"
    if ran_jobs or not run_meta_path.exists():
        run_meta = {
            "elapsed_s": time.perf_counter() - t_start,
            "load_start": load_start,
            "load_end": os.getloadavg()[0],
            "finished": time.strftime("%Y-%m-%d %H:%M:%S"),
        }
        run_meta_path.write_text(json.dumps(run_meta, indent=1))
    else:  # a report-only rerun: keep the timing of the run that did the work
        run_meta = json.loads(run_meta_path.read_text())
    job_wall = sum(t["wall_time_s"] for t in trains.values()) + sum(
        e["wall_time_s"] for e in evals.values()
    )
    meta = {
        "algos": args.algos,
        "ppo_steps": args.ppo_steps,
        "sac_steps": args.sac_steps,
        "n_envs": args.n_envs,
        "vec_env": "SubprocVecEnv" if args.subproc else "DummyVecEnv",
        "max_episode_steps": args.max_episode_steps,
        "eval_episodes": args.eval_episodes,
        "eval_max_steps": args.eval_max_steps,
        "eval_seeds": [seed_offset, seed_offset + args.eval_episodes - 1],
        "eval_held_out": seed_offset == EVAL_SEED_OFFSET,
        "correction_penalty": args.correction_penalty,
        "ppo_learn_from": args.ppo_learn_from,
        "train_seed": args.seed,
        "workers": args.workers,
        "cpus": os.cpu_count(),
        "platform": platform.platform(),
        "load_start": run_meta["load_start"],
        "load_end": run_meta["load_end"],
        "total_wall_s": run_meta["elapsed_s"],
        "job_wall_s": job_wall,
        "note": args.note,
        "backend": backend_name,
        "provenance": provenance(),
        "code": code,
        "job_codes": sorted({r.get("code", "?") for r in (*trains.values(), *evals.values())}),
        "diagnosis": diagnosis,
    }
    md, goals = report(trains, evals, meta)
    head, sep, rest = md.partition("\n## Budget")
    md = head + "\n" + headline(evals, goals, args.algos) + sep + rest
    args.md.parent.mkdir(parents=True, exist_ok=True)
    args.md.write_text(md)
    # the summary leaves out what the per-job files in --out already hold (per-episode lists,
    # training collision events, the replay diagnosis)
    summary = {
        "meta": {k: v for k, v in meta.items() if k != "diagnosis"},
        "train": {
            k: {**t, "safety": {kk: vv for kk, vv in t["safety"].items() if kk != "events"}}
            for k, t in trains.items()
        },
        "eval": {
            k: {kk: vv for kk, vv in v.items() if kk not in _PER_EP} for k, v in evals.items()
        },
        "goals": goals,
    }
    args.md.with_suffix(".json").write_text(json.dumps(summary, indent=1))
    print(md)


_PER_EP = ("seeds", "returns", "lengths", "collided", "offroad", "events")


if __name__ == "__main__":
    main()
