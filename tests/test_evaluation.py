"""The benchmark core: Wilson interval, oracle W table soundness, episodes and JSONL resume."""

from __future__ import annotations

import json
from pathlib import Path
from typing import cast

import gymnasium as gym
import numpy as np
import pytest

import safe_tube_env  # noqa: F401
from safe_tube_env.dynamics import KinematicBicycle
from safe_tube_env.envs.safe_tube_env import SafeTubeEnv
from safe_tube_env.evaluation import (
    load_records,
    oracle_heading_frame_table,
    run_episode,
    run_jobs,
    summarize,
    wilson_interval,
)


def test_wilson_interval_matches_closed_form_values() -> None:
    # k = 0: the upper end is z² / (n + z²)
    z = 1.959964
    lo, hi = wilson_interval(0, 300)
    assert abs(lo) < 1e-15
    np.testing.assert_allclose(hi, z * z / (300 + z * z), rtol=1e-12)
    # symmetric case k = n / 2: centred on 0.5
    lo, hi = wilson_interval(50, 100)
    np.testing.assert_allclose(0.5 * (lo + hi), 0.5, atol=1e-12)
    np.testing.assert_allclose(
        hi - lo, 2 * z * np.sqrt(0.25 / 100 + z * z / 4e4) / (1 + z * z / 100)
    )
    assert wilson_interval(0, 0) == (0.0, 1.0)


@pytest.mark.parametrize("noise", ["paper", "strong"])
def test_oracle_table_bounds_the_heading_frame_residual_on_rollouts(noise: str) -> None:
    """Every moving transition of random-action rollouts has its perceived residual, expressed
    in the frame of the perceived heading, inside the table row of its true speed band."""
    env = gym.make("SafeTube-v0", scenario="overtake", noise=noise)
    base = cast(SafeTubeEnv, env.unwrapped)
    _, info = env.reset(seed=0)
    table = np.asarray(oracle_heading_frame_table(env))
    model = KinematicBicycle(base.config.wheelbase)
    rng = np.random.default_rng(0)
    checked = 0
    for ep in range(4):
        _, info = env.reset(seed=ep)
        a = np.zeros(2)
        for _ in range(150):
            a = np.clip(a + rng.normal(scale=0.3, size=2), -1, 1)
            a[0] = max(a[0], 0.2)  # keep moving
            x = info["perception"].ego.copy()
            v_true = float(info["true_state"][2])
            u = base.action_scale.to_physical(a)
            _, _, term, trunc, info = env.step(a.astype(np.float32))
            pred = model.step(x, u, base.dt)
            if x[2] >= 0.5 and pred[2] > 0.0:
                r = info["perception"].ego - pred
                r[3] = (r[3] + np.pi) % (2 * np.pi) - np.pi
                c, s = np.cos(x[3]), np.sin(x[3])
                r_loc = np.array([c * r[0] + s * r[1], -s * r[0] + c * r[1], r[2], r[3]])
                row = min(int(np.searchsorted(table[:, 0], v_true)), len(table) - 1)
                assert np.all(np.abs(r_loc) <= table[row, 1:] + 1e-12), (r_loc, table[row])
                checked += 1
            if term or trunc:
                break
    assert checked > 200


def test_episode_record_and_jsonl_resume(tmp_path: Path) -> None:
    rec = run_episode(
        {
            "scenario": "intersection",
            "noise": "paper",
            "controller": "tube",
            "seed": 7,
            "max_steps": 30,
        }
    )
    for key in ("collision", "min_gap", "mean_speed", "containment", "coverage", "timing_ms"):
        assert key in rec
    assert rec["steps"] == 30 and np.isfinite(rec["min_gap"])
    json.dumps(rec)  # serializable
    path = tmp_path / "episodes.jsonl"
    jobs = [
        {"scenario": "curve", "noise": "paper", "controller": c, "seed": 1, "max_steps": 10}
        for c in ("nominal", "tube")
    ]
    first = run_jobs(jobs, path, workers=2)
    assert len(first) == 2
    mtime = path.stat().st_mtime_ns
    again = run_jobs(jobs, path, workers=2)  # everything is done: nothing is re-run
    assert len(again) == 2 and path.stat().st_mtime_ns == mtime
    with path.open("a") as fh:  # a truncated last line (a killed run) is skipped
        fh.write('{"scenario": "curve", "noi')
    assert len(load_records(path)) == 2
    table = summarize(load_records(path))
    assert "| paper | nominal | 1 |" in table and "| paper | tube | 1 |" in table
    # a record of other sources is stale: moved aside and its job rerun
    recs = load_records(path)
    recs[0]["code"] = "000000000000"
    path.write_text("".join(json.dumps(r) + "\n" for r in recs))
    redone = run_jobs(jobs, path, workers=1)
    assert len(redone) == 2 and all(r["code"] == recs[1]["code"] for r in redone)
    assert [r["code"] for r in load_records(path.with_name(path.name + ".stale"))] == [
        "000000000000"
    ]
    # another step budget is another episode: it is run, not resumed from the 10-step records
    longer = [dict(j, max_steps=12) for j in jobs]
    both = run_jobs(longer, path, workers=1)
    assert len(both) == 4
    assert sorted(r["steps"] for r in both) == [10, 10, 12, 12]
    assert all(r["steps"] == r["max_steps"] for r in both)
    # a record that does not say its budget (older files) matches no job: it is rerun
    recs = load_records(path)
    for r in recs:
        r.pop("max_steps")
    path.write_text("".join(json.dumps(r) + "\n" for r in recs[:1]))
    assert len(run_jobs(jobs, path, workers=1)) == 3
