"""`benchmarks/commonroad_figures.py`: the PNG and GIF exist, and what they draw is the env's."""

from __future__ import annotations

import importlib.util
import json
import sys
from pathlib import Path
from types import ModuleType

import gymnasium as gym
import numpy as np
from PIL import Image

import safe_tube_env  # noqa: F401  (registers SafeTube-v0)
from safe_tube_env.geometry.shapes import polygon_distance_one_to_many, rectangle_corners
from safe_tube_env.road.commonroad import read_scenario

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT / "tests" / "data" / "commonroad"
FILE = "ZAM_Tutorial-1_2_T-1.xml"
BID = "ZAM_Tutorial-1_1_T-1"  # the file's own benchmarkID
STEPS = 20


def _load() -> ModuleType:
    name = "commonroad_figures"
    spec = importlib.util.spec_from_file_location(name, ROOT / "benchmarks" / f"{name}.py")
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    sys.modules[name] = mod
    spec.loader.exec_module(mod)
    return mod


def test_figure_gif_and_traced_data(tmp_path: Path) -> None:
    mod = _load()
    assert mod.main(["--files", FILE, "--max-steps", str(STEPS), "--out", str(tmp_path)]) == 0

    png, gif = tmp_path / f"figure_{BID}.png", tmp_path / f"episode_{BID}.gif"
    with Image.open(png) as im:
        assert im.format == "PNG" and im.width > 500 and im.height > 300
        im.verify()
    with Image.open(gif) as im:
        assert im.format == "GIF"
        assert getattr(im, "n_frames", 1) > 1

    tr = json.loads((tmp_path / f"trace_{BID}.json").read_text())
    assert tr["file"] == FILE and tr["benchmark_id"] == BID and tr["truncated"]
    T = np.asarray(tr["true"])
    P = np.asarray(tr["perceived"])
    assert T.shape == (STEPS + 1, 4) and P.shape == T.shape and len(tr["t"]) == STEPS + 1

    # the first traced ego pose is the planning problem's initial state, read from the file
    init = read_scenario(DATA / FILE).planning_problems[0].initial_state
    assert init.position is not None and init.velocity is not None
    np.testing.assert_allclose(T[0, :2], init.position, atol=1e-9)
    np.testing.assert_allclose(tr["initial_position"], init.position, atol=1e-9)
    # ... and the first step moves it by about one step of motion (0.05 s at ~22 m/s)
    step = float(np.hypot(*(T[1, :2] - T[0, :2])))
    assert 0.5 * init.velocity.mid * tr["dt"] < step < 1.5 * init.velocity.mid * tr["dt"]

    # the traced reset state, perception and road users are the env's at reset(seed=0)
    env = gym.make("SafeTube-v0", scenario="commonroad", scenario_file=DATA / FILE, noise="paper")
    _, info = env.reset(seed=0)
    base = env.unwrapped
    np.testing.assert_allclose(T[0], info["true_state"], atol=1e-12)
    np.testing.assert_allclose(P[0], info["perception"].ego, atol=1e-12)
    traffic = base.true_traffic  # type: ignore[attr-defined]
    present = traffic.present(0)
    states = traffic.states()[present]
    users0 = np.asarray(tr["users"][0])
    assert len(users0) == int(present.sum())
    np.testing.assert_allclose(users0[:, [0, 1, 2]], states[:, [0, 1, 3]], atol=1e-12)
    np.testing.assert_allclose(users0[:, 3:5], traffic.sizes()[present], atol=1e-12)
    env.close()
    # ... and the road users recorded from step 0 stand where the file puts them
    by_id = {int(r[5]): r for r in users0}
    checked = 0
    for ob in read_scenario(DATA / FILE).obstacles:
        st = ob.initial_state
        if st.time_step.mid == 0 and st.position is not None:
            np.testing.assert_allclose(by_id[ob.id][:2], st.position, atol=1e-9)
            checked += 1
    assert checked >= 1

    # the drawn gap is the footprint gap of the drawn ego and road users at every step
    L, W = tr["ego_size"]
    for k in (0, STEPS // 2, STEPS):
        ego = rectangle_corners(T[k, :2], T[k, 3], L, W)
        rows = np.asarray(tr["users"][k])
        fps = np.stack([rectangle_corners(r[:2], r[2], r[3], r[4]) for r in rows])
        gap = float(np.min(polygon_distance_one_to_many(ego, fps)))
        assert abs(gap - tr["gap_true"][k]) < 1e-9
        assert tr["gap_perceived"][k] is not None and abs(tr["gap_perceived"][k] - gap) < 1.5
