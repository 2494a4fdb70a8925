"""Time-windowed free regions: separating half-planes, per-step faces, and the MPC's face_steps.

Independent truths: linear programs (scipy's HiGHS) for whether two convex polygons overlap and
for the deepest point of a step's region inside an obstacle; the explicit reduced polytope for
the MPC with inactive faces.
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy.optimize import linprog

from safe_tube_env.control import MPCConfig, TubeMPC
from safe_tube_env.geometry import HPolytope, iris
from safe_tube_env.geometry.windowed_region import separating_halfplane, time_windowed_faces

CFG = MPCConfig()
N, DT = CFG.horizon, CFG.dt
W_SMALL = (np.array([-0.02, -0.02, -0.02, -0.005]), np.array([0.02, 0.02, 0.02, 0.005]))


def _polygon(rng: np.random.Generator, center: np.ndarray, size: float) -> np.ndarray:
    return center + rng.uniform(-size, size, size=(int(rng.integers(3, 8)), 2))


def _overlap_depth(A: np.ndarray, b: np.ndarray, O: np.ndarray) -> float:
    """Largest t with a point of conv(O) at depth t inside {A p <= b} (LP; < 0: disjoint)."""
    m = len(O)
    # variables: mu (m, convex weights of O's vertices), t; maximize t
    c = np.zeros(m + 1)
    c[-1] = -1.0
    A_ub = np.hstack((A @ O.T, np.ones((len(b), 1))))
    A_eq = np.zeros((1, m + 1))
    A_eq[0, :m] = 1.0
    res = linprog(
        c,
        A_ub=A_ub,
        b_ub=b,
        A_eq=A_eq,
        b_eq=[1.0],
        bounds=[(0, None)] * m + [(-1e3, 1e3)],
        method="highs",
    )
    assert res.status == 0
    return float(-res.fun)


def _polygons_overlap_depth(P: np.ndarray, O: np.ndarray) -> float:
    """Depth of conv(P) ∩ conv(O): > 0 overlap with interior, < 0 disjoint (via P's H-rep)."""
    H = HPolytope.from_vertices(P)
    return _overlap_depth(H.A, H.b, O)


@pytest.mark.parametrize("seed", range(4))
def test_separating_halfplane_agrees_with_the_lp(seed: int) -> None:
    rng = np.random.default_rng(seed)
    found = missed = 0
    for _ in range(150):
        P = _polygon(rng, np.zeros(2), 2.0)
        O = _polygon(rng, rng.uniform(-5, 5, size=2), 2.0)
        depth = _polygons_overlap_depth(P, O)
        hp = separating_halfplane(P, O)
        if depth < -1e-6:
            assert hp is not None
            n, c = hp
            assert abs(np.linalg.norm(n) - 1.0) < 1e-12
            assert np.all(P @ n <= c + 1e-9)  # P inside
            assert np.all(O @ n >= c)  # the obstacle on the far closed side, exactly
            found += 1
        elif depth > 1e-6:
            assert hp is None
            missed += 1
    assert found > 20 and missed > 20  # both cases were exercised


def _scene(seed: int) -> tuple[HPolytope, HPolytope, list, np.ndarray, list, np.ndarray]:
    rng = np.random.default_rng(seed)
    seed_pt = np.zeros(2)
    domain = HPolytope.from_box([-20.0, -20.0], [20.0, 20.0])
    timed: list[np.ndarray] = []
    fixed: list[np.ndarray] = []
    while len(timed) < 8:
        o = _polygon(rng, rng.uniform(-18, 18, size=2), 2.5)
        if HPolytope.from_vertices(o).contains(seed_pt):
            continue
        timed.append(o)
    while len(fixed) < 4:
        o = _polygon(rng, rng.uniform(-18, 18, size=2), 3.0)
        if HPolytope.from_vertices(o).contains(seed_pt):
            continue
        fixed.append(o)
    region = iris(timed + fixed, seed_pt, domain)
    K = 6
    relevance = rng.random((K, len(timed))) < 0.4
    return region.polytope, domain, timed, relevance, fixed, region.vertices


@pytest.mark.parametrize("seed", range(6))
def test_every_step_region_contains_p_and_avoids_its_obstacles(seed: int) -> None:
    P, domain, timed, relevance, fixed, V = _scene(seed)
    rows, steps = time_windowed_faces(P, domain, timed, relevance, fixed, vertices=V)
    A, b = rows.A, rows.b
    assert steps.shape == (relevance.shape[0], len(b))
    # the intersection of all rows is P (same area); each of P's faces constrains every step
    # or none
    np.testing.assert_allclose(HPolytope(A, b).area(), P.area(), rtol=1e-9)
    f = P.n_constraints
    assert np.all(steps[:, :f] == steps[:1, :f])
    grew = False
    for k in range(relevance.shape[0]):
        Ak, bk = A[steps[k]], b[steps[k]]
        assert np.all(V @ Ak.T <= bk + 1e-9)  # X_k contains P
        for o in fixed:
            assert _overlap_depth(Ak, bk, o) <= 1e-7
        for i in np.flatnonzero(relevance[k]):
            assert _overlap_depth(Ak, bk, timed[i]) <= 1e-7
        grew |= HPolytope(Ak, bk).area() > P.area() * (1 + 1e-6)
    assert grew  # some step's region is larger than P


def test_a_followers_late_sets_do_not_cut_the_start_footprint() -> None:
    """Validation seed 2000019 at 2.55 s (``tests/test_shield_known_failures.py``): a car
    behind in the next lane at 16.5 m/s, the ego at 14.3 m/s. Its sets over the 0.25 s horizon
    reach beside the ego's rear, and IRIS's single region cuts the ego's tube there (the point
    ``q``, the rear-left corner grown by the perception error and the tube, inside the late
    sets); step 0's region, which avoids only the car's sets over the first 0.1 s, keeps it."""
    ego = np.array([31.07, 0.11])
    domain = HPolytope.from_box(ego - 50.0, ego + 50.0)
    late = np.array(
        [[18.06, 2.76], [18.22, 2.42], [28.66, 1.8], [28.95, 3.16], [28.95, 4.62],
         [28.66, 5.98], [18.22, 5.36], [18.06, 5.02]]
    )  # fmt: skip
    early = np.array([[18.1, 2.6], [25.3, 2.6], [25.3, 5.2], [18.1, 5.2]])
    offroad = [
        np.array([[0.0, 7.0], [90.0, 7.0], [90.0, 17.0], [0.0, 17.0]]),
        np.array([[0.0, -3.0], [90.0, -3.0], [90.0, -13.0], [0.0, -13.0]]),
    ]
    reference = np.array([[31.79, 0.09], [32.52, 0.09], [33.25, 0.09]])
    region = iris([late, early, *offroad], ego, domain, required_points=reference)
    assert region.status == "ok"
    # steps 0 and 1 (sampling intervals up to 0.1 s) avoid the early sets, 2..5 the late ones
    relevance = np.array([[False, True]] * 2 + [[True, True]] + [[True, False]] * 3)
    rows, steps = time_windowed_faces(
        region.polytope, domain, [late, early], relevance, offroad, vertices=region.vertices
    )
    q = np.array([28.43, 2.06])
    whole = region.polytope
    assert not np.all(whole.A @ q <= whole.b)
    for k in (0, 1):
        assert np.all(rows.A[steps[k]] @ q <= rows.b[steps[k]])
    for k in range(2, 6):
        assert _overlap_depth(rows.A[steps[k]], rows.b[steps[k]], late) <= 1e-9


def test_relevance_shape_is_checked() -> None:
    P, domain, timed, relevance, fixed, _ = _scene(0)
    with pytest.raises(ValueError, match="relevance must be a bool array of shape"):
        time_windowed_faces(P, domain, timed, relevance[:, :-1], fixed)
    with pytest.raises(ValueError, match="relevance must be a bool array"):
        time_windowed_faces(P, domain, timed, relevance.astype(int), fixed)


# ------------------------------------------------------------------ MPC face_steps
def _straight(v: float) -> tuple[np.ndarray, np.ndarray]:
    t = np.arange(N + 1) * DT
    xr = np.column_stack([v * t, np.zeros(N + 1), np.full(N + 1, v), np.zeros(N + 1)])
    return xr, np.zeros((N, 2))


def test_face_steps_all_true_and_unused_faces_match_the_reduced_polytope() -> None:
    xr, ur = _straight(10.0)
    x = xr[0] + np.array([0.03, -0.02, 0.05, 0.01])
    X = HPolytope(
        np.array([[0.0, 1.0], [0.0, -1.0], [1.0, 0.0], [-1.0, 0.0], [0.6, 0.8]]),
        np.array([2.2, 2.2, 40.0, 5.0, 4.0]),
    )
    mpc = TubeMPC(CFG)
    ref = mpc.solve(x, xr, ur, X, W_SMALL)
    same = mpc.solve(x, xr, ur, X, W_SMALL, face_steps=np.ones((N + 1, 5), dtype=bool))
    assert ref.status == same.status == "ok"
    np.testing.assert_allclose(same.xbar, ref.xbar, atol=1e-9)
    mask = np.ones((N + 1, 5), dtype=bool)
    mask[:, 4] = False
    unused = mpc.solve(x, xr, ur, X, W_SMALL, face_steps=mask)
    reduced = mpc.solve(x, xr, ur, HPolytope(X.A[:4], X.b[:4]), W_SMALL)
    assert unused.status == reduced.status == "ok"
    np.testing.assert_allclose(unused.xbar, reduced.xbar, atol=1e-9)
    np.testing.assert_allclose(unused.u, reduced.u, atol=1e-9)


def test_a_face_off_at_step_0_admits_a_wall_just_behind_the_car() -> None:
    """A face through the tube at step 0 (the car's rear is 0.05 m from it): infeasible when it
    constrains every step; with step 0 left out, the plan satisfies its tightened row at every
    other step, and the certificate marks step 0's entry inactive (+inf)."""
    v = 10.0
    xr, ur = _straight(v)
    x = xr[0].copy()
    rear = -0.5 * CFG.car_length
    X = HPolytope(
        np.array([[0.0, 1.0], [0.0, -1.0], [1.0, 0.0], [-1.0, 0.0]]),
        np.array([2.5, 2.5, 60.0, -(rear - 0.05)]),
    )
    mpc = TubeMPC(CFG)
    assert mpc.solve(x, xr, ur, X, W_SMALL).status != "ok"
    mask = np.ones((N + 1, 4), dtype=bool)
    mask[0, 3] = False
    sol = mpc.solve(x, xr, ur, X, W_SMALL, face_steps=mask)
    assert sol.status == "ok" and sol.constraints is not None
    bt = sol.constraints.b_tight
    assert bt[0, 3] == np.inf and np.all(np.isfinite(bt[1:]))
    P = sol.xbar[1:, :2]
    assert np.all(P @ X.A.T <= bt[1:] + 1e-7)


def test_face_steps_shape_is_checked() -> None:
    xr, ur = _straight(10.0)
    X = HPolytope.from_box([-50.0, -5.0], [50.0, 5.0])
    mpc = TubeMPC(CFG)
    with pytest.raises(ValueError, match=r"face_steps must be a bool array of shape \(6, 4\)"):
        mpc.solve(xr[0], xr, ur, X, W_SMALL, face_steps=np.ones((N, 4), dtype=bool))
