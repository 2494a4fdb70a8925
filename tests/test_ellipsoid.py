"""Ellipsoid and MVIE: the compiled 2-D solver and the n-D fallback against cvxpy + Clarabel."""

import cvxpy as cp
import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st
from scipy.linalg import sqrtm
from scipy.spatial import HalfspaceIntersection

from safe_tube_env.geometry import Ellipsoid, HPolytope, maximum_volume_inscribed_ellipsoid


def mvie_cvxpy(P: HPolytope) -> tuple[float, np.ndarray]:
    """Reference MVIE (log det C, center) by cvxpy + Clarabel.

    Solved in affinely normalized coordinates ``x = c + L y`` (``c`` the Chebyshev center, ``L``
    the square root of the vertex covariance, vertices by scipy/qhull): the problem is
    affine-equivariant, ``log det C_x = log det C_y + log det L``, and the conic solver stays
    accurate for thin polygons far from the origin.
    """
    n = P.dim
    c0, _ = P.chebyshev_center()
    V = HalfspaceIntersection(np.c_[P.A, -P.b], c0).intersections
    L = np.real(sqrtm(np.cov(V.T, bias=True)))
    A, b = P.A @ L, P.b - P.A @ c0
    norms = np.linalg.norm(A, axis=1)
    A, b = A / norms[:, None], b / norms
    C = cp.Variable((n, n), PSD=True)
    d = cp.Variable(n)
    cons = [cp.norm(C @ a) + a @ d <= bi for a, bi in zip(A, b, strict=True)]
    prob = cp.Problem(cp.Maximize(cp.log_det(C)), cons)
    prob.solve(solver=cp.CLARABEL)  # default tolerances, 1e-8
    # "inaccurate" = Clarabel stopped just short of its tolerances (values still agree to ~1e-9)
    assert prob.status in (cp.OPTIMAL, cp.OPTIMAL_INACCURATE)
    return float(prob.value) + float(np.log(np.linalg.det(L))), c0 + L @ np.asarray(d.value)


def random_polygon(rng: np.random.Generator) -> HPolytope:
    k = int(rng.integers(3, 12))
    pts = rng.normal(size=(k + 3, 2)) * rng.uniform(0.1, 20.0, size=2) + rng.normal(size=2) * 10
    return HPolytope.from_vertices(pts)


def test_mvie_2d_matches_clarabel() -> None:
    rng = np.random.default_rng(0)
    for _ in range(25):
        P = random_polygon(rng)
        # add a few redundant rows and unnormalized scaling, as IRIS produces
        P = HPolytope(np.vstack([P.A * 3.0, P.A[:2]]), np.r_[P.b * 3.0, P.b[:2] + 1.0])
        E = maximum_volume_inscribed_ellipsoid(P)
        logdet = float(np.log(np.linalg.det(E.C)))
        ref, d_ref = mvie_cvxpy(P)
        assert abs(logdet - ref) <= 1e-4 * max(1.0, abs(ref)), (logdet, ref)
        # feasibility: the ellipse is inside every row
        assert np.all(E.support(P.A) <= P.b + 1e-9 * np.maximum(1.0, np.abs(P.b)))
        np.testing.assert_allclose(E.C, E.C.T)
        assert np.all(np.linalg.eigvalsh(E.C) > 0)
        scale = np.sqrt(np.linalg.det(E.C))
        assert np.linalg.norm(E.d - d_ref) <= 1e-3 * scale


def test_mvie_nd_fallback_matches_clarabel() -> None:
    rng = np.random.default_rng(1)
    for _ in range(3):
        V = rng.normal(size=(12, 3)) * rng.uniform(0.5, 3.0, size=3)
        P = HPolytope.from_vertices(V)
        E = maximum_volume_inscribed_ellipsoid(P)
        ref, _ = mvie_cvxpy(P)
        logdet = float(np.log(np.linalg.det(E.C)))
        assert abs(logdet - ref) <= 1e-4 * max(1.0, abs(ref))
        assert np.all(E.support(P.A) <= P.b + 1e-9)


def test_mvie_known_cases_and_errors() -> None:
    E = maximum_volume_inscribed_ellipsoid(HPolytope.from_box([-2.0, -1.0], [2.0, 1.0]))
    np.testing.assert_allclose(E.C, np.diag([2.0, 1.0]), atol=1e-6)
    np.testing.assert_allclose(E.d, [0.0, 0.0], atol=1e-6)
    assert E.volume() == pytest.approx(2.0 * np.pi, rel=1e-6)
    assert E.contains(np.array([1.9, 0.0])) and not E.contains(np.array([1.9, 0.9]))
    with pytest.raises(ValueError):
        maximum_volume_inscribed_ellipsoid(HPolytope([[1.0, 0.0], [0.0, 1.0]], [1.0, 1.0]))
    with pytest.raises(ValueError):  # empty interior (a segment)
        maximum_volume_inscribed_ellipsoid(HPolytope.from_vertices([[0.0, 0.0], [1.0, 0.0]]))
    with pytest.raises(ValueError):
        Ellipsoid(np.zeros((2, 2)), [0.0, 0.0])
    with pytest.raises(ValueError):
        Ellipsoid(np.eye(2), [0.0, np.inf])
    E3 = Ellipsoid(np.diag([1.0, 2.0, 3.0]), np.zeros(3))
    assert E3.volume() == pytest.approx(4.0 / 3.0 * np.pi * 6.0)


@settings(max_examples=25, deadline=None)
@given(st.integers(0, 10_000), st.floats(1.0, 3.0), st.integers(3, 60))
def test_mvie_2d_thin_and_many_rows_match_clarabel(seed: int, log_aspect: float, k: int) -> None:
    """Road-like polygons (aspect ratio 10 to 1000, rotated, far from the origin) with up to 60
    rows, as IRIS produces them."""
    rng = np.random.default_rng(seed)
    ang = np.sort(rng.uniform(0, 2 * np.pi, size=k))
    pts = np.column_stack([np.cos(ang) * 10.0**log_aspect, np.sin(ang)]) * rng.uniform(1, 3)
    th = rng.uniform(0, np.pi)
    R = np.array([[np.cos(th), -np.sin(th)], [np.sin(th), np.cos(th)]])
    pts = pts @ R.T + rng.uniform(-1e3, 1e3, size=2)
    P = HPolytope.from_vertices(pts)
    assume(P.n_constraints >= 3 and P.area() > 0)
    E = maximum_volume_inscribed_ellipsoid(P)
    ref, _ = mvie_cvxpy(P)
    logdet = float(np.log(np.linalg.det(E.C)))
    assert abs(logdet - ref) <= 1e-4 * max(1.0, abs(ref)), (logdet, ref)
    assert np.all(E.support(P.A) <= P.b + 1e-9 * np.maximum(1.0, np.abs(P.b)))
