"""Two-stage prediction of the other cars' occupancy (the paper's prediction module, DESIGN §5).

Stage 1, short term (default the first 0.5 s): a **sound** over-approximation of every obstacle's
reachable occupancy, ``PredictionConfig.splits`` rectangles per obstacle and time step (one per
subset of the reachable headings, default 6; ``splits=1, frame="axis"`` is one axis-aligned box).
Stage 2, long term (up to the planning horizon): one nominal particle per obstacle (lane following
or constant velocity) with its footprint. Both are stored as 4-vertex convex polygons in one
:class:`Occupancy`, which also gives one convex hull per obstacle over a time window
(:meth:`Occupancy.obstacle_hulls`, for IRIS).

Time convention
---------------
Steps are ``k = 1..K`` with ``t_k = k dt`` (``t_0 = 0`` is the perception time). The polygon of
step ``k`` covers the whole closed interval ``[t_{k-1}, t_k]`` of continuous time: the union of the
polygons of the steps ``k0..k1`` bounds the obstacle over ``[t_{k0-1}, t_{k1}]``.

Obstacle model of the short-term stage
--------------------------------------
A unicycle for the footprint centre ``p``, with speed ``v``, heading ``theta``:

.. math::

    \\dot p = v (\\cos\\theta, \\sin\\theta), \\quad \\dot v = a, \\quad \\dot\\theta = \\omega,

with any measurable controls ``a(t) in [a_min, a_max]``, ``v(t) in [0, v_cap]`` (``v_cap =
max(v_max, v0_hi)``: the speed saturates, a car never reverses) and ``|omega(t)| <=
min(omega_max, a_lat_max / v(t))`` (yaw-rate bound and lateral-acceleration bound
``|v omega| <= a_lat_max``). It contains the kinematic bicycle with bounded steering (whose yaw rate
is ``v tan(delta) / L``) whenever ``omega_max >= v tan(delta_max) / L`` at the speeds concerned and
``a_lat_max`` bounds its lateral acceleration. The initial state is any point of the perceived
state plus/minus :attr:`PredictionConfig.state_uncertainty` (the sensor's stated accuracy); with
:attr:`PredictionConfig.lane_heading_error`, a car matched to a lane starts with a heading within
that bound of its lane's (:func:`lane_heading_bounds`).

Reachable-set bound (sound in continuous time)
----------------------------------------------
* Speed: the reachable speeds at time ``t`` are exactly
  ``V(t) = [max(0, v0_lo + a_min t), min(v_cap, v0_hi + a_max t)]`` (1-D and monotone).
* Heading: ``Th(t) = [theta0_lo - Omega(t), theta0_hi + Omega(t)]`` with
  ``Omega(t) = int_0^t min(omega_max, a_lat_max / v_lo(tau)) dtau`` (sound because
  ``v(tau) >= v_lo(tau)``; ``v_lo`` decreases, so the integrand increases and the right-endpoint
  rule over sub-steps bounds the integral from above).
* Position: over a sub-step ``[tau_j, tau_{j+1}]`` every velocity vector lies in
  ``{v (cos th, sin th) : v in V(tau_{j+1}) hull, th in Th(tau_{j+1})}`` (both intervals only
  widen with time). The exact extreme of ``v cos th`` (and ``v sin th``) over that product set is
  taken (exact interval cosine, linear in ``v``) and integrated, giving bounds on ``x(tau)`` for
  every ``tau`` in the sub-step (the min/max of the bounds at both ends, since they are affine in
  ``tau``).
* Footprint: the exact axis-aligned extent of the ``length x width`` rectangle over the heading
  interval, ``max_th (L/2 |cos th| + W/2 |sin th|)`` (and the same for ``y``), from the four
  phase-shifted cosines ``R cos(th - phi_s)``. It is added (Minkowski sum) to the centre bounds.

The box of step ``k`` is the union over its sub-steps (:func:`reachable_boxes`). Its looseness
is the decoupling of the centre bounds from the heading at which they are reached, and the
sub-step discretization.

Heading splits (the default occupancy, :func:`reachable_polygons`): the trajectories are
partitioned by their heading at the middle of each step into ``m`` equal heading sub-intervals;
for each subset the heading is also bounded backward and forward from that time (the yaw rate is
bounded), and the same exact interval bounds are taken in the subset's own frame (rotated by the
middle of its heading sub-interval), footprint included. Each subset gets a rectangle; the union
is sound, and each trajectory stays in its subset's rectangle over the whole step interval. Most
of the single box's excess is the spread of headings (a fan of rotated footprints inside one
axis-aligned box); the split follows the fan. Tightness at 0.5 s for a car at 10 m/s with the
default noise, union area over the area of the hull of 10^4 sampled trajectories' footprints
(``benchmarks/prediction_soundness.py``): single box 1.41 (0°) / 1.96 (45°), default 6 splits
about 1.11 / 1.13.

Long-term stage
---------------
One particle per obstacle: with a lane, it is projected onto the lane (Frenet ``s0, d0``) and moves
along it at its perceived speed keeping ``d0``, with the lane's heading; without a lane, it moves at
constant velocity. The polygon of step ``k`` is the footprint swept over ``[t_{k-1}, t_k]``: the
rectangle of width ``W`` and length ``L + |p(t_k) - p(t_{k-1})|`` centred at the chord midpoint,
along the chord (exact for straight motion). This stage is a nominal prediction, not a guarantee.

References: the paper's two-stage prediction (reachable sets for the short term, particles for the
long term); Althoff & Dolan (2014) for set-based occupancy prediction.

numpy, with the short-term bound and the hulls compiled by numba; imports no gymnasium.

Modules
-------
* :mod:`~safe_tube_env.prediction.config`: :class:`PredictionConfig`;
* :mod:`~safe_tube_env.prediction.reachability`: the sound short-term stage;
* :mod:`~safe_tube_env.prediction.lane_model`: lane heading and yaw-rate bounds, cars beside;
* :mod:`~safe_tube_env.prediction.particles`: the long-term particles, sampled trajectories;
* :mod:`~safe_tube_env.prediction.occupancy`: :class:`Occupancy` and its hulls;
* :mod:`~safe_tube_env.prediction.two_stage`: :func:`predict`, :func:`hold_in_lane`.
"""

from __future__ import annotations

from safe_tube_env.prediction.config import PredictionConfig
from safe_tube_env.prediction.lane_model import (
    beside_in_other_lane,
    lane_heading_bounds,
    lane_yaw_rate_bounds,
)
from safe_tube_env.prediction.occupancy import Occupancy
from safe_tube_env.prediction.particles import sample_obstacle_model
from safe_tube_env.prediction.reachability import (
    footprint_extent,
    interval_cos,
    reachable_boxes,
    reachable_polygons,
)
from safe_tube_env.prediction.two_stage import hold_in_lane, predict

__all__ = [
    "Occupancy",
    "PredictionConfig",
    "beside_in_other_lane",
    "footprint_extent",
    "hold_in_lane",
    "interval_cos",
    "lane_heading_bounds",
    "lane_yaw_rate_bounds",
    "predict",
    "reachable_boxes",
    "reachable_polygons",
    "sample_obstacle_model",
]
