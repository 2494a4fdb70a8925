"""Heading-frame LQR (DESIGN §5, "Tube")."""

from __future__ import annotations

import numpy as np
import pytest

from safe_tube_env.control.lqr import (
    dlqr,
    heading_frame,
    heading_frame_lqr,
    heading_frame_model,
    spectral_radius,
)
from safe_tube_env.dynamics import KinematicBicycle

MODEL = KinematicBicycle(2.85)
DT = 0.05
Q = np.diag([10.0, 10.0, 1.0, 1.0])
R = np.diag([0.1, 1.0])


def test_dlqr_solves_the_riccati_equation() -> None:
    A, B = heading_frame_model(MODEL, 10.0, DT)
    K, P = dlqr(A, B, Q, R)
    # DARE residual and the gain formula
    res = A.T @ P @ A - A.T @ P @ B @ np.linalg.solve(R + B.T @ P @ B, B.T @ P @ A) + Q - P
    assert np.max(np.abs(res)) < 1e-8 * np.max(np.abs(P))
    assert np.allclose(K, -np.linalg.solve(R + B.T @ P @ B, B.T @ P @ A))
    assert spectral_radius(A + B @ K) < 1.0
    # optimal cost-to-go: one step of the closed loop decreases x'Px by exactly x'(Q + K'RK)x
    x = np.array([0.3, -0.2, 0.5, 0.05])
    xn = (A + B @ K) @ x
    assert np.isclose(x @ P @ x - xn @ P @ xn, x @ (Q + K.T @ R @ K) @ x, rtol=1e-9)


def test_dlqr_rejects_bad_shapes() -> None:
    A, B = heading_frame_model(MODEL, 10.0, DT)
    with pytest.raises(ValueError, match="inconsistent shapes"):
        dlqr(A, B, Q, np.eye(3))


def test_heading_frame_is_orthogonal_and_rotates_position_only() -> None:
    T = heading_frame(0.7)
    assert np.allclose(T @ T.T, np.eye(4))
    e = np.array([np.cos(0.7), np.sin(0.7), 2.0, 0.1])  # a unit step along the heading
    assert np.allclose(T @ e, [1.0, 0.0, 2.0, 0.1])


@pytest.mark.parametrize("v", [3.0, 10.0, 25.0])
def test_heading_frame_gain_is_stable_at_every_heading_global_gain_is_not(v: float) -> None:
    lqr = heading_frame_lqr(MODEL, v, DT, Q, R)
    rho_loc = spectral_radius(lqr.A_K)
    assert rho_loc < 1.0
    for theta in np.linspace(-np.pi, np.pi, 9):
        A, B = MODEL.jacobians(np.array([0.0, 0.0, lqr.speed, theta]), np.zeros(2), DT)
        closed = A + B @ lqr.global_gain(theta)
        # same closed loop up to the orthogonal change of frame
        assert np.allclose(heading_frame(theta) @ closed @ heading_frame(theta).T, lqr.A_K)
        assert np.isclose(spectral_radius(closed), rho_loc)
    # a fixed global-frame gain designed at heading 0 (= K_loc) loses stability at theta = pi/2
    A, B = MODEL.jacobians(np.array([0.0, 0.0, lqr.speed, np.pi / 2]), np.zeros(2), DT)
    assert spectral_radius(A + B @ lqr.K_loc) > 1.0
    assert spectral_radius(A + B @ lqr.global_gain(np.pi / 2)) < 1.0


def test_speed_floor() -> None:
    lqr = heading_frame_lqr(MODEL, 0.0, DT, Q, R, v_floor=3.0)
    assert lqr.speed == 3.0
    assert spectral_radius(lqr.A_K) < 1.0
    # at standstill the lateral error is uncontrollable: dp_y/d(delta) = 0 and no stabilizing DARE
    A0, B0 = heading_frame_model(MODEL, 0.0, DT)
    assert np.allclose(B0[1], 0.0) and np.allclose(A0[1], [0.0, 1.0, 0.0, 0.0])
    with pytest.raises((np.linalg.LinAlgError, ValueError)):
        dlqr(A0, B0, Q, R)
    with pytest.raises(ValueError, match="v_floor"):
        heading_frame_lqr(MODEL, 5.0, DT, Q, R, v_floor=0.0)
