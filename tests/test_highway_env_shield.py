"""HighwayEnvShield against real highway-env objects (no mocks): lanes, perception, a close call."""

from __future__ import annotations

import itertools
import math
from typing import Any

import gymnasium as gym
import highway_env  # noqa: F401  (registers highway-env's envs)
import numpy as np
import pytest
from highway_env.road.lane import (
    AbstractLane,
    CircularLane,
    PolyLane,
    PolyLaneFixedWidth,
    SineLane,
    StraightLane,
)
from highway_env.vehicle.kinematics import Vehicle

import safe_tube_env  # noqa: F401  (registers SafeTube-v0)
from safe_tube_env.wrappers import (
    SUPPORTED_ENVS,
    HighwayEnvShield,
    HighwayShieldConfig,
    SafetyGymnasiumStep,
    TubeMPCShield,
)
from safe_tube_env.wrappers.highway_env_lanes import (
    lane_to_reference_line,
    route_to_reference_line,
)

CONTINUOUS = {"action": {"type": "ContinuousAction"}}
TOL = 1e-6


def _centre_points(lane: AbstractLane, n: int = 801) -> tuple[np.ndarray, np.ndarray]:
    lon = np.linspace(0.0, float(lane.length), n)
    return lon, np.array([lane.position(float(s), 0.0) for s in lon], dtype=float)


LANES: list[tuple[str, AbstractLane]] = [
    ("straight", StraightLane([3.0, -4.0], [180.0, 60.0], width=4.0)),
    ("circular-left", CircularLane([10.0, -5.0], 30.0, 0.3, 2.4, clockwise=True)),
    ("circular-right", CircularLane([-7.0, 2.0], 18.0, 2.0, -0.6, clockwise=False)),
    ("sine", SineLane([0.0, 0.0], [160.0, 0.0], 3.25, 2.0 * np.pi / 160.0, np.pi / 2)),
    ("poly-fixed", PolyLaneFixedWidth([(0, 0), (12, 0.4), (25, 2.0), (36, 5.5), (44, 10.0)])),
    (
        "poly",
        PolyLane(
            [(0, 0), (15, 1.0), (30, 4.0), (42, 9.0)],
            [(0, 2), (15, 3.0), (30, 6.0), (42, 11.0)],
            [(0, -2), (15, -1.0), (30, 2.0), (42, 7.0)],
        ),
    ),
]


@pytest.mark.parametrize(("name", "lane"), LANES, ids=[n for n, _ in LANES])
def test_reference_line_matches_highway_env_lane_geometry(name: str, lane: AbstractLane) -> None:
    """Every point of highway-env's centre line (``lane.position(s, 0)``, its own code) lies
    within 1e-6 m of the converted line; straight and circular lanes also share highway-env's
    arc length, heading and lateral coordinate exactly."""
    ref = lane_to_reference_line(lane)
    lon, pts = _centre_points(lane)
    if isinstance(lane, PolyLaneFixedWidth):  # the corners of the polyline are the worst points
        from safe_tube_env.wrappers.highway_env_lanes import _poly_points

        pts = np.vstack((pts, _poly_points(lane)))
    _, d = ref.to_frenet(pts)
    assert float(np.max(np.abs(d))) <= TOL
    if isinstance(lane, StraightLane | CircularLane) and not isinstance(lane, SineLane):
        x, y, th, _ = ref.evaluate(lon)
        assert np.max(np.hypot(x - pts[:, 0], y - pts[:, 1])) <= TOL
        heading = np.array([lane.heading_at(float(s)) for s in lon])
        assert np.max(np.abs(np.angle(np.exp(1j * (th - heading))))) <= TOL
        for lat in (-3.0, 1.5):
            off = np.array([lane.position(float(s), lat) for s in lon])
            xo, yo, _ = ref.frenet_to_cartesian(lon, np.full_like(lon, lat))
            assert np.max(np.hypot(xo - off[:, 0], yo - off[:, 1])) <= TOL
    # the arc length agrees with the polyline's/curve's own length where it is an arc length
    if not isinstance(lane, SineLane | PolyLaneFixedWidth):
        assert abs(ref.length - float(lane.length)) <= TOL


def test_racetrack_route_chains_every_lane_within_tolerance() -> None:
    """The racetrack's outer loop (straights and arcs of highway-env's network) as one line."""
    env = gym.make("racetrack-v0", config=CONTINUOUS)
    env.reset(seed=0)
    net = env.unwrapped.road.network  # type: ignore[attr-defined]
    idx = ("a", "b", 0)
    chain = [idx]
    for _ in range(12):
        lane = net.get_lane(chain[-1])
        nxt = tuple(net.next_lane(chain[-1], position=lane.position(lane.length, 0.0)))
        if nxt == chain[0] or nxt in chain:
            break
        chain.append(nxt)
    lanes = [net.get_lane(i) for i in chain]
    ref, used = route_to_reference_line(lanes)
    assert used == len(lanes) >= 5
    assert {type(la) for la in lanes} == {StraightLane, CircularLane}
    # every lane lies on the chain (its first 10 m may be a bridge where highway-env's lanes do
    # not meet); the joins of highway-env's racetrack are measured here too
    gaps = []
    for prev, lane in itertools.pairwise(lanes):
        gaps.append(np.hypot(*(prev.position(prev.length, 0.0) - lane.position(0.0, 0.0))))
    assert max(gaps) > 0.5  # highway-env's racetrack lanes do not meet exactly
    for lane in lanes:
        lon = np.linspace(min(10.0, 0.5 * lane.length), lane.length, 201)
        pts = np.array([lane.position(float(s), 0.0) for s in lon])
        assert float(np.max(np.abs(ref.to_frenet(pts)[1]))) <= TOL
    env.close()


def test_perception_is_highway_env_state() -> None:
    env = gym.make("highway-fast-v0", config=CONTINUOUS)
    shield = HighwayEnvShield(env, config={"sensor_range": 60.0})
    shield.reset(seed=3)
    shield.step(np.array([0.0, 0.0]))
    base: Any = env.unwrapped
    p = shield.perception_builder.perceive(base)
    ego = base.vehicle
    wrapped = (float(ego.heading) + math.pi) % (2 * math.pi) - math.pi
    np.testing.assert_array_equal(p.ego, [ego.position[0], ego.position[1], ego.speed, wrapped])
    assert (p.ego_length, p.ego_width) == (ego.LENGTH, ego.WIDTH) == (5.0, 2.0)
    others = [
        v
        for v in base.road.vehicles
        if v is not ego and np.hypot(*(v.position - ego.position)) <= 60.0
    ]
    assert len(p.obstacles) == len(others) > 0
    for ob, v in zip(p.obstacles, others, strict=True):
        np.testing.assert_array_equal(ob.state[:3], [v.position[0], v.position[1], v.speed])
        assert (ob.length, ob.width) == (v.LENGTH, v.WIDTH)
        lane = base.road.network.get_lane(v.target_lane_index)
        _, pts = _centre_points(lane, 51)
        assert ob.lane is not None
        assert float(np.max(np.abs(ob.lane.to_frenet(pts)[1]))) <= TOL
    # the road: highway-fast-v0 has 3 lanes 4 m apart at y = 0, 4, 8 (highway-env's
    # straight_road_network), so the offsets from the ego's lane are (0 - y, 4 - y, 8 - y)
    y_lane = 4.0 * ego.lane_index[2]
    assert p.road.lane_offsets == tuple(sorted(4.0 * k - y_lane for k in range(3)))
    assert p.road.lane_width == 4.0 and p.road.shoulder == 1.0
    _, d = p.road.reference.to_frenet(ego.position)
    assert abs(float(d) - (ego.position[1] - y_lane)) <= TOL
    env.close()


def _close_call(shielded: bool) -> tuple[bool, float, list[float]]:
    """Ego at 25 m/s, full throttle, toward a car standing 90 m ahead in its lane."""
    env = gym.make("highway-v0", config={**CONTINUOUS, "vehicles_count": 0, "duration": 12})
    run: gym.Env[Any, Any] = HighwayEnvShield(env) if shielded else env
    run.reset(seed=0)
    base: Any = env.unwrapped
    ego = base.vehicle
    ego.position = np.array([100.0, 4.0])
    ego.heading = 0.0
    ego.speed = 25.0
    base.road.vehicles = [ego, Vehicle(base.road, np.array([190.0, 4.0]), heading=0.0, speed=0.0)]
    if shielded:
        # the shield perceives the edited scene at its next frame; forget the reset's scene
        assert isinstance(run, HighwayEnvShield)
        run.filter.reset()
    costs: list[float] = []
    episode_cost = 0.0
    for _ in range(12):
        _, _, term, trunc, info = run.step(np.array([1.0, 0.0], dtype=np.float32))
        if shielded:
            costs.append(info["cost"])
            episode_cost = info["episode_cost"]
        if term or trunc:
            break
    crashed = bool(ego.crashed)
    env.close()
    return crashed, episode_cost, costs


def test_close_call_crashes_unshielded_and_not_shielded() -> None:
    crashed, _, _ = _close_call(shielded=False)
    assert crashed  # highway-env's own flag
    crashed, episode_cost, costs = _close_call(shielded=True)
    assert not crashed
    assert episode_cost == 0.0 and costs and set(costs) == {0.0}


def test_episode_cost_counts_an_unavoidable_crash() -> None:
    """A standing car 6 m ahead of a 25 m/s ego: no command avoids it; the cost says so."""
    env = gym.make("highway-v0", config={**CONTINUOUS, "vehicles_count": 0, "duration": 5})
    shield = HighwayEnvShield(env)
    shield.reset(seed=0)
    base: Any = env.unwrapped
    ego = base.vehicle
    ego.position, ego.heading, ego.speed = np.array([100.0, 4.0]), 0.0, 25.0
    base.road.vehicles = [ego, Vehicle(base.road, np.array([111.0, 4.0]), heading=0.0, speed=0.0)]
    total = 0.0
    for _ in range(5):
        _, _, term, trunc, info = shield.step(np.array([1.0, 0.0]))
        assert info["cost"] in (0.0, 1.0)
        total += info["cost"]
        assert info["episode_cost"] == total
        if term or trunc:
            break
    assert ego.crashed and term and total == 1.0
    env.close()


@pytest.mark.parametrize(
    ("env_id", "config", "needle"),
    [
        ("merge-v0", None, "merge-v*"),
        ("roundabout-v0", None, "roundabout-v*"),
        ("two-way-v0", None, "two-way-v0"),
        ("u-turn-v0", None, "u-turn-v0"),
        ("highway-v0", None, "DiscreteMetaAction"),
        ("racetrack-v0", None, "lateral=True"),
        ("intersection-v1", None, "dynamical=True"),
        ("SafeTube-v0", None, "TubeMPCShield"),
    ],
)
def test_unsupported_envs_raise_naming_the_supported_ones(
    env_id: str, config: dict[str, Any] | None, needle: str
) -> None:
    if env_id in ("merge-v0", "roundabout-v0", "two-way-v0", "u-turn-v0"):
        # highway-env 1.12's own failure with a continuous action, already in its constructor
        # (merge/roundabout in the reward code, two-way/u-turn on target_speeds); the shield
        # names these envs as unsupported whatever their action
        with pytest.raises((ValueError, AttributeError)):
            gym.make(env_id, config=CONTINUOUS)
    env = gym.make(env_id) if config is None else gym.make(env_id, config=config)
    with pytest.raises(ValueError) as err:
        HighwayEnvShield(env)
    msg = str(err.value)
    assert needle in msg
    assert all(name in msg for name in SUPPORTED_ENVS)
    if env_id != "SafeTube-v0":
        assert '{"action": {"type": "ContinuousAction"}}' in msg
    env.close()


def test_gym_make_spec_rebuilds_both_shielded_stacks() -> None:
    cfg = HighwayShieldConfig(sensor_range=70.0)
    env = HighwayEnvShield(gym.make("highway-fast-v0", config=CONTINUOUS), config=cfg)
    assert env.spec is not None
    again = gym.make(env.spec)
    assert isinstance(again, HighwayEnvShield) and again.config == cfg
    o1, _ = env.reset(seed=5)
    o2, _ = again.reset(seed=5)
    np.testing.assert_array_equal(o1, o2)
    a = np.array([0.3, -0.1])
    r1 = env.step(a)
    r2 = again.step(a)
    np.testing.assert_array_equal(r1[0], r2[0])
    assert r1[1] == r2[1]
    np.testing.assert_array_equal(r1[4]["shield"]["u_applied"], r2[4]["shield"]["u_applied"])

    tube = TubeMPCShield(gym.make("SafeTube-v0", scenario="overtake"), robust=False)
    assert tube.spec is not None
    tube2 = gym.make(tube.spec)
    assert isinstance(tube2, TubeMPCShield) and tube2.config.robust is False
    tube2.reset(seed=0)
    tube_info = tube2.step(np.zeros(2, dtype=np.float32))[4]
    # the same info["shield"] keys as TubeMPCShield's (plus the per-frame ones)
    assert set(tube_info["shield"]) <= set(r1[4]["shield"])
    assert set(r1[4]["shield"]) - set(tube_info["shield"]) == {
        "frames",
        "frame_solve_time_s",
        "w_residual",
        "w_inside",
    }
    env.close()
    again.close()


def test_safetube_episode_cost_and_six_value_step() -> None:
    """Steering hard left at full throttle leaves the road; the cost is 1 from then on."""
    env = SafetyGymnasiumStep(gym.make("SafeTube-v0", scenario="overtake", noise="none"))
    _, info = env.reset(seed=0)
    assert info["episode_cost"] == 0.0
    total = 0.0
    for _ in range(400):
        out = env.step(np.array([1.0, 1.0], dtype=np.float32))
        assert len(out) == 6
        _, reward, cost, term, trunc, info = out
        assert isinstance(reward, float) and cost == info["cost"]
        assert cost == (1.0 if (info["collision"] or info["offroad"]) else 0.0)
        total += cost
        assert info["episode_cost"] == total
        if term or trunc:
            break
    assert info["offroad"] and total == 1.0
    plain = SafetyGymnasiumStep(gym.make("CartPole-v1"))
    plain.reset(seed=0)
    with pytest.raises(ValueError, match="no 'cost'"):
        plain.step(0)


def test_cli_bench_highway_env_records_match_a_direct_rollout(tmp_path: Any) -> None:
    """``safe-tube bench highway-env`` on one cell; the unshielded record is highway-env's own
    rollout of the same policy and seed (rerun here), the shielded one is scored alike."""
    import json

    from safe_tube_env.cli import main

    out = tmp_path / "hw"
    argv = ["bench", "highway-env", "--seeds", "1", "--envs", "exit-v0"]
    assert main([*argv, "--policies", "full", "--no-gif", "--out", str(out)]) == 0
    recs = [json.loads(line) for line in (out / "records.jsonl").read_text().splitlines()]
    assert sorted(r["shielded"] for r in recs) == [False, True]
    assert (out / "results.md").read_text().count("| full |") == 2
    assert (out / "rates.png").stat().st_size > 0
    env = gym.make("exit-v0", config=CONTINUOUS)
    env.reset(seed=0)
    ret, steps = 0.0, 0
    while True:
        _, r, term, trunc, _ = env.step(np.array([1.0, 0.0], dtype=np.float32))
        ret, steps = ret + float(r), steps + 1
        if term or trunc:
            break
    base: Any = env.unwrapped
    plain = next(r for r in recs if not r["shielded"])
    assert plain["return"] == pytest.approx(ret, abs=1e-9) and plain["steps"] == steps
    assert plain["crashed"] == bool(base.vehicle.crashed)
    shielded = next(r for r in recs if r["shielded"])
    assert shielded["frames"] == 5 * shielded["steps"]  # exit-v0: 5 frames per decision
    env.close()
