"""The perception's heading bias, measured against the car's own motion (course over ground).

The lane-holding steering law of the last resort (:func:`~safe_tube_env.shield.backups.lane_steer`)
steers the heading error to the road to zero. On the *perceived* heading ``theta_hat = theta + b``
with a slowly varying perception bias ``b`` (localization errors are biases, not white noise:
``NoiseConfig.perception_rate``), the law drives the *true* heading to ``-b``: the car moves
sideways at ``v b`` (2.8 m/s at 28 m/s and ``b = 0.1`` rad) while the law's weak offset term
``-0.05 (d - d_lane)`` pulls back only slowly; its steady state lies ``0.8 / 0.05 b = 16 b`` m
beside the lane centre, 1.6 m at the sensor bound. That is how a car braking in lane left a
single-lane band 0.6-0.9 m wider than itself within 0.55 s (``docs/commonroad.md``).

The bias is observable from the perceived positions. The ego model is the kinematic bicycle at
the rear axle with a constant curvature per step (``safe_tube_env.dynamics``): the chord of one
step points exactly along the mean ``(theta_k + theta_{k+1}) / 2`` of its end headings. So over
a window of perceived poses ``(p_hat_k, theta_hat_k)``,

.. math::

    \\hat b = \\arg\\Big(\\sum_k l_k\\, e^{i (\\hat\\theta_k + \\hat\\theta_{k+1}) / 2}\\Big)
              - \\arg\\Big(\\sum_k (\\hat p_{k+1} - \\hat p_k)\\Big),
    \\qquad l_k = \\lVert \\hat p_{k+1} - \\hat p_k \\rVert,

is exactly ``b`` for a constant heading bias and a constant position bias (a rotation by ``b``
of every chord); the error comes only from how much the biases change over the window, divided by
its length. With the random-walk perception error of the env's presets (a step moves a component
by at most ``0.02`` of its bound: 4 mm, 2 mrad) that is a few mrad over a 10 m window, against the
0.1 rad the perceived heading may be off. It is clipped to the heading's sensor bound (the bias
cannot exceed it). A white perception error is averaged over the window instead.

:func:`course_heading_bias` computes it; :class:`~safe_tube_env.shield.ShieldConfig` switch
``course_heading`` (default on) has the last resort steer on ``theta_hat - b_hat`` when the window's
displacement is at least :data:`MIN_CHORD` m, else on the tube's heading centre as before.
This module is numpy only.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]

__all__ = ["COURSE_WINDOW", "MIN_CHORD", "course_heading_bias"]

COURSE_WINDOW = 20
"""Perceived poses kept for the estimate (the current one included): 19 steps, 0.95 s at 20 Hz."""

MIN_CHORD = 3.0
"""Shortest displacement over the window for which the estimate is used, m."""


def course_heading_bias(
    poses: FloatArray, bound: float, min_chord: float = MIN_CHORD
) -> float | None:
    """Heading bias of the perception, measured against the perceived motion, rad.

    Parameters
    ----------
    poses : ndarray, shape (n, 3)
        Perceived ego poses ``[p_x, p_y, theta]`` (m, m, rad) of consecutive steps, oldest first.
    bound : float
        The heading's sensor bound, rad (``ShieldConfig.sensor_accuracy[3]``): the estimate is
        clipped to ``[-bound, bound]``.
    min_chord : float
        Shortest displacement ``|p_hat_last - p_hat_first|`` for an estimate, m.

    Returns
    -------
    float or None
        ``b_hat`` (module docstring): the perceived heading minus the heading the car moves
        along; ``None`` with fewer than two poses, a non-finite pose, or a displacement below
        ``min_chord`` (the positions' error would dominate).
    """
    P = np.asarray(poses, dtype=float)
    if P.ndim != 2 or P.shape[1] != 3 or P.shape[0] < 2 or not np.all(np.isfinite(P)):
        return None
    dp = np.diff(P[:, :2], axis=0)
    disp = dp.sum(axis=0)
    chord = math.hypot(float(disp[0]), float(disp[1]))
    if chord < min_chord:
        return None
    th = np.unwrap(P[:, 2])
    mid = 0.5 * (th[:-1] + th[1:])
    lengths = np.hypot(dp[:, 0], dp[:, 1])
    hx = float(np.dot(lengths, np.cos(mid)))
    hy = float(np.dot(lengths, np.sin(mid)))
    b = math.atan2(hy, hx) - math.atan2(float(disp[1]), float(disp[0]))
    b = math.atan2(math.sin(b), math.cos(b))
    return min(max(b, -bound), bound)
