"""Compiled kernels of the LTV MPC (numba, ``cache=True``): the per-solve linearization,
condensing, cost, tightening and constraint rows in one pass over preallocated arrays, and the
offsets ``P_*`` of the packed scalar parameters.
"""

from __future__ import annotations

import math

import numba
import numpy as np
from numpy.typing import NDArray

from safe_tube_env.dynamics import sinc_prime_scalar, sinc_scalar

FloatArray = NDArray[np.float64]

__all__ = [
    "N_PRM",
    "P_DT",
    "P_DTH_HI",
    "P_DTH_LO",
    "P_L",
    "P_LEN",
    "P_PE",
    "P_Q",
    "P_R",
    "P_SPREAD_HI",
    "P_SPREAD_LO",
    "P_TTS",
    "P_U_HI",
    "P_U_LO",
    "P_V_HI",
    "P_V_LO",
    "P_WID",
    "P_WT",
    "P_XI",
    "assemble_kernel",
    "footprint_one",
    "generator_support_kernel",
    "linearize_kernel",
    "lookahead_kernel",
    "tighten_kernel",
]


# ------------------------------------------------------------------------- compiled kernels
# The per-solve numerics (linearization, condensing, cost, tightening, constraint rows) in one
# compiled pass over preallocated arrays. They compute exactly the quantities of the numpy
# reference formulas (:meth:`KinematicBicycle.jacobians`, :meth:`KinematicBicycle.step`,
# :func:`prediction_matrices`, :func:`tighten_constraints`, :func:`footprint_support`), exploiting
# the sparsity of the Jacobians and the causality of ``Gamma_k``; results agree to rounding.
P_DT, P_L, P_TTS, P_XI = 0, 1, 2, 3
P_Q, P_R, P_WT, P_PE = 4, 8, 10, 12
P_SPREAD_LO, P_SPREAD_HI, P_LEN, P_WID = 14, 15, 16, 17
P_V_LO, P_V_HI, P_DTH_LO, P_DTH_HI = 18, 19, 20, 21
P_U_LO, P_U_HI = 22, 24
N_PRM = 26


@numba.njit(cache=True, nogil=True)
def footprint_one(n0: float, n1: float, lo: float, hi: float, a: float, b: float) -> float:
    """:func:`footprint_support` of one direction ``(n0, n1)`` over ``[lo, hi]`` (half sizes)."""
    rho = math.hypot(n0, n1)
    alpha = math.atan2(n1, n0)
    psi1 = alpha - hi
    psi2 = alpha - lo
    beta = math.atan2(b, a)
    peak = False
    for off in (beta, -beta):
        last = math.floor((psi2 - off) / math.pi) * math.pi + off
        if last >= psi1:
            peak = True
    if peak:
        val = math.hypot(a, b)
    else:
        g1 = a * abs(math.cos(psi1)) + b * abs(math.sin(psi1))
        g2 = a * abs(math.cos(psi2)) + b * abs(math.sin(psi2))
        val = max(g1, g2)
    return rho * val


@numba.njit(cache=True, nogil=True)
def tighten_kernel(
    H: FloatArray,
    b: FloatArray,
    c: FloatArray,
    G: FloatArray,
    theta: FloatArray,
    pe: FloatArray,
    spread_lo: float,
    spread_hi: float,
    length: float,
    width: float,
    margin_Z: FloatArray,
    margin_N: FloatArray,
    margin_F: FloatArray,
    b_tight: FloatArray,
) -> None:
    """Margins and tightened offsets of :func:`tighten_constraints` into the output arrays.

    ``margin_Z[k, j] = h_Z(T(theta_k) [H_j, 0, 0])``, ``margin_N[j] = |H_j| pe``,
    ``margin_F[k, j]`` the footprint support over ``[theta_k - spread_lo, theta_k + spread_hi]``
    and ``b_tight = b - margin_Z - margin_N - margin_F`` (shapes (K, n_c), (n_c,)).
    """
    n_c = H.shape[0]
    m = G.shape[1]
    a = 0.5 * length
    bw = 0.5 * width
    for j in range(n_c):
        margin_N[j] = abs(H[j, 0]) * pe[0] + abs(H[j, 1]) * pe[1]
    for k in range(theta.shape[0]):
        cth = math.cos(theta[k])
        sth = math.sin(theta[k])
        lo = theta[k] - spread_lo
        hi = theta[k] + spread_hi
        for j in range(n_c):
            d0 = H[j, 0] * cth + H[j, 1] * sth
            d1 = -H[j, 0] * sth + H[j, 1] * cth
            mz = d0 * c[0] + d1 * c[1]
            if m > 0:
                acc = 0.0
                for i in range(m):
                    acc += abs(d0 * G[0, i] + d1 * G[1, i])
                mz = mz + acc
            mf = footprint_one(H[j, 0], H[j, 1], lo, hi, a, bw)
            margin_Z[k, j] = mz
            margin_F[k, j] = mf
            b_tight[k, j] = b[j] - mz - margin_N[j] - mf


@numba.njit(cache=True, nogil=True)
def linearize_kernel(
    xr: FloatArray, ur: FloatArray, dt: float, wheelbase: float, out: FloatArray
) -> None:
    """Jacobians and affine terms of the bicycle along a reference, one row per step.

    Parameters
    ----------
    xr : ndarray, shape (N + 1, 4)
        Reference states.
    ur : ndarray, shape (N, 2)
        Reference inputs.
    dt : float
        Step, s.
    wheelbase : float
        Model wheelbase, m.
    out : ndarray, shape (N, 16)
        Output: ``out[k, :12]`` are the entries of :meth:`KinematicBicycle.jacobians` at
        ``(xr_k, ur_k)`` that are not fixed (``A = I`` elsewhere, ``B = 0`` elsewhere),
        ``[A02, A12, A03, A13, A32, B00, B10, B20, B30, B01, B11, B31]``; ``out[k, 12:]`` is the
        affine term ``c_k = f(xr_k, ur_k) - xr_{k+1}`` of :meth:`KinematicBicycle.step` (with its
        standstill clamp).
    """
    for k in range(ur.shape[0]):
        v = xr[k, 2]
        th = xr[k, 3]
        a = ur[k, 0]
        delta = ur[k, 1]
        kappa = math.tan(delta) / wheelbase
        cd = math.cos(delta)
        dkappa = 1.0 / (wheelbase * cd * cd)
        ell = v * dt + 0.5 * a * dt * dt
        phi = 0.5 * kappa * ell
        psi = th + phi
        S = sinc_scalar(phi)
        Sp = sinc_prime_scalar(phi)
        c = math.cos(psi)
        sn = math.sin(psi)
        # d_pos(dl, dphi, dth) of KinematicBicycle.jacobians
        # v: dl = dt, dphi = kappa dt / 2, dth = 0
        dphi = 0.5 * kappa * dt
        out[k, 0] = dt * c * S - ell * sn * S * dphi + ell * c * Sp * dphi
        out[k, 1] = dt * sn * S + ell * c * S * dphi + ell * sn * Sp * dphi
        # theta: dl = 0, dphi = 0, dth = 1
        out[k, 2] = -ell * sn * S
        out[k, 3] = ell * c * S
        out[k, 4] = kappa * dt
        # a: dl = dt²/2, dphi = kappa dt² / 4
        dl = 0.5 * dt * dt
        dphi = 0.25 * kappa * dt * dt
        out[k, 5] = dl * c * S - ell * sn * S * dphi + ell * c * Sp * dphi
        out[k, 6] = dl * sn * S + ell * c * S * dphi + ell * sn * Sp * dphi
        out[k, 7] = dt
        out[k, 8] = 0.5 * kappa * dt * dt
        # delta: dl = 0, dphi = ell dkappa / 2
        dphi = 0.5 * ell * dkappa
        out[k, 9] = -ell * sn * S * dphi + ell * c * Sp * dphi
        out[k, 10] = ell * c * S * dphi + ell * sn * Sp * dphi
        out[k, 11] = ell * dkappa
        # exact step with the standstill clamp
        v_next_free = v + a * dt
        if v >= 0.0 and v_next_free < 0.0:
            ell_s = v * v / (-2.0 * a)
        elif v < 0.0 and v_next_free > 0.0:
            ell_s = v_next_free * v_next_free / (2.0 * a)
        elif v < 0.0:
            ell_s = 0.0
        else:
            ell_s = ell
        phi_s = 0.5 * kappa * ell_s
        psi_s = th + phi_s
        s_s = ell_s * sinc_scalar(phi_s)
        out[k, 12] = xr[k, 0] + s_s * math.cos(psi_s) - xr[k + 1, 0]
        out[k, 13] = xr[k, 1] + s_s * math.sin(psi_s) - xr[k + 1, 1]
        out[k, 14] = max(v_next_free, 0.0) - xr[k + 1, 2]
        out[k, 15] = th + 2.0 * phi_s - xr[k + 1, 3]


@numba.njit(cache=True, nogil=True)
def _block_sum(a: FloatArray, lo: int, n: int) -> float:
    """``sum(a[lo:lo + n])`` for ``n <= 128`` in numpy's order (eight accumulators)."""
    if n < 8:
        res = 0.0
        for i in range(lo, lo + n):
            res += a[i]
        return res
    r0, r1, r2, r3 = a[lo], a[lo + 1], a[lo + 2], a[lo + 3]
    r4, r5, r6, r7 = a[lo + 4], a[lo + 5], a[lo + 6], a[lo + 7]
    i = 8
    stop = n - n % 8
    while i < stop:
        r0 += a[lo + i]
        r1 += a[lo + i + 1]
        r2 += a[lo + i + 2]
        r3 += a[lo + i + 3]
        r4 += a[lo + i + 4]
        r5 += a[lo + i + 5]
        r6 += a[lo + i + 6]
        r7 += a[lo + i + 7]
        i += 8
    res = ((r0 + r1) + (r2 + r3)) + ((r4 + r5) + (r6 + r7))
    while i < n:
        res += a[lo + i]
        i += 1
    return res


@numba.njit(cache=True, nogil=True)
def _pairwise_sum(
    a: FloatArray, lo: int, n: int, stack: NDArray[np.int64], vals: FloatArray
) -> float:
    """``sum(a[lo:lo + n])`` in numpy's pairwise order (``np.add.reduce`` of float64).

    Blocks of at most 128 entries (:func:`_block_sum`), halved at multiples of 8 above and
    the halves added: the same floating-point result as numpy's reduction, so a compiled sum
    equals the array expression it replaces bit for bit. The halving runs on an explicit
    stack (numba's cache cannot hold recursive functions): ``stack``, int, shape (3, d), and
    ``vals``, shape (d,), are work arrays, ``d > log2(n / 64)``.
    """
    if n <= 128:
        return _block_sum(a, lo, n)
    los, ns, phase = stack[0], stack[1], stack[2]
    phase[0] = 0
    top = 0
    nv = 0
    los[0] = lo
    ns[0] = n
    while top >= 0:
        m = ns[top]
        if m <= 128:
            vals[nv] = _block_sum(a, los[top], m)
            nv += 1
            top -= 1
            continue
        n2 = m // 2
        n2 -= n2 % 8
        if phase[top] == 0:  # the left half first
            phase[top] = 1
            los[top + 1], ns[top + 1], phase[top + 1] = los[top], n2, 0
            top += 1
        elif phase[top] == 1:  # then the right half
            phase[top] = 2
            los[top + 1], ns[top + 1], phase[top + 1] = los[top] + n2, m - n2, 0
            top += 1
        else:  # left + right
            vals[nv - 2] = vals[nv - 2] + vals[nv - 1]
            nv -= 1
            top -= 1
    return vals[0]


@numba.njit(cache=True, nogil=True)
def generator_support_kernel(
    d0: FloatArray, d1: FloatArray, d3: FloatArray, g0: FloatArray, g1: FloatArray, g3: FloatArray
) -> FloatArray:
    """``sum_i |d0 g0_i + d1 g1_i + d3 g3_i|`` per entry of the direction arrays.

    The generator part of a zonotope's support in the directions ``(d0, d1, 0, d3)`` (the
    generators' rows 0, 1 and 3 given), shape of ``d0``; summed in numpy's order
    (:func:`_pairwise_sum`).
    """
    K, J = d0.shape
    m = g0.shape[0]
    out = np.empty((K, J))
    buf = np.empty(m)
    stack = np.empty((3, 64), dtype=np.int64)
    vals = np.empty(64)
    for k in range(K):
        for j in range(J):
            a, b, c = d0[k, j], d1[k, j], d3[k, j]
            for i in range(m):
                buf[i] = abs(a * g0[i] + b * g1[i] + c * g3[i])
            out[k, j] = 0.0 + _pairwise_sum(buf, 0, m, stack, vals)
    return out


@numba.njit(cache=True, nogil=True)
def lookahead_kernel(
    A: FloatArray,
    b: FloatArray,
    c: FloatArray,
    sn: FloatArray,
    reach: FloatArray,
    Zc: FloatArray,
    Zg: FloatArray,
    margin_N: FloatArray,
    margin_F: FloatArray,
    S3: FloatArray,
    s3: FloatArray,
    M: FloatArray,
    G: FloatArray,
    h: FloatArray,
) -> None:
    """The elementwise part of the drift look-ahead rows (``TubeMPC._lookahead_rows``).

    For steps ``k = 1..N`` (index ``k - 1``) and faces ``j``: the heading-frame direction
    ``d0 = a0 c_k + a1 s_k``, ``d1 = -a0 s_k + a1 c_k``, ``dth = reach_k d1``, its support on
    ``Z`` (centre, then the generators' sum of :func:`generator_support_kernel`), the offset
    ``b_look = b - margin_N - margin_F[k] - supp``; then ``G[k - 1] += dth S3[k - 1]`` (``G``
    holding ``H S_k[:2]``, ``S3`` the rows ``S_k[3]``) and ``h = b_look - M - dth s3`` (``M``
    the rows ``H (x_ref_k + s_k)[:2]``, ``s3`` the ``s_k[3]``). Each entry is the same sequence
    of IEEE operations as numpy's broadcast expressions of the former code (no contraction
    into FMA, left-to-right sums), so the rows are the same bits.

    Shapes: ``A`` (n_c, 2), ``b`` and ``margin_N`` (n_c,), ``c``, ``sn``, ``reach``, ``s3``
    (N,), ``Zc`` (4,), ``Zg`` (4, m), ``margin_F`` (N, n_c) (steps 1..N), ``S3`` (N, nz),
    ``M`` (N, n_c); written: ``G`` (N, n_c, nz), ``h`` (N, n_c).
    """
    N = c.shape[0]
    n_c = A.shape[0]
    nz = G.shape[2]
    d0 = np.empty((N, n_c))
    d1 = np.empty((N, n_c))
    dth = np.empty((N, n_c))
    for k in range(N):
        for j in range(n_c):
            a0 = A[j, 0]
            a1 = A[j, 1]
            d0[k, j] = a0 * c[k] + a1 * sn[k]
            d1[k, j] = -a0 * sn[k] + a1 * c[k]
            dth[k, j] = reach[k] * d1[k, j]
    has_gen = Zg.shape[1] > 0
    gen = np.zeros((N, n_c))
    if has_gen:
        gen = generator_support_kernel(
            d0, d1, dth, np.ascontiguousarray(Zg[0]), np.ascontiguousarray(Zg[1]),
            np.ascontiguousarray(Zg[3]),
        )  # fmt: skip
    for k in range(N):
        for j in range(n_c):
            supp = d0[k, j] * Zc[0] + d1[k, j] * Zc[1] + dth[k, j] * Zc[3]
            if has_gen:
                supp = supp + gen[k, j]
            b_look = b[j] - margin_N[j] - margin_F[k, j] - supp
            t = dth[k, j]
            for z in range(nz):
                G[k, j, z] = G[k, j, z] + t * S3[k, z]
            h[k, j] = b_look - M[k, j] - t * s3[k]


@numba.njit(cache=True, nogil=True)
def assemble_kernel(
    x0: FloatArray,
    xr: FloatArray,
    ur: FloatArray,
    XA: FloatArray,
    Xb: FloatArray,
    u_target: FloatArray,
    has_target: bool,
    robust: bool,
    Zc: FloatArray,
    Zg: FloatArray,
    Gi: FloatArray,
    P_loc: FloatArray,
    K_loc: FloatArray,
    prm: FloatArray,
    lin: FloatArray,
    P: FloatArray,
    q: FloatArray,
    G: FloatArray,
    h: FloatArray,
    lb: FloatArray,
    ub: FloatArray,
    S: FloatArray,
    s: FloatArray,
    margin_Z: FloatArray,
    margin_N: FloatArray,
    margin_F: FloatArray,
    b_tight: FloatArray,
) -> None:
    """The condensed QP of :meth:`_LTVMPC._assemble` (without extra state sets), in place.

    ``S`` (N + 1, 4, nz) and ``s`` (N + 1, 4) receive the prediction ``dx_k = S_k z + s_k``;
    ``P, q, G[:n_rows], h[:n_rows], lb, ub`` the QP; the margin arrays the tightening
    (:func:`tighten_kernel`). ``lin`` (N, 16) is scratch for :func:`linearize_kernel`.
    """
    N = ur.shape[0]
    nu = 2 * N
    m = Gi.shape[1]
    nz = nu + m
    dt = prm[P_DT]
    scale = prm[P_TTS] if has_target else 1.0
    linearize_kernel(xr, ur, dt, prm[P_L], lin)
    # ---- prediction: S_0 = [0 | -T_0^T G], s_0 = dx_0; S_{k+1} = A_k S_k + [.. B_k ..], etc.
    c0 = math.cos(xr[0, 3])
    s0 = math.sin(xr[0, 3])
    for r in range(4):
        for j in range(nu):
            S[0, r, j] = 0.0
    for i in range(m):
        g0 = Gi[0, i]
        g1 = Gi[1, i]
        S[0, 0, nu + i] = -(c0 * g0 - s0 * g1)
        S[0, 1, nu + i] = -(s0 * g0 + c0 * g1)
        S[0, 2, nu + i] = -Gi[2, i]
        S[0, 3, nu + i] = -Gi[3, i]
    for r in range(4):
        s[0, r] = x0[r] - xr[0, r]
    if robust:
        s[0, 0] -= c0 * Zc[0] - s0 * Zc[1]
        s[0, 1] -= s0 * Zc[0] + c0 * Zc[1]
        s[0, 2] -= Zc[2]
        s[0, 3] -= Zc[3]
    for k in range(N):
        a02, a12, a03, a13, a32 = lin[k, 0], lin[k, 1], lin[k, 2], lin[k, 3], lin[k, 4]
        for j in range(nz):
            x2 = S[k, 2, j]
            x3 = S[k, 3, j]
            S[k + 1, 0, j] = S[k, 0, j] + a02 * x2 + a03 * x3
            S[k + 1, 1, j] = S[k, 1, j] + a12 * x2 + a13 * x3
            S[k + 1, 2, j] = x2
            S[k + 1, 3, j] = x3 + a32 * x2
        j = 2 * k
        S[k + 1, 0, j] += lin[k, 5]
        S[k + 1, 1, j] += lin[k, 6]
        S[k + 1, 2, j] += lin[k, 7]
        S[k + 1, 3, j] += lin[k, 8]
        S[k + 1, 0, j + 1] += lin[k, 9]
        S[k + 1, 1, j + 1] += lin[k, 10]
        S[k + 1, 3, j + 1] += lin[k, 11]
        x2 = s[k, 2]
        x3 = s[k, 3]
        s[k + 1, 0] = s[k, 0] + a02 * x2 + a03 * x3 + lin[k, 12]
        s[k + 1, 1] = s[k, 1] + a12 * x2 + a13 * x3 + lin[k, 13]
        s[k + 1, 2] = x2 + lin[k, 14]
        s[k + 1, 3] = x3 + a32 * x2 + lin[k, 15]
    # ---- cost: sum_k dx_k^T T_k^T W_k T_k dx_k (W = Q, terminal P) + R + xi reg + target
    for i in range(nz):
        q[i] = 0.0
        for j in range(nz):
            P[i, j] = 0.0
    T = np.zeros((4, 4))
    T[2, 2] = 1.0
    T[3, 3] = 1.0
    Wk = np.zeros((4, 4))
    WT = np.empty((4, 4))
    Qs = np.empty((4, 4))
    QS = np.empty((4, nz))
    act = np.empty(nz, dtype=np.int64)
    for k in range(N + 1):
        ck = math.cos(xr[k, 3])
        sk = math.sin(xr[k, 3])
        T[0, 0] = ck
        T[0, 1] = sk
        T[1, 0] = -sk
        T[1, 1] = ck
        if k < N:
            for r in range(4):
                for c in range(4):
                    Wk[r, c] = prm[P_Q + r] if r == c else 0.0
        else:
            for r in range(4):
                for c in range(4):
                    Wk[r, c] = P_loc[r, c]
        for r in range(4):
            for c in range(4):
                WT[r, c] = (
                    Wk[r, 0] * T[0, c]
                    + Wk[r, 1] * T[1, c]
                    + Wk[r, 2] * T[2, c]
                    + Wk[r, 3] * T[3, c]
                )
        for r in range(4):
            for c in range(4):
                Qs[r, c] = scale * (
                    T[0, r] * WT[0, c]
                    + T[1, r] * WT[1, c]
                    + T[2, r] * WT[2, c]
                    + T[3, r] * WT[3, c]
                )
        # columns that are nonzero at step k: du_j for j < k (causality) and all of xi
        na = 0
        for j in range(2 * k):
            act[na] = j
            na += 1
        for j in range(nu, nz):
            act[na] = j
            na += 1
        for t in range(na):
            j = act[t]
            for r in range(4):
                QS[r, j] = (
                    Qs[r, 0] * S[k, 0, j]
                    + Qs[r, 1] * S[k, 1, j]
                    + Qs[r, 2] * S[k, 2, j]
                    + Qs[r, 3] * S[k, 3, j]
                )
        for t in range(na):
            i = act[t]
            q[i] += (
                QS[0, i] * s[k, 0] + QS[1, i] * s[k, 1] + QS[2, i] * s[k, 2] + QS[3, i] * s[k, 3]
            )
            for u in range(t, na):
                j = act[u]
                P[i, j] += (
                    S[k, 0, i] * QS[0, j]
                    + S[k, 1, i] * QS[1, j]
                    + S[k, 2, i] * QS[2, j]
                    + S[k, 3, i] * QS[3, j]
                )
    for i in range(nz):
        for j in range(i + 1, nz):
            P[j, i] = P[i, j]
    for i in range(nu):
        P[i, i] += scale * prm[P_R + i % 2]
    for i in range(nu, nz):
        P[i, i] += prm[P_XI]
    if has_target:
        # applied input u = ubar_0 + K_loc (c_Z + G xi) (robust): rows L z + l0
        Lm = np.zeros((2, nz))
        Lm[0, 0] = 1.0
        Lm[1, 1] = 1.0
        l0 = np.empty(2)
        for a in range(2):
            l0[a] = ur[0, a] - u_target[a]
            if robust:
                l0[a] += (
                    K_loc[a, 0] * Zc[0]
                    + K_loc[a, 1] * Zc[1]
                    + K_loc[a, 2] * Zc[2]
                    + K_loc[a, 3] * Zc[3]
                )
                for i in range(m):
                    Lm[a, nu + i] = (
                        K_loc[a, 0] * Gi[0, i]
                        + K_loc[a, 1] * Gi[1, i]
                        + K_loc[a, 2] * Gi[2, i]
                        + K_loc[a, 3] * Gi[3, i]
                    )
        na = 0
        act[na] = 0
        act[na + 1] = 1
        na = 2
        for j in range(nu, nz):
            act[na] = j
            na += 1
        w0 = prm[P_WT]
        w1 = prm[P_WT + 1]
        for t in range(na):
            i = act[t]
            lw0 = Lm[0, i] * w0
            lw1 = Lm[1, i] * w1
            q[i] += lw0 * l0[0] + lw1 * l0[1]
            for u in range(na):
                j = act[u]
                P[i, j] += lw0 * Lm[0, j] + lw1 * Lm[1, j]
    # ---- tightened constraints C dx_k <= d_k at the constrained steps
    n_c = XA.shape[0]
    theta = np.empty(N + 1)
    for k in range(N + 1):
        theta[k] = xr[k, 3]
    tighten_kernel(
        XA,
        Xb,
        Zc,
        Zg,
        theta,
        prm[P_PE : P_PE + 2],
        prm[P_SPREAD_LO],
        prm[P_SPREAD_HI],
        prm[P_LEN],
        prm[P_WID],
        margin_Z,
        margin_N,
        margin_F,
        b_tight,
    )
    r_blk = n_c + 4
    k0 = 0 if robust else 1
    v_lo = prm[P_V_LO]
    v_hi = prm[P_V_HI]
    dth_lo = prm[P_DTH_LO]
    dth_hi = prm[P_DTH_HI]
    for k in range(k0, N + 1):
        base = (k - k0) * r_blk
        for jc in range(n_c):
            h0 = XA[jc, 0]
            h1 = XA[jc, 1]
            row = base + jc
            for j in range(nz):
                G[row, j] = h0 * S[k, 0, j] + h1 * S[k, 1, j]
            d = b_tight[k, jc] - (xr[k, 0] * h0 + xr[k, 1] * h1)
            h[row] = d - (h0 * s[k, 0] + h1 * s[k, 1])
        row = base + n_c
        for j in range(nz):
            G[row, j] = S[k, 2, j]
            G[row + 1, j] = -S[k, 2, j]
            G[row + 2, j] = S[k, 3, j]
            G[row + 3, j] = -S[k, 3, j]
        h[row] = (v_hi - xr[k, 2]) - s[k, 2]
        h[row + 1] = (xr[k, 2] - v_lo) + s[k, 2]
        h[row + 2] = dth_hi - s[k, 3]
        h[row + 3] = -dth_lo + s[k, 3]
    for k in range(N):
        for a in range(2):
            lb[2 * k + a] = prm[P_U_LO + a] - ur[k, a]
            ub[2 * k + a] = prm[P_U_HI + a] - ur[k, a]
    for i in range(nu, nz):
        lb[i] = -1.0
        ub[i] = 1.0
