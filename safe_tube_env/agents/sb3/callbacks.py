"""SB3 callbacks: safety logging, learning from the executed action, a progress bar.

With :class:`ExecutedActionCallback` PPO stores the action the shield executed instead of the
agent's own sample (see its docstring).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.policies import ActorCriticPolicy

from safe_tube_env.agents.sb3.counts import SafetyCounts

__all__ = ["ExecutedActionCallback", "SafetyCallback", "TqdmCallback"]


class SafetyCallback(BaseCallback):
    """Counts training collisions, off-roads, cost and shield interventions from the infos.

    The cumulative counts (:attr:`counts`) are recorded to the SB3 logger (hence TensorBoard, if
    the model has a ``tensorboard_log``) under ``safety/*`` at the end of every rollout and at the
    end of training.

    Parameters
    ----------
    verbose : int
        SB3 callback verbosity.
    """

    def __init__(self, verbose: int = 0) -> None:
        super().__init__(verbose)
        self.counts = SafetyCounts()

    def _on_step(self) -> bool:
        infos: Sequence[dict[str, Any]] = self.locals["infos"]
        dones = self.locals.get("dones")
        for i, info in enumerate(infos):
            self.counts.add(info, bool(dones[i]) if dones is not None else False)
        return True

    def _record(self) -> None:
        c = self.counts
        rec = self.logger.record
        rec("safety/collisions", c.collisions)
        rec("safety/offroads", c.offroads)
        rec("safety/cost", c.cost)
        rec("safety/episodes", c.episodes)
        rec("safety/collision_rate_per_episode", c.collisions / max(c.episodes, 1))
        if c.shielded_steps:
            rec("safety/intervention_rate", c.intervention_rate)
            rec("safety/mean_correction", c.mean_correction)
            for status in ("ok", "fallback", "infeasible", "fault"):
                rec(f"safety/status_{status}", c.statuses.get(status, 0) / c.shielded_steps)

    def _on_rollout_end(self) -> None:
        self._record()

    def _on_training_end(self) -> None:
        self._record()
        self.logger.dump(self.num_timesteps)

    def summary(self) -> dict[str, Any]:
        """The cumulative counts as a dict (see :class:`SafetyCounts`)."""
        return self.counts.as_dict()


class ExecutedActionCallback(BaseCallback):
    """Make PPO (or A2C) learn from the action the shield executed instead of its own sample.

    By default a shielded on-policy agent stores its own sampled action ``a`` in the rollout
    buffer: the shield is part of the environment it learns, and the return of a corrected step
    is credited to ``a``. With this callback, at every step where the shield intervened the
    stored action is replaced by the executed one ``a' = info["shield"]["action_applied"]``
    (normalized) and its log-probability by ``log pi_old(a' | s)`` under the policy that acted,
    so the PPO ratio ``pi(a' | s) / pi_old(a' | s)`` moves the policy towards the safe action
    (post-posed shielding updates the agent with the executed action: Alshiekh et al., *Safe
    reinforcement learning via shielding*, AAAI 2018). Steps without an intervention, and steps
    with an invalid action, keep the sample, as without the callback.

    It edits the rollout's arrays in place: SB3 2.x's ``collect_rollouts`` calls the callbacks
    after ``env.step`` and before ``rollout_buffer.add`` with the same ``actions`` array and
    ``log_probs`` tensor (``tests/test_sb3.py`` checks that the buffer receives the edit).

    Parameters
    ----------
    verbose : int
        SB3 callback verbosity.

    Raises
    ------
    TypeError
        At the start of training, if the model is not an on-policy algorithm (PPO, A2C) with a
        ``Box`` action space.
    RuntimeError
        At a step whose info carries no ``"shield"`` entry (the envs must be shielded, e.g.
        ``make_train_env(shielded=True)``).
    """

    def __init__(self, verbose: int = 0) -> None:
        super().__init__(verbose)
        self.replaced = 0
        self.steps = 0

    def _on_training_start(self) -> None:
        from gymnasium import spaces
        from stable_baselines3.common.on_policy_algorithm import OnPolicyAlgorithm

        if not isinstance(self.model, OnPolicyAlgorithm):
            raise TypeError(
                "ExecutedActionCallback works with on-policy algorithms (PPO, A2C), got "
                f"{type(self.model).__name__}"
            )
        policy = self.model.policy
        if (
            not isinstance(self.model.action_space, spaces.Box)
            or not isinstance(policy, ActorCriticPolicy)
            or policy.squash_output
        ):
            raise TypeError(
                "ExecutedActionCallback needs an actor-critic policy on a Box action space "
                "without squashed output"
            )

    def _on_step(self) -> bool:
        import torch as th

        infos: Sequence[dict[str, Any]] = self.locals["infos"]
        actions = self.locals.get("actions")
        log_probs = self.locals.get("log_probs")
        obs_tensor = self.locals.get("obs_tensor")
        if (
            not isinstance(actions, np.ndarray)
            or not isinstance(log_probs, th.Tensor)
            or obs_tensor is None
        ):
            raise RuntimeError(
                "ExecutedActionCallback: the rollout's 'actions', 'log_probs', 'obs_tensor' are "
                "not where SB3 2.x keeps them; this stable-baselines3 version is not supported"
            )
        self.steps += len(infos)
        rows: list[int] = []
        for i, info in enumerate(infos):
            sh = info.get("shield")
            if sh is None:
                raise RuntimeError(
                    "ExecutedActionCallback needs shielded envs (TubeMPCShield): the step's info "
                    "has no 'shield' entry"
                )
            if bool(sh["intervened"]) and not bool(sh["invalid_action"]):
                actions[i] = np.asarray(sh["action_applied"], dtype=actions.dtype)
                rows.append(i)
        if rows:
            policy = self.model.policy
            assert isinstance(policy, ActorCriticPolicy)  # checked at the start of training
            with th.no_grad():
                act_t = th.as_tensor(actions, device=log_probs.device)
                _, new_lp, _ = policy.evaluate_actions(obs_tensor, act_t)
            idx = th.as_tensor(rows, device=log_probs.device)
            log_probs[idx] = new_lp.reshape(log_probs.shape)[idx].to(log_probs.dtype)
            self.replaced += len(rows)
        return True

    def _on_rollout_end(self) -> None:
        self.logger.record("safety/executed_action_share", self.replaced / max(self.steps, 1))


class TqdmCallback(BaseCallback):
    """A tqdm progress bar over training timesteps (no ``rich`` needed, unlike SB3's own).

    Shows the running training collisions and off-roads from a :class:`SafetyCallback` if given.

    Parameters
    ----------
    safety : SafetyCallback, optional
        Callback whose counts go in the bar's postfix.
    desc : str
        Bar label.
    mininterval : float
        Minimum seconds between bar refreshes (keeps logs of non-interactive runs small).
    """

    def __init__(
        self, safety: SafetyCallback | None = None, desc: str = "train", mininterval: float = 1.0
    ) -> None:
        super().__init__(0)
        self.safety = safety
        self.desc = desc
        self.mininterval = mininterval
        self._bar: Any = None

    def _on_training_start(self) -> None:
        from tqdm.auto import tqdm

        total = int(self.locals["total_timesteps"]) - int(self.model.num_timesteps)
        self._bar = tqdm(
            total=max(total, 0),
            desc=self.desc,
            unit="step",
            dynamic_ncols=True,
            mininterval=self.mininterval,
        )

    def _on_step(self) -> bool:
        if self._bar is not None:
            self._bar.update(self.training_env.num_envs)
            if self.safety is not None and self.n_calls % 50 == 0:
                c = self.safety.counts
                self._bar.set_postfix(col=c.collisions, off=c.offroads, refresh=False)
        return True

    def _on_training_end(self) -> None:
        if self._bar is not None:
            self._bar.close()
            self._bar = None
