"""The MPC's reference, its tube's extent, and the IRIS free region (DESIGN §3-§4).

* :func:`reference`: a trajectory resampled at the MPC's grid, its heading made reachable;
* :func:`nominal_heading_state`: the perceived state with its heading moved toward the road's,
  inside the tube (the start of the plan and of the reference);
* :func:`footprint_points`, :func:`tube_corners`: the points the MPC's footprint constraints
  need inside the region;
* :func:`iris_region`: IRIS around the perceived ego, clear of the predicted occupancy and the
  off-road area, with the MPC steps each face constrains; :func:`continuation_region`: the
  region of the continuation of the last accepted solve.
"""

from __future__ import annotations

from typing import Any

import numba
import numpy as np
from numpy.typing import NDArray

from safe_tube_env.control.mpc import NominalMPC, TubeMPC, TubeSet, tube_bounds
from safe_tube_env.geometry import HPolytope, iris
from safe_tube_env.geometry.shapes import rectangle_corners
from safe_tube_env.geometry.windowed_region import time_windowed_faces
from safe_tube_env.learning import DisturbanceBound
from safe_tube_env.perception import Perception
from safe_tube_env.prediction import Occupancy
from safe_tube_env.shield.types import FreeRegion, Setup

FloatArray = NDArray[np.float64]
MPC = TubeMPC | NominalMPC

__all__ = [
    "OffroadCache",
    "continuation_region",
    "footprint_points",
    "iris_region",
    "nominal_heading_state",
    "reference",
    "resample_reference",
    "tube",
    "tube_corners",
]


@numba.njit(cache=True, nogil=True)
def resample_reference(
    traj_t: FloatArray, traj_x: FloatArray, theta0: float, dt: float, N: int, turn_rate: float
) -> FloatArray:
    """Body of :func:`reference`: ``(N + 1, 4)`` samples at ``0, dt, .., N dt``.

    Positions and speed are interpolated linearly (held at both ends); the heading is
    unwrapped along the trajectory, shifted by a multiple of 2 pi to start near ``theta0``
    (rad), interpolated, and then rate-limited to ``max(v_k, 0) dt turn_rate`` per step from
    ``theta0`` (``turn_rate = tan(0.8 delta_max) / L``, 1/m).
    """
    n = traj_t.shape[0]
    th = np.empty(n)
    th[0] = traj_x[0, 3]
    for i in range(1, n):  # np.unwrap
        d = traj_x[i, 3] - traj_x[i - 1, 3]
        dm = (d + np.pi) % (2.0 * np.pi) - np.pi
        if dm == -np.pi and d > 0.0:
            dm = np.pi
        th[i] = th[i - 1] + (dm if abs(d) >= np.pi else d)
    shift = 2.0 * np.pi * np.round((theta0 - th[0]) / (2.0 * np.pi))
    out = np.empty((N + 1, 4))
    tk = dt * np.arange(N + 1)
    for j in range(3):
        out[:, j] = np.interp(tk, traj_t, traj_x[:, j])
    target = np.interp(tk, traj_t, th) + shift
    out[0, 3] = theta0
    for k in range(1, N + 1):
        lim = max(out[k - 1, 2], 0.0) * dt * turn_rate
        out[k, 3] = out[k - 1, 3] + min(max(target[k] - out[k - 1, 3], -lim), lim)
    return out


def reference(setup: Setup, traj_t: FloatArray, traj_x: FloatArray, x: FloatArray) -> FloatArray:
    """Resample a trajectory at the MPC grid ``0, dt, ..., N dt``, shape (N + 1, 4).

    ``traj_t`` (n,) are times relative to the perception, s; ``traj_x`` (n, 4) the states. The
    reference heading is made kinematically reachable: it starts at the heading ``x[3]`` (the
    nominal heading estimate, :func:`nominal_heading_state`) and turns toward the trajectory's
    heading by at most the yaw step the bicycle can make, ``v_k dt tan(0.8 delta_max) / L``. At
    speed this changes nothing; near standstill a Frenet plan's heading (``atan(d_dot /
    s_dot)``) is not a motion the car can follow.
    """
    return resample_reference(
        np.ascontiguousarray(traj_t, dtype=np.float64),
        np.ascontiguousarray(traj_x, dtype=np.float64),
        float(x[3]),
        setup.dt,
        setup.mpc.horizon,
        np.tan(0.8 * float(setup.u_high[1])) / setup.model.wheelbase,
    )


def tube(
    setup: Setup, mpc: MPC, v_ref: float, theta_ref: float, W: DisturbanceBound
) -> TubeSet | None:
    """The (cached) tube the MPC uses for this reference and W; ``None`` if there is none.

    ``v_ref`` in m/s, ``theta_ref`` in rad. The nominal filter gets its zero tube (``W`` is
    not used).
    """
    try:
        return mpc.tube(v_ref, theta_ref, W if setup.config.robust else None)
    except ValueError:
        return None


def start_tube(setup: Setup, mpc: MPC, x_ref: FloatArray, W: DisturbanceBound) -> TubeSet:
    """The tube at the reference's start, or the zero tube when there is none for ``W``."""
    ts = tube(setup, mpc, float(x_ref[0, 2]), float(x_ref[0, 3]), W)
    if ts is None:  # no RPI tube for this W: the MPC falls back anyway
        ts = mpc.tube(float(x_ref[0, 2]), float(x_ref[0, 3]), None)
    return ts


def nominal_heading_state(
    setup: Setup,
    perception: Perception,
    x: FloatArray,
    mpc: MPC,
    W: DisturbanceBound,
    heading: float | None = None,
) -> tuple[FloatArray, float]:
    """The perceived state with its heading moved toward the road's, inside the tube.

    ``heading`` (rad) replaces the road's heading as the target: the heading of the Frenet plan
    the car is following, at the current time. Mid-lane-change that heading is the road's plus
    ``atan(d_dot / s_dot)``: moving the nominal start to the road's heading there would tell the
    MPC that the car drives parallel to the road, and its feedback ``K (x - xbar)`` would steer
    the true heading back to the road's at every step.

    The robust MPC needs ``x - xbar_0 in Z`` and ``|theta_bar_0 - theta_ref_0| <= h``, so any
    start heading ``theta_ref_0`` with ``theta_ref_0 - theta_hat`` in ``[-(c + g) - h,
    -(c - g) + h]`` (``c ± g`` the heading range of ``Z``) is consistent with the tube; the plan
    and the reference start at the one nearest the road's heading ``theta_road(s)`` (5 mrad
    inside the interval). Two reasons not to start at the perceived heading: the footprint
    constraint sweeps ``theta_ref ± (h + g + N_theta)``, which swings the rear corners of a car
    standing near its lane's outer marking with its nose toward the lane centre off the road;
    and a perception heading bias makes ``Z`` off-centre in heading, so that the interval can
    miss the perceived heading itself.

    Parameters
    ----------
    setup : Setup
    perception : Perception
    x : ndarray, shape (4,)
        The perceived state ``[p_x, p_y, v, theta]``.
    mpc : TubeMPC or NominalMPC
    W : DisturbanceBound
    heading : float or None
        Target heading, rad; ``None``: the road's at the car.

    Returns
    -------
    x_nom : ndarray, shape (4,)
        ``x`` with the shifted heading (``x`` itself for the nominal filter, or when the road's
        heading is the nearest).
    heading_bias : float
        The heading centre ``c`` of this step's tube ``Z``, rad (0 for the nominal filter or
        without a tube); braking in lane steers on ``theta_hat - c``.
    """
    if not setup.config.robust or setup.mpc.nominal_heading_error is None:
        return x, 0.0
    ts = tube(setup, mpc, max(float(x[2]), 0.0), float(x[3]), W)
    if ts is None:  # no tube for this W: the MPC falls back anyway
        return x, 0.0
    c = float(ts.Z_local.center[3])
    G = ts.Z_local.generators
    g = float(np.abs(G[3]).sum()) if G.shape[1] else 0.0
    h = float(setup.mpc.nominal_heading_error)
    lo, hi = -(c + g) - h, -(c - g) + h
    if hi < lo:
        return x, c
    ref = perception.road.reference
    if heading is None:
        s, _ = ref.to_frenet(x[:2])
        th_road = float(ref.evaluate(float(s))[2])
    else:
        th_road = float(heading)
    to_road = float(np.angle(np.exp(1j * (th_road - float(x[3])))))
    eps = min(0.005, 0.5 * (hi - lo))
    shift = min(max(to_road, lo + eps), hi - eps)
    if shift == to_road and abs(to_road) < 1e-12:
        return x, c
    out = x.copy()
    out[3] += shift
    return out, c


def plan_footprint(
    setup: Setup,
    perception: Perception,
    mpc: MPC,
    x: FloatArray,
    W: DisturbanceBound,
    margin: float,
) -> tuple[float, float]:
    """Length and width of the footprint the planner checks, m.

    The footprint grown by ``margin`` (m) on each side and, with
    :attr:`ShieldConfig.plan_tube_margins`, by what the tube MPC's footprint constraint will
    add: the tube's position extent and the sweep of the car's rectangle over the constraint's
    heading range ``theta_ref ± spread``
    (:func:`~safe_tube_env.control.mpc.tighten_constraints`),
    ``L/2 sin(spread) + W/2 (cos(spread) - 1)`` sideways and
    ``W/2 sin(spread) + L/2 (cos(spread) - 1)`` lengthwise. A plan checked with a smaller
    footprint than the MPC's can pass a car closer than the MPC can certify.
    """
    length = perception.ego_length + 2.0 * margin
    width = perception.ego_width + 2.0 * margin
    if not setup.config.plan_tube_margins:
        return length, width
    ts = tube(setup, mpc, max(float(x[2]), 0.0), float(x[3]), W)
    if ts is None:
        return length, width
    _, _, spread_lo, spread_hi = tube_bounds(ts.Z_local.center, ts.Z_local.generators, setup.mpc)
    phi = min(max(spread_lo, spread_hi), 0.5 * np.pi)
    half_l, half_w = 0.5 * perception.ego_length, 0.5 * perception.ego_width
    lat = half_l * np.sin(phi) + half_w * (np.cos(phi) - 1.0)
    lon = half_w * np.sin(phi) + half_l * (np.cos(phi) - 1.0)
    lo, hi = ts.Z_local.box_hull()
    z_lon = float(max(abs(lo[0]), abs(hi[0])))
    z_lat = float(max(abs(lo[1]), abs(hi[1])))
    return length + 2.0 * (max(lon, 0.0) + z_lon), width + 2.0 * (max(lat, 0.0) + z_lat)


def tube_corners(
    setup: Setup, perception: Perception, ts: TubeSet, center: FloatArray, theta: float
) -> FloatArray:
    """Footprint corners of the tube's cross-section around a nominal pose, (2, 4, 2), m.

    ``center`` (2,) is the nominal position, m, and ``theta`` its heading, rad. At both extreme
    headings ``theta - spread_lo`` and ``theta + spread_hi``, each corner is moved outward by the
    N box and by the tube's position box (rotated to ``theta``) and by the tube's centre: the
    corners of every footprint the MPC's constraint at that pose covers, per axis.
    """
    cfg = setup.mpc
    Zc, Zg = ts.Z_local.center, ts.Z_local.generators
    _, _, spread_lo, spread_hi = tube_bounds(Zc, Zg, cfg)
    pe = np.asarray(cfg.perception_error, dtype=float)
    p = np.asarray(center, dtype=float)
    corners = rectangle_corners(
        np.broadcast_to(p, (2, 2)),
        np.array([theta - spread_lo, theta + spread_hi]),
        perception.ego_length,
        perception.ego_width,
    )
    c, s = np.cos(theta), np.sin(theta)
    R = np.array([[c, -s], [s, c]])
    z_c = R @ Zc[:2]
    z_r = np.abs(R @ Zg[:2]).sum(axis=1) if Zg.shape[1] else np.zeros(2)
    return corners + np.sign(corners - p) * (pe + z_r) + z_c


def footprint_points(
    setup: Setup, perception: Perception, mpc: MPC, x_ref: FloatArray, W: DisturbanceBound
) -> FloatArray:
    """Points the MPC's footprint constraints need inside the region, (12, 2), m.

    The robust MPC constrains the footprint, grown by the perception error N, of every state in
    ``xbar_k + Z`` at headings in ``[theta_ref_k - spread_lo, theta_ref_k + spread_hi]``
    (:func:`~safe_tube_env.control.mpc.tighten_constraints`).

    * Step 0 (8 points): the perceived state is one of the states of ``xbar_0 + Z``, so the
      footprint corners at the perceived position at both extreme headings, each moved by the
      vertex of the N box that points outward, must lie in ``X_c``, or the QP is infeasible from
      its first step (a necessary condition).
    * Step N (4 points): the front corners of the reference's last pose at both extreme
      headings, moved outward by the N box and the tube's position box (rotated to the reference
      heading): else the separating line of a car ahead in the next lane may cut diagonally
      through the ego's own lane within the horizon.

    IRIS keeps them as required points after the reference points (in this order: a point that
    conflicts with an obstacle is dropped with the ones after it).
    """
    cfg = setup.mpc
    ts = start_tube(setup, mpc, x_ref, W)
    _, _, spread_lo, spread_hi = tube_bounds(ts.Z_local.center, ts.Z_local.generators, cfg)
    pe = np.asarray(cfg.perception_error, dtype=float)
    x0 = np.asarray(perception.ego[:2], dtype=float)
    th0 = float(x_ref[0, 3])
    start = rectangle_corners(
        np.broadcast_to(x0, (2, 2)),
        np.array([th0 - spread_lo, th0 + spread_hi]),
        perception.ego_length,
        perception.ego_width,
    ).reshape(-1, 2)
    out0 = start - x0
    start = x0 + out0 + np.sign(out0) * pe
    # step N: the front corners (rectangle_corners lists front-right, front-left first)
    N = cfg.horizon
    end = tube_corners(setup, perception, ts, x_ref[N, :2], float(x_ref[N, 3]))[:, :2]
    return np.concatenate((start, end.reshape(-1, 2)))


class OffroadCache:
    """Off-road quadrilaterals of one road, in 8 m pieces, built on first use."""

    def __init__(self) -> None:
        self._cached: tuple[Any, FloatArray, list[FloatArray], float] | None = None

    def pieces(self, road: Any, s0: float, s1: float, iris_range: float) -> list[FloatArray]:
        """Off-road quadrilaterals of ``road`` meeting the arc-length interval ``[s0, s1]`` (m)."""
        ds = 8.0
        cached = self._cached
        if cached is None or cached[0] is not road:
            lo = -50.0
            hi = road.reference.length + 50.0 + iris_range
            quads = road.offroad_polygons(lo, hi, ds=ds, depth=10.0)
            n = len(quads) // 2
            starts = np.linspace(lo, hi, n + 1)[:-1]
            cached = (road, np.concatenate((starts, starts)), quads, (hi - lo) / n)
            self._cached = cached
        _, starts, quads, step = cached
        keep = np.flatnonzero((starts <= s1) & (starts + step >= s0))
        return [quads[i] for i in keep]


def iris_time_edges(setup: Setup) -> FloatArray:
    """Edges ``0 = e_0 < ... < e_W = N dt`` of the IRIS obstacles' time windows, s."""
    T = setup.mpc.horizon * setup.dt
    inner = [t for t in setup.config.iris_windows if t < T - 1e-6]
    return np.array([0.0, *inner, T])


def iris_region(
    setup: Setup,
    perception: Perception,
    occ: Occupancy,
    required: FloatArray,
    offroad_cache: OffroadCache,
) -> tuple[FreeRegion, str]:
    """IRIS around the perceived ego, with the MPC steps each face constrains (DESIGN §3).

    The obstacles are the off-road pieces (time-invariant) and, per car and per time window
    ``[e_w, e_{w+1}]`` of :func:`iris_time_edges`, the convex hull of the car's predicted sets
    over the window (sound: the union of the sets of the prediction steps meeting the window
    bounds the car over it). IRIS makes one region ``P`` clear of all of them; ``required``
    (k, 2) are the points (m) it keeps inside.

    The MPC's step ``k`` (time ``t_k = k dt``) needs a region clear of the cars over its
    sampling interval ``I_k = [t_k - dt, t_k + dt] ∩ [0, N dt]`` (the footprints between two
    samples lie in the convex hull of theirs): the car pieces whose window overlaps ``I_k`` with
    positive length, and the off-road pieces.
    :func:`~safe_tube_env.geometry.windowed_region.time_windowed_faces` gives each face the steps
    it constrains, so that every step's region contains ``P`` and is clear of the obstacles
    relevant at that step. A faster car behind in the next lane, whose sets at the end of the
    horizon reach the ego's current position, then constrains only the late steps. With a single
    window (``iris_windows = ()``) the region is ``P`` at every step.

    Returns
    -------
    region : FreeRegion
    status : str
        IRIS's status (``"ok"`` or why a required point was dropped).

    Raises
    ------
    ValueError
        When the seed (the perceived ego position) lies in an obstacle.
    """
    x = perception.ego
    N = setup.mpc.horizon
    dt = setup.dt
    edges = iris_time_edges(setup)
    cars: list[FloatArray] = []
    windows: list[int] = []
    for w in range(len(edges) - 1):
        # sets of the prediction steps meeting the open window (a step ending at e_w bounds
        # the car up to e_w only, and the next step covers e_w as well)
        lo, hi = edges[w], edges[w + 1]
        shrink = min(1e-6, 0.25 * (hi - lo))
        for h in occ.obstacle_hulls(lo + shrink, hi - shrink):
            if len(h) >= 3:
                cars.append(h)
                windows.append(w)
    s_ego, _ = perception.road.reference.to_frenet(x[:2])
    R = setup.config.iris_range
    offroad = offroad_cache.pieces(perception.road, float(s_ego) - 20.0, float(s_ego) + R, R)
    domain = HPolytope.from_box(x[:2] - R, x[:2] + R)
    region = iris(
        cars + offroad, x[:2], domain, required_points=required, options=setup.config.iris
    )
    if len(edges) == 2:
        return FreeRegion.everywhere(region.polytope, N), region.status
    # step k avoids the cars' sets over I_k = [t_k - dt, t_k + dt] ∩ [0, N dt]: the windows
    # that overlap it with positive length (the sets of a window cover its ends)
    t = dt * np.arange(N + 1)
    i_lo, i_hi = np.maximum(t - dt, 0.0), np.minimum(t + dt, N * dt)
    overlap = np.minimum(i_hi[:, None], edges[None, 1:]) - np.maximum(
        i_lo[:, None], edges[None, :-1]
    )
    relevance = (overlap > 1e-9)[:, np.asarray(windows, dtype=np.intp)]
    faces, face_steps = time_windowed_faces(
        region.polytope, domain, cars, relevance, offroad, vertices=region.vertices
    )
    return FreeRegion(faces, face_steps), region.status


def continuation_region(old: FreeRegion, region: FreeRegion, horizon: int) -> FreeRegion:
    """The previous region's faces for the steps it covered, ``region``'s for the last step.

    Step ``k < N`` of the continuation is step ``k + 1`` of the previous solve (the same
    absolute time), whose faces were built from a sound prediction of that time; the new last
    step ``N = horizon`` is covered by this step's region (its step-``N`` faces).
    """
    N = horizon
    f_old, f_new = old.polytope.n_constraints, region.polytope.n_constraints
    steps = np.zeros((N + 1, f_old + f_new), dtype=bool)
    steps[:N, :f_old] = old.face_steps[1:]
    steps[N, f_old:] = region.face_steps[N]
    poly = HPolytope(
        np.vstack((old.polytope.A, region.polytope.A)),
        np.concatenate((old.polytope.b, region.polytope.b)),
    )
    return FreeRegion(poly, steps)
