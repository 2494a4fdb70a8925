"""Closed-loop calibration of the disturbance GP's width: the data behind
``GPConfig.calibration_prior``.

Tube-MPC episodes (full stack, ``controller="tube"``, paper noise) on calibration seeds that no
benchmark uses (990000 + i, every scenario) are run with a given GP configuration, and every
transition the shield's GP learns from (the perceived state, the applied input and the
heading-frame residual) is recorded. Replaying those transitions through a fresh
:class:`~safe_tube_env.learning.DisturbanceGP` gives exactly the GP's predictions in the loop,
so for each GP configuration the closed-loop scores ``|r_j - mu_j| / sigma_j`` (out of sample:
predicted before the transition is learnt, only once the window holds ``min_points``) follow
without re-running the loop. The script prints, for the state-only GP (the default) and the
input-conditioned GP (``input_features=(0, 1)``):

* the per-output split-conformal quantile of the pooled scores at ``--level``
  (:func:`~safe_tube_env.learning.calibration.conformal_quantile`);
* the joint in-sample coverage of the box at those widths;
* the mean half-width of that box per output (what the tube pays for the coverage).

``--write`` stores the chosen configuration's quantiles in
``benchmarks/data/w_calibration.json`` (with seeds, level, counts and the code fingerprint),
which ``benchmarks/w_coverage.py`` reads as ``calibration_prior``.

Usage::

    PYTHONPATH=. python benchmarks/w_calibration.py --seeds 10 --write
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import time
from pathlib import Path
from typing import Any

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np
from numpy.typing import NDArray

from safe_tube_env.evaluation import code_fingerprint, run_episode
from safe_tube_env.learning import DisturbanceGP, GPConfig
from safe_tube_env.learning.calibration import conformal_quantile
from safe_tube_env.shield.config import SHIELD_GP

FloatArray = NDArray[np.float64]

SCENARIOS = ("overtake", "intersection", "curve")
CALIBRATION_SEED0 = 990000
"""First calibration seed; the benchmarks use seeds below 900000."""
DEFAULT_FILE = Path(__file__).parent / "data" / "w_calibration.json"
LEVEL = 0.9975
INPUT_GP = dataclasses.replace(SHIELD_GP, input_features=(0, 1))
"""The input-conditioned shield GP (``[v, theta, a, delta]`` inputs), without a prior width."""
CONFIGS: dict[str, GPConfig] = {"state": SHIELD_GP, "input": INPUT_GP}


class _Recorder:
    """Records every ``DisturbanceGP.update(x, r, u)`` call of this process."""

    def __init__(self) -> None:
        self.rows: list[tuple[FloatArray, FloatArray, FloatArray]] = []
        self._orig = DisturbanceGP.update

    def __enter__(self) -> _Recorder:
        orig, rows = self._orig, self.rows

        def update(gp: DisturbanceGP, x: Any, residual: Any, u: Any = None) -> None:
            uu = np.zeros(2) if u is None else np.asarray(u, dtype=float).copy()
            rows.append((np.asarray(x, float).copy(), np.asarray(residual, float).copy(), uu))
            orig(gp, x, residual, u)

        DisturbanceGP.update = update  # type: ignore[method-assign,assignment]
        return self

    def __exit__(self, *exc: object) -> None:
        DisturbanceGP.update = self._orig  # type: ignore[method-assign]


def collect(gp: GPConfig, scenarios: tuple[str, ...], seeds: list[int]) -> list[dict[str, Any]]:
    """Run the calibration episodes; per episode its record and its GP transitions."""
    out = []
    for scen in scenarios:
        for seed in seeds:
            with _Recorder() as rec:
                job = {"scenario": scen, "noise": "paper", "controller": "tube", "seed": seed}
                r = run_episode({**job, "gp": gp})
            x = np.array([t[0] for t in rec.rows]).reshape(-1, 4)
            res = np.array([t[1] for t in rec.rows]).reshape(-1, 4)
            u = np.array([t[2] for t in rec.rows]).reshape(-1, 2)
            out.append({"record": r, "x": x, "r": res, "u": u})
            print(
                f"  {scen} {seed}: {len(x)} transitions, coverage {r['coverage']:.4f}, "
                f"{r['mean_speed']:.1f} m/s",
                flush=True,
            )
    return out


def replay_scores(cfg: GPConfig, episodes: list[dict[str, Any]]) -> tuple[FloatArray, FloatArray]:
    """Closed-loop scores ``|r - mu| / sigma`` (n, 4) and the sigmas (n, 4) of ``cfg``'s GP.

    Each episode's transitions go through a fresh GP in their order; a transition is scored
    with the prediction made before it is learnt, once the window holds ``min_points``. An
    output's score is NaN until its first hyperparameter fit has landed (the regime that
    ``calibration_prior`` applies to).
    """
    scores, sigmas = [], []
    for ep in episodes:
        gp = DisturbanceGP(cfg)
        for x, r, u in zip(ep["x"], ep["r"], ep["u"], strict=True):
            uu = u if cfg.input_features else None
            if gp.n_points >= cfg.min_points:
                mu, sigma = gp.predict(x, uu)
                scores.append(np.where(gp.outputs_fitted, np.abs(r - mu) / sigma, np.nan))
                sigmas.append(sigma)
            gp.update(x, r, uu)
    return np.array(scores).reshape(-1, 4), np.array(sigmas).reshape(-1, 4)


def quantiles(scores: FloatArray, level: float) -> tuple[FloatArray, FloatArray]:
    """Per-output conformal quantile of the finite scores, and the number of them, (4,) each."""
    q = np.empty(scores.shape[1])
    m = np.empty(scores.shape[1])
    for j in range(scores.shape[1]):
        col = scores[np.isfinite(scores[:, j]), j]
        q[j] = conformal_quantile(col[:, None], level)[0]
        m[j] = len(col)
    return q, m


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seeds", type=int, default=10, help="calibration seeds per scenario")
    ap.add_argument("--level", type=float, default=LEVEL, help="per-output conformal level")
    ap.add_argument(
        "--collect-with",
        choices=tuple(CONFIGS),
        default="input",
        help="GP configuration the calibration episodes run with",
    )
    ap.add_argument("--prior", choices=tuple(CONFIGS), default="input", help="what --write stores")
    ap.add_argument("--write", action="store_true", help=f"write {DEFAULT_FILE.name}")
    ap.add_argument("--out", type=Path, default=DEFAULT_FILE)
    ap.add_argument("--save", type=Path, help="also save the transitions (npz) for analysis")
    args = ap.parse_args(argv)
    seeds = [CALIBRATION_SEED0 + i for i in range(args.seeds)]
    t0 = time.perf_counter()
    print(f"collecting with the {args.collect_with} GP, seeds {seeds[0]}..{seeds[-1]}", flush=True)
    episodes = collect(CONFIGS[args.collect_with], SCENARIOS, seeds)
    n_tr = sum(len(ep["x"]) for ep in episodes)
    if args.save is not None:
        arrays = {f"{k}{i}": ep[k] for i, ep in enumerate(episodes) for k in ("x", "r", "u")}
        np.savez_compressed(args.save, **arrays)
    print(f"\n{len(episodes)} episodes, {n_tr} transitions, {time.perf_counter() - t0:.0f} s")
    print(f"code {code_fingerprint()}, level {args.level} per output; an output is scored")
    print("once its first fit has landed; coverage and widths on the steps where all four have\n")
    print(
        "| GP | scores | quantile (lon, lat, v, theta) sigmas | joint coverage at them | "
        "mean half-width (lon m, lat m, v m/s, theta rad) |"
    )
    print("|---|---:|---|---:|---|")
    qs: dict[str, FloatArray] = {}
    counts: dict[str, int] = {}
    for name, cfg in CONFIGS.items():
        s, sig = replay_scores(cfg, episodes)
        q, m = quantiles(s, args.level)
        width = np.maximum(q, cfg.c)
        fitted = np.all(np.isfinite(s), axis=1)
        joint = float(np.mean(np.all(s[fitted] <= width, axis=1)))
        half = np.mean(sig[fitted] * width, axis=0)
        qs[name], counts[name] = q, int(m.min())
        print(
            f"| {name} | {len(s)} | ({', '.join(f'{v:.2f}' for v in q)}) | {100 * joint:.2f} % | "
            f"({', '.join(f'{v:.4f}' for v in half)}) |"
        )
    if args.write:
        data = {
            "level": args.level,
            "gp": args.prior,
            "input_features": list(CONFIGS[args.prior].input_features),
            "quantiles": [round(float(v), 4) for v in qs[args.prior]],
            "n_scores": counts[args.prior],
            "collected_with": args.collect_with,
            "scenarios": list(SCENARIOS),
            "seeds": [seeds[0], seeds[-1]],
            "noise": "paper",
            "controller": "tube",
            "code": code_fingerprint(),
        }
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(data, indent=2) + "\n")
        print(f"\nwrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
