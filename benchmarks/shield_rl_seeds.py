"""Shielded RL over several training seeds: one table from the summaries of ``shield_rl.py`` runs.

Each run of ``benchmarks/shield_rl.py`` trains one agent per algorithm and mode with one training
seed, so its return ratios carry the spread of single RL runs (the unshielded reference agent in
particular). This script reads the ``.json`` summaries that those runs wrote next to their
Markdown reports and tabulates, per shielded agent, the evaluation collisions, the mean return,
the reference (the unshielded agent's mean return on its safe episodes, same training seed) and
both ratios for every seed, with their mean over seeds.

Usage::

    python benchmarks/shield_rl.py --seed 1 --out benchmarks/results/shield_rl_seed1 \
        --md benchmarks/results/shield_rl_seed1.md --runs runs/shield_rl_seed1
    python benchmarks/shield_rl_seeds.py benchmarks/results/shield_rl.json \
        benchmarks/results/shield_rl_seed1.json --md benchmarks/results/shield_rl_seeds.md
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any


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
    agents: list[str] = []
    for _, s in runs:
        for name in s["goals"]:
            if name not in agents:
                agents.append(name)
    lines = [
        "| shielded agent | training seed | sources | eval collisions | mean return | "
        "reference (unshielded, safe eps) | ratio | same-seed ratio | within 10 % |",
        "|---|---:|---|---:|---:|---:|---:|---:|---|",
    ]
    for name in agents:
        ratios: list[float] = []
        same: list[float] = []
        collisions = 0
        for _, s in runs:
            g = s["goals"].get(name)
            if g is None:
                continue
            ratio = g.get("ratio")
            same_ratio = g.get("same_seed_ratio")
            if ratio is not None:
                ratios.append(float(ratio))
            if same_ratio is not None:
                same.append(float(same_ratio))
            collisions += int(g["collisions"])
            lines.append(
                f"| {name} | {s['meta'].get('train_seed', '?')} | `{s['meta'].get('code', '?')}` | "
                f"{g['collisions']} | {g['mean_return']:.1f} | {g['reference_return']:.1f} | "
                f"{_fmt(ratio)} | {_fmt(same_ratio)} | "
                f"{'met' if g['within_10pct'] else 'NOT met'} |"
            )
        if len(ratios) > 1:
            lines.append(
                f"| **{name}, mean over {len(ratios)} seeds** | | | {collisions} (total) | | | "
                f"**{sum(ratios) / len(ratios):.3f}** | **{sum(same) / max(len(same), 1):.3f}** | "
                f"{'met' if sum(ratios) / len(ratios) >= 0.9 else 'NOT met'} |"
            )
    return "\n".join(lines) + "\n"


def _fmt(x: float | None) -> str:
    return "–" if x is None else f"{x:.3f}"


def main(argv: list[str] | None = None) -> int:
    """Command-line entry."""
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("summaries", nargs="+", type=Path, help="shield_rl.py .json summaries")
    ap.add_argument("--md", type=Path, default=Path("benchmarks/results/shield_rl_seeds.md"))
    args = ap.parse_args(argv)
    runs = [(p, load_summary(p)) for p in args.summaries]
    text = (
        "# Shielded RL over training seeds\n\n"
        "Produced by `benchmarks/shield_rl_seeds.py` from "
        + ", ".join(f"`{p}`" for p, _ in runs)
        + ". Each seed is one full `benchmarks/shield_rl.py` run (the same budget, the same "
        "100 held-out evaluation seeds); ratio = the shielded agent's mean return / the "
        "unshielded agent's mean return on its safe episodes (the same training seed); the goal "
        "is a ratio >= 0.9.\n\n" + seed_table(runs)
    )
    args.md.write_text(text)
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
