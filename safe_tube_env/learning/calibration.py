"""Online split-conformal calibration of the GP bound: the width in sigmas from the stored
normalized residual scores (Vovk et al. 2005; Angelopoulos & Bates 2023, split conformal).
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]

__all__ = ["conformal_width", "store_score"]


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


def conformal_width(scores: FloatArray, n_scores: int, level: float, c: float) -> FloatArray:
    """``max(c, q)`` per output, ``q`` the conformal quantile of the stored scores.

    ``q`` is the ``ceil((m + 1) level)``-th smallest of the ``m`` stored scores (split
    conformal); while ``m`` is too small for that rank the width stays ``c``. Joint scores are
    stored in every column, so all outputs then get the same width.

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

    Returns
    -------
    ndarray, shape (n_out,)
        Width in sigmas.
    """
    m = min(n_scores, scores.shape[0])
    k = math.ceil((m + 1) * level)
    if k > m:
        return np.full(scores.shape[1], float(c))
    q = np.partition(scores[:m], k - 1, axis=0)[k - 1]
    return np.maximum(float(c), q)
