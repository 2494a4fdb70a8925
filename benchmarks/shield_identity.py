"""Identity check: do the shield's outputs stay the same, bit for bit, across a refactor?

Twelve shielded episodes (three scenarios x two scripted and two random-action policies, paper
noise, tube shield with the default :class:`~safe_tube_env.wrappers.ShieldConfig`) and nine
MPC-agent episodes (three scenarios x the full-stack tube and nominal MPC agents and the paper's
pipeline with the tube MPC, :data:`~safe_tube_env.shield.PAPER_PIPELINE`; an agent gives no
policy command, so these steps take the paths a policy's never does: the terminal set and the
continuation of the last accepted solve) are run for up to ``--steps`` steps each. Every step's
applied input ``u`` (physical, float64), status and reason, and the nominal plan ``xbar`` (the
certificate's, or the agent's MPC solution's) are kept. ``--record`` writes them to
``benchmarks/data/shield_identity.npz``; the default compares a new run against that file and
names the first step that differs (episode, step, field, both values). The exit code is 0 when
every step is identical, 1 otherwise.

Usage::

    python benchmarks/shield_identity.py --record     # on the reference sources
    python benchmarks/shield_identity.py              # on the new sources: identical or not
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path
from typing import Any

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import gymnasium as gym
import numpy as np
from numpy.typing import NDArray

import safe_tube_env  # noqa: F401  (registers the envs)
from safe_tube_env.agents import NominalMPCAgent, TubeMPCAgent
from safe_tube_env.evaluation import code_fingerprint
from safe_tube_env.shield import PAPER_PIPELINE
from safe_tube_env.wrappers import TubeMPCShield

DEFAULT_FILE = Path(__file__).parent / "data" / "shield_identity.npz"
SCENARIOS = ("overtake", "intersection", "curve")
POLICIES = ("cruise", "weave", "random", "random-held")
AGENTS = ("tube", "nominal", "paper-tube")


def policy_action(name: str, t: int, rng: np.random.Generator, held: NDArray[np.float64]) -> Any:
    """The normalized action of policy ``name`` at step ``t`` (``held`` is updated in place).

    ``cruise``: full throttle ahead, no steering (the shield must brake for the slow car);
    ``weave``: half throttle with a 4 s sinusoidal steering command of amplitude 0.6; ``random``:
    a fresh uniform action in ``[-1, 1]^2`` every step; ``random-held``: a uniform action held
    for 10 steps.
    """
    if name == "cruise":
        return np.array([1.0, 0.0])
    if name == "weave":
        return np.array([0.5, 0.6 * np.sin(2.0 * np.pi * t * 0.05 / 4.0)])
    if name == "random":
        return rng.uniform(-1.0, 1.0, size=2)
    if t % 10 == 0:
        held[:] = rng.uniform(-1.0, 1.0, size=2)
    return held.copy()


def run(steps: int) -> dict[str, NDArray[Any]]:
    """Run the 21 episodes: arrays ``u``, ``xbar``, ``status``, ``reason``, ``episode``."""
    us: list[NDArray[np.float64]] = []
    xbars: list[NDArray[np.float64]] = []
    statuses: list[str] = []
    reasons: list[str] = []
    episode: list[int] = []

    def keep(u: Any, xbar: Any, status: Any, reason: Any, ep: int) -> None:
        """Record one step: applied input, nominal plan (flattened), status, reason, episode."""
        us.append(np.asarray(u, dtype=np.float64))
        xbars.append(np.asarray(xbar, dtype=np.float64).ravel())
        statuses.append(str(status))
        reasons.append(str(reason))
        episode.append(ep)

    k = 0
    for scenario in SCENARIOS:
        for name in POLICIES:
            env = TubeMPCShield(gym.make("SafeTube-v0", scenario=scenario, noise="paper"))
            env.reset(seed=7000 + k)
            rng = np.random.default_rng(7100 + k)
            held = np.zeros(2)
            for t in range(steps):
                _, _, terminated, truncated, info = env.step(policy_action(name, t, rng, held))
                sh = info["shield"]
                keep(sh["u_applied"], sh["certificate"].xbar, sh["status"], sh["reason"], k)
                if terminated or truncated:
                    break
            env.close()
            print(f"episode {k:2d} {scenario:12s} {name:11s} {t + 1:4d} steps", flush=True)
            k += 1
    for scenario in SCENARIOS:
        for name in AGENTS:
            base = gym.make("SafeTube-v0", scenario=scenario, noise="paper")
            obs, _ = base.reset(seed=7000 + k)
            config = PAPER_PIPELINE if name == "paper-tube" else None
            agent: Any = (NominalMPCAgent if name == "nominal" else TubeMPCAgent)(base, config)
            n_run = 0
            for _ in range(steps):
                n_run += 1
                action, _ = agent.predict(obs)
                res = agent.last_result
                xbar = np.zeros(0) if res.mpc is None else res.mpc.xbar
                keep(res.u, xbar, res.status, res.reason, k)
                obs, _, terminated, truncated, _ = base.step(action)
                if terminated or truncated:
                    break
            base.close()
            print(f"episode {k:2d} {scenario:12s} {name:11s} {n_run:4d} steps", flush=True)
            k += 1
    width = max(len(x) for x in xbars)
    xb = np.full((len(xbars), width), np.nan)
    for i, x in enumerate(xbars):
        xb[i, : len(x)] = x
    return {
        "u": np.array(us),
        "xbar": xb,
        "status": np.array(statuses),
        "reason": np.array(reasons),
        "episode": np.array(episode),
    }


def compare(ref: dict[str, NDArray[Any]], new: dict[str, NDArray[Any]]) -> list[str]:
    """Differences between two runs, as lines naming episode, step and field (empty: identical)."""
    out: list[str] = []
    if ref["u"].shape != new["u"].shape:
        out.append(f"number of steps differs: {len(ref['u'])} recorded, {len(new['u'])} now")
    n = min(len(ref["u"]), len(new["u"]))
    for i in range(n):
        for field in ("u", "xbar", "status", "reason"):
            a, b = ref[field][i], new[field][i]
            same = (
                a == b
                if field in ("status", "reason")
                else (a.shape == b.shape and np.array_equal(a, b, equal_nan=True))
            )
            if not same:
                ep = int(ref["episode"][i])
                step = i - int(np.argmax(ref["episode"] == ep))
                out.append(f"episode {ep} step {step} {field}: recorded {a!r}, now {b!r}")
                break
        if out and len(out) >= 5:
            break
    return out


def main(argv: list[str] | None = None) -> int:
    """Command-line entry point (see the module docstring)."""
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--record", action="store_true", help="write the reference file")
    p.add_argument("--file", type=Path, default=DEFAULT_FILE, help="reference file (.npz)")
    p.add_argument("--steps", type=int, default=280, help="steps per episode (default 280)")
    args = p.parse_args(argv)
    new = run(args.steps)
    if args.record:
        args.file.parent.mkdir(parents=True, exist_ok=True)
        meta = {"sources": code_fingerprint(), "steps": len(new["u"])}
        arrays: dict[str, Any] = {"meta": np.array(json.dumps(meta)), **new}
        np.savez_compressed(args.file, **arrays)
        print(f"recorded {len(new['u'])} shield steps on sources {meta['sources']} to {args.file}")
        return 0
    if not args.file.exists():
        print(f"no reference file {args.file}; run with --record first", file=sys.stderr)
        return 2
    with np.load(args.file, allow_pickle=False) as z:
        ref = {k: z[k] for k in ("u", "xbar", "status", "reason", "episode")}
        meta = json.loads(str(z["meta"]))
    diff = compare(ref, new)
    if diff:
        print(f"DIFFERENT from the reference (sources {meta['sources']}):")
        print("\n".join(diff))
        return 1
    print(
        f"identical: {len(new['u'])} shield steps, bit for bit, as on sources {meta['sources']}"
        f" (now {code_fingerprint()})"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
