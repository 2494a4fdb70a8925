"""Zonotope: support vs corner enumeration, exact 2-D H-rep and vertices, reduction, containment."""

import itertools

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial import ConvexHull

from safe_tube_env.geometry import Zonotope


def corners(Z: Zonotope) -> np.ndarray:
    m = Z.n_generators
    xi = np.array(list(itertools.product([-1.0, 1.0], repeat=m)))
    return Z.center + xi @ Z.generators.T


zonos = st.tuples(st.integers(2, 4), st.integers(0, 7), st.integers(0, 10_000)).map(
    lambda t: Zonotope(
        np.random.default_rng(t[2]).normal(size=t[0]),
        np.random.default_rng(t[2] + 1).normal(size=(t[0], t[1])),
    )
)


@settings(max_examples=80, deadline=None)
@given(zonos, st.integers(0, 100))
def test_support_vs_corner_enumeration(Z: Zonotope, s: int) -> None:
    D = np.random.default_rng(s).normal(size=(30, Z.dim))
    truth = np.max(D @ corners(Z).T, axis=1)
    np.testing.assert_allclose(Z.support(D), truth, atol=1e-9)
    lo, hi = Z.box_hull()
    C = corners(Z)
    np.testing.assert_allclose(lo, C.min(axis=0), atol=1e-9)
    np.testing.assert_allclose(hi, C.max(axis=0), atol=1e-9)


@settings(max_examples=80, deadline=None)
@given(st.integers(0, 10_000), st.integers(2, 8))
def test_hrep_vertices_2d_exact(seed: int, m: int) -> None:
    rng = np.random.default_rng(seed)
    G = rng.normal(size=(2, m))
    if m >= 3:
        G[:, 2] = -2.5 * G[:, 0]  # a parallel (anti-parallel) generator must be merged
    Z = Zonotope(rng.normal(size=2), G)
    C = corners(Z)
    hull = ConvexHull(C)
    V = Z.vertices()
    assert len(V) == len(hull.vertices)
    np.testing.assert_allclose(np.sort(V, axis=0), np.sort(C[hull.vertices], axis=0), atol=1e-9)
    H = Z.hrep()
    assert np.all(H.contains(C, tol=1e-9))
    assert H.area() == pytest.approx(hull.volume, rel=1e-9)
    assert Z.area() == pytest.approx(hull.volume, rel=1e-9)
    X = rng.uniform(C.min(0) - 1, C.max(0) + 1, size=(300, 2))
    inside_hull = np.all(X @ hull.equations[:, :2].T + hull.equations[:, 2] <= 1e-9, axis=1)
    assert np.array_equal(H.contains(X), inside_hull)
    assert np.array_equal(Z.contains(X), inside_hull)


def test_contains_nd_lp_and_degenerate() -> None:
    rng = np.random.default_rng(0)
    Z = Zonotope(np.zeros(3), rng.normal(size=(3, 5)))
    C = corners(Z)
    hull = ConvexHull(C)
    X = rng.normal(size=(60, 3)) * 2
    truth = np.all(X @ hull.equations[:, :3].T + hull.equations[:, 3] <= 0, axis=1)
    margin = np.max(X @ hull.equations[:, :3].T + hull.equations[:, 3], axis=1)
    clear = np.abs(margin) > 1e-6
    assert np.array_equal(np.asarray(Z.contains(X))[clear], truth[clear])
    seg = Zonotope([1.0, 1.0], [[1.0], [0.0]])
    assert seg.contains(np.array([1.5, 1.0])) and not seg.contains(np.array([1.5, 1.1]))
    assert len(seg.vertices()) == 2
    pt = Zonotope([1.0, 2.0], np.zeros((2, 0)))
    assert pt.contains(np.array([1.0, 2.0])) and pt.area() == 0.0


@settings(max_examples=40, deadline=None)
@given(st.integers(0, 10_000), st.sampled_from([1.0, 1.5, 2.0, 3.0]))
def test_order_reduction_is_outer(seed: int, order: float) -> None:
    rng = np.random.default_rng(seed)
    Z = Zonotope(rng.normal(size=3), rng.normal(size=(3, 12)))
    R = Z.order_reduction(order)
    assert R.n_generators <= order * 3
    D = rng.normal(size=(200, 3))
    assert np.all(R.support(D) >= Z.support(D) - 1e-9)


def test_linear_map_sum_scale() -> None:
    rng = np.random.default_rng(1)
    Z1 = Zonotope(rng.normal(size=2), rng.normal(size=(2, 3)))
    Z2 = Zonotope(rng.normal(size=2), rng.normal(size=(2, 2)))
    M = rng.normal(size=(2, 2))
    D = rng.normal(size=(50, 2))
    np.testing.assert_allclose(Z1.linear_map(M).support(D), Z1.support(D @ M))
    np.testing.assert_allclose(Z1.minkowski_sum(Z2).support(D), Z1.support(D) + Z2.support(D))
    np.testing.assert_allclose(Z1.scale(2.5).support(D), 2.5 * Z1.support(D))
    B = Zonotope.from_box([-1.0, 0.0], [1.0, 4.0])
    assert B.area() == pytest.approx(8.0)
    with pytest.raises(ValueError):
        Zonotope([0.0, 0.0], np.ones((3, 2)))


@settings(max_examples=60, deadline=None)
@given(st.integers(0, 10_000), st.integers(2, 4), st.integers(1, 6))
def test_reduce_parallel_is_exact(seed: int, n: int, m: int) -> None:
    """Parallel and anti-parallel copies and zero columns are merged; the set (its corners, so
    its support function) is unchanged."""
    rng = np.random.default_rng(seed)
    G = rng.normal(size=(n, m))
    copies = G[:, rng.integers(0, m, size=4)] * rng.choice([-2.0, -0.5, 0.3, 1.7], size=4)
    Z = Zonotope(rng.normal(size=n), np.hstack([G, copies, np.zeros((n, 1))]))
    R = Z.reduce_parallel()
    assert R.n_generators == m
    D = rng.normal(size=(200, n))
    truth = np.max(D @ corners(Z).T, axis=1)
    np.testing.assert_allclose(R.support(D), truth, atol=1e-9 * (1 + np.abs(truth).max()))
