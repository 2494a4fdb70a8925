"""Shielded RL over several training seeds: one table from the summaries of ``shield_rl.py`` runs.

Each run of ``benchmarks/shield_rl.py`` trains one agent per algorithm and mode with one training
seed, so its return ratios carry the spread of single RL runs (the unshielded reference agent in
particular). This script reads the ``.json`` summaries that those runs wrote next to their
Markdown reports and tabulates, per shielded agent, the evaluation collisions, the mean return,
the reference (the unshielded agent's mean return on its safe episodes, same training seed) and
both ratios for every seed, with their mean over seeds.

Each ratio also gets a 95 % bootstrap interval over the evaluation seeds (paired: the shielded and
the unshielded agent ran the same held-out seeds, so a resample draws seeds, not returns), read
from the per-episode records that ``shield_rl.py`` wrote to its ``--out`` directory (by default
the summary's path without ``.json``). The interval says how much of a run's distance to the 0.9
goal is the luck of 100 evaluation episodes; it does not include the training seed's spread,
which the rows over seeds show.

The runs must share the budget and the package sources (``meta``: PPO and SAC steps, training
time limit, evaluation episodes, correction penalty, ``code``); a mixed set is refused unless
``--allow-mixed``. With ``--png`` it also draws the ratios (one dot per seed, a bar for the mean,
the 0.9 goal as a line).

Usage::

    python benchmarks/shield_rl.py --seed 1 --out benchmarks/results/shield_rl_seed1 \
        --md benchmarks/results/shield_rl_seed1.md --runs runs/shield_rl_seed1
    python benchmarks/shield_rl_seeds.py benchmarks/results/shield_rl.json \
        benchmarks/results/shield_rl_seed1.json --md benchmarks/results/shield_rl_seeds.md \
        --png benchmarks/results/shield_rl_seeds.png
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

BUDGET_KEYS: tuple[str, ...] = (
    "ppo_steps",
    "sac_steps",
    "max_episode_steps",
    "eval_episodes",
    "correction_penalty",
    "code",
)
"""The ``meta`` entries that must agree between the runs of one table."""


def load_summary(path: Path) -> dict[str, Any]:
    """Read one ``shield_rl.py`` summary and check that it has what the table needs.

    Parameters
    ----------
    path : Path
        A ``.json`` summary written by ``benchmarks/shield_rl.py`` (``--md`` with ``.json``).

    Returns
    -------
    dict
        The summary, with keys ``meta``, ``train``, ``eval`` and ``goals``.
    """
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such summary (run benchmarks/shield_rl.py first)")
    summary: dict[str, Any] = json.loads(path.read_text())
    missing = [k for k in ("meta", "goals") if k not in summary]
    if missing:
        raise ValueError(f"{path}: not a shield_rl.py summary (missing {', '.join(missing)})")
    return summary


def check_same_budget(runs: list[tuple[Path, dict[str, Any]]]) -> None:
    """Refuse runs that differ in budget or package sources (:data:`BUDGET_KEYS`).

    Parameters
    ----------
    runs : list of (Path, dict)
        The summaries, each with the path it was read from.

    Raises
    ------
    ValueError
        Naming every differing key with its value per file.
    """
    diffs = []
    for key in BUDGET_KEYS:
        values = {str(p): s["meta"].get(key) for p, s in runs}
        if len({json.dumps(v) for v in values.values()}) > 1:
            diffs.append(f"{key}: " + ", ".join(f"{v!r} ({p})" for p, v in values.items()))
    if diffs:
        raise ValueError(
            "the runs differ in budget or sources (pass --allow-mixed to tabulate them anyway): "
            + "; ".join(diffs)
        )


N_BOOT = 10_000
"""Bootstrap resamples per interval."""

_AGENT_FILES: dict[str, tuple[str, str]] = {
    "trained with shield": ("shielded", "shield"),
    "eval-time shield only": ("unshielded", "shield"),
}
"""Shielded agent name (after ``"algo: "``) -> (training tag, evaluation mode) of its eval file."""


def bootstrap_ratios(
    shielded: Sequence[float],
    reference: Sequence[float],
    reference_safe: Sequence[bool],
    *,
    same_seeds: bool,
    n_boot: int = N_BOOT,
    seed: int = 0,
) -> np.ndarray:
    """Bootstrap resamples of a return ratio over paired evaluation seeds.

    Episode ``i`` of both agents ran on the same evaluation seed. A resample draws seeds with
    replacement and recomputes the ratio exactly as ``shield_rl.py`` does: with
    ``same_seeds=False`` the shielded agent's mean return over the drawn seeds divided by the
    reference agent's mean return over the drawn seeds it finished safely (the *ratio*); with
    ``same_seeds=True`` the draw is from the reference's safe seeds only and both means are
    over it (the *same-seed ratio*).

    Parameters
    ----------
    shielded, reference : sequence of float, shape (n,)
        Episode returns of the shielded and of the unshielded (reference) agent, same seeds.
    reference_safe : sequence of bool, shape (n,)
        Whether the reference agent's episode was safe (no collision, no off-road).
    same_seeds : bool
        Which ratio (above).
    n_boot : int, optional
        Number of resamples.
    seed : int, optional
        Seed of the resampling generator (the resamples are reproducible).

    Returns
    -------
    ndarray, shape (n_boot,)
        The resampled ratios; NaN for a resample without a safe reference episode or with a
        non-positive reference mean (all NaN when the data have none).

    Raises
    ------
    ValueError
        If the three sequences differ in length or are empty, or ``n_boot < 1``.
    """
    s = np.asarray(shielded, dtype=float)
    r = np.asarray(reference, dtype=float)
    m = np.asarray(reference_safe, dtype=bool)
    if not (s.shape == r.shape == m.shape) or s.ndim != 1 or s.size == 0:
        raise ValueError(
            "shielded, reference and reference_safe need the same non-zero length, got "
            f"{s.shape}, {r.shape}, {m.shape}"
        )
    if n_boot < 1:
        raise ValueError(f"n_boot must be >= 1, got {n_boot!r}")
    if not m.any():
        return np.full(n_boot, np.nan)
    if same_seeds:  # the draw is from the safe seeds only: all of them count for the reference
        s, r, m = s[m], r[m], np.ones(int(m.sum()), dtype=bool)
    idx = np.random.default_rng(seed).integers(0, s.size, size=(n_boot, s.size))
    safe = m[idx]
    with np.errstate(invalid="ignore", divide="ignore"):
        den = np.where(safe, r[idx], 0.0).sum(axis=1) / safe.sum(axis=1)
    num = s[idx].mean(axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(den > 0.0, num / den, np.nan)


def interval(samples: np.ndarray, level: float = 0.95) -> tuple[float, float]:
    """Percentile interval of the finite entries of ``samples`` (``(nan, nan)`` if none).

    Parameters
    ----------
    samples : ndarray, shape (n,)
        Bootstrap resamples.
    level : float, optional
        Coverage, in (0, 1).

    Returns
    -------
    (float, float)
        Lower and upper end.

    Raises
    ------
    ValueError
        If ``level`` is not in (0, 1).
    """
    if not 0.0 < level < 1.0:
        raise ValueError(f"level must be in (0, 1), got {level!r}")
    x = np.asarray(samples, dtype=float)
    x = x[np.isfinite(x)]
    if x.size == 0:
        return (float("nan"), float("nan"))
    alpha = 0.5 * (1.0 - level)
    lo, hi = np.quantile(x, [alpha, 1.0 - alpha])
    return (float(lo), float(hi))


def eval_records(summary_path: Path, eval_dir: Path | None = None) -> dict[str, dict[str, Any]]:
    """Per-episode evaluation records of one run, keyed like ``goals`` plus the references.

    Parameters
    ----------
    summary_path : Path
        The run's ``.json`` summary.
    eval_dir : Path, optional
        The run's ``--out`` directory; by default ``summary_path`` without its suffix.

    Returns
    -------
    dict
        ``{"<algo>: <shielded agent>": record, "<algo>: reference": record}`` for every
        ``eval_*.json`` found; a record has ``returns``, ``collided``, ``offroad``, ``seeds``.
        Missing files are left out (their intervals are then not shown).
    """
    d = summary_path.with_suffix("") if eval_dir is None else eval_dir
    out: dict[str, dict[str, Any]] = {}
    for algo in ("ppo", "sac"):
        files = {"reference": (f"{algo}_unshielded", "bare")}
        files.update({k: (f"{algo}_{t}", mode) for k, (t, mode) in _AGENT_FILES.items()})
        for name, (tag, mode) in files.items():
            path = d / f"eval_{tag}__{mode}.json"
            if path.is_file():
                rec = json.loads(path.read_text())
                if all(k in rec for k in ("returns", "collided", "offroad", "seeds")):
                    out[f"{algo}: {name}"] = rec
    return out


def run_resamples(
    summary_path: Path, eval_dir: Path | None = None, seed: int = 0
) -> dict[str, dict[str, np.ndarray]]:
    """Bootstrap resamples of both ratios for every shielded agent of one run.

    Parameters
    ----------
    summary_path : Path
        The run's ``.json`` summary.
    eval_dir : Path, optional
        Its ``--out`` directory (see :func:`eval_records`).
    seed : int, optional
        Seed of the resampling (one stream per agent and ratio).

    Returns
    -------
    dict
        ``{agent: {"ratio": samples, "same_seed_ratio": samples}}`` (each shape
        ``(N_BOOT,)``) for the agents whose episode records and reference records exist and
        ran the same seeds.
    """
    recs = eval_records(summary_path, eval_dir)
    out: dict[str, dict[str, np.ndarray]] = {}
    for i, (name, rec) in enumerate(sorted(recs.items())):
        algo, agent = name.split(": ", 1)
        ref = recs.get(f"{algo}: reference")
        if agent == "reference" or ref is None or list(rec["seeds"]) != list(ref["seeds"]):
            continue
        safe = [not (c or o) for c, o in zip(ref["collided"], ref["offroad"], strict=True)]
        out[name] = {
            key: bootstrap_ratios(
                rec["returns"], ref["returns"], safe, same_seeds=same, seed=seed + 2 * i + j
            )
            for j, (key, same) in enumerate((("ratio", False), ("same_seed_ratio", True)))
        }
    return out


def agent_ratios(runs: list[tuple[Path, dict[str, Any]]]) -> dict[str, dict[str, list[float]]]:
    """Per shielded agent, the ratio and the same-seed ratio of every run that has them.

    Parameters
    ----------
    runs : list of (Path, dict)
        The summaries.

    Returns
    -------
    dict
        ``{agent: {"ratio": [...], "same_seed_ratio": [...]}}`` in the order of ``runs``.
    """
    out: dict[str, dict[str, list[float]]] = {}
    for _, s in runs:
        for name, g in s["goals"].items():
            rec = out.setdefault(name, {"ratio": [], "same_seed_ratio": []})
            for key in ("ratio", "same_seed_ratio"):
                if g.get(key) is not None:
                    rec[key].append(float(g[key]))
    return out


def plot_ratios(runs: list[tuple[Path, dict[str, Any]]], path: Path) -> None:
    """Bar (mean over seeds) and dots (seeds) of both ratios per shielded agent, to ``path``.

    Parameters
    ----------
    runs : list of (Path, dict)
        The summaries.
    path : Path
        Image file (PNG).
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ratios = agent_ratios(runs)
    names = list(ratios)
    fig, axes = plt.subplots(1, 2, figsize=(11, 4), sharey=True)
    for ax, key, title in zip(
        axes,
        ("ratio", "same_seed_ratio"),
        ("all 100 seeds", "the unshielded agent's safe seeds"),
        strict=True,
    ):
        for i, name in enumerate(names):
            vals = ratios[name][key]
            if not vals:
                continue
            ax.bar(i, sum(vals) / len(vals), color="tab:green", alpha=0.45, width=0.6)
            ax.plot([i] * len(vals), vals, "o", color="tab:green", ms=5)
        ax.axhline(0.9, color="tab:red", ls="--", lw=1.2, label="goal 0.9")
        ax.set_xticks(range(len(names)), [n.replace(": ", "\n") for n in names], fontsize=8)
        ax.set_title(f"return ratio, {title}", fontsize=10)
        ax.grid(axis="y", alpha=0.3)
    axes[0].set_ylabel("shielded return / reference return")
    axes[0].legend(loc="lower left", fontsize=8)
    fig.suptitle(f"Shielded RL over {len(runs)} training seeds (bar: mean, dots: seeds)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def seed_table(runs: list[tuple[Path, dict[str, Any]]], seed: int = 0) -> str:
    """Markdown table: one row per shielded agent and training seed, plus the mean over seeds.

    Each ratio is followed by its 95 % bootstrap interval over the evaluation seeds
    (:func:`run_resamples`); the mean row's interval resamples every run independently and
    averages (the training seeds as given, only the evaluation seeds resampled).

    Parameters
    ----------
    runs : list of (Path, dict)
        The summaries, each with the path it was read from.
    seed : int, optional
        Seed of the bootstrap resampling.

    Returns
    -------
    str
        The Markdown text.
    """
    all_ratios = agent_ratios(runs)
    resamples = [run_resamples(p, seed=seed) for p, _ in runs]
    lines = [
        "| shielded agent | training seed | sources | steps (PPO / SAC) | eval collisions | "
        "mean return | reference (unshielded, safe eps) | ratio | ratio 95 % CI | same-seed "
        "ratio | same-seed 95 % CI | within 10 % |",
        "|---|---:|---|---|---:|---:|---:|---:|---|---:|---|---|",
    ]
    for name, rec in all_ratios.items():
        ratios, same = rec["ratio"], rec["same_seed_ratio"]
        collisions = 0
        for (_, s), res in zip(runs, resamples, strict=True):
            g = s["goals"].get(name)
            if g is None:
                continue
            ratio = g.get("ratio")
            same_ratio = g.get("same_seed_ratio")
            collisions += int(g["collisions"])
            meta = s["meta"]
            steps = f"{_steps(meta.get('ppo_steps'))} / {_steps(meta.get('sac_steps'))}"
            ci = res.get(name, {})
            lines.append(
                f"| {name} | {meta.get('train_seed', '?')} | `{meta.get('code', '?')}` | "
                f"{steps} | {g['collisions']} | {g['mean_return']:.1f} | "
                f"{g['reference_return']:.1f} | "
                f"{_fmt(ratio)} | {_ci(ci.get('ratio'))} | {_fmt(same_ratio)} | "
                f"{_ci(ci.get('same_seed_ratio'))} | "
                f"{'met' if g['within_10pct'] else 'NOT met'} |"
            )
        if len(ratios) > 1:
            mean_ci = {
                key: (
                    np.mean([r[name][key] for r in resamples], axis=0)
                    if all(name in r for r in resamples)
                    else None
                )
                for key in ("ratio", "same_seed_ratio")
            }
            lines.append(
                f"| **{name}, mean over {len(ratios)} seeds** | | | | {collisions} (total) | | | "
                f"**{sum(ratios) / len(ratios):.3f}** | {_ci(mean_ci['ratio'])} | "
                f"**{sum(same) / max(len(same), 1):.3f}** | {_ci(mean_ci['same_seed_ratio'])} | "
                f"{'met' if sum(ratios) / len(ratios) >= 0.9 else 'NOT met'} |"
            )
    return "\n".join(lines) + "\n"


def _ci(samples: np.ndarray | None) -> str:
    if samples is None:
        return "–"
    lo, hi = interval(samples)
    return "–" if not np.isfinite(lo) else f"[{lo:.2f}, {hi:.2f}]"


def _fmt(x: float | None) -> str:
    return "–" if x is None else f"{x:.3f}"


def _steps(n: Any) -> str:
    return "?" if n is None else f"{int(n) // 1000}k"


def main(argv: list[str] | None = None) -> int:
    """Command-line entry."""
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("summaries", nargs="+", type=Path, help="shield_rl.py .json summaries")
    ap.add_argument("--md", type=Path, default=Path("benchmarks/results/shield_rl_seeds.md"))
    ap.add_argument("--png", type=Path, default=None, help="also draw the ratios to this file")
    ap.add_argument(
        "--allow-mixed",
        action="store_true",
        help="tabulate runs with different budgets or sources",
    )
    args = ap.parse_args(argv)
    runs = [(p, load_summary(p)) for p in args.summaries]
    mixed = ""
    try:
        check_same_budget(runs)
    except ValueError as err:
        if not args.allow_mixed:
            raise
        mixed = (
            f"**Mixed runs (tabulated with `--allow-mixed`)**: {str(err).split(': ', 1)[1]}.\n\n"
        )
    text = (
        "# Shielded RL over training seeds\n\n"
        "Produced by `benchmarks/shield_rl_seeds.py` from "
        + ", ".join(f"`{p}`" for p, _ in runs)
        + ". Each seed is one full `benchmarks/shield_rl.py` run (the same budget, the same "
        "100 held-out evaluation seeds); ratio = the shielded agent's mean return / the "
        "unshielded agent's mean return on its safe episodes (the same training seed); the goal "
        "is a ratio >= 0.9. The 95 % intervals are paired bootstrap intervals over the 100 "
        f"evaluation seeds ({N_BOOT:,} resamples; the per-episode records of each run's "
        "`--out` directory): the part of a run's distance to the goal that is the luck of the "
        "evaluation episodes. They do not include the spread over training seeds.\n\n"
        + mixed
        + seed_table(runs)
    )
    if args.png is not None:
        plot_ratios(runs, args.png)
        text += f"\n![ratios]({args.png.name})\n"
    args.md.write_text(text)
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
