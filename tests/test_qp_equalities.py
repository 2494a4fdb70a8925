"""Equality rows of :func:`safe_tube_env.control.qp.solve_qp`, against a reference solver."""

from __future__ import annotations

import numpy as np
import pytest

from safe_tube_env.control.qp import QPWorkspace, solve_qp


def _random_qp(rng: np.random.Generator) -> QPWorkspace:
    """A strictly convex QP with box, inequality and equality rows, feasible by construction."""
    n, m, p = 8, 12, 3
    ws = QPWorkspace()
    ws.ensure(n, m)
    M = rng.normal(size=(n, n))
    ws.P[:] = M @ M.T + 0.1 * np.eye(n)
    ws.q[:] = rng.normal(size=n)
    z0 = rng.uniform(-0.5, 0.5, size=n)  # a feasible point
    ws.G[:] = rng.normal(size=(m, n))
    ws.h[:] = ws.G @ z0 + rng.uniform(0.0, 0.3, size=m)
    ws.lb[:] = -1.0
    ws.ub[:] = 1.0
    A = rng.normal(size=(p, n))
    ws.set_equalities(A, A @ z0)
    return ws


@pytest.mark.parametrize("seed", range(20))
def test_daqp_equalities_match_clarabel(seed: int) -> None:
    ws = _random_qp(np.random.default_rng(seed))
    res = solve_qp(ws, "daqp")
    ref = solve_qp(ws, "clarabel")
    assert ref.found, "the reference solver must solve the feasible QP"
    assert res.found, "DAQP reported a feasible QP with equality rows as not solved"
    assert res.x is not None and ref.x is not None and ws.A is not None
    assert np.max(np.abs(ws.A @ res.x - ws.b)) <= 1e-9  # equalities held exactly
    assert np.allclose(res.x, ref.x, atol=1e-6)


def test_set_equalities_checks_the_shape() -> None:
    ws = QPWorkspace()
    ws.ensure(3, 0)
    with pytest.raises(ValueError, match="equality rows"):
        ws.set_equalities(np.zeros((2, 4)), np.zeros(2))


def test_ensure_clears_the_equalities() -> None:
    ws = QPWorkspace()
    ws.ensure(3, 1)
    ws.set_equalities(np.ones((1, 3)), np.ones(1))
    ws.ensure(3, 1)
    assert ws.A.shape == (0, 3)


def test_recorded_continuation_qp_with_terminal_equality() -> None:
    """A continuation QP recorded from a curve episode (26 variables, 512 rows, the terminal
    equality ``xbar_N = x_ref_N``): feasible (Clarabel solves it), but qpsolvers' DAQP
    interface reported it unsolved. ``solve_qp`` must solve it with DAQP, to Clarabel's
    minimizer."""
    from pathlib import Path

    d = np.load(Path(__file__).parent / "data" / "qp_terminal_equality.npz")
    ws = QPWorkspace()
    n, m = d["P"].shape[0], d["G"].shape[0]
    ws.ensure(n, m)
    for name in ("P", "q", "G", "h", "lb", "ub"):
        getattr(ws, name)[:] = d[name]
    ws.set_equalities(d["A"], d["b"])
    ref = solve_qp(ws, "clarabel")
    res = solve_qp(ws, "daqp")
    assert ref.found and res.found
    assert res.x is not None and ref.x is not None and ws.A is not None
    assert np.max(np.abs(ws.A @ res.x - ws.b)) <= 1e-9
    assert np.allclose(res.x, ref.x, atol=1e-5)
