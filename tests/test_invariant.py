"""mRPI zonotope (Raković et al. 2005), its RPI order reduction, and the Algorithm-1 H-rep."""

import itertools
from math import comb

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from safe_tube_env.control.invariant import (
    hrep_by_projection,
    mrpi_parameters,
    mrpi_zonotope,
    reduce_rpi_zonotope,
    spectral_radius,
)
from safe_tube_env.geometry import HPolytope, Zonotope


def random_schur(rng: np.random.Generator, n: int, rho: float) -> np.ndarray:
    A = rng.normal(size=(n, n))
    return A * (rho / spectral_radius(A))


def bicycle_AK(v: float = 10.0, dt: float = 0.05, wheelbase: float = 2.7) -> np.ndarray:
    import scipy.linalg as sl

    A = np.eye(4)
    A[0, 2] = dt
    A[1, 3] = v * dt
    B = np.zeros((4, 2))
    B[0, 0] = dt * dt / 2
    B[2, 0] = dt
    B[1, 1] = v * v * dt * dt / (2 * wheelbase)
    B[3, 1] = v * dt / wheelbase
    Q = np.diag([1.0, 1.0, 1.0, 1.0])
    R = np.eye(2)
    P = sl.solve_discrete_are(A, B, Q, R)
    K = -np.linalg.solve(R + B.T @ P @ B, B.T @ P @ A)
    return A + B @ K


def check_rpi(A: np.ndarray, Z: Zonotope, W: Zonotope, D: np.ndarray, tol: float = 1e-9) -> None:
    """A Z ⊕ W ⊆ Z  <=>  h_Z(d) >= h_{A Z}(d) + h_W(d) for all d (checked on many d)."""
    lhs = Z.support(D)
    rhs = Z.linear_map(A).support(D) + W.support(D)
    assert np.all(lhs >= rhs - tol * (1 + np.abs(lhs))), float(np.min(lhs - rhs))


def support_F_inf(A: np.ndarray, W: Zonotope, D: np.ndarray, N: int = 600) -> np.ndarray:
    """``h_{F_N}(d) = sum_{i<N} h_W0((A^i)^T d)`` of the centered part: a lower bound of any RPI
    set's centered support (the minimal RPI set F_inf is in every RPI set), tail < 1e-12 here."""
    h = np.zeros(len(D))
    Dk = np.array(D, dtype=float)
    for _ in range(N):
        h += np.abs(Dk @ W.generators).sum(axis=1)
        Dk = Dk @ A
    return h


@settings(max_examples=40, deadline=None)
@given(
    st.integers(2, 4),
    st.floats(0.1, 0.95),
    st.integers(0, 10_000),
    st.booleans(),
    st.sampled_from([None, 1.0, 2.0, 3.0, 4.0]),
)
def test_mrpi_invariance_random(
    n: int, rho: float, seed: int, centered: bool, order: float | None
) -> None:
    rng = np.random.default_rng(seed)
    A = random_schur(rng, n, rho)
    half = rng.uniform(0.01, 0.5, size=n)
    mu = np.zeros(n) if centered else rng.normal(size=n) * 0.3
    W = Zonotope.from_box(mu - half, mu + half)
    Z = mrpi_zonotope(A, (mu - half, mu + half), eps=1e-3, max_order=order)
    D = rng.normal(size=(2000, n))
    check_rpi(A, Z, W, D)
    # the fixed point of the mean dynamics is the center
    e_star = np.linalg.solve(np.eye(n) - A, mu)
    np.testing.assert_allclose(Z.center, e_star, atol=1e-9)
    # every RPI set contains the minimal one: h_Z(d) >= h_{F_inf}(d) (centered parts)
    hz = Z.support(D) - D @ Z.center
    hF = support_F_inf(A, W, D)
    assert np.all(hz >= hF * (1 - 1e-9) - 1e-12)
    if order is not None:
        unreduced = mrpi_zonotope(A, (mu - half, mu + half), eps=1e-3)
        # reduced to the order asked for, unless the documented fallback (merged unreduced set)
        if Z.n_generators > int(np.floor(order * n)):
            np.testing.assert_allclose(Z.support(D), unreduced.support(D), rtol=1e-9)


def test_mrpi_tightness_and_outer_bound() -> None:
    """F_N ⊆ Z ⊆ F_inf ⊕ B_inf(eps): checked through support functions (N large)."""
    rng = np.random.default_rng(7)
    for _ in range(10):
        A = random_schur(rng, 3, 0.8)
        lo, hi = -rng.uniform(0.05, 0.2, 3), rng.uniform(0.05, 0.2, 3)
        W = Zonotope.from_box(lo, hi)
        eps = 1e-3
        Z = mrpi_zonotope(A, (lo, hi), eps=eps)
        # F_N with N = 400: sum_i h_W(A^iT d) -> h_{F_inf}(d) (tail < 1e-12 here)
        D = rng.normal(size=(500, 3))
        hF = np.zeros(len(D))
        Dk = D.copy()
        for _ in range(400):
            hF += W.support(Dk)
            Dk = Dk @ A
        hZ = Z.support(D)
        assert np.all(hZ >= hF - 1e-9)
        assert np.all(hZ <= hF + eps * np.abs(D).sum(axis=1) + 1e-9)


def test_mrpi_bicycle_box_forms() -> None:
    AK = bicycle_AK()
    lo = np.array([-0.05, -0.05, -0.1, -0.02])
    hi = np.array([0.05, 0.06, 0.1, 0.02])
    Z1 = mrpi_zonotope(AK, (lo, hi))
    Z2 = mrpi_zonotope(AK, HPolytope.from_box(lo, hi))
    Z3 = mrpi_zonotope(AK, Zonotope.from_box(lo, hi))
    D = np.random.default_rng(0).normal(size=(300, 4))
    np.testing.assert_allclose(Z1.support(D), Z2.support(D))
    np.testing.assert_allclose(Z1.support(D), Z3.support(D))
    check_rpi(AK, Z1, Zonotope.from_box(lo, hi), D)
    s, alpha = mrpi_parameters(AK, (lo, hi))
    assert s >= 1 and 0 < alpha < 1
    # its speed is measured in benchmarks/sets.py, not asserted here (CI machines are noisy)


def test_mrpi_errors_and_degenerate_w() -> None:
    with pytest.raises(ValueError, match=r"spectral radius 1\.1"):
        mrpi_zonotope(np.diag([1.1, 0.5]), (-np.ones(2), np.ones(2)))
    with pytest.raises(ValueError, match="spectral radius"):
        mrpi_zonotope(np.eye(2), (-np.ones(2), np.ones(2)))
    with pytest.raises(ValueError):
        mrpi_zonotope(np.eye(2) * 0.5, (-np.ones(3), np.ones(3)))
    with pytest.raises(ValueError):
        mrpi_zonotope(
            np.eye(2) * 0.5, HPolytope.from_vertices(np.array([[0.0, 0.0], [1.0, 0.0], [0.0, 1.0]]))
        )
    # W a point: Z is the fixed point of e+ = A e + c
    A = np.array([[0.5, 0.2], [0.0, 0.3]])
    c = np.array([0.1, -0.2])
    Z = mrpi_zonotope(A, (c, c))
    assert Z.n_generators == 0
    np.testing.assert_allclose(Z.center, np.linalg.solve(np.eye(2) - A, c))
    # flat W (zero width in one coordinate) is still handled and invariant
    lo, hi = np.array([-0.1, 0.0]), np.array([0.1, 0.0])
    Z = mrpi_zonotope(A, (lo, hi))
    check_rpi(A, Z, Zonotope.from_box(lo, hi), np.random.default_rng(0).normal(size=(500, 2)))


def zonotope_vertices(Z: Zonotope) -> np.ndarray | None:
    """All vertices of an n-D zonotope in general position, independently of the library.

    Every vertex lies on a facet; a facet of a zonotope in general position is spanned by n - 1
    generators S with unit normal f (null space of G_S^T, by SVD), and its vertices are
    ``c + sum_{i not in S} s sign(f^T g_i) g_i + sum_{i in S} ±g_i`` (s = ±1 for the facet pair).
    Vertices are deduplicated by their sign vectors, which are exact. Returns ``None`` when the
    generators are not in general position to a safe margin (some ``|f^T g_i| <= 1e-7 ||g_i||``,
    e.g. the late, nearly parallel terms ``A^i g`` of a long Raković sum).
    """
    c, G = Z.center, Z.generators
    n, m = G.shape
    subsets = np.array(list(itertools.combinations(range(m), n - 1)))
    svd = np.linalg.svd(G[:, subsets].transpose(1, 2, 0) / np.linalg.norm(G, axis=0)[subsets, None])
    if np.min(svd[1][:, -1]) <= 1e-6:  # n - 1 generators nearly dependent
        return None
    f = svd[2][:, -1, :]  # (k, n)
    proj = f @ G  # (k, m)
    in_s = np.zeros_like(proj, dtype=bool)
    np.put_along_axis(in_s, subsets, True, axis=1)
    if np.any(
        np.abs(proj[~in_s]) <= 1e-7 * np.broadcast_to(np.linalg.norm(G, axis=0), proj.shape)[~in_s]
    ):
        return None
    base = np.where(in_s, 0.0, np.sign(proj))  # (k, m)
    signs = np.array(list(itertools.product([-1.0, 1.0], repeat=n - 1)))  # (2^(n-1), n-1)
    xis = []
    for sgn in (1.0, -1.0):
        xi = np.repeat(sgn * base[:, None, :], len(signs), axis=1)  # (k, 2^(n-1), m)
        for j in range(n - 1):
            xi[np.arange(len(subsets)), :, subsets[:, j]] = signs[:, j]
        xis.append(xi.reshape(-1, m))
    XI = np.unique(np.vstack(xis), axis=0)
    # a zonotope in general position has exactly 2 sum_{k<n} C(m-1, k) vertices: complete
    assert len(XI) == 2 * sum(comb(m - 1, k) for k in range(n))
    return np.asarray(c + XI @ G.T)


def check_algorithm1(Z: Zonotope, V: np.ndarray) -> None:
    H = hrep_by_projection(Z)
    assert H.n_constraints <= 4 * Z.n_generators
    assert np.all(H.contains(V, tol=1e-9 * (1 + np.abs(V).max())))
    # rows are supporting: each row is tight at some vertex (outer, but not loose)
    slack = np.min(H.b[:, None] - H.A @ V.T, axis=1)
    assert np.all(slack <= 1e-9 * (1 + np.abs(V).max()))
    # each row involves one coordinate plane only (the projection structure)
    assert np.all(np.abs(H.A[:, :2]).sum(1) * np.abs(H.A[:, 2:]).sum(1) == 0.0)


@settings(max_examples=40, deadline=None)
@given(st.integers(0, 10_000), st.integers(4, 24))
def test_algorithm1_contains_every_vertex_random(seed: int, m: int) -> None:
    rng = np.random.default_rng(seed)
    Z = Zonotope(rng.normal(size=4), rng.normal(size=(4, m)) * rng.uniform(0.1, 3.0, size=m))
    V = zonotope_vertices(Z)
    assume(V is not None)
    assert V is not None
    check_algorithm1(Z, V)


@settings(max_examples=25, deadline=None)
@given(st.integers(0, 10_000), st.floats(0.2, 0.6), st.sampled_from([None, 3.0, 6.0]))
def test_algorithm1_contains_every_vertex_of_mrpi(
    seed: int, rho: float, order: float | None
) -> None:
    rng = np.random.default_rng(seed)
    A = random_schur(rng, 4, rho)
    half = rng.uniform(0.01, 0.2, 4)
    Z = mrpi_zonotope(A, (-half, half), eps=1e-2, max_order=order)
    if Z.n_generators > 40:
        Z = mrpi_zonotope(A, (-half, half), eps=1e-2, max_order=6.0)
    V = zonotope_vertices(Z)
    assume(V is not None)
    assert V is not None
    check_algorithm1(Z, V)


def test_reduced_mrpi_is_tight_for_the_bicycle() -> None:
    """Order 4 (16 generators: the MPC's exact initial constraint) stays within 35 % of the
    unreduced set in every sampled direction, and is RPI; uniform scaling of a Girard-reduced set
    (the previous method) cannot be made RPI at all for this closed loop."""
    AK = bicycle_AK()
    lo = np.array([-0.05, -0.05, -0.1, -0.02])
    hi = np.array([0.05, 0.06, 0.1, 0.02])
    W = Zonotope.from_box(lo, hi)
    Z = mrpi_zonotope(AK, (lo, hi))
    D = np.random.default_rng(1).normal(size=(5000, 4))
    hz = Z.support(D) - D @ Z.center
    prev = None
    for order in (2.0, 3.0, 4.0, 6.0):
        S = mrpi_zonotope(AK, (lo, hi), max_order=order)
        assert S.n_generators <= 4 * order
        check_rpi(AK, S, W, D)
        ratio = (S.support(D) - D @ S.center) / hz
        assert np.all(ratio >= 1 - 1e-3 * np.abs(D).sum(axis=1) / hz - 1e-9)  # eps bound of Z
        if order == 4.0:
            assert ratio.mean() < 1.25 and ratio.max() < 1.35, (ratio.mean(), ratio.max())
        if prev is not None:
            assert ratio.mean() <= prev + 1e-9  # more generators never hurt
        prev = ratio.mean()
    # the Girard box reduction of Z is not contracted by A_K on some facet
    from safe_tube_env.control.invariant import invariance_gamma

    Zg = Z.order_reduction(4.0)
    assert not np.isfinite(invariance_gamma(AK, Zg.generators, W.generators))


def test_reduction_merges_parallel_generators_exactly() -> None:
    """Diagonal A_K: every A^i W generator is parallel to an axis, so the merged set is a box;
    F_inf is the box with half-widths h / (1 - |a|) (closed form)."""
    a = np.array([0.9, -0.5, 0.2, 0.0])
    h = np.array([0.1, 0.2, 0.05, 0.3])
    A = np.diag(a)
    Z = mrpi_zonotope(A, (-h, h))
    assert Z.n_generators > 4
    S = mrpi_zonotope(A, (-h, h), max_order=1.0)
    assert S.n_generators == 4
    lo, hi = S.box_hull()
    f_inf = h / (1 - np.abs(a))
    assert np.all(hi >= f_inf * (1 - 1e-12)) and np.all(-lo >= f_inf * (1 - 1e-12))
    _, Zhi = Z.box_hull()
    assert np.all(hi <= Zhi * (1 + 1e-9))  # never larger than the eps-approximation
    # the binding coordinate is exactly F_inf (smallest RPI scaling of the merged box)
    assert np.min(hi / f_inf) == pytest.approx(1.0, abs=1e-9)
    D = np.random.default_rng(0).normal(size=(500, 4))
    check_rpi(A, S, Zonotope.from_box(-h, h), D)
    # reduce_rpi_zonotope directly, and its argument checks
    S2 = reduce_rpi_zonotope(A, Z, (-h, h), 1.0)
    np.testing.assert_allclose(S2.support(D), S.support(D))
    with pytest.raises(ValueError, match="max_order"):
        mrpi_zonotope(A, (-h, h), max_order=0.5)
    with pytest.raises(ValueError, match="max_order"):
        reduce_rpi_zonotope(A, Z, (-h, h), 0.0)
    with pytest.raises(ValueError, match="spectral radius"):
        reduce_rpi_zonotope(np.eye(4), Z, (-h, h), 2.0)
