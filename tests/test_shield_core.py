"""The shield core package: its imports, its configuration and its decision ladder."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from dataclasses import fields
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from safe_tube_env.control.mpc import MPCConfig
from safe_tube_env.perception import PerceivedObstacle, Perception
from safe_tube_env.road.reference_line import ReferenceLine, Road, Segment
from safe_tube_env.shield import (
    LADDER,
    RULE_NAMES,
    MPCOptions,
    SafetyFilter,
    ShieldConfig,
    replace_config,
)
from safe_tube_env.shield.rules import RULES

HEAVY = ("gymnasium", "highway_env", "torch", "stable_baselines3")


def test_importing_the_shield_core_loads_no_gym_rl_or_highway_package() -> None:
    """In a fresh interpreter, ``import safe_tube_env.shield`` (and building and resetting a
    filter) leaves none of gymnasium, highway-env, torch, stable-baselines3 in ``sys.modules``;
    importing gymnasium afterwards still registers the package's envs."""
    code = (
        "import json, sys\n"
        "import safe_tube_env.shield as s\n"
        "f = s.SafetyFilter(s.ShieldConfig(), 0.05, 2.5, [-6.0, -0.5], [3.0, 0.5])\n"
        "f.reset()\n"
        f"loaded = [m for m in {HEAVY!r} if m in sys.modules]\n"
        "import gymnasium\n"
        "from gymnasium.envs.registration import registry\n"
        "print(json.dumps({'loaded': loaded, 'registered': 'SafeTube-v0' in registry}))\n"
    )
    root = Path(__file__).resolve().parents[1]
    env = {**os.environ, "PYTHONPATH": str(root)}
    out = subprocess.run(
        [sys.executable, "-c", code],
        capture_output=True,
        text=True,
        check=True,
        timeout=300,
        cwd=root,
        env=env,
    )
    report = json.loads(out.stdout.strip().splitlines()[-1])
    assert report == {"loaded": [], "registered": True}


def test_the_defaults_are_the_settings_that_run() -> None:
    """The MPC, planner and prediction configurations the filter runs with are the ones the
    configuration resolves to, and the default MPC options are the shield's settings."""
    cfg = ShieldConfig()
    filt = SafetyFilter(cfg, 0.05, 2.5, np.array([-6.0, -0.5]), np.array([3.0, 0.5]))
    mpc = filt.mpc_config
    assert mpc == cfg.mpc_config(0.05, 2.5, [-6.0, -0.5], [3.0, 0.5])
    assert (mpc.W_frame, mpc.w_quantum_ratio, mpc.speed_quantum) == ("heading", 1.25, 1.0)
    assert (mpc.v_floor, mpc.nominal_heading_error, mpc.lookahead_time) == (8.0, 0.05, 0.5)
    assert (mpc.a_min, mpc.a_max, mpc.delta_max, mpc.dt, mpc.wheelbase) == (
        -6.0,
        3.0,
        0.5,
        0.05,
        2.5,
    )
    assert mpc.perception_error == (0.2, 0.2) and mpc.perception_heading_error == 0.1
    assert (filt.planner_config.a_min, filt.planner_config.a_max) == (-5.4, 2.7)
    pred = filt.prediction_config
    assert pred.state_uncertainty == cfg.sensor_accuracy
    assert (pred.lane_yaw_rate, pred.lane_heading_error) == (0.25, 0.06)
    full = MPCConfig(horizon=7)
    assert ShieldConfig(mpc=full).mpc_config(0.05, 2.5, [-6.0, -0.5], [3.0, 0.5]) is full


def test_invalid_choices_are_refused_with_the_valid_ones_named() -> None:
    with pytest.raises(ValueError, match=r"ladder must name each of \('accept'"):
        ShieldConfig(ladder=("accept", "brake_in_lane"))
    with pytest.raises(ValueError, match="'brake_in_lane' last"):
        ShieldConfig(ladder=tuple(reversed(LADDER)))
    with pytest.raises(ValueError, match=r"W_frame must be one of \('heading', 'global'\)"):
        MPCOptions(W_frame="body")
    with pytest.raises(ValueError, match="accelerating_backups must be one of"):
        ShieldConfig(accelerating_backups="sometimes")
    with pytest.raises(ValueError, match="unknown ShieldConfig fields"):
        replace_config(ShieldConfig(), plan_resque=False)
    with pytest.raises(ValueError, match=r"planner_accel_fraction must be in \(0, 1\]"):
        ShieldConfig(planner_accel_fraction=1.5)
    assert {f.name for f in fields(ShieldConfig)} >= {"ladder", "mpc", "planner_accel_fraction"}


def test_every_rule_is_on_the_default_ladder_in_order() -> None:
    assert tuple(RULES) == RULE_NAMES == LADDER
    assert LADDER[-1] == "brake_in_lane"


def _leader(t: float, gap: float) -> Perception:
    """Ego at 10 m/s on a straight road, a leader ``gap`` m ahead at 10 m/s, time ``t`` s."""
    road = Road(ReferenceLine([Segment(400.0)]), lane_offsets=(0.0, 4.0), shoulder=1.0)
    lead = PerceivedObstacle(
        np.array([50.0 + gap + 10.0 * t, 0.0, 10.0, 0.0]), 5.0, 2.0, road.reference
    )
    ego = np.array([50.0 + 10.0 * t, 0.0, 10.0, 0.0])
    return Perception(ego, (lead,), road, t, reference_speed=15.0)


@pytest.mark.parametrize(
    ("ladder", "rule", "reason"),
    [
        (LADDER, "track_backup", "tracking the backup"),
        (
            ("accept", "plan_rescue", "track_backup", "continue_maneuver", "brake_in_lane"),
            "plan_rescue",
            "candidate refused; tracking the plan",
        ),
    ],
)
def test_the_ladder_order_decides_and_only_the_winner_is_committed(
    ladder: tuple[str, ...], rule: str, reason: str
) -> None:
    """A leader 22 m ahead: a coasting step is accepted and its backup committed; full throttle
    next is refused, and both the committed backup and the plan rescue would verify. The first
    of them on the ladder decides; the committed backup is that decision's, and the certificate's
    solution is the one whose input is applied."""
    filt = SafetyFilter(
        ShieldConfig(ladder=ladder), 0.05, 2.5, np.array([-6.0, -0.5]), np.array([3.0, 0.5])
    )
    first = filt.project(_leader(0.0, 22.0), np.array([0.0, 0.0]))
    assert (first.status, first.rule) == ("ok", "accept")
    committed = filt.state.backup
    res = filt.project(_leader(0.05, 22.0), np.array([3.0, 0.0]))
    assert (res.status, res.rule) == ("fallback", rule) and reason in res.reason
    assert res.mpc is not None and np.array_equal(res.mpc.u, res.u)
    backup = filt.state.backup
    assert backup.trajectory is res.backup and backup.trajectory is not None
    assert backup.trajectory.t0 == pytest.approx(0.1)
    if rule == "track_backup":  # the same maneuver, one step on
        assert (backup.brake_time, backup.lateral) == (committed.brake_time, committed.lateral)
    else:  # the rescue's own backup, from its nominal next state
        assert res.mpc.xbar is not None
        np.testing.assert_allclose(backup.trajectory.states[0, :2], res.mpc.xbar[1, :2])


def test_the_certificate_describes_the_applied_braking() -> None:
    """On a last-resort step the certificate's plan is the applied input's motion.

    Uniform random actions on the overtake make the shield brake at the limit now and then
    (rule ``brake_in_lane``). Independent truth: the env's own bicycle model (its wheelbase and
    step), rolled out from the certificate's first state under the applied input.
    """
    import gymnasium as gym

    import safe_tube_env  # noqa: F401  (registers the envs)
    from safe_tube_env.dynamics import KinematicBicycle
    from safe_tube_env.wrappers import TubeMPCShield

    env = TubeMPCShield(gym.make("SafeTube-v0", scenario="overtake", noise="paper"))
    env.reset(seed=7002)
    rng = np.random.default_rng(7102)
    base: Any = env.unwrapped
    model = KinematicBicycle(float(base.config.wheelbase))
    checked = 0
    for _ in range(200):
        _, _, term, trunc, info = env.step(rng.uniform(-1.0, 1.0, size=2))
        sh = info["shield"]
        assert env.last_result is not None
        if env.last_result.rule == "brake_in_lane":
            cert = sh["certificate"]
            assert cert.xbar is not None and cert.ubar is not None
            np.testing.assert_array_equal(cert.ubar, np.tile(sh["u_applied"], (len(cert.ubar), 1)))
            for k in range(len(cert.ubar)):
                step = model.step(cert.xbar[k], sh["u_applied"], float(base.dt))
                np.testing.assert_allclose(cert.xbar[k + 1], step, atol=1e-12)
            checked += 1
        if term or trunc:
            break
    env.close()
    assert checked >= 3, f"only {checked} last-resort steps"
