"""Kinematic bicycle: exact update vs fine integration, Jacobians vs finite differences."""

from __future__ import annotations

import warnings

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.integrate import solve_ivp

from safe_tube_env.dynamics import KinematicBicycle, sinc, sinc_prime

MODEL = KinematicBicycle(2.7)


def _integrate(x0: np.ndarray, u: np.ndarray, dt: float) -> np.ndarray:
    """Continuous model x' = [v cos th, v sin th, a, v tan(delta)/L] with a stop at v = 0."""
    a, delta = u
    kappa = np.tan(delta) / MODEL.wheelbase

    def f(_t: float, x: np.ndarray) -> np.ndarray:
        v = max(x[2], 0.0)
        acc = a if (x[2] > 0.0 or a > 0.0) else 0.0
        return np.array([v * np.cos(x[3]), v * np.sin(x[3]), acc, v * kappa])

    stop = lambda _t, x: x[2]  # noqa: E731
    stop.terminal = True  # type: ignore[attr-defined]
    stop.direction = -1  # type: ignore[attr-defined]
    sol = solve_ivp(f, (0.0, dt), x0, rtol=1e-11, atol=1e-12, events=stop if a < 0 else None)
    x = sol.y[:, -1].copy()
    x[2] = max(x[2], 0.0)
    return x


@settings(max_examples=80, deadline=None)
@given(
    v=st.floats(-1.0, 30.0),
    th=st.floats(-np.pi, np.pi),
    a=st.floats(-6.0, 3.0),
    delta=st.floats(-0.5, 0.5),
    dt=st.sampled_from([0.05, 0.1, 0.3]),
)
def test_step_matches_fine_integration(
    v: float, th: float, a: float, delta: float, dt: float
) -> None:
    x0 = np.array([1.0, -2.0, v, th])
    u = np.array([a, delta])
    np.testing.assert_allclose(MODEL.step(x0, u, dt), _integrate(x0, u, dt), atol=1e-7)


def test_braking_stops_without_reversing() -> None:
    x = MODEL.step(np.array([0.0, 0.0, 1.0, 0.0]), np.array([-6.0, 0.0]), 0.5)
    assert x[2] == 0.0
    assert x[0] == pytest.approx(1.0 / 12.0)  # v^2 / (2 |a|)


def test_standstill_and_negative_speed_are_finite_and_exact() -> None:
    """v = 0 with any a, and (perceived) negative speeds: no NaN, no warning, the ramp semantics."""
    v = np.array([0.0, 0.0, 0.0, -0.2, -0.2, -0.2, -0.2, -1e-300, 0.3])
    a = np.array([-6.0, 0.0, 3.0, -6.0, 0.0, 3.0, 5.0, 0.0, -6.0])
    x = np.stack([np.zeros_like(v), np.zeros_like(v), v, np.full_like(v, 0.3)], -1)
    u = np.stack([a, np.full_like(a, 0.2)], -1)
    dt = 0.05
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        out = MODEL.step(x, u, dt)
    assert np.all(np.isfinite(out))
    np.testing.assert_array_equal(out[:, 2], np.maximum(v + a * dt, 0.0))
    dist = np.hypot(out[:, 0], out[:, 1])
    # at rest, braking or coasting: no motion; a negative speed with a weak push: no motion
    np.testing.assert_array_equal(dist[[0, 1, 3, 4, 5, 7]], 0.0)
    np.testing.assert_array_equal(out[[0, 1, 3, 4, 5, 7], 3], 0.3)
    assert dist[2] == pytest.approx(0.5 * 3.0 * dt**2, rel=1e-6)  # from rest
    v1 = -0.2 + 5.0 * dt
    assert dist[6] == pytest.approx(v1**2 / (2 * 5.0), rel=1e-6)  # deficit accelerated away
    assert dist[8] == pytest.approx(0.3**2 / 12.0, rel=1e-6)  # stops inside the step
    for i in range(len(v)):
        np.testing.assert_allclose(out[i], _integrate(x[i], u[i], dt), atol=1e-9)


def test_step_is_continuously_differentiable_in_speed_at_rest() -> None:
    """Across v = 0 (a > 0) the update and its speed derivative are continuous."""
    u = np.array([2.0, 0.3])
    dt = 0.05
    h = 1e-7

    def f(v: float) -> np.ndarray:
        return MODEL.step(np.array([0.0, 0.0, v, 0.2]), u, dt)

    left = (f(0.0) - f(-h)) / h
    right = (f(h) - f(0.0)) / h
    np.testing.assert_allclose(f(-1e-12), f(1e-12), atol=1e-12)
    np.testing.assert_allclose(left, right, atol=1e-5)
    A, _ = MODEL.jacobians(np.array([0.0, 0.0, 0.0, 0.2]), u, dt)
    np.testing.assert_allclose(A[:, 2], right, atol=1e-5)


def test_continuity_at_zero_curvature() -> None:
    x = np.array([0.0, 0.0, 12.0, 0.4])
    deltas = np.array([0.0, 1e-12, -1e-12, 1e-9, 1e-6])
    out = MODEL.step(np.broadcast_to(x, (5, 4)), np.stack([np.ones(5), deltas], -1), 0.05)
    # straight-line truth for delta = 0
    ell = 12.0 * 0.05 + 0.5 * 0.05**2
    np.testing.assert_allclose(out[0, :2], ell * np.array([np.cos(0.4), np.sin(0.4)]), atol=1e-15)
    # distance from the straight result is O(delta): tiny and smooth
    assert np.all(np.abs(out[1:3] - out[0]) < 1e-12)
    assert np.linalg.norm(out[4, :2] - out[0, :2]) < 1e-5


def test_sinc_prime_matches_finite_difference() -> None:
    phi = np.array([-1.0, -1e-3, -1e-5, 0.0, 1e-5, 1e-4, 2e-4, 0.3, 2.0])
    h = 1e-6
    fd = (sinc(phi + h) - sinc(phi - h)) / (2 * h)
    np.testing.assert_allclose(sinc_prime(phi), fd, atol=1e-8)


@settings(max_examples=60, deadline=None)
@given(
    v=st.floats(0.5, 30.0),
    th=st.floats(-np.pi, np.pi),
    a=st.floats(-3.0, 3.0),
    delta=st.floats(-0.5, 0.5),
)
def test_jacobians_match_finite_differences(v: float, th: float, a: float, delta: float) -> None:
    x = np.array([3.0, 4.0, v, th])
    u = np.array([a, delta])
    dt = 0.05
    A, B = MODEL.jacobians(x, u, dt)
    h = 1e-6
    A_fd = np.stack(
        [
            (MODEL.step(x + h * e, u, dt) - MODEL.step(x - h * e, u, dt)) / (2 * h)
            for e in np.eye(4)
        ],
        axis=-1,
    )
    B_fd = np.stack(
        [
            (MODEL.step(x, u + h * e, dt) - MODEL.step(x, u - h * e, dt)) / (2 * h)
            for e in np.eye(2)
        ],
        axis=-1,
    )
    np.testing.assert_allclose(A, A_fd, atol=1e-7)
    np.testing.assert_allclose(B, B_fd, atol=1e-7)


def test_batched_shapes() -> None:
    x = np.random.default_rng(0).uniform(0, 10, (7, 3, 4))
    u = np.zeros(2)
    assert MODEL.step(x, u, 0.05).shape == (7, 3, 4)
    A, B = MODEL.jacobians(x, u, 0.05)
    assert A.shape == (7, 3, 4, 4) and B.shape == (7, 3, 4, 2)


@pytest.mark.parametrize("bad", [0.0, -1.0, np.nan, np.inf])
def test_invalid_parameters(bad: float) -> None:
    with pytest.raises(ValueError, match="wheelbase"):
        KinematicBicycle(bad)
    with pytest.raises(ValueError, match="dt"):
        MODEL.step(np.zeros(4), np.zeros(2), bad)


def test_single_state_fast_path_is_bitwise_the_batched_update() -> None:
    rng = np.random.default_rng(0)
    n = 5000
    v = np.where(rng.uniform(size=n) < 0.3, rng.uniform(-0.5, 0.5, n), rng.uniform(0, 40, n))
    x = np.stack([rng.uniform(-99, 99, n), rng.uniform(-99, 99, n), v, rng.uniform(-4, 4, n)], -1)
    delta = np.where(rng.uniform(size=n) < 0.1, 0.0, rng.uniform(-0.6, 0.6, n))
    u = np.stack([rng.uniform(-7, 4, n), delta], -1)
    batched = MODEL.step(x, u, 0.05)
    single = np.array([MODEL.step(xi, ui, 0.05) for xi, ui in zip(x, u, strict=True)])
    np.testing.assert_array_equal(single, batched)
