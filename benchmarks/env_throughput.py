"""Raw environment throughput: SafeTube scenarios vs highway-env's ``highway-fast-v0``, one run.

Prints steps/s of every SafeTube scenario and of ``highway-fast-v0`` (uniformly random actions,
resets at episode ends included, no rendering, both created with ``gymnasium.make`` and stepped
through the same wrappers), and the ratio SafeTube / highway-fast (goal: >= 40x). For reference
it also runs every scenario with the traffic moved by highway-env's own vehicle objects
(``Traffic(backend="highway-env")``, the reference implementation the compiled IDM kernel
reproduces). Results go to ``benchmarks/results/env_throughput.md``.

Usage: ``python benchmarks/env_throughput.py [--seconds 5]``
"""

from __future__ import annotations

import argparse
import os
import platform
import time
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import gymnasium as gym

import safe_tube_env  # noqa: F401
from safe_tube_env.provenance import with_provenance

RESULTS = Path(__file__).resolve().parent / "results"
SCENARIOS = ("overtake", "intersection", "curve", "random")


def steps_per_second(env: gym.Env, seconds: float, seed: int = 0) -> tuple[float, int]:
    """Steps/s of ``env`` under uniformly random actions, resetting at episode ends.

    Returns
    -------
    steps_per_s : float
    resets : int
        Episodes started during the measurement.
    """
    env.action_space.seed(seed)
    env.reset(seed=seed)
    for _ in range(20):  # warm-up: compiled kernels, caches
        _, _, term, trunc, _ = env.step(env.action_space.sample())
        if term or trunc:
            env.reset()
    n = resets = 0
    t0 = time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        _, _, term, trunc, _ = env.step(env.action_space.sample())
        n += 1
        if term or trunc:
            env.reset()
            resets += 1
    return n / (time.perf_counter() - t0), resets


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=5.0, help="wall time per env, s")
    args = parser.parse_args()

    import highway_env  # noqa: F401  (registers highway-fast-v0)

    hw, hw_resets = steps_per_second(gym.make("highway-fast-v0"), args.seconds)
    rows = []
    for scenario in SCENARIOS:
        env = gym.make("SafeTube-v0", scenario=scenario, noise="paper")
        sps, resets = steps_per_second(env, args.seconds)
        ref = gym.make("SafeTube-v0", scenario=scenario, noise="paper")
        ref.unwrapped._traffic_backend = "highway-env"  # type: ignore[attr-defined]
        sps_ref, _ = steps_per_second(ref, args.seconds)
        rows.append((scenario, sps, sps / hw, resets, sps_ref, sps / sps_ref))
    lines = [
        "| env | steps/s | µs/step | ratio vs highway-fast-v0 | episodes reset | "
        "steps/s with highway-env traffic objects | speed-up of the compiled traffic |",
        "|---|---:|---:|---:|---:|---:|---:|",
        f"| highway-fast-v0 | {hw:.1f} | {1e6 / hw:.0f} | 1.0x | {hw_resets} | | |",
        *(
            f"| SafeTube {s} | {v:.0f} | {1e6 / v:.0f} | **{r:.1f}x** | {n} | {vr:.0f} | "
            f"{sp:.1f}x |"
            for s, v, r, n, vr, sp in rows
        ),
    ]
    table = "\n".join(lines)
    worst = min(r for _, _, r, _, _, _ in rows)
    print(table)
    print(f"min ratio: {worst:.1f}x (goal >= 40x)")
    RESULTS.mkdir(exist_ok=True)
    header = (
        "# Environment throughput (random actions, no rendering, one run)\n\n"
        f"Written by `benchmarks/env_throughput.py --seconds {args.seconds:g}` on "
        f"{time.strftime('%Y-%m-%d %H:%M')} ({platform.processor() or platform.machine()}, "
        f"Python {platform.python_version()}, OPENBLAS_NUM_THREADS="
        f"{os.environ.get('OPENBLAS_NUM_THREADS')}). Every env is created with "
        "`gymnasium.make` (same wrappers), stepped with uniformly random actions for "
        f"{args.seconds:g} s of wall time after a 20-step warm-up; episode resets are included. "
        "The machines are shared: absolute numbers vary by 30-50 % between runs, compare within "
        "one run.\n\n"
    )
    footer = (
        f"\n\nMinimum ratio over the scenarios: **{worst:.1f}x** (goal >= 40x).\n\n"
        "Before the speed-up the same benchmark measured 1449-2203 steps/s (29-44x, random "
        "and overtake below 40x). Where the time went (cProfile of the random scenario): the "
        "highway-env IDM vehicles (act, step, closest-lane search over the whole network, "
        "neighbour search; about 40 % of a step), the Frenet projection and footprint contacts "
        "(about 30 %) and the per-object perception noise (10 %), mostly interpreter overhead of "
        "small numpy operations. Now: the traffic is one numba kernel that reproduces "
        "highway-env's IDM/steering/kinematics/lane bookkeeping on flat arrays (the equivalence "
        "with highway-env's objects is tested to 1e-9 m over 400 steps on every scenario; "
        "`tests/test_env.py`), the contacts, off-road test and Frenet terms are one numba kernel, "
        "the perception noise of all objects is one random draw per step (the same random stream "
        "as before), and the single-state bicycle step uses scalar arithmetic (bitwise equal to "
        "the array path). MOBIL lane changes or branching roads fall back to the highway-env "
        "objects automatically.\n"
    )
    (RESULTS / "env_throughput.md").write_text(with_provenance(header + table + footer))


if __name__ == "__main__":
    main()
