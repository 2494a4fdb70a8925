"""Dense (condensed) QP assembly for the LTV MPC and the ``qpsolvers`` backend plumbing.

The MPC predicts deviations from the reference, ``dx_k = xbar_k - x_ref_k``, ``du_k = ubar_k -
u_ref_k``, with the LTV model ``dx_{k+1} = A_k dx_k + B_k du_k + c_k`` (``c_k = f(x_ref_k,
u_ref_k) - x_ref_{k+1}``). Eliminating the states (condensing) gives, for ``k = 0..N``,

.. math::

    dx_k = \\Phi_k dx_0 + \\Gamma_k dU + C_k, \\quad
    \\Phi_{k+1} = A_k \\Phi_k,\\ \\Gamma_{k+1} = A_k \\Gamma_k + [0 \\dots B_k \\dots 0],\\
    C_{k+1} = A_k C_k + c_k,

computed as one cumulative product of the stacked block ``[Phi_k | Gamma_k | C_k]``
(:func:`prediction_matrices`). Every array lives in a preallocated :class:`QPWorkspace`; the
constraint rows of all steps are formed by one batched matrix product (no loop over rows).
The MPC (:mod:`safe_tube_env.control.mpc`) assembles the same quantities in one compiled (numba)
pass that exploits the sparsity of the bicycle's Jacobians; :func:`prediction_matrices` is the
reference form.

The QP handed to the solver is ``min 1/2 z^T P z + q^T z  s.t.  G z <= h,  lb <= z <= ub``
(the ``qpsolvers`` convention).
"""

from __future__ import annotations

import ctypes
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import qpsolvers
import scipy.sparse
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]

__all__ = [
    "DEFAULT_SOLVER_OPTIONS",
    "SOLVERS",
    "QPResult",
    "QPWorkspace",
    "prediction_matrices",
    "solve_qp",
]

SOLVERS: tuple[str, ...] = ("daqp", "proxqp", "osqp", "clarabel")
"""Backends supported (and tested) by :func:`solve_qp`."""

DEFAULT_SOLVER_OPTIONS: dict[str, dict[str, Any]] = {
    "daqp": {},
    # proxsuite's dense ProxQP, called directly (:func:`_solve_proxqp`), cold start, box
    # constraints native. Settings chosen on the recorded shield QPs of tests/data/shield_qps.npz
    # (docs/qp_backends.md): with the former settings (through qpsolvers: box rows
    # stacked into C, eps_abs 1e-9, eps_rel 0, max_iter 1000) it reported 122 of 1107
    # DAQP-solved QPs primal infeasible and stopped 2 others up to 1.6e-4 away in the applied
    # input. Three causes, three settings: (1) the infeasibility test fires on these
    # ill-conditioned QPs (eigenvalues of P down to 1e-5) long before convergence:
    # eps_primal_inf 1e-16 (proxsuite's default 1e-4); (2) a point with small primal and dual
    # residuals can still be far from optimal (a QP "solved" 8.8e-3 away in u):
    # check_duality_gap with eps_duality_gap_abs 1e-7; (3) eps_abs 1e-7 with eps_rel 0 keeps
    # the applied input within 1e-6 of DAQP's (measured 6.4e-7). Warm starts falsely report
    # infeasibility (about 1 % of feasible MPC QPs), so no initial guess is ever passed.
    # A strict infeasibility test alone makes an infeasible QP run to max_iter (seconds), so
    # the solve is screened (``infeasibility_screen``): a first pass with proxsuite's own
    # eps_primal_inf; if that reports infeasibility, an LP (HiGHS) checks the constraints, and
    # only a feasible QP is solved again with eps_primal_inf 1e-16; an infeasible one is given
    # up at once.
    "proxqp": {
        "infeasibility_screen": True,
        "eps_abs": 1e-7,
        "eps_rel": 0.0,
        "check_duality_gap": True,
        "eps_duality_gap_abs": 1e-7,
        "eps_duality_gap_rel": 0.0,
        "eps_primal_inf": 1e-16,
        "max_iter": 1000,
        "compute_preconditioner": True,
    },
    # OSQP is first order: tight tolerances plus polishing to agree with the active-set solvers.
    "osqp": {
        "eps_abs": 1e-8,
        "eps_rel": 1e-8,
        "polishing": True,
        "max_iter": 50000,
        "verbose": False,
    },
    "clarabel": {"tol_gap_abs": 1e-10, "tol_gap_rel": 1e-10, "tol_feas": 1e-10},
}
"""Per-backend keyword arguments forwarded to ``qpsolvers.solve_qp``."""

_SPARSE_SOLVERS = frozenset({"osqp", "clarabel"})


def prediction_matrices(A: FloatArray, B: FloatArray, c: FloatArray, out: FloatArray) -> FloatArray:
    """Condensed LTV prediction ``dx_k = Phi_k dx_0 + Gamma_k dU + C_k`` by cumulative products.

    Parameters
    ----------
    A : ndarray, shape (N, n, n)
        Step Jacobians ``d x_{k+1} / d x_k``.
    B : ndarray, shape (N, n, m)
        Step Jacobians ``d x_{k+1} / d u_k``.
    c : ndarray, shape (N, n)
        Affine terms ``f(x_ref_k, u_ref_k) - x_ref_{k+1}``.
    out : ndarray, shape (N + 1, n, n + N m + 1)
        Preallocated output, overwritten: ``out[k] = [Phi_k | Gamma_k | C_k]``; ``Gamma_k``
        columns ``j m : (j + 1) m`` multiply ``du_j``.

    Returns
    -------
    ndarray
        ``out``.
    """
    N, n, m = B.shape
    out[0] = 0.0
    out[0, :, :n] = np.eye(n)
    for k in range(N):
        np.matmul(A[k], out[k], out=out[k + 1])
        out[k + 1, :, n + k * m : n + (k + 1) * m] += B[k]
        out[k + 1, :, -1] += c[k]
    return out


@dataclass
class QPWorkspace:
    """Preallocated arrays of one dense QP ``min 1/2 z'Pz + q'z, G z <= h, lb <= z <= ub``.

    Arrays are reallocated only when the dimensions change (e.g. the IRIS region's number of
    faces), so that steady-state assembly writes into existing memory.

    Attributes
    ----------
    P : ndarray, shape (n_var, n_var)
    q : ndarray, shape (n_var,)
    G : ndarray, shape (n_ineq, n_var)
    h : ndarray, shape (n_ineq,)
    lb, ub : ndarray, shape (n_var,)
    A : ndarray, shape (n_eq, n_var)
        Equality rows ``A z = b`` (``n_eq = 0``: none); the caller sets them with
        :meth:`set_equalities` after :meth:`ensure`.
    b : ndarray, shape (n_eq,)
    """

    n_var: int = 0
    n_ineq: int = 0
    P: FloatArray = field(default_factory=lambda: np.zeros((0, 0)))
    q: FloatArray = field(default_factory=lambda: np.zeros(0))
    G: FloatArray = field(default_factory=lambda: np.zeros((0, 0)))
    h: FloatArray = field(default_factory=lambda: np.zeros(0))
    lb: FloatArray = field(default_factory=lambda: np.zeros(0))
    ub: FloatArray = field(default_factory=lambda: np.zeros(0))
    A: FloatArray = field(default_factory=lambda: np.zeros((0, 0)))
    b: FloatArray = field(default_factory=lambda: np.zeros(0))

    def set_equalities(self, A: FloatArray, b: FloatArray) -> None:
        """Set the equality rows ``A z = b`` (shape ``(n_eq, n_var)``, ``(n_eq,)``)."""
        A = np.asarray(A, dtype=float)
        b = np.asarray(b, dtype=float)
        if A.ndim != 2 or A.shape[1] != self.n_var or b.shape != (A.shape[0],):
            raise ValueError(
                f"equality rows must be ({A.shape[0] if A.ndim == 2 else '?'}, {self.n_var}) "
                f"with a matching b, got {A.shape} and {b.shape}"
            )
        self.A, self.b = A, b

    def ensure(self, n_var: int, n_ineq: int) -> None:
        """Make the arrays ``(n_var, n_ineq)``-shaped (reallocating only on a change).

        The equality rows are cleared (set them again with :meth:`set_equalities`).
        """
        self.A = np.zeros((0, n_var))
        self.b = np.zeros(0)
        if n_var != self.n_var:
            self.n_var = n_var
            self.P = np.zeros((n_var, n_var))
            self.q = np.zeros(n_var)
            self.lb = np.zeros(n_var)
            self.ub = np.zeros(n_var)
            self.n_ineq = -1
        if n_ineq != self.n_ineq:
            self.n_ineq = n_ineq
            self.G = np.zeros((n_ineq, n_var))
            self.h = np.zeros(n_ineq)


@dataclass(frozen=True)
class QPResult:
    """Outcome of :func:`solve_qp`.

    Attributes
    ----------
    x : ndarray, shape (n_var,) or None
        Minimizer, ``None`` when the backend found none (infeasible, failure, non-finite).
    found : bool
        Whether ``x`` is a verified solution (finite and within ``tol`` of every constraint).
    solve_s : float
        Wall time of the backend call, s (``qpsolvers`` overhead included).
    max_violation : float
        ``max(G x - h, lb - x, x - ub, 0)`` of the returned point (``inf`` if none).
    """

    x: FloatArray | None
    found: bool
    solve_s: float
    max_violation: float


def _daqp_with_equalities(ws: QPWorkspace, options: dict[str, Any]) -> FloatArray | None:
    """DAQP's own API for a QP with equality rows (box, then ``G z <= h``, then ``A z = b``).

    qpsolvers 4.13's DAQP interface passes equality rows with the lower bound ``-1e30`` and
    DAQP's "immutable active" flag, so DAQP reports a feasible QP with equalities as not
    solved; here the equality rows get ``b`` as both bounds (DAQP's convention).
    """
    import daqp

    n = ws.n_var
    m_in = ws.n_ineq
    n_eq = ws.A.shape[0]
    upper = np.concatenate((ws.ub, ws.h[:m_in], ws.b))
    lower = np.concatenate((ws.lb, np.full(m_in, -1e30), ws.b))
    rows = np.vstack((ws.G[:m_in], ws.A)) if m_in else ws.A
    sense = np.zeros(n + m_in + n_eq, dtype=np.intc)
    sense[n + m_in :] = 5  # active and immutable: an equality
    x, _, exitflag, _ = daqp.solve(
        ws.P, ws.q, np.ascontiguousarray(rows), upper, lower, sense, **options
    )
    return np.asarray(x, dtype=float) if exitflag > 0 else None


def _daqp_inequalities(ws: QPWorkspace, options: dict[str, Any]) -> FloatArray | None:
    """DAQP's own API for a QP without equality rows: the call qpsolvers 4.13 makes, direct.

    The arrays handed to ``daqp.solve`` are built exactly as qpsolvers' ``daqp_solve_problem``
    builds them for a dense problem with ``lb``, ``ub`` and (possibly no) ``G z <= h``: the
    box rows first in ``bupper``/``blower``, then ``h`` over ``-1e30``, ``G`` itself as the
    constraint matrix, all senses 0, no primal start. Skipping qpsolvers' problem and
    solution objects saves its per-call overhead; the solver sees the same problem.
    """
    import daqp

    ms = ws.ub.size
    mineq = ws.n_ineq if ws.n_ineq > 0 else 0
    bupper = np.empty(ms + mineq)
    blower = np.full(ms + mineq, -1e30)
    bupper[:ms] = ws.ub
    blower[:ms] = ws.lb
    if mineq > 0:
        bupper[ms:] = ws.h
        rows = ws.G
    else:
        rows = np.zeros((0, ws.q.size))
    sense = np.zeros(ms + mineq, dtype=ctypes.c_int)
    x, _, exitflag, _ = daqp.solve(
        ws.P, ws.q, rows, bupper, blower, sense, primal_start=None, **options
    )
    return x if exitflag > 0 else None


def solve_qp(
    ws: QPWorkspace,
    solver: str = "daqp",
    options: dict[str, Any] | None = None,
    tol: float = 1e-6,
) -> QPResult:
    """Solve the QP held in ``ws`` with a ``qpsolvers`` backend; never raises on solver failure.

    Parameters
    ----------
    ws : QPWorkspace
        The assembled problem.
    solver : {"daqp", "proxqp", "osqp", "clarabel"}
        Backend name.
    options : dict, optional
        Keyword arguments for the backend, overriding :data:`DEFAULT_SOLVER_OPTIONS`.
    tol : float, default 1e-6
        Constraint violation accepted for a returned point (the solvers' own tolerances are
        tighter; OSQP after polishing is the loosest).

    Returns
    -------
    QPResult
    """
    if solver not in SOLVERS:
        raise ValueError(f"solver must be one of {SOLVERS}, got {solver!r}")
    kwargs = dict(DEFAULT_SOLVER_OPTIONS[solver])
    if options:
        kwargs.update(options)
    G = ws.G if ws.n_ineq > 0 else None
    h = ws.h if ws.n_ineq > 0 else None
    n_eq = ws.A.shape[0] if ws.A.shape[1] == ws.n_var else 0
    A = ws.A if n_eq > 0 else None
    b = ws.b if n_eq > 0 else None
    P: FloatArray | scipy.sparse.csc_matrix = ws.P
    t0 = time.perf_counter()
    if solver in _SPARSE_SOLVERS:  # they need CSC; converting here avoids qpsolvers' warning
        P = scipy.sparse.csc_matrix(ws.P)
        G = scipy.sparse.csc_matrix(G) if G is not None else None
        A = scipy.sparse.csc_matrix(A) if A is not None else None
    try:
        if solver == "daqp" and n_eq > 0:
            x = _daqp_with_equalities(ws, kwargs)
        elif solver == "daqp":
            x = _daqp_inequalities(ws, kwargs)
        elif solver == "proxqp" and n_eq == 0:
            x = _solve_proxqp(ws, kwargs)
        else:
            x = qpsolvers.solve_qp(
                P, ws.q, G, h, A=A, b=b, lb=ws.lb, ub=ws.ub, solver=solver, **kwargs
            )
    except ValueError:  # a bad option is the caller's error, not a failed solve
        raise
    except Exception:  # a backend error is a failed solve, handled by the MPC's fallback
        x = None
    solve_s = time.perf_counter() - t0
    if x is None or not np.all(np.isfinite(x)):
        return QPResult(None, False, solve_s, float("inf"))
    viol = max(float(np.max(ws.lb - x, initial=0.0)), float(np.max(x - ws.ub, initial=0.0)))
    if ws.n_ineq > 0:
        viol = max(viol, float(np.max(ws.G @ x - ws.h, initial=0.0)))
    if n_eq > 0:
        viol = max(viol, float(np.max(np.abs(ws.A @ x - ws.b), initial=0.0)))
    return QPResult(np.asarray(x, dtype=float), viol <= tol, solve_s, viol)


def _solve_proxqp(ws: QPWorkspace, options: dict[str, Any]) -> FloatArray | None:
    """Solve ``ws`` with proxsuite's dense ProxQP, cold start, native box constraints.

    Parameters
    ----------
    ws : QPWorkspace
        The assembled problem; ``G z <= h`` becomes ``-1e20 <= G z <= h``.
    options : dict
        ProxQP settings (attributes of ``proxsuite.proxqp.Settings``), plus
        ``compute_preconditioner`` (bool) for ``init``.

    Returns
    -------
    ndarray, shape (n_var,) or None
        The minimizer when ProxQP reports it solved, else None.

    Raises
    ------
    ValueError
        On an option that is not a ProxQP setting (naming the valid ones).
    """
    import proxsuite

    opts = dict(options)
    precondition = bool(opts.pop("compute_preconditioner", True))
    screen = bool(opts.pop("infeasibility_screen", False))
    opts.pop("backend", None)  # qpsolvers' backend choice: this path is always dense
    G = ws.G if ws.n_ineq > 0 else None
    h = ws.h if ws.n_ineq > 0 else None
    lo = np.full(ws.n_ineq, -1e20) if ws.n_ineq > 0 else None

    def run(settings: dict[str, Any]) -> Any:
        qp = proxsuite.proxqp.dense.QP(ws.n_var, 0, ws.n_ineq, True)
        valid = sorted(a for a in dir(qp.settings) if not a.startswith("_"))
        for key, val in settings.items():
            if key not in valid:
                raise ValueError(f"unknown proxqp option {key!r}; valid: {valid}")
            setattr(qp.settings, key, val)
        qp.init(ws.P, ws.q, None, None, G, lo, h, ws.lb, ws.ub, compute_preconditioner=precondition)
        qp.solve()
        return qp.results

    out = proxsuite.proxqp.QPSolverOutput
    if screen and "eps_primal_inf" in opts:
        first = {k: v for k, v in opts.items() if k != "eps_primal_inf"}
        res = run(first)
        if res.info.status == out.PROXQP_PRIMAL_INFEASIBLE and _feasible(ws):
            res = run(opts)  # a false alarm: solve again with the strict test
    else:
        res = run(opts)
    if res.info.status != out.PROXQP_SOLVED:
        return None
    return np.asarray(res.x, dtype=float).copy()


def _feasible(ws: QPWorkspace) -> bool:
    """Whether ``G z <= h, lb <= z <= ub`` has a point (an LP with HiGHS, zero objective)."""
    from scipy.optimize import linprog

    res = linprog(
        np.zeros(ws.n_var),
        A_ub=ws.G if ws.n_ineq > 0 else None,
        b_ub=ws.h if ws.n_ineq > 0 else None,
        bounds=np.column_stack([ws.lb, ws.ub]),
        method="highs",
    )
    return bool(res.status == 0)
