"""CommonRoad reader, route and replay on the real scenario files of ``tests/data/commonroad``.

Expected values were read by hand from the XML files (element paths in the comments); the replay
is checked against positions parsed here independently with ElementTree.
"""

from __future__ import annotations

import math
import xml.etree.ElementTree as ET
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest

import safe_tube_env  # noqa: F401
from safe_tube_env.envs.commonroad_scenario import (
    fit_reference_line,
    load_commonroad,
    points_in_polygon,
)
from safe_tube_env.envs.commonroad_traffic import ReplayTraffic, steps_per_record
from safe_tube_env.road.commonroad import Rectangle, read_scenario

DATA = Path(__file__).parent / "data" / "commonroad"
FILES = sorted(DATA.glob("*.xml"))


def test_all_eight_files_are_shipped() -> None:
    names = {f.name for f in FILES}
    assert len(names) == 8, names
    assert {"LICENSE-commonroad-io.txt", "LICENSE-commonroad-reactive-planner.txt"} <= {
        f.name for f in DATA.iterdir()
    }


def test_reader_2020a_values_read_by_hand() -> None:
    sc = read_scenario(DATA / "DEU_Test-1_1_T-1.xml")
    assert sc.version == "2020a"
    assert sc.benchmark_id == "DEU_Test-1_1_T-1"
    assert sc.time_step_size == 0.1
    assert sc.tags == ("highway", "interstate")  # <scenarioTags>
    assert set(sc.lanelets) == {1, 2, 3, 4}
    l1 = sc.lanelets[1]
    assert l1.left[0].tolist() == [0.0, 4.0] and l1.left[1].tolist() == [1.0, 4.0]
    assert l1.successors == (3,) and l1.predecessors == ()
    assert l1.adjacent_left == 2 and l1.adjacent_left_same is True
    assert l1.adjacent_right is None
    assert l1.lanelet_types == ("highway",)
    assert l1.line_marking_left == "no_marking"
    assert sc.lanelets[3].left[0].tolist() == [75.0, 4.0]
    assert sc.lanelets[4].adjacent_right == 3 and sc.lanelets[4].predecessors == (2,)
    static = next(o for o in sc.obstacles if o.id == 7)
    assert static.role == "static" and static.type == "parkedVehicle"
    assert static.initial_state.position is not None
    assert static.initial_state.position.tolist() == [65.0, 2.25]
    assert static.initial_state.orientation is not None
    assert static.initial_state.orientation.lo == 0.3
    (rect,) = static.shape
    assert isinstance(rect, Rectangle) and (rect.length, rect.width) == (4.5, 2.0)
    car = next(o for o in sc.obstacles if o.id == 6)
    assert car.role == "dynamic" and car.type == "car"
    assert car.initial_state.center.tolist() == [17.0, 2.0]
    assert car.initial_state.velocity is not None and car.initial_state.velocity.lo == 10.0
    assert len(car.trajectory) == 69
    first = car.trajectory[0]
    assert first.center.tolist() == [18.0, 2.0] and first.time_step.lo == 1.0
    assert first.orientation is not None and first.orientation.lo == 0.02
    (pp,) = sc.planning_problems
    assert pp.id == 8
    assert pp.initial_state.center.tolist() == [35.1, 2.1]
    assert pp.initial_state.velocity is not None and pp.initial_state.velocity.lo == 12.0
    (goal,) = pp.goals
    assert goal.position_lanelets == (3,)
    assert (goal.time_step.lo, goal.time_step.hi) == (35.0, 40.0)
    assert "trafficSign" in sc.other_elements


def test_reader_2018b_uncertain_states_read_by_hand() -> None:
    sc = read_scenario(DATA / "DEU_A9-3_1_T-1.xml")
    assert sc.version == "2018b" and sc.time_step_size == 0.2
    assert sc.tags == ("urban", "lane_change", "multi_lane")  # the `tags` attribute
    ob = next(o for o in sc.obstacles if o.id == 3536)
    init = ob.initial_state
    assert init.position is None
    (region,) = init.position_shapes
    assert isinstance(region, Rectangle)
    assert (region.length, region.width, region.orientation) == (0.58188, 0.35945, -1.96)
    assert region.center.tolist() == [351.6643758281, -5866.331045464546]
    assert init.orientation is not None
    assert (init.orientation.lo, init.orientation.hi) == (0.0011, 0.0347)
    assert init.velocity is not None and (init.velocity.lo, init.velocity.hi) == (27.0104, 27.4908)
    last = ob.trajectory[-1]
    assert last.time_step.lo == 30.0
    assert last.center.tolist() == [516.3484496401238, -5863.958142068732]
    goal = sc.planning_problems[0].goals[0]
    assert (goal.time_step.lo, goal.time_step.hi) == (0.0, 30.0)
    assert goal.position_shapes == () and goal.position_lanelets == ()


def test_reader_2018b_lanelets_and_goal_read_by_hand() -> None:
    sc = read_scenario(DATA / "USA_Lanker-1_1_T-1.xml")
    ll = sc.lanelets[3630]
    assert ll.left[0].tolist() == [-4.7329, -6.4451] and ll.left[1].tolist() == [-2.1104, -0.9396]
    assert ll.predecessors == (3567,) and ll.successors == (3650,)
    assert (ll.adjacent_left, ll.adjacent_left_same) == (3628, True)
    assert (ll.adjacent_right, ll.adjacent_right_same) == (3632, True)
    assert ll.speed_limit == 13.4112
    ob = next(o for o in sc.obstacles if o.id == 1213)
    assert ob.initial_state.center.tolist() == [6.6928, 14.2381]
    assert ob.initial_state.acceleration is not None and ob.initial_state.acceleration.lo == 0.31699
    assert ob.trajectory[0].center.tolist() == [7.1255, 15.1052]
    (goal,) = sc.planning_problems[0].goals
    (rect,) = goal.position_shapes
    assert isinstance(rect, Rectangle)
    assert (rect.length, rect.width, rect.orientation) == (2.027, 1.5593, 1.0991)
    assert rect.center.tolist() == [13.083, 26.9093]
    assert goal.velocity is not None and (goal.velocity.lo, goal.velocity.hi) == (5.9825, 11.9825)
    over = read_scenario(DATA / "ZAM_Over-1_1.xml")
    l1000 = over.lanelets[1000]
    assert l1000.left[2].tolist() == [2.0, 0.001]
    assert (l1000.adjacent_left, l1000.adjacent_left_same) == (1001, False)  # "opposite"


def _write(tmp_path: Path, name: str, text: str) -> Path:
    p = tmp_path / name
    p.write_text(text)
    return p


def test_malformed_files_raise_value_error_naming_the_element(tmp_path: Path) -> None:
    good = (DATA / "DEU_Test-1_1_T-1.xml").read_text()
    bad_number = good.replace("<x>35.1</x>", "<x>abc</x>", 1)
    path = _write(tmp_path, "bad_number.xml", bad_number)
    with pytest.raises(ValueError, match=r"bad_number\.xml.*planningProblem\[id=8\]/initialState"):
        read_scenario(path)
    # a lanelet whose bounds differ in length
    i = good.index("<leftBound>")
    j = good.index("</point>", i) + len("</point>")
    path = _write(tmp_path, "bad_bounds.xml", good[:i] + "<leftBound>" + good[j:])
    with pytest.raises(ValueError, match=r"bad_bounds\.xml.*lanelet\[id=1\]"):
        read_scenario(path)
    path = _write(tmp_path, "bad_version.xml", good.replace('"2020a"', '"2017a"', 1))
    with pytest.raises(ValueError, match=r"2017a.*2018b.*2020a"):
        read_scenario(path)
    path = _write(
        tmp_path, "bad_ref.xml", good.replace('<successor ref="3"/>', '<successor ref="99"/>')
    )
    with pytest.raises(ValueError, match=r"lanelet\[id=1\].*unknown lanelet 99"):
        read_scenario(path)
    path = _write(tmp_path, "truncated.xml", good[: len(good) // 2])
    with pytest.raises(ValueError, match="not well-formed"):
        read_scenario(path)
    with pytest.raises(FileNotFoundError):
        read_scenario(tmp_path / "missing.xml")


def test_route_follows_successors_read_by_hand() -> None:
    # Lanker: the ego at (0, 0) starts in 3630; 3630 -> 3650 -> 3614 by <successor ref>, and the
    # goal rectangle's centre (13.083, 26.9093) lies in 3614.
    ep = load_commonroad(DATA / "USA_Lanker-1_1_T-1.xml")
    assert ep.initial_lanelet == 3630
    assert ep.road.route == (3630, 3650, 3614)
    lls = ep.scenario.lanelets
    assert points_in_polygon(np.array([[13.083, 26.9093]]), lls[3614].polygon)[0]
    # DEU_Test: the ego at (35.1, 2.1) in lanelet 1 (y in [0, 4]); goal lanelet 3 is its successor
    test = load_commonroad(DATA / "DEU_Test-1_1_T-1.xml")
    assert test.road.route == (1, 3)
    # the drivable band: lanelets 1/3 (y 0..4) and their left neighbours 2/4 (y 4..8), straight
    # along x: the Frenet band about the centre of lane 1 (y = 2) is [-2, 6]
    assert test.road.d_min == pytest.approx(-2.0, abs=0.051)
    assert test.road.d_max == pytest.approx(6.0, abs=0.051)
    assert test.road.lane_offsets == (0.0, 4.0)


def test_the_opposite_direction_lane_is_road() -> None:
    # ZAM_Over: lanelet 1000 (right bound y = -3.25, left bound y = 0 at x = 0) has the
    # opposite-direction lanelet 1001 on its left (<adjacentLeft ref="1001" drivingDir="opposite">).
    # Both are road; passing the parked car needs 1001.
    ep = load_commonroad(DATA / "ZAM_Over-1_1.xml")
    assert set(ep.road.lanelets) == {1000, 1001}
    assert ep.road.lane_offsets == (0.0, 3.25)
    assert ep.road.d_max == pytest.approx(1.625 + 3.25, abs=0.051)
    same = load_commonroad(DATA / "ZAM_Over-1_1.xml", opposite_lanes=False)
    assert same.road.lanelets == (1000,)
    assert same.road.lane_offsets == (0.0,)
    assert same.road.d_max == pytest.approx(1.625, abs=0.051)
    # the middle point of 1001's centre line is on the road only with it
    lls = ep.scenario.lanelets
    centre = lls[1001].center[len(lls[1001].center) // 2]
    assert any(points_in_polygon(centre[None, :], o)[0] for o in ep.road.outlines)
    assert not any(points_in_polygon(centre[None, :], o)[0] for o in same.road.outlines)


def test_reference_fit_of_a_circle_is_within_centimetres() -> None:
    # independent truth: a circle of radius 30 m, 120 degrees
    phi = np.linspace(0.0, 2.0 * np.pi / 3.0, 200)
    pts = np.column_stack((30.0 * np.sin(phi), 30.0 - 30.0 * np.cos(phi)))
    ref, err = fit_reference_line(pts)
    s = np.linspace(0.0, ref.length - 5.0, 50)
    x, y, _, _ = ref.evaluate(s)
    radius = np.hypot(x, y - 30.0)
    assert np.max(np.abs(radius - 30.0)) < 0.03
    assert err < 0.03


def _recorded_positions(path: Path) -> dict[int, tuple[int, np.ndarray]]:
    """Obstacle id -> (first time step, positions (m, 2)), parsed independently."""
    root = ET.parse(path).getroot()
    out: dict[int, tuple[int, np.ndarray]] = {}
    for ob in root:
        if ob.tag not in ("obstacle", "dynamicObstacle"):
            continue
        if ob.tag == "obstacle" and (ob.findtext("role") or "").strip() != "dynamic":
            continue
        states = [ob.find("initialState"), *ob.findall("trajectory/state")]
        pts = []
        for st in states:
            assert st is not None
            p = st.find("position/point")
            if p is None:
                p = st.find("position/rectangle/center")
            assert p is not None
            pts.append([float(p.findtext("x") or "nan"), float(p.findtext("y") or "nan")])
        first = int(float(states[0].findtext("time/exact") or "nan"))  # type: ignore[union-attr]
        out[int(ob.get("id", "-1"))] = (first, np.array(pts))
    return out


@pytest.mark.parametrize("path", FILES, ids=[f.stem for f in FILES])
def test_replay_reproduces_recorded_positions(path: Path) -> None:
    ep = load_commonroad(path)
    traffic = ReplayTraffic(ep, 0.05)
    r = steps_per_record(ep.time_step_size, 0.05)
    assert r == round(ep.time_step_size / 0.05)
    recorded = _recorded_positions(path)
    index = {u.id: i for i, u in enumerate(ep.users)}
    last = max((first + len(p) - 1 for first, p in recorded.values()), default=0)
    prev = traffic.states()
    checked = 0
    for n in range(1, last * r + 1):
        traffic.step(0.05)
        now = traffic.states()
        k, rem = divmod(n, r)
        for oid, (first, pts) in recorded.items():
            i = index[oid]
            j = k - first
            if rem == 0 and 0 <= j < len(pts):
                assert np.max(np.abs(now[i, :2] - pts[j])) <= 1e-9
                checked += 1
            elif rem and 0 <= j < len(pts) - 1:
                f = rem / r
                expect = (1.0 - f) * pts[j] + f * pts[j + 1]
                assert np.max(np.abs(now[i, :2] - expect)) <= 1e-9
            elif j >= len(pts) or j < 0:
                assert np.hypot(*now[i, :2]) > 1e5  # not in the scene
        prev = now
    assert prev.shape == (len(ep.users), 4)
    assert checked == sum(len(p) - 1 for _, p in recorded.values())


def test_env_perception_is_the_recording_without_noise() -> None:
    path = DATA / "DEU_A9-3_1_T-1.xml"  # 0.2 s time step: 4 env steps per recorded step
    env = gym.make("SafeTube-v0", scenario="commonroad", scenario_file=path, noise="none")
    _, info = env.reset(seed=0)
    recorded = _recorded_positions(path)
    assert info["benchmark_id"] == "DEU_A9-3_1_T-1"
    assert info["tags"] == ("urban", "lane_change", "multi_lane")
    ego0 = np.array([331.22634, -5863.5773, 28.2656, 0.017300000])  # initialState, by hand
    assert np.array_equal(info["true_state"], ego0)
    for n in range(1, 9):
        _, _, term, trunc, info = env.step(np.array([0.0, 0.0], dtype=np.float32))
        assert not (term or trunc)
        if n % 4 == 0:
            got = {tuple(np.round(o.state[:2], 9)) for o in info["perception"].obstacles}
            for first, pts in recorded.values():
                if first <= n // 4 < first + len(pts):
                    d = np.hypot(*(pts[n // 4 - first] - info["true_state"][:2]))
                    if d <= 100.0:
                        assert tuple(np.round(pts[n // 4 - first], 9)) in got


def test_goal_in_interval_ends_the_episode() -> None:
    # ZAM_Tutorial: goal = lanelet 1 (y in [-1.75, 1.75]) at time steps 35..40 (3.5-4.0 s);
    # the ego starts in lanelet 1 at 22 m/s heading 0 and keeps its speed.
    env = gym.make(
        "SafeTube-v0",
        scenario="commonroad",
        scenario_file=DATA / "ZAM_Tutorial-1_2_T-1.xml",
        noise="none",
    )
    env.reset(seed=0)
    t = 0.0
    term = trunc = False
    info: dict = {}
    while not (term or trunc):
        _, _, term, trunc, info = env.step(np.array([0.0, 0.0], dtype=np.float32))
        t = info["time"]
        if t < 3.5 - 1e-9:
            assert not info["goal_reached_in_interval"]
    assert term and info["goal_reached_in_interval"] and not info["collision"]
    assert math.isclose(t, 3.5, abs_tol=1e-9)
    assert abs(info["true_state"][1]) < 1.75


def test_unknown_scenario_and_missing_file_are_refused() -> None:
    with pytest.raises(ValueError, match="commonroad"):
        gym.make("SafeTube-v0", scenario="nope")
    with pytest.raises(ValueError, match="scenario_file"):
        gym.make("SafeTube-v0", scenario="commonroad")
    with pytest.raises(FileNotFoundError):
        gym.make("SafeTube-v0", scenario="commonroad", scenario_file=DATA / "missing.xml")
