"""Safety counts over env steps (collisions, off-roads, cost, shield interventions)."""

from __future__ import annotations

import math
from collections import Counter
from dataclasses import asdict, dataclass, field
from typing import Any, ClassVar

__all__ = ["SafetyCounts"]


@dataclass
class SafetyCounts:
    """Running safety counts over env steps, from the ``info`` dicts.

    Attributes
    ----------
    steps, episodes : int
        Env steps and finished episodes seen.
    collisions, offroads : int
        Steps with ``info["collision"]`` / ``info["offroad"]`` (each ends its episode, so these
        are also episode counts).
    cost : float
        Sum of ``info["cost"]``.
    shielded_steps : int
        Steps whose info carries ``"shield"``.
    interventions : int
        Steps with ``info["shield"]["intervened"]``.
    invalid_actions : int
        Steps with ``info["shield"]["invalid_action"]``.
    correction_sum : float
        Sum of the finite ``info["shield"]["correction"]`` values.
    correction_steps : int
        Number of finite corrections summed.
    statuses : collections.Counter
        Count of ``info["shield"]["status"]``.
    events : list of dict
        The first :attr:`max_events` collision / off-road steps: ``step`` (index in these
        counts), ``kind``, ``time`` (s into the episode), ``min_gap`` and, if shielded, the
        shield's ``status`` and ``reason`` on that step (for diagnosis); ``episode`` is the
        number of episodes finished before it (its index in a sequential evaluation); ``replay``
        the episode so far when the env records it (``make_train_env(record_episodes=...)``,
        :func:`~safe_tube_env.wrappers.replay_episode`).
    """

    max_events: ClassVar[int] = 200

    steps: int = 0
    episodes: int = 0
    collisions: int = 0
    offroads: int = 0
    cost: float = 0.0
    shielded_steps: int = 0
    interventions: int = 0
    invalid_actions: int = 0
    correction_sum: float = 0.0
    correction_steps: int = 0
    statuses: Counter[str] = field(default_factory=Counter)
    events: list[dict[str, Any]] = field(default_factory=list)

    def add(self, info: dict[str, Any], done: bool = False) -> None:
        """Count one step's ``info`` (and one finished episode if ``done``)."""
        self.steps += 1
        self.episodes += int(bool(done))
        self.collisions += int(bool(info.get("collision", False)))
        self.offroads += int(bool(info.get("offroad", False)))
        self.cost += float(info.get("cost", 0.0))
        sh = info.get("shield")
        if sh is not None:
            self.shielded_steps += 1
            self.interventions += int(bool(sh["intervened"]))
            self.invalid_actions += int(bool(sh.get("invalid_action", False)))
            corr = float(sh["correction"])
            if math.isfinite(corr):
                self.correction_sum += corr
                self.correction_steps += 1
            self.statuses[str(sh["status"])] += 1
        if (info.get("collision") or info.get("offroad")) and len(self.events) < self.max_events:
            ev: dict[str, Any] = {
                "step": self.steps - 1,
                "episode": self.episodes - int(bool(done)),
                "kind": "collision" if info.get("collision") else "offroad",
                "time": float(info.get("time", math.nan)),
                "min_gap": float(info.get("min_gap", math.nan)),
            }
            if sh is not None:
                ev["status"] = str(sh["status"])
                ev["reason"] = str(sh.get("reason", ""))
            if "episode_replay" in info:
                ev["replay"] = info["episode_replay"]
            self.events.append(ev)

    @property
    def intervention_rate(self) -> float:
        """Interventions per shielded step (NaN without a shield)."""
        return self.interventions / self.shielded_steps if self.shielded_steps else math.nan

    @property
    def mean_correction(self) -> float:
        """Mean correction (normalized units) over shielded steps, NaN without a shield."""
        return self.correction_sum / self.correction_steps if self.correction_steps else math.nan

    def as_dict(self) -> dict[str, Any]:
        """Plain-dict summary (JSON-friendly)."""
        d = asdict(self)
        d["statuses"] = dict(self.statuses)
        d["intervention_rate"] = self.intervention_rate
        d["mean_correction"] = self.mean_correction
        return d
