"""Tests of the online GP disturbance learner (safe_tube_env.learning.gp)."""

from __future__ import annotations

import math
from typing import TypedDict

import numpy as np
import pytest
import scipy.optimize
from hypothesis import given, settings
from hypothesis import strategies as st
from sklearn.gaussian_process import GaussianProcessRegressor
from sklearn.gaussian_process.kernels import RBF, ConstantKernel, WhiteKernel

import safe_tube_env.learning.gp as gp_module
from safe_tube_env.learning import (
    DisturbanceBound,
    DisturbanceGP,
    GPConfig,
    GPHyperparameters,
    state_residual,
)
from safe_tube_env.learning.likelihood import SteppedLBFGSB, neg_lml_and_grad, sq_dist_groups

HYPER = GPHyperparameters(
    length_scales=np.array([[4.0, 0.8], [6.0, 1.5], [3.0, 0.5], [8.0, 1.0]]),
    signal_var=np.array([0.04, 0.02, 0.01, 0.003]),
    noise_var=np.array([0.01, 0.015, 0.005, 0.001]),
)


def _states(rng: np.random.Generator, k: int) -> np.ndarray:
    """Random states with v in [0, 20] m/s and theta over more than one turn."""
    x = np.zeros((k, 4))
    x[:, 0:2] = rng.uniform(-50.0, 50.0, (k, 2))
    x[:, 2] = rng.uniform(0.0, 20.0, k)
    x[:, 3] = rng.uniform(-4.0, 4.0, k)
    return x


def _g(x: np.ndarray) -> np.ndarray:
    """Smooth mean residual g(v, theta), shape (k, 4)."""
    v, th = x[..., 2], x[..., 3]
    return np.stack(
        [0.15 * np.sin(th), 0.1 * np.cos(th) + 0.005 * v, 0.01 * v - 0.05, 0.02 * np.sin(2 * th)],
        axis=-1,
    )


def _sklearn_gpr(gp: DisturbanceGP, j: int) -> GaussianProcessRegressor:
    """sklearn GPR at gp's hyperparameters of output j, fitted on gp's window."""
    h = gp.hyperparameters
    ls = h.length_scales[j][gp._col_group]
    kernel = ConstantKernel(h.signal_var[j], "fixed") * RBF(ls, "fixed") + WhiteKernel(
        h.noise_var[j], "fixed"
    )
    gpr = GaussianProcessRegressor(kernel, alpha=0.0, optimizer=None)
    return gpr.fit(gp.window_inputs, gp.window_residuals[:, j])


def _fresh_factor(gp: DisturbanceGP, j: int) -> tuple[np.ndarray, np.ndarray]:
    h = gp.hyperparameters
    X = gp.window_inputs
    d = (X[:, None, :] - X[None, :, :]) / h.length_scales[j][gp._col_group]
    K = h.signal_var[j] * np.exp(-0.5 * np.sum(d * d, axis=-1)) + h.noise_var[j] * np.eye(len(X))
    L = np.linalg.cholesky(K)
    return L, np.linalg.solve(L, gp.window_residuals[:, j])


# ------------------------------------------------------------------------------ config / API ----


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"feature_indices": ()}, "must not be empty"),
        ({"feature_indices": (2, 4)}, "0..3"),
        ({"feature_indices": (2, 2)}, "distinct"),
        ({"n_max": 1}, "n_max"),
        ({"min_points": 0}, "min_points"),
        ({"min_points": 300}, "must not exceed n_max"),
        ({"c": 0.0}, "GPConfig.c"),
        ({"c": math.inf}, "GPConfig.c"),
        ({"prior_halfwidth": (0.5, 0.5, 0.5)}, "4 entries"),
        ({"prior_halfwidth": (0.5, 0.5, -0.5, 0.2)}, "> 0"),
        ({"length_scale_init": (1.0,)}, "2 entries"),
        ({"noise_var_init": (1e-9,) * 4}, "inside noise_var_bounds"),
        ({"signal_var_bounds": (1.0, 0.1)}, "low < high"),
        ({"calibration": "quantile"}, "calibration"),
        ({"calibration_level": 1.0}, "calibration_level"),
        ({"calibration_scores": "max"}, "calibration_scores"),
        ({"refit_every": 0}, "refit_every"),
        ({"fit_max_points": 1}, "fit_max_points"),
        ({"fit_evals_per_update": 0}, "fit_evals_per_update"),
        ({"initial_fit_evals_per_update": True}, "initial_fit_evals_per_update"),
        ({"fit_evals_per_update": 2.5}, "fit_evals_per_update"),
    ],
)
def test_config_validation(kwargs: dict, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        GPConfig(**kwargs)


def test_config_defaults_and_derived() -> None:
    cfg = GPConfig()
    assert cfg.feature_indices == (2, 3) and cfg.input_dim == 3 and cfg.n_features == 2
    assert cfg.length_scale_init == (5.0, 1.0)
    assert GPConfig(embed_angle=False).input_dim == 2
    assert cfg.signal_var_init is not None and cfg.noise_var_init is not None
    total = np.add(cfg.signal_var_init, cfg.noise_var_init)
    np.testing.assert_allclose(total, (np.array(cfg.prior_halfwidth) / 3) ** 2)


def test_nonfinite_inputs_raise_and_leave_state_unchanged() -> None:
    gp = DisturbanceGP()
    gp.update(np.array([0.0, 0.0, 5.0, 0.1]), np.zeros(4))
    with pytest.raises(ValueError, match=r"theta=nan"):
        gp.update(np.array([0.0, 0.0, 5.0, np.nan]), np.zeros(4))
    with pytest.raises(ValueError, match=r"residual has non-finite values \(p_x=inf"):
        gp.update(np.zeros(4), np.array([np.inf, 0.0, 0.0, 0.0]))
    with pytest.raises(ValueError, match="shape"):
        gp.update(np.zeros(3), np.zeros(4))
    with pytest.raises(ValueError, match="non-finite"):
        gp.bound(np.array([0.0, 0.0, np.nan, 0.0]))
    assert gp.n_points == 1 and gp.n_updates == 1


def test_prior_box_until_min_points() -> None:
    cfg = GPConfig(min_points=10, optimize=False, prior_halfwidth=(0.4, 0.3, 0.2, 0.1))
    gp = DisturbanceGP(cfg)
    rng = np.random.default_rng(1)
    x = _states(rng, 12)
    for k in range(10):
        b = gp.bound(x[k])
        np.testing.assert_array_equal(b.lo, -np.array(cfg.prior_halfwidth))
        np.testing.assert_array_equal(b.hi, np.array(cfg.prior_halfwidth))
        gp.update(x[k], 0.01 * rng.normal(size=4))
    b = gp.bound(x[11])
    mu, sigma = gp.predict(x[11])
    np.testing.assert_allclose(b.center, mu, atol=1e-15)
    np.testing.assert_allclose(b.halfwidth, 3.0 * sigma, rtol=1e-12)
    assert not np.allclose(b.halfwidth, cfg.prior_halfwidth)
    assert gp.coverage.n_prior_steps == 10


def test_disturbance_bound_and_state_residual() -> None:
    b = DisturbanceBound(np.array([-1.0, -2.0, 0.0, -0.1]), np.array([1.0, 0.0, 0.5, 0.3]))
    np.testing.assert_allclose(b.center, [0.0, -1.0, 0.25, 0.1])
    np.testing.assert_allclose(b.halfwidth, [1.0, 1.0, 0.25, 0.2])
    assert b.contains([0.0, -1.0, 0.5, 0.3]) and not b.contains([0.0, 0.1, 0.0, 0.0])
    with pytest.raises(ValueError, match="lo <= hi"):
        DisturbanceBound(np.ones(4), np.zeros(4))
    with pytest.raises(ValueError):
        b.lo[0] = 3.0  # read-only
    r = state_residual([1.0, 2.0, 3.0, math.pi - 0.05], [0.5, 2.5, 3.0, -math.pi + 0.05])
    np.testing.assert_allclose(r, [0.5, -0.5, 0.0, -0.1], atol=1e-12)


# -------------------------------------------------------------------- incremental factor ----


@settings(max_examples=25, deadline=None)
@given(
    seed=st.integers(0, 2**31 - 1),
    n_max=st.integers(2, 12),
    n_updates=st.integers(1, 40),
    embed=st.booleans(),
)
def test_incremental_factor_matches_fresh_cholesky(
    seed: int, n_max: int, n_updates: int, embed: bool
) -> None:
    rng = np.random.default_rng(seed)
    cfg = GPConfig(n_max=n_max, min_points=1, optimize=False, embed_angle=embed)
    gp = DisturbanceGP(cfg)
    gp.set_hyperparameters(HYPER)
    x = _states(rng, n_updates)
    r = _g(x) + 0.1 * rng.normal(size=(n_updates, 4))
    for k in range(n_updates):
        if rng.random() < 0.5:  # bound() before update() takes the cached-solve path
            gp.bound(x[k])
        gp.update(x[k], r[k])
    assert gp.n_points == min(n_updates, n_max)
    np.testing.assert_array_equal(gp.window_residuals, r[-gp.n_points :])
    for j in range(4):
        L, z = _fresh_factor(gp, j)
        np.testing.assert_allclose(gp.cholesky_factor(j), L, rtol=0, atol=1e-8)
        np.testing.assert_allclose(gp._z[j, : gp.n_points], z, rtol=0, atol=1e-8)


def test_long_stream_factor_stays_accurate() -> None:
    """500 slides of a 60-point window: no drift beyond 1e-8 without any refactorization."""
    rng = np.random.default_rng(7)
    gp = DisturbanceGP(GPConfig(n_max=60, optimize=False))
    gp.set_hyperparameters(HYPER)
    x = _states(rng, 560)
    r = _g(x) + 0.1 * rng.normal(size=(560, 4))
    for k in range(560):
        gp.update(x[k], r[k])
    for j in range(4):
        L, z = _fresh_factor(gp, j)
        np.testing.assert_allclose(gp.cholesky_factor(j), L, rtol=0, atol=1e-8)
        np.testing.assert_allclose(gp._z[j, :60], z, rtol=0, atol=1e-8)


def test_bound_before_update_gives_identical_state() -> None:
    rng = np.random.default_rng(3)
    a = DisturbanceGP(GPConfig(n_max=30, min_points=5, refit_every=40, fit_max_points=None))
    b = DisturbanceGP(GPConfig(n_max=30, min_points=5, refit_every=40, fit_max_points=None))
    x = _states(rng, 90)
    r = _g(x) + 0.05 * rng.normal(size=(90, 4))
    for k in range(90):
        a.bound(x[k])
        a.update(x[k], r[k])
        b.update(x[k], r[k])
    assert a.n_fits == b.n_fits == 3  # at 5 (min_points), 40 and 80 updates
    np.testing.assert_allclose(a.hyperparameters.length_scales, b.hyperparameters.length_scales)
    for j in range(4):
        np.testing.assert_allclose(a.cholesky_factor(j), b.cholesky_factor(j), atol=1e-13)
    np.testing.assert_array_equal(a.coverage.per_output, b.coverage.per_output)


# --------------------------------------------------------------------------- vs sklearn ----


def test_predictions_match_sklearn_after_sliding() -> None:
    rng = np.random.default_rng(0)
    gp = DisturbanceGP(GPConfig(n_max=40, min_points=5, optimize=False))
    gp.set_hyperparameters(HYPER)
    x = _states(rng, 150)  # the window slides 110 times
    r = _g(x) + 0.1 * rng.normal(size=(150, 4))
    for k in range(150):
        gp.update(x[k], r[k])
    xq = _states(rng, 25)
    mu, sigma = gp.predict(xq)
    assert mu.shape == sigma.shape == (25, 4)
    for j in range(4):
        m_sk, s_sk = _sklearn_gpr(gp, j).predict(gp.features(xq), return_std=True)
        np.testing.assert_allclose(mu[:, j], m_sk, rtol=1e-6, atol=1e-12)
        np.testing.assert_allclose(sigma[:, j], s_sk, rtol=1e-6)
    # single-point API, bound = mu ± 3 sigma
    mu1, s1 = gp.predict(xq[3])
    np.testing.assert_allclose(mu1, mu[3], rtol=1e-12)
    np.testing.assert_allclose(s1, sigma[3], rtol=1e-12)
    b = gp.bound(xq[3])
    np.testing.assert_allclose(b.lo, mu[3] - 3 * sigma[3], rtol=1e-12)
    np.testing.assert_allclose(b.hi, mu[3] + 3 * sigma[3], rtol=1e-12)
    # heading embedding: theta and theta + 2 pi are the same input
    shifted = xq.copy()
    shifted[:, 3] += 2 * math.pi
    np.testing.assert_allclose(gp.predict(shifted)[0], mu, rtol=1e-9, atol=1e-12)


def test_fit_increases_lml_and_matches_sklearn() -> None:
    rng = np.random.default_rng(5)
    gp = DisturbanceGP(GPConfig(n_max=120, optimize=False, fit_max_points=None))
    x = _states(rng, 200)
    r = _g(x) + rng.uniform(-0.1, 0.1, (200, 4))
    for k in range(200):
        gp.update(x[k], r[k])
    lml0 = gp.log_marginal_likelihood()
    for j in range(4):
        assert lml0[j] == pytest.approx(_sklearn_gpr(gp, j).log_marginal_likelihood_value_, 1e-9)
    gp.fit_hyperparameters(maxiter=60)
    lml1 = gp.log_marginal_likelihood()
    assert np.all(lml1 > lml0 + 1.0)
    for j in range(4):
        assert lml1[j] == pytest.approx(_sklearn_gpr(gp, j).log_marginal_likelihood_value_, 1e-9)
        L, _ = _fresh_factor(gp, j)  # refactored at the new hyperparameters
        np.testing.assert_allclose(gp.cholesky_factor(j), L, atol=1e-8)
    # the fitted noise std is close to that of U(-0.1, 0.1)
    np.testing.assert_allclose(np.sqrt(gp.hyperparameters.noise_var), 0.1 / math.sqrt(3), rtol=0.3)


def test_lml_gradient_matches_finite_differences() -> None:
    rng = np.random.default_rng(2)
    X = DisturbanceGP().features(_states(rng, 30))
    D = sq_dist_groups(X, ((0,), (1, 2)))
    y = _g(_states(rng, 30))[:, 0] + 0.05 * rng.normal(size=30)
    p = np.log([3.0, 0.7, 0.02, 0.004])
    _, grad = neg_lml_and_grad(p, D, y)
    eps = 1e-6
    num = [
        (neg_lml_and_grad(p + eps * e, D, y)[0] - neg_lml_and_grad(p - eps * e, D, y)[0])
        / (2 * eps)
        for e in np.eye(4)
    ]
    np.testing.assert_allclose(grad, num, rtol=1e-5, atol=1e-6)


# ------------------------------------------------------------------------ amortized fits ----


class _FitSizes(TypedDict):
    n_max: int
    min_points: int
    refit_every: int
    fit_max_points: int | None


class _FitBudget(TypedDict):
    fit_evals_per_update: int | None
    initial_fit_evals_per_update: int | None


WHOLE: _FitBudget = {"fit_evals_per_update": None, "initial_fit_evals_per_update": None}


def _same_hyper(a: GPHyperparameters, b: GPHyperparameters) -> bool:
    return (
        np.array_equal(a.length_scales, b.length_scales)
        and np.array_equal(a.signal_var, b.signal_var)
        and np.array_equal(a.noise_var, b.noise_var)
    )


@pytest.mark.parametrize("maxiter", [1, 5, 50, 15000])
@pytest.mark.parametrize("start", ["inside", "outside"])
def test_stepped_lbfgsb_equals_scipy_minimize(maxiter: int, start: str) -> None:
    """Same iterates as scipy.optimize.minimize(method="L-BFGS-B"), bit for bit."""
    rng = np.random.default_rng(8)
    X = DisturbanceGP().features(_states(rng, 40))
    D = sq_dist_groups(X, ((0,), (1, 2)))
    y = _g(_states(rng, 40))[:, 1] + 0.05 * rng.normal(size=40)
    lo = np.log([1e-2, 1e-2, 1e-8, 1e-6])
    hi = np.log([1e3, 1e3, 1e2, 1e1])
    p0 = np.log([3.0, 0.7, 0.02, 0.004]) if start == "inside" else np.log([3.0, 2e3, 0.02, 20.0])
    res = scipy.optimize.minimize(
        neg_lml_and_grad,
        p0,
        args=(D, y),
        jac=True,
        method="L-BFGS-B",
        bounds=list(zip(lo, hi, strict=True)),
        options={"maxiter": maxiter},
    )
    run = SteppedLBFGSB(lambda p: neg_lml_and_grad(p, D, y), p0, lo, hi, maxiter)
    while not run.done:
        run.evaluate()
    np.testing.assert_array_equal(run.x, res.x)
    assert run.f == res.fun and run.nit == res.nit and run.nfev == res.nfev


@pytest.mark.parametrize("steppable", [True, False])
def test_amortized_fits_equal_whole_fits_and_bound_each_update(
    monkeypatch: pytest.MonkeyPatch, steppable: bool
) -> None:
    """After each amortized fit the hyperparameters equal those of the whole fit, exactly.

    The reference runs the whole fit (``fit_hyperparameters``) inside the triggering update on
    the same stream; it keeps those values until its next fit, so the amortized learner must
    match it when its own fit ends.  Each update spends at most the evaluation budget (or, in
    the fallback without the steppable routine, one output's scipy fit), and refactors at
    most one output.
    """
    if not steppable:
        monkeypatch.setattr(gp_module, "STEPPABLE_LBFGSB", False)
    kw: _FitSizes = {"n_max": 40, "min_points": 15, "refit_every": 60, "fit_max_points": 30}
    amort = DisturbanceGP(GPConfig(**kw, fit_evals_per_update=2, initial_fit_evals_per_update=4))
    whole = DisturbanceGP(GPConfig(**kw, **WHOLE))
    rng = np.random.default_rng(21)
    x = _states(rng, 400)
    x[:, 2:] = np.cumsum(0.1 * rng.normal(size=(400, 2)), axis=0) + np.array([8.0, 0.0])
    r = _g(x) + rng.uniform(-0.05, 0.05, (400, 4))
    evals, refactors = [0], [0]
    lml, refactor = gp_module.neg_lml_and_grad, amort._refactor

    def counting_lml(*args: object) -> tuple[float, np.ndarray]:
        evals[0] += 1
        return lml(*args)  # type: ignore[arg-type]

    def counting_refactor(*args: object) -> None:
        refactors[0] += 1
        refactor(*args)  # type: ignore[arg-type]

    monkeypatch.setattr(gp_module, "neg_lml_and_grad", counting_lml)
    monkeypatch.setattr(amort, "_refactor", counting_refactor)
    checked, was_fitting, hyper_at_trigger = 0, False, whole.hyperparameters
    for k in range(400):
        evals[0] = refactors[0] = 0
        first = amort.n_fits == 0
        amort.bound(x[k])
        amort.update(x[k], r[k])
        if steppable:
            assert evals[0] <= (4 if first else 2)
        assert refactors[0] <= 1
        hyper_before = whole.hyperparameters
        whole.update(x[k], r[k])
        if was_fitting and not amort.fit_in_progress:
            assert _same_hyper(amort.hyperparameters, whole.hyperparameters)
            assert not _same_hyper(amort.hyperparameters, hyper_at_trigger)
            checked += 1
        if amort.fit_in_progress and not was_fitting:
            hyper_at_trigger = hyper_before
            # outputs not yet fitted keep their values until their own run ends
            rest = slice(amort._job.output, 4)  # type: ignore[union-attr]
            h = amort.hyperparameters
            np.testing.assert_array_equal(h.length_scales[rest], hyper_before.length_scales[rest])
            np.testing.assert_array_equal(h.noise_var[rest], hyper_before.noise_var[rest])
        was_fitting = amort.fit_in_progress
    assert checked == amort.n_fits == whole.n_fits == 7  # at 15, 60, 120, ..., 360
    for j in range(4):  # the single-output refactorizations left exact factors
        L, z = _fresh_factor(amort, j)
        np.testing.assert_allclose(amort.cholesky_factor(j), L, rtol=0, atol=1e-8)
        np.testing.assert_allclose(amort._z[j, : amort.n_points], z, rtol=0, atol=1e-8)


def test_amortized_fit_trigger_during_fit_is_deferred_and_direct_calls_cancel() -> None:
    cfg = GPConfig(n_max=30, min_points=10, refit_every=12, fit_evals_per_update=1)
    gp = DisturbanceGP(cfg)
    rng = np.random.default_rng(4)
    x = _states(rng, 200)
    r = _g(x) + 0.05 * rng.normal(size=(200, 4))
    started, ended = [], []
    for k in range(120):
        was = gp.fit_in_progress
        gp.update(x[k], r[k])
        if gp.fit_in_progress and not was:
            started.append(k + 1)
        if was and not gp.fit_in_progress:
            ended.append(k + 1)
    # a refit lasts longer than 12 updates (one evaluation per update), so the triggers that
    # arrive during a fit are coalesced into one that starts right after it ends
    assert started[0] == cfg.min_points and gp.n_fits == len(ended) >= 4
    assert started[1:] == [e + 1 for e in ended]
    while not gp.fit_in_progress:
        gp.update(x[k], r[k])
    fits = gp.n_fits
    gp.fit_hyperparameters()  # whole fit at once: cancels the one under way
    assert not gp.fit_in_progress and gp.n_fits == fits + 1
    for j in range(4):
        np.testing.assert_allclose(gp.cholesky_factor(j), _fresh_factor(gp, j)[0], atol=1e-8)
    while not gp.fit_in_progress:
        gp.update(x[k], r[k])
    gp.set_hyperparameters(HYPER)  # user values are not overwritten by a stale fit
    assert not gp.fit_in_progress and _same_hyper(gp.hyperparameters, HYPER)
    gp.reset()
    assert not gp.fit_in_progress and gp.n_fits == 0


# ------------------------------------------------------------------------------ coverage ----

NOISE_HALF = np.array([0.2, 0.2, 0.1, 0.05])


def _stream(gp: DisturbanceGP, rng: np.random.Generator, steps: int, noise: str) -> np.ndarray:
    """Random-walk states with residual g(x) + noise; returns the last state."""
    x = np.array([0.0, 0.0, 8.0, 0.0])
    for _ in range(steps):
        x[2] = np.clip(x[2] + 0.3 * rng.normal(), 0.0, 20.0)
        x[3] += 0.05 * rng.normal()
        if noise == "uniform":
            e = rng.uniform(-NOISE_HALF, NOISE_HALF)
        else:  # Laplace with the same std as the uniform noise
            e = rng.laplace(0.0, NOISE_HALF / math.sqrt(6.0))
        gp.update(x, _g(x) + e)
    return x


def test_coverage_on_synthetic_data_meets_98_percent() -> None:
    rng = np.random.default_rng(11)
    gp = DisturbanceGP()
    x_last = _stream(gp, rng, 1500, "uniform")
    online = gp.coverage
    assert online.n_steps == 1500 and online.joint >= 0.98
    # Monte-Carlo truth: fresh residuals at states near the recent inputs, against the bound
    xq = np.tile(x_last, (400, 1))
    xq[:, 2] = np.clip(xq[:, 2] + rng.uniform(-1.0, 1.0, 400), 0.0, 20.0)
    xq[:, 3] += rng.uniform(-0.3, 0.3, 400)
    mu, sigma = gp.predict(xq)
    draws = _g(xq)[:, None, :] + rng.uniform(-NOISE_HALF, NOISE_HALF, (400, 50, 4))
    err = np.abs(draws - mu[:, None, :])
    assert np.mean(np.all(err <= 3.0 * sigma[:, None, :], axis=-1)) >= 0.98
    # the criterion can fail: a 1-sigma box covers far less
    assert np.mean(np.all(err <= 1.0 * sigma[:, None, :], axis=-1)) < 0.5


def test_conformal_calibration_restores_coverage_under_heavy_tails() -> None:
    plain = DisturbanceGP(GPConfig(refit_every=200))
    _stream(plain, np.random.default_rng(4), 2500, "laplace")
    cal = DisturbanceGP(GPConfig(refit_every=200, calibration="conformal"))
    _stream(cal, np.random.default_rng(4), 2500, "laplace")
    assert plain.c_effective == 3.0 and plain.coverage.joint < 0.975  # Laplace tails
    assert cal.c_effective > 3.0 and cal.coverage.joint >= 0.98


def _conformal_reference(scores: np.ndarray, level: float, c: float) -> np.ndarray:
    """Split-conformal width per column: the ceil((m + 1) level)-th smallest score, or c."""
    m = len(scores)
    k = math.ceil((m + 1) * level)
    if k > m:
        return np.full(scores.shape[1], c)
    return np.maximum(c, np.sort(scores, axis=0)[k - 1])


@pytest.mark.parametrize("mode", ["joint", "per_output"])
def test_conformal_widths_match_the_recorded_scores(mode: str) -> None:
    """Outliers in the heading residual only (a few hard-steering steps). The width after the
    stream equals the split-conformal quantile of the scores ``|r - mu| / sigma`` recorded
    from ``predict`` before every update: per output, only the heading widens; joint, every
    output gets the widest score's quantile."""
    cfg = GPConfig(refit_every=10_000, calibration="conformal", calibration_scores=mode)  # type: ignore[arg-type]
    gp = DisturbanceGP(cfg)
    rng = np.random.default_rng(7)
    x = np.array([0.0, 0.0, 8.0, 0.0])
    scores = []
    for step in range(400):
        x[2] = np.clip(x[2] + 0.3 * rng.normal(), 0.0, 20.0)
        x[3] += 0.05 * rng.normal()
        r = _g(x) + rng.uniform(-NOISE_HALF, NOISE_HALF)
        if step % 40 == 39:
            r[3] += 20.0 * NOISE_HALF[3]  # heading outlier
        if gp.n_points >= cfg.min_points:
            mu, sigma = gp.predict(x)
            z = np.abs(r - mu) / sigma
            scores.append(z if mode == "per_output" else np.full(4, z.max()))
        gp.update(x, r)
    ref = _conformal_reference(np.array(scores), cfg.calibration_level, cfg.c)
    np.testing.assert_allclose(gp.c_effective_per_output, ref, rtol=1e-9)
    assert gp.c_effective == pytest.approx(float(ref.max()))
    c = gp.c_effective_per_output
    if mode == "per_output":
        assert c[3] > 3.0 * max(c[:3].max(), 3.0)  # only the heading is widened
    else:
        assert np.all(c == c[3]) and c[3] > 9.0


def _lane_keeper(x: np.ndarray, road: object, v_target: float) -> np.ndarray:
    """Physical command [a, delta]: P control of the lateral offset, heading and speed."""
    ref = road.reference  # type: ignore[attr-defined]
    s, d = ref.to_frenet(x[:2])
    _, _, th_ref, kappa = ref.evaluate(s)
    e_th = (x[3] - float(th_ref) + math.pi) % (2 * math.pi) - math.pi
    return np.array(
        [0.8 * (v_target - x[2]), math.atan(2.7 * float(kappa)) - 0.15 * d - 0.8 * e_th]
    )


@pytest.mark.parametrize("scenario", ["curve", "overtake"])
def test_coverage_on_env_rollouts_with_correlated_perception_noise(scenario: str) -> None:
    """Residuals of perceived SafeTube transitions fall inside W (c = 3) in >= 98 % of steps.

    The perception error is a slowly drifting bounded walk; the GP is reset per episode, as the
    safety shield does. The box must also be much tighter than the worst-case oracle bound.
    """
    import gymnasium as gym

    import safe_tube_env  # noqa: F401
    from safe_tube_env.dynamics import KinematicBicycle

    env = gym.make("SafeTube-v0", scenario=scenario, noise="paper")
    base = env.unwrapped
    scale, dt = base.action_scale, base.dt  # type: ignore[attr-defined]
    model = KinematicBicycle(base.config.wheelbase)  # type: ignore[attr-defined]
    oracle = base.oracle_disturbance_bound()  # type: ignore[attr-defined]
    gp = DisturbanceGP()
    rng = np.random.default_rng(0)
    inside, halfwidths = [], []
    for ep in range(3):
        _, info = env.reset(seed=100 + ep)
        gp.reset()
        v_target = rng.uniform(3.0, 6.0)
        x = info["perception"].ego.copy()
        for _ in range(400):
            act = scale.to_normalized(_lane_keeper(x, info["perception"].road, v_target))
            act = np.clip(act + rng.uniform(-0.3, 0.3, 2), -1, 1).astype(np.float32)
            w = gp.bound(x)
            gp_box = gp.n_points >= gp.config.min_points
            _, _, term, trunc, info = env.step(act)
            x_next = info["perception"].ego.copy()
            r = state_residual(x_next, model.step(x, scale.to_physical(act), dt))
            if gp_box:
                inside.append((r >= w.lo) & (r <= w.hi))
                halfwidths.append(w.halfwidth)
            gp.update(x, r)
            x = x_next
            if term or trunc:
                break
    inside_a = np.array(inside)
    assert len(inside_a) > 1000
    assert inside_a.all(axis=1).mean() >= 0.98
    assert np.all(inside_a.mean(axis=0) >= 0.98)
    assert np.all(np.mean(halfwidths, axis=0) < 0.3 * oracle)  # learned, not a giant box
