"""``SafeTube-v0``: a noisy kinematic-bicycle ego car among highway-env traffic.

One step (dt = 0.05 s, DESIGN §2): the command goes through the *true* plant (a bicycle whose
wheelbase and actuator gains differ from the controllers' nominal model, plus a bounded control
disturbance), the other cars move (highway-env IDM drivers or constant-speed cars), and the car's
perception is formed: the true states of the ego and of every car in sensor range plus bounded
noise. ``info["perception"]`` is all a controller or the safety shield may read; the true state
appears only in evaluation fields (``true_state``, ``collision``, ``min_gap``, ``cost``; and
``episode_cost``, the running sum of ``cost`` since ``reset``, for safe-RL loggers).

Observation (float32, clipped to ``[-10, 10]``), built from the perception only:

===== =====================================================================================
index feature
===== =====================================================================================
0     perceived speed ``v / 20`` (m/s scaled)
1     reference speed ``v_ref / 20``
2     heading error ``wrap(theta - theta_ref(s))`` (rad), reference at the car's Frenet ``s``
3     lateral offset from the reference (ego lane centre) ``d / lane_width``
4     offset from the nearest lane centre ``(d - d_lane) / lane_width``
5     room to the left road edge ``(d_max - d) / lane_width``
6     room to the right road edge ``(d - d_min) / lane_width``
7     reference curvature at ``s`` times 20 m
8     reference curvature at ``s + 20 m`` times 20 m
9+7i  car ``i`` present (1) or padding (0), nearest first, ``i < n_obstacles_obs``
10+7i relative position, forward, in the ego frame ``/ 50 m``
11+7i relative position, left, in the ego frame ``/ 50 m``
12+7i relative velocity, forward, in the ego frame ``/ 20 m/s``
13+7i relative velocity, left, in the ego frame ``/ 20 m/s``
14+7i ``cos`` of the relative heading
15+7i ``sin`` of the relative heading
===== =====================================================================================

Reward per step: ``w_progress * (1 - |v_s - v_ref| / v_ref)`` (progress along the reference at the
reference speed, ``v_s = v cos(heading error)``), minus ``w_lane * ((d - d_lane)/(w/2))²`` (lane
keeping), minus ``w_comfort * |action|²`` (comfort); a collision ends the episode with
``-collision_penalty`` and leaving the road with ``-offroad_penalty``. The time limit and the end of
the road truncate.
"""

from __future__ import annotations

import functools
import math
import os
from typing import Any, SupportsFloat

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from numpy.typing import NDArray

from safe_tube_env.dynamics import KinematicBicycle
from safe_tube_env.envs.commonroad_scenario import CommonRoadEpisode, load_commonroad
from safe_tube_env.envs.commonroad_traffic import GoalStatus, ReplayTraffic, collision_at_fault
from safe_tube_env.envs.config import (
    FILE_SCENARIOS,
    SCENARIOS,
    ActionScale,
    EnvConfig,
    NoiseConfig,
    resolve_noise,
)
from safe_tube_env.envs.kernels import car_features, ego_contacts, reference_arrays
from safe_tube_env.envs.rendering import Overlay, Renderer
from safe_tube_env.envs.scenarios import ScenarioSpec, build_scenario
from safe_tube_env.envs.traffic import Traffic
from safe_tube_env.geometry.shapes import rectangle_corners
from safe_tube_env.perception import PerceivedObstacle, Perception

FloatArray = NDArray[np.float64]

__all__ = ["SafeTubeEnv", "oracle_residual_bound"]

_OBS_EGO = 9
_OBS_CAR = 7


def _wrap(angle: FloatArray | float) -> FloatArray:
    return np.asarray((np.asarray(angle) + np.pi) % (2.0 * np.pi) - np.pi)


def oracle_models(
    noise: NoiseConfig, config: EnvConfig
) -> tuple[KinematicBicycle, KinematicBicycle, FloatArray, FloatArray]:
    """EVALUATION ONLY: nominal model, true plant, perception bound (4,) and its per-step change
    (4,) (``perception_rate * bound``; ``2 bound`` for white noise)."""
    model = KinematicBicycle(config.wheelbase)
    plant = KinematicBicycle(noise.wheelbase if noise.wheelbase is not None else config.wheelbase)
    bound = np.asarray(noise.perception, dtype=float)
    rate = noise.perception_rate
    change = 2.0 * bound if rate is None else rate * bound
    return model, plant, bound, change


def oracle_grid(
    noise: NoiseConfig, config: EnvConfig, n_accel: int, n_steer: int, n_heading: int
) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
    """EVALUATION ONLY: the grid the oracle residual bounds are maximized over.

    Commands ``(a, delta)`` over the actuator box (``n_accel`` accelerations plus 0, ``n_steer``
    steering angles), the control disturbance over ``{-1, 0, 1}²`` times its bound, the speed
    error over 5 values and the heading error over ``n_heading`` values of its interval.

    Returns
    -------
    n_v, n_theta : ndarray, shape (m,)
        Perception errors of speed (m/s) and heading (rad).
    u_nom, u_true : ndarray, shape (m, 2)
        The command the model sees and the one the plant applies (gains and disturbance).
    """
    act = config.action
    bound = np.asarray(noise.perception, dtype=float)
    a = np.unique(np.concatenate((np.linspace(act.a_min, act.a_max, n_accel), [0.0])))
    de = np.linspace(-act.delta_max, act.delta_max, n_steer)
    w1 = np.array([-1.0, 0.0, 1.0])
    nv = np.linspace(-bound[2], bound[2], 5)
    nth = np.linspace(-bound[3], bound[3], n_heading)
    A, DE, WA, WD, NV, NTH = (
        g.reshape(-1) for g in np.meshgrid(a, de, w1, w1, nv, nth, indexing="ij")
    )
    u_nom = np.stack((A, DE), axis=-1)
    u_true = np.stack(
        (
            noise.accel_gain * A + WA * noise.control[0],
            noise.steer_gain * DE + WD * noise.control[1],
        ),
        axis=-1,
    )
    return NV, NTH, u_nom, u_true


@functools.lru_cache(maxsize=16)
def oracle_residual_bound(noise: NoiseConfig, config: EnvConfig, v_max: float) -> FloatArray:
    """Halfwidths (4,) bounding the perceived one-step residual ``x̃⁺ - f(x̃, u)`` (evaluation only).

    Write the true state ``x = (p, v, theta)``, the perception error ``n = (n_p, n_v, n_theta)``
    (``x̃ = x + n``), the plant input ``u' = (g_a a + w_a, g_delta delta + w_delta)`` and the
    body-frame displacement ``g(v, u)`` of the bicycle over one step at heading 0. The bicycle is
    equivariant under rotations (``R(theta)``), so, exactly:

    * ``r_p = R(theta) D + (n_p⁺ - n_p)`` with ``D = g_plant(v, u') - R(n_theta) g(v + n_v, u)``
      (the perceived position error cancels); every component of ``R(theta) D`` is at most
      ``|D|`` and reaches it at some heading;
    * ``r_v = [v⁺ - max(v + n_v + a dt, 0) + n_v] + (n_v⁺ - n_v)``;
    * ``r_theta = [kappa' l'(v) - kappa l(v + n_v) + 0] + (n_theta⁺ - n_theta)``.

    The change of the error is bounded by ``perception_rate * bound`` (the reflected walk of
    :meth:`SafeTubeEnv._perception_error`; ``2 bound`` if white). The bracketed terms are
    maximized over a grid of true speed ``v in [0, v_max]`` (refined near standstill, where the
    stop and the negative-perceived-speed branches meet), command ``(a, delta)`` over the actuator
    box, disturbance ``w`` over ``{-1, 0, 1}²`` times its bound, ``n_v`` over five values and
    ``n_theta`` over the ends of its interval (``|D|`` is largest at an end: for a fixed ``n_v``
    it grows with the angle between the two displacements). The grid maxima are inflated by 2 %
    (the functions are smooth or piecewise smooth and the grid is fine; ``tests/test_env.py``
    checks the bound against random points of the whole box and against env rollouts).

    Parameters
    ----------
    noise : NoiseConfig
        The true world.
    config : EnvConfig
        ``dt``, the nominal wheelbase and the actuator box.
    v_max : float
        Largest true ego speed covered, m/s.

    Returns
    -------
    ndarray, shape (4,)
        Halfwidths ``[p_x, p_y, v, theta]`` (m, m, m/s, rad). Cached; do not modify.
    """
    dt = config.dt
    model, plant, bound, change = oracle_models(noise, config)
    v_grid = np.unique(
        np.concatenate(
            (np.linspace(0.0, v_max, 61), np.linspace(0.0, 2.0 * bound[2] + 8.0 * dt, 21))
        )
    )
    v_grid = v_grid[v_grid <= v_max]
    NV, NTH, u_nom, u_true = oracle_grid(noise, config, n_accel=19, n_steer=21, n_heading=2)
    zeros = np.zeros_like(NV)
    worst = np.zeros(3)
    for v in v_grid:
        x_true = np.stack((zeros, zeros, np.full_like(NV, v), zeros), axis=-1)
        x_perc = np.stack((zeros, zeros, v + NV, NTH), axis=-1)
        xp = plant.step(x_true, u_true, dt)
        f = model.step(x_perc, u_nom, dt)
        pos = np.hypot(xp[:, 0] - f[:, 0], xp[:, 1] - f[:, 1])
        vel = np.abs(xp[:, 2] - f[:, 2] + NV)
        head = np.abs(xp[:, 3] - f[:, 3] + NTH)
        worst = np.maximum(worst, (pos.max(), vel.max(), head.max()))
    out = 1.02 * np.array([worst[0], worst[0], worst[1], worst[2]]) + change + 1e-12
    out.setflags(write=False)
    return out


class SafeTubeEnv(gym.Env[NDArray[np.float32], NDArray[np.float32]]):
    """Gymnasium environment of the paper's scenarios with a noisy bicycle ego car.

    Parameters
    ----------
    scenario : {"overtake", "intersection", "curve", "random", "commonroad"}
        Which scenario family to draw episodes from; ``"commonroad"`` replays the CommonRoad
        file ``scenario_file`` (see :mod:`safe_tube_env.envs.commonroad_scenario`).
    noise : str or NoiseConfig
        ``"none"``, ``"paper"``, ``"strong"``, ``"extreme"`` or a custom :class:`NoiseConfig`.
    render_mode : {"rgb_array", "human"} or None
    config : EnvConfig, optional
        Limits, reward weights and the controllers' nominal wheelbase.
    scenario_file : str or path-like, optional
        The CommonRoad XML file of ``scenario="commonroad"`` (required there, refused
        elsewhere). Its ``info`` adds ``goal_reached``, ``goal_reached_in_interval``,
        ``at_fault`` (on a collision), ``end_of_recording``, ``benchmark_id`` and ``tags``; off
        road means a footprint corner outside the route's lanelets.
    """

    metadata = {"render_modes": ["rgb_array", "human"], "render_fps": 20}  # noqa: RUF012 (gym API)
    _traffic_backend = "auto"  # see safe_tube_env.envs.traffic (tests compare the backends)

    def __init__(
        self,
        scenario: str = "overtake",
        noise: str | NoiseConfig = "paper",
        render_mode: str | None = None,
        config: EnvConfig | None = None,
        scenario_file: str | os.PathLike[str] | None = None,
    ) -> None:
        if scenario not in SCENARIOS + FILE_SCENARIOS:
            raise ValueError(
                f"unknown scenario {scenario!r}; valid scenarios: {[*SCENARIOS, *FILE_SCENARIOS]}"
            )
        if (scenario in FILE_SCENARIOS) != (scenario_file is not None):
            raise ValueError(
                f"scenario_file is required for scenario in {list(FILE_SCENARIOS)} and refused "
                f"for the others; got scenario={scenario!r}, scenario_file={scenario_file!r}"
            )
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(
                f"unknown render_mode {render_mode!r}; valid: {self.metadata['render_modes']}"
            )
        self.scenario = scenario
        self._noise = resolve_noise(noise)
        self.config = config if config is not None else EnvConfig()
        self.render_mode = render_mode
        self.model = KinematicBicycle(self.config.wheelbase)
        self.commonroad: CommonRoadEpisode | None = (
            None if scenario_file is None else load_commonroad(scenario_file, self.config.v_max)
        )
        self._goal: GoalStatus | None = None
        self._plant = KinematicBicycle(
            self._noise.wheelbase if self._noise.wheelbase is not None else self.config.wheelbase
        )
        n_obs = _OBS_EGO + _OBS_CAR * self.config.n_obstacles_obs
        self.observation_space = spaces.Box(-10.0, 10.0, (n_obs,), np.float32)
        self.action_space = spaces.Box(-1.0, 1.0, (2,), np.float32)
        self.overlay = Overlay()
        self._renderer: Renderer | None = None
        self._spec: ScenarioSpec | None = None
        self._traffic: Traffic | ReplayTraffic | None = None
        self._x = np.zeros(4)
        self._t = 0.0
        self._steps = 0
        self._perception: Perception | None = None
        self._last_action = np.zeros(2)
        self._sd = (0.0, 0.0)
        self._errors = np.zeros((0, 4))
        self._frenet = (0.0,) * 7
        self._sizes = np.zeros((0, 2))
        self._targets = np.zeros(0, dtype=np.intp)
        self._seen_states = np.zeros((0, 4))
        self._ref_arrays: tuple[FloatArray, FloatArray, FloatArray, FloatArray] | None = None
        self._road_band = (0.0, 0.0)
        self._episode_cost = 0.0

    # ------------------------------------------------------------------ public
    @property
    def action_scale(self) -> ActionScale:
        """The normalized-action map shared by wrappers and agents."""
        return self.config.action

    @property
    def dt(self) -> float:
        """Control period, s."""
        return self.config.dt

    @property
    def spec_scenario(self) -> ScenarioSpec:
        """The current episode's scenario description (roads, cars, reference speed)."""
        if self._spec is None:
            raise RuntimeError("call reset() first")
        return self._spec

    @property
    def reference_speed(self) -> float:
        """The episode's reference speed, m/s."""
        return self.spec_scenario.reference_speed

    @property
    def perception(self) -> Perception:
        """The latest perception (the same object as ``info["perception"]`` of the last step)."""
        if self._perception is None:
            raise RuntimeError("call reset() first")
        return self._perception

    @property
    def true_traffic(self) -> Traffic | ReplayTraffic | None:
        """EVALUATION ONLY: the simulator's traffic, with the true road-user states.

        The object the env steps (not a copy), ``None`` before the first reset. No shield or
        agent may read it: it is for benchmarks and tests that measure against the truth.
        """
        return self._traffic

    @property
    def true_state(self) -> FloatArray:
        """EVALUATION ONLY: the ego's true state ``[p_x, p_y, v, theta]`` (m, m, m/s, rad).

        The array the env steps (not a copy; do not write to it). Shields and agents see the
        perceived state (:attr:`perception`) only.
        """
        return self._x

    def oracle_noise(self) -> NoiseConfig:
        """EVALUATION ONLY: the true noise bounds and plant mismatch (controllers must not read)."""
        return self._noise

    def oracle_disturbance_bound(self, v_max: float | None = None) -> FloatArray:
        """EVALUATION ONLY: halfwidths (4,) bounding the one-step residual of perceived states.

        The residual a controller sees is ``r = x̃⁺ - f(x̃, u)`` with ``f`` the nominal model,
        ``x̃ = x + n`` the perceived state and ``u`` the applied command. See
        :func:`oracle_residual_bound` for the derivation; the bound holds for true speeds in
        ``[0, v_max]`` (default ``config.v_max``) and any admissible command.

        Parameters
        ----------
        v_max : float, optional
            Largest true ego speed covered, m/s.

        Returns
        -------
        ndarray, shape (4,)
            Halfwidths ``[p_x, p_y, v, theta]`` (m, m, m/s, rad): ``|r_i| <= bound_i``.
        """
        vm = self.config.v_max if v_max is None else float(v_max)
        if not np.isfinite(vm) or vm <= 0.0:
            raise ValueError(f"v_max must be a positive finite speed, got {v_max!r}")
        return oracle_residual_bound(self._noise, self.config, vm).copy()

    # --------------------------------------------------------------- gym API
    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[NDArray[np.float32], dict[str, Any]]:
        """Start an episode; ``seed`` fixes the scenario draw, the traffic and all noise."""
        super().reset(seed=seed)
        if self.commonroad is not None:
            self._spec = self.commonroad.spec
            self._traffic = ReplayTraffic(self.commonroad, self.config.dt)
            self._goal = GoalStatus(self.commonroad)
        else:
            self._spec = build_scenario(self.scenario, self.np_random)
            self._traffic = Traffic(self._spec, self.np_random, backend=self._traffic_backend)
        self._x = np.asarray(self._spec.ego_start, dtype=float)
        self._traffic.set_ego(self._x)
        self._t = 0.0
        self._steps = 0
        self._last_action = np.zeros(2)
        self._errors = np.zeros((0, 4))
        self._sizes = self._traffic.sizes()
        self._targets = np.array(
            [i for i, c in enumerate(self._spec.cars) if c.is_target], dtype=np.intp
        )
        road = self._spec.ego_road
        self._ref_arrays = reference_arrays(road.reference)
        self._road_band = (float(road.d_min), float(road.d_max))
        self.overlay.clear()
        self._episode_cost = 0.0
        n_draw = 4 * (len(self._spec.cars) + 1)
        self._perception = self._perceive(self.np_random.uniform(-1.0, 1.0, n_draw))
        collision, min_gap, _ = self._contacts()
        info = self._info(collision, False, min_gap, {})
        if self.commonroad is not None:
            info.update(self._commonroad_info())
        return self._observation(self._perception), info

    def step(
        self, action: NDArray[np.float32]
    ) -> tuple[NDArray[np.float32], SupportsFloat, bool, bool, dict[str, Any]]:
        """Apply a normalized action in ``[-1, 1]²`` for ``dt`` seconds."""
        if self._spec is None or self._traffic is None:
            raise RuntimeError("call reset() before step()")
        act = np.asarray(action, dtype=float).reshape(-1)
        if act.shape != (2,):
            raise ValueError(f"action must have shape (2,), got {np.shape(action)}")
        alpha, beta = float(act[0]), float(act[1])
        if not (math.isfinite(alpha) and math.isfinite(beta)):
            raise ValueError(f"action must be finite, got {act.tolist()}")
        alpha = min(max(alpha, -1.0), 1.0)
        beta = min(max(beta, -1.0), 1.0)
        act = np.array((alpha, beta))
        # ActionScale.to_physical, in scalars
        sc = self.config.action
        a_cmd = alpha * sc.a_max if alpha >= 0.0 else -alpha * sc.a_min
        d_cmd = beta * sc.delta_max
        nz = self._noise
        # one draw per step: the control disturbance, then the perception error increments
        draws = self.np_random.uniform(-1.0, 1.0, 2 + 4 * (len(self._spec.cars) + 1))
        u_true = np.array(
            (
                nz.accel_gain * a_cmd + draws[0] * nz.control[0],
                nz.steer_gain * d_cmd + draws[1] * nz.control[1],
            )
        )
        dt = self.config.dt
        x_prev = self._x
        x = self._plant.step(self._x, u_true, dt)
        x[3] = (x[3] + math.pi) % (2.0 * math.pi) - math.pi
        self._x = x
        self._traffic.set_ego(x)
        every = round(self.config.traffic_decision_period / dt)
        self._traffic.step(dt, decide=self._steps % every == 0)
        self._t += dt
        self._steps += 1

        self._perception = self._perceive(draws[2:])
        collision, min_gap, offroad = self._contacts()
        extra: dict[str, Any] = {}
        if self.commonroad is not None:
            offroad, extra = self._commonroad_step(x_prev, collision)
        rewards = self._reward(act, collision, offroad)
        reward = float(sum(rewards.values()))
        terminated = bool(collision or offroad or extra.get("goal_reached_in_interval", False))
        s_ego = self._sd[0]
        end_of_road = bool(s_ego > self._spec.ego_road.reference.length - 30.0)
        max_time = self.config.max_time or self._spec.max_time
        truncated = bool(not terminated and (self._t >= max_time - 1e-9 or end_of_road))
        self._last_action = act
        info = self._info(collision, offroad, min_gap, rewards)
        info["end_of_road"] = end_of_road
        info.update(extra)
        return self._observation(self._perception), reward, terminated, truncated, info

    def render(self) -> NDArray[np.uint8] | None:
        """Draw the scene (``rgb_array`` returns a (H, W, 3) uint8 frame)."""
        if self.render_mode is None:
            gym.logger.warn("render() called without a render_mode; pass render_mode='rgb_array'")
            return None
        if self._traffic is None or self._perception is None:
            raise RuntimeError("call reset() before render()")
        if self._renderer is None:
            self._renderer = Renderer(self.render_mode)
        L, W = self.config.ego_length, self.config.ego_width
        cars = [
            rectangle_corners(s[:2], s[3], sz[0], sz[1])
            for s, sz in zip(self._traffic.states(), self._traffic.sizes(), strict=True)
        ]
        pe = self._perception.ego
        return self._renderer.draw(
            self._traffic.road,
            self._x[:2] + 12.0 * np.array([np.cos(self._x[3]), np.sin(self._x[3])]),
            cars,
            rectangle_corners(self._x[:2], self._x[3], L, W),
            rectangle_corners(pe[:2], pe[3], L, W),
            self.overlay,
        )

    def close(self) -> None:
        """Release the renderer."""
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None

    # --------------------------------------------------------------- internals
    def _commonroad_info(self) -> dict[str, Any]:
        assert self.commonroad is not None
        sc = self.commonroad.scenario
        return {
            "benchmark_id": sc.benchmark_id,
            "tags": sc.tags,
            "goal_reached": False,
            "goal_reached_in_interval": False,
            "end_of_recording": False,
        }

    def _commonroad_step(self, x_prev: FloatArray, collision: bool) -> tuple[bool, dict[str, Any]]:
        """Off-road (true lanelet area), goal, fault and end of recording of a CommonRoad step."""
        assert self.commonroad is not None and self._goal is not None
        assert isinstance(self._traffic, ReplayTraffic)
        ep = self.commonroad
        fp = rectangle_corners(
            self._x[:2], self._x[3], self.config.ego_length, self.config.ego_width
        )
        offroad = not bool(ep.road.is_on_road(fp[None])[0])
        k = self._traffic.time_step
        reached, in_interval = self._goal.update(self._x, k)
        extra = self._commonroad_info()
        extra["goal_reached"] = reached
        extra["goal_reached_in_interval"] = in_interval
        extra["end_of_recording"] = bool(k >= ep.end_step - 1e-9)
        if collision:
            extra["at_fault"] = collision_at_fault(
                ep,
                self._x,
                x_prev,
                self.config.dt,
                self.config.ego_length,
                self.config.ego_width,
                self._traffic.states(),
                self._traffic.sizes(),
            )
        return offroad, extra

    def _contacts(self) -> tuple[bool, float, bool]:
        """Exact footprint overlap and gap with every car, and the off-road test (true state).

        Also stores the Frenet coordinates of the true and the perceived ego (``self._frenet``:
        ``s, d, theta_ref`` true and ``d, theta_ref, kappa(s), kappa(s + 20)`` perceived), used by
        the reward, the termination and the observation. One compiled call
        (:func:`safe_tube_env.envs.kernels.ego_contacts`).
        """
        assert self._traffic is not None and self._perception is not None
        assert self._ref_arrays is not None
        pose0, kappa, length, s0 = self._ref_arrays
        out = ego_contacts(
            self._x,
            self._perception.ego,
            float(self.config.ego_length),
            float(self.config.ego_width),
            self._traffic.states(),
            self._sizes,
            pose0,
            kappa,
            length,
            s0,
            self._road_band[0],
            self._road_band[1],
        )
        f = out.tolist()
        self._sd = (f[3], f[4])
        self._frenet = (f[3], f[4], f[5], f[6], f[7], f[8], f[9])
        return f[0] > 0.0, f[1], f[2] > 0.0

    def _perception_errors(self, draws: FloatArray) -> FloatArray:
        """Next perception errors of the ego (row 0) and every car (rows 1..), shape (n + 1, 4).

        A bounded random walk per object: increments uniform in ``rate * bound``, reflected at
        the bound; the first error of an episode is uniform in the bound (and every error is,
        when ``perception_rate`` is None: white noise). ``draws`` are the uniform numbers in
        ``[-1, 1]`` of this step, shape (4 (n + 1),).
        """
        bound = np.asarray(self._noise.perception, dtype=float)
        rate = self._noise.perception_rate
        u = draws.reshape(-1, 4)
        prev = self._errors
        if rate is None or prev.shape != u.shape:
            err = u * bound
        else:
            err = prev + rate * bound * u
            err = np.where(err > bound, 2.0 * bound - err, err)
            err = np.where(err < -bound, -2.0 * bound - err, err)
            err = np.clip(err, -bound, bound)
        self._errors = err
        return err

    def _perceive(self, draws: FloatArray) -> Perception:
        assert self._traffic is not None and self._spec is not None
        err = self._perception_errors(draws)  # advanced for every car, in range or not
        ego = self._x + err[0]
        states = self._traffic.states()
        perceived = states + err[1:]
        if len(states):
            dist = np.hypot(states[:, 0] - self._x[0], states[:, 1] - self._x[1])
            seen = np.flatnonzero(dist <= self.config.sensor_range)
        else:
            seen = np.zeros(0, dtype=np.intp)
        sizes = self._sizes.tolist()
        obstacles = tuple(
            PerceivedObstacle(
                state=perceived[i],
                length=sizes[i][0],
                width=sizes[i][1],
                lane=self._traffic.lane_of(i),
            )
            for i in seen.tolist()
        )
        self._seen_states = perceived[seen]
        return Perception(
            ego=ego,
            obstacles=obstacles,
            road=self._spec.ego_road,
            time=self._t,
            ego_length=self.config.ego_length,
            ego_width=self.config.ego_width,
            reference_speed=self._spec.reference_speed,
            sensor_range=float(self.config.sensor_range),
        )

    def _observation(self, p: Perception) -> NDArray[np.float32]:
        road = p.road
        v, th = float(p.ego[2]), float(p.ego[3])
        _, _, _, d, th_ref, k_ref, k_ahead = self._frenet
        d_lane = min(road.lane_offsets, key=lambda o: abs(o - d))
        w = road.lane_width
        v_ref = self.spec_scenario.reference_speed
        d_min, d_max = self._road_band
        k = self.config.n_obstacles_obs
        obs = np.empty(_OBS_EGO + _OBS_CAR * k, dtype=np.float64)
        obs[:_OBS_EGO] = (
            v / 20.0,
            v_ref / 20.0,
            (th - th_ref + math.pi) % (2.0 * math.pi) - math.pi,
            d / w,
            (d - d_lane) / w,
            (d_max - d) / w,
            (d - d_min) / w,
            20.0 * k_ref,
            20.0 * k_ahead,
        )
        obs[_OBS_EGO:] = car_features(p.ego, self._seen_states, k).reshape(-1)
        return np.clip(obs, -10.0, 10.0).astype(np.float32)

    def _reward(self, act: FloatArray, collision: bool, offroad: bool) -> dict[str, float]:
        assert self._spec is not None
        cfg = self.config
        road = self._spec.ego_road
        _, d, th_ref = self._frenet[:3]
        v_s = self._x[2] * np.cos(self._x[3] - th_ref)
        v_ref = self._spec.reference_speed
        d_lane = min(road.lane_offsets, key=lambda o: abs(o - d))
        return {
            "progress": cfg.w_progress * float(1.0 - min(abs(v_s - v_ref) / v_ref, 2.0)),
            "lane": -cfg.w_lane * float(((d - d_lane) / (0.5 * road.lane_width)) ** 2),
            "comfort": -cfg.w_comfort * float(np.sum(act**2)),
            "collision": -cfg.collision_penalty if collision else 0.0,
            "offroad": -cfg.offroad_penalty if offroad else 0.0,
        }

    def _info(
        self, collision: bool, offroad: bool, min_gap: float, rewards: dict[str, float]
    ) -> dict[str, Any]:
        assert self._perception is not None and self._spec is not None
        target = self._target_distance()
        cost = 1.0 if (collision or offroad) else 0.0
        self._episode_cost += cost
        return {
            "perception": self._perception,
            "true_state": self._x.copy(),
            "collision": collision,
            "offroad": offroad,
            "min_gap": min_gap,
            "cost": cost,
            "episode_cost": self._episode_cost,
            "rewards": rewards,
            "time": self._t,
            "scenario": self._spec.name,
            "target_distance": target,
        }

    def _target_distance(self) -> float:
        """True centre distance to the scenario's target car, m (inf if none)."""
        assert self._traffic is not None
        if not len(self._targets):
            return float("inf")
        st = self._traffic.states()[self._targets]
        return float(np.min(np.hypot(st[:, 0] - self._x[0], st[:, 1] - self._x[1])))
