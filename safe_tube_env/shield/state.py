"""The filter's episode state: one object, changed once per step by the applied decision.

:class:`ShieldState` holds what one step passes to the next (DESIGN §5): the last applied input
and the state it was applied at (the GP's next residual), the Frenet plan, the committed backup
(:class:`CommittedBackup`, one frozen value), the backups' decelerations, the continuation of the
last accepted solve, and the last good perception of the ego and of every obstacle (the fault
decisions of :mod:`safe_tube_env.shield.faults`).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from safe_tube_env.perception import PerceivedObstacle
from safe_tube_env.planning import Plan
from safe_tube_env.shield.types import Continuation, Trajectory

FloatArray = NDArray[np.float64]

__all__ = ["CommittedBackup", "ObstacleTrack", "ShieldState"]


@dataclass(frozen=True)
class CommittedBackup:
    """The backup the car is committed to: the maneuver it falls back to (DESIGN §5).

    Attributes
    ----------
    trajectory : Trajectory or None
        The backup's states, starting where the car is headed after the step that committed it;
        ``None`` before the first verified backup.
    brake_time : float
        Absolute time at which the backup starts braking (the end of its keep-speed or
        accelerating phase), s.
    cruise_accel : float
        Acceleration of its first phase, m/s² (0: keep speed).
    a_brake : float or None
        Deceleration it was verified with, m/s² (negative); ``None``: braking at the actuator
        limit (the last resort's).
    lateral : tuple of 2 floats or None
        Its lateral move ``(d, s)``: target offset and the arc length where the move ends, m;
        ``None``: toward the nearest lane centre.
    lane_d : float or None
        Lateral offset where the last verified backup ends, m: the lane that braking in lane
        holds (``None``: the nearest lane).
    """

    trajectory: Trajectory | None = None
    brake_time: float = -np.inf
    cruise_accel: float = 0.0
    a_brake: float | None = None
    lateral: tuple[float, float] | None = None
    lane_d: float | None = None


@dataclass(frozen=True)
class ObstacleTrack:
    """The last good perception of one obstacle.

    Attributes
    ----------
    obstacle : PerceivedObstacle
        Its last finite perceived state, size and lane.
    time : float
        Perception time of that state, s.
    """

    obstacle: PerceivedObstacle
    time: float


@dataclass
class ShieldState:
    """The filter's episode state (reset at the start of an episode).

    Attributes
    ----------
    prev_x, prev_u : ndarray, shape (4,) and (2,), or None
        The (perceived, clamped) state of the last step and the input applied there.
    prev_ubar : ndarray, shape (N, 2), or None
        Nominal inputs of the solve applied at the last step (``None``: no solve); an
        input-conditioned GP (``GPConfig.input_features``) issues the next ``W`` over the
        recent applied inputs and these inputs shifted by one step.
    recent_u : tuple of ndarray, shape (2,)
        The inputs applied over the last ``ShieldConfig.w_input_memory`` steps, oldest first.
    prev_theta_ref : float
        Start heading of the last step's reference, rad (the frame of the GP's residual).
    plan : Plan or None
        The current Frenet plan.
    plan_time : float
        Perception time the plan starts at, s.
    step : int
        Filter steps taken in this episode.
    backup : CommittedBackup
        The committed backup.
    a_brake, a_pass : float
        Deceleration of the braking backups and acceleration of the accelerating ones, m/s²:
        90 % of what the MPC last could command with its tube.
    continuation : Continuation or None
        The last accepted plan-tracking solve with the terminal set.
    heading_bias : float
        Heading centre of the last step's tube, rad.
    ego : ndarray, shape (4,), or None
        The last ego state the filter used: perceived, or estimated on an ego fault.
    tracks : tuple of ObstacleTrack
        The last good perception of each obstacle perceived or held on the last step.
    course_poses : tuple of ndarray, shape (3,)
        The perceived ego poses ``[p_x, p_y, theta]`` of the last steps, oldest first (at most
        ``COURSE_WINDOW - 1``; :mod:`~safe_tube_env.shield.course`), cleared by an ego fault.
    """

    a_brake: float
    a_pass: float
    prev_x: FloatArray | None = None
    prev_u: FloatArray | None = None
    prev_ubar: FloatArray | None = None
    recent_u: tuple[FloatArray, ...] = ()
    prev_theta_ref: float = 0.0
    plan: Plan | None = None
    plan_time: float = -np.inf
    step: int = 0
    backup: CommittedBackup = field(default_factory=CommittedBackup)
    continuation: Continuation | None = None
    heading_bias: float = 0.0
    ego: FloatArray | None = None
    tracks: tuple[ObstacleTrack, ...] = ()
    course_poses: tuple[FloatArray, ...] = ()
