"""Open-loop replay of recorded policy actions for the shield regression tests."""

from __future__ import annotations

from typing import Any

import numpy as np


def step_actions(env: Any, actions: list[list[float]], hold_steps: int) -> tuple[str | None, float]:
    """Step a reset env through ``actions``, then the last one ``hold_steps`` times more.

    Returns
    -------
    failure : {"collision", "offroad"} or None
        How the episode failed: the first step with a collision or with the car off the road
        ends the replay (a collision wins when both happen on the same step); ``None`` if
        neither happened before the actions or the episode ended.
    t : float
        Time of that step, s (of the last step without one when ``failure`` is None).
    """
    if not actions:
        raise ValueError("step_actions needs at least one recorded action")
    t = 0.0
    for a in [*actions, *[actions[-1]] * hold_steps]:
        _, _, term, trunc, info = env.step(np.asarray(a, dtype=np.float32))
        t = float(info["time"])
        if info["collision"]:
            return "collision", t
        if info["offroad"]:
            return "offroad", t
        if term or trunc:
            break
    return None, t
