"""Faults of the perception and the solver are decisions of the shield, not exceptions.

Each fault is injected between a real ``SafeTube-v0`` env and ``TubeMPCShield`` (a wrapper that
changes the perception the env hands to the shield on a few steps, or a solver that raises):
no exception leaves ``step``, the step's status is ``fault`` with a reason, and the applied input
is finite and inside the actuator limits. An obstacle that drops out of the perception is
replaced by its last good perception, and its grown set contains the car's true position over
the gap (truth: the simulator's traffic states).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import replace
from typing import Any, cast

import gymnasium as gym
import numpy as np
import pytest

import safe_tube_env  # noqa: F401  (registers the envs)
from safe_tube_env.envs.safe_tube_env import SafeTubeEnv
from safe_tube_env.geometry.shapes import rectangle_corners
from safe_tube_env.perception import Perception
from safe_tube_env.wrappers import TubeMPCShield

Fault = Callable[[Perception, np.ndarray], Perception]


class PerceptionFault(gym.Wrapper[Any, Any, Any, Any]):
    """Hands the shield ``fault(perception, truth)`` instead of the perception on ``steps``.

    Step ``k`` is the perception returned by the env's ``k``-th ``step`` (0: ``reset``);
    ``truth`` are the simulator's traffic states at that perception. Both are kept per step
    (``handed``, ``truth``).
    """

    def __init__(self, env: gym.Env[Any, Any], fault: Fault, steps: range) -> None:
        super().__init__(env)
        self.fault, self.steps, self.k = fault, steps, 0
        self.truth: list[np.ndarray] = []
        self.handed: list[Perception] = []

    def _handed(self, info: dict[str, Any]) -> dict[str, Any]:
        base = cast(SafeTubeEnv, self.env.unwrapped)
        assert base.true_traffic is not None
        truth = base.true_traffic.states()
        if self.k in self.steps:
            info["perception"] = self.fault(info["perception"], truth)
        self.truth.append(truth)
        self.handed.append(info["perception"])
        return info

    def reset(self, **kwargs: Any) -> tuple[Any, dict[str, Any]]:
        obs, info = self.env.reset(**kwargs)
        self.k, self.truth, self.handed = 0, [], []
        return obs, self._handed(info)

    def step(self, action: Any) -> tuple[Any, Any, bool, bool, dict[str, Any]]:
        obs, reward, term, trunc, info = self.env.step(action)
        self.k += 1
        return obs, reward, term, trunc, self._handed(info)


class Victim:
    """The car nearest the ego when the fault starts, followed by its true index."""

    def __init__(self) -> None:
        self.true_index: int | None = None

    def perceived_index(self, p: Perception, truth: np.ndarray) -> int:
        """Index in ``p.obstacles`` of the victim (the perceived car nearest its true state)."""
        xy = np.array([o.state[:2] for o in p.obstacles])
        if self.true_index is None:
            j = int(np.argmin(np.hypot(*(xy - p.ego[:2]).T)))
            self.true_index = int(np.argmin(np.hypot(*(truth[:, :2] - xy[j]).T)))
        return int(np.argmin(np.hypot(*(xy - truth[self.true_index, :2]).T)))


def _run(
    fault: Fault, steps: range, n: int, scenario: str = "overtake"
) -> tuple[TubeMPCShield, PerceptionFault, list[dict[str, Any]], list[Any]]:
    """A half-throttle episode (seed 3) with ``fault`` on ``steps``; infos and results."""
    faulty = PerceptionFault(
        gym.make("SafeTube-v0", scenario=scenario, noise="paper"), fault, steps
    )
    env = TubeMPCShield(faulty)
    env.reset(seed=3)
    infos, results = [], []
    for _ in range(n):
        _, _, term, trunc, info = env.step(np.array([0.5, 0.0], dtype=np.float32))
        infos.append(info["shield"])
        results.append(env.last_result)
        assert not (term or trunc)
    return env, faulty, infos, results


def _applied_is_valid(env: TubeMPCShield, sh: dict[str, Any]) -> None:
    scale = env.action_scale
    u = sh["u_applied"]
    assert np.all(np.isfinite(u))
    assert np.all(u >= scale.low - 1e-9) and np.all(u <= scale.high + 1e-9)


def _contains(polys: np.ndarray, p: np.ndarray) -> bool:
    """Whether the point ``p`` lies in one of the convex CCW quadrilaterals ``polys``."""
    for q in polys:
        e = np.roll(q, -1, axis=0) - q
        r = p - q
        if np.all(e[:, 0] * r[:, 1] - e[:, 1] * r[:, 0] >= -1e-9):
            return True
    return False


def test_a_non_finite_ego_state_brakes_in_lane_from_the_last_estimate() -> None:
    """Steps 20-22 hand the shield a NaN ego state (which raised out of ``project`` before):
    each is a ``fault`` braking at the actuator limit; afterwards the shield runs as before."""

    def nan_ego(p: Perception, truth: np.ndarray) -> Perception:
        return replace(p, ego=np.full(4, np.nan))

    env, _, infos, results = _run(nan_ego, range(20, 23), n=40)
    low = env.action_scale.low
    for k, sh in enumerate(infos):
        _applied_is_valid(env, sh)
        if k in range(20, 23):
            assert sh["status"] == "fault"
            assert "ego state not finite: braking in lane from the last estimate" in sh["reason"]
            assert sh["u_applied"][0] == pytest.approx(low[0])
            assert results[k].rule == "ego_fault"
        else:
            assert sh["status"] in ("ok", "fallback", "infeasible"), sh["reason"]
    assert any(sh["status"] == "ok" for sh in infos[25:])


def test_a_non_finite_obstacle_is_replaced_by_its_last_good_perception() -> None:
    """Steps 20-24 give the car nearest the ego a NaN state (the step braked at -6 m/s² and lost
    every other car before): it is dropped and held at its last good perception, every other car
    stays in the prediction, the step is a ``fault``, and the held set contains the true car."""
    victim = Victim()

    def nan_obstacle(p: Perception, truth: np.ndarray) -> Perception:
        j = victim.perceived_index(p, truth)
        obstacles = list(p.obstacles)
        obstacles[j] = replace(obstacles[j], state=np.full(4, np.nan))
        return replace(p, obstacles=tuple(obstacles))

    env, faulty, infos, results = _run(nan_obstacle, range(20, 25), n=35)
    for k, sh in enumerate(infos):
        _applied_is_valid(env, sh)
        res = results[k]
        if k not in range(20, 25):
            assert sh["status"] != "fault"
            continue
        assert sh["status"] == "fault"
        assert "1 obstacle state(s) not finite, dropped" in sh["reason"]
        assert "replaced by the last good perception" in sh["reason"]
        assert len(res.held_obstacles) == 1
        assert res.occupancy is not None
        assert res.occupancy.n_obstacles == len(faulty.handed[k].obstacles)
        _assert_held_set_contains_the_car(env, faulty, res, victim, k)


def _assert_held_set_contains_the_car(
    env: TubeMPCShield, faulty: PerceptionFault, res: Any, victim: Victim, k: int
) -> None:
    """The true footprint (centre and corners) of the victim at the perception time of step
    ``k`` lies in its held set of the first prediction step."""
    occ = res.occupancy
    (i_held,) = res.held_obstacles
    polys = occ.polygons[0][occ.owner == i_held]
    assert victim.true_index is not None
    car = faulty.truth[k][victim.true_index]
    size = cast(SafeTubeEnv, env.unwrapped)._sizes[victim.true_index]
    corners = rectangle_corners(car[:2], float(car[3]), float(size[0]), float(size[1]))
    assert _contains(polys, car[:2])
    assert all(_contains(polys, c) for c in corners)


@pytest.mark.parametrize("scenario", ["overtake", "curve"])
def test_an_occluded_obstacle_is_held_with_a_set_that_contains_the_true_car(scenario: str) -> None:
    """The car nearest the ego vanishes from the perception on steps 20-49 (1.5 s). For 1 s the
    shield holds it at its last good perception (status ``fault``): at every such step the true
    footprint of the car at the perception time lies in its grown set of the first prediction
    step. After 1 s it is forgotten."""
    victim = Victim()

    def occlude(p: Perception, truth: np.ndarray) -> Perception:
        j = victim.perceived_index(p, truth)
        return replace(p, obstacles=tuple(o for i, o in enumerate(p.obstacles) if i != j))

    env, faulty, infos, results = _run(occlude, range(20, 50), n=60, scenario=scenario)
    held_steps = 0
    for k, sh in enumerate(infos):
        _applied_is_valid(env, sh)
        res = results[k]
        gap = 0.05 * (k - 19)
        if k not in range(20, 50) or gap > 1.0 + 1e-9:
            assert sh["status"] != "fault" and not res.held_obstacles
            continue
        held_steps += 1
        assert sh["status"] == "fault" and "replaced by the last good perception" in sh["reason"]
        assert f"({gap:.2f} s ago)" in sh["reason"]
        assert len(res.held_obstacles) == 1
        _assert_held_set_contains_the_car(env, faulty, res, victim, k)
    assert held_steps == 20


def test_a_solver_exception_brakes_in_lane() -> None:
    """The MPC's solve raises on steps 20-22: each is a ``fault`` that brakes in lane; the step
    after runs the MPC again."""
    env = TubeMPCShield(gym.make("SafeTube-v0", scenario="intersection", noise="paper"))
    env.reset(seed=3)
    mpc = env.filter.solvers()[0]

    def raising(*args: Any, **kwargs: Any) -> Any:
        raise RuntimeError("QP backend failed")

    low = env.action_scale.low
    for k in range(30):
        if k == 20:
            mpc.solve = raising  # type: ignore[method-assign]
        if k == 23:
            del mpc.solve
        _, _, term, trunc, info = env.step(np.array([0.5, 0.0], dtype=np.float32))
        sh = info["shield"]
        _applied_is_valid(env, sh)
        if k in range(20, 23):
            assert sh["status"] == "fault"
            assert sh["reason"].startswith("solver: RuntimeError: QP backend failed")
            assert sh["u_applied"][0] == pytest.approx(low[0])
        else:
            assert sh["status"] != "fault"
        assert not (term or trunc)
