"""The paper-style figures draw the roads, the scenario's safe distance and the traced cars."""

from __future__ import annotations

from dataclasses import replace

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
import pytest

from safe_tube_env.figures import (
    COLORS,
    plot_distance,
    plot_road,
    plot_trajectory,
    scenario_of,
    trace_episode,
)


def _constant_lines(ax: plt.Axes, axis: int) -> dict[float, str]:
    """Lines of ``ax`` whose ``axis`` coordinate is constant: that value -> line style."""
    out = {}
    for line in ax.get_lines():
        q = np.asarray(line.get_xydata())[:, axis]
        if np.ptp(q) < 1e-9:
            out[round(float(q[0]), 6)] = str(line.get_linestyle())
    return out


def test_intersection_roads_have_their_lane_edges_and_markings() -> None:
    """The main road runs along the x axis (lanes at y = 0 and 4, 4 m wide); the crossing road
    runs north along x = 50 (lanes at 0 and 4 m to its right): edges and markings by hand."""
    spec = scenario_of("intersection", 0)
    fig, ax = plt.subplots()
    plot_road(ax, spec)
    main = _constant_lines(ax, 1)
    cross = _constant_lines(ax, 0)
    plt.close(fig)
    assert {k: main[k] for k in (-2.0, 2.0, 6.0)} == {-2.0: "-", 2.0: "--", 6.0: "-"}
    assert {k: cross[k] for k in (48.0, 52.0, 56.0)} == {48.0: "-", 52.0: "--", 56.0: "-"}


def test_distance_plot_marks_the_scenario_safe_distance() -> None:
    spec = replace(scenario_of("intersection", 0), safe_distance=7.25)
    trace = {
        "trajectory": {"t": [0.0, 0.05], "dist_true": [9.0, 8.0], "dist_perceived": [9.1, 8.2]}
    }
    fig, ax = plt.subplots()
    plot_distance(ax, spec, {"tube MPC": trace})
    ys = [np.asarray(ln.get_ydata(), dtype=float) for ln in ax.get_lines()]
    plt.close(fig)
    assert [float(y[0]) for y in ys if np.ptp(y) == 0] == [7.25]


def test_trace_holds_the_true_footprints_and_draws() -> None:
    trace = trace_episode("intersection", "nominal", seed=0, max_steps=12)
    spec = scenario_of("intersection", 0)
    size = [spec.cars[0].length, spec.cars[0].width]
    tr = trace["trajectory"]
    assert len(tr["t"]) == 12 and tr["t"][0] == pytest.approx(0.05)
    for k in range(12):
        (car,) = tr["cars"][k]  # the crossing car, the target
        assert car[3:] == [*size, 1.0]
        assert car[:2] == tr["target"][k]
        # the env's target distance is the centre distance of the true poses
        d = np.hypot(tr["true"][k][0] - car[0], tr["true"][k][1] - car[1])
        assert tr["dist_true"][k] == pytest.approx(d, abs=1e-9)
    assert len(tr["iris"]) == len(tr["iris_t"]) >= 1
    fig, ax = plt.subplots()
    plot_trajectory(ax, spec, trace, every=4, near=200.0)
    colours = {matplotlib.colors.to_hex(p.get_facecolor()) for p in ax.patches}
    plt.close(fig)
    # 3 sampled steps (0, 4, 8) and the last one: target and true ego filled
    assert {COLORS["target"], COLORS["true_ego"]} <= colours
