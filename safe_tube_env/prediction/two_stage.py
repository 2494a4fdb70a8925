"""The two-stage prediction :func:`predict` (sound reachable sets for the short term,
particles for the long term) and :func:`hold_in_lane`, the planner's view of the cars beside the
ego.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import replace
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import ArrayLike, NDArray

from safe_tube_env.prediction.config import PredictionConfig
from safe_tube_env.prediction.lane_model import lane_heading_bounds, lane_yaw_rate_bounds
from safe_tube_env.prediction.occupancy import Occupancy
from safe_tube_env.prediction.particles import particle_kernel
from safe_tube_env.prediction.reachability import split_polygons_kernel

if TYPE_CHECKING:
    from safe_tube_env.perception import PerceivedObstacle

FloatArray = NDArray[np.float64]

__all__ = ["hold_in_lane", "predict"]


def predict(
    obstacles: Sequence[PerceivedObstacle],
    horizon: float = 4.0,
    dt: float = 0.1,
    config: PredictionConfig | None = None,
) -> Occupancy:
    """Two-stage occupancy prediction of perceived obstacles.

    Parameters
    ----------
    obstacles : sequence of PerceivedObstacle
        Perceived cars (state ``[p_x, p_y, v, theta]``, size, optional lane).
    horizon : float, optional
        Prediction horizon, s; ``K = round(horizon / dt)`` steps.
    dt : float, optional
        Step length, s.
    config : PredictionConfig, optional
        Obstacle model; default :class:`PredictionConfig()`.

    Returns
    -------
    Occupancy
        ``K`` steps and ``n_obstacles * config.splits`` polygons per step (obstacle ``i`` owns
        polygons ``i*m .. i*m + m - 1``); the first ``min(K, round(short_term_horizon / dt))``
        steps are the sound reachable rectangles of :func:`reachable_polygons`, the rest the
        swept long-term particle footprint (repeated on the obstacle's ``m`` slots).
    """
    cfg = PredictionConfig() if config is None else config
    if not np.isfinite(dt) or dt <= 0.0:
        raise ValueError(f"dt must be a positive number of seconds, got {dt!r}")
    if not np.isfinite(horizon) or horizon < 0.0:
        raise ValueError(f"horizon must be a finite number >= 0 s, got {horizon!r}")
    n_steps = round(horizon / dt + 1e-9)
    n_short = min(n_steps, int(np.floor(cfg.short_term_horizon / dt + 1e-9)))
    obs = list(obstacles)
    n = len(obs)
    m = cfg.splits
    polygons = np.empty((n_steps, n * m, 4, 2))  # every entry is written below
    owner = np.repeat(np.arange(n, dtype=np.int64), m)
    times = dt * np.arange(1, n_steps + 1, dtype=np.float64)
    if n > 0 and n_steps > 0:
        states = np.empty((n, 4))
        lengths = np.empty(n)
        widths = np.empty(n)
        lane_first = np.zeros(n, dtype=np.int64)
        lane_count = np.zeros(n, dtype=np.int64)
        tables: list[FloatArray] = []
        rows = 0
        first_row: dict[int, int] = {}  # id(lane) -> its first row in the stacked tables
        for i, o in enumerate(obs):
            states[i] = np.asarray(o.state, dtype=float).reshape(4)
            lengths[i] = float(o.length)
            widths[i] = float(o.width)
            if o.lane is not None:
                table = o.lane.segment_table
                start = first_row.get(id(o.lane))
                if start is None:
                    first_row[id(o.lane)] = start = rows
                    tables.append(table)
                    rows += table.shape[0]
                lane_first[i] = start
                lane_count[i] = table.shape[0]
        chain = np.concatenate(tables) if tables else np.zeros((0, 9))  # writable copy
        if n_short > 0:
            th_lo, th_hi = lane_heading_bounds(obs, cfg)
            split_polygons_kernel(
                states,
                lengths,
                widths,
                n_short,
                float(dt),
                cfg.substeps,
                m,
                cfg.frame == "heading",
                np.asarray(cfg.state_uncertainty, dtype=float),
                th_lo,
                th_hi,
                float(cfg.v_max),
                float(cfg.a_min),
                float(cfg.a_max),
                lane_yaw_rate_bounds(obs, n_short * dt, cfg),
                float(cfg.a_lat_max),
                polygons[:n_short].reshape(n_short, n, m, 4, 2),
            )
        if n_steps > n_short:
            t_long = (dt * np.arange(n_short, n_steps + 1)).astype(np.float64)
            particle_kernel(
                states,
                lengths,
                widths,
                t_long,
                lane_first,
                lane_count,
                chain,
                m,
                polygons[n_short:].reshape(n_steps - n_short, n, m, 4, 2),
            )
    return Occupancy.from_validated(polygons, times, float(dt), n_short, owner)


def hold_in_lane(
    occupancy: Occupancy,
    obstacles: Sequence[PerceivedObstacle],
    which: ArrayLike,
    config: PredictionConfig | None = None,
) -> Occupancy:
    """The occupancy with the short-term sets of the ``which`` cars replaced by their particles.

    The planner's view of a car beside the ego in another lane: the long-term model of
    :func:`predict` (along its lane at its perceived speed, footprint swept over each step) from
    the first step on, instead of the sound reachable sets, which let it swerve across the lane
    marking within the short-term horizon. With those sets a car passing in the next lane left
    no candidate that moves (every one met the set), and a car standing at the start of the
    overtake waited until the passing car was gone. The sound sets stay for IRIS, the MPC and
    the backup check's other cars; keeping to its lane is the other car's duty (RSS's lateral
    responsibility). ``occupancy`` itself is not modified.

    Parameters
    ----------
    occupancy : Occupancy
        From :func:`predict` of ``obstacles`` with ``config``.
    obstacles : sequence of PerceivedObstacle
    which : array_like of bool, shape (n,)
        The cars to hold in their lanes (e.g. :func:`beside_in_other_lane`).
    config : PredictionConfig, optional
        The configuration ``occupancy`` was predicted with.
    """
    cfg = PredictionConfig() if config is None else config
    mask = np.asarray(which, dtype=bool).reshape(-1)
    if mask.shape[0] != len(obstacles):
        raise ValueError(f"which has {mask.shape[0]} entries for {len(obstacles)} obstacles")
    n_short = occupancy.short_term_steps
    idx = np.flatnonzero(mask)
    if idx.size == 0 or n_short == 0:
        return occupancy
    m = cfg.splits
    held = predict(
        [obstacles[int(i)] for i in idx],
        occupancy.n_steps * occupancy.dt,
        occupancy.dt,
        replace(cfg, short_term_horizon=0.0),
    )
    polygons = occupancy.polygons.copy()
    cols = (idx[:, None] * m + np.arange(m)[None, :]).reshape(-1)
    polygons[:n_short, cols] = held.polygons[:n_short]
    owner = occupancy.owner
    assert owner is not None  # set by Occupancy.__post_init__
    return Occupancy.from_validated(polygons, occupancy.times, occupancy.dt, n_short, owner)
