"""The benchmark's containment, coverage and timing numbers against hand-computed cases.

:func:`safe_tube_env.evaluation.run_episode` counts, per episode, the solved tube-MPC steps
whose next perceived state lies in ``xbar_1 + Z`` (containment) and the moving transitions whose
residual lies in the W used (coverage); :func:`~safe_tube_env.evaluation.summarize` aggregates
episodes into the table of ``benchmarks/nominal_vs_tube.py``. Here the same episode is driven
again step by step and both shares are recounted with an independent membership test (a linear
program on the zonotope's generators, a box test written out), and the table's columns are
checked against records whose means, shares and medians are computed by hand.
"""

from __future__ import annotations

import re
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
from scipy.optimize import linprog

import safe_tube_env  # noqa: F401  (registers the envs)
from safe_tube_env.agents import TubeMPCAgent
from safe_tube_env.dynamics import KinematicBicycle
from safe_tube_env.evaluation import run_episode, summarize, wilson_interval


def zonotope_scale(e: np.ndarray, center: np.ndarray, G: np.ndarray) -> float:
    """Smallest ``t`` with ``e = center + G xi``, ``|xi|_inf <= t`` (LP; inf if out of span)."""
    m = G.shape[1]
    cost = np.zeros(m + 1)
    cost[-1] = 1.0
    A_eq = np.hstack((G, np.zeros((G.shape[0], 1))))
    eye = np.eye(m)
    A_ub = np.vstack((np.hstack((eye, -np.ones((m, 1)))), np.hstack((-eye, -np.ones((m, 1))))))
    res = linprog(
        cost,
        A_ub=A_ub,
        b_ub=np.zeros(2 * m),
        A_eq=A_eq,
        b_eq=e - center,
        bounds=[(None, None)] * m + [(0, None)],
        method="highs",
    )
    return float(res.x[-1]) if res.status == 0 else float("inf")


def recount(scenario: str, noise: str, seed: int, max_steps: int) -> dict[str, Any]:
    """Drive the episode of ``run_episode`` again and count containment and coverage by hand."""
    env = gym.make("SafeTube-v0", scenario=scenario, noise=noise)
    obs, info = env.reset(seed=seed)
    agent = TubeMPCAgent(env)
    model = KinematicBicycle(float(env.unwrapped.config.wheelbase))  # type: ignore[attr-defined]
    dt = float(env.unwrapped.config.dt)  # type: ignore[attr-defined]
    inside = solved = covered = moving = 0
    margins: list[float] = []
    prev: tuple[Any, np.ndarray, np.ndarray] | None = None
    for _ in range(max_steps):
        x = np.asarray(info["perception"].ego, dtype=float)
        if prev is not None:
            res, x_p, u_p = prev
            if res.status == "ok" and res.mpc is not None and res.x_ref is not None:
                # next perceived state, in the heading frame of the reference's second point
                th = float(res.x_ref[1, 3])
                c, s = np.cos(th), np.sin(th)
                d = x - res.mpc.xbar[1]
                e = np.array([c * d[0] + s * d[1], -s * d[0] + c * d[1], d[2], d[3]])
                Z = res.mpc.Z_local
                t = zonotope_scale(e, Z.center, Z.generators)
                margins.append(t)
                solved += 1
                inside += t <= 1.0 + 1e-6
            f = model.step(x_p, u_p, dt)
            if res.W is not None and res.x_ref is not None and x_p[2] >= 0.5 and f[2] > 0.0:
                r = x - f
                r[3] = np.arctan2(np.sin(r[3]), np.cos(r[3]))
                th0 = float(res.x_ref[0, 3])
                c, s = np.cos(th0), np.sin(th0)
                loc = [c * r[0] + s * r[1], -s * r[0] + c * r[1], r[2], r[3]]
                moving += 1
                covered += all(
                    res.W.lo[i] - 1e-12 <= loc[i] <= res.W.hi[i] + 1e-12 for i in range(4)
                )
        action, _ = agent.predict(obs)
        res = agent.last_result
        assert res is not None
        prev = (res, x, np.asarray(res.u, dtype=float).copy())
        obs, _, term, trunc, info = env.step(action)
        if term or trunc:
            break
    env.close()
    return {
        "inside": inside,
        "solved": solved,
        "covered": covered,
        "moving": moving,
        "margins": np.asarray(margins),
    }


@pytest.mark.parametrize(
    ("scenario", "noise", "seed"),
    [("curve", "strong", 3), ("overtake", "strong", 1)],  # W misses 23 of 79; 1 of 69 outside Z
)
def test_episode_containment_and_coverage_match_a_recount(
    scenario: str, noise: str, seed: int
) -> None:
    steps = 80
    rec = run_episode(
        {
            "scenario": scenario,
            "noise": noise,
            "controller": "tube",
            "seed": seed,
            "max_steps": steps,
        }
    )
    mine = recount(scenario, noise, seed, steps)
    # no step within 1e-5 of the tube's boundary: both membership tests must agree on each
    assert np.all(np.abs(mine["margins"] - 1.0) > 1e-5)
    assert mine["solved"] > 30 and mine["moving"] > 30
    assert rec["containment"] == pytest.approx(mine["inside"] / mine["solved"], abs=1e-12)
    assert rec["coverage"] == pytest.approx(mine["covered"] / mine["moving"], abs=1e-12)
    # the case is not trivial: some steps leave the tube, some residuals leave W
    assert 0.0 < rec["containment"] < 1.0 or 0.0 < rec["coverage"] < 1.0
    # timing: a median step is not longer than the 99th percentile, nor than the whole episode
    assert 0.0 < rec["timing_ms"]["total"] <= rec["timing_p99_ms"] <= 1e3 * rec["wall_s"]


def _rec(**kw: Any) -> dict[str, Any]:
    base: dict[str, Any] = {
        "scenario": "curve",
        "noise": "paper",
        "controller": "tube",
        "collision": False,
        "offroad": False,
        "pass_time": None,
        "fallback_steps": 0,
        "infeasible_steps": 0,
        "containment": None,
        "coverage": None,
    }
    return {**base, **kw}


def _row(table: str, controller: str) -> list[str]:
    line = next(r for r in table.splitlines() if r.startswith(f"| paper | {controller} |"))
    return [c.strip() for c in line.strip("|").split("|")]


def test_summary_columns_are_the_hand_computed_means_shares_and_medians() -> None:
    recs = [
        _rec(steps=100, fallback_steps=3, infeasible_steps=2, containment=0.9, coverage=0.8,
             timing_ms={"total": 2.0, "iris": 0.5}, timing_p99_ms=5.0, min_gap=1.5,
             mean_speed=5.0, pass_time=4.0),
        _rec(steps=50, infeasible_steps=10, containment=1.0, collision=True, offroad=True,
             timing_ms={"total": 4.0, "iris": 1.5}, timing_p99_ms=9.0, min_gap=0.5,
             mean_speed=7.0),
        _rec(steps=10, timing_ms={"total": 3.5, "iris": 0.7}, timing_p99_ms=6.0, min_gap=1.0,
             mean_speed=6.0, pass_time=5.0),
        _rec(controller="nominal", steps=40, fallback_steps=4, timing_ms={"total": 1.0},
             timing_p99_ms=2.0, min_gap=2.0, mean_speed=4.0),
    ]  # fmt: skip
    table = summarize(recs)
    cells = _row(table, "tube")
    lo, hi = wilson_interval(1, 3)
    assert cells[2:6] == ["3", "1", f"0.333 [{lo:.3f}, {hi:.3f}]", "1"]
    assert cells[6:9] == ["1.00", "0.50", "6.00"]  # mean and worst gap, mean speed
    p_lo, p_hi = wilson_interval(2, 3)
    assert cells[9] == f"2/3 [{p_lo:.2f}, {p_hi:.2f}]"  # passed the target, Wilson interval
    assert cells[10] == "4.5"  # median time to pass over the 2 episodes that passed
    assert cells[11:14] == ["-", "-", "-"]  # no liveness fields in these records
    assert cells[14] == f"{100 * 15 / 160:.1f}"  # fallback + infeasible steps / all steps
    assert cells[15] == "95.00"  # containment: mean of the episodes that have one
    assert cells[16] == "80.00"  # coverage: likewise (one episode)
    assert cells[17:20] == ["-", "-", "-"]  # no per-step times: nothing to pool
    nominal = _row(table, "nominal")
    assert nominal[14] == "10.0" and nominal[15:17] == ["-", "-"]
    comp = next(r for r in table.splitlines() if r.startswith("| tube |"))
    assert [c.strip() for c in comp.strip("|").split("|")][1:] == ["0.700", "3.500"]
    assert re.search(r"\| component \| iris \| total \|", table)
