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
The GP inputs are selected state components, the heading embedded as
``(cos theta, sin theta)`` by default, and optionally components of the applied input; see
:mod:`~safe_tube_env.learning.features`.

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
than the ``c``-sigma box.  Until that quantile is defined (fewer scores than its rank needs),
``GPConfig.calibration_prior`` can set the width per output (a closed-loop calibration
quantile; applied once the output's first fit has landed), and ``GPConfig.calibration_step``
adds the coverage-controlled width of online quantile tracking on top: after each scored
residual ``w <- max(floor, w + step (miss - (1 - level)))``, so a miss widens the next boxes at
once (the residuals are time-correlated, so misses come in runs).

With ``GPConfig.input_features`` the GP inputs also hold components of the applied input
``[a, delta]``: the actuator mismatch makes the residual's mean a function of the input.
``update(x, r, u)`` then takes the applied input and ``bound(x, u)`` the inputs the step may
apply, ``(k, 2)``, and returns the hull of their boxes (one box for the tube's horizon).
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

Modules: the configuration and result types are in :mod:`~safe_tube_env.learning.config`, the
GP input features and the argument checks in :mod:`~safe_tube_env.learning.features`, the
Cholesky window kernels in :mod:`~safe_tube_env.learning.cholesky`, the likelihood and the
stepped L-BFGS-B in :mod:`~safe_tube_env.learning.likelihood`, the conformal calibration in
:mod:`~safe_tube_env.learning.calibration`; this module holds the learner
:class:`DisturbanceGP`.
"""

from __future__ import annotations

import numpy as np
import scipy.linalg
import scipy.linalg.lapack
import scipy.optimize
from numpy.typing import ArrayLike, NDArray

from safe_tube_env.learning.calibration import conformal_width, store_score, track_width
from safe_tube_env.learning.cholesky import append_point, predict_points, remove_first, solve_points
from safe_tube_env.learning.config import (
    STATE_DIM,
    CoverageStats,
    DisturbanceBound,
    GPConfig,
    GPHyperparameters,
)
from safe_tube_env.learning.features import (
    check_input,
    check_state,
    feature_columns,
    gp_features,
    gp_features_one,
)
from safe_tube_env.learning.likelihood import (
    STEPPABLE_LBFGSB,
    FitJob,
    SteppedLBFGSB,
    neg_lml_and_grad,
    sq_dist_groups,
)

FloatArray = NDArray[np.float64]

__all__ = ["DisturbanceGP"]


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
    Givens rank-one update per output, see ``remove_first``); each hyperparameter fit costs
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
    next update, with the same iterates as ``scipy.optimize.minimize`` (see ``SteppedLBFGSB``).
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
        self._groups: tuple[tuple[int, ...], ...] = feature_columns(cfg)
        self._col_group = np.array(
            [f for f, g in enumerate(self._groups) for _ in g], dtype=np.intp
        )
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
        self._calib_prior = (
            None if cfg.calibration_prior is None else np.asarray(cfg.calibration_prior)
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
        self._fitted = np.zeros(STATE_DIM, dtype=bool)
        self._track = np.zeros(STATE_DIM)
        self._c_eff = self._conformal_c()
        self._cov_steps = 0
        self._cov_prior = 0
        self._cov_inside = np.zeros(STATE_DIM, dtype=np.int64)
        self._cov_joint = 0
        self._job: FitJob | None = None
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
    def outputs_fitted(self) -> FloatArray:
        """Per output, whether its hyperparameters were fitted (or set) since the last reset,
        shape (4,), bool (a copy). ``GPConfig.calibration_prior`` applies to those only."""
        return self._fitted.copy()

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
        self._fitted[:] = True
        self._c_eff = self._conformal_c()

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

    def features(self, x: ArrayLike, u: ArrayLike | None = None) -> FloatArray:
        """GP inputs of one state or a batch.

        Parameters
        ----------
        x : array_like, shape (4,) or (k, 4)
            States ``[p_x, p_y, v, theta]`` (m, m, m/s, rad).
        u : array_like, shape (2,) or (k, 2), optional
            Inputs ``[a, delta]`` (m/s², rad), required when ``config.input_features`` is set.

        Returns
        -------
        ndarray, shape (input_dim,) or (k, input_dim)
        """
        return gp_features(self._config, x, u)

    # ---------------------------------------------------------------------------- update ----

    def update(self, x: ArrayLike, residual: ArrayLike, u: ArrayLike | None = None) -> None:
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
        u : array_like, shape (2,), optional
            The input ``u_applied[k]`` ``[a, delta]``; required (and only used) when
            ``config.input_features`` is set.

        Raises
        ------
        ValueError
            If a shape is wrong or a value is not finite (the learner is left unchanged).
        """
        xa = check_state("x", x)
        ra = check_state("residual", residual)
        ua = check_input(self._config, u)
        cfg = self._config
        xf = gp_features_one(self._config, xa, ua)
        n = self._n
        if self._cache_key != xf.tobytes():
            self._solve_at(xf)
        self._cache_key = None
        append_point(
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
            remove_first(self._U, self._z, self._X, self._Y, n, self._work)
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
        solve_points(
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
                per_output = cfg.calibration_scores == "per_output"
                self._n_scores = store_score(self._scores, self._n_scores, err / sigma, per_output)
                if cfg.calibration_step is not None:
                    miss = ~inside if per_output else np.full(STATE_DIM, not np.all(inside))
                    self._track = track_width(
                        self._c_eff, miss, cfg.calibration_step, cfg.calibration_level
                    )
                self._c_eff = self._conformal_c()
        self._cov_inside += inside
        self._cov_joint += bool(np.all(inside))

    def _conformal_c(self) -> FloatArray:
        """``max(c, q)`` per output, ``q`` the conformal quantile of the stored scores, (4,);
        with ``calibration_step``, at least the tracked width."""
        cfg = self._config
        prior = None
        if cfg.calibration == "conformal" and self._calib_prior is not None:
            # The prior width calibrates a fitted GP; the initial hyperparameters' box (about
            # the prior box at c sigmas) is kept until an output's first fit lands.
            prior = np.where(self._fitted, self._calib_prior, float(cfg.c))
        floor = conformal_width(self._scores, self._n_scores, cfg.calibration_level, cfg.c, prior)
        return np.maximum(floor, self._track)

    # ---------------------------------------------------------------------------- predict ----

    def predict(self, x: ArrayLike, u: ArrayLike | None = None) -> tuple[FloatArray, FloatArray]:
        """Predictive mean and standard deviation of the observed residual.

        Parameters
        ----------
        x : array_like, shape (4,) or (k, 4)
            States ``[p_x, p_y, v, theta]``.
        u : array_like, shape (2,) or (k, 2), optional
            Inputs ``[a, delta]``; required when ``config.input_features`` is set.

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
        Xq = np.ascontiguousarray(self.features(xa, u).reshape(-1, self._config.input_dim))
        if not np.all(np.isfinite(Xq)):
            raise ValueError(f"x has non-finite values: {xa}")
        k = Xq.shape[0]
        mu = np.empty((k, STATE_DIM))
        var = np.empty((k, STATE_DIM))
        predict_points(
            self._U, self._z, self._X, self._n, Xq, self._inv_ls2, self._sf2, self._sn2, mu, var
        )
        sigma = np.sqrt(var)
        if single:
            return mu[0], sigma[0]
        return mu, sigma

    def bound(self, x: ArrayLike, u: ArrayLike | None = None) -> DisturbanceBound:
        """Disturbance box ``W(x) = mu(x) ± c_eff sigma(x)``.

        Parameters
        ----------
        x : array_like, shape (4,)
            Perceived state ``[p_x, p_y, v, theta]``.
        u : array_like, shape (2,) or (k, 2), optional
            With ``config.input_features``: the input, or the inputs, that the step may apply
            (required).  The box is then the hull of ``W(x, u_i)`` over them, so it contains the
            box of each.

        Returns
        -------
        DisturbanceBound
            The GP box, or the prior box while the window holds fewer than ``min_points``.
        """
        xa = check_state("x", x)
        ua = check_input(self._config, u, batch=True)
        if self._n < self._config.min_points:
            return self._prior
        if ua is None or ua.ndim == 1:
            self._solve_at(gp_features_one(self._config, xa, ua))
            mu = self._mu1
            half = self._c_eff * np.sqrt(self._var1)
            return DisturbanceBound(mu - half, mu + half)
        mu_k, sigma_k = self.predict(np.broadcast_to(xa, (ua.shape[0], STATE_DIM)), ua)
        half_k = self._c_eff * sigma_k
        return DisturbanceBound(np.min(mu_k - half_k, axis=0), np.max(mu_k + half_k, axis=0))

    # -------------------------------------------------------------------- hyperparameters ----

    def _refactor(self, outputs: tuple[int, ...] = tuple(range(STATE_DIM))) -> None:
        """Full refactorization of the outputs' factors and whitened targets, O(n^3) each."""
        n = self._n
        self._cache_key = None
        if n == 0:
            return
        X = self._X[:n]
        D = sq_dist_groups(X, self._groups)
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
        D = sq_dist_groups(self._X[:n], self._groups)
        out = np.empty(STATE_DIM)
        for j in range(STATE_DIM):
            p = np.log(np.concatenate([h.length_scales[j], [h.signal_var[j], h.noise_var[j]]]))
            out[j] = -neg_lml_and_grad(p, D, self._Y[:n, j])[0]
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
            f0 = neg_lml_and_grad(p0, D, y)[0]
            res = scipy.optimize.minimize(
                neg_lml_and_grad,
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
        self._fitted[:] = True
        self._c_eff = self._conformal_c()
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
        return sq_dist_groups(self._X[idx], self._groups), self._Y[idx].T.copy(), iters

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
        self._job = FitJob(D=D, Y=Y, maxiter=iters, budget=budget)

    def _advance_fit(self, budget: int) -> None:
        """Spend at most ``budget`` likelihood evaluations on the amortized fit.

        Output ``job.output`` is optimized by a :class:`SteppedLBFGSB` on the snapshot; when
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
        if not STEPPABLE_LBFGSB:
            p0 = self._log_params(j)
            f0 = neg_lml_and_grad(p0, job.D, y)[0]
            res = scipy.optimize.minimize(
                neg_lml_and_grad,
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
                job.run = SteppedLBFGSB(
                    lambda p: neg_lml_and_grad(p, D, y), p0, bounds[0], bounds[1], job.maxiter
                )
                if not np.array_equal(job.run.x, p0):  # start clipped to the bounds
                    job.f0 = neg_lml_and_grad(p0, D, y)[0]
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

    def _finish_output(self, job: FitJob, p: FloatArray | None) -> None:
        """Apply output ``job.output``'s fit result, refactor it, move to the next output."""
        j = job.output
        if p is not None:
            ls, sf2, sn2 = self._ls.copy(), self._sf2.copy(), self._sn2.copy()
            ls[j], sf2[j], sn2[j] = p[:-2], p[-2], p[-1]
            self._set_hyper_arrays(ls, sf2, sn2)
            self._refactor((j,))
        self._fitted[j] = True
        self._c_eff = self._conformal_c()
        job.output += 1
        job.run = None
        if job.output == STATE_DIM:
            self._job = None
            self._n_fits += 1
