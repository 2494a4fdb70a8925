"""Log marginal likelihood of the GP and its gradient (R&W eq. 2.30, 5.9) on squared
distances per feature group, and the bounded L-BFGS-B advanced one evaluation at a time for
the amortized hyper-parameter fits (:class:`SteppedLBFGSB`, :class:`FitJob`).
"""

from __future__ import annotations

import importlib
import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
import scipy.linalg
import scipy.linalg.lapack
import scipy.optimize
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]

__all__ = [
    "STEPPABLE_LBFGSB",
    "FitJob",
    "SteppedLBFGSB",
    "neg_lml_and_grad",
    "sq_dist_groups",
]

_LOG_2PI = math.log(2.0 * math.pi)


# ---------------------------------------------------------------------------------------------
# Marginal likelihood (dense, used only at refit time).
# ---------------------------------------------------------------------------------------------


def sq_dist_groups(X: FloatArray, groups: tuple[tuple[int, ...], ...]) -> FloatArray:
    """Squared distances summed over the input columns of each raw feature, (F, n, n)."""
    out = np.empty((len(groups), X.shape[0], X.shape[0]))
    for f, cols in enumerate(groups):
        acc = np.zeros((X.shape[0], X.shape[0]))
        for c in cols:
            diff = X[:, c, None] - X[None, :, c]
            acc += diff * diff
        out[f] = acc
    return out


def neg_lml_and_grad(
    log_params: FloatArray, D: FloatArray, y: FloatArray
) -> tuple[float, FloatArray]:
    """Negative log marginal likelihood and its gradient w.r.t. log-hyperparameters.

    Parameters
    ----------
    log_params : ndarray, shape (F + 2,)
        ``[log l_1, ..., log l_F, log sf2, log sn2]``.
    D : ndarray, shape (F, n, n)
        Squared input distances per raw feature (``sq_dist_groups``).
    y : ndarray, shape (n,)
        Targets of one output.

    Returns
    -------
    float, ndarray of shape (F + 2,)
        ``-log p(y | X)`` (R&W eq. 2.30) and its gradient (R&W eq. 5.9,
        ``d lml / d p = 0.5 tr((alpha alpha^T - K^{-1}) dK/dp)``).
    """
    F = D.shape[0]
    n = y.shape[0]
    ls2 = np.exp(2.0 * log_params[:F])
    sf2 = math.exp(log_params[F])
    sn2 = math.exp(log_params[F + 1])
    S = np.tensordot(1.0 / ls2, D, axes=1)
    KE = sf2 * np.exp(-0.5 * S)
    K = KE.copy()
    K.flat[:: n + 1] += sn2
    c, info = scipy.linalg.lapack.dpotrf(K, lower=1, clean=1, overwrite_a=1)
    if info != 0:
        return 1e25, np.zeros_like(log_params)
    alpha, _ = scipy.linalg.lapack.dpotrs(c, y, lower=1)
    log_det_half = float(np.sum(np.log(np.diag(c))))
    lml = -0.5 * float(y @ alpha) - log_det_half - 0.5 * n * _LOG_2PI
    c_inv, info = scipy.linalg.lapack.dtrtri(c, lower=1, overwrite_c=1)
    if info != 0:
        return 1e25, np.zeros_like(log_params)
    W = np.outer(alpha, alpha)
    W -= c_inv.T @ c_inv  # K^{-1} = L^{-T} L^{-1}
    WKE = W * KE
    grad = np.empty_like(log_params)
    for f in range(F):
        grad[f] = 0.5 * float(np.vdot(WKE, D[f])) / ls2[f]
    grad[F] = 0.5 * float(WKE.sum())
    grad[F + 1] = 0.5 * sn2 * float(np.trace(W))
    return -lml, -grad


# ---------------------------------------------------------------------------------------------
# L-BFGS-B advanced one likelihood evaluation at a time (amortized hyperparameter fits).
# ---------------------------------------------------------------------------------------------

# scipy.optimize.minimize(method="L-BFGS-B") drives the reverse-communication routine ``setulb``
# of the private module scipy.optimize._lbfgsb: the routine returns whenever it needs f and g at
# a new x, which lets a fit stop between two evaluations and resume at the next update.  Its
# calling convention is that of SciPy >= 1.15 (the C translation of the Fortran code); with any
# other signature the amortized fit falls back to one whole scipy.optimize.minimize per output
# and update (still amortized over the outputs).  ``tests/test_gp.py`` checks that the iterates
# equal those of scipy.optimize.minimize bit for bit.
_SETULB_SIGNATURE = (
    "setulb(m,x,l,u,nbd,f,g,factr,pgtol,wa,iwa,task,lsave,isave,dsave,maxls,ln_task)"
)
try:
    _lbfgsb: Any = importlib.import_module("scipy.optimize._lbfgsb")
except ImportError:  # pragma: no cover - depends on the SciPy build
    _lbfgsb = None
STEPPABLE_LBFGSB = _lbfgsb is not None and str(getattr(_lbfgsb.setulb, "__doc__", "")).startswith(
    _SETULB_SIGNATURE
)
# Task codes of setulb (scipy/optimize/__lbfgsb.h) and the defaults of scipy's L-BFGS-B options.
_TASK_FG, _TASK_NEW_X, _TASK_STOP = 3, 1, 5
_STOP_MAXITER, _STOP_MAXFUN = 504, 502
_LBFGSB_MAXCOR = 10
_LBFGSB_FTOL = 2.2204460492503131e-09
_LBFGSB_GTOL = 1e-5
_LBFGSB_MAXLS = 20
_LBFGSB_MAXFUN = 15000


class SteppedLBFGSB:
    """Bounded L-BFGS-B minimization that is advanced one function evaluation at a time.

    Replicates the driver loop of ``scipy.optimize.minimize(fun, x0, jac=True,
    method="L-BFGS-B", bounds=..., options={"maxiter": maxiter})`` with scipy's default options:
    same routine, same inputs and the same memoization of the last evaluated point, hence the
    same iterates and result.

    Parameters
    ----------
    fun : callable
        ``fun(x) -> (f, g)``, value and gradient at ``x`` of shape (n,).
    x0 : ndarray, shape (n,)
        Start point (clipped to the bounds, as scipy does).
    lower, upper : ndarray, shape (n,)
        Bounds (``-inf`` / ``inf`` for none), ``lower < upper``.
    maxiter : int
        Iteration limit.
    """

    def __init__(
        self,
        fun: Callable[[FloatArray], tuple[float, FloatArray]],
        x0: FloatArray,
        lower: FloatArray,
        upper: FloatArray,
        maxiter: int,
    ) -> None:
        n = x0.shape[0]
        m = _LBFGSB_MAXCOR
        self._fun = fun
        self._maxiter = maxiter
        self.x = np.clip(np.array(x0, dtype=np.float64), lower, upper)
        fin_lo, fin_hi = np.isfinite(lower), np.isfinite(upper)
        self._lo = np.where(fin_lo, lower, 0.0)
        self._hi = np.where(fin_hi, upper, 0.0)
        # scipy's bounds_map: 0 none, 1 lower only, 2 both, 3 upper only
        self._nbd = np.where(fin_lo, np.where(fin_hi, 2, 1), np.where(fin_hi, 3, 0)).astype(
            np.int32
        )
        self.f = 0.0
        self.g = np.zeros(n)
        self._wa = np.zeros(2 * m * n + 5 * n + 11 * m * m + 8 * m)
        self._iwa = np.zeros(3 * n, dtype=np.int32)
        self._task = np.zeros(2, dtype=np.int32)
        self._ln_task = np.zeros(2, dtype=np.int32)
        self._lsave = np.zeros(4, dtype=np.int32)
        self._isave = np.zeros(44, dtype=np.int32)
        self._dsave = np.zeros(29)
        self._x_eval: FloatArray | None = None
        self.nit = 0
        self.nfev = 0
        self.done = False
        self._advance()

    def _advance(self) -> None:
        """Run setulb until it asks for f and g at a new point or terminates."""
        while True:
            _lbfgsb.setulb(
                _LBFGSB_MAXCOR,
                self.x,
                self._lo,
                self._hi,
                self._nbd,
                self.f,
                self.g,
                _LBFGSB_FTOL / np.finfo(float).eps,
                _LBFGSB_GTOL,
                self._wa,
                self._iwa,
                self._task,
                self._lsave,
                self._isave,
                self._dsave,
                _LBFGSB_MAXLS,
                self._ln_task,
            )
            task = self._task[0]
            if task == _TASK_FG:
                if self._x_eval is not None and np.array_equal(self.x, self._x_eval):
                    continue  # scipy's ScalarFunction returns the memoized f, g
                return
            if task == _TASK_NEW_X:
                self.nit += 1
                if self.nit >= self._maxiter:
                    self._task[0], self._task[1] = _TASK_STOP, _STOP_MAXITER
                elif self.nfev > _LBFGSB_MAXFUN:
                    self._task[0], self._task[1] = _TASK_STOP, _STOP_MAXFUN
                continue
            self.done = True
            return

    def evaluate(self) -> None:
        """Evaluate ``fun`` at the requested point and advance to the next request or the end."""
        if self.done:
            return
        x = self.x.copy()
        f, g = self._fun(x)
        self.f = float(f)
        self.g = np.array(g, dtype=np.float64)
        self._x_eval = x
        self.nfev += 1
        self._advance()


@dataclass(eq=False)
class FitJob:
    """State of an amortized hyperparameter fit (see :meth:`DisturbanceGP._advance_fit`)."""

    D: FloatArray
    """Squared distances of the snapshot points per raw feature, shape (F, m, m)."""
    Y: FloatArray
    """Residuals of the snapshot points per output, shape (4, m) (rows contiguous)."""
    maxiter: int
    budget: int
    """Likelihood evaluations per update."""
    output: int = 0
    """Output being fitted."""
    run: SteppedLBFGSB | None = None
    p0: FloatArray | None = None
    f0: float | None = None
    """Objective at the unclipped start ``p0`` (the acceptance test of the whole fit)."""
