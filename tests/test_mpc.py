"""Nominal and tube MPC: LQR equivalence, exact tightening, robust invariance, solvers, fallback."""

from __future__ import annotations

import itertools
import math
from typing import Any

import numpy as np
import pytest

from safe_tube_env.control import (
    MPCConfig,
    NominalMPC,
    TubeMPC,
    error_in_tube,
    footprint_support,
    heading_frame,
    inner_zonotope,
    inputs_from_states,
    tighten_constraints,
)
from safe_tube_env.control.mpc.kernels import generator_support_kernel
from safe_tube_env.control.qp import solve_qp
from safe_tube_env.dynamics import KinematicBicycle
from safe_tube_env.geometry import HPolytope, Zonotope
from safe_tube_env.geometry.shapes import rectangle_corners

CFG = MPCConfig()
N, DT = CFG.horizon, CFG.dt
MODEL = KinematicBicycle(CFG.wheelbase)
W_SMALL = (np.array([-0.02, -0.02, -0.02, -0.005]), np.array([0.02, 0.02, 0.02, 0.005]))
LOOSE = HPolytope.from_box([-1e3, -1e3], [1e3, 1e3])


def straight(v: float, x0: float = 0.0, theta: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    t = np.arange(N + 1) * DT
    d = x0 + v * t
    xr = np.column_stack(
        [d * np.cos(theta), d * np.sin(theta), np.full(N + 1, v), np.full(N + 1, theta)]
    )
    return xr, np.zeros((N, 2))


def curved(v: float, delta: float, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    ur = np.tile([0.0, delta], (N, 1))
    xr = [np.array(x, dtype=float)]
    for k in range(N):
        xr.append(MODEL.step(xr[-1], ur[k], DT))
    return np.array(xr), ur


# ------------------------------------------------------------------ closed form
def test_unconstrained_nominal_mpc_equals_lqr() -> None:
    xr, ur = straight(10.0)
    mpc = NominalMPC(CFG)
    lqr = mpc.lqr(10.0)
    rng = np.random.default_rng(0)
    for _ in range(5):
        x = xr[0] + rng.normal(scale=[0.05, 0.05, 0.1, 0.01])
        sol = mpc.solve(x, xr, ur, LOOSE)
        assert sol.status == "ok"
        u_lqr = ur[0] + lqr.K_loc @ (x - xr[0])
        np.testing.assert_allclose(sol.u, u_lqr, atol=1e-6)
        np.testing.assert_allclose(sol.xbar[0], x)
        np.testing.assert_allclose(
            sol.xbar[1],
            MODEL.step(xr[0], ur[0], DT) + lqr.A_loc @ (x - xr[0]) + lqr.B_loc @ (sol.u - ur[0]),
            atol=1e-9,
        )


# ------------------------------------------------------------------ tightening
def test_tightening_equals_vertex_enumeration() -> None:
    rng = np.random.default_rng(1)
    Z = Zonotope(rng.normal(scale=0.05, size=4), rng.normal(scale=0.1, size=(4, 6)))
    verts = Z.center + np.array(list(itertools.product([-1.0, 1.0], repeat=6))) @ Z.generators.T
    H = rng.normal(size=(7, 2))
    b = rng.uniform(5, 10, size=7)
    theta = np.linspace(0.3, 0.8, N + 1)
    K = rng.normal(size=(2, 4))
    kz = verts @ K.T
    cons = tighten_constraints(
        H, b, Z, theta, CFG, -kz.min(axis=0), kz.max(axis=0), np.arange(N + 1)
    )
    for k in range(N + 1):
        glob = verts @ heading_frame(theta[k])  # rows T_k^T v
        margin = (glob[:, :2] @ H.T).max(axis=0)
        np.testing.assert_allclose(cons.margin_Z[k], margin, atol=1e-12)
    # only the upper speed bound is a constraint on the true state (the plant stops at v = 0)
    np.testing.assert_allclose(cons.v_bounds, [0.0, CFG.v_max - verts[:, 2].max()])
    np.testing.assert_allclose(
        cons.dtheta_bounds, [-CFG.theta_max - verts[:, 3].min(), CFG.theta_max - verts[:, 3].max()]
    )
    np.testing.assert_allclose(cons.u_hi, CFG.u_hi - kz.max(axis=0))
    np.testing.assert_allclose(cons.b_tight, b - cons.margin_Z - cons.margin_N - cons.margin_F)


def test_tube_solution_tightening_matches_projected_zonotope_vertices() -> None:
    xr, ur = curved(12.0, 0.05, np.array([0.0, 0.0, 12.0, 0.4]))
    X = HPolytope(
        np.array([[0.3, 1.0], [-0.2, -1.0], [1.0, 0.1], [-1.0, 0.0]]),
        np.array([8.0, 6.0, 60.0, 10.0]),
    )
    mpc = TubeMPC(CFG)
    sol = mpc.solve(xr[0] + [0.05, -0.05, 0.1, 0.01], xr, ur, X, W_SMALL)
    assert sol.status == "ok" and sol.constraints is not None
    cons = sol.constraints
    for k in (0, N):
        Zk = sol.Z_local.linear_map(heading_frame(xr[k, 3]).T)
        V = Zonotope(Zk.center[:2], Zk.generators[:2]).vertices()  # exact 2-D vertices
        np.testing.assert_allclose(cons.margin_Z[k], (V @ X.A.T).max(axis=0), atol=1e-9)
    KZ = sol.Z_local.linear_map(mpc.lqr(12.0).K_loc)
    V = Zonotope(KZ.center, KZ.generators).vertices()
    np.testing.assert_allclose(cons.u_hi, CFG.u_hi - V.max(axis=0), atol=1e-9)
    np.testing.assert_allclose(cons.u_lo, CFG.u_lo - V.min(axis=0), atol=1e-9)
    # the plan satisfies the tightened constraints, the applied input is in U
    P = sol.xbar[:, :2]
    assert np.all(
        np.einsum("kj,kj->kj", P @ X.A.T, np.ones_like(cons.b_tight)) <= cons.b_tight + 1e-7
    )
    assert np.all(sol.ubar >= cons.u_lo - 1e-7) and np.all(sol.ubar <= cons.u_hi + 1e-7)
    assert sol.u_in_bounds
    # the true state is in the tube around xbar_0 (the exact initial constraint)
    assert error_in_tube(mpc_x := xr[0] + [0.05, -0.05, 0.1, 0.01], sol.xbar[0], sol.Z)
    assert error_in_tube(mpc_x, sol.xbar[0], sol.Z_local, theta_ref=xr[0, 3])


def test_footprint_support_matches_sampled_rotations() -> None:
    rng = np.random.default_rng(2)
    n = rng.normal(size=(50, 2))
    lo = rng.uniform(-np.pi, np.pi, 50)
    hi = lo + rng.uniform(0.0, 2.0, 50)
    h = footprint_support(n, lo, hi, 5.0, 2.0)
    phis = np.linspace(lo, hi, 4001)  # (4001, 50)
    corners = np.array([[2.5, 1.0], [2.5, -1.0], [-2.5, 1.0], [-2.5, -1.0]])
    c, s = np.cos(phis), np.sin(phis)
    best = np.zeros(50)
    for cx, cy in corners:
        px, py = c * cx - s * cy, s * cx + c * cy
        best = np.maximum(best, (px * n[:, 0] + py * n[:, 1]).max(axis=0))
    assert np.all(h >= best - 1e-12)
    assert np.all(h <= best + 1e-5 * np.linalg.norm(n, axis=1))


def test_inner_zonotope_is_a_subset() -> None:
    mpc = TubeMPC(CFG)
    ts = mpc.tube(10.0, 0.0, W_SMALL)
    assert not ts.init_exact and ts.G_init.shape[1] <= CFG.init_generators
    Zin = Zonotope(ts.Z_local.center, ts.G_init)
    rng = np.random.default_rng(3)
    d = rng.normal(size=(200, 4))
    assert np.all(Zin.support(d) <= ts.Z_local.support(d) + 1e-12)
    # and it keeps a good part of Z along the axes
    eye = np.vstack([np.eye(4), -np.eye(4)])
    assert np.all(Zin.support(eye) >= 0.5 * ts.Z_local.support(eye))
    G, exact = inner_zonotope(Zin, 100, 4)
    assert exact and np.array_equal(G, ts.G_init)


def test_tube_cache_is_conservative() -> None:
    mpc = TubeMPC(CFG)
    a = mpc.tube(10.1, 0.301, W_SMALL)
    b = mpc.tube(10.05, 0.325, W_SMALL)
    assert a is b
    assert mpc.tube(10.1, 0.36, W_SMALL) is not a
    # the cached W_local contains the rotated W for every heading mapped to the key
    lo, hi = W_SMALL
    Wg = Zonotope(0.5 * (lo + hi), np.diag(0.5 * (hi - lo)))
    d = np.random.default_rng(4).normal(size=(300, 4))
    for th in (0.2976, 0.301, 0.32, 0.3324):  # the bin 9 * 0.035 ± 0.0175
        assert mpc.tube(10.0, th, W_SMALL) is a
        rotated = Wg.linear_map(heading_frame(th))
        assert np.all(rotated.support(d) <= a.W_local.support(d) + 1e-12)


# ------------------------------------------------------------------ robust invariance
def _box_samples(rng: np.random.Generator, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    if rng.random() < 0.5:
        return np.where(rng.random(4) < 0.5, lo, hi)  # a vertex
    return rng.uniform(lo, hi)


def test_tube_is_robustly_invariant_on_the_linearized_plant() -> None:
    """LTI plant = the MPC's model (straight at 10 m/s) + w in W: the error stays in Z."""
    v = 10.0
    lo, hi = W_SMALL
    mpc = TubeMPC(CFG)
    lqr = mpc.lqr(v)
    A, B = lqr.A_loc, lqr.B_loc
    X = HPolytope.from_box([-1e4, -3.2], [1e4, 3.2])  # lane: footprint margin ~1.6 m + tube
    rng = np.random.default_rng(5)
    x = np.array([0.0, 0.4, v, 0.0])
    s0 = 0.0
    steps, inside, ok = 150, 0, 0
    for _ in range(steps):
        xr, ur = straight(v, x0=s0)
        sol = mpc.solve(x, xr, ur, X, W_SMALL)
        ok += sol.status == "ok"
        assert sol.u_in_bounds
        w = _box_samples(rng, lo, hi)
        x_next = MODEL.step(xr[0], ur[0], DT) + A @ (x - xr[0]) + B @ (sol.u - ur[0]) + w
        # the nontrivial claim: e+ = x+ - xbar_1 = A_K (x - xbar_0) + w stays in Z
        inside += error_in_tube(x_next, sol.xbar[1], sol.Z)
        assert abs(x_next[1]) <= 3.2 - 1.0 + 1e-6  # footprint inside the lane (true state)
        x, s0 = x_next, s0 + v * DT
    assert ok == steps
    assert inside == steps


def test_tube_on_the_nonlinear_bicycle_reports_containment() -> None:
    lo, hi = W_SMALL
    mpc = TubeMPC(CFG)
    rng = np.random.default_rng(6)
    x = np.array([0.0, 0.0, 8.0, 0.3])
    X = HPolytope.from_box([-1e4, -1e4], [1e4, 1e4])
    inside = 0
    steps = 60
    for _ in range(steps):
        xr, ur = curved(8.0, 0.03, np.r_[x[:2], 8.0, x[3]] + [0.0, 0.0, 0.0, 0.0])
        sol = mpc.solve(x, xr, ur, X, W_SMALL)
        assert sol.status == "ok"
        x_next = MODEL.step(x, sol.u, DT) + 0.5 * _box_samples(rng, lo, hi)
        inside += error_in_tube(x_next, sol.xbar[1], sol.Z_local, theta_ref=xr[1, 3])
        x = x_next
    rate = inside / steps
    print(f"nonlinear bicycle: error in tube on {rate:.3f} of steps")
    assert rate >= 0.95


# ------------------------------------------------------------------ solvers
def _random_problem(
    rng: np.random.Generator,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, HPolytope, np.ndarray | None]:
    v = rng.uniform(4.0, 20.0)
    theta = rng.uniform(-np.pi, np.pi)
    delta = rng.uniform(-0.08, 0.08)
    xr, ur = curved(v, delta, np.array([rng.uniform(-5, 5), rng.uniform(-5, 5), v, theta]))
    x = xr[0] + rng.normal(scale=[0.2, 0.2, 0.3, 0.03])
    c, s = np.cos(theta), np.sin(theta)
    half = np.array([60.0, rng.uniform(2.6, 4.0)])
    Rm = np.array([[c, -s], [s, c]])
    A = np.vstack([Rm.T, -Rm.T])
    b = np.r_[half, half] + A @ (xr[0, :2] + Rm @ [20.0, rng.uniform(-0.3, 0.3)])
    u_target = rng.uniform(CFG.u_lo, CFG.u_hi) if rng.random() < 0.5 else None
    return x, xr, ur, HPolytope(A, b), u_target


@pytest.mark.parametrize("robust", [False, True])
def test_solvers_agree(robust: bool) -> None:
    """DAQP, OSQP and Clarabel agree on the applied input to 1e-4 on every feasible problem.

    proxsuite (dense, cold start) is held to the same 1e-4 wherever it returns a point, but it
    is known to report primal infeasibility on about 1% of feasible tube QPs (seen on problem 9
    of this seed with every tolerance setting tried); one such miss in 15 is tolerated and the
    MPC turns it into a ``"fallback"`` status, never into a wrong input.
    """
    rng = np.random.default_rng(7)
    cls = TubeMPC if robust else NominalMPC
    solvers = ("daqp", "proxqp", "osqp", "clarabel")
    mpcs = {s: cls(MPCConfig(solver=s)) for s in solvers}
    n_ok = 0
    proxqp_misses = 0
    for _ in range(15):
        x, xr, ur, X, ut = _random_problem(rng)
        for m in mpcs.values():
            m.reset()  # independent problems: no shifted-plan fallback from the previous one
        sols = {s: m.solve(x, xr, ur, X, W_SMALL, u_target=ut) for s, m in mpcs.items()}
        if sols["daqp"].status != "ok":
            continue
        n_ok += 1
        for s in ("osqp", "clarabel"):
            assert sols[s].status == "ok", s
            np.testing.assert_allclose(sols[s].u, sols["daqp"].u, atol=1e-4)
        if sols["proxqp"].status == "ok":
            np.testing.assert_allclose(sols["proxqp"].u, sols["daqp"].u, atol=1e-4)
        else:
            proxqp_misses += 1
            assert sols["proxqp"].status == "infeasible"
            assert np.all(sols["proxqp"].u >= CFG.u_lo) and np.all(sols["proxqp"].u <= CFG.u_hi)
    assert n_ok >= 12
    assert proxqp_misses <= 1


# ------------------------------------------------------------------ modes and hooks
def test_policy_target_mode_projects_the_target() -> None:
    xr, ur = straight(10.0)
    x = xr[0].copy()
    mpc = NominalMPC(CFG)
    target = np.array([1.0, 0.05])
    sol = mpc.solve(x, xr, ur, LOOSE, u_target=target)
    np.testing.assert_allclose(sol.u, target, atol=2e-3)
    # full throttle against a speed limit of 10.05 m/s: the projection caps a at (10.05 - 10)/dt
    capped = NominalMPC(MPCConfig(v_max=10.05))
    sol2 = capped.solve(x, xr, ur, LOOSE, u_target=np.array([CFG.a_max, 0.05]))
    assert sol2.status == "ok"
    np.testing.assert_allclose(sol2.u, [1.0, 0.05], atol=2e-3)
    assert sol2.u[0] <= 1.0 + 1e-6 and np.all(sol2.xbar[:, 2] <= 10.05 + 1e-7)
    tube = TubeMPC(CFG).solve(x, xr, ur, LOOSE, W_SMALL, u_target=target)
    assert tube.status == "ok"
    np.testing.assert_allclose(tube.u, target, atol=2e-3)


def test_terminal_and_stage_sets_are_enforced() -> None:
    xr, ur = straight(10.0)
    x = xr[0].copy()
    slow = HPolytope(np.array([[0.0, 0.0, 1.0, 0.0]]), np.array([9.0]))
    for mpc in (NominalMPC(CFG), TubeMPC(CFG)):
        sol = mpc.solve(
            x,
            xr,
            ur,
            LOOSE,
            W_SMALL,
            terminal_set=slow,
            state_sets={2: HPolytope(np.array([[0.0, -1.0, 0.0, 0.0]]), np.array([-0.02]))},
        )
        assert sol.status == "ok"
        assert sol.xbar[N, 2] <= 9.0 + 1e-7
        assert sol.xbar[2, 1] >= 0.02 - 1e-7


# ------------------------------------------------------------------ infeasibility
@pytest.mark.parametrize("cls", [NominalMPC, TubeMPC])
def test_infeasible_problem_falls_back_without_exception(cls: type) -> None:
    xr, ur = straight(10.0)
    x = xr[0] + [0.0, 0.1, 0.0, 0.0]
    mpc = cls(CFG)
    far = HPolytope.from_box([100.0, 50.0], [120.0, 60.0])
    sol = mpc.solve(x, xr, ur, far, W_SMALL)
    assert sol.status == "infeasible"  # no previous plan to fall back on
    assert np.all(np.isfinite(sol.u))
    assert np.all(sol.u >= CFG.u_lo) and np.all(sol.u <= CFG.u_hi)
    assert sol.u[0] == CFG.a_min
    # with a previous plan: shifted plan + feedback, then braking once the plan runs out
    assert mpc.solve(x, xr, ur, LOOSE, W_SMALL).status == "ok"
    statuses = [mpc.solve(x, xr, ur, far, W_SMALL).status for _ in range(N)]
    assert statuses == ["fallback"] * (N - 1) + ["infeasible"]
    assert mpc.solve(x, xr, ur, LOOSE, W_SMALL).status == "ok"
    mpc.reset()
    assert mpc.solve(x, xr, ur, far, W_SMALL).status == "infeasible"


def test_too_large_disturbance_does_not_raise() -> None:
    xr, ur = straight(10.0)
    huge = (np.full(4, -1.0), np.full(4, 1.0))  # U ⊖ KZ is empty
    sol = TubeMPC(CFG).solve(xr[0], xr, ur, LOOSE, huge)
    assert sol.status in ("fallback", "infeasible")
    assert np.all(np.isfinite(sol.u)) and np.all(np.abs(sol.u) <= np.abs(CFG.u_lo) + 1e-12)


# ------------------------------------------------------------------ helpers and config
def test_inputs_from_states_inverts_the_model() -> None:
    u = np.column_stack([np.linspace(-1.0, 1.5, N), np.linspace(-0.2, 0.3, N)])
    xs = [np.array([1.0, 2.0, 8.0, 0.4])]
    for k in range(N):
        xs.append(MODEL.step(xs[-1], u[k], DT))
    np.testing.assert_allclose(inputs_from_states(np.array(xs), DT, CFG.wheelbase), u, atol=1e-9)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"horizon": 0}, "horizon"),
        ({"dt": -0.1}, "dt"),
        ({"a_min": 1.0}, "a_min"),
        ({"R": (0.0, 1.0)}, "R"),
        ({"solver": "gurobi"}, "solver"),
        ({"theta_max": 4.0}, "theta_max"),
        ({"perception_error": (-0.1, 0.0)}, "perception"),
        ({"recovery_speed": -1.0}, "recovery_speed"),
        ({"lookahead_time": -0.5}, "lookahead_time"),
    ],
)
def test_config_validation(kwargs: dict, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        MPCConfig(**kwargs)


def test_solve_validates_shapes_and_needs_w_for_the_tube() -> None:
    xr, ur = straight(10.0)
    with pytest.raises(ValueError, match="x_ref"):
        NominalMPC(CFG).solve(xr[0], xr[:-1], ur, LOOSE)
    with pytest.raises(ValueError, match="W"):
        TubeMPC(CFG).solve(xr[0], xr, ur, LOOSE, None)


def test_nominal_heading_error_mode_widens_the_footprint_range_exactly() -> None:
    """With ``nominal_heading_error = h`` the nominal heading bound is ±h (untightened) and the
    footprint is tightened over ``theta_ref ± (h + Z_theta + N_theta)``, checked against the
    footprint support computed by sampling headings in that range."""
    from safe_tube_env.control.mpc import footprint_support, tighten_constraints

    h, n_th = 0.05, 0.1
    cfg = MPCConfig(theta_max=0.3, nominal_heading_error=h, perception_heading_error=n_th)
    ts = TubeMPC(cfg).tube(10.0, 0.0, W_SMALL)
    H = np.array([[0.0, 1.0], [1.0, 0.0], [0.6, -0.8]])
    b = np.array([3.0, 40.0, 30.0])
    theta = np.full(cfg.horizon + 1, 0.2)
    steps = np.arange(cfg.horizon + 1)
    cons = tighten_constraints(H, b, ts.Z_local, theta, cfg, ts.KZ_lo, ts.KZ_hi, steps)
    np.testing.assert_allclose(cons.dtheta_bounds, [-h, h])
    z_hi = ts.Z_local.support(np.eye(4)[3])
    z_lo = ts.Z_local.support(-np.eye(4)[3])
    ths = np.linspace(0.2 - (h + z_lo + n_th), 0.2 + (h + z_hi + n_th), 4001)
    L, Wd = cfg.car_length, cfg.car_width
    corners = np.array([[L / 2, Wd / 2], [L / 2, -Wd / 2], [-L / 2, Wd / 2], [-L / 2, -Wd / 2]])
    c, s = np.cos(ths), np.sin(ths)
    gx = corners[None, :, 0] * c[:, None] - corners[None, :, 1] * s[:, None]
    gy = corners[None, :, 0] * s[:, None] + corners[None, :, 1] * c[:, None]
    sampled = np.max(gx[..., None] * H[:, 0] + gy[..., None] * H[:, 1], axis=(0, 1))
    np.testing.assert_allclose(cons.margin_F[0], sampled, atol=1e-5)
    assert callable(footprint_support)
    with pytest.raises(ValueError, match="nominal_heading_error"):
        MPCConfig(theta_max=0.1, nominal_heading_error=0.2)


def test_heading_frame_w_gives_the_tube_of_the_unrotated_box() -> None:
    """``W_frame="heading"``: the tube of a box is independent of the reference heading and
    equals the global-frame tube at heading 0 (where both frames coincide)."""
    g = TubeMPC(MPCConfig()).tube(12.0, 0.0, W_SMALL)
    h1 = TubeMPC(MPCConfig(W_frame="heading")).tube(12.0, 0.0, W_SMALL)
    h2 = TubeMPC(MPCConfig(W_frame="heading")).tube(12.0, 1.1, W_SMALL)
    dirs = np.random.default_rng(3).normal(size=(200, 4))
    np.testing.assert_allclose(h1.Z_local.support(dirs), h2.Z_local.support(dirs), rtol=1e-12)
    # the global frame adds the heading-quantum inflation, so it is a (slight) superset
    assert np.all(g.Z_local.support(dirs) >= h1.Z_local.support(dirs) - 1e-12)


def test_geometric_w_grid_rounds_outward_and_reuses_the_tube() -> None:
    """The geometric W grid rounds lo down and hi up (the cached tube is for a superset, within
    the ratio), and W boxes that differ by a few percent share one cached tube."""
    from safe_tube_env.control.mpc.tube import geometric_round

    rng = np.random.default_rng(4)
    q0 = np.array([1e-3, 1e-3, 1e-3, 2e-4])
    for _ in range(500):
        v = rng.normal(scale=0.05, size=4) * rng.choice([0.0, 1.0, 1e-3], size=4)
        _, up = geometric_round(v, q0, 1.15, up=True)
        _, dn = geometric_round(v, q0, 1.15, up=False)
        assert np.all(up >= v - 1e-15) and np.all(dn <= v + 1e-15)
        big = np.abs(v) > q0
        assert np.all(np.abs(up - v)[big] <= 0.15 * np.abs(v)[big] + 1e-15)
        assert np.all(np.abs(dn - v)[big] <= 0.15 * np.abs(v)[big] + 1e-15)
    mpc = TubeMPC(MPCConfig(w_quantum_ratio=1.15))
    hi = q0 * 1.15 ** np.array([20.5, 21.5, 18.5, 22.5])  # mid-cell values
    lo = -hi
    a = mpc.tube(10.0, 0.0, (lo, hi))
    b = mpc.tube(10.0, 0.0, (lo * 1.03, hi * 0.97))
    assert a is b
    dirs = rng.normal(size=(100, 4))
    exact = TubeMPC(MPCConfig()).tube(10.0, 0.0, (lo, hi))
    assert np.all(a.Z_local.support(dirs) >= exact.Z_local.support(dirs) - 1e-12)


# ------------------------------------------------------------------ compiled assembly
def _explicit_qp(
    mpc: NominalMPC | TubeMPC,
    x: np.ndarray,
    xr: np.ndarray,
    ur: np.ndarray,
    X: HPolytope,
    W: tuple[np.ndarray, np.ndarray],
    u_target: np.ndarray | None,
    state_sets: dict[int, HPolytope],
) -> dict[str, np.ndarray]:
    """The dense QP of one solve, built independently of the compiled kernel: the linearized model
    is simulated explicitly, ``P``/``q`` come from polarization of the cost function and ``G``/``h``
    from differences of the constraint function (tightening by :func:`tighten_constraints`)."""
    cfg = mpc.config
    n_u = 2 * N
    ts = mpc.tube(xr[0, 2], xr[0, 3], W)
    robust = isinstance(mpc, TubeMPC)
    Gi = ts.G_init if robust else np.zeros((4, 0))
    nz = n_u + Gi.shape[1]
    Zc = ts.Z_local.center
    jac = [MODEL.jacobians(xr[k], ur[k], DT) for k in range(N)]
    aff = [MODEL.step(xr[k], ur[k], DT) - xr[k + 1] for k in range(N)]
    T = heading_frame(xr[:, 3])

    def traj(z: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        du, xi = z[:n_u].reshape(N, 2), z[n_u:]
        dx = x - xr[0] - (T[0].T @ (Zc + Gi @ xi) if robust else 0.0)
        out = [dx]
        for k in range(N):
            dx = jac[k][0] @ dx + jac[k][1] @ du[k] + aff[k]
            out.append(dx)
        return np.array(out), du, xi

    scale = 1.0 if u_target is None else cfg.target_tracking_scale
    Wt = cfg.target_weight / (0.5 * (cfg.u_hi - cfg.u_lo)) ** 2

    def cost(z: np.ndarray) -> float:
        dX, du, xi = traj(z)
        j = sum(dX[k] @ T[k].T @ np.diag(cfg.Q) @ T[k] @ dX[k] for k in range(N))
        j += dX[N] @ T[N].T @ ts.lqr.P_loc @ T[N] @ dX[N]
        j = scale * (j + np.sum(du**2 * np.asarray(cfg.R))) + cfg.xi_regularization * xi @ xi
        if u_target is not None:
            ua = du[0] + ur[0] - u_target + (ts.lqr.K_loc @ (Zc + Gi @ xi) if robust else 0.0)
            j += ua @ (Wt * ua)
        return 0.5 * float(j)

    steps = np.arange(0 if robust else 1, N + 1)
    cons = tighten_constraints(X.A, X.b, ts.Z_local, xr[:, 3], cfg, ts.KZ_lo, ts.KZ_hi, steps)

    def g(z: np.ndarray) -> np.ndarray:
        dX, _, _ = traj(z)
        xb = xr + dX
        rows = []
        for k in steps:
            rows += [X.A @ xb[k, :2] - cons.b_tight[k]]
            rows += [[xb[k, 2] - cons.v_bounds[1], cons.v_bounds[0] - xb[k, 2]]]
            rows += [[dX[k, 3] - cons.dtheta_bounds[1], cons.dtheta_bounds[0] - dX[k, 3]]]
        rows += [Pk.A @ xb[k] - Pk.b for k, Pk in state_sets.items()]
        return np.concatenate(rows)

    eye = np.eye(nz)
    j0, g0 = cost(np.zeros(nz)), g(np.zeros(nz))
    ji = np.array([cost(e) for e in eye])
    P = np.array([[cost(eye[i] + eye[j]) for j in range(nz)] for i in range(nz)])
    P = P - ji[:, None] - ji[None, :] + j0
    lb = np.r_[(cons.u_lo - ur).ravel(), -np.ones(nz - n_u)]
    ub = np.r_[(cons.u_hi - ur).ravel(), np.ones(nz - n_u)]
    return {
        "P": P,
        "q": ji - j0 - 0.5 * np.diag(P),
        "G": np.column_stack([g(e) - g0 for e in eye]),
        "h": -g0,
        "lb": lb,
        "ub": ub,
    }


@pytest.mark.parametrize("robust", [False, True])
def test_compiled_qp_equals_explicit_simulation(robust: bool) -> None:
    """The QP assembled by the compiled kernel (``ws.P, q, G, h, lb, ub``) equals the one built by
    explicit simulation of the linearized bicycle (policy-target and tracking mode, state sets,
    both heading conventions, a braking reference that hits the standstill clamp)."""
    rng = np.random.default_rng(11)
    for i in range(8):
        cfg = MPCConfig(
            nominal_heading_error=None if i % 2 else 0.1,
            W_frame="global" if i % 3 else "heading",
            perception_error=(0.1, 0.2),
            perception_heading_error=0.05,
            w_quantum_ratio=1.2 if i % 4 == 1 else None,
        )
        mpc = TubeMPC(cfg) if robust else NominalMPC(cfg)
        x, xr, ur, X, ut = _random_problem(rng)
        if i == 5:  # braking to standstill inside the horizon: c_k uses the clamped update
            ur = np.tile([-6.0, 0.02], (N, 1))
            xr_list = [np.array([1.0, 2.0, 0.4, 0.3])]
            for k in range(N):
                xr_list.append(MODEL.step(xr_list[-1], ur[k], DT))
            xr = np.array(xr_list) + rng.normal(scale=1e-3, size=(N + 1, 4))
            x = xr[0] + rng.normal(scale=0.05, size=4)
        ut = rng.uniform(CFG.u_lo, CFG.u_hi) if i % 2 else None
        sets = {2: HPolytope.from_box(xr[2] - 3.0, xr[2] + 3.0)} if i % 3 == 0 else {}
        sol = mpc.solve(x, xr, ur, X, W_SMALL, u_target=ut, state_sets=sets)
        assert sol.constraints is not None
        ref = _explicit_qp(mpc, x, xr, ur, X, W_SMALL, ut, sets)
        ws = mpc._ws
        for name, want in ref.items():
            got = getattr(ws, name)
            assert got.shape == want.shape, name
            tol = 1e-10 * max(1.0, float(np.max(np.abs(want))))
            np.testing.assert_allclose(got, want, rtol=1e-9, atol=tol, err_msg=name)


def test_compiled_linearization_matches_the_model_and_finite_differences() -> None:
    """The kernel's Jacobian entries equal :meth:`KinematicBicycle.jacobians` (which is checked
    against finite differences in test_dynamics) and a central difference of ``step``; its affine
    terms equal ``step(xr_k, ur_k) - xr_{k+1}``, standstill clamp and negative speeds included."""
    from safe_tube_env.control.mpc.kernels import linearize_kernel

    rng = np.random.default_rng(12)
    xr = np.column_stack(
        [
            rng.uniform(-50, 50, N + 1),
            rng.uniform(-50, 50, N + 1),
            np.r_[rng.uniform(2.0, 25.0, N - 2), 0.1, -0.2, 1.0],
            rng.uniform(-4, 4, N + 1),
        ]
    )
    ur = np.column_stack([rng.uniform(-6, 3, N), rng.uniform(-0.5, 0.5, N)])
    ur[1, 1] = 0.0  # zero curvature
    ur[N - 2, 0] = -6.0  # stops inside the step
    ur[N - 1, 0] = 3.0  # negative speed recovers
    out = np.empty((N, 16))
    linearize_kernel(xr, ur, DT, MODEL.wheelbase, out)
    A, B = MODEL.jacobians(xr[:-1], ur, DT)
    idx_a = [(0, 2), (1, 2), (0, 3), (1, 3), (3, 2)]
    idx_b = [(0, 0), (1, 0), (2, 0), (3, 0), (0, 1), (1, 1), (3, 1)]
    for k in range(N):
        A_k = np.eye(4)
        B_k = np.zeros((4, 2))
        for t, (r, c) in enumerate(idx_a):
            A_k[r, c] = out[k, t]
        for t, (r, c) in enumerate(idx_b):
            B_k[r, c] = out[k, 5 + t]
        np.testing.assert_allclose(A_k, A[k], rtol=1e-12, atol=1e-14)
        np.testing.assert_allclose(B_k, B[k], rtol=1e-12, atol=1e-14)
        np.testing.assert_allclose(
            out[k, 12:], MODEL.step(xr[k], ur[k], DT) - xr[k + 1], rtol=1e-12, atol=1e-12
        )
        if xr[k, 2] + ur[k, 0] * DT > 0.5 and xr[k, 2] > 0.5:  # away from the clamp: smooth
            h = 1e-6
            for j in range(4):
                e = np.eye(4)[j] * h
                fd = (MODEL.step(xr[k] + e, ur[k], DT) - MODEL.step(xr[k] - e, ur[k], DT)) / 2 / h
                np.testing.assert_allclose(A_k[:, j], fd, atol=1e-7)
            for j in range(2):
                e = np.eye(2)[j] * h
                fd = (MODEL.step(xr[k], ur[k] + e, DT) - MODEL.step(xr[k], ur[k] - e, DT)) / 2 / h
                np.testing.assert_allclose(B_k[:, j], fd, atol=1e-7)


def test_compiled_footprint_and_rounding_match_the_numpy_definitions() -> None:
    """The scalar footprint support of the kernel equals :func:`footprint_support`; the uniform
    W grid of the kernel is ``floor``/``ceil`` of ``v / q``."""
    from safe_tube_env.control.mpc.kernels import footprint_one
    from safe_tube_env.control.mpc.tube import round_kernel

    rng = np.random.default_rng(13)
    n = rng.normal(size=(300, 2))
    lo = rng.uniform(-7, 7, 300)
    hi = lo + rng.uniform(0, 1.5, 300)
    want = footprint_support(n, lo, hi, 5.0, 2.0)
    got = np.array([footprint_one(n[i, 0], n[i, 1], lo[i], hi[i], 2.5, 1.0) for i in range(300)])
    np.testing.assert_allclose(got, want, rtol=1e-13, atol=1e-13)
    v = rng.normal(scale=0.05, size=400)
    q = np.full(400, 1e-3)
    for up in (False, True):
        codes = np.empty(400, dtype=np.int64)
        vals = np.empty(400)
        round_kernel(v, q, 0.0, up, codes, vals)
        k = np.ceil(v / q) if up else np.floor(v / q)
        np.testing.assert_array_equal(codes, k.astype(np.int64))
        np.testing.assert_array_equal(vals, k.astype(np.int64) * q)


def test_recovery_speed_relaxes_only_the_violated_face_and_never_deepens_it() -> None:
    """A car at rest 0.6 m left of the line ``y = -2`` (a road edge): with the footprint's
    heading range, the tube and the perception box, its tightened constraint on that face is
    violated from the start, so the tube QP has no solution. With ``recovery_speed = 1`` the
    face is relaxed by exactly the violation of the standing nominal position (the tube centre
    offset, from :func:`tighten_constraints`); a creeping plan is solved, no nominal position
    violates the face more than the start, and the other faces keep their tightened bounds.
    Above the recovery speed the solution equals the one without the option."""
    base: dict[str, Any] = dict(perception_error=(0.2, 0.2), perception_heading_error=0.1)
    base.update(nominal_heading_error=0.05, v_floor=8.0)  # the shield's settings
    w = np.array([0.01, 0.01, 0.01, 0.003])
    W = (-w, w)
    X = HPolytope(
        np.array([[0.0, -1.0], [0.0, 1.0], [1.0, 0.0], [-1.0, 0.0]]),
        np.array([2.0, 6.0, 60.0, 10.0]),
    )
    x = np.array([0.0, -0.6, 0.0, 0.0])
    t = np.arange(N + 1) * DT
    xr = np.column_stack([0.5 * 0.4 * t**2, -0.6 + 0.01 * t, 0.4 * t, np.full(N + 1, 0.02)])
    ur = inputs_from_states(xr, DT, CFG.wheelbase)
    plain = TubeMPC(MPCConfig(**base)).solve(x, xr, ur, X, W)
    assert plain.status != "ok"
    mpc = TubeMPC(MPCConfig(recovery_speed=1.0, **base))
    sol = mpc.solve(x, xr, ur, X, W)
    assert sol.status == "ok" and sol.constraints is not None
    ts = mpc.tube(float(xr[0, 2]), float(xr[0, 3]), W)
    steps = np.arange(N + 1)
    tc = tighten_constraints(
        X.A, X.b, ts.Z_local, xr[:, 3], mpc.config, np.zeros(2), np.zeros(2), steps
    )
    c = ts.Z_local.center
    p0 = x[:2] - heading_frame(float(xr[0, 3]))[:2, :2].T @ c[:2]
    viol0 = (X.A @ p0)[None, :] - tc.b_tight
    delta = np.maximum(viol0.max(axis=0), 0.0)
    assert delta[0] > 0.05 and np.all(delta[1:] == 0.0)  # only the edge face is violated
    np.testing.assert_allclose(sol.constraints.b, X.b + delta + 1e-6 * (delta > 0), atol=1e-12)
    deep = sol.xbar[:, :2] @ X.A.T - tc.b_tight  # tightened violation of each nominal position
    assert np.all(deep[:, 0] <= delta[0] + 1e-6)
    assert np.all(deep[:, 1:] <= 1e-7)
    # at speed the option changes nothing (fresh controllers: no previous plan to fall back on)
    for y in (-0.6, 0.0):
        xs, urs = straight(3.0)
        xs[:, 1] = y
        a = TubeMPC(MPCConfig(**base)).solve(xs[0], xs, urs, X, W)
        b = TubeMPC(MPCConfig(recovery_speed=1.0, **base)).solve(xs[0], xs, urs, X, W)
        assert a.status == b.status == ("infeasible" if y < 0.0 else "ok")
        np.testing.assert_array_equal(a.u, b.u)


# ------------------------------------------------------------------ drift look-ahead
_SHIELD_LIKE: dict[str, Any] = dict(
    perception_error=(0.2, 0.2),
    perception_heading_error=0.1,
    nominal_heading_error=0.05,
    v_floor=8.0,
)
_EDGE = HPolytope(
    np.array([[0.0, -1.0], [0.0, 1.0], [1.0, 0.0], [-1.0, 0.0]]),
    np.array([3.0, 5.0, 1e4, 10.0]),
)
_W_LA = (-np.array([0.01, 0.01, 0.01, 0.003]), np.array([0.01, 0.01, 0.01, 0.003]))


def _road_reference(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Reference along the road (heading 0) from the car's position at its speed."""
    t = np.arange(N + 1) * DT
    xr = np.column_stack(
        [x[0] + x[2] * t, np.full(N + 1, x[1]), np.full(N + 1, x[2]), np.zeros(N + 1)]
    )
    return xr, inputs_from_states(xr, DT, CFG.wheelbase)


def _closed_loop(lookahead: float, steps: int = 120) -> tuple[list[str], np.ndarray]:
    """A policy steering slightly toward the edge ``y = -3`` at 8 m/s, heading 0.04 rad
    outward, the MPC projecting its command every step (perfect perception, no disturbance)."""
    mpc = TubeMPC(MPCConfig(lookahead_time=lookahead, **_SHIELD_LIKE))
    x = np.array([0.0, 0.0, 8.0, -0.04])
    statuses: list[str] = []
    states = [x]
    for _ in range(steps):
        xr, ur = _road_reference(x)
        sol = mpc.solve(x, xr, ur, _EDGE, _W_LA, u_target=np.array([0.0, -0.02]))
        statuses.append(sol.status)
        x = MODEL.step(x, sol.u, DT)
        states.append(x)
    return statuses, np.array(states)


def test_drift_lookahead_keeps_the_projection_feasible_where_the_horizon_alone_does_not() -> None:
    """Without the look-ahead every 0.25 s horizon is feasible until the car, drifting toward
    the edge, can no longer turn within one (a step not ``ok``: the shield would brake at the
    limit there). With ``lookahead_time = 0.5`` every step is solved, the car turns parallel
    to the edge (heading -> 0) and its footprint never leaves the region."""
    plain, _ = _closed_loop(0.0)
    assert any(st != "ok" for st in plain)
    ahead, states = _closed_loop(0.5)
    assert all(st == "ok" for st in ahead)
    assert abs(states[-1, 3]) < 1e-3 and states[-1, 1] > -1.5
    for x in states:
        corners = rectangle_corners(x[:2], float(x[3]), CFG.car_length, CFG.car_width)
        assert np.all(corners @ _EDGE.A.T <= _EDGE.b + 1e-9)


# (lateral offset, heading) near the edge y = -3: the rows bind for the third
_LA_CASES = [(-0.95, -0.06), (-1.0, -0.05), (-1.05, -0.04), (-1.1, -0.02)]


def test_drift_lookahead_rows_hold_for_every_state_of_the_tube() -> None:
    """The nominal plan of a solve with the look-ahead, checked against its definition
    (:attr:`MPCConfig.lookahead_time`) on vertices of the tube ``Z`` at every step 1..N
    (the footprint and perception margins from :func:`tighten_constraints`): every
    shifted point of every sampled tube state satisfies the face bound, and the bound is
    reached (to 1e-3 m) at some step, so the rows are active."""
    T = 0.5
    mpc = TubeMPC(MPCConfig(lookahead_time=T, **_SHIELD_LIKE))
    rng = np.random.default_rng(3)
    active = 0
    for y, th in _LA_CASES:
        x = np.array([0.0, y, 8.0, th])
        xr, ur = _road_reference(x)
        sol = mpc.solve(x, xr, ur, _EDGE, _W_LA, u_target=np.array([0.0, -0.05]))
        assert sol.status == "ok" and sol.xbar is not None
        Z = mpc.tube(float(xr[0, 2]), float(xr[0, 3]), _W_LA).Z_local
        tc = tighten_constraints(
            _EDGE.A, _EDGE.b, Z, xr[:, 3], mpc.config, np.zeros(2), np.zeros(2), np.arange(N + 1)
        )
        G = np.asarray(Z.generators)
        xi = rng.choice([-1.0, 1.0], size=(4000, G.shape[1]))
        for k in range(1, N + 1):
            R = heading_frame(float(xr[k, 3]))[:2, :2].T  # local -> global
            n = np.array([-np.sin(xr[k, 3]), np.cos(xr[k, 3])])
            for j in range(_EDGE.n_constraints):
                H = _EDGE.A[j]
                # the worst tube vertex for this face, and random vertices
                d_loc = np.array([*(R.T @ H), 0.0, T * xr[k, 2] * float(H @ n)])
                ext = np.vstack([np.sign(G.T @ d_loc)[None, :], xi])
                z = np.asarray(Z.center)[None, :] + ext @ G.T
                p = sol.xbar[k, :2][None, :] + z[:, :2] @ R.T
                dth = sol.xbar[k, 3] + z[:, 3] - xr[k, 3]
                q = p + T * xr[k, 2] * dth[:, None] * n[None, :]
                bound = _EDGE.b[j] - tc.margin_N[j] - tc.margin_F[k, j]
                val = q @ H
                assert np.all(val <= bound + 1e-7)
                active += int(val.max() > bound - 1e-3)
    assert active >= 1


def test_drift_lookahead_is_dropped_when_it_makes_the_problem_infeasible() -> None:
    """Close to the edge, heading outward, with a long look-ahead (1 s): where the horizon
    alone is still feasible and the look-ahead rows are not (checked by solving the
    assembled QP with them), the solve returns the plain problem's solution instead of
    failing."""
    found = 0
    for y in np.arange(-1.0, -1.4, -0.02):
        x = np.array([0.0, float(y), 8.0, -0.06])
        xr, ur = _road_reference(x)
        plain = TubeMPC(MPCConfig(**_SHIELD_LIKE)).solve(x, xr, ur, _EDGE, _W_LA)
        if plain.status != "ok":
            continue
        probe = TubeMPC(MPCConfig(lookahead_time=1.0, **_SHIELD_LIKE))
        probe._assemble(x, xr, ur, _EDGE, probe.tube(8.0, 0.0, _W_LA), None, None, None, True)
        if solve_qp(probe._ws, "daqp", {}).found:
            continue
        found += 1
        sol = TubeMPC(MPCConfig(lookahead_time=1.0, **_SHIELD_LIKE)).solve(x, xr, ur, _EDGE, _W_LA)
        assert sol.status == "ok"
        np.testing.assert_allclose(sol.u, plain.u, atol=1e-9)
    assert found >= 1


@pytest.mark.parametrize("m", [0, 1, 7, 8, 9, 127, 128, 129, 255, 256, 300, 1031])
def test_generator_support_kernel_equals_the_array_expression_it_replaces(m: int) -> None:
    """The compiled support sum against ``math.fsum`` (exact) and numpy's own reduction.

    The drift look-ahead's support ``sum_i |d . g_i|`` is summed in numpy's pairwise order so
    the compiled rows equal the array expression bit for bit (same QPs as before the kernel).
    """
    rng = np.random.default_rng(m)
    d0, d1, d3 = rng.normal(size=(3, 4, 6))
    g = rng.normal(size=(4, m)) * rng.uniform(1e-3, 1e3, size=m)
    got = generator_support_kernel(d0, d1, d3, g[0], g[1], g[3])
    terms = np.abs(d0[:, :, None] * g[0] + d1[:, :, None] * g[1] + d3[:, :, None] * g[3])
    exact = np.array([[math.fsum(t) for t in row] for row in terms])
    np.testing.assert_allclose(got, exact, rtol=1e-13, atol=0.0)
    assert np.array_equal(got, terms.sum(axis=2)), "differs from numpy's pairwise sum"
