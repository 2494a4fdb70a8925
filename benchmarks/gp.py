"""Benchmark of the online GP disturbance learner (``safe_tube_env.learning.DisturbanceGP``).

Three parts, all measured in one run (timings on the shared machines vary by 30-50 % between
runs; compare only within one run):

1. **Timing** of one control step, ``bound(x_k)`` then ``update(x_k, r_k)`` (the shield's order,
   DESIGN §2), over a long synthetic stream with the default configuration (window of 50
   points), including the periodic hyperparameter fits: median, p99, mean, max, and the same
   statistics without the fit steps.  Also the same step when ``bound`` is asked at another
   state (no shared solve), and the old default window of 200 points for reference.
2. **Naive baseline** in the same run: a full refit per step (kernel matrix, Cholesky, solves,
   prediction) at fixed hyperparameters, against the incremental learner at the same
   hyperparameters; ratio of medians and the largest difference of the returned boxes.
3. **Environment coverage**: roll out ``gymnasium.make("SafeTube-v0", scenario=...,
   noise=...)`` (curve and overtake; presets "paper" and "strong", and "paper" with a faster
   perception walk) with a simple lane-keeping controller plus random action noise, compute the
   residual of every perceived transition against the controllers' nominal
   ``KinematicBicycle``, feed it online to several learners (``LEARNERS``: the default at
   ``c = 3``, with conformal calibration, the old long-window defaults, and the default with its
   window carried across episodes) and count how often it fell inside the box each issued at
   that state just before (per output and jointly).

Usage::

    OPENBLAS_NUM_THREADS=1 python benchmarks/gp.py [--steps 5000] [--episodes 6]

Writes ``benchmarks/results/gp.md`` and ``benchmarks/results/gp.json``.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from pathlib import Path
from typing import Any

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np
import scipy.linalg

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from safe_tube_env.learning import (
    DisturbanceBound,
    DisturbanceGP,
    GPConfig,
    GPHyperparameters,
    state_residual,
)
from safe_tube_env.provenance import with_provenance

RESULTS = Path(__file__).resolve().parent / "results"
NOISE_HALF = np.array([0.2, 0.2, 0.2, 0.1])


def synthetic_stream(steps: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Random-walk states and residuals ``g(v, theta) + uniform noise``, shapes (steps, 4)."""
    rng = np.random.default_rng(seed)
    xs = np.zeros((steps, 4))
    x = np.array([0.0, 0.0, 10.0, 0.0])
    for k in range(steps):
        x[2] = np.clip(x[2] + 0.3 * rng.normal(), 0.0, 25.0)
        x[3] += 0.05 * rng.normal()
        xs[k] = x
    v, th = xs[:, 2], xs[:, 3]
    g = np.stack([0.1 * np.sin(th), 0.02 * v, 0.01 * v - 0.05, 0.01 * np.cos(th)], axis=1)
    return xs, g + rng.uniform(-NOISE_HALF, NOISE_HALF, (steps, 4))


def _stats(t_ms: np.ndarray) -> dict[str, float]:
    return {
        "median_ms": float(np.median(t_ms)),
        "p99_ms": float(np.percentile(t_ms, 99)),
        "mean_ms": float(np.mean(t_ms)),
        "max_ms": float(np.max(t_ms)),
    }


def bench_timing(
    xs: np.ndarray, rs: np.ndarray, cfg: GPConfig, modes: tuple[str, ...] = ("shared", "separate")
) -> dict[str, Any]:
    """Per-step time of ``bound`` + ``update`` over the stream, with the periodic fits."""
    warm = DisturbanceGP(cfg)  # JIT / cache load, first fit code paths
    for k in range(min(len(xs), 2 * cfg.min_points + 5)):
        warm.bound(xs[k])
        warm.update(xs[k], rs[k])
    out: dict[str, Any] = {}
    for mode in modes:
        gp = DisturbanceGP(cfg)
        times = np.empty(len(xs))
        fit_step = np.zeros(len(xs), dtype=bool)
        other = xs.copy()
        other[:, 2] += 0.5
        for k in range(len(xs)):
            fits = gp.n_fits
            xb = xs[k] if mode == "shared" else other[k]
            t0 = time.perf_counter()
            gp.bound(xb)
            gp.update(xs[k], rs[k])
            times[k] = time.perf_counter() - t0
            fit_step[k] = gp.n_fits > fits
        t_ms = 1e3 * times
        rec: dict[str, Any] = {"all": _stats(t_ms), "no_fit": _stats(t_ms[~fit_step])}
        rec["fit"] = _stats(t_ms[fit_step]) if fit_step.any() else {}
        rec["n_fits"] = int(fit_step.sum())
        out[mode] = rec
    out["steps"] = len(xs)
    return out


def naive_bound(
    X: np.ndarray,
    Y: np.ndarray,
    xq: np.ndarray,
    hyper: GPHyperparameters,
    col: np.ndarray,
    c: float,
) -> DisturbanceBound:
    """Full GP refit at fixed hyperparameters (R&W Alg. 2.1 from scratch), O(4 n^3).

    The squared distances per input column are computed once and shared by the four outputs.
    """
    mu = np.empty(4)
    var = np.empty(4)
    diff = X[:, None, :] - X[None, :, :]
    sq = np.moveaxis(diff * diff, -1, 0)  # (input_dim, n, n)
    for j in range(4):
        ls = hyper.length_scales[j][col]
        K = hyper.signal_var[j] * np.exp(-0.5 * np.tensordot(1.0 / ls**2, sq, axes=1))
        K[np.diag_indices_from(K)] += hyper.noise_var[j]
        L = np.linalg.cholesky(K)
        alpha = scipy.linalg.cho_solve((L, True), Y[:, j])
        dq = (X - xq) / ls
        ks = hyper.signal_var[j] * np.exp(-0.5 * np.sum(dq * dq, axis=-1))
        v = scipy.linalg.solve_triangular(L, ks, lower=True)
        mu[j] = ks @ alpha
        var[j] = max(hyper.signal_var[j] - v @ v, 0.0) + hyper.noise_var[j]
    half = c * np.sqrt(var)
    return DisturbanceBound(mu - half, mu + half)


def bench_naive(xs: np.ndarray, rs: np.ndarray, cfg: GPConfig, steps: int) -> dict[str, Any]:
    """Incremental vs full refit per step at the same fixed hyperparameters."""
    fitted = DisturbanceGP(cfg)
    for k in range(min(len(xs), 2 * cfg.n_max)):
        fitted.update(xs[k], rs[k])
    hyper = fitted.hyperparameters
    fixed = GPConfig(n_max=cfg.n_max, min_points=cfg.min_points, optimize=False)
    inc = DisturbanceGP(fixed)
    inc.set_hyperparameters(hyper)
    col = inc._col_group
    feats = inc.features(xs)
    t_inc = np.empty(steps)
    t_naive = np.empty(steps)
    max_diff = 0.0
    for k in range(steps):
        t0 = time.perf_counter()
        b = inc.bound(xs[k])
        inc.update(xs[k], rs[k])
        t_inc[k] = time.perf_counter() - t0
        lo = max(0, k - cfg.n_max)
        t0 = time.perf_counter()
        if k >= cfg.min_points:
            bn = naive_bound(feats[lo:k], rs[lo:k], feats[k], hyper, col, cfg.c)
        t_naive[k] = time.perf_counter() - t0
        if k >= cfg.min_points:
            max_diff = max(max_diff, float(np.max(np.abs(b.lo - bn.lo))))
    full = slice(cfg.n_max, steps)  # steps with a full window
    inc_med = float(np.median(t_inc[full])) * 1e3
    naive_med = float(np.median(t_naive[full])) * 1e3
    return {
        "steps": steps,
        "incremental_median_ms": inc_med,
        "naive_median_ms": naive_med,
        "ratio_naive_over_incremental": naive_med / inc_med,
        "max_abs_bound_difference": max_diff,
    }


class LaneKeeper:
    """Lane-keeping P controller on the perceived state (steering) and speed tracking."""

    def __init__(self, wheelbase: float, v_target: float, rng: np.random.Generator) -> None:
        self.wheelbase = wheelbase
        self.v_target = v_target
        self.rng = rng

    def physical(self, ego: np.ndarray, road: Any) -> np.ndarray:
        s, d = road.reference.to_frenet(ego[:2])
        _, _, th_ref, kappa = road.reference.evaluate(s)
        e_th = (ego[3] - float(th_ref) + math.pi) % (2 * math.pi) - math.pi
        delta = math.atan(self.wheelbase * float(kappa)) - 0.15 * float(d) - 0.8 * e_th
        a = 0.8 * (self.v_target - ego[2])
        return np.array([a, delta])


# learners compared on the same rollouts: name -> (config, reset at every episode start)
LEARNERS: dict[str, tuple[GPConfig, bool]] = {
    "default, c=3": (GPConfig(), True),
    "default + conformal(0.99)": (GPConfig(calibration="conformal"), True),
    "default + conformal(0.99) per output (the shield's)": (
        GPConfig(calibration="conformal", calibration_scores="per_output"),
        True,
    ),
    "n_max=200, min_points=20 (old defaults)": (
        GPConfig(n_max=200, min_points=20),
        True,
    ),
    "default, window kept across episodes": (GPConfig(), False),
}


def coverage_env(
    episodes: int, seed: int, max_steps: int, scenario: str, noise: Any
) -> dict[str, Any]:
    """Online coverage of W on the SafeTube env's perceived transitions, for every learner.

    One rollout per episode (lane keeper plus action noise) feeds all learners of ``LEARNERS``
    the same transitions; each counts whether the residual fell inside the box it issued at that
    state just before, per output and jointly, on the steps where the GP (not the prior box)
    answered.
    """
    import gymnasium as gym

    import safe_tube_env  # noqa: F401  (registers SafeTube-v0)
    from safe_tube_env.dynamics import KinematicBicycle

    env = gym.make("SafeTube-v0", scenario=scenario, noise=noise)
    base: Any = env.unwrapped
    scale = base.action_scale
    dt = float(base.dt)
    model = KinematicBicycle(wheelbase=base.config.wheelbase)
    rng = np.random.default_rng(seed)
    learners = {name: (DisturbanceGP(cfg), reset) for name, (cfg, reset) in LEARNERS.items()}
    counts: dict[str, dict[str, Any]] = {
        name: {"gp": 0, "gp_in": np.zeros(4), "gp_joint": 0, "prior": 0, "prior_joint": 0}
        for name in learners
    }
    halfwidths: dict[str, list[np.ndarray]] = {name: [] for name in learners}
    residuals = []
    steps = 0
    for ep in range(episodes):
        _, info = env.reset(seed=seed + ep)
        for gp, reset in learners.values():
            if reset:
                gp.reset()
        ctrl = LaneKeeper(base.config.wheelbase, float(rng.uniform(3.0, 6.0)), rng)
        x = np.asarray(info["perception"].ego, dtype=float)
        for _ in range(max_steps):
            u_cmd = ctrl.physical(x, info["perception"].road)
            action = scale.to_normalized(u_cmd) + rng.uniform(-0.3, 0.3, 2)
            action = np.clip(action, -1.0, 1.0).astype(np.float32)
            u = scale.to_physical(action)
            bounds = {name: gp.bound(x) for name, (gp, _) in learners.items()}
            _, _, term, trunc, info = env.step(action)
            x_next = np.asarray(info["perception"].ego, dtype=float)
            r = state_residual(x_next, model.step(x, u, dt))
            residuals.append(r)
            for name, (gp, _) in learners.items():
                b = bounds[name]
                inside = (r >= b.lo) & (r <= b.hi)
                cnt = counts[name]
                if gp.n_points < gp.config.min_points:
                    cnt["prior"] += 1
                    cnt["prior_joint"] += int(inside.all())
                else:
                    cnt["gp"] += 1
                    cnt["gp_in"] += inside
                    cnt["gp_joint"] += int(inside.all())
                    halfwidths[name].append(b.halfwidth)
                gp.update(x, r)
            steps += 1
            x = x_next
            if term or trunc:
                break
    env.close()
    res = np.asarray(residuals)
    nz = base.oracle_noise()
    out: dict[str, Any] = {
        "scenario": scenario,
        "noise": noise if isinstance(noise, str) else "custom",
        "perception_rate": nz.perception_rate,
        "episodes": episodes,
        "transitions": steps,
        "oracle_bound": base.oracle_disturbance_bound().tolist(),
    }
    out["residual_abs_max"] = np.max(np.abs(res), axis=0).tolist()
    out["residual_std"] = np.std(res, axis=0).tolist()
    excess = np.mean((res - res.mean(0)) ** 4, axis=0) / np.var(res, axis=0) ** 2 - 3.0
    out["residual_excess_kurtosis"] = excess.tolist()
    out["learners"] = {}
    for name, (gp, _) in learners.items():
        cnt = counts[name]
        n_gp = max(cnt["gp"], 1)
        out["learners"][name] = {
            "gp_steps": cnt["gp"],
            "per_output": (cnt["gp_in"] / n_gp).tolist(),
            "joint": cnt["gp_joint"] / n_gp,
            "prior_steps": cnt["prior"],
            "prior_joint": cnt["prior_joint"] / max(cnt["prior"], 1),
            "mean_halfwidth": np.mean(halfwidths[name], axis=0).tolist(),
            "c_effective_final": gp.c_effective,
            "noise_std_final": np.sqrt(gp.hyperparameters.noise_var).tolist(),
        }
    return out


def _fmt(v: list[float], p: int = 4) -> str:
    return "[" + ", ".join(f"{x:.{p}f}" for x in v) + "]"


def render(rec: dict[str, Any]) -> str:
    t = rec["timing"]
    lines = [
        "# DisturbanceGP benchmark",
        "",
        f"Written by `benchmarks/gp.py` on {rec['date']}; {t['steps']} steps, window "
        f"{rec['n_max']}, hyperparameter fit at {rec['min_points']} points and every "
        f"{rec['refit_every']} updates. Timings vary 30-50 % between runs on these machines.",
        "",
        "## Time per step (`bound(x_k)` + `update(x_k, r_k)`)",
        "",
        "| variant | median ms | p99 ms | mean ms | max ms |",
        "|---|---|---|---|---|",
    ]
    for mode, label in (("shared", "shield order (solve shared)"), ("separate", "bound elsewhere")):
        m = t[mode]
        for part, plabel in (("all", "all steps"), ("no_fit", "without fit steps")):
            s = m[part]
            lines.append(
                f"| {label}, {plabel} | {s['median_ms']:.3f} | {s['p99_ms']:.3f} | "
                f"{s['mean_ms']:.3f} | {s['max_ms']:.2f} |"
            )
        if m["fit"]:
            f = m["fit"]
            lines.append(
                f"| {label}, fit steps only ({m['n_fits']}) | {f['median_ms']:.2f} | "
                f"{f['p99_ms']:.2f} | {f['mean_ms']:.2f} | {f['max_ms']:.2f} |"
            )
    if "timing_n200" in rec:
        for part, plabel in (("all", "all steps"), ("no_fit", "without fit steps")):
            q = rec["timing_n200"]["shared"][part]
            lines.append(
                f"| n_max=200 (old default), shield order, {plabel} | {q['median_ms']:.3f} | "
                f"{q['p99_ms']:.3f} | {q['mean_ms']:.3f} | {q['max_ms']:.2f} |"
            )
    nv = rec["naive"]
    lines += [
        "",
        "Goal: <= 0.3 ms per step. "
        f"Measured median {t['shared']['all']['median_ms']:.3f} ms, "
        f"p99 {t['shared']['all']['p99_ms']:.3f} ms "
        f"(p99 without fit steps {t['shared']['no_fit']['p99_ms']:.3f} ms; the fit steps are "
        f"{100 * t['shared']['n_fits'] / t['steps']:.1f} % of all steps, so the overall p99 "
        "lands on them; the mean includes their amortized cost).",
        "",
        "## Naive full refit per step (same run, fixed hyperparameters)",
        "",
        f"Full window steps of a {nv['steps']}-step stream: incremental "
        f"{nv['incremental_median_ms']:.3f} ms, naive {nv['naive_median_ms']:.3f} ms, "
        f"ratio **{nv['ratio_naive_over_incremental']:.1f}x**; largest difference of the "
        f"boxes {nv['max_abs_bound_difference']:.1e}.",
        "",
        "## Coverage of W on SafeTube-v0 rollouts",
        "",
        "Lane-keeping controller (3-6 m/s target) plus uniform action noise ±0.3; residual = "
        "perceived next state - nominal KinematicBicycle(perceived state, applied command), in "
        "the global frame. All learners see the same transitions. Coverage counts the steps on "
        "which the GP answered (the first `min_points` steps of a window use the prior box, "
        "listed separately). The perception error is a bounded random walk per episode "
        '(`NoiseConfig.perception_rate`); "reset" learners forget their window at each episode '
        "start, as the safety shield does.",
        "",
    ]
    for env in rec["env"]:
        lines += [
            f"### {env['scenario']}, noise '{env['noise']}' (perception_rate "
            f"{env['perception_rate']}), {env['episodes']} episodes, {env['transitions']} "
            "transitions",
            "",
            f"Residual |max| {_fmt(env['residual_abs_max'], 3)}, std "
            f"{_fmt(env['residual_std'], 3)}, excess kurtosis "
            f"{_fmt(env['residual_excess_kurtosis'], 2)}; oracle worst-case bound "
            f"{_fmt(env['oracle_bound'], 3)}.",
            "",
            "| learner | GP steps | per output [p_x, p_y, v, theta] | joint | mean halfwidth | "
            "final c_eff | prior-box steps (joint) |",
            "|---|---|---|---|---|---|---|",
        ]
        for name, e in env["learners"].items():
            lines.append(
                f"| {name} | {e['gp_steps']} | {_fmt(e['per_output'])} | **{e['joint']:.4f}** | "
                f"{_fmt(e['mean_halfwidth'], 3)} | {e['c_effective_final']:.2f} | "
                f"{e['prior_steps']} ({e['prior_joint']:.3f}) |"
            )
        lines.append("")
    main = [e["learners"]["default, c=3"]["joint"] for e in rec["env"]]
    lines += [
        f"Goal: >= 98 % joint at c = 3. Default learner: min {min(main):.4f}, "
        f"mean {np.mean(main):.4f} over the {len(main)} rollouts above.",
        "",
        "Why the defaults are a 50-point window first fitted at 30 points: with the correlated "
        "perception error (a slowly drifting bias per episode, not a function of the GP inputs "
        "[v, theta]) the old 200-point window averaged over several bias levels, so its mean "
        "lagged the current bias, and its first fit on 20 points often explained noise by short "
        "length scales (overconfident boxes). It covered 89.7 % jointly in the previous run of "
        "this benchmark, which kept one window across episodes, and stays below 99 % with a reset "
        "per episode (table rows 'old defaults'). The short window keeps the GP local in time. "
        "A new episode draws a new bias, so the window must be reset at episode starts (the "
        "shield does; rows 'window kept across episodes' show what happens otherwise, mostly "
        "in the first seconds of each episode). No calibration beyond c = 3 is needed; the "
        "conformal variant is shown for comparison.",
    ]
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=5000)
    ap.add_argument("--naive-steps", type=int, default=1500)
    ap.add_argument("--episodes", type=int, default=8)
    ap.add_argument("--max-steps", type=int, default=800)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", type=Path, default=RESULTS / "gp.md")
    args = ap.parse_args(argv)
    cfg = GPConfig()
    xs, rs = synthetic_stream(args.steps, args.seed)
    rec: dict[str, Any] = {
        "date": time.strftime("%Y-%m-%d %H:%M"),
        "n_max": cfg.n_max,
        "min_points": cfg.min_points,
        "refit_every": cfg.refit_every,
    }
    rec["timing"] = bench_timing(xs, rs, cfg)
    print("timing", json.dumps(rec["timing"], indent=1))
    old = GPConfig(n_max=200, min_points=20)
    rec["timing_n200"] = bench_timing(xs, rs, old, modes=("shared",))
    print("timing n_max=200", json.dumps(rec["timing_n200"], indent=1))
    rec["naive"] = bench_naive(xs, rs, cfg, min(args.naive_steps, args.steps))
    print("naive", json.dumps(rec["naive"], indent=1))
    import dataclasses

    from safe_tube_env.envs import NOISE_PRESETS

    rec["env"] = []
    noises: list[tuple[str, Any]] = [("paper", "paper"), ("strong", "strong")]
    if NOISE_PRESETS["paper"].perception_rate != 0.1:
        fast = dataclasses.replace(NOISE_PRESETS["paper"], perception_rate=0.1)
        noises.append(("paper, rate 0.1", fast))
    for scenario in ("curve", "overtake"):
        for label, noise in noises:
            cov = coverage_env(args.episodes, args.seed, args.max_steps, scenario, noise)
            cov["noise"] = label
            rec["env"].append(cov)
            print("env", scenario, label, json.dumps(cov["learners"]["default, c=3"]))
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(with_provenance(render(rec)))
    args.out.with_suffix(".json").write_text(json.dumps(rec, indent=1) + "\n")
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
