"""Parameters of the two-stage prediction, :class:`PredictionConfig`."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np

__all__ = ["PredictionConfig"]


@dataclass(frozen=True)
class PredictionConfig:
    """Parameters of the two-stage prediction.

    Parameters
    ----------
    short_term_horizon : float
        Length of the sound reachable-set stage, s (default 0.5). Steps whose end time is within
        it are short-term.
    state_uncertainty : tuple of 4 floats
        Halfwidths of the perceived-state uncertainty box on ``[p_x, p_y, v, theta]`` (m, m, m/s,
        rad): the sensor's stated accuracy. Default ``(0.2, 0.2, 0.2, 0.1)`` (paper noise).
    v_max : float
        Largest speed the obstacle model may reach, m/s.
    a_min, a_max : float
        Longitudinal acceleration bounds, m/s² (``a_min < 0 < a_max`` not required, but
        ``a_min <= a_max``).
    omega_max : float
        Yaw-rate bound, rad/s (default 0.5: a 10 m radius turn at 5 m/s, a lane change at speed).
    lane_yaw_rate : float or None
        Yaw-rate bound of a car matched to a lane, relative to the lane, rad/s (default
        ``None``: every car has ``omega_max``). With it, the short-term yaw-rate bound of a car
        with a lane is ``lane_yaw_rate + v_hi kappa_hi`` instead of ``omega_max``: ``v_hi`` the
        largest speed it reaches within the short-term horizon, ``kappa_hi`` the largest
        curvature of the path at its lateral offset (``|kappa| / (1 - |kappa| |d|)``) over the
        stretch of its lane it can reach. A lane-following car turns with its lane, and
        ``lane_yaw_rate`` bounds what it adds (a lane change, the lane-keeping correction).
        Cars without a lane keep ``omega_max``.
    lane_heading_error : float or None
        Bound of a lane-matched car's true heading relative to its lane's heading at its true
        position, rad (default ``None``: not used). With it, the initial heading interval of a
        car with a lane is the perceived ``theta -+ state_uncertainty[3]`` intersected with the
        lane's heading ``-+ (lane_heading_error + kappa_hi * r_s)`` at the perceived position
        (``r_s`` bounds the arc-length error that the position uncertainty causes, ``kappa_hi`` the
        largest curvature near it; see :func:`lane_heading_bounds`). It is a traffic-model
        assumption like ``lane_yaw_rate``: a car that is in its lane and not changing lanes.
        When the intersection is empty (the perception contradicts the model) the perceived
        interval is kept.
    a_lat_max : float
        Lateral-acceleration bound ``|v omega| <= a_lat_max``, m/s² (default ``inf``: off). It is
        sound but loose (the bound uses the slowest reachable speed, while the widest lateral
        spread needs the fastest), so prefer it only when a high ``omega_max`` is needed.
    substeps : int
        Integration sub-steps per prediction step (the bound is sound for any value; more is
        tighter).
    splits : int
        Number ``m`` of heading subsets per obstacle and short-term step (default 6): the
        trajectories are partitioned by their heading at the middle of the step and each subset
        gets its own sound rectangle, so each obstacle has ``m`` polygons per step (see
        :func:`reachable_polygons`). ``1`` is the single-box bound. The default is the smallest
        value meeting the tightness goal (union area / sampled hull <= 1.15 at 0.5 s for a car
        at 10 m/s, heading 0° and 45°, see ``benchmarks/results/prediction_soundness.md``).
    frame : {"heading", "axis"}
        Orientation of the short-term rectangles: ``"heading"`` (default) aligns each with the
        middle of its subset's heading range, ``"axis"`` gives axis-aligned boxes.
        ``splits=1, frame="axis"`` is the single axis-aligned box of :func:`reachable_boxes`.
    """

    short_term_horizon: float = 0.5
    state_uncertainty: tuple[float, float, float, float] = (0.2, 0.2, 0.2, 0.1)
    v_max: float = 40.0
    a_min: float = -8.0
    a_max: float = 4.0
    omega_max: float = 0.5
    lane_yaw_rate: float | None = None
    lane_heading_error: float | None = None
    a_lat_max: float = float("inf")
    substeps: int = 20
    splits: int = 6
    frame: Literal["heading", "axis"] = "heading"

    def __post_init__(self) -> None:
        if not np.isfinite(self.short_term_horizon) or self.short_term_horizon < 0.0:
            raise ValueError(
                "short_term_horizon must be a finite number >= 0 s, "
                f"got {self.short_term_horizon!r}"
            )
        unc = tuple(float(u) for u in self.state_uncertainty)
        if len(unc) != 4 or not all(np.isfinite(u) and u >= 0.0 for u in unc):
            raise ValueError(
                "state_uncertainty must be 4 finite halfwidths >= 0 on [p_x, p_y, v, theta], "
                f"got {self.state_uncertainty!r}"
            )
        object.__setattr__(self, "state_uncertainty", unc)
        if not np.isfinite(self.v_max) or self.v_max <= 0.0:
            raise ValueError(f"v_max must be positive and finite, got {self.v_max!r}")
        if not (np.isfinite(self.a_min) and np.isfinite(self.a_max)) or self.a_min > self.a_max:
            raise ValueError(
                f"need finite a_min <= a_max, got a_min={self.a_min!r}, a_max={self.a_max!r}"
            )
        if not np.isfinite(self.omega_max) or self.omega_max < 0.0:
            raise ValueError(f"omega_max must be finite and >= 0, got {self.omega_max!r}")
        if self.lane_yaw_rate is not None and (
            not np.isfinite(self.lane_yaw_rate) or self.lane_yaw_rate < 0.0
        ):
            raise ValueError(
                f"lane_yaw_rate must be None or finite and >= 0, got {self.lane_yaw_rate!r}"
            )
        if self.lane_heading_error is not None and (
            not np.isfinite(self.lane_heading_error) or self.lane_heading_error < 0.0
        ):
            raise ValueError(
                "lane_heading_error must be None or a finite angle >= 0 rad, "
                f"got {self.lane_heading_error!r}"
            )
        if np.isnan(self.a_lat_max) or self.a_lat_max < 0.0:
            raise ValueError(f"a_lat_max must be >= 0 (inf allowed), got {self.a_lat_max!r}")
        if int(self.substeps) != self.substeps or self.substeps < 1:
            raise ValueError(f"substeps must be a positive integer, got {self.substeps!r}")
        if isinstance(self.splits, bool) or int(self.splits) != self.splits or self.splits < 1:
            raise ValueError(f"splits must be a positive integer, got {self.splits!r}")
        object.__setattr__(self, "substeps", int(self.substeps))
        object.__setattr__(self, "splits", int(self.splits))
        if self.frame not in ("heading", "axis"):
            raise ValueError(f'frame must be "heading" or "axis", got {self.frame!r}')
