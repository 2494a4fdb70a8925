"""Online Gaussian-process learner of the ego disturbance bound W.

The paper ("Safe planning and control under uncertainty for self-driving", section on GP
disturbance learning) models the mismatch between the perceived transition and the controller's
nominal kinematic-bicycle model as a function of the state and learns it online with Gaussian
process regression; the robust tube MPC then uses the box ``W(x) = mu(x) ± c sigma(x)`` as its
disturbance set.  This module implements that learner with bounded per-step cost:

* zero-mean GP, squared-exponential kernel with automatic relevance determination (ARD), one
  independent GP per output (the four residual components ``[p_x, p_y, v, theta]``), each with its
  own length scales, signal variance and noise variance.  All outputs share the input window, so
  the state of the learner is one Cholesky factor per output;
* a sliding window of the last ``n_max`` points.  Appending a point is a rank-one extension of the
  Cholesky factor and dropping the oldest point is a rank-one *update* of the trailing block
  (``L22' L22'^T = L22 L22^T + l21 l21^T``) done with Givens rotations, so a step costs
  ``O(n^2)`` per output and no refactorization happens between hyperparameter fits;
* the whitened targets ``z = L^{-1} y`` are carried through both operations, so the predictive
  equations of Rasmussen & Williams (2006), Algorithm 2.1, need a single triangular solve per
  output and query: ``v = L^{-1} k*``, ``mu = v^T z``, ``var_f = k(x*, x*) - v^T v``;
* hyperparameters fitted by maximizing the log marginal likelihood (R&W eq. 2.30, gradient
  eq. 5.9) with bounded L-BFGS-B on log-parameters, when the window first holds ``min_points``
  points and then every ``refit_every`` updates (a few warm-started iterations on at most
  ``fit_max_points`` evenly strided window points), followed by a refactorization.  By default
  these fits are amortized: a few likelihood evaluations per update, one output after the other,
  so no update costs more than a fraction of a millisecond; the result is that of the whole fit
  (:meth:`DisturbanceGP.fit_hyperparameters`) on the data of the triggering update.

Input features
--------------
The inputs are selected components of the state ``x = [p_x, p_y, v, theta]`` (indices
``GPConfig.feature_indices``, default ``(2, 3)`` i.e. ``[v, theta]``).  With
``GPConfig.embed_angle`` (default) the heading is fed as ``(cos theta, sin theta)`` with a single
length scale shared by both columns.  The squared-exponential kernel on the embedding equals
``exp(-2 sin^2(dtheta / 2) / l_theta^2)``, MacKay's periodic kernel: ``theta`` and
``theta + 2 pi`` are the same input and there is no discontinuity at ``±pi``.  Without the
embedding the raw angle (rad) is used.

Bound semantics
---------------
``bound(x)`` returns ``mu ± c_eff sigma`` with ``sigma`` the predictive standard deviation of the
*observations* (latent variance plus noise variance).  ``c_eff = c`` (default 3) unless
``GPConfig.calibration == "conformal"``, in which case ``c_eff = max(c, q)`` with ``q`` the
online split-conformal quantile of the joint normalized score
``max_j |r_j - mu_j| / sigma_j`` of recent out-of-sample residuals, at level
``calibration_level``; with ``GPConfig.calibration_scores == "per_output"`` each output ``j`` has
its own score ``|r_j - mu_j| / sigma_j`` and width ``c_eff,j`` (per-output coverage at the level,
joint coverage at least ``1 - 4 (1 - level)``).  The calibrated bound is therefore never narrower
than the ``c``-sigma box.
Until the window holds ``min_points`` points the conservative prior box
``[-prior_halfwidth, prior_halfwidth]`` is returned.

The learner records how often the residual of each update fell inside the bound that ``bound``
would have returned at that state just before the update (``coverage``).

Window and calibration
----------------------
On SafeTube rollouts the residual of a perceived transition is dominated by the perception
error, a bounded random walk per episode (``NoiseConfig.perception_rate``): a bias that drifts
slowly in time and is *not* a function of ``[v, theta]``.  With a long window (200 points,
10 s) the GP averages over several bias levels: its mean lags the current bias while the fitted
noise variance reflects only the fast part.  That window, first fitted at 20 points, covered
97-99 % of the residuals jointly at ``3 sigma`` when reset per episode (below the 98 % goal in
some rollouts; a fit on 20 points often explains noise by short length scales) and 79-96 %
when carried across episodes.  The defaults (``n_max = 50``, first fit at 30 points, refit every 100
updates) keep the GP local in time; ``benchmarks/gp.py`` measures >= 99 % joint coverage at
``c = 3`` on the curve and overtake scenarios (``benchmarks/results/gp.md``).  A new episode
draws a new bias, so call :meth:`DisturbanceGP.reset` at episode boundaries (the safety shield
does); carried across episodes, the window predicts the previous episode's bias for a while.
Conformal calibration (``calibration="conformal"``) remains available as a distribution-free
safeguard; on these rollouts its quantile rarely exceeds ``c`` and the box barely changes.
"""

from __future__ import annotations

import importlib
import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Literal

import numba as nb
import numpy as np
import scipy.linalg
import scipy.linalg.lapack
import scipy.optimize
from numpy.typing import ArrayLike, NDArray

__all__ = [
    "CoverageStats",
    "DisturbanceBound",
    "DisturbanceGP",
    "GPConfig",
    "GPHyperparameters",
    "state_residual",
]

FloatArray = NDArray[np.float64]

STATE_DIM = 4
"""Dimension of the ego state ``[p_x, p_y, v, theta]`` and of the residual."""
THETA_INDEX = 3
"""Index of the heading in the state."""
_STATE_NAMES = ("p_x", "p_y", "v", "theta")
# Default initial length scale per state component (m, m, m/s, rad or unit-circle units).
_DEFAULT_LENGTH_SCALE = (20.0, 20.0, 5.0, 1.0)
_LOG_2PI = math.log(2.0 * math.pi)


def _as_float_tuple(name: str, value: object, length: int | None = None) -> tuple[float, ...]:
    try:
        out = tuple(float(v) for v in value)  # type: ignore[attr-defined]
    except TypeError as exc:
        raise TypeError(f"GPConfig.{name} must be a sequence of floats, got {value!r}") from exc
    if length is not None and len(out) != length:
        raise ValueError(f"GPConfig.{name} must have {length} entries, got {len(out)}: {out}")
    if not all(math.isfinite(v) and v > 0.0 for v in out):
        raise ValueError(f"GPConfig.{name} entries must be finite and > 0, got {out}")
    return out


def _check_range(name: str, value: object) -> tuple[float, float]:
    rng = _as_float_tuple(name, value, 2)
    if not rng[0] < rng[1]:
        raise ValueError(f"GPConfig.{name} must be (low, high) with low < high, got {rng}")
    return (rng[0], rng[1])


@dataclass(frozen=True)
class GPConfig:
    """Configuration of :class:`DisturbanceGP`.

    Parameters
    ----------
    feature_indices : tuple of int
        Indices into the state ``[p_x, p_y, v, theta]`` used as GP inputs, default ``(2, 3)``
        (``[v, theta]``, as in the paper).
    embed_angle : bool
        Feed ``theta`` (index 3) as ``(cos theta, sin theta)`` with one shared length scale
        (periodic kernel, see the module docstring).  Without it the raw angle in rad is used.
    n_max : int
        Sliding-window size (points kept; default 50, i.e. 2.5 s of 0.05 s steps).  The window
        is short on purpose: on the environment most of the residual is the perception error,
        a slowly drifting bias that is not a function of the GP inputs.  A short window keeps the
        GP local in time, so its mean follows the current bias and its noise variance the
        current spread (see "Window and calibration" in the module docstring).
    min_points : int
        Window size from which the GP bound replaces the prior box, and at which the first
        hyperparameter fit happens (default 30: a marginal-likelihood fit on fewer points tends
        to explain the noise with short length scales and is overconfident).
        ``1 <= min_points <= n_max``.
    c : float
        Width of the bound in predictive standard deviations (default 3).
    prior_halfwidth : tuple of 4 float
        Half-widths of the conservative prior box returned until ``min_points`` points were seen,
        in state units ``(m, m, m/s, rad)`` per step.
    length_scale_init : tuple of float or None
        Initial length scale per feature (same order as ``feature_indices``, state units).
        ``None`` uses 20 m for positions, 5 m/s for the speed and 1 for the heading.
    signal_var_init, noise_var_init : tuple of 4 float or None
        Initial signal and noise variances per output.  ``None`` splits the prior box's
        variance ``(prior_halfwidth / c)^2`` equally between signal and noise.
    length_scale_bounds, signal_var_bounds, noise_var_bounds : (float, float)
        Box constraints of the hyperparameter fit.  The noise lower bound also keeps the kernel
        matrix well conditioned.
    optimize : bool
        Fit hyperparameters from the marginal likelihood (otherwise the initial values are kept).
    refit_every : int
        Number of updates between hyperparameter fits.
    refit_maxiter : int
        L-BFGS-B iterations per periodic fit (warm-started from the current hyperparameters, so
        the fit keeps converging over successive refits while each costs only a few ``O(n^3)``
        likelihood evaluations).
    initial_fit_maxiter : int
        Iterations of the first fit (at ``min_points`` points, where an evaluation is cheap).
    fit_max_points : int or None
        The likelihood of a fit is evaluated on at most this many window points, evenly strided
        in time (oldest and newest included); ``None`` uses the whole window.  An evaluation
        costs ``O(m^3)``: with 100 of 200 points a fit takes about 8x less time, which keeps
        the occasional refit step well inside a 50 ms control period (the default window of 50
        points is fitted whole).
    fit_evals_per_update : int or None
        Amortized periodic fits (default 3): a refit triggered every ``refit_every`` updates
        does at most this many likelihood evaluations (one output's, ``O(m^3)``, about
        0.05-0.1 ms at ``m = 50``) per update, output after output, on the data snapshot taken
        when it was triggered, and finishes in about 12 updates.  Each output's new
        hyperparameters take effect, with a refactorization of that output alone, in the update
        its optimization ends.  The result equals that of :meth:`DisturbanceGP.fit_hyperparameters`
        on the snapshot (see "Amortized fits" in the :class:`DisturbanceGP` notes).  ``None``
        runs the whole refit inside the triggering update (2-10 ms).
    initial_fit_evals_per_update : int or None
        The same for the first fit at ``min_points`` (default 10; ``initial_fit_maxiter``
        iterations need about 150 evaluations on 30 points, about 45 us each, so it finishes
        about 15 updates after ``min_points``; whole, that step costs 5-15 ms).  Until an output's
        fit lands it keeps the initial hyperparameters, whose box is about 0.7-1 times the prior
        box (the variance split of ``signal_var_init``/``noise_var_init``): conservative, but wider
        than the learned box for those steps.  ``None`` keeps the first fit whole, so the learned
        box is used from ``min_points`` on, at the cost of one long step per episode.
    calibration : {"none", "conformal"}
        ``"conformal"`` widens the bound to ``max(c, q)`` sigmas with ``q`` the online conformal
        quantile of recent joint normalized residual scores (see the module docstring).
    calibration_level : float
        Target joint coverage of the conformal quantile, in (0, 1).
    calibration_window : int
        Number of recent scores kept for the conformal quantile.
    calibration_scores : {"joint", "per_output"}
        ``"joint"`` (default): one score per update, ``max_j |r_j - mu_j| / sigma_j``, and one
        quantile that widens all four outputs (joint coverage at ``calibration_level``).
        ``"per_output"``: a score and a quantile per output, ``c_eff,j = max(c, q_j)`` (coverage
        at ``calibration_level`` per output; jointly at least ``1 - 4 (1 - level)`` by the
        union bound). One output's outliers then widen only that output: e.g. the heading
        residuals of a few hard-steering steps (input-dependent actuator mismatch, which
        state inputs cannot explain) no longer multiply the speed and position widths too.
    """

    feature_indices: tuple[int, ...] = (2, 3)
    embed_angle: bool = True
    n_max: int = 50
    min_points: int = 30
    c: float = 3.0
    prior_halfwidth: tuple[float, ...] = (0.5, 0.5, 0.5, 0.2)
    length_scale_init: tuple[float, ...] | None = None
    signal_var_init: tuple[float, ...] | None = None
    noise_var_init: tuple[float, ...] | None = None
    length_scale_bounds: tuple[float, float] = (1e-2, 1e3)
    signal_var_bounds: tuple[float, float] = (1e-8, 1e2)
    noise_var_bounds: tuple[float, float] = (1e-6, 1e1)
    optimize: bool = True
    refit_every: int = 100
    refit_maxiter: int = 5
    initial_fit_maxiter: int = 50
    fit_max_points: int | None = 100
    fit_evals_per_update: int | None = 3
    initial_fit_evals_per_update: int | None = 10
    calibration: Literal["none", "conformal"] = "none"
    calibration_level: float = 0.99
    calibration_window: int = 500
    calibration_scores: Literal["joint", "per_output"] = "joint"

    def __post_init__(self) -> None:
        idx = tuple(self.feature_indices)
        if not idx:
            raise ValueError("GPConfig.feature_indices must not be empty")
        for i in idx:
            if isinstance(i, bool) or not isinstance(i, int | np.integer):
                raise TypeError(f"GPConfig.feature_indices must hold ints, got {idx!r}")
            if not 0 <= int(i) < STATE_DIM:
                raise ValueError(
                    f"GPConfig.feature_indices must index the 4-D state [p_x, p_y, v, theta] "
                    f"(0..3), got {idx}"
                )
        if len(set(idx)) != len(idx):
            raise ValueError(f"GPConfig.feature_indices must be distinct, got {idx}")
        object.__setattr__(self, "feature_indices", tuple(int(i) for i in idx))
        for name in (
            "n_max",
            "min_points",
            "refit_every",
            "refit_maxiter",
            "initial_fit_maxiter",
            "calibration_window",
        ):
            val = getattr(self, name)
            if isinstance(val, bool) or not isinstance(val, int | np.integer) or val < 1:
                raise ValueError(f"GPConfig.{name} must be an int >= 1, got {val!r}")
        if self.fit_max_points is not None and (
            isinstance(self.fit_max_points, bool)
            or not isinstance(self.fit_max_points, int | np.integer)
            or self.fit_max_points < 2
        ):
            raise ValueError(
                f"GPConfig.fit_max_points must be None or an int >= 2, got {self.fit_max_points!r}"
            )
        for name in ("fit_evals_per_update", "initial_fit_evals_per_update"):
            val = getattr(self, name)
            if val is not None and (
                isinstance(val, bool) or not isinstance(val, int | np.integer) or val < 1
            ):
                raise ValueError(f"GPConfig.{name} must be None or an int >= 1, got {val!r}")
        if self.n_max < 2:
            raise ValueError(f"GPConfig.n_max must be >= 2, got {self.n_max}")
        if self.min_points > self.n_max:
            raise ValueError(
                f"GPConfig.min_points ({self.min_points}) must not exceed n_max ({self.n_max})"
            )
        if not (isinstance(self.c, int | float) and math.isfinite(self.c) and self.c > 0):
            raise ValueError(f"GPConfig.c must be a finite float > 0, got {self.c!r}")
        if self.calibration not in ("none", "conformal"):
            raise ValueError(
                f"GPConfig.calibration must be 'none' or 'conformal', got {self.calibration!r}"
            )
        if self.calibration_scores not in ("joint", "per_output"):
            raise ValueError(
                "GPConfig.calibration_scores must be 'joint' or 'per_output', "
                f"got {self.calibration_scores!r}"
            )
        if not 0.0 < float(self.calibration_level) < 1.0:
            raise ValueError(
                f"GPConfig.calibration_level must be in (0, 1), got {self.calibration_level!r}"
            )
        hw = _as_float_tuple("prior_halfwidth", self.prior_halfwidth, STATE_DIM)
        object.__setattr__(self, "prior_halfwidth", hw)
        ranges = {}
        for name in ("length_scale_bounds", "signal_var_bounds", "noise_var_bounds"):
            ranges[name] = _check_range(name, getattr(self, name))
            object.__setattr__(self, name, ranges[name])
        n_feat = len(idx)
        if self.length_scale_init is None:
            ls = tuple(_DEFAULT_LENGTH_SCALE[i] for i in self.feature_indices)
        else:
            ls = _as_float_tuple("length_scale_init", self.length_scale_init, n_feat)
        var0 = tuple(0.5 * (h / float(self.c)) ** 2 for h in hw)
        sv = var0 if self.signal_var_init is None else self.signal_var_init
        nv = var0 if self.noise_var_init is None else self.noise_var_init
        sv = _as_float_tuple("signal_var_init", sv, STATE_DIM)
        nv = _as_float_tuple("noise_var_init", nv, STATE_DIM)
        for name, vals, key in (
            ("length_scale_init", ls, "length_scale_bounds"),
            ("signal_var_init", sv, "signal_var_bounds"),
            ("noise_var_init", nv, "noise_var_bounds"),
        ):
            lo, hi = ranges[key]
            if not all(lo <= v <= hi for v in vals):
                raise ValueError(f"GPConfig.{name} {vals} must lie inside {key} {(lo, hi)}")
        object.__setattr__(self, "length_scale_init", ls)
        object.__setattr__(self, "signal_var_init", sv)
        object.__setattr__(self, "noise_var_init", nv)

    @property
    def n_features(self) -> int:
        """Number of raw features (= number of length scales per output)."""
        return len(self.feature_indices)

    @property
    def input_dim(self) -> int:
        """Number of GP input columns after the optional (cos, sin) embedding."""
        embedded = self.embed_angle and THETA_INDEX in self.feature_indices
        return self.n_features + (1 if embedded else 0)


def _readonly(a: ArrayLike, shape: tuple[int, ...], name: str) -> FloatArray:
    arr = np.array(a, dtype=np.float64)
    if arr.shape != shape:
        raise ValueError(f"{name} must have shape {shape}, got {arr.shape}")
    arr.setflags(write=False)
    return arr


@dataclass(frozen=True, eq=False)
class GPHyperparameters:
    """Hyperparameters of the four per-output GPs.

    Attributes
    ----------
    length_scales : ndarray, shape (4, n_features)
        ARD length scales per output and raw feature (state units).
    signal_var : ndarray, shape (4,)
        Signal variances (squared state units).
    noise_var : ndarray, shape (4,)
        Observation-noise variances (squared state units).
    """

    length_scales: FloatArray
    signal_var: FloatArray
    noise_var: FloatArray

    def __post_init__(self) -> None:
        ls = np.array(self.length_scales, dtype=np.float64)
        if ls.ndim != 2 or ls.shape[0] != STATE_DIM:
            raise ValueError(f"length_scales must have shape (4, n_features), got {ls.shape}")
        object.__setattr__(self, "length_scales", _readonly(ls, ls.shape, "length_scales"))
        for name in ("signal_var", "noise_var"):
            object.__setattr__(self, name, _readonly(getattr(self, name), (STATE_DIM,), name))
        for name in ("length_scales", "signal_var", "noise_var"):
            val = getattr(self, name)
            if not (np.all(np.isfinite(val)) and np.all(val > 0)):
                raise ValueError(f"{name} must be finite and > 0, got {val}")


@dataclass(frozen=True, eq=False)
class DisturbanceBound:
    """Axis-aligned disturbance box ``W = [lo, hi]`` in state units ``(m, m, m/s, rad)``.

    Attributes
    ----------
    lo, hi : ndarray, shape (4,)
        Lower and upper corners, ``lo <= hi``.
    """

    lo: FloatArray
    hi: FloatArray

    def __post_init__(self) -> None:
        lo = _readonly(self.lo, (STATE_DIM,), "lo")
        hi = _readonly(self.hi, (STATE_DIM,), "hi")
        if not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi)) and np.all(lo <= hi)):
            raise ValueError(f"DisturbanceBound needs finite lo <= hi, got lo={lo}, hi={hi}")
        object.__setattr__(self, "lo", lo)
        object.__setattr__(self, "hi", hi)

    @property
    def center(self) -> FloatArray:
        """Box center ``(lo + hi) / 2``, shape (4,)."""
        return 0.5 * (self.lo + self.hi)

    @property
    def halfwidth(self) -> FloatArray:
        """Box half-widths ``(hi - lo) / 2``, shape (4,)."""
        return 0.5 * (self.hi - self.lo)

    def contains(self, w: ArrayLike) -> bool:
        """Whether the residual ``w`` (shape (4,)) lies in the box (boundary included)."""
        wa = np.asarray(w, dtype=np.float64)
        return bool(np.all(wa >= self.lo) and np.all(wa <= self.hi))


@dataclass(frozen=True, eq=False)
class CoverageStats:
    """Online coverage of the issued bounds.

    Each update checks the residual against the bound that :meth:`DisturbanceGP.bound` returned
    (or would have returned) at the same state just before the update.

    Attributes
    ----------
    n_steps : int
        Number of updates checked.
    n_prior_steps : int
        How many of them used the prior box.
    per_output : ndarray, shape (4,)
        Fraction of steps with residual component j inside the bound (NaN before any step).
    joint : float
        Fraction of steps with the whole residual inside the box (NaN before any step).
    """

    n_steps: int
    n_prior_steps: int
    per_output: FloatArray
    joint: float


def state_residual(x_next: ArrayLike, x_pred: ArrayLike) -> FloatArray:
    """Residual ``x_next - x_pred`` of a transition with the heading difference wrapped.

    Parameters
    ----------
    x_next : array_like, shape (4,)
        Perceived next state ``[p_x, p_y, v, theta]`` (m, m, m/s, rad).
    x_pred : array_like, shape (4,)
        Nominal-model prediction of the next state.

    Returns
    -------
    ndarray, shape (4,)
        Residual with ``theta`` component wrapped to ``[-pi, pi)``.
    """
    r = np.asarray(x_next, dtype=np.float64) - np.asarray(x_pred, dtype=np.float64)
    if r.shape != (STATE_DIM,):
        raise ValueError(f"states must have shape (4,), got {r.shape}")
    r[THETA_INDEX] = (r[THETA_INDEX] + math.pi) % (2.0 * math.pi) - math.pi
    return r


# ---------------------------------------------------------------------------------------------
# Numba kernels.  U[j] holds the transposed (upper) Cholesky factor of output j's kernel matrix,
# K_j = U_j^T U_j, in C order so that a column of L = U^T is a contiguous row of U.  Only the
# upper triangle of the leading n x n block is meaningful.
# ---------------------------------------------------------------------------------------------


@nb.njit(cache=True, error_model="numpy")
def _kernel_vector(
    X: FloatArray, n: int, xq: FloatArray, inv_ls2: FloatArray, sf2: float, out: FloatArray
) -> None:  # pragma: no cover - compiled
    d = X.shape[1]
    for i in range(n):
        s = 0.0
        for c in range(d):
            diff = X[i, c] - xq[c]
            s += inv_ls2[c] * diff * diff
        out[i] = sf2 * math.exp(-0.5 * s)


# The two inner loops below are separate functions on 1-D slices: LLVM vectorizes them there
# (about 3x faster than the same loop inlined on 2-D indices, where it cannot rule out aliasing).


@nb.njit(cache=True, error_model="numpy")
def _axpy_neg(y: FloatArray, x: FloatArray, a: float) -> None:  # pragma: no cover - compiled
    for t in range(y.shape[0]):
        y[t] -= a * x[t]


@nb.njit(cache=True, error_model="numpy")
def _rotate(
    dst: FloatArray, src: FloatArray, w: FloatArray, cs: float, sn: float
) -> None:  # pragma: no cover - compiled
    for i in range(dst.shape[0]):
        u = src[i]
        xi = w[i]
        dst[i] = cs * u + sn * xi
        w[i] = cs * xi - sn * u


@nb.njit(cache=True, error_model="numpy")
def _forward_solve(U: FloatArray, n: int, w: FloatArray) -> None:  # pragma: no cover - compiled
    # Solves L w = w in place with L = U^T (column-oriented forward substitution).
    for i in range(n):
        wi = w[i] / U[i, i]
        w[i] = wi
        _axpy_neg(w[i + 1 : n], U[i, i + 1 : n], wi)


@nb.njit(cache=True, error_model="numpy")
def _solve_points(
    U: FloatArray,
    z: FloatArray,
    X: FloatArray,
    n: int,
    xq: FloatArray,
    inv_ls2: FloatArray,
    sf2: FloatArray,
    sn2: FloatArray,
    V: FloatArray,
    mu: FloatArray,
    var: FloatArray,
) -> None:  # pragma: no cover - compiled
    """Prediction at one input xq for every output j (R&W Alg. 2.1, lines 4-6).

    V[j, :n] = L_j^{-1} k_j(X, xq), mu[j] = V[j] . z[j] and the observation variance
    var[j] = k_j(xq, xq) - |V[j]|^2 + sn2[j].
    """
    for j in range(U.shape[0]):
        w = V[j]
        _kernel_vector(X, n, xq, inv_ls2[j], sf2[j], w)
        _forward_solve(U[j], n, w)
        ll = 0.0
        s = 0.0
        for i in range(n):
            ll += w[i] * w[i]
            s += w[i] * z[j, i]
        mu[j] = s
        var[j] = max(sf2[j] - ll, 0.0) + sn2[j]


@nb.njit(cache=True, error_model="numpy")
def _append_point(
    U: FloatArray,
    z: FloatArray,
    X: FloatArray,
    Y: FloatArray,
    n: int,
    xf: FloatArray,
    y: FloatArray,
    sf2: FloatArray,
    sn2: FloatArray,
    V: FloatArray,
    mu: FloatArray,
    var: FloatArray,
) -> None:  # pragma: no cover - compiled
    """Rank-one extension of every factor by the point (xf, y); O(m n) given the solves.

    V, mu, var must hold the prediction at xf from the first n points (``_solve_points``):
    the new row of L_j is [V[j, :n], sqrt(sf2 + sn2 - |V[j]|^2)].
    """
    m = U.shape[0]
    for j in range(m):
        ll = 0.0
        for i in range(n):
            ll += V[j, i] * V[j, i]
        # The Schur complement of K + sn2 I is >= sn2 in exact arithmetic.
        diag = math.sqrt(max(sf2[j] + sn2[j] - ll, sn2[j]))
        for i in range(n):
            U[j, i, n] = V[j, i]
        U[j, n, n] = diag
        z[j, n] = (y[j] - mu[j]) / diag
    for c in range(X.shape[1]):
        X[n, c] = xf[c]
    for j in range(m):
        Y[n, j] = y[j]


@nb.njit(cache=True, error_model="numpy")
def _remove_first(
    U: FloatArray, z: FloatArray, X: FloatArray, Y: FloatArray, n: int, work: FloatArray
) -> None:  # pragma: no cover - compiled
    """Drops the oldest of n points from every factor; O(m n^2).

    With K = [[k11, k21^T], [k21, K22]] and L = [[l11, 0], [l21, L22]], the factor of K22 is
    L22' with L22' L22'^T = L22 L22^T + l21 l21^T: a rank-one update, done by Givens rotations
    that zero the column l21 against the columns of L22.  The result is written shifted by one
    row and column, in place (row k of U is written from row k + 1, which is read first).  The
    same rotations applied to (z2, z1) give z' = L22'^{-1} y2.
    """
    m = U.shape[0]
    for j in range(m):
        Uj = U[j]
        for i in range(n - 1):
            work[i] = Uj[0, i + 1]
        zx = z[j, 0]
        for k in range(n - 1):
            a = Uj[k + 1, k + 1]
            b = work[k]
            r = math.hypot(a, b)
            cs = a / r
            sn = b / r
            Uj[k, k] = r
            _rotate(Uj[k, k + 1 : n - 1], Uj[k + 1, k + 2 : n], work[k + 1 : n - 1], cs, sn)
            zk = z[j, k + 1]
            z[j, k] = cs * zk + sn * zx
            zx = cs * zx - sn * zk
    for i in range(n - 1):
        for c in range(X.shape[1]):
            X[i, c] = X[i + 1, c]
        for j in range(m):
            Y[i, j] = Y[i + 1, j]


@nb.njit(cache=True, error_model="numpy")
def _predict_points(
    U: FloatArray,
    z: FloatArray,
    X: FloatArray,
    n: int,
    Xq: FloatArray,
    inv_ls2: FloatArray,
    sf2: FloatArray,
    sn2: FloatArray,
    mu: FloatArray,
    var: FloatArray,
) -> None:  # pragma: no cover - compiled
    """Predictive mean and observation variance at the rows of Xq, shapes (k, m)."""
    V = np.empty((U.shape[0], max(n, 1)))
    for q in range(Xq.shape[0]):
        _solve_points(U, z, X, n, Xq[q], inv_ls2, sf2, sn2, V, mu[q], var[q])


# ---------------------------------------------------------------------------------------------
# Marginal likelihood (dense, used only at refit time).
# ---------------------------------------------------------------------------------------------


def _sq_dist_groups(X: FloatArray, groups: tuple[tuple[int, ...], ...]) -> FloatArray:
    """Squared distances summed over the input columns of each raw feature, (F, n, n)."""
    out = np.empty((len(groups), X.shape[0], X.shape[0]))
    for f, cols in enumerate(groups):
        acc = np.zeros((X.shape[0], X.shape[0]))
        for c in cols:
            diff = X[:, c, None] - X[None, :, c]
            acc += diff * diff
        out[f] = acc
    return out


def _neg_lml_and_grad(
    log_params: FloatArray, D: FloatArray, y: FloatArray
) -> tuple[float, FloatArray]:
    """Negative log marginal likelihood and its gradient w.r.t. log-hyperparameters.

    Parameters
    ----------
    log_params : ndarray, shape (F + 2,)
        ``[log l_1, ..., log l_F, log sf2, log sn2]``.
    D : ndarray, shape (F, n, n)
        Squared input distances per raw feature (``_sq_dist_groups``).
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
_STEPPABLE_LBFGSB = _lbfgsb is not None and str(getattr(_lbfgsb.setulb, "__doc__", "")).startswith(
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


class _SteppedLBFGSB:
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
class _FitJob:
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
    run: _SteppedLBFGSB | None = None
    p0: FloatArray | None = None
    f0: float | None = None
    """Objective at the unclipped start ``p0`` (the acceptance test of the whole fit)."""


class DisturbanceGP:
    """Online sliding-window GP regression of the 4-D transition residual.

    The caller feeds ``(x, r)`` pairs, where ``x`` is the perceived state at step k and
    ``r = x_perceived[k+1] - f_nominal(x_perceived[k], u_applied[k])`` (see :func:`state_residual`
    for the heading wrap); :meth:`bound` returns the box ``W(x)`` used by the tube MPC.

    Parameters
    ----------
    config : GPConfig
        Learner configuration.

    Notes
    -----
    Per update the cost is ``O(4 n^2)`` (a rank-one extension and, once the window is full, a
    Givens rank-one update per output, see ``_remove_first``); each hyperparameter fit costs
    ``O(n^3)`` per likelihood evaluation and is followed by one refactorization.  The predictive
    equations are Rasmussen & Williams (2006), Algorithm 2.1, with the whitened targets
    ``z = L^{-1} y`` maintained alongside the factor.

    Amortized fits.  The four outputs are independent GPs and :meth:`fit_hyperparameters` runs
    one L-BFGS-B per output, each depending only on that output's data and start values.  A fit
    triggered by :meth:`update` therefore snapshots the fit points (distances and residuals,
    ``O(m^2)``) and runs the same four optimizations one after the other, a few likelihood
    evaluations per update (``GPConfig.fit_evals_per_update``, and
    ``GPConfig.initial_fit_evals_per_update`` for the first fit): L-BFGS-B is a
    reverse-communication routine, so a run stops between two evaluations and resumes at the
    next update, with the same iterates as ``scipy.optimize.minimize`` (see ``_SteppedLBFGSB``).
    When output ``j``'s run ends, the same acceptance test decides and output ``j`` alone is
    refactored on the current window.  Once the four are done the hyperparameters are exactly
    those :meth:`fit_hyperparameters` returns on the snapshot; meanwhile the window keeps sliding,
    and the outputs not yet fitted keep their previous values (so for the first fit the initial
    ones: a box of about 0.7-1 prior box for about 15 updates, the price of bounding the first-fit
    step to well under 1 ms instead of 5-15 ms once per episode).  A fit triggered while one is
    under way starts, on the then-current window, when that one ends.  The worst update then
    costs the ``O(4 n^2)`` step plus the snapshot, the evaluation budget and one single-output
    refactorization (``O(n^3)``, about 0.08 ms at ``n = 50``).
    """

    def __init__(self, config: GPConfig | None = None) -> None:
        self._config = GPConfig() if config is None else config
        cfg = self._config
        cols: list[tuple[int, ...]] = []
        col = 0
        for i in cfg.feature_indices:
            if cfg.embed_angle and i == THETA_INDEX:
                cols.append((col, col + 1))
                col += 2
            else:
                cols.append((col,))
                col += 1
        self._groups: tuple[tuple[int, ...], ...] = tuple(cols)
        self._col_group = np.array([f for f, g in enumerate(cols) for _ in g], dtype=np.intp)
        cap = cfg.n_max + 1  # append first, then drop the oldest
        self._U = np.zeros((STATE_DIM, cap, cap))
        self._z = np.zeros((STATE_DIM, cap))
        self._X = np.zeros((cap, cfg.input_dim))
        self._Y = np.zeros((cap, STATE_DIM))
        self._work = np.zeros(cap)
        # Prediction at one input: whitened kernel vectors V[j] = L_j^{-1} k_j(X, x), mean and
        # observation variance.  ``bound(x)`` leaves them for the next ``update(x, r)`` at the same
        # state (the shield's order), which then skips its own O(n^2) solve.
        self._V = np.zeros((STATE_DIM, cap))
        self._mu1 = np.zeros(STATE_DIM)
        self._var1 = np.zeros(STATE_DIM)
        self._cache_key: bytes | None = None
        self._prior = DisturbanceBound(
            -np.asarray(cfg.prior_halfwidth), np.asarray(cfg.prior_halfwidth)
        )
        self.reset()

    # ----------------------------------------------------------------------------- state ----

    def reset(self) -> None:
        """Forget all data, restore the initial hyperparameters and clear the statistics."""
        cfg = self._config
        assert cfg.length_scale_init is not None
        assert cfg.signal_var_init is not None and cfg.noise_var_init is not None
        self._n = 0
        self._n_updates = 0
        self._n_fits = 0
        self._set_hyper_arrays(
            np.tile(np.asarray(cfg.length_scale_init), (STATE_DIM, 1)),
            np.asarray(cfg.signal_var_init),
            np.asarray(cfg.noise_var_init),
        )
        self._scores = np.zeros((cfg.calibration_window, STATE_DIM))
        self._n_scores = 0
        self._c_eff = np.full(STATE_DIM, float(cfg.c))
        self._cov_steps = 0
        self._cov_prior = 0
        self._cov_inside = np.zeros(STATE_DIM, dtype=np.int64)
        self._cov_joint = 0
        self._job: _FitJob | None = None
        self._fit_requested = False

    def _set_hyper_arrays(self, ls: FloatArray, sf2: FloatArray, sn2: FloatArray) -> None:
        self._ls = np.array(ls, dtype=np.float64)
        self._sf2 = np.array(sf2, dtype=np.float64)
        self._sn2 = np.array(sn2, dtype=np.float64)
        self._inv_ls2 = np.ascontiguousarray(1.0 / self._ls[:, self._col_group] ** 2)
        self._cache_key = None

    @property
    def config(self) -> GPConfig:
        """The configuration."""
        return self._config

    @property
    def n_points(self) -> int:
        """Number of points in the window."""
        return self._n

    @property
    def n_updates(self) -> int:
        """Number of updates since construction or :meth:`reset`."""
        return self._n_updates

    @property
    def n_fits(self) -> int:
        """Number of hyperparameter fits completed (an amortized fit counts when it finishes)."""
        return self._n_fits

    @property
    def fit_in_progress(self) -> bool:
        """Whether an amortized hyperparameter fit is under way (see ``fit_evals_per_update``)."""
        return self._job is not None

    @property
    def c_effective(self) -> float:
        """Current bound width in sigmas (``c``, or ``max(c, q)`` with conformal calibration).

        With ``calibration_scores="per_output"`` the widest output's (see
        :attr:`c_effective_per_output`).
        """
        return float(np.max(self._c_eff))

    @property
    def c_effective_per_output(self) -> FloatArray:
        """Current bound width in sigmas per output, shape (4,) (all equal unless per-output)."""
        return self._c_eff.copy()

    @property
    def hyperparameters(self) -> GPHyperparameters:
        """Current hyperparameters (a copy)."""
        return GPHyperparameters(self._ls.copy(), self._sf2.copy(), self._sn2.copy())

    def set_hyperparameters(self, hyper: GPHyperparameters) -> None:
        """Replace the hyperparameters and refactor the window, ``O(n^3)``.

        An amortized fit under way is abandoned (its result would overwrite these values).

        Parameters
        ----------
        hyper : GPHyperparameters
            ``length_scales`` must have shape (4, n_features).
        """
        if hyper.length_scales.shape != (STATE_DIM, self._config.n_features):
            raise ValueError(
                f"length_scales must have shape (4, {self._config.n_features}), "
                f"got {hyper.length_scales.shape}"
            )
        self._job = None
        self._fit_requested = False
        self._set_hyper_arrays(hyper.length_scales, hyper.signal_var, hyper.noise_var)
        self._refactor()

    @property
    def window_inputs(self) -> FloatArray:
        """GP inputs of the window, oldest first, shape (n, input_dim) (a copy)."""
        return self._X[: self._n].copy()

    @property
    def window_residuals(self) -> FloatArray:
        """Residuals of the window, oldest first, shape (n, 4) (a copy)."""
        return self._Y[: self._n].copy()

    def cholesky_factor(self, output: int) -> FloatArray:
        """Lower Cholesky factor of output ``output``'s kernel matrix ``K + sn2 I``, (n, n)."""
        n = self._n
        return np.triu(self._U[output, :n, :n]).T.copy()

    @property
    def coverage(self) -> CoverageStats:
        """Online coverage of the issued bounds (see :class:`CoverageStats`)."""
        s = self._cov_steps
        if s == 0:
            return CoverageStats(0, 0, np.full(STATE_DIM, np.nan), float("nan"))
        return CoverageStats(s, self._cov_prior, self._cov_inside / s, self._cov_joint / s)

    # -------------------------------------------------------------------------- features ----

    def features(self, x: ArrayLike) -> FloatArray:
        """GP inputs of one state or a batch.

        Parameters
        ----------
        x : array_like, shape (4,) or (k, 4)
            States ``[p_x, p_y, v, theta]`` (m, m, m/s, rad).

        Returns
        -------
        ndarray, shape (input_dim,) or (k, input_dim)
        """
        xa = np.asarray(x, dtype=np.float64)
        if xa.shape[-1:] != (STATE_DIM,) or xa.ndim > 2:
            raise ValueError(f"states must have shape (4,) or (k, 4), got {xa.shape}")
        parts = []
        for i in self._config.feature_indices:
            if self._config.embed_angle and i == THETA_INDEX:
                parts.append(np.cos(xa[..., i]))
                parts.append(np.sin(xa[..., i]))
            else:
                parts.append(xa[..., i])
        return np.stack(parts, axis=-1)

    def _features1(self, x: FloatArray) -> FloatArray:
        out = np.empty(self._config.input_dim)
        c = 0
        for i in self._config.feature_indices:
            if self._config.embed_angle and i == THETA_INDEX:
                out[c] = math.cos(x[i])
                out[c + 1] = math.sin(x[i])
                c += 2
            else:
                out[c] = x[i]
                c += 1
        return out

    @staticmethod
    def _check_vector(name: str, value: ArrayLike) -> FloatArray:
        arr = np.asarray(value, dtype=np.float64)
        if arr.shape != (STATE_DIM,):
            raise ValueError(f"{name} must have shape (4,), got {arr.shape}")
        if not np.all(np.isfinite(arr)):
            bad = ", ".join(
                f"{_STATE_NAMES[i]}={arr[i]}" for i in range(STATE_DIM) if not np.isfinite(arr[i])
            )
            raise ValueError(f"{name} has non-finite values ({bad}): {arr}")
        return arr

    # ---------------------------------------------------------------------------- update ----

    def update(self, x: ArrayLike, residual: ArrayLike) -> None:
        """Add one observed transition residual; ``O(4 n^2)`` plus a bounded share of a fit.

        A hyperparameter fit is triggered when the window first holds ``min_points`` points
        and then every ``refit_every`` updates.  With ``config.fit_evals_per_update`` (default)
        it is amortized: each update does at most that many likelihood evaluations
        (``O(m^3)`` each) and at most one single-output refactorization, see the class notes.
        With ``None`` the triggering update runs :meth:`fit_hyperparameters` whole.

        Parameters
        ----------
        x : array_like, shape (4,)
            Perceived state ``[p_x, p_y, v, theta]`` at which the transition started.
        residual : array_like, shape (4,)
            ``x_perceived[k+1] - f_nominal(x_perceived[k], u_applied[k])`` (m, m, m/s, rad).

        Raises
        ------
        ValueError
            If a shape is wrong or a value is not finite (the learner is left unchanged).
        """
        xa = self._check_vector("x", x)
        ra = self._check_vector("residual", residual)
        cfg = self._config
        xf = self._features1(xa)
        n = self._n
        if self._cache_key != xf.tobytes():
            self._solve_at(xf)
        self._cache_key = None
        _append_point(
            self._U,
            self._z,
            self._X,
            self._Y,
            n,
            xf,
            ra,
            self._sf2,
            self._sn2,
            self._V,
            self._mu1,
            self._var1,
        )
        self._record(n, ra)
        n += 1
        if n > cfg.n_max:
            _remove_first(self._U, self._z, self._X, self._Y, n, self._work)
            n -= 1
        self._n = n
        self._n_updates += 1
        if cfg.optimize and n >= cfg.min_points:
            u = self._n_updates
            if u == cfg.min_points or u % cfg.refit_every == 0:
                if self._fit_budget() is None:
                    self.fit_hyperparameters()
                elif self._job is None:
                    self._start_fit()
                else:  # coalesced: starts on the then-current window when this one ends
                    self._fit_requested = True
            if self._job is None and self._fit_requested:
                self._fit_requested = False
                if self._fit_budget() is None:
                    self.fit_hyperparameters()
                else:
                    self._start_fit()
            if self._job is not None:
                self._advance_fit(self._job.budget)

    def _solve_at(self, xf: FloatArray) -> None:
        _solve_points(
            self._U,
            self._z,
            self._X,
            self._n,
            xf,
            self._inv_ls2,
            self._sf2,
            self._sn2,
            self._V,
            self._mu1,
            self._var1,
        )
        self._cache_key = xf.tobytes()

    def _record(self, n_before: int, r: FloatArray) -> None:
        """Coverage of the bound issued before this update, and the conformal score."""
        cfg = self._config
        self._cov_steps += 1
        if n_before < cfg.min_points:
            self._cov_prior += 1
            inside = np.abs(r) <= self._prior.hi
        else:
            sigma = np.sqrt(self._var1)
            err = np.abs(r - self._mu1)
            inside = err <= self._c_eff * sigma
            if cfg.calibration == "conformal":
                score = err / sigma
                row = self._scores[self._n_scores % cfg.calibration_window]
                row[:] = score if cfg.calibration_scores == "per_output" else np.max(score)
                self._n_scores += 1
                self._c_eff = self._conformal_c()
        self._cov_inside += inside
        self._cov_joint += bool(np.all(inside))

    def _conformal_c(self) -> FloatArray:
        """``max(c, q)`` per output, ``q`` the conformal quantile of the stored scores, (4,).

        ``q`` is the ``ceil((m + 1) level)``-th smallest of the ``m`` stored scores (split
        conformal); while ``m`` is too small for that rank the width stays ``c``. Joint scores
        are stored in every column, so all outputs get the same width.
        """
        cfg = self._config
        m = min(self._n_scores, cfg.calibration_window)
        k = math.ceil((m + 1) * cfg.calibration_level)
        if k > m:
            return np.full(STATE_DIM, float(cfg.c))
        q = np.partition(self._scores[:m], k - 1, axis=0)[k - 1]
        return np.maximum(float(cfg.c), q)

    # ---------------------------------------------------------------------------- predict ----

    def predict(self, x: ArrayLike) -> tuple[FloatArray, FloatArray]:
        """Predictive mean and standard deviation of the observed residual.

        Parameters
        ----------
        x : array_like, shape (4,) or (k, 4)
            States ``[p_x, p_y, v, theta]``.

        Returns
        -------
        mu : ndarray, shape (4,) or (k, 4)
            Predictive mean of the residual (R&W Alg. 2.1, line 4).
        sigma : ndarray, shape (4,) or (k, 4)
            Predictive std of an observation: ``sqrt(var_f + sn2)`` (latent variance of
            Alg. 2.1, line 6, plus the noise variance).
        """
        xa = np.asarray(x, dtype=np.float64)
        single = xa.ndim == 1
        Xq = np.ascontiguousarray(self.features(xa).reshape(-1, self._config.input_dim))
        if not np.all(np.isfinite(Xq)):
            raise ValueError(f"x has non-finite values: {xa}")
        k = Xq.shape[0]
        mu = np.empty((k, STATE_DIM))
        var = np.empty((k, STATE_DIM))
        _predict_points(
            self._U, self._z, self._X, self._n, Xq, self._inv_ls2, self._sf2, self._sn2, mu, var
        )
        sigma = np.sqrt(var)
        if single:
            return mu[0], sigma[0]
        return mu, sigma

    def bound(self, x: ArrayLike) -> DisturbanceBound:
        """Disturbance box ``W(x) = mu(x) ± c_eff sigma(x)``.

        Parameters
        ----------
        x : array_like, shape (4,)
            Perceived state ``[p_x, p_y, v, theta]``.

        Returns
        -------
        DisturbanceBound
            The GP box, or the prior box while the window holds fewer than ``min_points``.
        """
        xa = self._check_vector("x", x)
        if self._n < self._config.min_points:
            return self._prior
        self._solve_at(self._features1(xa))
        mu = self._mu1
        half = self._c_eff * np.sqrt(self._var1)
        return DisturbanceBound(mu - half, mu + half)

    # -------------------------------------------------------------------- hyperparameters ----

    def _refactor(self, outputs: tuple[int, ...] = tuple(range(STATE_DIM))) -> None:
        """Full refactorization of the outputs' factors and whitened targets, O(n^3) each."""
        n = self._n
        self._cache_key = None
        if n == 0:
            return
        X = self._X[:n]
        D = _sq_dist_groups(X, self._groups)
        for j in outputs:
            S = np.tensordot(1.0 / self._ls[j] ** 2, D, axes=1)
            K = self._sf2[j] * np.exp(-0.5 * S) + self._sn2[j] * np.eye(n)
            L = np.linalg.cholesky(K)
            self._U[j, :n, :n] = L.T
            self._z[j, :n] = scipy.linalg.solve_triangular(L, self._Y[:n, j], lower=True)

    def log_marginal_likelihood(self, hyper: GPHyperparameters | None = None) -> FloatArray:
        """Log marginal likelihood of each output's window data (R&W eq. 2.30).

        Parameters
        ----------
        hyper : GPHyperparameters, optional
            Hyperparameters to evaluate at (default: the current ones).

        Returns
        -------
        ndarray, shape (4,)
            ``log p(y_j | X, theta_j)`` per output (nats).  Their sum is the joint value.
        """
        n = self._n
        if n == 0:
            return np.zeros(STATE_DIM)
        h = self.hyperparameters if hyper is None else hyper
        D = _sq_dist_groups(self._X[:n], self._groups)
        out = np.empty(STATE_DIM)
        for j in range(STATE_DIM):
            p = np.log(np.concatenate([h.length_scales[j], [h.signal_var[j], h.noise_var[j]]]))
            out[j] = -_neg_lml_and_grad(p, D, self._Y[:n, j])[0]
        return out

    def fit_hyperparameters(self, maxiter: int | None = None) -> GPHyperparameters:
        """Maximize each output's log marginal likelihood, then refactor the window.

        Bounded L-BFGS-B on the log-hyperparameters, warm-started from the current values, on
        at most ``config.fit_max_points`` window points; a result is kept only if it does not
        lower that likelihood.  The four outputs are optimized independently (one L-BFGS-B run
        each).  This fits everything in one call, ``O(m^3)`` per likelihood evaluation: a fit
        under way in amortized mode is abandoned, and one requested is dropped.

        Parameters
        ----------
        maxiter : int, optional
            Iteration limit (default ``config.initial_fit_maxiter`` for the first fit, then
            ``config.refit_maxiter``).

        Returns
        -------
        GPHyperparameters
            The new hyperparameters.
        """
        self._job = None
        self._fit_requested = False
        if self._n < 2:
            return self.hyperparameters
        D, Y, iters = self._fit_snapshot(maxiter)
        ls, sf2, sn2 = self._ls.copy(), self._sf2.copy(), self._sn2.copy()
        for j in range(STATE_DIM):
            p0 = self._log_params(j)
            y = Y[j]
            f0 = _neg_lml_and_grad(p0, D, y)[0]
            res = scipy.optimize.minimize(
                _neg_lml_and_grad,
                p0,
                args=(D, y),
                jac=True,
                method="L-BFGS-B",
                bounds=self._fit_bounds(),
                options={"maxiter": iters},
            )
            p = self._accepted(res.x, float(res.fun), f0)
            if p is not None:
                ls[j], sf2[j], sn2[j] = p[:-2], p[-2], p[-1]
        self._set_hyper_arrays(ls, sf2, sn2)
        self._refactor()
        self._n_fits += 1
        return self.hyperparameters

    # ----------------------------------------------------------------------- fit helpers ----

    def _fit_snapshot(self, maxiter: int | None) -> tuple[FloatArray, FloatArray, int]:
        """Distances (F, m, m) and residuals (4, m) of the fit points, and the iteration limit."""
        cfg = self._config
        n = self._n
        if maxiter is None:
            iters = cfg.initial_fit_maxiter if self._n_fits == 0 else cfg.refit_maxiter
        else:
            iters = maxiter
        m = n if cfg.fit_max_points is None else min(n, cfg.fit_max_points)
        idx = np.unique(np.round(np.linspace(0.0, n - 1.0, m)).astype(np.intp))
        return _sq_dist_groups(self._X[idx], self._groups), self._Y[idx].T.copy(), iters

    def _fit_bounds(self) -> list[tuple[float, float]]:
        """Bounds of the log-hyperparameters ``[log l_1..F, log sf2, log sn2]``."""
        cfg = self._config
        lo_l, hi_l = np.log(cfg.length_scale_bounds)
        lo_s, hi_s = np.log(cfg.signal_var_bounds)
        lo_n, hi_n = np.log(cfg.noise_var_bounds)
        return [(float(lo_l), float(hi_l))] * cfg.n_features + [
            (float(lo_s), float(hi_s)),
            (float(lo_n), float(hi_n)),
        ]

    def _log_params(self, j: int) -> FloatArray:
        """Current log-hyperparameters of output j, shape (F + 2,)."""
        return np.log(np.concatenate([self._ls[j], [self._sf2[j], self._sn2[j]]]))

    @staticmethod
    def _accepted(x: FloatArray, fun: float, f0: float) -> FloatArray | None:
        """Hyperparameters ``exp(x)`` if the fit result is finite and not worse than the start."""
        if np.all(np.isfinite(x)) and np.isfinite(fun) and fun <= f0:
            return np.exp(x)
        return None

    def _fit_budget(self) -> int | None:
        """Evaluations per update of the next triggered fit (None: whole fit)."""
        cfg = self._config
        if self._n_fits == 0:
            return cfg.initial_fit_evals_per_update
        return cfg.fit_evals_per_update

    def _start_fit(self) -> None:
        """Snapshot the fit data of an amortized fit (``O(m^2)``); no evaluation yet."""
        budget = self._fit_budget()
        assert budget is not None
        D, Y, iters = self._fit_snapshot(None)
        self._job = _FitJob(D=D, Y=Y, maxiter=iters, budget=budget)

    def _advance_fit(self, budget: int) -> None:
        """Spend at most ``budget`` likelihood evaluations on the amortized fit.

        Output ``job.output`` is optimized by a :class:`_SteppedLBFGSB` on the snapshot; when
        its run ends, the acceptance test of :meth:`fit_hyperparameters` decides, and the
        output's new hyperparameters take effect with a refactorization of that output alone
        (at most one per update, so the update then ends).  After the fourth output the fit
        counts in ``n_fits``.  Without the steppable routine each update fits one output whole
        with scipy.optimize.minimize.
        """
        job = self._job
        assert job is not None
        j = job.output
        y = job.Y[j]
        if not _STEPPABLE_LBFGSB:
            p0 = self._log_params(j)
            f0 = _neg_lml_and_grad(p0, job.D, y)[0]
            res = scipy.optimize.minimize(
                _neg_lml_and_grad,
                p0,
                args=(job.D, y),
                jac=True,
                method="L-BFGS-B",
                bounds=self._fit_bounds(),
                options={"maxiter": job.maxiter},
            )
            self._finish_output(job, self._accepted(res.x, float(res.fun), f0))
            return
        D = job.D
        while budget > 0:
            if job.run is None:
                p0 = self._log_params(j)
                bounds = np.array(self._fit_bounds()).T
                job.p0 = p0
                job.f0 = None
                job.run = _SteppedLBFGSB(
                    lambda p: _neg_lml_and_grad(p, D, y), p0, bounds[0], bounds[1], job.maxiter
                )
                if not np.array_equal(job.run.x, p0):  # start clipped to the bounds
                    job.f0 = _neg_lml_and_grad(p0, D, y)[0]
                    budget -= 1
                    continue
            run = job.run
            run.evaluate()
            budget -= 1
            if job.f0 is None:  # the first evaluation is at the unclipped start
                job.f0 = run.f
            if run.done:
                self._finish_output(job, self._accepted(run.x, run.f, job.f0))
                return

    def _finish_output(self, job: _FitJob, p: FloatArray | None) -> None:
        """Apply output ``job.output``'s fit result, refactor it, move to the next output."""
        j = job.output
        if p is not None:
            ls, sf2, sn2 = self._ls.copy(), self._sf2.copy(), self._sn2.copy()
            ls[j], sf2[j], sn2[j] = p[:-2], p[-2], p[-1]
            self._set_hyper_arrays(ls, sf2, sn2)
            self._refactor((j,))
        job.output += 1
        job.run = None
        if job.output == STATE_DIM:
            self._job = None
            self._n_fits += 1
