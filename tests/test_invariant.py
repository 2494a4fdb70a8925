"""mRPI zonotope (Raković et al. 2005) and the Algorithm-1 H-rep."""

import itertools

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from safe_tube_env.control.invariant import (
    hrep_by_projection,
    mrpi_parameters,
    mrpi_zonotope,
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


@settings(max_examples=40, deadline=None)
@given(
    st.integers(2, 4),
    st.floats(0.1, 0.95),
    st.integers(0, 10_000),
    st.booleans(),
    st.sampled_from([None, 4.0, 8.0]),
)
def test_mrpi_invariance_random(n: int, rho: float, seed: int, centered: bool, order) -> None:
    rng = np.random.default_rng(seed)
    A = random_schur(rng, n, rho)
    half = rng.uniform(0.01, 0.5, size=n)
    mu = np.zeros(n) if centered else rng.normal(size=n) * 0.3
    W = Zonotope.from_box(mu - half, mu + half)
    Z = mrpi_zonotope(A, (mu - half, mu + half), eps=1e-3, max_order=order)
    D = rng.normal(size=(2000, n))
    check_rpi(A, Z, W, D)
    # the fixed point of the mean dynamics is the center
    np.testing.assert_allclose(Z.center, np.linalg.solve(np.eye(n) - A, mu), atol=1e-9)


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


def test_mrpi_bicycle_fast_and_box_forms() -> None:
    import time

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
    t0 = time.perf_counter()
    for _ in range(20):
        mrpi_zonotope(AK, (lo, hi))
    per_call = (time.perf_counter() - t0) / 20
    assert per_call < 5e-3  # target well under 1 ms; generous bound for a loaded CI machine


def test_mrpi_errors_and_degenerate_w() -> None:
    with pytest.raises(ValueError, match=r"spectral radius 1\.1"):
        mrpi_zonotope(np.diag([1.1, 0.5]), (-np.ones(2), np.ones(2)))
    with pytest.raises(ValueError, match="spectral radius"):
        mrpi_zonotope(np.eye(2), (-np.ones(2), np.ones(2)))
    with pytest.raises(ValueError):
        mrpi_zonotope(np.eye(2) * 0.5, (-np.ones(3), np.ones(3)))
    with pytest.raises(ValueError):
        mrpi_zonotope(np.eye(2) * 0.5, HPolytope.from_vertices([[0, 0], [1, 0], [0, 1.0]]))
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


@settings(max_examples=30, deadline=None)
@given(st.integers(0, 10_000))
def test_algorithm1_contains_every_vertex(seed: int) -> None:
    rng = np.random.default_rng(seed)
    A = random_schur(rng, 4, rng.uniform(0.2, 0.7))
    half = rng.uniform(0.01, 0.2, 4)
    Z = mrpi_zonotope(A, (-half, half), eps=1e-2)
    Zr = Z.reduce_parallel()
    if Zr.n_generators > 14:  # enumerate corners exactly: keep 2^m manageable
        Zr = Zonotope(Zr.center, Zr.generators[:, :14])
    H = hrep_by_projection(Zr)
    xi = np.array(list(itertools.product([-1.0, 1.0], repeat=Zr.n_generators)))
    C = Zr.center + xi @ Zr.generators.T
    assert np.all(H.contains(C, tol=1e-9))
    # rows are supporting: each row is tight at some corner (outer, but not loose)
    slack = np.min(H.b[:, None] - H.A @ C.T, axis=1)
    assert np.all(slack <= 1e-9)
    # also the full Z is inside H (support function check)
    H_full = hrep_by_projection(Z)
    assert np.all(Z.support(H_full.A) <= H_full.b + 1e-9)
