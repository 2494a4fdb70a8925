"""Online calibration of the GP bound: the width in sigmas from the stored normalized residual
scores (split conformal: Vovk et al. 2005; Angelopoulos & Bates 2023), and the
coverage-controlled width that rises after each miss (online quantile tracking, the
proportional part of conformal PID control: Angelopoulos, Candès & Tibshirani 2023; the
width form of the adaptive conformal inference of Gibbs & Candès 2021).
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]

__all__ = ["conformal_quantile", "conformal_width", "store_score", "track_width"]


def conformal_quantile(scores: FloatArray, level: float) -> FloatArray:
    """Split-conformal quantile of a calibration set, per column.

    The ``ceil((m + 1) level)``-th smallest of the ``m`` scores of each column: for a new score
    exchangeable with them, ``P(score <= q) >= level`` (Vovk et al. 2005; Angelopoulos & Bates
    2023, Theorem 1).

    Parameters
    ----------
    scores : ndarray, shape (m, n_out)
        Calibration scores (dimensionless).
    level : float
        Target coverage, in (0, 1).

    Returns
    -------
    ndarray, shape (n_out,)

    Raises
    ------
    ValueError
        If ``m`` is too small for the rank (``ceil((m + 1) level) > m``).
    """
    s = np.asarray(scores, dtype=np.float64)
    if s.ndim != 2:
        raise ValueError(f"scores must have shape (m, n_out), got {s.shape}")
    m = s.shape[0]
    k = math.ceil((m + 1) * level)
    if k > m:
        raise ValueError(f"{m} scores are too few for the conformal rank {k} at level {level}")
    return np.partition(s, k - 1, axis=0)[k - 1]


def store_score(scores: FloatArray, n_scores: int, score: FloatArray, per_output: bool) -> int:
    """Store one normalized residual score in the ring buffer ``scores``.

    Parameters
    ----------
    scores : ndarray, shape (window, n_out)
        Ring buffer of scores, modified in place.
    n_scores : int
        Scores stored so far (the next row is ``n_scores % window``).
    score : ndarray, shape (n_out,)
        ``|r_j - mu_j| / sigma_j`` of the new residual (dimensionless).
    per_output : bool
        Store each output's score (else the joint score, the maximum, in every column).

    Returns
    -------
    int
        ``n_scores + 1``.
    """
    row = scores[n_scores % scores.shape[0]]
    row[:] = score if per_output else np.max(score)
    return n_scores + 1


def conformal_width(
    scores: FloatArray,
    n_scores: int,
    level: float,
    c: float,
    prior: FloatArray | None = None,
) -> FloatArray:
    """``max(c, q)`` per output, ``q`` the conformal quantile of the stored scores.

    ``q`` is the ``ceil((m + 1) level)``-th smallest of the ``m`` stored scores (split
    conformal); while ``m`` is too small for that rank the width is ``c``, or ``max(c, prior)``
    with a prior width. Joint scores are stored in every column, so all outputs then get the
    same width.

    Parameters
    ----------
    scores : ndarray, shape (window, n_out)
        Ring buffer of :func:`store_score`.
    n_scores : int
        Scores stored so far (the first ``min(n_scores, window)`` rows are used).
    level : float
        Target coverage, in (0, 1).
    c : float
        Smallest width, sigmas.
    prior : ndarray, shape (n_out,), optional
        Width in sigmas while the quantile is not defined (e.g. a closed-loop calibration
        quantile); default: ``c``.

    Returns
    -------
    ndarray, shape (n_out,)
        Width in sigmas.
    """
    m = min(n_scores, scores.shape[0])
    k = math.ceil((m + 1) * level)
    if k > m:
        if prior is None:
            return np.full(scores.shape[1], float(c))
        return np.maximum(float(c), np.asarray(prior, dtype=np.float64))
    q = np.partition(scores[:m], k - 1, axis=0)[k - 1]
    return np.maximum(float(c), q)


def track_width(
    width: FloatArray, miss: NDArray[np.bool_], step: float, level: float
) -> FloatArray:
    """One step of online quantile tracking: ``width + step (miss - (1 - level))``.

    After a miss the width rises by ``step (1 - alpha)``, after a covered residual it falls by
    ``step alpha`` (``alpha = 1 - level``). For any sequence of scores, if the width stays
    below ``B``, the miss rate over ``T`` steps is at most ``alpha + (B + step) / (step T)``
    (Angelopoulos, Candès & Tibshirani 2023, Proposition 1); on time-correlated residuals its
    practical effect is that a miss widens the next boxes at once, while the misses come in runs.

    Parameters
    ----------
    width : ndarray, shape (n_out,)
        Width applied to this step's residual, sigmas.
    miss : ndarray of bool, shape (n_out,)
        Whether the residual fell outside it.
    step : float
        Learning rate, sigmas (> 0).
    level : float
        Target coverage, in (0, 1).

    Returns
    -------
    ndarray, shape (n_out,)
        The tracked width for the next step (the caller takes the maximum with its floor).
    """
    return np.asarray(width, dtype=np.float64) + float(step) * (
        np.asarray(miss, dtype=np.float64) - (1.0 - float(level))
    )
