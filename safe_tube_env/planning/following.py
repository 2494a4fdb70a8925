"""Following distance: the plans whose states keep an in-lane braking backup behind each leader.

The planner checks its candidates against the prediction's occupancy: the sound sets for 0.5 s,
then each car's *nominal* particle (constant speed along its lane). A candidate may therefore
close in on a car ahead until the footprints almost touch. The safety filter, however, accepts a
step only when a braking backup from the next state is clear of the *braking* envelope of that
car (:mod:`safe_tube_env.backup_envelope`, RSS's rule that the car in front may brake at up to
``a_max,brake``). A plan that closes in beyond that distance is a plan the filter must refuse:
the car alternates between accepting it and braking, and neither completes the maneuver nor
keeps its distance (a lane change started 10 m behind a car of equal speed stalls half across
the lane marking).

This module gives the planner the same rule in closed form (Shalev-Shwartz et al. 2017, Def. 1,
the safe longitudinal distance). A candidate state at time ``t`` with arc length ``s`` and speed
``v`` is *too close* to a leader ``i`` (arc length ``s_i + v_lo,i t`` at its lower speed
``v_lo,i = max(v_i - e_v, 0)``) when the footprints overlap sideways where the backup comes to
rest (below) and

    ``s_i + v_lo,i t - s - (l/2 + l_i/2) - e_p  <  v t_r + v² / (2 a_e) - v_lo,i² / (2 b)``,

with ``a_e`` the deceleration the backups are verified with, ``b`` the leader's braking bound,
``t_r`` the time until the backup starts (one control step) and ``e_p`` the position accuracy.
Sideways the backup may still move toward the plan's target offset ``d_T``: over its stopping
distance ``L = v² / (2 a_e)`` a quintic in arc length with curvature at most ``kappa_max`` moves
at most ``kappa_max L² / (10 sqrt(3) / 3)`` (the peak of ``|d''|`` of ``10u³ - 15u⁴ + 6u⁵`` is
``10 sqrt(3) / 3`` over ``L²``). The overlap is tested at the offset reached that way.

A candidate is rejected when its shortfall ``need - gap`` is positive at any sample. A car that
is already too close (after a cut-in, say) may drop back or change lanes: its candidates are
rejected only where the shortfall exceeds the start's from :data:`GRACE` s on (a candidate's
longitudinal profile starts at the current acceleration and needs time to build up braking).

Pure numpy; imports no gymnasium.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]

__all__ = ["GRACE", "QUINTIC_CURVATURE_PEAK", "Leaders", "too_close"]

GRACE = 1.0
"""Time from which a plan that starts too close may not be closer than at its start, s."""

QUINTIC_CURVATURE_PEAK = 10.0 * np.sqrt(3.0) / 3.0
"""``max |d²/du² (10u³ - 15u⁴ + 6u⁵)|`` on ``[0, 1]`` (at ``u = 1/2 ± sqrt(3)/6``)."""


@dataclass(frozen=True)
class Leaders:
    """The cars the following distance applies to, in the ego road's Frenet frame.

    Parameters
    ----------
    s, d : ndarray, shape (k,)
        Arc length and lateral offset of each car's centre at the planning time, m.
    v_lo : ndarray, shape (k,)
        Lower bound of each car's speed along the road, m/s (perceived minus the accuracy).
    half_length, half_width : ndarray, shape (k,)
        Half footprints, m.
    ego_brake : float
        Deceleration the filter verifies its backups with, m/s² (> 0).
    leader_brake : float
        Braking bound of a car in front, m/s² (> 0).
    reaction : float
        Time until a backup starts braking, s (one control step).
    position_accuracy : float
        Position error bound, m, added to the gap.
    kappa_max : float
        Curvature bound of the backups' lateral move, 1/m.
    """

    s: FloatArray
    d: FloatArray
    v_lo: FloatArray
    half_length: FloatArray
    half_width: FloatArray
    ego_brake: float
    leader_brake: float
    reaction: float
    position_accuracy: float
    kappa_max: float

    def __post_init__(self) -> None:
        k = np.asarray(self.s).shape
        for name in ("d", "v_lo", "half_length", "half_width"):
            if np.asarray(getattr(self, name)).shape != k:
                raise ValueError(f"Leaders.{name} must have the shape of s {k}")
        for name in ("ego_brake", "leader_brake", "kappa_max"):
            val = float(getattr(self, name))
            if not np.isfinite(val) or val <= 0.0:
                raise ValueError(f"Leaders.{name} must be finite and > 0, got {val!r}")
        for name in ("reaction", "position_accuracy"):
            val = float(getattr(self, name))
            if not np.isfinite(val) or val < 0.0:
                raise ValueError(f"Leaders.{name} must be finite and >= 0, got {val!r}")

    @property
    def n(self) -> int:
        """Number of leaders."""
        return int(np.asarray(self.s).size)


def too_close(
    t: ArrayLike,
    s: ArrayLike,
    s_dot: ArrayLike,
    d: ArrayLike,
    d_target: ArrayLike,
    leaders: Leaders,
    half_length: float,
    half_width: float,
) -> BoolArray:
    """Which candidates close in on a leader beyond the following distance (module docstring).

    Parameters
    ----------
    t : ndarray, shape (N + 1,)
        Sample times from the planning time, s.
    s, s_dot : ndarray, shape (n_T, n_V, N + 1)
        Longitudinal profiles (arc length, m; speed, m/s).
    d : ndarray, shape (n_T, n_D, N + 1)
        Lateral profiles, m.
    d_target : ndarray, shape (n_D,)
        Each lateral profile's final offset ``d_T``, m.
    leaders : Leaders
    half_length, half_width : float
        Half of the footprint the planner checks, m.

    Returns
    -------
    ndarray of bool, shape (n_T, n_D, n_V)
        ``True`` where the candidate (lateral ``i_D``, longitudinal ``i_V``, duration ``i_T``)
        is too close at some sample, beyond its shortfall at the start.
    """
    t = np.asarray(t, dtype=np.float64)
    s = np.asarray(s, dtype=np.float64)
    s_dot = np.asarray(s_dot, dtype=np.float64)
    d = np.asarray(d, dtype=np.float64)
    d_target = np.asarray(d_target, dtype=np.float64)
    n_T, n_V, _ = s.shape
    n_D = d.shape[1]
    out = np.zeros((n_T, n_D, n_V), dtype=bool)
    if leaders.n == 0:
        return out
    v = np.maximum(s_dot, 0.0)
    stop = v * v / (2.0 * leaders.ego_brake)  # (n_T, n_V, N+1)
    need_ego = v * leaders.reaction + stop
    # the lateral move a backup can still make toward d_T: the largest over the candidate's
    # speeds at that sample is used for every longitudinal profile (a bound on the escape)
    reach = leaders.kappa_max * stop * stop / QUINTIC_CURVATURE_PEAK  # (n_T, n_V, N+1)
    step = d_target[None, :, None] - d  # (n_T, n_D, N+1)
    # offset at rest: d moved toward d_T by at most ``reach`` (n_T, n_D, n_V, N+1), the same for
    # every leader
    d_rest = d[:, :, None, :] + np.sign(step)[:, :, None, :] * np.minimum(
        np.abs(step)[:, :, None, :], reach[:, None, :, :]
    )
    for i in range(leaders.n):
        s_i = float(leaders.s[i]) + float(leaders.v_lo[i]) * t  # (N+1,)
        ahead = s_i[None, None, :] - s  # (n_T, n_V, N+1)
        gap = ahead - (half_length + float(leaders.half_length[i])) - leaders.position_accuracy
        need = need_ego - float(leaders.v_lo[i]) ** 2 / (2.0 * leaders.leader_brake)
        short = np.where(ahead > 0.0, need - gap, -np.inf)  # (n_T, n_V, N+1)
        start = float(short[0, 0, 0])  # every candidate starts at the same state
        if start > 0.0:
            # already too close: the plan may not end up closer, from ``grace`` s on (its
            # profile starts at the current acceleration and needs time to build up braking)
            worse = (short > start + 1e-9) & (t >= GRACE - 1e-9)[None, None, :]
        else:
            worse = short > 1e-9
        if not worse.any():
            continue
        side = half_width + float(leaders.half_width[i]) + leaders.position_accuracy
        overlap = np.abs(d_rest - float(leaders.d[i])) < side
        out |= np.any(overlap & worse[:, None, :, :], axis=3)
    return out
