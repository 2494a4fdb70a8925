"""HPolytope: support vs vertex enumeration, Pontryagin difference vs definition, constructors."""

import itertools

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial import ConvexHull

from safe_tube_env.geometry import Ellipsoid, HPolytope, Zonotope

points_2d = st.integers(min_value=0, max_value=10_000).map(
    lambda s: np.random.default_rng(s).normal(size=(int(3 + s % 9), 2)) * (1 + s % 5)
)


@settings(max_examples=60, deadline=None)
@given(points_2d)
def test_from_vertices_vertices_match_qhull(P: np.ndarray) -> None:
    H = HPolytope.from_vertices(P)
    hull = ConvexHull(P)
    V = H.vertices()
    assert len(V) == len(hull.vertices)
    np.testing.assert_allclose(np.sort(V, axis=0), np.sort(P[hull.vertices], axis=0), atol=1e-9)
    assert H.area() == pytest.approx(hull.volume, rel=1e-9)
    # CCW: positive signed area of consecutive triples
    e1 = np.roll(V, -1, axis=0) - V
    e2 = np.roll(V, -2, axis=0) - np.roll(V, -1, axis=0)
    assert np.all(e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0] > 0)
    assert np.all(H.contains(P, tol=1e-9))


@settings(max_examples=60, deadline=None)
@given(points_2d, st.integers(0, 1000))
def test_support_2d_vs_vertex_enumeration_and_lp(P: np.ndarray, s: int) -> None:
    H = HPolytope.from_vertices(P)
    D = np.random.default_rng(s).normal(size=(20, 2))
    truth = np.max(D @ P.T, axis=1)  # support of conv(P) = max over the given points
    np.testing.assert_allclose(H.support(D), truth, atol=1e-9 * (1 + np.abs(truth).max()))
    # n-D LP path on the same set lifted to 3-D with a box in z
    A3 = np.zeros((H.n_constraints + 2, 3))
    A3[: H.n_constraints, :2] = H.A
    A3[-2:, 2] = [1.0, -1.0]
    H3 = HPolytope(A3, np.r_[H.b, 1.0, 1.0])
    D3 = np.c_[D[:3], np.ones(3)]
    np.testing.assert_allclose(H3.support(D3), truth[:3] + 1.0, atol=1e-7)


@settings(max_examples=40, deadline=None)
@given(st.integers(0, 10_000), st.sampled_from([2, 3]), st.integers(1, 5))
def test_pontryagin_difference_matches_definition(seed: int, n: int, m: int) -> None:
    """x in P ⊖ Z  <=>  x + z in P for every z in Z, i.e. for every corner of Z (convexity);
    checked on sampled points, against the support-function formula."""
    rng = np.random.default_rng(seed)
    P = HPolytope.from_vertices(rng.normal(size=(6 + 4 * n, n)) * 5)
    Z = Zonotope(rng.normal(size=n) * 0.1, rng.normal(size=(n, m)) * 0.3)
    D = P.pontryagin_difference(Z)
    xi = np.array(list(itertools.product([-1.0, 1.0], repeat=m)))
    corners = Z.center + xi @ Z.generators.T
    X = rng.uniform(-6, 6, size=(400, n))
    by_definition = np.all((X[:, None, :] + corners[None, :, :]) @ P.A.T <= P.b + 1e-9, axis=(1, 2))
    inside = np.asarray(D.contains(X, tol=1e-9))
    # points within 1e-7 of the boundary may legitimately disagree by rounding
    slack = np.min(D.b - X @ D.A.T, axis=1)
    clear = np.abs(slack) > 1e-7
    assert np.array_equal(inside[clear], by_definition[clear])


@settings(max_examples=30, deadline=None)
@given(st.integers(0, 10_000))
def test_pontryagin_difference_by_an_ellipsoid(seed: int) -> None:
    """Any set with a support function: an ellipse, against 4000 of its boundary points."""
    rng = np.random.default_rng(seed)
    P = HPolytope.from_vertices(rng.normal(size=(10, 2)) * 5)
    L = rng.normal(size=(2, 2)) * 0.4
    E = Ellipsoid(L, rng.normal(size=2) * 0.1)
    D = P.pontryagin_difference(E)
    ang = np.linspace(0, 2 * np.pi, 4000, endpoint=False)
    boundary = E.d + np.column_stack([np.cos(ang), np.sin(ang)]) @ E.C.T
    X = rng.uniform(-6, 6, size=(300, 2))
    by_samples = np.all((X[:, None, :] + boundary[None]) @ P.A.T <= P.b + 1e-12, axis=(1, 2))
    slack = np.min(D.b - X @ D.A.T, axis=1)
    # the sampled boundary under-estimates h_E by at most (1 - cos(pi / 4000)) ||C|| < 1e-6 ||C||
    clear = np.abs(slack) > 1e-5 * (1 + np.linalg.norm(L))
    assert np.array_equal((slack >= 0)[clear], by_samples[clear])


def test_box_chebyshev_intersection_redundancy() -> None:
    B = HPolytope.from_box([-1.0, -2.0], [3.0, 2.0])
    c, r = B.chebyshev_center()
    assert r == pytest.approx(2.0)
    assert c[1] == pytest.approx(0.0, abs=1e-9)
    assert B.area() == pytest.approx(16.0)
    C = B.intersection(HPolytope.from_box([0.0, 0.0], [10.0, 10.0]))
    assert C.area() == pytest.approx(6.0)
    R = C.remove_redundancy()
    assert R.n_constraints == 4
    assert R.area() == pytest.approx(6.0)
    assert not C.is_empty()
    E = B.intersection(HPolytope.from_box([5.0, 5.0], [6.0, 6.0]))
    assert E.is_empty()
    # n-D redundancy removal (LP path)
    B3 = HPolytope.from_box(-np.ones(3), np.ones(3))
    B3r = B3.intersection(HPolytope.from_box(-2 * np.ones(3), 2 * np.ones(3))).remove_redundancy()
    assert B3r.n_constraints == 6
    assert np.allclose(np.sort(B3r.b), 1.0)


def test_degenerate_vertices_and_bad_input() -> None:
    seg = HPolytope.from_vertices([[0.0, 0.0], [1.0, 1.0], [0.5, 0.5]])
    assert seg.area() == pytest.approx(0.0, abs=1e-12)
    assert seg.contains(np.array([0.25, 0.25]))
    assert not seg.contains(np.array([0.25, 0.3]))
    pt = HPolytope.from_vertices([[2.0, 1.0]])
    assert pt.contains(np.array([2.0, 1.0])) and not pt.contains(np.array([2.0, 1.1]))
    with pytest.raises(ValueError):
        HPolytope([[1.0, np.nan]], [1.0])
    with pytest.raises(ValueError):
        HPolytope([[1.0, 0.0]], [1.0, 2.0])
    with pytest.raises(ValueError):
        HPolytope([[1.0, 0.0], [0.0, 1.0]], [1.0, 1.0]).vertices()  # unbounded
    assert not HPolytope([[1.0, 0.0], [0.0, 1.0]], [1.0, 1.0]).is_bounded()
    assert HPolytope([[1.0, 0.0], [0.0, 1.0]], [1.0, 1.0]).support(np.array([-1.0, 0.0])) == np.inf
