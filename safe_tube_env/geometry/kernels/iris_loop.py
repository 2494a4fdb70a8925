"""The whole IRIS loop (Deits & Tedrake 2015) in 2-D as one compiled kernel, and its status
codes.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from safe_tube_env.geometry.kernels.hull import convex_hull
from safe_tube_env.geometry.kernels.jit import jit
from safe_tube_env.geometry.kernels.mvie import interior_start, mvie2d, mvie_value
from safe_tube_env.geometry.kernels.polygon import (
    clip_halfplane,
    halfplanes_polygon,
    origin_closest,
    polygon_area,
    polygon_closest_pair,
    separator,
)

FloatArray = NDArray[np.float64]

__all__ = [
    "CONFLICT",
    "ERR_DEGENERATE_REGION",
    "ERR_DOMAIN_EMPTY",
    "ERR_DOMAIN_UNBOUNDED",
    "ERR_SEED_IN_OBSTACLE",
    "ERR_SEED_OUTSIDE_DOMAIN",
    "MAX_ITER",
    "OK",
    "iris_kernel",
]


# status codes of iris_kernel
OK = 0
MAX_ITER = 1
CONFLICT = 2
ERR_SEED_OUTSIDE_DOMAIN = -1
ERR_SEED_IN_OBSTACLE = -2
ERR_DOMAIN_UNBOUNDED = -3
ERR_DOMAIN_EMPTY = -4
ERR_DEGENERATE_REGION = -5


# ----------------------------------------------------------------------------- IRIS
@jit
def iris_kernel(
    RV: FloatArray,
    RS: NDArray[np.int64],
    Ad_in: FloatArray,
    bd_in: FloatArray,
    seed: FloatArray,
    req: FloatArray,
    max_iter: int,
    rel_tol: float,
    r0: float,
    warm: bool,
    C0: FloatArray,
    d0: FloatArray,
    gap: float,
) -> tuple[
    int,
    int,
    int,
    FloatArray,
    FloatArray,
    FloatArray,
    FloatArray,
    NDArray[np.bool_],
    FloatArray,
    float,
]:
    """The whole IRIS loop (Deits & Tedrake 2015, Alg. 1-2) in 2-D.

    Returns (status, iterations, n_required_kept, A, b, z_ellipse, vertices, conflicting mask,
    polygon-vertex info, area).
    """
    n_obs = RS.shape[0] - 1
    md = Ad_in.shape[0]
    nreq = req.shape[0]
    conflicting = np.zeros(n_obs, dtype=np.bool_)
    empty2 = np.zeros((0, 2))
    empty1 = np.zeros(0)
    z_out = np.zeros(5)
    # --- domain: normalized rows, polygon, boundedness
    Ad = np.empty((md, 2))
    bd = np.empty(md)
    for i in range(md):
        nrm = math.sqrt(Ad_in[i, 0] ** 2 + Ad_in[i, 1] ** 2)
        if nrm == 0.0:
            return ERR_DOMAIN_EMPTY, 0, 0, empty2, empty1, z_out, empty2, conflicting, empty2, 0.0
        Ad[i, 0] = Ad_in[i, 0] / nrm
        Ad[i, 1] = Ad_in[i, 1] / nrm
        bd[i] = bd_in[i] / nrm
    ang = np.empty(md)
    for i in range(md):
        ang[i] = math.atan2(Ad[i, 1], Ad[i, 0])
    ang = np.sort(ang)
    maxgap = ang[0] + 2.0 * math.pi - ang[md - 1] if md > 0 else 2.0 * math.pi
    for i in range(md - 1):
        maxgap = max(maxgap, ang[i + 1] - ang[i])
    if md < 3 or maxgap >= math.pi - 1e-12:
        return ERR_DOMAIN_UNBOUNDED, 0, 0, empty2, empty1, z_out, empty2, conflicting, empty2, 0.0
    DV = halfplanes_polygon(Ad, bd)
    ndv = DV.shape[0]
    if ndv < 3 or polygon_area(DV, ndv) <= 0.0:
        return ERR_DOMAIN_EMPTY, 0, 0, empty2, empty1, z_out, empty2, conflicting, empty2, 0.0
    scale = 1.0
    for i in range(ndv):
        scale = max(scale, abs(DV[i, 0]), abs(DV[i, 1]))
    tol = 1e-12 * scale
    sx, sy = seed[0], seed[1]
    for i in range(md):
        if Ad[i, 0] * sx + Ad[i, 1] * sy > bd[i] + 1e-9 * scale:
            return (
                ERR_SEED_OUTSIDE_DOMAIN,
                0,
                0,
                empty2,
                empty1,
                z_out,
                empty2,
                conflicting,
                empty2,
                0.0,
            )
    # --- obstacle hulls
    OS = np.zeros(n_obs + 1, dtype=np.int64)
    OV = np.empty((max(RV.shape[0], 1), 2))
    for k in range(n_obs):
        Hk = convex_hull(RV[RS[k] : RS[k + 1]])
        h = Hk.shape[0]
        OV[OS[k] : OS[k] + h] = Hk
        OS[k + 1] = OS[k] + h
    active = np.ones(n_obs, dtype=np.bool_)
    for k in range(n_obs):
        for i in range(md):
            allout = True
            for v in range(OS[k], OS[k + 1]):
                if Ad[i, 0] * OV[v, 0] + Ad[i, 1] * OV[v, 1] < bd[i]:
                    allout = False
                    break
            if allout:
                active[k] = False
                break
    # --- seed and required points
    Pts = np.empty((nreq + 1, 2))
    Pts[0, 0] = sx
    Pts[0, 1] = sy
    seedpt = Pts[:1].copy()
    dseed = np.inf
    for k in range(n_obs):
        if not active[k]:
            continue
        dk0, _, _ = polygon_closest_pair(OV[OS[k] : OS[k + 1]], seedpt)
        _, _, _, mg = separator(seedpt, OV[OS[k] : OS[k + 1]])
        if dk0 <= tol or mg <= tol:
            conflicting[k] = True
            return (
                ERR_SEED_IN_OBSTACLE,
                0,
                0,
                empty2,
                empty1,
                z_out,
                empty2,
                conflicting,
                empty2,
                0.0,
            )
        dseed = min(dseed, dk0)
    kept = 0
    status = OK
    for j in range(nreq):
        rx, ry = req[j, 0], req[j, 1]
        inside = True
        for i in range(md):
            if Ad[i, 0] * rx + Ad[i, 1] * ry > bd[i] + 1e-9 * scale:
                inside = False
        if not inside:
            status = CONFLICT
            break
        Pts[j + 1, 0] = rx
        Pts[j + 1, 1] = ry
        PH = convex_hull(Pts[: j + 2])
        clash = False
        for k in range(n_obs):
            if not active[k]:
                continue
            _, _, _, mg = separator(PH, OV[OS[k] : OS[k + 1]])
            if mg <= tol:
                conflicting[k] = True
                clash = True
        if clash:
            status = CONFLICT
            break
        kept = j + 1
    PH = convex_hull(Pts[: kept + 1])
    nP = kept + 1
    # --- initial ellipse
    C = np.zeros((2, 2))
    d = np.zeros(2)
    use_warm = False
    if warm:
        det0 = C0[0, 0] * C0[1, 1] - C0[0, 1] * C0[1, 0]
        if C0[0, 0] > 0.0 and det0 > 0.0 and abs(C0[0, 1] - C0[1, 0]) <= 1e-12 * abs(C0[0, 0]):
            iC00 = C0[1, 1] / det0
            iC01 = -C0[0, 1] / det0
            iC11 = C0[0, 0] / det0
            beta = 1.0
            Y = np.empty((OV.shape[0], 2))
            for k in range(n_obs):
                if not active[k]:
                    continue
                for v in range(OS[k], OS[k + 1]):
                    ux = OV[v, 0] - d0[0]
                    uy = OV[v, 1] - d0[1]
                    Y[v, 0] = iC00 * ux + iC01 * uy
                    Y[v, 1] = iC01 * ux + iC11 * uy
                dk, _, _ = origin_closest(Y[OS[k] : OS[k + 1]])
                beta = min(beta, 0.99 * dk)
            if beta > 1e-6:
                use_warm = True
                C[0, 0] = beta * C0[0, 0]
                C[0, 1] = beta * C0[0, 1]
                C[1, 0] = beta * C0[0, 1]
                C[1, 1] = beta * C0[1, 1]
                d[0] = d0[0]
                d[1] = d0[1]
    if not use_warm:
        r = r0
        if 0.5 * dseed < r:
            r = 0.5 * dseed
        C[0, 0] = r
        C[1, 1] = r
        d[0] = sx
        d[1] = sy
    # --- buffers
    max_rows = md + n_obs
    A = np.empty((max_rows, 2))
    b = np.empty(max_rows)
    A[:md] = Ad
    b[:md] = bd
    nvmax = ndv + n_obs + 4
    Vb0 = np.empty((nvmax, 2))
    Vb1 = np.empty((nvmax, 2))
    best_area = -1.0
    best_A = np.empty((max_rows, 2))
    best_b = np.empty(max_rows)
    best_rows = 0
    best_V = np.empty((nvmax, 2))
    best_nv = 0
    best_z = np.zeros(5)
    dist = np.empty(n_obs)
    ystar = np.empty((n_obs, 2))
    excluded = np.zeros(n_obs, dtype=np.bool_)
    Y = np.empty((OV.shape[0], 2))
    det_prev = C[0, 0] * C[1, 1] - C[0, 1] * C[1, 0]
    iters = 0
    converged = False
    for it in range(max_iter):
        iters = it + 1
        det = C[0, 0] * C[1, 1] - C[0, 1] * C[1, 0]
        i00 = C[1, 1] / det
        i01 = -C[0, 1] / det
        i11 = C[0, 0] / det
        # (1) separating lines, obstacles by whitened distance
        for k in range(n_obs):
            if not active[k]:
                dist[k] = np.inf
                continue
            for v in range(OS[k], OS[k + 1]):
                ux = OV[v, 0] - d[0]
                uy = OV[v, 1] - d[1]
                Y[v, 0] = i00 * ux + i01 * uy
                Y[v, 1] = i01 * ux + i11 * uy
            dk, yx, yy = origin_closest(Y[OS[k] : OS[k + 1]])
            dist[k] = dk
            ystar[k, 0] = yx
            ystar[k, 1] = yy
        order = np.argsort(dist)
        for k in range(n_obs):
            excluded[k] = not active[k]
        nr = md
        for oi in range(n_obs):
            k = order[oi]
            if excluded[k]:
                continue
            Ok = OV[OS[k] : OS[k + 1]]
            a0 = 0.0
            a1 = 0.0
            have = False
            if dist[k] > 1e-12:
                # tangent of the ellipse level set at the closest point: normal C^-T y*
                a0 = i00 * ystar[k, 0] + i01 * ystar[k, 1]
                a1 = i01 * ystar[k, 0] + i11 * ystar[k, 1]
                nrm = math.sqrt(a0 * a0 + a1 * a1)
                if nrm > 0.0:
                    a0 /= nrm
                    a1 /= nrm
                    have = True
            bb = 0.0
            if have:
                bb = np.inf
                for v in range(Ok.shape[0]):
                    bb = min(bb, a0 * Ok[v, 0] + a1 * Ok[v, 1])
                for p in range(nP):
                    if a0 * Pts[p, 0] + a1 * Pts[p, 1] > bb:
                        have = False
                        break
            if not have:
                # move the line: the (near) max-margin separator between the obstacle and
                # conv(seed ∪ kept required points), shifted to touch the obstacle; its margin is
                # > tol > 0 by the prefix selection above (same computation, same hull)
                a0, a1, bb, _ = separator(PH, Ok)
            A[nr, 0] = a0
            A[nr, 1] = a1
            b[nr] = bb
            nr += 1
            excluded[k] = True
            for j in range(n_obs):
                if excluded[j]:
                    continue
                allout = True
                for v in range(OS[j], OS[j + 1]):
                    if a0 * OV[v, 0] + a1 * OV[v, 1] < bb:
                        allout = False
                        break
                if allout:
                    excluded[j] = True
        # polygon of the region
        nv = ndv
        Vb0[:ndv] = DV
        for i in range(md, nr):
            nv = clip_halfplane(Vb0, nv, A[i, 0], A[i, 1], b[i], Vb1)
            Vb0, Vb1 = Vb1, Vb0
        area = polygon_area(Vb0, nv) if nv >= 3 else 0.0
        if area <= 1e-14 * scale * scale:
            if best_area < 0.0:
                return (
                    ERR_DEGENERATE_REGION,
                    iters,
                    kept,
                    empty2,
                    empty1,
                    z_out,
                    empty2,
                    conflicting,
                    empty2,
                    0.0,
                )
            break
        # (2) maximum-volume inscribed ellipse, warm-started from the current one when feasible
        z0 = np.empty(5)
        z0[0] = 0.98 * C[0, 0]
        z0[1] = 0.98 * C[0, 1]
        z0[2] = 0.98 * C[1, 1]
        z0[3] = d[0]
        z0[4] = d[1]
        t0 = 1e3  # warm start: the previous ellipse is close to the new optimum
        if not np.isfinite(mvie_value(z0, A, b, nr, 1.0)):
            z0 = interior_start(A, b, nr, Vb0, nv)
            t0 = 1.0
        z, ok, _ = mvie2d(A, b, nr, z0, gap, 300, t0, 30.0)
        if not ok:
            z = interior_start(A, b, nr, Vb0, nv)
        if area > best_area:
            best_area = area
            best_rows = nr
            best_A[:nr] = A[:nr]
            best_b[:nr] = b[:nr]
            best_nv = nv
            best_V[:nv] = Vb0[:nv]
            best_z[:] = z
        C[0, 0] = z[0]
        C[0, 1] = z[1]
        C[1, 0] = z[1]
        C[1, 1] = z[2]
        d[0] = z[3]
        d[1] = z[4]
        det_new = z[0] * z[2] - z[1] * z[1]
        if (det_new - det_prev) / det_prev < rel_tol:
            converged = True
            break
        det_prev = det_new
    if status == OK and not converged:
        status = MAX_ITER
    # drop redundant rows: a row is needed iff it holds an edge (>= 2 polygon vertices on it)
    keep_A = np.empty((best_rows, 2))
    keep_b = np.empty(best_rows)
    nk = 0
    vt = 1e-9 * scale
    for i in range(best_rows):
        cnt = 0
        for v in range(best_nv):
            if abs(best_A[i, 0] * best_V[v, 0] + best_A[i, 1] * best_V[v, 1] - best_b[i]) <= vt:
                cnt += 1
        if cnt >= 2:
            dup = False
            for j in range(nk):
                if (
                    abs(keep_A[j, 0] - best_A[i, 0]) <= 1e-12
                    and abs(keep_A[j, 1] - best_A[i, 1]) <= 1e-12
                    and abs(keep_b[j] - best_b[i]) <= vt
                ):
                    dup = True
                    break
            if not dup:
                keep_A[nk] = best_A[i]
                keep_b[nk] = best_b[i]
                nk += 1
    return (
        status,
        iters,
        kept,
        keep_A[:nk].copy(),
        keep_b[:nk].copy(),
        best_z,
        best_V[:best_nv].copy(),
        conflicting,
        OV[: OS[n_obs]].copy(),
        best_area,
    )
