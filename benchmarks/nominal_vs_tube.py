"""Nominal vs tube MPC on the paper's scenarios: see :mod:`safe_tube_env.evaluation`.

Before the episodes start, the numba kernels are compiled once in this process (a short
warm-up episode per controller) and written to numba's cache, so that the worker processes load
them instead of each compiling them again. Results go to ``--out`` (default
``runs/nominal_vs_tube``, ignored by git): ``results.md``, ``episodes.jsonl`` and the figures.

Usage::

    python benchmarks/nominal_vs_tube.py --episodes 3 --workers 2 --out runs/demo
"""

from __future__ import annotations

import os
import sys
import time
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

from safe_tube_env.evaluation import main as benchmark_main
from safe_tube_env.evaluation import run_episode

DEFAULT_OUT = Path("runs/nominal_vs_tube")


def warm_up() -> float:
    """Compile (or load from numba's cache) every kernel of a shield step, once; seconds taken.

    One short intersection episode per controller goes through the prediction, the Frenet
    planner, IRIS, the GP, the (tube) MPC and the backup check, so that the kernels are in the
    cache before the worker processes start.
    """
    print(
        "Preparing the compiled kernels (numba). The first run on a machine compiles them "
        "(a few minutes); later runs load them from the cache in a few seconds...",
        flush=True,
    )
    t0 = time.perf_counter()
    for controller in ("nominal", "tube"):
        job = {"scenario": "intersection", "noise": "paper", "controller": controller}
        run_episode({**job, "seed": 0, "max_steps": 30})
    dt = time.perf_counter() - t0
    print(f"Kernels ready ({dt:.0f} s).", flush=True)
    return dt


def _out_dir(argv: list[str]) -> tuple[list[str], Path]:
    """``argv`` with ``--out`` set (the default if missing) and that folder."""
    for i, a in enumerate(argv):
        if a == "--out" and i + 1 < len(argv):
            return argv, Path(argv[i + 1])
        if a.startswith("--out="):
            return argv, Path(a.split("=", 1)[1])
    return [*argv, "--out", str(DEFAULT_OUT)], DEFAULT_OUT


def _ignored(path: Path) -> bool:
    """Whether git ignores ``path`` (False outside a git checkout)."""
    import subprocess

    try:
        probe = path / "episodes.jsonl"
        res = subprocess.run(["git", "check-ignore", "-q", str(probe)], capture_output=True)
    except OSError:
        return False
    return res.returncode == 0


def main(argv: list[str] | None = None) -> int:
    """Warm up, run the benchmark, and say where its files are."""
    args = list(sys.argv[1:] if argv is None else argv)
    if "-h" in args or "--help" in args:
        return benchmark_main(args, prog="nominal_vs_tube.py")
    args, out = _out_dir(args)
    print(f"Output folder: {out}/{' (ignored by git)' if _ignored(out) else ''}", flush=True)
    warm_up()
    rc = benchmark_main(args, prog="nominal_vs_tube.py")
    print(f"\nWritten to {out}/: results.md (the table), episodes.jsonl, *.png (the figures)")
    return rc


if __name__ == "__main__":
    sys.exit(main())
