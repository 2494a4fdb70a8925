"""Task metrics of liveness against hand-built scenes (values worked out by hand)."""

from __future__ import annotations

import numpy as np
import pytest

from safe_tube_env.liveness import (
    ClearRoadSpec,
    Stall,
    find_stalls,
    road_ahead_clear,
    stall_runs,
)
from safe_tube_env.planning import ReferenceLine, Segment

REF = ReferenceLine([Segment(300.0)])  # straight along +x from the origin
EGO = np.array([10.0, 0.0, 0.0, 0.0])
SIZE = np.array([[5.0, 2.0]])


def _clear(car: list[float], spec: ClearRoadSpec | None = None) -> bool:
    return road_ahead_clear(EGO, 5.0, 2.0, np.array([car]), SIZE, REF, spec)


def test_reach_is_the_move_off_distance_plus_margin() -> None:
    assert ClearRoadSpec().reach == pytest.approx(0.5 * 2.0 * 9.0 + 5.0)  # 14 m


def test_standing_car_ahead_in_lane_blocks_until_beyond_the_reach() -> None:
    # path: s in [7.5, 12.5 + 14] = [7.5, 26.5]; a 5 m car's rear at x - 2.5
    assert not _clear([28.9, 0.0, 0.0, 0.0])  # rear at 26.4 m: inside
    assert _clear([29.1, 0.0, 0.0, 0.0])  # rear at 26.6 m: beyond


def test_car_in_the_next_lane_does_not_block() -> None:
    # path half-width 1 + 0.5 = 1.5 m; a 2 m wide car at d = 2.6 spans [1.6, 3.6]
    assert _clear([15.0, 2.6, 0.0, 0.0])
    assert not _clear([15.0, 2.4, 0.0, 0.0])  # spans [1.4, 3.4]


def test_crossing_car_blocks_while_it_will_cross_and_not_after() -> None:
    # crossing at x = 20 at 5 m/s northward; its 5 m long footprint reaches y = -1.5 when its
    # centre is at y = -4: from y0 = -18 that takes 2.8 s (inside the 3 s horizon)
    assert not _clear([20.0, -18.0, 5.0, np.pi / 2])
    assert _clear([20.0, -19.5, 5.0, np.pi / 2])  # at 3 s its front is at y = -2.0: outside
    assert _clear([20.0, 4.1, 5.0, np.pi / 2])  # gone by: its rear is at y = 1.6 > 1.5


def test_a_car_moving_away_ahead_clears_and_no_car_is_clear() -> None:
    assert _clear([30.0, 0.0, 8.0, 0.0])
    assert road_ahead_clear(EGO, 5.0, 2.0, np.zeros((0, 4)), np.zeros((0, 2)), REF)
    with pytest.raises(ValueError, match="equal length"):
        road_ahead_clear(EGO, 5.0, 2.0, np.zeros((2, 4)), SIZE, REF)


def test_stall_runs_and_the_scan() -> None:
    dt = 0.05
    t = dt * np.arange(1, 61)  # 3 s of samples
    v = np.full(60, 3.0)
    v[10:40] = 0.1  # 30 samples = 1.5 s crawling
    v[50:] = 0.0  # the last 10 samples = 0.5 s
    clear = np.ones(60, dtype=bool)
    runs = stall_runs(t, v, clear, dt)
    assert runs == [(pytest.approx(t[10] - dt), pytest.approx(t[39]))]
    assert stall_runs(t, v, clear, dt, min_duration=0.5)[-1] == (
        pytest.approx(t[50] - dt),
        pytest.approx(t[59]),
    )
    blocked = clear.copy()
    blocked[20] = False  # a car ahead splits the run into 0.5 s and 0.95 s
    assert stall_runs(t, v, blocked, dt) == []
    rec = {
        "scenario": "intersection",
        "noise": "paper",
        "controller": "tube",
        "seed": 7,
        "duration_s": 3.0,
        "stall_runs": [[0.5, 2.0], [2.0, 3.0]],
    }
    found = find_stalls([rec])
    assert found == [
        Stall("intersection", "paper", "tube", 7, 0.5, 2.0, False),
        Stall("intersection", "paper", "tube", 7, 2.0, 3.0, True),
    ]
    assert found[0].duration == pytest.approx(1.5)
    with pytest.raises(KeyError):
        find_stalls([{"scenario": "x"}])
