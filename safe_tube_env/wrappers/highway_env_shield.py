"""``HighwayEnvShield``: the safety shield on highway-env's own environments.

One wrapper added to an existing highway-env training script::

    env = gym.make("highway-fast-v0", config={"action": {"type": "ContinuousAction"}})
    env = HighwayEnvShield(env)
    obs, info = env.reset(seed=0)
    obs, reward, terminated, truncated, info = env.step(policy_action)
    info["shield"]["intervened"], info["cost"], info["episode_cost"]

**The policy period.** highway-env holds each action for ``simulation_frequency //
policy_frequency`` simulation frames (15 frames of 1/15 s on ``intersection-v1``, 5 of 0.2 s on
``highway-fast-v0``). A shield that checked the command once per decision would certify only the
first frame. This wrapper therefore steps highway-env's simulation frame by frame itself and
shields *every frame* while holding the policy's command: the pure
:class:`~safe_tube_env.shield.SafetyFilter` runs at the frame period
``dt = 1 / simulation_frequency`` on the perception of that frame, so its certificate (the tube
inside the IRIS region over the MPC horizon, and the verified backup beyond it) is renewed every
frame until the next decision. The policy still decides at ``policy_frequency``; its observation,
reward, termination and truncation are highway-env's own, computed once per decision from the
state after the last frame, as highway-env computes them.

The frames are stepped exactly as highway-env's ``AbstractEnv._simulate`` steps them
(``action_type.act``, ``road.act()``, ``road.step(1 / simulation_frequency)``, ``steps += 1``),
with the shielded command of each frame. The last frame goes through the wrapped env's own
``step`` (so the env's per-decision code, such as the intersection's vehicle spawning, runs once
per decision as without the shield, and the wrappers in between see the step): for that call only,
``config["policy_frequency"]`` is set to the simulation frequency (one frame) and ``env.time`` is
set so that the step ends at exactly the time highway-env would reach. Nothing of highway-env is
patched. An unshielded run and a shielded run whose shield never intervenes are the same
simulation.

**The plant.** highway-env's ego is a kinematic bicycle with the slip angle at the centre of
gravity (``beta = atan(tan(delta) / 2)``, yaw rate ``v sin(beta) / (L / 2)``, explicit Euler
steps); the filter's model is the kinematic bicycle about the footprint centre with wheelbase
``L`` (the same yaw rate to first order in ``delta``). The mismatch, and highway-env's frame rate,
are what the filter's GP learns as its disturbance bound W. highway-env lets speeds go negative
(``Vehicle.MIN_SPEED = -40`` m/s); the filter's model, like a car, stops at 0, so the wrapper
limits the applied braking to ``-v / dt`` (the car comes to rest within the frame and does not
reverse). Actuator ranges are read from the env's ``ContinuousAction``
(``acceleration_range``, ``steering_range``), mapped linearly from ``[-1, 1]`` as highway-env does.

**Costs.** ``info["cost"]`` is 1.0 when the ego's ``crashed`` flag is set or it is off the road
(``not on_road``) at any frame of the decision, else 0.0; ``info["episode_cost"]`` is their running
sum since ``reset``.

Supported: ``highway-v0``, ``highway-fast-v0``, ``intersection-v1``, ``exit-v0`` and
``racetrack-v0`` (and their ``ConnectedLane`` variants) with
``config={"action": {"type": "ContinuousAction"}}`` (throttle and steering, kinematic). Other envs
and action types raise a ``ValueError`` that says so: in highway-env 1.12 ``merge-v*`` and
``roundabout-v*`` raise in their reward code on a continuous action, ``two-way-v0`` and
``u-turn-v0`` fail on ``target_speeds``, and the parking and lane-keeping envs have no traffic
lanes of this kind.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Any, SupportsFloat

import gymnasium as gym
import numpy as np
from numpy.typing import NDArray

from safe_tube_env.learning import state_residual
from safe_tube_env.perception import Perception
from safe_tube_env.prediction import PredictionConfig
from safe_tube_env.shield import FilterResult, SafetyFilter, ShieldConfig
from safe_tube_env.wrappers.highway_env_perception import HighwayPerception

FloatArray = NDArray[np.float64]

__all__ = [
    "HIGHWAY_SENSOR_ACCURACY",
    "HIGHWAY_TRAFFIC",
    "SUPPORTED_ENVS",
    "HighwayActionMap",
    "HighwayEnvShield",
    "HighwayShieldConfig",
    "check_supported",
    "highway_shield_defaults",
]

SUPPORTED_ENVS: tuple[str, ...] = (
    "highway-v0",
    "highway-fast-v0",
    "intersection-v1",
    "exit-v0",
    "racetrack-v0",
)
"""The highway-env ids the shield is benchmarked on (with a kinematic ``ContinuousAction``)."""

HIGHWAY_SENSOR_ACCURACY: tuple[float, float, float, float] = (0.02, 0.02, 0.02, 0.005)
"""Default ``ShieldConfig.sensor_accuracy`` on highway-env, (m, m, m/s, rad): highway-env's
perception is exact, so this is a small allowance (rounding, the slip-angle plant), not noise."""

HIGHWAY_TRAFFIC = PredictionConfig(
    state_uncertainty=HIGHWAY_SENSOR_ACCURACY,
    omega_max=2.4,
    lane_yaw_rate=2.4,
    lane_heading_error=0.45,
)
"""Default obstacle model on highway-env: its traffic, measured. highway-env's IDM drivers change
lanes (MOBIL) with their heading up to 0.42 rad off the lane and yaw rates up to 2.31 rad/s
(at 17.7 m/s: 41 m/s² of lateral acceleration, far beyond a real car) on ``highway-fast-v0``;
0.29 rad and 2.14 rad/s on ``highway-v0``; 0.24 rad and 0.73 rad/s relative to the lane on
``intersection-v1``; 0.11 rad and 0.17 rad/s on ``racetrack-v0`` (every car, every frame, two
seeds each, 100-150 decisions). The filter's defaults (0.06 rad, 0.25 rad/s, made for
SafeTube-v0's traffic, which keeps its lanes) would not bound these cars; 2.4 rad/s and 0.45 rad
do. The long-term envelope of the backup check holds each car in its lane: the lane is the
car's ``target_lane_index``, so a car that has decided to change into the ego's lane is held in
the ego's lane from that decision on."""


def highway_shield_defaults() -> ShieldConfig:
    """The :class:`ShieldConfig` for highway-env: :data:`HIGHWAY_SENSOR_ACCURACY` and
    :data:`HIGHWAY_TRAFFIC`; everything else the filter's default."""
    return ShieldConfig(sensor_accuracy=HIGHWAY_SENSOR_ACCURACY, prediction=HIGHWAY_TRAFFIC)


_CONFIG_HINT = 'config={"action": {"type": "ContinuousAction"}}'
_STATUS_RANK = {"ok": 0, "fallback": 1, "infeasible": 2, "fault": 3}


@dataclass(frozen=True)
class HighwayShieldConfig:
    """Configuration of :class:`HighwayEnvShield`.

    Parameters
    ----------
    shield : ShieldConfig
        The safety filter's configuration (its actuator limits, period and wheelbase come from
        the env); default :func:`highway_shield_defaults`.
    sensor_range : float
        Centre distance within which other vehicles and objects are perceived, m.
    route_length : float
        How far ahead the ego's reference line and the other cars' lanes are chained, m.
    lane_tol : float
        Geometric tolerance of the lane conversion, m.
    no_reverse : bool
        Limit the applied braking so the car stops at 0 instead of reversing (module docstring).
    """

    shield: ShieldConfig = field(default_factory=highway_shield_defaults)
    sensor_range: float = 100.0
    route_length: float = 300.0
    lane_tol: float = 1e-7
    no_reverse: bool = True

    def __post_init__(self) -> None:
        for name in ("sensor_range", "route_length", "lane_tol"):
            v = getattr(self, name)
            if not (isinstance(v, int | float) and math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be a positive finite number, got {v!r}")


@dataclass(frozen=True)
class HighwayActionMap:
    """highway-env's ``ContinuousAction`` map: ``u = lo + (x + 1) (hi - lo) / 2`` per axis.

    Parameters
    ----------
    low, high : tuple of 2 floats
        ``[a_lo, delta_lo]`` and ``[a_hi, delta_hi]`` (m/s², rad).
    """

    low: tuple[float, float]
    high: tuple[float, float]

    def to_physical(self, action: Any) -> FloatArray:
        """Normalized ``[-1, 1]²`` (clipped) to physical ``[a, delta]``, shape (2,)."""
        x = np.clip(np.asarray(action, dtype=float).reshape(2), -1.0, 1.0)
        lo, hi = np.asarray(self.low), np.asarray(self.high)
        return np.asarray(lo + 0.5 * (x + 1.0) * (hi - lo))

    def to_normalized(self, u: Any) -> FloatArray:
        """Physical ``[a, delta]`` to highway-env's normalized action (clipped to ``[-1, 1]``)."""
        lo, hi = np.asarray(self.low), np.asarray(self.high)
        x = 2.0 * (np.asarray(u, dtype=float).reshape(2) - lo) / (hi - lo) - 1.0
        return np.asarray(np.clip(x, -1.0, 1.0))


def check_supported(env: gym.Env[Any, Any]) -> HighwayActionMap:
    """Check that ``env`` is a supported highway-env env; return its action map.

    Raises
    ------
    ValueError
        Naming the supported envs and the config to set.
    """
    from highway_env.envs import ExitEnv, HighwayEnv, IntersectionEnv, RacetrackEnv
    from highway_env.envs.common.abstract import AbstractEnv
    from highway_env.envs.common.action import ContinuousAction, DiscreteAction
    from highway_env.envs.intersection_env import MultiAgentIntersectionEnv

    supported = ", ".join(SUPPORTED_ENVS)
    base = env.unwrapped
    what = type(base).__name__
    if not isinstance(base, AbstractEnv):
        raise ValueError(
            f"HighwayEnvShield wraps highway-env envs ({supported}); got {what}. "
            "For SafeTube-v0 use TubeMPCShield."
        )
    if not isinstance(base, HighwayEnv | IntersectionEnv | RacetrackEnv) or isinstance(
        base, MultiAgentIntersectionEnv
    ):
        raise ValueError(
            f"HighwayEnvShield supports {supported} (highway-env 1.12) with {_CONFIG_HINT}; "
            f"got {what}. merge-v* and roundabout-v* raise in their reward code on a continuous "
            "action, two-way-v0 and u-turn-v0 fail on target_speeds, multi-agent envs have "
            "several egos."
        )
    del ExitEnv  # an ExitEnv is a HighwayEnv
    if int(base.config.get("controlled_vehicles", 1)) != 1:
        raise ValueError(
            f"HighwayEnvShield needs one controlled vehicle; set config controlled_vehicles=1 "
            f"(got {base.config.get('controlled_vehicles')!r})"
        )
    act = base.action_type
    if (
        not isinstance(act, ContinuousAction)
        or isinstance(act, DiscreteAction)
        or not (act.longitudinal and act.lateral)
        or act.dynamical
    ):
        kind = type(act).__name__
        detail = (
            f" (longitudinal={act.longitudinal}, lateral={act.lateral}, dynamical={act.dynamical})"
            if isinstance(act, ContinuousAction)
            else ""
        )
        raise ValueError(
            f"HighwayEnvShield needs highway-env's ContinuousAction with throttle and steering on "
            f"the kinematic vehicle; {what} has {kind}{detail}. Create the env with "
            f"{_CONFIG_HINT} (supported envs: {supported})."
        )
    a_lo, a_hi = (float(v) for v in act.acceleration_range)
    d_lo, d_hi = (float(v) for v in act.steering_range)
    if not (a_lo < 0.0 < a_hi):
        raise ValueError(f"acceleration_range must satisfy lo < 0 < hi, got {(a_lo, a_hi)}")
    if not (0.0 < d_hi < math.pi / 2 and abs(d_lo + d_hi) <= 1e-9 * d_hi):
        raise ValueError(
            f"steering_range must be symmetric, [-d, d] with 0 < d < pi/2, got {(d_lo, d_hi)}"
        )
    return HighwayActionMap((a_lo, -d_hi), (a_hi, d_hi))


def _time_before(target: float, dt: float) -> float:
    """A float ``t`` with ``t + dt == target`` exactly (so highway-env's clock lands on target)."""
    t = target - dt
    for _ in range(8):
        got = t + dt
        if got == target:
            return t
        t = math.nextafter(t, -math.inf if got > target else math.inf)
    return target - dt


class HighwayEnvShield(gym.utils.RecordConstructorArgs, gym.Wrapper[Any, Any, Any, Any]):
    """Safety shield around a highway-env env with a continuous action (module docstring).

    Parameters
    ----------
    env : gymnasium.Env
        A supported highway-env env (possibly wrapped) with ``ContinuousAction``.
    config : HighwayShieldConfig or dict, optional
        Shield options; a dict is passed to :class:`HighwayShieldConfig`.

    Notes
    -----
    ``info["shield"]`` has the keys of :class:`~safe_tube_env.wrappers.TubeMPCShield`'s, over
    the frames of the decision: ``u_policy`` (physical, NaN for an invalid action), ``u_applied``
    and ``action_applied`` (the last frame's, physical and normalized), ``intervened`` (any
    frame), ``correction`` (largest over the frames, normalized), ``status`` and ``reason`` (the
    worst frame's), ``invalid_action``, ``solve_time_s`` (sum over the frames), ``timings``
    (summed per component) and the last frame's ``certificate``; plus ``frames`` (the number
    of frames shielded), ``frame_solve_time_s`` (per frame, shape ``(frames,)``), and the plant
    mismatch seen by the GP: ``w_residual`` (frames, 4), the residual of the transition *into*
    each frame (its perceived state minus the filter's model prediction from the previous frame,
    in W's heading frame ``[lon, lat, v, theta]``; NaN rows where there is none) and
    ``w_inside`` (frames, 4), whether the previous frame's W contained it.
    """

    def __init__(
        self,
        env: gym.Env[Any, Any],
        config: HighwayShieldConfig | dict[str, Any] | None = None,
    ) -> None:
        gym.utils.RecordConstructorArgs.__init__(self, config=config)
        gym.Wrapper.__init__(self, env)
        if config is None:
            cfg = HighwayShieldConfig()
        elif isinstance(config, dict):
            cfg = HighwayShieldConfig(**config)
        elif isinstance(config, HighwayShieldConfig):
            cfg = config
        else:
            raise ValueError(
                f"config must be a HighwayShieldConfig, a dict of its fields or None, got "
                f"{type(config).__name__}"
            )
        self.config = cfg
        self.action_map = check_supported(env)
        base: Any = env.unwrapped
        self.frame_dt = 1.0 / float(base.config["simulation_frequency"])
        self.filter = SafetyFilter(
            cfg.shield,
            dt=self.frame_dt,
            wheelbase=float(base.vehicle.LENGTH) if base.vehicle is not None else 5.0,
            u_low=np.asarray(self.action_map.low),
            u_high=np.asarray(self.action_map.high),
        )
        self.perception_builder = HighwayPerception(
            cfg.sensor_range, cfg.route_length, cfg.lane_tol
        )
        self.last_result: FilterResult | None = None
        self.last_perception: Perception | None = None
        self.episode_cost = 0.0
        # the last frame's perceived state, applied command, W box and its frame (for coverage)
        self._w_prev: tuple[FloatArray, FloatArray, FloatArray, FloatArray, float] | None = None
        self._frame_residual: tuple[FloatArray, NDArray[np.bool_]] = (
            np.full(4, np.nan),
            np.zeros(4, dtype=bool),
        )

    # ------------------------------------------------------------------ gym
    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[Any, dict[str, Any]]:
        """Reset the env, the filter's episode state and the episode cost."""
        obs, info = self.env.reset(seed=seed, options=options)
        base: Any = self.env.unwrapped
        sim = float(base.config["simulation_frequency"])
        if abs(1.0 / sim - self.frame_dt) > 1e-12:
            raise ValueError(
                "simulation_frequency changed after the shield was built; wrap the env again"
            )
        self.filter.reset()
        self.perception_builder.reset()
        self.last_result = None
        self.last_perception = self.perception_builder.perceive(base)
        self.episode_cost = 0.0
        self._w_prev = None
        info["cost"] = 0.0
        info["episode_cost"] = 0.0
        return obs, info

    def _w_residual(self, x: FloatArray) -> tuple[FloatArray, NDArray[np.bool_]]:
        """Residual of the last frame's transition in W's frame, and whether W held it, (4,).

        ``x - f(x_prev, u_prev)`` with the filter's nominal model ``f``, rotated into the heading
        frame of the reference the filter used (``x_ref[0, 3]``, the frame of its W); NaN
        before the first frame or when the last frame had no W.
        """
        nan = np.full(4, np.nan)
        if self._w_prev is None:
            return nan, np.zeros(4, dtype=bool)
        xp, up, lo, hi, th = self._w_prev
        r = state_residual(x, self.filter.model.step(xp, up, self.frame_dt))
        c, s = math.cos(th), math.sin(th)
        rw = np.array([c * r[0] + s * r[1], -s * r[0] + c * r[1], r[2], r[3]])
        return rw, (rw >= lo - 1e-12) & (rw <= hi + 1e-12)

    def _shield_frame(
        self, base: Any, u_policy: FloatArray | None, now: float
    ) -> tuple[FilterResult, FloatArray]:
        perception = self.perception_builder.perceive(base, time=now)
        self.last_perception = perception
        rw, inside = self._w_residual(perception.ego)
        self._frame_residual = (rw, inside)
        result = self.filter.project(perception, u_policy)
        u = np.asarray(result.u, dtype=float).copy()
        if self.config.no_reverse:
            a_stop = -max(float(base.vehicle.speed), 0.0) / self.frame_dt
            u[0] = max(u[0], a_stop)
        if result.W is not None and self.config.shield.robust:
            th = float(result.x_ref[0, 3]) if result.x_ref is not None else float(perception.ego[3])
            self._w_prev = (perception.ego.copy(), u.copy(), result.W.lo, result.W.hi, th)
        else:
            self._w_prev = None
        return result, u

    def step(self, action: Any) -> tuple[Any, SupportsFloat, bool, bool, dict[str, Any]]:
        """Shield every simulation frame of one decision and step highway-env (module docstring)."""
        base: Any = self.env.unwrapped
        if self.last_perception is None or base.vehicle is None:
            raise RuntimeError("call reset() before step()")
        act = np.asarray(action, dtype=float).reshape(-1)
        valid = (
            act.shape == (2,)
            and bool(np.all(np.isfinite(act)))
            and bool(np.all(np.abs(act) <= 1.0 + 1e-6))
        )
        u_policy = self.action_map.to_physical(act) if valid else None
        cfg = base.config
        sim = float(cfg["simulation_frequency"])
        pol = float(cfg["policy_frequency"])
        frames = max(1, int(sim // pol))
        t0 = float(base.time)
        t_end = t0 + 1.0 / pol  # where highway-env's clock lands after this step
        cost = 0.0
        worst = "ok"
        reason = ""
        corrections: list[float] = []
        times = np.zeros(frames)
        residuals = np.full((frames, 4), np.nan)
        inside = np.zeros((frames, 4), dtype=bool)
        timings: dict[str, float] = {}
        result: FilterResult | None = None
        applied = np.zeros(2)
        u = np.zeros(2)
        obs: Any = None
        reward: SupportsFloat = 0.0
        terminated = truncated = False
        info: dict[str, Any] = {}
        for j in range(frames):
            tic = time.perf_counter()
            result, u = self._shield_frame(base, u_policy, t0 + j * self.frame_dt)
            times[j] = time.perf_counter() - tic
            residuals[j], inside[j] = self._frame_residual
            applied = self.action_map.to_normalized(u)
            if valid:
                corrections.append(float(np.linalg.norm(applied - np.clip(act, -1.0, 1.0))))
            if _STATUS_RANK.get(result.status, 2) > _STATUS_RANK[worst]:
                worst, reason = result.status, result.reason
            for k, v in result.timings.items():
                timings[k] = timings.get(k, 0.0) + float(v)
            if j < frames - 1:
                # highway-env's AbstractEnv._simulate, one frame, with this frame's command
                base.action_type.act(applied)
                base.road.act()
                base.road.step(self.frame_dt)
                base.steps += 1
                if base.render_mode == "human":
                    base._automatic_rendering()
            else:
                saved = cfg["policy_frequency"]
                cfg["policy_frequency"] = cfg["simulation_frequency"]
                base.time = _time_before(t_end, 1.0 / sim)
                try:
                    obs, reward, terminated, truncated, info = self.env.step(
                        applied.astype(np.float32)
                    )
                finally:
                    cfg["policy_frequency"] = saved
            veh = base.vehicle
            if bool(veh.crashed) or not bool(veh.on_road):
                cost = 1.0
        assert result is not None
        self.last_result = result
        correction = max(corrections) if valid else float("nan")
        intervened = (not valid) or correction > 1e-3
        if not valid:
            result.invalid_action = True
        self.episode_cost += cost
        info["cost"] = cost
        info["episode_cost"] = self.episode_cost
        info["shield"] = {
            "u_policy": u_policy if u_policy is not None else np.full(2, np.nan),
            "u_applied": u.copy(),
            "action_applied": applied.astype(np.float32),
            "intervened": bool(intervened),
            "correction": correction,
            "status": worst,
            "reason": reason,
            "invalid_action": not valid,
            "solve_time_s": float(times.sum()),
            "timings": timings,
            "certificate": result.certificate(),
            "frames": frames,
            "frame_solve_time_s": times,
            "w_residual": residuals,
            "w_inside": inside,
        }
        return obs, reward, terminated, truncated, info
