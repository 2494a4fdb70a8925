"""Faults of the perception: bad or missing obstacles and a bad ego state (DESIGN §2, §5).

The filter reads only the perception, so a fault there is handled as a decision of the step
(status ``fault``), never as an exception:

* an obstacle whose perceived state is not finite is dropped; an obstacle that drops out of the
  perception while it should be seen (well inside the perception's ``sensor_range``, or on a step
  that also has a non-finite obstacle) is taken as occluded. Either is replaced by its last good
  perception (:class:`~safe_tube_env.shield.state.ObstacleTrack`) for up to ``fault_hold`` s,
  with its reachable set grown over the gap: the prediction from the last good perception over
  the gap and the horizon, of which the part after the gap is kept (:func:`held_occupancy`);
* a non-finite ego state: the filter brakes in lane from the last good estimate (the last state
  it used, moved by the nominal model under the input applied since, :func:`ego_estimate`).

Obstacles carry no identity in the perception; a held obstacle is matched to the perceived ones
by its size and its predicted position (:func:`track_obstacles`).
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
from numpy.typing import NDArray

from safe_tube_env.perception import PerceivedObstacle, Perception
from safe_tube_env.prediction import Occupancy, predict
from safe_tube_env.shield.state import ObstacleTrack, ShieldState
from safe_tube_env.shield.types import Setup

FloatArray = NDArray[np.float64]

__all__ = ["ObstacleCheck", "ego_estimate", "held_occupancy", "track_obstacles"]

RANGE_MARGIN = 5.0
"""A car that vanishes farther than ``sensor_range - RANGE_MARGIN`` (m) from the ego has left
the perception's range (it moves at most about 2 m relative to the ego per step); nearer, it is
occluded."""


@dataclass(frozen=True)
class ObstacleCheck:
    """The obstacles a step runs on, after the fault checks.

    Attributes
    ----------
    perception : Perception
        The perception with the non-finite obstacles dropped and the held ones appended (at their
        last good state moved along their heading by the gap); the input perception itself when
        nothing was dropped or held.
    fresh : tuple of PerceivedObstacle
        The finite perceived obstacles (the first ones of ``perception.obstacles``).
    held : tuple of ObstacleTrack
        The obstacles replaced by their last good perception (the last ones).
    n_bad : int
        Non-finite obstacles dropped.
    tracks : tuple of ObstacleTrack
        The memory for the next step: the fresh obstacles now, the held ones as they were.
    reason : str
        The fault, empty when there is none.
    """

    perception: Perception
    fresh: tuple[PerceivedObstacle, ...]
    held: tuple[ObstacleTrack, ...]
    n_bad: int
    tracks: tuple[ObstacleTrack, ...]
    reason: str


def _moved(track: ObstacleTrack, gap: float) -> FloatArray:
    """The track's last good state moved along its heading at its speed for ``gap`` s, (4,)."""
    x = np.array(track.obstacle.state, dtype=float)
    v = max(float(x[2]), 0.0)
    x[0] += v * gap * np.cos(x[3])
    x[1] += v * gap * np.sin(x[3])
    return x


def _gate(setup: Setup, track: ObstacleTrack, gap: float) -> float:
    """Largest distance (m) between a track's moved state and its perception after ``gap`` s.

    Twice the position error (each perception is off by up to it), the speed error and the
    acceleration over the gap, and the sideways spread of the heading error and the yaw rate
    over the gap, plus 1 m.
    """
    pc = setup.prediction
    e_p = float(np.hypot(*pc.state_uncertainty[:2]))
    e_v, e_th = float(pc.state_uncertainty[2]), float(pc.state_uncertainty[3])
    a = max(abs(pc.a_min), abs(pc.a_max))
    v = max(float(track.obstacle.state[2]), 0.0) + e_v
    return 1.0 + 2.0 * e_p + e_v * gap + 0.5 * a * gap * gap + v * gap * (e_th + pc.omega_max * gap)


def track_obstacles(
    setup: Setup, perception: Perception, tracks: tuple[ObstacleTrack, ...]
) -> ObstacleCheck:
    """Match the perceived obstacles to the last good ones; drop bad ones, hold missing ones.

    Each track (the last good perception of an obstacle, at time ``t_0``) is matched to the
    nearest finite perceived obstacle of the same size within :func:`_gate` of its state moved
    over the gap ``t - t_0``, nearest pairs first. An unmatched track is held (replaced by its
    last good perception) while the gap is at most ``fault_hold`` and either the step has a
    non-finite obstacle or the track's moved position is within ``sensor_range - RANGE_MARGIN``
    of the ego; otherwise it is forgotten (it left the perception's range).
    """
    now = float(perception.time)
    obstacles = perception.obstacles
    fresh = tuple(o for o in obstacles if bool(np.all(np.isfinite(o.state))))
    n_bad = len(obstacles) - len(fresh)
    matched: set[int] = set()
    used: set[int] = set()
    if tracks and fresh:
        pairs: list[tuple[float, int, int]] = []
        for i, tr in enumerate(tracks):
            gap = now - tr.time
            p = _moved(tr, gap)[:2]
            gate = _gate(setup, tr, gap)
            for j, o in enumerate(fresh):
                if (o.length, o.width) != (tr.obstacle.length, tr.obstacle.width):
                    continue
                d = float(np.hypot(*(np.asarray(o.state[:2], dtype=float) - p)))
                if d <= gate:
                    pairs.append((d, i, j))
        for _, i, j in sorted(pairs):
            if i not in matched and j not in used:
                matched.add(i)
                used.add(j)
    hold = setup.config.fault_hold
    sensor_range = perception.sensor_range
    ego = np.asarray(perception.ego[:2], dtype=float)
    held: list[ObstacleTrack] = []
    for i, tr in enumerate(tracks):
        if i in matched:
            continue
        gap = now - tr.time
        if gap > hold + 1e-9:
            continue
        inside = (
            sensor_range is not None
            and float(np.hypot(*(_moved(tr, gap)[:2] - ego))) <= float(sensor_range) - RANGE_MARGIN
        )
        if n_bad > 0 or inside:
            held.append(tr)
    new_tracks = tuple(ObstacleTrack(o, now) for o in fresh) + tuple(held)
    if not held and n_bad == 0:
        return ObstacleCheck(perception, fresh, (), 0, new_tracks, "")
    moved = tuple(
        PerceivedObstacle(
            _moved(tr, now - tr.time), tr.obstacle.length, tr.obstacle.width, tr.obstacle.lane
        )
        for tr in held
    )
    parts = []
    if n_bad:
        parts.append(f"{n_bad} obstacle state(s) not finite, dropped")
    if held:
        gaps = ", ".join(f"{now - tr.time:.2f}" for tr in held)
        parts.append(
            f"{len(held)} obstacle(s) replaced by the last good perception ({gaps} s ago), "
            "reachable set grown over the gap"
        )
    used_perception = replace(perception, obstacles=fresh + moved)
    return ObstacleCheck(used_perception, fresh, tuple(held), n_bad, new_tracks, "; ".join(parts))


def _cover(a: FloatArray, b: FloatArray) -> FloatArray:
    """A rectangle (4, 2), CCW, containing the quadrilaterals ``a`` and ``b`` (4, 2), m.

    It is aligned with ``a``'s first edge (``a`` itself when ``b`` lies inside ``a``'s box).
    """
    edge = a[1] - a[0]
    n = float(np.hypot(*edge))
    u = edge / n if n > 1e-12 else np.array([1.0, 0.0])
    w = np.array([-u[1], u[0]])
    pts = np.concatenate((a, b))
    pu, pw = pts @ u, pts @ w
    lo_u, hi_u, lo_w, hi_w = pu.min(), pu.max(), pw.min(), pw.max()
    return np.array(
        [
            lo_u * u + lo_w * w,
            hi_u * u + lo_w * w,
            hi_u * u + hi_w * w,
            lo_u * u + hi_w * w,
        ]
    )


def held_occupancy(
    setup: Setup, occ: Occupancy, held: tuple[ObstacleTrack, ...], now: float
) -> Occupancy:
    """``occ`` (the fresh obstacles') with the held obstacles' grown sets appended.

    A held obstacle last perceived at ``t_0`` is predicted from that perception over the gap
    ``g = now - t_0`` and the horizon, with the sound short-term stage lengthened by the gap
    (``short_term_horizon + g``, rounded up to the step): its sets over ``[g + k dt, g + (k + 1)
    dt]`` after ``t_0`` are the ones of step ``k`` after ``now``: the reachable set from the last
    good perception, grown over the gap. When ``g`` is not a whole number of steps the two
    prediction steps that cover the interval are merged (a rectangle holding both polygons of
    each heading subset). The held obstacles get the owner indices after ``occ``'s.
    """
    if not held:
        return occ
    dt_p = occ.dt
    K = occ.n_steps
    m = setup.prediction.splits
    blocks: list[FloatArray] = []
    order: list[int] = []
    gaps = np.array([now - tr.time for tr in held])
    for g in np.unique(np.round(gaps, 9)):
        group = [i for i, gi in enumerate(gaps) if abs(gi - g) <= 1e-9]
        q = int(np.floor(g / dt_p + 1e-9))
        partial = g - q * dt_p > 1e-9
        cfg = replace(
            setup.prediction,
            short_term_horizon=setup.prediction.short_term_horizon + (q + 2) * dt_p,
        )
        grown = predict([held[i].obstacle for i in group], (K + q + 2) * dt_p, dt_p, cfg)
        poly = grown.polygons[q : q + K].copy()
        if partial:
            nxt = grown.polygons[q + 1 : q + 1 + K]
            for k in range(K):
                for p in range(poly.shape[1]):
                    poly[k, p] = _cover(poly[k, p], nxt[k, p])
        blocks.append(poly)
        order.extend(group)
    polygons = np.concatenate(blocks, axis=1)
    # the held obstacles in their order in the perception (``held``), m slots each
    rank = np.argsort(np.asarray(order))
    polygons = polygons.reshape(K, len(held), m, 4, 2)[:, rank].reshape(K, len(held) * m, 4, 2)
    n_fresh = occ.n_obstacles
    owner = np.concatenate(
        (np.asarray(occ.owner), np.repeat(np.arange(len(held), dtype=np.int64) + n_fresh, m))
    )
    return Occupancy(
        polygons=np.concatenate((occ.polygons, polygons), axis=1),
        times=occ.times,
        dt=occ.dt,
        short_term_steps=occ.short_term_steps,
        owner=owner,
    )


def ego_estimate(setup: Setup, state: ShieldState) -> FloatArray | None:
    """The last good ego estimate moved one step, (4,), or ``None`` without one.

    The last state the filter used (perceived, or estimated on an earlier fault) moved by the
    nominal model under the input applied there; the speed is not negative.
    """
    if state.ego is None:
        return None
    u = np.zeros(2) if state.prev_u is None else state.prev_u
    x = setup.model.step(state.ego, u, setup.dt)
    x[2] = max(float(x[2]), 0.0)
    return np.asarray(x, dtype=float)
