"""``SafeTube-v0``: a noisy kinematic-bicycle ego car among highway-env traffic.

One step (dt = 0.05 s, DESIGN §2): the command goes through the *true* plant (a bicycle whose
wheelbase and actuator gains differ from the controllers' nominal model, plus a bounded control
disturbance), the other cars move (highway-env IDM drivers or constant-speed cars), and the car's
perception is formed: the true states of the ego and of every car in sensor range plus bounded
noise. ``info["perception"]`` is all a controller or the safety shield may read; the true state
appears only in evaluation fields (``true_state``, ``collision``, ``min_gap``, ``cost``).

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

from typing import Any, SupportsFloat

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from numpy.typing import NDArray

from safe_tube_env.dynamics import KinematicBicycle
from safe_tube_env.envs.config import (
    SCENARIOS,
    ActionScale,
    EnvConfig,
    NoiseConfig,
    resolve_noise,
)
from safe_tube_env.envs.rendering import Overlay, Renderer
from safe_tube_env.envs.scenarios import ScenarioSpec, build_scenario
from safe_tube_env.envs.traffic import Traffic
from safe_tube_env.geometry.shapes import polygon_distance_one_to_many, rectangle_corners
from safe_tube_env.perception import PerceivedObstacle, Perception

FloatArray = NDArray[np.float64]

__all__ = ["SafeTubeEnv"]

_OBS_EGO = 9
_OBS_CAR = 7


def _wrap(angle: FloatArray | float) -> FloatArray:
    return np.asarray((np.asarray(angle) + np.pi) % (2.0 * np.pi) - np.pi)


class SafeTubeEnv(gym.Env[NDArray[np.float32], NDArray[np.float32]]):
    """Gymnasium environment of the paper's scenarios with a noisy bicycle ego car.

    Parameters
    ----------
    scenario : {"overtake", "intersection", "curve", "random"}
        Which scenario family to draw episodes from.
    noise : str or NoiseConfig
        ``"none"``, ``"paper"``, ``"strong"``, ``"extreme"`` or a custom :class:`NoiseConfig`.
    render_mode : {"rgb_array", "human"} or None
    config : EnvConfig, optional
        Limits, reward weights and the controllers' nominal wheelbase.
    """

    metadata = {"render_modes": ["rgb_array", "human"], "render_fps": 20}

    def __init__(
        self,
        scenario: str = "overtake",
        noise: str | NoiseConfig = "paper",
        render_mode: str | None = None,
        config: EnvConfig | None = None,
    ) -> None:
        if scenario not in SCENARIOS:
            raise ValueError(f"unknown scenario {scenario!r}; valid scenarios: {list(SCENARIOS)}")
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(
                f"unknown render_mode {render_mode!r}; valid: {self.metadata['render_modes']}"
            )
        self.scenario = scenario
        self._noise = resolve_noise(noise)
        self.config = config if config is not None else EnvConfig()
        self.render_mode = render_mode
        self.model = KinematicBicycle(self.config.wheelbase)
        self._plant = KinematicBicycle(
            self._noise.wheelbase if self._noise.wheelbase is not None else self.config.wheelbase
        )
        n_obs = _OBS_EGO + _OBS_CAR * self.config.n_obstacles_obs
        self.observation_space = spaces.Box(-10.0, 10.0, (n_obs,), np.float32)
        self.action_space = spaces.Box(-1.0, 1.0, (2,), np.float32)
        self.overlay = Overlay()
        self._renderer: Renderer | None = None
        self._spec: ScenarioSpec | None = None
        self._traffic: Traffic | None = None
        self._x = np.zeros(4)
        self._t = 0.0
        self._steps = 0
        self._perception: Perception | None = None
        self._last_action = np.zeros(2)
        self._sd = (0.0, 0.0)
        self._errors: dict[int, FloatArray] = {}
        self._frenet = (0.0,) * 7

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

    def oracle_noise(self) -> NoiseConfig:
        """EVALUATION ONLY: the true noise bounds and plant mismatch (controllers must not read it)."""
        return self._noise

    def oracle_disturbance_bound(self, v_max: float | None = None) -> FloatArray:
        """EVALUATION ONLY: halfwidths (4,) bounding the one-step residual of perceived states.

        The residual a controller sees is ``r = x̃⁺ - f(x̃, u)`` with ``f`` the nominal model and
        ``x̃ = x + n`` the perceived state. It splits into three parts, each bounded per component
        and summed (triangle inequality):

        * plant mismatch ``x⁺ - f(x, u)`` (wheelbase, actuator gains, control disturbance),
          maximized over a dense grid of speeds, headings, inputs and disturbance corners;
        * the change of the perception error ``n⁺ - n`` (``rate * bound``; ``2 bound`` if white);
        * the model's sensitivity to the perception error, ``f(x, u) - f(x + n, u) + n``,
          maximized over the same grid and the corners of the error box.

        The grid maxima are inflated by 2 % (the functions are smooth; the grid is fine).
        """
        nz = self._noise
        cfg = self.config
        vm = cfg.v_max if v_max is None else float(v_max)
        dt = cfg.dt
        v = np.linspace(0.0, vm, 13)
        th = np.linspace(-np.pi, np.pi, 16, endpoint=False)
        a = np.linspace(cfg.action.a_min, cfg.action.a_max, 7)
        de = np.linspace(-cfg.action.delta_max, cfg.action.delta_max, 9)
        V, TH, Aa, DE = (g.reshape(-1) for g in np.meshgrid(v, th, a, de, indexing="ij"))
        x = np.stack((np.zeros_like(V), np.zeros_like(V), V, TH), axis=-1)
        u = np.stack((Aa, DE), axis=-1)
        f_nom = self.model.step(x, u, dt)
        mismatch = np.zeros(4)
        for wa in (-1.0, 1.0):
            for wd in (-1.0, 1.0):
                w = np.array([wa * nz.control[0], wd * nz.control[1]])
                u_true = np.stack((nz.accel_gain * Aa, nz.steer_gain * DE), axis=-1) + w
                diff = self._plant.step(x, u_true, dt) - f_nom
                diff[:, 3] = _wrap(diff[:, 3])
                mismatch = np.maximum(mismatch, np.abs(diff).max(axis=0))
        bound = np.asarray(nz.perception, dtype=float)
        change = 2.0 * bound if nz.perception_rate is None else nz.perception_rate * bound
        sens = np.zeros(4)
        for signs in np.array(np.meshgrid(*[[-1.0, 1.0]] * 4)).reshape(4, -1).T:
            n = signs * bound
            diff = f_nom - self.model.step(x + n, u, dt) + n
            diff[:, 3] = _wrap(diff[:, 3])
            sens = np.maximum(sens, np.abs(diff).max(axis=0))
        return np.asarray(1.02 * (mismatch + sens) + change, dtype=float)

    # --------------------------------------------------------------- gym API
    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[NDArray[np.float32], dict[str, Any]]:
        """Start an episode; ``seed`` fixes the scenario draw, the traffic and all noise."""
        super().reset(seed=seed)
        self._spec = build_scenario(self.scenario, self.np_random)
        self._traffic = Traffic(self._spec, self.np_random)
        self._x = np.asarray(self._spec.ego_start, dtype=float)
        self._traffic.set_ego(self._x)
        self._t = 0.0
        self._steps = 0
        self._last_action = np.zeros(2)
        self._errors = {}
        self.overlay.clear()
        self._perception = self._perceive()
        collision, min_gap, _ = self._contacts()
        info = self._info(collision, False, min_gap, {})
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
        if not np.all(np.isfinite(act)):
            raise ValueError(f"action must be finite, got {act.tolist()}")
        act = np.clip(act, -1.0, 1.0)
        u = self.action_scale.to_physical(act)
        nz = self._noise
        w = self.np_random.uniform(-1.0, 1.0, 2) * np.asarray(nz.control)
        u_true = np.array([nz.accel_gain * u[0], nz.steer_gain * u[1]]) + w
        dt = self.config.dt
        self._x = self._plant.step(self._x, u_true, dt)
        self._x[3] = float(_wrap(self._x[3]))
        self._traffic.set_ego(self._x)
        every = round(self.config.traffic_decision_period / dt)
        self._traffic.step(dt, decide=self._steps % every == 0)
        self._t += dt
        self._steps += 1

        self._perception = self._perceive()
        collision, min_gap, offroad = self._contacts()
        rewards = self._reward(act, collision, offroad)
        reward = float(sum(rewards.values()))
        terminated = bool(collision or offroad)
        s_ego = self._sd[0]
        end_of_road = bool(s_ego > self._spec.ego_road.reference.length - 30.0)
        max_time = self.config.max_time or self._spec.max_time
        truncated = bool(not terminated and (self._t >= max_time - 1e-9 or end_of_road))
        self._last_action = act
        info = self._info(collision, offroad, min_gap, rewards)
        info["end_of_road"] = end_of_road
        return self._observation(self._perception), reward, terminated, truncated, info

    def render(self) -> NDArray[np.uint8] | None:  # type: ignore[override]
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
    def _contacts(self) -> tuple[bool, float, bool]:
        """Exact footprint overlap and gap with every car, and the off-road test (true state).

        Also stores the Frenet coordinates of the true and the perceived ego (``self._frenet``:
        ``s, d, theta_ref`` true and ``d, theta_ref, kappa(s), kappa(s + 20)`` perceived), used by
        the reward, the termination and the observation.
        """
        assert self._traffic is not None and self._spec is not None
        ego = rectangle_corners(
            self._x[:2], self._x[3], self.config.ego_length, self.config.ego_width
        )
        states = self._traffic.states()
        if len(states):
            sizes = self._traffic.sizes()
            # exact distances only for cars whose bounding-circle lower bound can be the minimum
            centre = np.hypot(states[:, 0] - self._x[0], states[:, 1] - self._x[1])
            radius = 0.5 * np.hypot(sizes[:, 0], sizes[:, 1])
            r_ego = 0.5 * np.hypot(self.config.ego_length, self.config.ego_width)
            near = np.flatnonzero(centre - radius - r_ego <= centre.min())
            cars = rectangle_corners(
                states[near, :2], states[near, 3], sizes[near, 0], sizes[near, 1]
            )
            gaps = polygon_distance_one_to_many(ego, cars)  # exactly 0 iff the footprints overlap
            collision = bool(np.any(gaps <= 0.0))
            min_gap = float(gaps.min())
        else:
            collision, min_gap = False, float("inf")
        road = self._spec.ego_road
        assert self._perception is not None
        pts = np.vstack((self._x[None, :2], self._perception.ego[None, :2], ego))
        s, d = road.reference.to_frenet(pts)
        _, _, th_ref, kappa = road.reference.evaluate(np.array([s[0], s[1], s[1] + 20.0]))
        self._sd = (float(s[0]), float(d[0]))
        self._frenet = (float(s[0]), float(d[0]), float(th_ref[0]), float(d[1]), float(th_ref[1]),
                        float(kappa[1]), float(kappa[2]))
        offroad = bool(np.any((d[2:] < road.d_min) | (d[2:] > road.d_max)))
        return collision, min_gap, offroad

    def _perception_error(self, key: int) -> FloatArray:
        """Next perception error of object ``key`` (-1: the ego), bounded by the preset.

        A bounded random walk: increments uniform in ``rate * bound``, reflected at the bound
        (or white uniform noise when ``perception_rate`` is None).
        """
        bound = np.asarray(self._noise.perception, dtype=float)
        rate = self._noise.perception_rate
        prev = self._errors.get(key)
        if rate is None or prev is None:
            err = self.np_random.uniform(-1.0, 1.0, 4) * bound
        else:
            err = prev + rate * bound * self.np_random.uniform(-1.0, 1.0, 4)
            over = err > bound
            err = np.where(over, 2.0 * bound - err, err)
            under = err < -bound
            err = np.where(under, -2.0 * bound - err, err)
            err = np.clip(err, -bound, bound)
        self._errors[key] = err
        return err

    def _perceive(self) -> Perception:
        assert self._traffic is not None and self._spec is not None
        ego = self._x + self._perception_error(-1)
        states = self._traffic.states()
        sizes = self._traffic.sizes()
        obstacles = []
        for i in range(len(states)):
            err = self._perception_error(i)  # advanced for every car, in range or not
            if np.hypot(*(states[i, :2] - self._x[:2])) > self.config.sensor_range:
                continue
            obstacles.append(
                PerceivedObstacle(
                    state=states[i] + err,
                    length=float(sizes[i, 0]),
                    width=float(sizes[i, 1]),
                    lane=self._traffic.lane_of(i),
                )
            )
        return Perception(
            ego=ego,
            obstacles=tuple(obstacles),
            road=self._spec.ego_road,
            time=self._t,
            ego_length=self.config.ego_length,
            ego_width=self.config.ego_width,
            reference_speed=self._spec.reference_speed,
        )

    def _observation(self, p: Perception) -> NDArray[np.float32]:
        road = p.road
        x, y, v, th = p.ego
        _, _, _, d, th_ref, k_ref, k_ahead = self._frenet
        d_lane = min(road.lane_offsets, key=lambda o: abs(o - d))
        w = road.lane_width
        v_ref = self.spec_scenario.reference_speed
        obs = np.zeros(self.observation_space.shape, dtype=np.float64)
        obs[:_OBS_EGO] = (
            v / 20.0,
            v_ref / 20.0,
            _wrap(th - th_ref),
            d / w,
            (d - d_lane) / w,
            (road.d_max - d) / w,
            (d - road.d_min) / w,
            20.0 * k_ref,
            20.0 * k_ahead,
        )
        if p.obstacles and self.config.n_obstacles_obs:
            st = np.array([o.state for o in p.obstacles])
            rel = st[:, :2] - p.ego[:2]
            order = np.argsort(np.hypot(rel[:, 0], rel[:, 1]))[: self.config.n_obstacles_obs]
            c, sn = np.cos(th), np.sin(th)
            for j, i in enumerate(order):
                dv = st[i, 2] * np.array([np.cos(st[i, 3]), np.sin(st[i, 3])]) - v * np.array(
                    [c, sn]
                )
                base = _OBS_EGO + _OBS_CAR * j
                obs[base : base + _OBS_CAR] = (
                    1.0,
                    (c * rel[i, 0] + sn * rel[i, 1]) / 50.0,
                    (-sn * rel[i, 0] + c * rel[i, 1]) / 50.0,
                    (c * dv[0] + sn * dv[1]) / 20.0,
                    (-sn * dv[0] + c * dv[1]) / 20.0,
                    np.cos(st[i, 3] - th),
                    np.sin(st[i, 3] - th),
                )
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
        return {
            "perception": self._perception,
            "true_state": self._x.copy(),
            "collision": collision,
            "offroad": offroad,
            "min_gap": min_gap,
            "cost": 1.0 if (collision or offroad) else 0.0,
            "rewards": rewards,
            "time": self._t,
            "scenario": self._spec.name,
            "target_distance": target,
        }

    def _target_distance(self) -> float:
        """True centre distance to the scenario's target car, m (inf if none)."""
        assert self._traffic is not None
        states = self._traffic.states()
        idx = [i for i, c in enumerate(self._traffic.cars) if c.spec.is_target]
        if not idx:
            return float("inf")
        return float(np.min(np.hypot(*(states[idx, :2] - self._x[:2]).T)))
