"""Shielded RL over several training seeds: one table from the summaries of ``shield_rl.py`` runs.

Each run of ``benchmarks/shield_rl.py`` trains one agent per algorithm and mode with one training
seed, so its return ratios carry the spread of single RL runs (the unshielded reference agent in
particular). This script reads the ``.json`` summaries that those runs wrote next to their
Markdown reports and tabulates, per shielded agent, the evaluation collisions, the mean return,
the reference (the unshielded agent's mean return on its safe episodes, same training seed) and
both ratios for every seed, with their mean over seeds.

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
from pathlib import Path
from typing import Any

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


def seed_table(runs: list[tuple[Path, dict[str, Any]]]) -> str:
    """Markdown table: one row per shielded agent and training seed, plus the mean over seeds.

    Parameters
    ----------
    runs : list of (Path, dict)
        The summaries, each with the path it was read from.

    Returns
    -------
    str
        The Markdown text.
    """
    all_ratios = agent_ratios(runs)
    lines = [
        "| shielded agent | training seed | sources | steps (PPO / SAC) | eval collisions | "
        "mean return | reference (unshielded, safe eps) | ratio | same-seed ratio | within 10 % |",
        "|---|---:|---|---|---:|---:|---:|---:|---:|---|",
    ]
    for name, rec in all_ratios.items():
        ratios, same = rec["ratio"], rec["same_seed_ratio"]
        collisions = 0
        for _, s in runs:
            g = s["goals"].get(name)
            if g is None:
                continue
            ratio = g.get("ratio")
            same_ratio = g.get("same_seed_ratio")
            collisions += int(g["collisions"])
            meta = s["meta"]
            steps = f"{_steps(meta.get('ppo_steps'))} / {_steps(meta.get('sac_steps'))}"
            lines.append(
                f"| {name} | {meta.get('train_seed', '?')} | `{meta.get('code', '?')}` | "
                f"{steps} | {g['collisions']} | {g['mean_return']:.1f} | "
                f"{g['reference_return']:.1f} | "
                f"{_fmt(ratio)} | {_fmt(same_ratio)} | "
                f"{'met' if g['within_10pct'] else 'NOT met'} |"
            )
        if len(ratios) > 1:
            lines.append(
                f"| **{name}, mean over {len(ratios)} seeds** | | | | {collisions} (total) | | | "
                f"**{sum(ratios) / len(ratios):.3f}** | **{sum(same) / max(len(same), 1):.3f}** | "
                f"{'met' if sum(ratios) / len(ratios) >= 0.9 else 'NOT met'} |"
            )
    return "\n".join(lines) + "\n"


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
        "is a ratio >= 0.9.\n\n" + mixed + seed_table(runs)
    )
    if args.png is not None:
        plot_ratios(runs, args.png)
        text += f"\n![ratios]({args.png.name})\n"
    args.md.write_text(text)
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
