"""Task metrics of liveness: is the road ahead clear, and does the car stand still on it?

A safe controller that follows a slow car forever, or stops in front of an empty crossing,
scores as well on collisions as one that overtakes. These functions score what a driver would
expect instead (DESIGN §8, the whole stack's liveness):

* :func:`road_ahead_clear`: from the **true** traffic (evaluation only), whether no car's
  footprint comes into the ego's path ahead over the next ``horizon`` seconds. The path is the
  strip of the ego's lane in the ego road's Frenet frame: across, the ego's offset
  ``+- (W_ego / 2 + margin_d)``; along, from the ego's rear to ``L_ego / 2 + reach`` ahead
  of its centre, with ``reach = a_go horizon² / 2 + margin_s`` (how far a car that moves off
  at ``a_go`` travels in ``horizon``, plus a margin). Each car moves at its true velocity
  (constant over the horizon, sampled every ``dt``); its footprint's four corners are mapped
  to the Frenet frame and their ``(s, d)`` bounding box is tested against the strip.
* :func:`stall_runs`: the intervals over which the car crawled (true speed below
  ``crawl_speed``) while the road ahead was clear, at least ``min_duration`` long.
* :func:`find_stalls`: the scan over benchmark episode records (each carrying its
  ``stall_runs``), one row per stall.

Pure numpy; imports no gymnasium.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from safe_tube_env.geometry.shapes import rectangle_corners
from safe_tube_env.road.reference_line import ReferenceLine

FloatArray = NDArray[np.float64]

__all__ = [
    "CRAWL_SPEED",
    "ClearRoadSpec",
    "Stall",
    "find_stalls",
    "road_ahead_clear",
    "stall_runs",
]

CRAWL_SPEED = 0.5
"""Speed below which a car counts as standing still or crawling, m/s."""


@dataclass(frozen=True)
class ClearRoadSpec:
    """What "the road ahead is clear" means (see the module docstring).

    Parameters
    ----------
    horizon : float
        Look-ahead time, s.
    dt : float
        Sampling step of the look-ahead, s.
    a_go : float
        Acceleration of a car moving off, m/s² (sets the reach of the path ahead).
    margin_s : float
        Extra length of the path ahead, m.
    margin_d : float
        Extra half-width of the path on each side, m.
    """

    horizon: float = 3.0
    dt: float = 0.1
    a_go: float = 2.0
    margin_s: float = 5.0
    margin_d: float = 0.5

    def __post_init__(self) -> None:
        for name in ("horizon", "dt", "a_go", "margin_s", "margin_d"):
            val = getattr(self, name)
            if not np.isfinite(val) or val < 0.0:
                raise ValueError(f"ClearRoadSpec.{name} must be finite and >= 0, got {val!r}")
        if self.dt <= 0.0:
            raise ValueError(f"ClearRoadSpec.dt must be > 0, got {self.dt!r}")

    @property
    def reach(self) -> float:
        """Length of the path ahead of the ego's front, m."""
        return 0.5 * self.a_go * self.horizon**2 + self.margin_s


def road_ahead_clear(
    ego: ArrayLike,
    ego_length: float,
    ego_width: float,
    cars: ArrayLike,
    sizes: ArrayLike,
    reference: ReferenceLine,
    spec: ClearRoadSpec | None = None,
) -> bool:
    """Whether no car enters the ego's path ahead within ``spec.horizon`` (true states).

    Parameters
    ----------
    ego : array_like, shape (4,)
        True ego state ``[p_x, p_y, v, theta]`` (m, m, m/s, rad).
    ego_length, ego_width : float
        Ego footprint, m.
    cars : array_like, shape (n, 4)
        True states of the other cars.
    sizes : array_like, shape (n, 2)
        Their ``[length, width]``, m.
    reference : ReferenceLine
        The ego road's reference line (its Frenet frame).
    spec : ClearRoadSpec, optional

    Returns
    -------
    bool
    """
    cfg = ClearRoadSpec() if spec is None else spec
    x = np.asarray(ego, dtype=float).reshape(4)
    C = np.asarray(cars, dtype=float).reshape(-1, 4)
    S = np.asarray(sizes, dtype=float).reshape(-1, 2)
    if C.shape[0] != S.shape[0]:
        raise ValueError(f"cars ({C.shape[0]}) and sizes ({S.shape[0]}) must have equal length")
    if C.shape[0] == 0:
        return True
    s_e, d_e = (float(z) for z in reference.to_frenet(x[:2]))
    s_lo = s_e - 0.5 * ego_length
    s_hi = s_e + 0.5 * ego_length + cfg.reach
    half_d = 0.5 * ego_width + cfg.margin_d
    t = np.arange(0.0, cfg.horizon + 1e-9, cfg.dt)
    # car centres over time, (n, T, 2), at constant true velocity
    vel = C[:, 2:3] * np.stack((np.cos(C[:, 3]), np.sin(C[:, 3])), axis=-1)
    centres = C[:, None, :2] + t[None, :, None] * vel[:, None, :]
    heading = np.broadcast_to(C[:, 3:4], centres.shape[:2])
    ones = np.ones_like(heading)
    corners = rectangle_corners(
        centres, heading, S[:, 0, None] * ones, S[:, 1, None] * ones
    )  # (n, T, 4, 2)
    s_c, d_c = reference.to_frenet(corners.reshape(-1, 2))
    s_c = np.asarray(s_c).reshape(corners.shape[:3])
    d_c = np.asarray(d_c).reshape(corners.shape[:3])
    meets = (
        (s_c.max(axis=-1) >= s_lo)
        & (s_c.min(axis=-1) <= s_hi)
        & (d_c.max(axis=-1) >= d_e - half_d)
        & (d_c.min(axis=-1) <= d_e + half_d)
    )
    return not bool(np.any(meets))


def stall_runs(
    times: ArrayLike,
    speeds: ArrayLike,
    clear: ArrayLike,
    dt: float,
    min_duration: float = 1.0,
    crawl_speed: float = CRAWL_SPEED,
) -> list[tuple[float, float]]:
    """Intervals ``(t_start, t_end)`` (s) of crawling on a clear road lasting ``min_duration``.

    Parameters
    ----------
    times : array_like, shape (n,)
        Time of each sample, s (uniform spacing ``dt``).
    speeds : array_like, shape (n,)
        True speed at each sample, m/s.
    clear : array_like of bool, shape (n,)
        :func:`road_ahead_clear` at each sample.
    dt : float
        Sample spacing, s; a run of ``n`` samples lasts ``n dt``.
    min_duration : float
        Shortest run reported, s.
    crawl_speed : float
        Speed below which the car crawls, m/s.

    Returns
    -------
    list of (float, float)
        ``t_start`` is the time of the run's first sample minus ``dt``, ``t_end`` that of its
        last (the run covers the steps that ended at those samples).
    """
    t = np.asarray(times, dtype=float).reshape(-1)
    v = np.asarray(speeds, dtype=float).reshape(-1)
    c = np.asarray(clear, dtype=bool).reshape(-1)
    if not (t.shape == v.shape == c.shape):
        raise ValueError("times, speeds and clear must have the same length")
    bad = (v < crawl_speed) & c
    out: list[tuple[float, float]] = []
    i, n = 0, len(bad)
    while i < n:
        if not bad[i]:
            i += 1
            continue
        j = i
        while j + 1 < n and bad[j + 1]:
            j += 1
        if (j - i + 1) * dt >= min_duration - 1e-9:
            out.append((float(t[i]) - dt, float(t[j])))
        i = j + 1
    return out


@dataclass(frozen=True)
class Stall:
    """One clear-road standstill found in a benchmark record."""

    scenario: str
    noise: str
    controller: str
    seed: int
    t_start: float
    t_end: float
    at_end: bool

    @property
    def duration(self) -> float:
        """Length of the standstill, s."""
        return self.t_end - self.t_start


def find_stalls(records: Iterable[dict[str, Any]], min_duration: float = 1.0) -> list[Stall]:
    """Every clear-road standstill of at least ``min_duration`` s in benchmark episode records.

    Each record must carry ``stall_runs`` (a list of ``[t_start, t_end]``, s) and
    ``duration_s`` (the episode's length, s), as :func:`safe_tube_env.evaluation.run_episode`
    writes them. A stall ``at_end`` lasts until the episode's last step.

    Raises
    ------
    KeyError
        A record without ``stall_runs`` (written before the metric existed).
    """
    out: list[Stall] = []
    for r in records:
        end = float(r.get("duration_s", np.inf))
        for t0, t1 in r["stall_runs"]:
            if t1 - t0 >= min_duration - 1e-9:
                out.append(
                    Stall(
                        str(r["scenario"]),
                        str(r["noise"]),
                        str(r["controller"]),
                        int(r["seed"]),
                        float(t0),
                        float(t1),
                        bool(t1 >= end - 1e-6),
                    )
                )
    return out
