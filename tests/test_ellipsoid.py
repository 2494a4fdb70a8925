"""Ellipsoid and MVIE: the compiled 2-D solver and the n-D fallback against cvxpy + Clarabel."""

import cvxpy as cp
import numpy as np
import pytest

from safe_tube_env.geometry import Ellipsoid, HPolytope, maximum_volume_inscribed_ellipsoid


def mvie_cvxpy(P: HPolytope) -> tuple[float, np.ndarray]:
    n = P.dim
    C = cp.Variable((n, n), PSD=True)
    d = cp.Variable(n)
    cons = [cp.norm(C @ a) + a @ d <= bi for a, bi in zip(P.A, P.b, strict=True)]
    prob = cp.Problem(cp.Maximize(cp.log_det(C)), cons)
    prob.solve(solver=cp.CLARABEL, tol_gap_abs=1e-10, tol_gap_rel=1e-10, tol_feas=1e-10)
    assert prob.status == cp.OPTIMAL
    return float(prob.value), np.asarray(d.value)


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
