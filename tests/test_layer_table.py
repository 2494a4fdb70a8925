"""The per-layer benchmark table against hand-computed values."""

from __future__ import annotations

from typing import Any

from safe_tube_env.evaluation import layer_table, wilson_interval


def _record(ctrl: str, collision: bool, offroad: bool, steps: int, inf: int) -> dict[str, Any]:
    return {
        "scenario": "curve",
        "noise": "paper",
        "controller": ctrl,
        "seed": 0,
        "steps": steps,
        "collision": collision,
        "offroad": offroad,
        "infeasible_steps": inf,
        "fallback_steps": 1,
        "continuation_steps": 2,
        "coverage": 0.98,
        "w_outside_steps": 3,
        "mean_speed": 10.0,
        "timing_ms": {"total": 2.0},
        "timing_p99_ms": 4.0,
        "step_ms": [1.0] * steps,
    }


def test_layer_table_counts_and_intervals() -> None:
    recs = [
        _record("paper-tube", False, True, 100, 4),
        _record("paper-tube", False, False, 300, 0),
        _record("tube", False, False, 200, 0),
    ]
    table = layer_table(recs)
    row = next(line for line in table.splitlines() if "| paper-tube |" in line)
    cells = [c.strip() for c in row.strip("|").split("|")]
    lo, hi = wilson_interval(1, 2)
    assert cells[2] == "2"
    assert cells[3] == "0 [0.000, 0.658]"  # Wilson upper bound of 0 in 2
    assert cells[4] == f"1 [{lo:.3f}, {hi:.3f}]"
    assert cells[5] == f"{100 * 4 / 400:.2f}"  # infeasible steps over all steps
    assert cells[6] == f"{100 * 2 / 400:.2f}"
    assert cells[7] == f"{100 * 4 / 400:.2f}"
    assert cells[10] == "6"
    assert "| tube |" in table and "| nominal |" not in table
