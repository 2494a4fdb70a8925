"""The planner's following distance against a braking simulation (planning.following)."""

from __future__ import annotations

import numpy as np
import pytest

from safe_tube_env.perception import PerceivedObstacle
from safe_tube_env.planning import FrenetPlanner, FrenetState, ReferenceLine, Road, Segment
from safe_tube_env.planning.following import QUINTIC_CURVATURE_PEAK, Leaders, too_close
from safe_tube_env.prediction import predict

STRAIGHT = ReferenceLine([Segment(600.0)])
ONE_LANE = Road(STRAIGHT, lane_offsets=(0.0,), lane_width=4.0, speed_limit=30.0)


def _leaders(s: float, v_lo: float, d: float = 0.0, **kw: float) -> Leaders:
    base: dict[str, float] = dict(
        ego_brake=4.0, leader_brake=6.0, reaction=0.05, position_accuracy=0.3, kappa_max=0.2
    )
    base.update(kw)
    return Leaders(
        s=np.array([s]),
        d=np.array([d]),
        v_lo=np.array([v_lo]),
        half_length=np.array([2.5]),
        half_width=np.array([1.0]),
        **base,
    )


def _pair_collides(
    gap: float, v: float, v_l: float, a_e: float, b: float, t_r: float, dt: float = 1e-3
) -> bool:
    """Fine time-stepping of the pair: the ego keeps ``v`` for ``t_r`` then brakes at ``a_e``,
    the leader brakes at ``b`` from the start; ``gap`` is bumper to bumper (m)."""
    t = np.arange(0.0, t_r + v / a_e + v_l / b + 1.0, dt)
    tb = np.clip(t - t_r, 0.0, v / a_e)
    x_e = v * np.minimum(t, t_r) + v * tb - 0.5 * a_e * tb * tb
    tl = np.minimum(t, v_l / b)
    x_l = gap + v_l * tl - 0.5 * b * tl * tl
    return bool(np.any(x_l - x_e < 0.0))


def test_too_close_agrees_with_a_braking_simulation() -> None:
    """Each sample is flagged iff the pair braking from it (ego after one step) collides."""
    rng = np.random.default_rng(7)
    t = 0.1 * np.arange(11)
    hits = misses = 0
    for _ in range(300):
        v_l = float(rng.uniform(0.0, 15.0))
        v0 = float(rng.uniform(0.0, 20.0))
        a = float(rng.uniform(-2.0, 2.0))
        lead_s = float(rng.uniform(6.0, 60.0))
        s_dot = np.maximum(v0 + a * t, 0.0)
        s = np.concatenate(([0.0], np.cumsum(0.5 * (s_dot[1:] + s_dot[:-1]) * 0.1)))
        lead = _leaders(lead_s, v_l)
        flags = []
        for j in range(t.size):
            gap = lead_s + v_l * t[j] - s[j] - 5.0 - 0.3
            flags.append(_pair_collides(gap, float(s_dot[j]), v_l, 4.0, 6.0, 0.05))
        start_bad = flags[0]
        got = too_close(
            t,
            s[None, None, :],
            s_dot[None, None, :],
            np.zeros((1, 1, t.size)),
            np.zeros(1),
            lead,
            2.5,
            1.0,
        )[0, 0, 0]
        if start_bad:
            continue  # judged against its own start (test below)
        assert got == any(flags), (v0, a, v_l, lead_s)
        hits += got
        misses += not got
    assert hits > 20 and misses > 20  # both outcomes are exercised


def test_a_car_already_too_close_may_drop_back_but_not_close_in() -> None:
    t = 0.1 * np.arange(11)
    lead = _leaders(8.0, 6.0)
    # 8 m centre to centre at 8 m/s behind a 6 m/s car: too close from the start; braking
    # drops back, keeping the speed closes in (after the first second as well)
    for a, expect in ((-3.0, False), (0.0, True)):
        s_dot = 8.0 + a * t
        s = 8.0 * t + 0.5 * a * t * t
        got = too_close(
            t, s[None, None], s_dot[None, None], np.zeros((1, 1, 11)), np.zeros(1), lead, 2.5, 1.0
        )
        assert bool(got[0, 0, 0]) is expect


def test_no_constraint_beside_and_the_escape_toward_the_target_lane() -> None:
    t = 0.1 * np.arange(11)
    s_dot = np.full(11, 12.0)
    s = 12.0 * t
    lead = _leaders(14.0, 6.0)
    close_lat = np.zeros((1, 3, 11))
    close_lat[0, 1] = 4.0  # in the next lane all along
    close_lat[0, 2] = 2.0  # half across, heading for the next lane
    d_target = np.array([0.0, 4.0, 4.0])
    got = too_close(t, s[None, None], s_dot[None, None], close_lat, d_target, lead, 2.5, 1.0)
    assert got[0, 0, 0] and not got[0, 1, 0]
    # 12 m/s brakes over 18 m: a quintic of 0.2 1/m may move 0.2 * 18² / 5.77 > 2 m sideways
    assert not got[0, 2, 0]
    stiff = _leaders(14.0, 6.0, kappa_max=1e-3)
    slow = too_close(t, s[None, None], s_dot[None, None], close_lat, d_target, stiff, 2.5, 1.0)
    assert slow[0, 2, 0]


def test_quintic_curvature_peak_by_finite_differences() -> None:
    u = np.linspace(0.0, 1.0, 200001)
    q = 10 * u**3 - 15 * u**4 + 6 * u**5
    second = np.gradient(np.gradient(q, u), u)
    assert float(np.max(np.abs(second[100:-100]))) == pytest.approx(QUINTIC_CURVATURE_PEAK, 1e-4)


def test_leaders_reject_bad_parameters() -> None:
    with pytest.raises(ValueError, match="ego_brake"):
        _leaders(10.0, 5.0, ego_brake=0.0)
    with pytest.raises(ValueError, match="shape"):
        Leaders(
            s=np.zeros(2),
            d=np.zeros(1),
            v_lo=np.zeros(2),
            half_length=np.zeros(2),
            half_width=np.zeros(2),
            ego_brake=4.0,
            leader_brake=6.0,
            reaction=0.05,
            position_accuracy=0.3,
            kappa_max=0.2,
        )


def test_planner_keeps_the_distance_a_braking_backup_needs() -> None:
    """12 m behind a 6 m/s car at 8 m/s in one lane: the unchecked plan closes in, the checked
    one does not."""
    planner = FrenetPlanner()
    ego = FrenetState(s=0.0, s_dot=8.0)
    lead = PerceivedObstacle(np.array([12.0, 0.0, 6.0, 0.0]), 5.0, 2.0, STRAIGHT)
    occ = predict([lead], planner.config.horizon, planner.config.dt)
    free = planner.plan(ego, occ, ONE_LANE, reference_speed=20.0, ego_length=6.0, ego_width=4.0)
    leaders = _leaders(12.0, 6.0 - 0.2, ego_brake=3.9)
    kept = planner.plan(
        ego, occ, ONE_LANE, reference_speed=20.0, ego_length=6.0, ego_width=4.0,
        following=leaders,
    )  # fmt: skip
    assert free.feasible and kept.feasible

    def closes_in(plan: object) -> bool:
        for j in range(plan.t.size):  # type: ignore[attr-defined]
            gap = 12.0 + 5.8 * plan.t[j] - plan.s[j] - 5.5 - 0.3  # type: ignore[attr-defined]
            if _pair_collides(gap, float(plan.s_dot[j]), 5.8, 3.9, 6.0, 0.05):  # type: ignore[attr-defined]
                return True
        return False

    assert closes_in(free)
    assert not closes_in(kept)
    assert kept.candidates is not None and kept.candidates.counts()["following"] > 0
