#!/usr/bin/env python3
"""Set computations of the tube: mRPI timing and reduction, Algorithm 1 vs a full 4-D V->H, MVIE.

All sets are those of the tube MPC with its default configuration (``MPCConfig()``): the
heading-frame LQR closed loop ``A_K`` and the local disturbance zonotope ``W_local`` that
``TubeMPC.tube(v, theta_ref, W)`` builds (a rotated box plus the heading-quantization
inflation), for a global disturbance box ``W``.

* ``mrpi_zonotope`` (Raković et al. 2005, eps = 1e-3): ``s``, ``alpha``, generators and time,
  unreduced and reduced to order 4.
* Order reduction (``max_order``): generators, time, and the support-function ratio
  ``h_S(d) / h_Z(d)`` of the reduced RPI set ``S`` to the unreduced ``Z`` (centered parts) over
  20 000 random unit directions, over the position-plane directions that the MPC tightens
  (``[cos phi, sin phi, 0, 0]``) and for the input tightening ``h_{K S}(±e_i)``; invariance of
  ``S`` re-checked on the same directions. The previous method (Girard's box reduction scaled
  uniformly until invariant) is reported for comparison.
* Algorithm 1 (``hrep_by_projection``, planes (p_x, p_y), (v, theta)) against a full V->H of
  the same zonotope with pycddlib (benchmark-only): the vertices are enumerated exactly
  (facets of a zonotope in general position), then cdd converts them. Time ratio, and volume
  ratio vol(Algorithm-1 polytope) / vol(Z) from closed forms (vol Z = 2^n sum |det G_S| over
  n-subsets; the Algorithm-1 polytope is the product of two 2-D zonotopes). Run on the reduced
  sets (16 and 24 generators); the unreduced Z (hundreds of generators, ~10^7 vertices) is out
  of reach of any V->H, but at theta_ref = 0 the closed loop decouples (p_x, v) from
  (p_y, theta), so its exact volume ratio is still available and reported.
* The compiled 2-D MVIE against cvxpy + Clarabel: time and log-det agreement.

Usage::

    OPENBLAS_NUM_THREADS=1 python benchmarks/sets.py [--markdown-only]

(about 6 minutes, most of it the exact cdd conversion). Writes ``benchmarks/results/sets.md``
and ``sets.json``. Needs ``pip install .[bench]`` (pycddlib >= 3 builds against the system
cddlib and GMP: ``apt-get install libcdd-dev libgmp-dev``).
"""

from __future__ import annotations

import itertools
import json
import platform
import sys
import time
import warnings
from collections.abc import Callable
from fractions import Fraction
from functools import partial
from importlib.metadata import version
from math import comb
from pathlib import Path
from typing import Any

import cdd
import cdd.gmp
import cvxpy as cp
import numpy as np
from numpy.typing import NDArray
from scipy.spatial import ConvexHull, HalfspaceIntersection

from safe_tube_env.control.invariant import (
    hrep_by_projection,
    invariance_gamma,
    mrpi_parameters,
    mrpi_zonotope,
)
from safe_tube_env.control.mpc import MPCConfig, TubeMPC
from safe_tube_env.geometry import HPolytope, Zonotope, maximum_volume_inscribed_ellipsoid
from safe_tube_env.provenance import with_provenance

RESULTS = Path(__file__).resolve().parent / "results"
FloatArray = NDArray[np.float64]

W_BOXES = {
    "paper-like": (np.array([-0.05, -0.05, -0.1, -0.02]), np.array([0.05, 0.05, 0.1, 0.02])),
    "small": (-np.array([0.01, 0.01, 0.02, 0.005]), np.array([0.01, 0.01, 0.02, 0.005])),
    "large, off-center": (np.array([-0.1, -0.3, -0.2, -0.05]), np.array([0.3, 0.1, 0.4, 0.05])),
}


def timeit(fn: Callable[[], object], reps: int) -> float:
    """Median wall time of ``fn()`` over ``reps`` calls after one warm-up call, s."""
    fn()
    ts = []
    for _ in range(reps):
        t0 = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t0)
    return float(np.median(ts))


def unit_directions(n_dir: int, n: int, seed: int) -> FloatArray:
    D = np.random.default_rng(seed).normal(size=(n_dir, n))
    return np.asarray(D / np.linalg.norm(D, axis=1, keepdims=True))


def zonotope_vertices(Z: Zonotope) -> tuple[FloatArray, NDArray[np.int64]]:
    """Vertices (float) and their sign vectors of a zonotope in general position (facets).

    A facet is spanned by n - 1 generators S with normal f; its vertices are
    ``c + sum_{i not in S} s sign(f^T g_i) g_i + sum_{i in S} ±g_i``, s = ±1. Checked against the
    vertex count ``2 sum_{k<n} C(m - 1, k)`` of a zonotope in general position.
    """
    c, G = Z.center, Z.generators
    n, m = G.shape
    subsets = np.array(list(itertools.combinations(range(m), n - 1)))
    f = np.linalg.svd(G[:, subsets].transpose(1, 2, 0))[2][:, -1, :]
    proj = f @ G
    in_s = np.zeros_like(proj, dtype=bool)
    np.put_along_axis(in_s, subsets, True, axis=1)
    base = np.where(in_s, 0.0, np.sign(proj))
    signs = np.array(list(itertools.product([-1.0, 1.0], repeat=n - 1)))
    xis = []
    for sgn in (1.0, -1.0):
        xi = np.repeat(sgn * base[:, None, :], len(signs), axis=1)
        for j in range(n - 1):
            xi[np.arange(len(subsets)), :, subsets[:, j]] = signs[:, j]
        xis.append(xi.reshape(-1, m))
    XI = np.unique(np.vstack(xis), axis=0)
    expected = 2 * sum(comb(m - 1, k) for k in range(n))
    if len(XI) != expected:
        raise RuntimeError(f"{len(XI)} vertices, expected {expected}: not in general position")
    return np.asarray(c + XI @ G.T), XI.astype(np.int64)


def zonotope_volume(G: FloatArray) -> float:
    """``vol(G [-1, 1]^m) = 2^n sum_{|S| = n} |det G_S|`` (exact)."""
    n, m = G.shape
    S = np.array(list(itertools.combinations(range(m), n)))
    return float(2.0**n * np.abs(np.linalg.det(G[:, S].transpose(1, 0, 2))).sum())


def algorithm1_volume(Z: Zonotope) -> float:
    """Volume of the Algorithm-1 polytope = area(proj_(0,1) Z) * area(proj_(2,3) Z)."""
    G = Z.generators
    return Zonotope(Z.center[:2], G[:2]).area() * Zonotope(Z.center[2:], G[2:]).area()


def cdd_v_to_h(V: FloatArray) -> tuple[FloatArray, FloatArray]:
    """pycddlib V->H of conv(V) in floating point: ``(A, b)`` with ``A x <= b``."""
    mat = cdd.matrix_from_array(np.c_[np.ones(len(V)), V], rep_type=cdd.RepType.GENERATOR)
    ineq = np.array(cdd.copy_inequalities(cdd.polyhedron_from_matrix(mat)).array)
    return -ineq[:, 1:], ineq[:, 0]


def cdd_v_to_h_exact(Z: Zonotope, XI: NDArray[np.int64]) -> tuple[FloatArray, FloatArray]:
    """pycddlib V->H in exact rational (GMP) arithmetic of the exact vertices ``c + G xi``.

    The float vertices of a zonotope are not exactly coplanar on its facets; exact arithmetic
    on them would split every facet. So the vertices are formed exactly from the (binary
    rational) float center and generators.
    """
    c = [Fraction(float(x)) for x in Z.center]
    G = [[Fraction(float(x)) for x in row] for row in Z.generators]
    rows = []
    for xi in XI.tolist():
        rows.append(
            [Fraction(1)]
            + [c[k] + sum(g * s for g, s in zip(G[k], xi, strict=True)) for k in range(len(c))]
        )
    mat = cdd.gmp.matrix_from_array(rows, rep_type=cdd.RepType.GENERATOR)
    ineq = np.array(
        [
            [float(x) for x in r]
            for r in cdd.gmp.copy_inequalities(cdd.gmp.polyhedron_from_matrix(mat)).array
        ]
    )
    return -ineq[:, 1:], ineq[:, 0]


def hrep_check(
    A: FloatArray, b: FloatArray, V: FloatArray, center: FloatArray
) -> tuple[bool, float]:
    """(every vertex satisfies the rows, volume of {A x <= b} by qhull or nan if it fails)."""
    nr = np.linalg.norm(A, axis=1)
    An, bn = A / nr[:, None], b / nr
    ok = bool(np.all(V @ An.T <= bn + 1e-9 * (1 + np.abs(V).max())))
    try:
        pts = HalfspaceIntersection(np.c_[An, -bn], center).intersections
        vol = float(ConvexHull(pts).volume)
    except Exception:  # qhull rejects an unbounded or inconsistent H-rep
        vol = float("nan")
    return ok, vol


def bench_mrpi(mpc: TubeMPC) -> list[dict[str, Any]]:
    rows = []
    for v, th in ((3.0, 0.0), (10.0, 0.0), (10.0, 0.3), (25.0, 0.3)):
        for name, (lo, hi) in W_BOXES.items():
            ts = mpc.tube(v, th, (lo, hi))
            A, Wl = ts.lqr.A_K, ts.W_local
            s, alpha = mrpi_parameters(A, Wl)
            Z = mrpi_zonotope(A, Wl)
            Z4 = mrpi_zonotope(A, Wl, max_order=4.0)
            rows.append(
                {
                    "v": v,
                    "theta_ref": th,
                    "W": name,
                    "spectral_radius": float(np.max(np.abs(np.linalg.eigvals(A)))),
                    "s": s,
                    "alpha": alpha,
                    "generators": Z.n_generators,
                    "generators_merged": Z.reduce_parallel().n_generators,
                    "time_ms": timeit(partial(mrpi_zonotope, A, Wl), 100) * 1e3,
                    "generators_order4": Z4.n_generators,
                    "time_order4_ms": timeit(partial(mrpi_zonotope, A, Wl, max_order=4.0), 10)
                    * 1e3,
                }
            )
    return rows


def bench_reduction(mpc: TubeMPC, v: float, th: float) -> dict[str, Any]:
    lo, hi = W_BOXES["paper-like"]
    ts = mpc.tube(v, th, (lo, hi))
    A, Wl, K = ts.lqr.A_K, ts.W_local, ts.lqr.K_loc
    Z = mrpi_zonotope(A, Wl)
    D = unit_directions(20_000, 4, 1)
    phi = np.linspace(0, 2 * np.pi, 720, endpoint=False)
    Dpos = np.column_stack([np.cos(phi), np.sin(phi), np.zeros_like(phi), np.zeros_like(phi)])
    eye = np.vstack([np.eye(2), -np.eye(2)])

    def centered(S: Zonotope, dirs: FloatArray) -> FloatArray:
        return np.asarray(S.support(dirs) - dirs @ S.center)

    hz, hz_pos, hz_u = centered(Z, D), centered(Z, Dpos), centered(Z.linear_map(K), eye)
    rows = []
    for order in (2.0, 3.0, 4.0, 6.0, 8.0):
        S = mrpi_zonotope(A, Wl, max_order=order)
        t = timeit(partial(mrpi_zonotope, A, Wl, max_order=order), 5)
        r = centered(S, D) / hz
        slack = S.support(D) - S.linear_map(A).support(D) - Wl.support(D)
        W0 = Zonotope(np.zeros(4), Wl.generators)
        gamma = invariance_gamma(A, S.generators, W0.generators)
        rows.append(
            {
                "max_order": order,
                "generators": S.n_generators,
                "time_ms": t * 1e3,
                "ratio_mean": float(r.mean()),
                "ratio_median": float(np.median(r)),
                "ratio_max": float(r.max()),
                "ratio_min": float(r.min()),
                "ratio_position_max": float((centered(S, Dpos) / hz_pos).max()),
                "ratio_position_mean": float((centered(S, Dpos) / hz_pos).mean()),
                "ratio_input_max": float((centered(S.linear_map(K), eye) / hz_u).max()),
                "rpi_min_slack": float(slack.min()),
                "rpi_gamma": gamma,
            }
        )
    old = []
    W0g = Zonotope(np.zeros(4), Wl.generators).generators
    for order in (2.0, 4.0, 6.0, 8.0):
        Zg = Z.order_reduction(order)
        g = invariance_gamma(A, Zg.generators, W0g)
        rec: dict[str, Any] = {"max_order": order, "gamma": g}
        if np.isfinite(g):
            r = centered(Zg.scale(max(1.0, g)), D) / hz
            rec.update(ratio_mean=float(r.mean()), ratio_max=float(r.max()))
        old.append(rec)
    return {
        "v": v,
        "theta_ref": th,
        "unreduced_generators": Z.n_generators,
        "n_directions": len(D),
        "rows": rows,
        "previous_method": old,
    }


def bench_algorithm1(mpc: TubeMPC) -> dict[str, Any]:
    lo, hi = W_BOXES["paper-like"]
    out: dict[str, Any] = {"cases": []}
    # unreduced Z at theta_ref = 0: decoupled, exact volumes as products of 2-D areas
    ts = mpc.tube(10.0, 0.0, (lo, hi))
    Z = mrpi_zonotope(ts.lqr.A_K, ts.W_local)
    G = Z.generators
    dec = bool(np.all((np.abs(G[[0, 2]]).sum(0) == 0) | (np.abs(G[[1, 3]]).sum(0) == 0)))
    full: dict[str, Any] = {
        "generators": Z.n_generators,
        "decoupled": dec,
        "alg1_rows": hrep_by_projection(Z).n_constraints,
        "alg1_time_ms": timeit(partial(hrep_by_projection, Z), 200) * 1e3,
        "vertices_if_generic": 2 * sum(comb(Z.n_generators - 1, k) for k in range(4)),
    }
    if dec:
        vol_z = (
            Zonotope(Z.center[[0, 2]], G[[0, 2]]).area()
            * Zonotope(Z.center[[1, 3]], G[[1, 3]]).area()
        )
        full["volume_ratio"] = algorithm1_volume(Z) / vol_z
    out["full_Z_theta0"] = full
    ts = mpc.tube(10.0, 0.3, (lo, hi))
    for order in (3.0, 4.0):
        Zr = mrpi_zonotope(ts.lqr.A_K, ts.W_local, max_order=order)
        t_alg1 = timeit(partial(hrep_by_projection, Zr), 500)
        H = hrep_by_projection(Zr)
        t0 = time.perf_counter()
        V, XI = zonotope_vertices(Zr)
        t_venum = time.perf_counter() - t0
        t0 = time.perf_counter()
        Ae, be = cdd_v_to_h_exact(Zr, XI)
        t_exact = time.perf_counter() - t0
        t_float = timeit(partial(cdd_v_to_h, V), 3)
        Af, bf = cdd_v_to_h(V)
        ok_e, vol_e = hrep_check(Ae, be, V, Zr.center)
        ok_f, vol_f = hrep_check(Af, bf, V, Zr.center)
        vol_z = zonotope_volume(Zr.generators)
        vol_p = algorithm1_volume(Zr)
        scale = 1.0 + float(np.abs(V).max())
        out["cases"].append(
            {
                "max_order": order,
                "generators": Zr.n_generators,
                "vertices": len(V),
                "facets_expected": 2 * comb(Zr.n_generators, 3),
                "facets_cdd_exact": len(Ae),
                "facets_cdd_float": len(Af),
                "cdd_exact_contains_vertices": ok_e,
                "cdd_float_contains_vertices": ok_f,
                "volume_cdd_exact": vol_e,
                "volume_cdd_float": vol_f,
                "alg1_rows": H.n_constraints,
                "alg1_time_ms": t_alg1 * 1e3,
                "vertex_enumeration_ms": t_venum * 1e3,
                "cdd_exact_ms": t_exact * 1e3,
                "cdd_float_ms": t_float * 1e3,
                "time_ratio_cdd_exact_over_alg1": t_exact / t_alg1,
                "time_ratio_cdd_float_over_alg1": t_float / t_alg1,
                "volume_Z": vol_z,
                "volume_alg1": vol_p,
                "volume_ratio": vol_p / vol_z,
                "alg1_contains_all_vertices": bool(np.all(H.contains(V, tol=1e-9 * scale))),
            }
        )
    return out


def mvie_cvxpy(P: HPolytope) -> tuple[float, float, float]:
    """(log det C, total cvxpy time s, Clarabel solve time s)."""
    C = cp.Variable((2, 2), PSD=True)
    d = cp.Variable(2)
    prob = cp.Problem(
        cp.Maximize(cp.log_det(C)),
        [cp.norm(C @ a) + a @ d <= bi for a, bi in zip(P.A, P.b, strict=True)],
    )
    t0 = time.perf_counter()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        prob.solve(solver=cp.CLARABEL)
    t_total = time.perf_counter() - t0
    return float(prob.value), t_total, float(prob.solver_stats.solve_time or np.nan)


def bench_mvie() -> list[dict[str, Any]]:
    rng = np.random.default_rng(0)
    rows = []
    for i in range(30):
        if i < 20:  # random polygons
            pts = rng.normal(size=(int(rng.integers(6, 20)), 2)) * rng.uniform(1, 20, size=2)
            kind = "random"
        else:  # road-like: thin (aspect 10-100), rotated, up to 40 rows
            k = int(rng.integers(6, 40))
            ang = np.sort(rng.uniform(0, 2 * np.pi, size=k))
            aspect = 10.0 ** rng.uniform(1, 2)
            pts = np.column_stack([np.cos(ang) * aspect, np.sin(ang)]) * 2.0
            th = rng.uniform(0, np.pi)
            R = np.array([[np.cos(th), -np.sin(th)], [np.sin(th), np.cos(th)]])
            pts = pts @ R.T + rng.uniform(-100, 100, size=2)
            kind = "thin"
        P = HPolytope.from_vertices(pts)
        t_ours = timeit(partial(maximum_volume_inscribed_ellipsoid, P), 50)
        E = maximum_volume_inscribed_ellipsoid(P)
        ref, t_cvx, t_solver = mvie_cvxpy(P)
        rows.append(
            {
                "kind": kind,
                "rows": P.n_constraints,
                "ours_ms": t_ours * 1e3,
                "cvxpy_clarabel_ms": t_cvx * 1e3,
                "clarabel_solve_ms": t_solver * 1e3,
                "logdet_diff": float(np.log(np.linalg.det(E.C)) - ref),
            }
        )
    return rows


def markdown(rec: dict[str, Any]) -> str:
    red = rec["reduction"]
    a1 = rec["algorithm1"]
    full = a1["full_Z_theta0"]
    mv = rec["mvie"]
    lines = [
        "# Set computations (benchmarks/sets.py)",
        "",
        "Tube of `TubeMPC(MPCConfig())`: heading-frame LQR closed loop `A_K` at the design speed v "
        "and the local disturbance zonotope `W_local` built by `TubeMPC.tube(v, theta_ref, W)` "
        "(rotated box + heading-quantization inflation). All numbers from one run of "
        "`benchmarks/sets.py` (OPENBLAS_NUM_THREADS=1, shared 2-core machine: absolute times "
        f"vary 30-50 % between runs; {rec['machine']}).",
        "",
        "## mrpi_zonotope (Raković et al. 2005, eps = 1e-3)",
        "",
        "| v m/s | theta_ref | W | rho(A_K) | s | alpha | generators | after exact merge "
        "| median ms | order 4: generators | order 4: median ms |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rec["mrpi"]:
        lines.append(
            f"| {r['v']:.0f} | {r['theta_ref']} | {r['W']} | {r['spectral_radius']:.4f} | "
            f"{r['s']} | {r['alpha']:.2e} | {r['generators']} | {r['generators_merged']} | "
            f"{r['time_ms']:.3f} | {r['generators_order4']} | {r['time_order4_ms']:.1f} |"
        )
    lines += [
        "",
        f"## Order reduction (v = {red['v']:.0f} m/s, theta_ref = {red['theta_ref']}, paper-like W;"
        f" unreduced Z: {red['unreduced_generators']} generators)",
        "",
        "`mrpi_zonotope(A_K, W, max_order=o)` returns an RPI set S (LP-scaled clustered template, "
        "see `control/invariant.py`). Support-function ratio h_S(d) / h_Z(d) of the centered "
        f"sets over {red['n_directions']} random unit directions d in R^4, over 720 "
        "position-plane directions [cos phi, sin phi, 0, 0] (what the MPC tightens X by), and "
        "for the input tightening h_{K S}(±e_i). Invariance: min over the same directions of "
        "h_S - h_{A_K S} - h_W (>= 0 means RPI on every sampled direction) and the exact "
        "factor gamma of the facet test (<= 1 means RPI).",
        "",
        "| max_order | generators | median ms | ratio mean | median | max | min "
        "| position-plane max (mean) | input max | min RPI slack | exact gamma |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in red["rows"]:
        lines.append(
            f"| {r['max_order']:.0f} | {r['generators']} | {r['time_ms']:.1f} | "
            f"{r['ratio_mean']:.3f} | {r['ratio_median']:.3f} | {r['ratio_max']:.3f} | "
            f"{r['ratio_min']:.3f} | {r['ratio_position_max']:.3f} "
            f"({r['ratio_position_mean']:.3f}) | {r['ratio_input_max']:.3f} | "
            f"{r['rpi_min_slack']:.1e} | {r['rpi_gamma']:.12f} |"
        )
    prev = []
    for r in red["previous_method"]:
        if np.isfinite(r["gamma"]):
            prev.append(
                f"order {r['max_order']:.0f}: gamma = {r['gamma']:.2f}, ratio mean "
                f"{r['ratio_mean']:.2f}, max {r['ratio_max']:.2f}"
            )
        else:
            prev.append(f"order {r['max_order']:.0f}: no finite gamma (not restorable)")
    lines += [
        "",
        "Previous method (Girard box reduction, then uniform scaling by the smallest gamma that "
        "makes it RPI): " + "; ".join(prev) + ". A ratio < 1 is possible: S need not contain the "
        "eps-outer approximation Z, only the minimal RPI set (which every RPI set contains).",
        "",
        "## Algorithm 1 (projections onto (p_x, p_y) and (v, theta)) vs full 4-D V->H (pycddlib)",
        "",
        f"pycddlib {rec['pycddlib_version']}. Same zonotope for both: the reduced tube sets at "
        "v = 10 m/s, theta_ref = 0.3. The full V->H needs the vertices: they are enumerated "
        "exactly from the facets (sign vectors), then cdd converts them, in exact rational "
        "(GMP) arithmetic on the exactly formed vertices c + G xi, and in floating point on the "
        "rounded vertices. Volumes: closed form vol Z = 2^4 sum |det G_S| and the product of the "
        "two projected areas for Algorithm 1; the cdd H-reps are checked (every vertex inside, "
        "facet count 2 C(m, 3), qhull volume of the H-rep).",
        "",
        "| Z | generators | vertices | Alg. 1 rows | Alg. 1 ms | vertex enum. ms "
        "| cdd exact: facets (expected), ms | exact / Alg. 1 time | cdd float: facets, ms "
        "| float H-rep correct? | vol Z | vol(cdd exact H-rep) | vol Alg. 1 | volume ratio "
        "Alg. 1 / Z | Alg. 1 holds every vertex |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for c in a1["cases"]:
        float_ok = (
            c["cdd_float_contains_vertices"]
            and c["facets_cdd_float"] == c["facets_expected"]
            and abs(c["volume_cdd_float"] / c["volume_Z"] - 1) < 1e-6
        )
        lines.append(
            f"| order {c['max_order']:.0f} | {c['generators']} | {c['vertices']} | "
            f"{c['alg1_rows']} | {c['alg1_time_ms']:.3f} | {c['vertex_enumeration_ms']:.0f} | "
            f"{c['facets_cdd_exact']} ({c['facets_expected']}), {c['cdd_exact_ms']:.0f} | "
            f"{c['time_ratio_cdd_exact_over_alg1']:.1e}x | {c['facets_cdd_float']}, "
            f"{c['cdd_float_ms']:.0f} | {'yes' if float_ok else 'no'} "
            f"(vol {c['volume_cdd_float']:.4g}) | {c['volume_Z']:.4e} | "
            f"{c['volume_cdd_exact']:.4e} | {c['volume_alg1']:.4e} | {c['volume_ratio']:.3f} | "
            f"{c['alg1_contains_all_vertices']} |"
        )
    lines.append("")
    for c in a1["cases"]:
        lines.append(
            f"Order {c['max_order']:.0f}: Algorithm 1 is "
            f"{c['time_ratio_cdd_exact_over_alg1']:.1e}x faster than exact cdd and "
            f"{c['time_ratio_cdd_float_over_alg1']:.0f}x faster than float cdd (both given the "
            f"vertices; vertex enumeration adds {c['vertex_enumeration_ms']:.0f} ms); its outer "
            f"polytope has {c['volume_ratio']:.2f}x the volume of Z."
        )
    lines += [
        "Float cdd is not reliable on these inputs (wrong facet count and no bounded H-rep at "
        "order 4), hence the exact run.",
        "",
        f"Unreduced Z (v = 10 m/s, theta_ref = 0): {full['generators']} generators, "
        f"~{full['vertices_if_generic']:.1e} vertices in general position, so no V->H; "
        f"Algorithm 1 gives {full['alg1_rows']} rows in {full['alg1_time_ms']:.3f} ms."
        + (
            f" Exact volume ratio vol(Alg. 1) / vol(Z) = {full['volume_ratio']:.3f} (A_K "
            "decouples (p_x, v) from (p_y, theta) at theta_ref = 0, so both volumes are "
            "products of 2-D areas)."
            if full["decoupled"]
            else ""
        ),
        "",
        "## 2-D MVIE: compiled barrier Newton vs cvxpy + Clarabel",
        "",
        "| polygons | n | rows (median) | ours median ms | cvxpy + Clarabel median ms "
        "| Clarabel solve median ms | max abs(log det ours - log det Clarabel) "
        "| max (ours - Clarabel) |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for kind in ("random", "thin"):
        sel = [x for x in mv if x["kind"] == kind]
        lines.append(
            f"| {kind} | {len(sel)} | {np.median([x['rows'] for x in sel]):.0f} | "
            f"{np.median([x['ours_ms'] for x in sel]):.3f} | "
            f"{np.median([x['cvxpy_clarabel_ms'] for x in sel]):.1f} | "
            f"{np.median([x['clarabel_solve_ms'] for x in sel]):.2f} | "
            f"{np.max(np.abs([x['logdet_diff'] for x in sel])):.1e} | "
            f"{np.max([x['logdet_diff'] for x in sel]):.1e} |"
        )
    speed = np.median([x["cvxpy_clarabel_ms"] / x["ours_ms"] for x in mv])
    solve = np.median([x["clarabel_solve_ms"] / x["ours_ms"] for x in mv])
    lines += [
        "",
        f"Median speed-up {speed:.0f}x over cvxpy + Clarabel ({solve:.0f}x over Clarabel's solve "
        "time alone). Positive log-det differences mean our ellipse is larger (both feasible).",
    ]
    return "\n".join(lines) + "\n"


def _nan_to_none(obj: Any) -> Any:
    """Strict JSON: NaN (e.g. the volume of float cdd's unbounded output) becomes null."""
    if isinstance(obj, float) and obj != obj:
        return None
    if isinstance(obj, dict):
        return {k: _nan_to_none(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_nan_to_none(v) for v in obj]
    return obj


def main() -> None:
    if "--markdown-only" in sys.argv:  # re-render sets.md from sets.json
        md = markdown(json.loads((RESULTS / "sets.json").read_text()))
        (RESULTS / "sets.md").write_text(md)
        print(md)
        return
    mpc = TubeMPC(MPCConfig())
    rec: dict[str, Any] = {
        "machine": platform.platform(),
        "pycddlib_version": version("pycddlib"),
    }
    rec["mrpi"] = bench_mrpi(mpc)
    rec["reduction"] = bench_reduction(mpc, 10.0, 0.3)
    rec["algorithm1"] = bench_algorithm1(mpc)
    rec["mvie"] = bench_mvie()
    RESULTS.mkdir(exist_ok=True)
    (RESULTS / "sets.json").write_text(json.dumps(_nan_to_none(rec), indent=1, allow_nan=False))
    md = markdown(rec)
    (RESULTS / "sets.md").write_text(with_provenance(md))
    print(md)


if __name__ == "__main__":
    main()
