"""The tube MPC without the backup layer (``paper-tube``) on the curve, and the fresh plan start.

``docs/tube_mpc.md``, *Traced: the tube MPC leaving the curve*: a fresh Frenet plan in the bend
started from the car taken to drive straight, i.e. with a lateral acceleration
``d_ddot = -v^2 kappa_r / (1 - kappa_r d)`` toward the outside (-4.4 m/s² at 20 m/s). The plan's
quintic dipped about 1 m toward the outer edge, where the extended end of the continuation
left the IRIS region (assumption (A)), the terminal-constrained QP stayed infeasible, and the
MPC's own braking fallback drifted the car off the road (seed 883046 at step 192; seed 883037
at step 173 on the sources of the issue, 6945ac254bd6). A fresh plan now starts with the car
driving along the road at its offset (:func:`~safe_tube_env.shield.plan.fresh_start`,
``ShieldConfig.fresh_start_on_road``).
"""

from __future__ import annotations

import math
from typing import Any

import gymnasium as gym
import numpy as np
import pytest

import safe_tube_env.shield
import safe_tube_env.wrappers  # (importing the package registers the envs)
from safe_tube_env.evaluation import run_episode
from safe_tube_env.perception import Perception
from safe_tube_env.shield import replace_config
from safe_tube_env.shield.plan import fresh_start


@pytest.fixture(scope="module")
def curve_perception() -> Perception:
    """A perception of the curve scenario (its road: 40 m straight, then a 90 m left bend)."""
    env = gym.make("SafeTube-v0", scenario="curve", noise="paper")
    _, info = env.reset(seed=0)
    env.close()
    p: Perception = info["perception"]
    return p


def _sampled_d_ddot(
    perception: Perception, s0: float, d0: float, psi: float, v: float, kappa: float
) -> float:
    """Lateral acceleration of a constant-curvature motion, by sampling its Frenet offset.

    The car starts at the road's point ``(s0, d0)`` with heading ``theta_road(s0) + psi`` and
    drives at ``v`` m/s on a circle (or line) of curvature ``kappa``; its positions at
    ``-h, 0, h`` are projected on the reference line and ``d''(0)`` is the central difference.
    Independent of the Frenet derivative formulas of ``cartesian_to_frenet``.
    """
    ref = perception.road.reference
    x_r, y_r, th_r, _ = (float(q) for q in ref.evaluate(s0))
    p0 = np.array([x_r - d0 * math.sin(th_r), y_r + d0 * math.cos(th_r)])
    th0 = th_r + psi
    h = 0.02

    def at(t: float) -> np.ndarray:
        ell = v * t
        if abs(kappa) < 1e-12:
            return p0 + ell * np.array([math.cos(th0), math.sin(th0)])
        return p0 + np.array(
            [
                (math.sin(th0 + kappa * ell) - math.sin(th0)) / kappa,
                (math.cos(th0) - math.cos(th0 + kappa * ell)) / kappa,
            ]
        )

    d = [float(ref.to_frenet(at(t)[None, :])[1][0]) for t in (-h, 0.0, h)]
    return (d[0] - 2.0 * d[1] + d[2]) / (h * h)


@pytest.mark.parametrize("psi", [0.0, -0.07, 0.05])
def test_fresh_start_lateral_acceleration_matches_the_sampled_motion(
    curve_perception: Perception, psi: float
) -> None:
    """The fresh start's ``d_ddot`` is that of a car following the road at its offset.

    In the bend (``kappa_r = 1/90``) at 20 m/s and 0.73 m from the reference (the state of the
    traced seed-883046 re-plan, heading error -0.07 rad among others): the start is compared with
    the sampled motion along the offset line's curvature, and is near 0 (exactly 0 without a
    heading error); the straight start (``on_road`` off) matches the sampled straight motion and
    is the closed form ``-v^2 kappa_r cos(psi)^2 / (1 - kappa_r d)`` toward the outside.
    """
    ref = curve_perception.road.reference
    s0, d0, v = 100.0, 0.73, 20.0
    x_r, y_r, th_r, k_r = (float(q) for q in ref.evaluate(s0))
    assert k_r == pytest.approx(1.0 / 90.0)
    x = np.array([x_r - d0 * math.sin(th_r), y_r + d0 * math.cos(th_r), v, th_r + psi])

    on = fresh_start(curve_perception, x, 0.0, on_road=True)
    off = fresh_start(curve_perception, x, 0.0, on_road=False)
    k_offset = k_r / (1.0 - k_r * d0)
    truth_on = _sampled_d_ddot(curve_perception, s0, d0, psi, v, k_offset)
    truth_off = _sampled_d_ddot(curve_perception, s0, d0, psi, v, 0.0)
    assert float(on.d_ddot) == pytest.approx(truth_on, abs=0.02)
    assert float(off.d_ddot) == pytest.approx(truth_off, abs=0.02)
    assert abs(float(on.d_ddot)) < 0.03
    closed = -(v**2) * k_r * math.cos(psi) ** 2 / (1.0 - k_r * d0)
    assert float(off.d_ddot) == pytest.approx(closed, rel=0.02)
    assert float(off.d_ddot) < -4.0
    # the pose and the rates are the same either way
    for name in ("s", "d", "s_dot", "d_dot"):
        assert float(getattr(on, name)) == pytest.approx(float(getattr(off, name)), abs=1e-9)


def test_fresh_start_on_a_straight_is_unchanged(curve_perception: Perception) -> None:
    """On the straight (``kappa_r = 0``) the on-road start is the straight one."""
    ref = curve_perception.road.reference
    x_r, y_r, th_r, k_r = (float(q) for q in ref.evaluate(20.0))
    assert k_r == 0.0
    x = np.array([x_r, y_r + 0.5, 12.0, th_r - 0.03])
    on = fresh_start(curve_perception, x, 1.0, on_road=True)
    off = fresh_start(curve_perception, x, 1.0, on_road=False)
    for name in ("s", "d", "s_dot", "s_ddot", "d_dot", "d_ddot"):
        assert float(getattr(on, name)) == pytest.approx(float(getattr(off, name)), abs=1e-12)


def _paper_tube(seed: int) -> dict[str, Any]:
    return run_episode(
        {
            "scenario": "curve",
            "noise": "paper",
            "controller": "paper-tube",
            "seed": seed,
            "max_steps": 0,
        }
    )


@pytest.mark.parametrize("seed", [883037, 883046])
def test_paper_tube_stays_on_the_curve(seed: int) -> None:
    """The issue's seeds: the tube MPC alone stays on the road for the whole scenario."""
    rec = _paper_tube(seed)
    assert not rec["offroad"]
    assert not rec["collision"]
    assert rec["steps"] == 400  # the curve's 20 s, not terminated


def test_straight_fresh_start_leaves_the_curve(monkeypatch: pytest.MonkeyPatch) -> None:
    """Control: with the straight fresh start, paper-tube leaves the road on seed 883046.

    ``run_episode`` builds the paper-tube controller from
    :data:`safe_tube_env.shield.PAPER_PIPELINE`; it is replaced by the same configuration with
    ``fresh_start_on_road=False``, all else equal.
    """
    straight = replace_config(safe_tube_env.shield.PAPER_PIPELINE, fresh_start_on_road=False)
    monkeypatch.setattr(safe_tube_env.shield, "PAPER_PIPELINE", straight)
    rec = _paper_tube(883046)
    assert rec["offroad"]
    assert rec["steps"] < 400
