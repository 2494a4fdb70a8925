#!/usr/bin/env python3
"""Which results files describe the current package sources, and which older ones.

For every benchmark quoted in the README (:data:`RESULTS`), reads the package-source
fingerprint the results file was written on (the ``code`` field of its episode records, the
provenance line ``... on package sources `<fp>`.`` that the scripts write, or the first
``sources `<fp>``` in its text; else the fingerprint named by the commit that last changed the
file, marked ``*``) and its date (the provenance line, else that commit's date), and compares
the fingerprint with :func:`safe_tube_env.evaluation.code_fingerprint` of the sources installed
now. ``make bench-all`` ends with this table.

Usage::

    python benchmarks/results_status.py [--md FILE]
"""

from __future__ import annotations

import argparse
import json
import re
import subprocess
import sys
from collections import Counter
from dataclasses import dataclass
from pathlib import Path

from safe_tube_env.evaluation import code_fingerprint

ROOT = Path(__file__).resolve().parents[1]
HEX = r"[0-9a-f]{12}"


@dataclass(frozen=True)
class Result:
    """One README row: what it measures, its results file and the target that reruns it."""

    name: str
    path: str
    target: str


RESULTS: tuple[Result, ...] = (
    Result("env throughput", "benchmarks/results/env_throughput.md", "bench-all"),
    Result("prediction soundness", "benchmarks/results/prediction_soundness.md", "bench-all"),
    Result("Frenet planner", "benchmarks/results/planner.md", "bench-all"),
    Result("GP update and coverage", "benchmarks/results/gp.md", "bench-all"),
    Result("QP backends", "benchmarks/results/qp_solvers.md", "bench-all"),
    Result("shield step timing", "benchmarks/results/shield_timing.md", "bench-all"),
    Result("soak, 10^5 shielded steps", "benchmarks/results/soak.json", "bench-all"),
    Result(
        "nominal vs tube MPC, 300 seeds",
        "benchmarks/results/nominal_vs_tube_full/episodes.jsonl",
        "bench-all",
    ),
    Result(
        "tube MPC with the oracle W",
        "benchmarks/results/nominal_vs_tube_oracle/episodes.jsonl",
        "bench-all",
    ),
    Result(
        "strong and extreme noise",
        "benchmarks/results/nominal_vs_tube_noise/episodes.jsonl",
        "bench-all",
    ),
    Result(
        "sensor model at extreme noise", "benchmarks/results/sensor_model/results.md", "bench-all"
    ),
    Result("nominal MPC noise sweep", "benchmarks/results/nominal_noise_sweep.md", "bench-all"),
    Result("IRIS vs Drake", "benchmarks/results/iris_vs_drake.md", "bench-peers"),
    Result("set computations vs pycddlib", "benchmarks/results/sets.md", "bench-peers"),
    Result("shielded RL, 3 training seeds", "benchmarks/results/shield_rl_seeds.md", "bench-rl"),
)


def _git(*args: str) -> str:
    out = subprocess.run(["git", "-C", str(ROOT), *args], capture_output=True, text=True)
    return out.stdout.strip() if out.returncode == 0 else ""


def fingerprint_and_date(path: Path) -> tuple[str | None, str | None, bool]:
    """(fingerprint, date ``YYYY-MM-DD``, whether both come from git rather than the file).

    Raises
    ------
    FileNotFoundError
        If ``path`` does not exist.
    """
    text = path.read_text()
    fp: str | None = None
    date: str | None = None
    if path.suffix == ".jsonl":
        codes = Counter(json.loads(line).get("code") for line in text.splitlines() if line.strip())
        fp = codes.most_common(1)[0][0] if codes else None
    elif path.suffix == ".json":
        codes = Counter(re.findall(rf'"code": "({HEX})"', text))
        fp = codes.most_common(1)[0][0] if codes else None
    m = re.search(rf"Written on (\d{{4}}-\d\d-\d\d)[^\n]*package sources `({HEX})`", text)
    if m:
        date, fp = m.group(1), fp or m.group(2)
    if fp is None:
        m2 = re.search(rf"sources `({HEX})`", text)
        fp = m2.group(1) if m2 else None
    from_git = False
    rel = str(path.relative_to(ROOT)) if path.is_relative_to(ROOT) else str(path)
    if fp is None:
        subject = _git("log", "-1", "--format=%s", "--", rel)
        m3 = re.search(HEX, subject)
        fp, from_git = (m3.group(0), True) if m3 else (None, from_git)
    if date is None:
        date = _git("log", "-1", "--format=%cs", "--", rel) or None
        if date is None:
            m4 = re.search(r"\b(20\d\d-\d\d-\d\d)\b", text)
            date = m4.group(1) if m4 else None
    return fp, date, from_git


def status_table(results: tuple[Result, ...] = RESULTS, current: str | None = None) -> str:
    """The Markdown table of :data:`RESULTS` against the current (or given) fingerprint."""
    now = current or code_fingerprint()
    lines = [
        f"Package sources now: `{now}`.",
        "",
        "| benchmark | results file | sources | date | status | rerun with |",
        "|---|---|---|---|---|---|",
    ]
    for r in results:
        p = ROOT / r.path
        if not p.exists():
            lines.append(f"| {r.name} | `{r.path}` | - | - | **missing** | `make {r.target}` |")
            continue
        fp, date, from_git = fingerprint_and_date(p)
        mark = "*" if from_git else ""
        if fp is None:
            state = "sources not recorded"
        elif fp == now:
            state = "current"
        else:
            state = "older sources"
        fp_cell = f"`{fp}`{mark}" if fp else "-"
        lines.append(
            f"| {r.name} | `{r.path}` | {fp_cell} | {date or '-'} | {state} | `make {r.target}` |"
        )
    lines += ["", "`*`: the fingerprint named by the commit that last changed the file."]
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    """Print the table (and write it with ``--md``)."""
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--md", type=Path, default=None, help="also write the table here")
    args = ap.parse_args(argv)
    table = status_table()
    if args.md is not None:
        args.md.write_text(table)
    print(table)
    return 0


if __name__ == "__main__":
    sys.exit(main())
