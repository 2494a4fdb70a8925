"""Tests of the coverage options of the disturbance GP: the input-conditioned GP
(``GPConfig.input_features``), the closed-loop calibration prior (``calibration_prior``), the
coverage-controlled width (``calibration_step``) and the shield's anticipated inputs
(``ShieldConfig.w_input_memory``)."""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path

import numpy as np
import pytest
from scipy.stats import norm

from safe_tube_env.learning import DisturbanceGP, GPConfig
from safe_tube_env.learning.calibration import conformal_quantile, conformal_width, track_width
from safe_tube_env.shield import SafetyFilter
from safe_tube_env.shield.config import SHIELD_GP, ShieldConfig

CALIBRATION_FILE = Path(__file__).parents[1] / "benchmarks" / "data" / "w_calibration.json"


# --------------------------------------------------------------------------- configuration
@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"input_features": (2,)}, "0..1"),
        ({"input_features": (1, 1)}, "distinct"),
        ({"input_features": (0.0,)}, "ints"),
        ({"calibration_step": 0.0}, "calibration_step"),
        ({"calibration_step": float("inf")}, "calibration_step"),
        ({"calibration_prior": (3.0, 3.0, 3.0)}, "4 entries"),
        ({"calibration_prior": (3.0, 3.0, 3.0, -1.0)}, "> 0"),
        ({"input_features": (0, 1), "length_scale_init": (5.0, 1.0, 2.0)}, "4 entries"),
    ],
)
def test_config_validation(kwargs: dict, match: str) -> None:
    with pytest.raises((ValueError, TypeError), match=match):
        GPConfig(**kwargs)


def test_input_features_extend_the_features_and_replace_works() -> None:
    cfg = dataclasses.replace(SHIELD_GP, input_features=(0, 1))
    assert cfg.n_features == 4 and cfg.input_dim == 5 and cfg.conditions_on_input
    assert cfg.length_scale_init == (5.0, 1.0, 3.0, 0.2)
    assert not SHIELD_GP.conditions_on_input
    gp = DisturbanceGP(cfg)
    x = np.array([0.0, 0.0, 10.0, 0.3])
    f = gp.features(x, np.array([1.5, -0.1]))
    np.testing.assert_allclose(f, [10.0, math.cos(0.3), math.sin(0.3), 1.5, -0.1])
    with pytest.raises(ValueError, match="input u is required"):
        gp.update(x, np.zeros(4))
    with pytest.raises(ValueError, match="non-finite"):
        gp.update(x, np.zeros(4), np.array([np.nan, 0.0]))
    with pytest.raises(ValueError, match="shape"):
        gp.bound(x, np.zeros(3))
    assert gp.n_updates == 0


def test_shield_config_w_input_memory_validation() -> None:
    for bad in (0, -1, 2.0, True):
        with pytest.raises(ValueError, match="w_input_memory"):
            ShieldConfig(w_input_memory=bad)  # type: ignore[arg-type]


# --------------------------------------------------------------------------- conformal rank
def test_conformal_quantile_matches_numpy_at_the_conformal_rank() -> None:
    rng = np.random.default_rng(3)
    for m, level in ((399, 0.9975), (1000, 0.9975), (57, 0.9), (10004, 0.99)):
        s = rng.exponential(size=(m, 4))
        k = math.ceil((m + 1) * level)
        q = conformal_quantile(s, level)
        # numpy's inverted-CDF quantile at k / m is the k-th smallest score
        np.testing.assert_array_equal(q, np.quantile(s, k / m, axis=0, method="inverted_cdf"))
        np.testing.assert_array_equal(q, np.sort(s, axis=0)[k - 1])
    with pytest.raises(ValueError, match="too few"):
        conformal_quantile(np.ones((398, 4)), 0.9975)


def test_conformal_width_uses_the_prior_until_the_rank_exists() -> None:
    scores = np.zeros((500, 4))
    scores[:398] = np.linspace(0.0, 9.0, 398)[:, None]
    prior = np.array([2.0, 5.0, 6.0, 3.5])
    np.testing.assert_allclose(conformal_width(scores, 398, 0.9975, 3.0, prior), [3, 5, 6, 3.5])
    np.testing.assert_allclose(conformal_width(scores, 398, 0.9975, 3.0), [3, 3, 3, 3])
    scores[398] = 100.0
    # 399 scores: rank 399, the largest one, whatever the prior
    np.testing.assert_allclose(conformal_width(scores, 399, 0.9975, 3.0, prior), [100] * 4)


def test_calibration_file_matches_its_level() -> None:
    data = json.loads(CALIBRATION_FILE.read_text())
    assert data["level"] == SHIELD_GP.calibration_level
    assert data["seeds"][0] >= 990000  # disjoint from every benchmark seed
    assert len(data["quantiles"]) == 4 and all(q > 0 for q in data["quantiles"])
    # at least the rank the level needs
    assert math.ceil((data["n_scores"] + 1) * data["level"]) <= data["n_scores"]


# --------------------------------------------------------------------------- quantile tracking
def test_track_width_long_run_coverage_on_iid_gaussian_scores() -> None:
    """iid |N(0, 1)| scores: the tracked width settles at the level's quantile, and the miss
    rate at 1 - level (closed form: Phi^-1(1 - alpha / 2))."""
    rng = np.random.default_rng(0)
    level, step, n = 0.95, 0.05, 200_000
    s = np.abs(rng.standard_normal(n))
    w = np.array([0.0])
    miss = np.zeros(n, dtype=bool)
    widths = np.empty(n)
    for t in range(n):
        widths[t] = w[0]
        miss[t] = s[t] > w[0]
        w = track_width(w, np.array([miss[t]]), step, level)
    assert abs(miss.mean() - (1 - level)) < 0.002
    assert abs(np.mean(widths[n // 2 :]) - norm.ppf(1 - (1 - level) / 2)) < 0.03


@pytest.mark.parametrize("kind", ["runs", "drift", "adversarial"])
def test_track_width_miss_rate_bound_for_any_sequence(kind: str) -> None:
    """With a floor, the miss rate over T steps is at most alpha + (B + step - w_1) / (step T)
    for scores in [0, B] (the argument of Angelopoulos et al. 2023, Proposition 1)."""
    rng = np.random.default_rng(1)
    level, step, b, n, floor = 0.9975, 2.0, 12.0, 5000, 3.0
    if kind == "runs":  # time-correlated: runs of large scores
        s = np.where(rng.uniform(size=n) < 0.01, b, 1.0)
        s = np.maximum.accumulate(s.reshape(-1, 10), axis=1).ravel()
    elif kind == "drift":
        s = np.clip(np.cumsum(rng.normal(0, 0.3, n)) % b, 0, b)
    else:  # always just above the current width while it is below B
        s = np.full(n, np.nan)
    w = floor
    misses = 0
    for t in range(n):
        st = min(b, w + 1e-9) if kind == "adversarial" else s[t]
        miss = st > w
        misses += miss
        w = max(floor, float(track_width(np.array([w]), np.array([miss]), step, level)[0]))
    bound = (1 - level) + (b + step - floor) / (step * n)
    assert misses / n <= bound + 1e-12


# --------------------------------------------------------------------------- the GP options
def _fit_cfg(**kw: object) -> GPConfig:
    return dataclasses.replace(
        SHIELD_GP,
        prior_halfwidth=(0.5, 0.5, 0.5, 0.5),
        fit_evals_per_update=None,
        initial_fit_evals_per_update=None,
        **kw,  # type: ignore[arg-type]
    )


def _input_data(rng: np.random.Generator, n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Residual mean linear in the input (actuator-gain mismatch), Gaussian noise of known std."""
    x = np.tile([0.0, 0.0, 12.0, 0.2], (n, 1))
    x[:, 2] += 0.01 * np.arange(n) % 1.0
    u = np.column_stack([rng.uniform(-5, 3, n), rng.uniform(-0.3, 0.3, n)])
    sd = np.array([0.002, 0.003, 0.004, 0.001])
    mean = np.column_stack([0.0 * u[:, 0], 0.05 * u[:, 1], -0.004 * u[:, 0], 0.02 * u[:, 1]])
    return x, u, mean + sd * rng.standard_normal((n, 4))


def test_input_conditioned_gp_reaches_gaussian_coverage_and_narrows_the_box() -> None:
    """Monte Carlo on synthetic data with a known closed form: residual = m(u) + N(0, sd^2).
    The input-conditioned GP learns m(u), so its 3-sigma box covers each output with the
    Gaussian 2 Phi(3) - 1 = 99.73 % and is about sd wide; the state-only GP averages over u
    and pays with the width of m(u)'s spread."""
    rng = np.random.default_rng(7)
    x, u, r = _input_data(rng, 4000)
    sd = np.array([0.002, 0.003, 0.004, 0.001])
    cfg_u = _fit_cfg(input_features=(0, 1), calibration="none", n_max=100, refit_every=50)
    cfg_s = dataclasses.replace(cfg_u, input_features=(), length_scale_init=None)
    res = {}
    for name, cfg in (("input", cfg_u), ("state", cfg_s)):
        gp = DisturbanceGP(cfg)
        inside = np.zeros(4)
        half = np.zeros(4)
        k = 0
        for t in range(len(x)):
            uu = u[t] if cfg.input_features else None
            if t >= 500:
                b = gp.bound(x[t], uu)
                inside += (r[t] >= b.lo) & (r[t] <= b.hi)
                half += b.halfwidth
                k += 1
            gp.update(x[t], r[t], uu)
        res[name] = (inside / k, half / k)
    cov_u, half_u = res["input"]
    _, half_s = res["state"]
    exact = 2 * norm.cdf(3.0) - 1
    assert np.all(np.abs(cov_u - exact) < 0.006), cov_u  # 3.5 MC standard errors at n = 3500
    assert np.all(half_u < 3.6 * sd), half_u / sd  # about 3 sd (+ the GP's latent variance)
    # outputs whose mean depends on the input: the state-only box is several times wider
    assert np.all(half_s[1:] > 2.0 * half_u[1:]), half_s / half_u


def test_bound_over_inputs_is_the_hull_of_the_single_bounds() -> None:
    rng = np.random.default_rng(2)
    x, u, r = _input_data(rng, 80)
    gp = DisturbanceGP(_fit_cfg(input_features=(0, 1)))
    for t in range(len(x)):
        gp.update(x[t], r[t], u[t])
    us = np.array([[-6.0, 0.0], [2.0, 0.2], [0.0, -0.3]])
    hull = gp.bound(x[-1], us)
    singles = [gp.bound(x[-1], ui) for ui in us]
    np.testing.assert_allclose(hull.lo, np.min([b.lo for b in singles], axis=0), rtol=1e-9)
    np.testing.assert_allclose(hull.hi, np.max([b.hi for b in singles], axis=0), rtol=1e-9)
    assert not np.allclose(singles[0].center, singles[1].center)  # the input matters


def test_calibration_prior_applies_after_the_first_fit_then_the_online_quantile() -> None:
    prior = (2.0, 5.0, 6.0, 4.0)
    cfg = _fit_cfg(calibration_prior=prior, calibration_window=500)
    gp = DisturbanceGP(cfg)
    rng = np.random.default_rng(4)
    xs = np.tile([0.0, 0.0, 10.0, 0.0], (600, 1))
    xs[:, 2] += rng.uniform(-1, 1, 600)
    rs = 0.01 * rng.standard_normal((600, 4))
    np.testing.assert_allclose(gp.c_effective_per_output, [3.0] * 4)
    for t in range(cfg.min_points - 1):
        gp.update(xs[t], rs[t])
    assert not gp.outputs_fitted.any()
    np.testing.assert_allclose(gp.c_effective_per_output, [3.0] * 4)
    gp.update(xs[cfg.min_points - 1], rs[cfg.min_points - 1])  # the whole first fit
    assert gp.outputs_fitted.all()
    np.testing.assert_allclose(gp.c_effective_per_output, np.maximum(3.0, prior))
    for t in range(cfg.min_points, 600):
        gp.update(xs[t], rs[t])
    # >= 399 scores: the online conformal quantile of the stored scores
    m = min(gp._n_scores, cfg.calibration_window)
    k = math.ceil((m + 1) * cfg.calibration_level)
    q = np.sort(gp._scores[:m], axis=0)[k - 1]
    np.testing.assert_allclose(gp.c_effective_per_output, np.maximum(3.0, q))
    gp.reset()
    np.testing.assert_allclose(gp.c_effective_per_output, [3.0] * 4)


def test_calibration_step_widens_the_missed_output_at_once() -> None:
    step = 2.0
    cfg = _fit_cfg(calibration_step=step)
    gp = DisturbanceGP(cfg)
    rng = np.random.default_rng(5)
    x = np.array([0.0, 0.0, 10.0, 0.0])
    for _ in range(cfg.min_points + 5):
        gp.update(x + np.array([0, 0, rng.uniform(-1, 1), 0]), 0.01 * rng.standard_normal(4))
    before = gp.c_effective_per_output
    mu, sigma = gp.predict(x)
    r = mu.copy()
    r[2] += 10.0 * before[2] * sigma[2]  # a miss of the speed output only
    gp.update(x, r)
    alpha = 1.0 - cfg.calibration_level
    after = gp.c_effective_per_output
    assert after[2] == pytest.approx(before[2] + step * (1 - alpha))
    for j in (0, 1, 3):  # covered: back toward the floor c = 3
        assert after[j] == pytest.approx(max(3.0, before[j] - step * alpha))
    gp.reset()
    np.testing.assert_allclose(gp.c_effective_per_output, [3.0] * 4)


# --------------------------------------------------------------------------- the shield's inputs
def test_anticipated_inputs_are_the_recent_inputs_and_the_shifted_plan() -> None:
    cfg = ShieldConfig(gp=dataclasses.replace(SHIELD_GP, input_features=(0, 1)), w_input_memory=3)
    f = SafetyFilter(cfg, 0.05, 2.7, (-6.0, -0.5), (3.0, 0.5))
    np.testing.assert_array_equal(f._anticipated_inputs(), np.zeros((1, 2)))
    ubar = np.array([[1.0, 0.0], [1.1, 0.01], [1.2, 0.02], [1.3, 0.03], [1.4, 0.04]])
    f.state.prev_ubar = ubar
    f.state.recent_u = (np.array([-6.0, 0.1]), np.array([0.5, -0.05]), np.array([2.0, 9.0]))
    got = f._anticipated_inputs()
    want = np.vstack([[-6.0, 0.1], [0.5, -0.05], [2.0, f.u_high[1]], ubar[1:]])
    np.testing.assert_allclose(got, want)
