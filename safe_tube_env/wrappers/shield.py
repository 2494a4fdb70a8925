"""``TubeMPCShield``: a Gymnasium wrapper that projects any policy's command into the safe set.

The wrapper reads ``info["perception"]`` of the last step (never the true state), asks the pure
:class:`~safe_tube_env.shield.SafetyFilter` for the safe command, steps the env with
it, and reports what it did in ``info["shield"]`` (DESIGN §4)::

    env = TubeMPCShield(gym.make("SafeTube-v0", scenario="intersection"))
    obs, info = env.reset(seed=0)
    obs, r, term, trunc, info = env.step(policy_action)
    info["shield"]["u_applied"], info["shield"]["intervened"], info["shield"]["status"]

It is picklable (solver state is rebuilt lazily in each process) and works in SB3's
``make_vec_env(..., wrapper_class=TubeMPCShield)`` and in Gymnasium vector envs.
"""

from __future__ import annotations

from typing import Any, SupportsFloat

import gymnasium as gym
import numpy as np

from safe_tube_env.envs.rendering import Overlay
from safe_tube_env.geometry import HPolytope
from safe_tube_env.perception import Perception
from safe_tube_env.shield import FilterResult, SafetyFilter, ShieldConfig

__all__ = ["TubeMPCShield", "draw_certificate"]


def draw_certificate(overlay: Overlay, result: FilterResult) -> None:
    """Add a filter step's certificate to a render overlay.

    IRIS region (green), predicted occupancy over the MPC horizon (orange), Frenet plan (cyan),
    nominal plan (white) and the tube cross-sections around it (yellow).
    """
    overlay.clear()
    if result.iris_A.size:
        try:
            verts = HPolytope(result.iris_A, result.iris_b).vertices()
            overlay.polygons.append((verts, "iris", 0))
        except ValueError:
            pass
    if result.occupancy is not None:
        for poly in result.occupancy.union(0.0, 0.5):
            overlay.polygons.append((poly, "occupancy", 1))
    if result.plan is not None:
        overlay.polylines.append((np.column_stack((result.plan.x, result.plan.y)), "frenet", 2))
    sol = result.mpc
    if sol is not None:
        overlay.polylines.append((sol.xbar[:, :2], "nominal", 2))
        try:
            zpos = sol.Z.linear_map(np.eye(2, 4))
            shape = zpos.vertices() - zpos.center
            for xb in sol.xbar:
                overlay.polygons.append((shape + xb[:2], "tube", 1))
        except (ValueError, AttributeError):
            pass


class TubeMPCShield(gym.utils.RecordConstructorArgs, gym.Wrapper[Any, Any, Any, Any]):
    """Safety shield around a SafeTube env (DESIGN §2, §4).

    Parameters
    ----------
    env : gymnasium.Env
        A ``SafeTube-v0`` env (possibly wrapped); its ``info`` must carry ``"perception"``.
    robust : bool
        Tube MPC (default); ``False`` gives the nominal filter.
    config : ShieldConfig, optional
        Filter configuration; its ``robust`` field is overridden by ``robust``.

    Notes
    -----
    ``info["shield"]`` holds ``u_policy`` (NaN for an invalid action) and ``u_applied``
    (physical), ``intervened``, ``correction`` (``|u_applied - u_policy|`` in normalized units),
    ``status``, ``reason``, ``invalid_action``, ``solve_time_s``, ``timings`` and the step's
    ``certificate`` (a :class:`~safe_tube_env.shield.Certificate`: IRIS ``A, b``,
    the tube cross-section ``Z``, the nominal plan ``xbar`` and the ``W`` used). Every array in
    it has the same shape at every step, so Gymnasium's vector envs can batch it. With
    ``config.correction_penalty > 0`` the reward is reduced by that weight times
    ``correction²``. ``info["cost"]`` and ``info["episode_cost"]`` (the env's, Safety-Gymnasium
    convention) are passed through. The constructor's arguments are recorded
    (``gymnasium.utils.RecordConstructorArgs``), so ``gym.make(env.spec)`` rebuilds the shielded
    stack.
    """

    def __init__(
        self, env: gym.Env[Any, Any], robust: bool = True, config: ShieldConfig | None = None
    ) -> None:
        gym.utils.RecordConstructorArgs.__init__(self, robust=robust, config=config)
        gym.Wrapper.__init__(self, env)
        cfg = config if config is not None else ShieldConfig()
        if cfg.robust != robust:
            from dataclasses import replace

            cfg = replace(cfg, robust=robust)
        self.config = cfg
        base = env.unwrapped
        scale = base.action_scale  # type: ignore[attr-defined]
        self.action_scale = scale
        self.filter = SafetyFilter(
            cfg,
            dt=float(base.dt),  # type: ignore[attr-defined]
            wheelbase=float(base.config.wheelbase),  # type: ignore[attr-defined]
            u_low=scale.low,
            u_high=scale.high,
        )
        self._perception: Perception | None = None
        self.last_result: FilterResult | None = None

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[Any, dict[str, Any]]:
        """Reset the env and the filter's episode state (GP window, warm starts, backup)."""
        obs, info = self.env.reset(seed=seed, options=options)
        self.filter.reset()
        self._perception = info["perception"]
        self.last_result = None
        return obs, info

    def step(self, action: Any) -> tuple[Any, SupportsFloat, bool, bool, dict[str, Any]]:
        """Filter ``action`` (normalized, the env's action space) and step the env."""
        if self._perception is None:
            raise RuntimeError("call reset() before step()")
        act = np.asarray(action, dtype=float).reshape(-1)
        valid = (
            act.shape == (2,)
            and bool(np.all(np.isfinite(act)))
            and bool(np.all(np.abs(act) <= 1.0 + 1e-6))
        )
        u_policy = self.action_scale.to_physical(act) if valid else None
        result = self.filter.project(self._perception, u_policy)
        if not valid:
            result.invalid_action = True
        u = result.u
        applied = self.action_scale.to_normalized(u)
        obs, reward, terminated, truncated, info = self.env.step(applied.astype(np.float32))
        self._perception = info["perception"]
        self.last_result = result
        if valid:
            correction = float(np.linalg.norm(applied - np.clip(act, -1.0, 1.0)))
        else:
            correction = float("nan")
        intervened = (not valid) or correction > 1e-3
        shield_info: dict[str, Any] = {
            "u_policy": u_policy if u_policy is not None else np.full(2, np.nan),
            "u_applied": u.copy(),
            "action_applied": applied.astype(np.float32),
            "intervened": bool(intervened),
            "correction": correction,
            "status": result.status,
            "reason": result.reason,
            "invalid_action": bool(result.invalid_action),
            "solve_time_s": float(result.timings.get("total", np.nan)),
            "timings": dict(result.timings),
            "certificate": result.certificate(),
        }
        info["shield"] = shield_info
        if self.config.correction_penalty > 0.0 and valid:
            reward = float(reward) - self.config.correction_penalty * correction**2
        if self.env.unwrapped.render_mode is not None:
            draw_certificate(self.env.unwrapped.overlay, result)  # type: ignore[attr-defined]
        return obs, reward, terminated, truncated, info

    def __getstate__(self) -> dict[str, Any]:
        return self.__dict__.copy()

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__dict__.update(state)
