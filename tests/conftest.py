"""Shared fixtures and controllers for the tests."""

from __future__ import annotations

import os

import numpy as np

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")


def lane_keeper(obs: np.ndarray, throttle: float = 1.0) -> np.ndarray:
    """A P controller on heading error and lateral offset that never slows down (test helper)."""
    heading_err, d_lane = float(obs[2]), float(obs[4]) * 4.0
    steer = np.clip(-1.2 * heading_err - 0.25 * d_lane, -1.0, 1.0)
    return np.array([throttle, steer], dtype=np.float32)
