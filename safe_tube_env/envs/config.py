"""Configuration of the SafeTube environment: vehicle limits, noise presets, action scaling.

The noise preset describes the *true* world (perception error, control disturbance and the plant's
model mismatch). Controllers never read it: the env keeps it private and exposes it only through
the evaluation-only method :meth:`SafeTubeEnv.oracle_noise`.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike, NDArray

FloatArray = NDArray[np.float64]

__all__ = [
    "FILE_SCENARIOS",
    "NOISE_PRESETS",
    "SCENARIOS",
    "ActionScale",
    "EnvConfig",
    "NoiseConfig",
    "resolve_noise",
]

SCENARIOS: tuple[str, ...] = ("overtake", "intersection", "curve", "random")
FILE_SCENARIOS: tuple[str, ...] = ("commonroad",)
"""Scenarios read from a file (``scenario_file=...``): recorded CommonRoad traffic."""


def _check_nonneg(name: str, values: tuple[float, ...]) -> None:
    arr = np.asarray(values, dtype=float)
    if not np.all(np.isfinite(arr)) or np.any(arr < 0.0):
        raise ValueError(f"{name} must be finite and non-negative, got {values!r}")


@dataclass(frozen=True)
class NoiseConfig:
    """The true world's uncertainty (hidden from controllers).

    Parameters
    ----------
    perception : tuple of 4 floats
        Bound on the perception error of ``[p_x, p_y, v, theta]`` (m, m, m/s, rad), for the ego
        and for every other car.
    perception_rate : float or None
        The perception error is a bounded random walk (localization and tracking errors are
        slowly varying biases, not white noise): each step it moves by at most
        ``perception_rate * bound`` per component (uniform increments, reflected at the bound).
        ``None`` draws it independently and uniformly in the box each step (white).
    control : tuple of 2 floats
        Bound on the additive control disturbance on ``[a, delta]`` (m/s², rad), drawn uniformly.
    wheelbase : float or None
        True wheelbase of the plant, m (``None``: equal to the controllers' nominal one).
    accel_gain, steer_gain : float
        True actuator gains: the plant applies ``gain * command`` (model mismatch).
    """

    perception: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0)
    control: tuple[float, float] = (0.0, 0.0)
    perception_rate: float | None = 0.02
    wheelbase: float | None = None
    accel_gain: float = 1.0
    steer_gain: float = 1.0

    def __post_init__(self) -> None:
        if len(self.perception) != 4:
            raise ValueError(
                f"perception needs 4 bounds [p_x, p_y, v, theta], got {self.perception}"
            )
        if len(self.control) != 2:
            raise ValueError(f"control needs 2 bounds [a, delta], got {self.control}")
        _check_nonneg("perception noise bounds", tuple(self.perception))
        _check_nonneg("control disturbance bounds", tuple(self.control))
        if self.perception_rate is not None and not (0.0 < self.perception_rate <= 2.0):
            raise ValueError(
                f"perception_rate must be in (0, 2] or None (white), got {self.perception_rate!r}"
            )
        if self.wheelbase is not None and (not np.isfinite(self.wheelbase) or self.wheelbase <= 0):
            raise ValueError(f"wheelbase must be positive, got {self.wheelbase!r}")
        for name in ("accel_gain", "steer_gain"):
            g = getattr(self, name)
            if not np.isfinite(g) or g <= 0.0:
                raise ValueError(f"{name} must be positive, got {g!r}")

    def scaled(self, factor: float) -> NoiseConfig:
        """The same mismatch with every bound multiplied by ``factor``."""
        return NoiseConfig(
            perception=tuple(factor * p for p in self.perception),  # type: ignore[arg-type]
            control=tuple(factor * c for c in self.control),  # type: ignore[arg-type]
            perception_rate=self.perception_rate,
            wheelbase=self.wheelbase,
            accel_gain=self.accel_gain,
            steer_gain=self.steer_gain,
        )


_PAPER = NoiseConfig(
    perception=(0.2, 0.2, 0.2, 0.1),
    control=(0.2, 0.005),
    wheelbase=2.85,
    accel_gain=0.92,
    steer_gain=0.95,
)

NOISE_PRESETS: dict[str, NoiseConfig] = {
    "none": NoiseConfig(),
    "paper": _PAPER,
    "strong": _PAPER.scaled(2.0),
    "extreme": _PAPER.scaled(4.0),
}


def resolve_noise(noise: str | NoiseConfig) -> NoiseConfig:
    """A preset name or a :class:`NoiseConfig` as a :class:`NoiseConfig`.

    Raises
    ------
    ValueError
        For an unknown preset name (the message lists the valid ones).
    """
    if isinstance(noise, NoiseConfig):
        return noise
    if isinstance(noise, str) and noise in NOISE_PRESETS:
        return NOISE_PRESETS[noise]
    raise ValueError(
        f"unknown noise preset {noise!r}; valid presets: {sorted(NOISE_PRESETS)} "
        "or a safe_tube_env.envs.NoiseConfig"
    )


@dataclass(frozen=True)
class ActionScale:
    """Map between the normalized action ``[-1, 1]²`` and physical ``[a, delta]``.

    Piecewise linear on the acceleration so that 0 means zero acceleration although
    ``a_min != -a_max``: ``a = alpha * a_max`` for ``alpha >= 0`` and ``a = -alpha * a_min`` for
    ``alpha < 0``; ``delta = beta * delta_max``.

    Parameters
    ----------
    a_min : float
        Maximum braking, m/s² (negative).
    a_max : float
        Maximum acceleration, m/s² (positive).
    delta_max : float
        Steering limit, rad.
    """

    a_min: float = -6.0
    a_max: float = 3.0
    delta_max: float = 0.5

    def __post_init__(self) -> None:
        if not (self.a_min < 0.0 < self.a_max) or not np.isfinite([self.a_min, self.a_max]).all():
            raise ValueError(f"need a_min < 0 < a_max, got a_min={self.a_min}, a_max={self.a_max}")
        if not (0.0 < self.delta_max < np.pi / 2):
            raise ValueError(f"delta_max must be in (0, pi/2) rad, got {self.delta_max}")

    @property
    def low(self) -> FloatArray:
        """Physical lower bounds ``[a_min, -delta_max]``, shape (2,)."""
        return np.array([self.a_min, -self.delta_max])

    @property
    def high(self) -> FloatArray:
        """Physical upper bounds ``[a_max, delta_max]``, shape (2,)."""
        return np.array([self.a_max, self.delta_max])

    def to_physical(self, action: ArrayLike) -> FloatArray:
        """Normalized action(s) (..., 2) in ``[-1, 1]`` to physical ``[a, delta]`` (..., 2).

        Values outside ``[-1, 1]`` are clipped.
        """
        act = np.clip(np.asarray(action, dtype=float), -1.0, 1.0)
        alpha, beta = act[..., 0], act[..., 1]
        a = np.where(alpha >= 0.0, alpha * self.a_max, -alpha * self.a_min)
        return np.stack((a, beta * self.delta_max), axis=-1)

    def to_normalized(self, u: ArrayLike) -> FloatArray:
        """Physical ``[a, delta]`` (..., 2) to the normalized action (..., 2), clipped to +-1."""
        u = np.asarray(u, dtype=float)
        a, d = u[..., 0], u[..., 1]
        alpha = np.where(a >= 0.0, a / self.a_max, -a / self.a_min)
        return np.clip(np.stack((alpha, d / self.delta_max), axis=-1), -1.0, 1.0)


@dataclass(frozen=True)
class EnvConfig:
    """Environment parameters.

    Parameters
    ----------
    dt : float
        Control period, s (the paper's 0.05 s).
    wheelbase : float
        The controllers' nominal wheelbase, m (the plant's may differ, see NoiseConfig).
    ego_length, ego_width : float
        Ego footprint, m.
    v_max : float
        Speed limit of the ego model, m/s.
    action : ActionScale
        Actuator limits and the normalized-action map.
    n_obstacles_obs : int
        Number of nearest cars in the RL observation (zero-padded).
    sensor_range : float
        Cars farther than this (centre distance, m) are not perceived.
    collision_penalty, offroad_penalty : float
        Terminal penalties (positive numbers, subtracted).
    w_progress, w_lane, w_comfort : float
        Reward weights (see :meth:`SafeTubeEnv._reward`).
    max_time : float or None
        Episode time limit, s (``None``: the scenario's default).
    traffic_decision_period : float
        How often the IDM/MOBIL drivers of the other cars choose a new command, s (a multiple of
        ``dt``; they are integrated every ``dt``).
    """

    dt: float = 0.05
    wheelbase: float = 2.7
    ego_length: float = 5.0
    ego_width: float = 2.0
    v_max: float = 30.0
    action: ActionScale = field(default_factory=ActionScale)
    n_obstacles_obs: int = 5
    sensor_range: float = 100.0
    collision_penalty: float = 50.0
    offroad_penalty: float = 20.0
    w_progress: float = 1.0
    w_lane: float = 0.3
    w_comfort: float = 0.05
    max_time: float | None = None
    traffic_decision_period: float = 0.1

    def __post_init__(self) -> None:
        for name in ("dt", "wheelbase", "ego_length", "ego_width", "v_max", "sensor_range"):
            val = getattr(self, name)
            if not isinstance(val, int | float) or not np.isfinite(val) or val <= 0.0:
                raise ValueError(f"{name} must be a positive finite number, got {val!r}")
        if self.dt > 0.5:
            raise ValueError(f"dt must be at most 0.5 s, got {self.dt}")
        if not isinstance(self.n_obstacles_obs, int) or self.n_obstacles_obs < 0:
            raise ValueError(
                f"n_obstacles_obs must be a non-negative int, got {self.n_obstacles_obs}"
            )
        for name in ("collision_penalty", "offroad_penalty", "w_progress", "w_lane", "w_comfort"):
            val = getattr(self, name)
            if not np.isfinite(val) or val < 0.0:
                raise ValueError(f"{name} must be finite and non-negative, got {val!r}")
        ratio = self.traffic_decision_period / self.dt
        if not np.isfinite(ratio) or ratio < 1.0 - 1e-9 or abs(ratio - round(ratio)) > 1e-6:
            raise ValueError(
                "traffic_decision_period must be a positive multiple of dt, got "
                f"{self.traffic_decision_period} with dt={self.dt}"
            )
        if self.max_time is not None and (not np.isfinite(self.max_time) or self.max_time <= 0):
            raise ValueError(f"max_time must be positive, got {self.max_time!r}")
