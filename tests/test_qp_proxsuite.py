"""proxsuite (ProxQP) solves every recorded shield QP that DAQP solves, with the same input.

``tests/data/shield_qps.npz`` holds QPs the tube shield solved in a scripted run (made by
``benchmarks/record_shield_qps.py``), most of them ones that proxsuite with its former settings
(through qpsolvers, eps_abs 1e-9, eps_rel 0, max_iter 1000) reported infeasible, and the affine
map ``u = c + M z`` from a QP solution to the applied input. The reference is DAQP, an exact
active-set solver, whose solution is also checked against the KKT conditions here.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import qpsolvers

from safe_tube_env.control.qp import DEFAULT_SOLVER_OPTIONS, QPWorkspace, solve_qp

DATA = Path(__file__).parent / "data" / "shield_qps.npz"


def _load() -> list[dict[str, np.ndarray]]:
    if not DATA.is_file():
        raise FileNotFoundError(f"{DATA} is missing (benchmarks/record_shield_qps.py makes it)")
    with np.load(DATA) as f:
        n = len([k for k in f.files if k.endswith("_P")])
        return [
            {k: f[f"{i}_{k}"] for k in ("P", "q", "G", "h", "lb", "ub", "M", "c")} for i in range(n)
        ]


def _ws(qp: dict[str, np.ndarray]) -> QPWorkspace:
    ws = QPWorkspace()
    ws.ensure(qp["P"].shape[0], qp["G"].shape[0])
    for k in ("P", "q", "G", "h", "lb", "ub"):
        getattr(ws, k)[...] = qp[k]
    return ws


def _kkt_residual(qp: dict[str, np.ndarray], x: np.ndarray) -> float:
    """Stationarity residual of ``x`` with the best nonnegative multipliers of its active set."""
    P, q, G, h, lb, ub = (qp[k] for k in ("P", "q", "G", "h", "lb", "ub"))
    n = len(q)
    tol = 1e-8
    rows = [G[i] for i in np.flatnonzero(G @ x >= h - tol)]
    rows += [-np.eye(n)[i] for i in np.flatnonzero(x <= lb + tol)]
    rows += [np.eye(n)[i] for i in np.flatnonzero(x >= ub - tol)]
    grad = P @ x + q
    if not rows:
        return float(np.abs(grad).max())
    from scipy.optimize import nnls

    A = np.asarray(rows).T  # grad + A lam = 0, lam >= 0
    lam, _ = nnls(A, -grad, maxiter=2000)
    return float(np.abs(grad + A @ lam).max())


QPS = _load()


def test_recorded_file_holds_qps_the_former_settings_got_wrong() -> None:
    assert len(QPS) >= 10
    failed = 0
    for qp in QPS:
        try:
            x = qpsolvers.solve_qp(
                qp["P"],
                qp["q"],
                qp["G"],
                qp["h"],
                lb=qp["lb"],
                ub=qp["ub"],
                solver="proxqp",
                backend="dense",
                eps_abs=1e-9,
                eps_rel=0.0,
                max_iter=1000,
            )
        except Exception:
            x = None
        failed += x is None
    assert failed >= len(QPS) // 2  # the file is a test of the problem, not only easy QPs


@pytest.mark.parametrize("i", range(len(QPS)))
def test_proxsuite_solves_every_daqp_solved_shield_qp_with_the_same_input(i: int) -> None:
    qp = QPS[i]
    ws = _ws(qp)
    ref = solve_qp(ws, "daqp")
    assert ref.found and ref.x is not None
    assert _kkt_residual(qp, ref.x) < 1e-6  # DAQP's point is the optimum
    res = solve_qp(ws, "proxqp")
    assert res.found and res.x is not None, "proxsuite did not solve a QP that DAQP solves"
    u_ref = qp["c"] + qp["M"] @ ref.x
    u_px = qp["c"] + qp["M"] @ res.x
    np.testing.assert_allclose(u_px, u_ref, rtol=0.0, atol=1e-4)
    f = lambda z: 0.5 * z @ qp["P"] @ z + qp["q"] @ z  # noqa: E731
    assert f(res.x) <= f(ref.x) + 1e-6 * max(1.0, abs(f(ref.x)))


def test_proxsuite_refuses_an_unknown_setting_naming_the_valid_ones() -> None:
    with pytest.raises(ValueError, match="eps_abs"):
        solve_qp(_ws(QPS[0]), "proxqp", {"eps_absolute": 1e-6})
    assert "initial_guess" not in DEFAULT_SOLVER_OPTIONS["proxqp"]  # cold start, always


def test_proxsuite_gives_up_on_an_infeasible_shield_qp() -> None:
    """Rows ``z_0 <= -1`` and ``-z_0 <= -1`` (``z_0 >= 1``) make a recorded QP infeasible by
    construction: the strict infeasibility test must not turn it into a "solution"."""
    for qp in QPS[:5]:
        bad = dict(qp)
        e = np.zeros(len(qp["q"]))
        e[0] = 1.0
        bad["G"] = np.vstack([qp["G"], e, -e])
        bad["h"] = np.r_[qp["h"], -1.0, -1.0]
        ws = _ws(bad)
        assert not solve_qp(ws, "daqp").found
        res = solve_qp(ws, "proxqp")
        assert not res.found and res.x is None
