"""EVALUATION ONLY: oracles that read the simulator's truth (the oracle W, the planner oracle).

Nothing here is available to a shield or a controller at run time: the benchmark uses these to
bound what the deployable stack could achieve (:data:`safe_tube_env.evaluation.CONTROLLERS`).
"""

from __future__ import annotations

from typing import Any

import numpy as np

__all__ = ["PlannerOracle", "oracle_heading_frame_table", "target_xy"]


def oracle_heading_frame_table(
    env: Any, v_max: float | None = None, v_step: float = 2.5, frame_tilt: float = 0.25
) -> tuple[tuple[float, ...], ...]:
    """EVALUATION ONLY: the true bound of the perceived residual, heading frame, speed-banded.

    Same decomposition as :func:`safe_tube_env.envs.safe_tube_env.oracle_residual_bound` (plant
    mismatch, perception-error sensitivity and the change of the error), but the position part
    ``R(theta) D`` is expressed in the frame of the MPC's reference heading, which lies within
    ``frame_tilt`` rad of the perceived heading ``theta + n_theta``: the longitudinal and
    lateral halfwidths are the maxima of ``|R(phi - n_theta) D|`` componentwise over
    ``phi in [-frame_tilt, frame_tilt]`` (the rotation of ``D`` by ``-n_theta`` is exact, the
    tilt is sampled on 9 angles and the maxima inflated by 2 %). Row ``j`` bounds the residual
    for true speeds in the band ``[v_hi_{j-1}, v_hi_j]`` (``v_hi_{-1} = 0``). The speed residual
    of transitions whose nominal prediction stops at ``v = 0`` (braking while standing) is left
    out: the filter does not learn from them either (a standing car's perceived speed is its
    perception error, not a disturbance of the motion).

    Returns
    -------
    tuple of rows ``(v_hi, h_lon, h_lat, h_v, h_theta)`` (m/s, m, m, m/s, rad per step)
    """
    from safe_tube_env.envs.safe_tube_env import oracle_grid, oracle_models

    base = env.unwrapped
    noise, config = base.oracle_noise(), base.config
    dt = config.dt
    model, plant, _, change = oracle_models(noise, config)
    vm = float(base.reference_speed + 3.0 if v_max is None else v_max)
    NV, NTH, u_nom, u_true = oracle_grid(noise, config, n_accel=13, n_steer=15, n_heading=5)
    zeros = np.zeros_like(NV)
    tilts = np.linspace(-frame_tilt, frame_tilt, 9)
    rows = []
    worst = np.zeros(4)
    v_edges = np.arange(v_step, vm + v_step, v_step)
    v_lo = 0.0
    for v_hi in v_edges:
        worst = np.zeros(4)
        for v in np.linspace(v_lo, v_hi, 9):
            x_true = np.stack((zeros, zeros, np.full_like(NV, v), zeros), axis=-1)
            x_perc = np.stack((zeros, zeros, v + NV, NTH), axis=-1)
            xp = plant.step(x_true, u_true, dt)
            f = model.step(x_perc, u_nom, dt)
            D = xp[:, :2] - f[:, :2]  # true-frame (heading 0) position residual
            for phi in tilts:
                ang = -(NTH + phi)  # into the frame of heading n_theta + phi
                c, s = np.cos(ang), np.sin(ang)
                lon = np.abs(c * D[:, 0] - s * D[:, 1])
                lat = np.abs(s * D[:, 0] + c * D[:, 1])
                worst[0] = max(worst[0], float(lon.max()))
                worst[1] = max(worst[1], float(lat.max()))
            # transitions whose nominal prediction is clamped at standstill (braking while
            # stopped) are not learned from and not bounded: see SafetyFilter (standstill)
            moving = (v + NV >= 0.5) & (f[:, 2] > 0.0)
            dv = np.abs(xp[moving, 2] - f[moving, 2] + NV[moving])
            worst[2] = max(worst[2], float(dv.max(initial=0.0)))
            worst[3] = max(worst[3], float(np.abs(xp[:, 3] - f[:, 3] + NTH).max()))
        h = 1.02 * worst + change + 1e-12
        rows.append((float(v_hi), *(float(q) for q in h)))
        v_lo = float(v_hi)
    return tuple(rows)


def target_xy(base: Any) -> np.ndarray | None:
    """EVALUATION ONLY: the true position of the scenario's target car (None if there is none)."""
    traffic = base.true_traffic  # evaluation reads the simulator's truth
    idx = [i for i, c in enumerate(traffic.cars) if c.spec.is_target]
    if not idx:
        return None
    return np.asarray(traffic.states()[idx[0], :2], dtype=float)


class PlannerOracle:
    """EVALUATION ONLY: the ``planner-oracle`` controller.

    See :data:`~safe_tube_env.evaluation.CONTROLLERS`.

    The full-stack filter with the nominal MPC, the backup check off and a zero sensor
    accuracy, fed a perception built from the simulator's true ego and traffic states (the cars
    within the sensor range, as the env perceives them). SB3-style ``predict`` like the agents.
    """

    robust = False

    def __init__(self, env: Any) -> None:
        from safe_tube_env.shield import SafetyFilter
        from safe_tube_env.wrappers import ShieldConfig

        base = env.unwrapped
        self.env = env
        self.action_scale = base.action_scale
        cfg = ShieldConfig(robust=False, backup_check=False, sensor_accuracy=(0.0,) * 4)
        self.filter = SafetyFilter(
            cfg,
            dt=float(base.dt),
            wheelbase=float(base.config.wheelbase),
            u_low=self.action_scale.low,
            u_high=self.action_scale.high,
        )
        self.last_result: Any = None

    def _true_perception(self) -> Any:
        from dataclasses import replace

        from safe_tube_env.perception import PerceivedObstacle

        base = self.env.unwrapped
        p = base.perception
        traffic = base.true_traffic
        x = np.asarray(base.true_state, dtype=float)
        states = traffic.states()
        sizes = traffic.sizes()
        seen = np.flatnonzero(
            np.hypot(states[:, 0] - x[0], states[:, 1] - x[1]) <= base.config.sensor_range
        )
        obstacles = tuple(
            PerceivedObstacle(
                state=states[i].copy(),
                length=float(sizes[i, 0]),
                width=float(sizes[i, 1]),
                lane=traffic.lane_of(int(i)),
            )
            for i in seen
        )
        return replace(p, ego=x.copy(), obstacles=obstacles)

    def predict(self, observation: Any, **_: Any) -> tuple[np.ndarray, None]:
        """The normalized action of the plan-tracking nominal MPC on the true state."""
        p = self._true_perception()
        if p.time <= 0.0:
            self.filter.reset()
        res = self.filter.project(p, None)
        self.last_result = res
        return self.action_scale.to_normalized(res.u).astype(np.float32), None
