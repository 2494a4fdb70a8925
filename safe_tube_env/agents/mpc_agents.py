"""Full-stack MPC agents: prediction → Frenet plan → IRIS → (tube) MPC tracking the plan.

:class:`TubeMPCAgent` and :class:`NominalMPCAgent` are the paper's controllers as SB3-style
policies. Each is *bound* to the env whose perception it reads (``env.unwrapped.perception``,
the same object as ``info["perception"]``), so it plugs into Stable-Baselines3's
``evaluate_policy`` and into any loop that calls ``predict(obs)``::

    env = gym.make("SafeTube-v0", scenario="intersection", noise="paper")
    agent = TubeMPCAgent(env)
    obs, info = env.reset(seed=0)
    action, _ = agent.predict(obs)      # normalized action in [-1, 1]^2

The observation argument is accepted for API compatibility and not used: the controllers act on
the structured perception, never on the true state. The agent resets its filter (GP window,
plans, warm starts) when ``episode_start`` is true or when the env's perception time goes back
to 0, i.e. after ``env.reset()``.
"""

from __future__ import annotations

from dataclasses import replace
from typing import Any

import numpy as np
from numpy.typing import NDArray

from safe_tube_env.shield import FilterResult, SafetyFilter, ShieldConfig

__all__ = ["MPCAgent", "NominalMPCAgent", "TubeMPCAgent"]


class MPCAgent:
    """A full-stack MPC controller bound to a SafeTube env (base of the two agents).

    Parameters
    ----------
    env : gymnasium.Env
        A ``SafeTube-v0`` env, possibly wrapped (the agent reads ``env.unwrapped``).
    robust : bool
        Tube MPC (``True``) or nominal MPC.
    config : ShieldConfig, optional
        Filter configuration; its ``robust`` field is overridden.
    """

    def __init__(self, env: Any, robust: bool, config: ShieldConfig | None = None) -> None:
        cfg = config if config is not None else ShieldConfig()
        self.config = replace(cfg, robust=robust)
        self.env = env
        base = env.unwrapped
        self.action_scale = base.action_scale
        self.filter = SafetyFilter(
            self.config,
            dt=float(base.dt),
            wheelbase=float(base.config.wheelbase),
            u_low=self.action_scale.low,
            u_high=self.action_scale.high,
        )
        self.last_result: FilterResult | None = None
        self._last_time = np.inf

    @property
    def robust(self) -> bool:
        """Whether this is the tube MPC."""
        return self.config.robust

    def reset(self) -> None:
        """Forget the episode (GP window, plans, warm starts)."""
        self.filter.reset()
        self.last_result = None
        self._last_time = np.inf

    def act(self) -> NDArray[np.float64]:
        """Physical command ``[a, delta]`` (m/s², rad) for the env's current perception."""
        perception = self.env.unwrapped.perception
        if perception.time < self._last_time:  # a new episode began
            self.reset()
        self._last_time = perception.time
        result = self.filter.project(perception, None)
        self.last_result = result
        return result.u

    def predict(
        self,
        observation: Any,
        state: Any = None,
        episode_start: Any = None,
        deterministic: bool = True,
    ) -> tuple[NDArray[np.float32], None]:
        """SB3-style ``predict``: the normalized action for the bound env's current perception.

        Parameters
        ----------
        observation : array_like
            Ignored (the agent reads the structured perception of the bound env).
        state : Any
            Ignored (no recurrent state).
        episode_start : array_like of bool, optional
            A true entry resets the filter.
        deterministic : bool
            Ignored (the controller is deterministic).

        Returns
        -------
        action : ndarray, shape (2,) or (1, 2), float32
            Normalized action; batched like ``observation`` when it has a leading batch axis
            of size 1 (as in SB3's ``evaluate_policy`` on a ``DummyVecEnv``).
        state : None
        """
        if episode_start is not None and bool(np.any(episode_start)):
            self.reset()
        u = self.act()
        action = self.action_scale.to_normalized(u).astype(np.float32)
        obs = np.asarray(observation)
        if obs.ndim == 2:
            if obs.shape[0] != 1:
                raise ValueError(
                    f"an MPC agent is bound to one env; got a batch of {obs.shape[0]} observations"
                )
            return action[None, :], None
        return action, None


class TubeMPCAgent(MPCAgent):
    """Robust tube MPC tracking the Frenet plan (GP-learned W, or ``config.oracle_W``)."""

    def __init__(self, env: Any, config: ShieldConfig | None = None) -> None:
        super().__init__(env, robust=True, config=config)


class NominalMPCAgent(MPCAgent):
    """Nominal MPC (``Z = {0}``) tracking the same Frenet plan, with the same IRIS region."""

    def __init__(self, env: Any, config: ShieldConfig | None = None) -> None:
        super().__init__(env, robust=False, config=config)
