"""Open-loop replay of recorded policy actions for the shield regression tests."""

from __future__ import annotations

from typing import Any

import numpy as np


def step_actions(env: Any, actions: list[list[float]], hold_steps: int) -> tuple[bool, float]:
    """Step a reset env through ``actions``, then the last one ``hold_steps`` times more.

    Returns (collision, time in s of the collision, or of the last step without one); stops at
    the first collision or at the episode's end.
    """
    t = 0.0
    for a in [*actions, *[actions[-1]] * hold_steps]:
        _, _, term, trunc, info = env.step(np.asarray(a, dtype=np.float32))
        t = float(info["time"])
        if info["collision"]:
            return True, t
        if term or trunc:
            break
    return False, t
