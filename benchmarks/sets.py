#!/usr/bin/env python3
"""Set computations for the tube: mRPI timing, Algorithm 1 vs a full 4-D V->H, 2-D MVIE vs Clarabel.

* ``A_K = A + B K`` of the kinematic bicycle linearized at v = 10 m/s, theta = 0, delta = 0,
  dt = 0.05 s, wheelbase 2.7 m (heading frame, DESIGN §5), with the LQR gain from
  ``scipy.linalg.solve_discrete_are`` (Q = I, R = I).
* ``mrpi_zonotope`` timing for a few disturbance boxes.
* Algorithm 1 (``hrep_by_projection``, planes (p_x, p_y), (v, theta)) against a full V->H
  conversion of the same zonotope with pycddlib (benchmark-only dependency): times and the volume
  ratio vol(Algorithm-1 polytope) / vol(Z). The full conversion needs the vertices of Z, so it is
  run on Z reduced to order 4 (Girard), which still has ~10^3 vertices.
* The compiled 2-D MVIE against cvxpy + Clarabel: time and log-det agreement.

Usage::

    OPENBLAS_NUM_THREADS=1 python benchmarks/sets.py

Writes ``benchmarks/results/sets.md`` and ``sets.json``.
"""

from __future__ import annotations

import itertools
import json
import time
from pathlib import Path

import cdd
import cvxpy as cp
import numpy as np
import scipy.linalg as sl
from scipy.spatial import ConvexHull, HalfspaceIntersection

from safe_tube_env.control.invariant import hrep_by_projection, mrpi_parameters, mrpi_zonotope
from safe_tube_env.geometry import HPolytope, Zonotope, maximum_volume_inscribed_ellipsoid

RESULTS = Path(__file__).resolve().parent / "results"


def bicycle_closed_loop(
    v: float = 10.0, dt: float = 0.05, wheelbase: float = 2.7
) -> tuple[np.ndarray, np.ndarray]:
    """Jacobians of the exact-arc bicycle update at theta = delta = a = 0, and the LQR A_K."""
    A = np.eye(4)
    A[0, 2] = dt  # d p_x / d v
    A[1, 3] = v * dt  # d p_y / d theta = l
    B = np.zeros((4, 2))
    B[0, 0] = dt * dt / 2  # d p_x / d a
    B[2, 0] = dt  # d v / d a
    B[1, 1] = (v * dt) ** 2 / (2 * wheelbase)  # d p_y / d delta = l^2 / (2 L)
    B[3, 1] = v * dt / wheelbase  # d theta / d delta = l / L
    Q, R = np.eye(4), np.eye(2)
    P = sl.solve_discrete_are(A, B, Q, R)
    K = -np.linalg.solve(R + B.T @ P @ B, B.T @ P @ A)
    return A + B @ K, K


def timeit(fn, reps: int) -> float:
    fn()
    ts = []
    for _ in range(reps):
        t0 = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t0)
    return float(np.median(ts))


def hpoly_volume(P: HPolytope, interior: np.ndarray) -> float:
    hs = HalfspaceIntersection(np.c_[P.A, -P.b], interior)
    return float(ConvexHull(hs.intersections).volume)


def main() -> None:
    rec: dict = {}
    AK, K = bicycle_closed_loop()
    rho = float(np.max(np.abs(np.linalg.eigvals(AK))))
    rec["spectral_radius"] = rho
    boxes = {
        "paper-like": (np.array([-0.05, -0.05, -0.1, -0.02]), np.array([0.05, 0.06, 0.1, 0.02])),
        "small": (-np.array([0.01, 0.01, 0.02, 0.005]), np.array([0.01, 0.01, 0.02, 0.005])),
        "large, off-center": (np.array([-0.1, -0.3, -0.2, -0.05]), np.array([0.3, 0.1, 0.4, 0.05])),
    }
    mrpi_rows = []
    for name, (lo, hi) in boxes.items():
        s, alpha = mrpi_parameters(AK, (lo, hi))
        Z = mrpi_zonotope(AK, (lo, hi))
        t = timeit(lambda lo=lo, hi=hi: mrpi_zonotope(AK, (lo, hi)), 200)
        mrpi_rows.append(
            {"W": name, "s": s, "alpha": alpha, "generators": Z.n_generators, "time_ms": t * 1e3}
        )
    rec["mrpi"] = mrpi_rows

    lo, hi = boxes["paper-like"]
    Z = mrpi_zonotope(AK, (lo, hi))
    t_alg1_full = timeit(lambda: hrep_by_projection(Z), 200)
    H_full = hrep_by_projection(Z)
    # exact volumes for the full Z: the heading-frame A_K decouples (p_x, v) from (p_y, theta),
    # so Z = Z_xv x Z_ytheta and the Algorithm-1 polytope = P_xy x P_vtheta (product of areas).
    G = Z.generators
    dec = bool(np.all((np.abs(G[[0, 2]]).sum(0) == 0) | (np.abs(G[[1, 3]]).sum(0) == 0)))
    full = {"generators": Z.n_generators, "alg1_rows": H_full.n_constraints,
            "alg1_time_ms": t_alg1_full * 1e3, "decoupled": dec}
    if dec:
        vol_Z = Zonotope(Z.center[[0, 2]], G[[0, 2]]).area() * Zonotope(
            Z.center[[1, 3]], G[[1, 3]]
        ).area()
        vol_P = Zonotope(Z.center[[0, 1]], G[[0, 1]]).area() * Zonotope(
            Z.center[[2, 3]], G[[2, 3]]
        ).area()
        full["volume_ratio"] = vol_P / vol_Z
    rec["full_Z"] = full

    Zr = Z.order_reduction(4.0)
    m = Zr.n_generators
    xi = np.array(list(itertools.product([-1.0, 1.0], repeat=m)))
    corners = Zr.center + xi @ Zr.generators.T

    def v_to_h() -> int:
        hull = ConvexHull(corners)
        V = corners[hull.vertices]
        mat = cdd.Matrix(np.c_[np.ones(len(V)), V].tolist(), number_type="float")
        mat.rep_type = cdd.RepType.GENERATOR
        ineq = cdd.Polyhedron(mat).get_inequalities()
        return ineq.row_size

    t0 = time.perf_counter()
    hull = ConvexHull(corners)
    t_qhull = time.perf_counter() - t0
    V = corners[hull.vertices]
    t0 = time.perf_counter()
    mat = cdd.Matrix(np.c_[np.ones(len(V)), V].tolist(), number_type="float")
    mat.rep_type = cdd.RepType.GENERATOR
    n_facets = cdd.Polyhedron(mat).get_inequalities().row_size
    t_cdd = time.perf_counter() - t0
    t_alg1 = timeit(lambda: hrep_by_projection(Zr), 200)
    H = hrep_by_projection(Zr)
    vol_Z = float(hull.volume)
    vol_P = hpoly_volume(H, Zr.center)
    rec["reduced_Z"] = {
        "generators": m,
        "vertices": len(V),
        "facets_cdd": n_facets,
        "alg1_rows": H.n_constraints,
        "qhull_vertex_time_ms": t_qhull * 1e3,
        "cdd_v_to_h_time_ms": t_cdd * 1e3,
        "alg1_time_ms": t_alg1 * 1e3,
        "time_ratio_cdd_over_alg1": t_cdd / t_alg1,
        "time_ratio_qhull_plus_cdd_over_alg1": (t_qhull + t_cdd) / t_alg1,
        "volume_Z": vol_Z,
        "volume_alg1": vol_P,
        "volume_ratio": vol_P / vol_Z,
    }
    del v_to_h

    # 2-D MVIE: ours vs cvxpy + Clarabel
    rng = np.random.default_rng(0)
    mv = []
    for _ in range(20):
        pts = rng.normal(size=(int(rng.integers(6, 20)), 2)) * rng.uniform(1, 20, size=2)
        P = HPolytope.from_vertices(pts)
        t_ours = timeit(lambda P=P: maximum_volume_inscribed_ellipsoid(P), 50)
        E = maximum_volume_inscribed_ellipsoid(P)
        C = cp.Variable((2, 2), PSD=True)
        d = cp.Variable(2)
        prob = cp.Problem(
            cp.Maximize(cp.log_det(C)),
            [cp.norm(C @ a) + a @ d <= bi for a, bi in zip(P.A, P.b, strict=True)],
        )
        t0 = time.perf_counter()
        prob.solve(solver=cp.CLARABEL)
        t_cvx = time.perf_counter() - t0
        t_solver = float(prob.solver_stats.solve_time or np.nan)
        mv.append(
            {
                "rows": P.n_constraints,
                "ours_ms": t_ours * 1e3,
                "cvxpy_clarabel_ms": t_cvx * 1e3,
                "clarabel_solve_ms": t_solver * 1e3,
                "logdet_diff": float(np.log(np.linalg.det(E.C)) - prob.value),
            }
        )
    rec["mvie"] = mv
    RESULTS.mkdir(exist_ok=True)
    (RESULTS / "sets.json").write_text(json.dumps(rec, indent=1))

    r = rec["reduced_Z"]
    lines = [
        "# Set computations (benchmarks/sets.py)",
        "",
        "A_K = A + B K: kinematic bicycle linearized at v = 10 m/s (heading frame, theta = delta = 0),"
        f" dt = 0.05 s, wheelbase 2.7 m, LQR with Q = I, R = I; spectral radius {rho:.4f}.",
        "OPENBLAS_NUM_THREADS=1, shared 2-core machine (timings vary 30-50 % between runs).",
        "",
        "## mrpi_zonotope (Raković et al. 2005, eps = 1e-3, no order reduction)",
        "",
        "| W | s | alpha | generators | median time ms |",
        "|---|---|---|---|---|",
    ]
    for row in mrpi_rows:
        lines.append(
            f"| {row['W']} | {row['s']} | {row['alpha']:.2e} | {row['generators']} | "
            f"{row['time_ms']:.3f} |"
        )
    lines += [
        "",
        "## Algorithm 1 (projection onto (p_x, p_y) and (v, theta)) vs full V->H",
        "",
        f"Full Z (paper-like W): {full['generators']} generators; Algorithm 1 gives "
        f"{full['alg1_rows']} rows in {full['alg1_time_ms']:.3f} ms."
        + (
            f" Exact volume ratio vol(Alg. 1) / vol(Z) = {full['volume_ratio']:.3f} (A_K decouples"
            " (p_x, v) from (p_y, theta), so both volumes are products of 2-D areas)."
            if dec
            else ""
        )
        + " A full V->H of this Z is out of reach (~10^5-10^6 vertices).",
        "",
        f"Z reduced to order 4 (Girard): {r['generators']} generators, {r['vertices']} vertices.",
        "",
        "| method | rows | time ms |",
        "|---|---|---|",
        f"| Algorithm 1 | {r['alg1_rows']} | {r['alg1_time_ms']:.3f} |",
        f"| pycddlib V->H (given the vertices) | {r['facets_cdd']} | {r['cdd_v_to_h_time_ms']:.1f} |",
        f"| qhull vertex enumeration of the 2^{r['generators']} corners | - | "
        f"{r['qhull_vertex_time_ms']:.1f} |",
        "",
        f"Time ratio cdd / Algorithm 1: {r['time_ratio_cdd_over_alg1']:.0f}x "
        f"(qhull + cdd: {r['time_ratio_qhull_plus_cdd_over_alg1']:.0f}x). "
        f"Volume ratio vol(Algorithm-1 polytope) / vol(Z) = {r['volume_ratio']:.3f} "
        "(qhull volumes; Algorithm 1 is an outer approximation).",
        "",
        "## 2-D MVIE: compiled barrier Newton vs cvxpy + Clarabel (20 random polygons)",
        "",
        f"Median times: ours {np.median([x['ours_ms'] for x in mv]):.3f} ms, cvxpy+Clarabel "
        f"{np.median([x['cvxpy_clarabel_ms'] for x in mv]):.1f} ms (Clarabel solve alone "
        f"{np.median([x['clarabel_solve_ms'] for x in mv]):.2f} ms); "
        f"max |log det C_ours - log det C_clarabel| = "
        f"{np.max(np.abs([x['logdet_diff'] for x in mv])):.1e} "
        f"(positive = ours larger: {np.max([x['logdet_diff'] for x in mv]):.1e}).",
    ]
    md = "\n".join(lines) + "\n"
    (RESULTS / "sets.md").write_text(md)
    print(md)


if __name__ == "__main__":
    main()
