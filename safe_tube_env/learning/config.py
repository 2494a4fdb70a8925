"""Configuration and result types of the disturbance GP: :class:`GPConfig`,
:class:`GPHyperparameters`, the bound :class:`DisturbanceBound`, the coverage statistics
:class:`CoverageStats`, and :func:`state_residual` (the learner's target).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

FloatArray = NDArray[np.float64]

__all__ = [
    "INPUT_DIM",
    "INPUT_NAMES",
    "STATE_DIM",
    "STATE_NAMES",
    "THETA_INDEX",
    "CoverageStats",
    "DisturbanceBound",
    "GPConfig",
    "GPHyperparameters",
    "state_residual",
]


STATE_DIM = 4
"""Dimension of the ego state ``[p_x, p_y, v, theta]`` and of the residual."""
THETA_INDEX = 3
"""Index of the heading in the state."""
STATE_NAMES = ("p_x", "p_y", "v", "theta")
INPUT_DIM = 2
"""Dimension of the ego input ``[a, delta]``."""
INPUT_NAMES = ("a", "delta")
# Default initial length scale per state component (m, m, m/s, rad or unit-circle units).
_DEFAULT_LENGTH_SCALE = (20.0, 20.0, 5.0, 1.0)
# Default initial length scale per input component (m/s², rad).
_DEFAULT_INPUT_LENGTH_SCALE = (3.0, 0.2)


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
    input_features : tuple of int
        Indices into the applied input ``[a, delta]`` appended to the GP inputs (default ``()``:
        the GP sees the state only, as in the paper).  With ``(0, 1)`` the GP is conditioned on
        the input as well: the actuator mismatch (a gain on the acceleration and the steering)
        makes the residual's mean a function of the input, which a state-only GP averages over
        and pays for with its width.  :meth:`DisturbanceGP.update` then needs the input applied
        in the transition and :meth:`DisturbanceGP.bound` the inputs the step may apply (the box
        is the hull over them).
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
        Initial length scale per feature (``feature_indices`` then ``input_features``, state and
        input units).  ``None`` uses 20 m for positions, 5 m/s for the speed, 1 for the heading,
        3 m/s² for the acceleration and 0.2 rad for the steering.  With ``input_features``, a
        tuple with the state features' entries only is completed with the inputs' defaults
        (so that ``dataclasses.replace(config, input_features=(0, 1))`` works).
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
    calibration_prior : tuple of 4 float or None
        With ``calibration="conformal"``: the width in sigmas per output while the online
        quantile is not yet defined (fewer stored scores than its rank ``ceil((m + 1) level)``
        needs, e.g. ``m < 399`` at level 0.9975), ``max(c, prior_j)``; typically the conformal
        quantile of closed-loop calibration scores (``benchmarks/w_calibration.py``).  ``None``
        (default) keeps ``c`` until then.  It applies to an output once its hyperparameters
        were first fitted (before, the initial ones give about the prior box at ``c``).
    calibration_step : float or None
        With ``calibration="conformal"``: the coverage-controlled width (online quantile
        tracking, :func:`~safe_tube_env.learning.calibration.track_width`).  After each scored
        residual the width becomes ``max(floor, w + step (miss - (1 - level)))``, ``w`` the
        width that residual met and ``floor`` the conformal width above; a miss widens the box
        at once by about ``step`` sigmas, and each covered step narrows it by
        ``step (1 - level)`` back toward the floor.  ``None`` (default): off.
    """

    feature_indices: tuple[int, ...] = (2, 3)
    input_features: tuple[int, ...] = ()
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
    calibration_prior: tuple[float, ...] | None = None
    calibration_step: float | None = None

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
        uidx = tuple(self.input_features)
        for i in uidx:
            if isinstance(i, bool) or not isinstance(i, int | np.integer):
                raise TypeError(f"GPConfig.input_features must hold ints, got {uidx!r}")
            if not 0 <= int(i) < INPUT_DIM:
                raise ValueError(
                    f"GPConfig.input_features must index the input [a, delta] (0..1), got {uidx}"
                )
        if len(set(uidx)) != len(uidx):
            raise ValueError(f"GPConfig.input_features must be distinct, got {uidx}")
        object.__setattr__(self, "input_features", tuple(int(i) for i in uidx))
        if self.calibration_step is not None and not (
            isinstance(self.calibration_step, int | float)
            and not isinstance(self.calibration_step, bool)
            and math.isfinite(self.calibration_step)
            and self.calibration_step > 0.0
        ):
            raise ValueError(
                f"GPConfig.calibration_step must be None or a finite float > 0, "
                f"got {self.calibration_step!r}"
            )
        if self.calibration_prior is not None:
            prior = _as_float_tuple("calibration_prior", self.calibration_prior, STATE_DIM)
            object.__setattr__(self, "calibration_prior", prior)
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
        n_feat = len(idx) + len(uidx)
        if self.length_scale_init is None:
            ls = tuple(_DEFAULT_LENGTH_SCALE[i] for i in self.feature_indices) + tuple(
                _DEFAULT_INPUT_LENGTH_SCALE[i] for i in self.input_features
            )
        else:
            ls = _as_float_tuple("length_scale_init", self.length_scale_init)
            if uidx and len(ls) == len(idx):  # state entries only: the inputs' defaults added
                ls = ls + tuple(_DEFAULT_INPUT_LENGTH_SCALE[i] for i in uidx)
            ls = _as_float_tuple("length_scale_init", ls, n_feat)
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
        """Number of raw features, state and input (= number of length scales per output)."""
        return len(self.feature_indices) + len(self.input_features)

    @property
    def input_dim(self) -> int:
        """Number of GP input columns after the optional (cos, sin) embedding."""
        embedded = self.embed_angle and THETA_INDEX in self.feature_indices
        return self.n_features + (1 if embedded else 0)

    @property
    def conditions_on_input(self) -> bool:
        """Whether the GP inputs include components of the applied input."""
        return bool(self.input_features)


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
