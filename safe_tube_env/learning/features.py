"""GP input features of the disturbance learner: the map from a state (and an input) to the GP
inputs, the input columns of each raw feature, and the checks of the states and inputs given to
:class:`~safe_tube_env.learning.gp.DisturbanceGP`.

Input features
--------------
The inputs are selected components of the state ``x = [p_x, p_y, v, theta]`` (indices
``GPConfig.feature_indices``, default ``(2, 3)`` i.e. ``[v, theta]``).  With
``GPConfig.embed_angle`` (default) the heading is fed as ``(cos theta, sin theta)`` with a single
length scale shared by both columns.  The squared-exponential kernel on the embedding equals
``exp(-2 sin^2(dtheta / 2) / l_theta^2)``, MacKay's periodic kernel: ``theta`` and
``theta + 2 pi`` are the same input and there is no discontinuity at ``±pi``.  Without the
embedding the raw angle (rad) is used.  With ``GPConfig.input_features`` the selected components
of the applied input ``[a, delta]`` follow, one column each.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike, NDArray

from safe_tube_env.learning.config import INPUT_DIM, STATE_DIM, STATE_NAMES, THETA_INDEX, GPConfig

FloatArray = NDArray[np.float64]

__all__ = ["check_input", "check_state", "feature_columns", "gp_features", "gp_features_one"]


def feature_columns(config: GPConfig) -> tuple[tuple[int, ...], ...]:
    """GP input columns of each raw feature (one length scale each).

    Parameters
    ----------
    config : GPConfig
        Learner configuration (``feature_indices``, ``embed_angle``, ``input_features``).

    Returns
    -------
    tuple of tuple of int
        One entry per raw feature, ``feature_indices`` then ``input_features``: its columns
        in the GP input (two for the embedded heading, one otherwise), ``config.input_dim``
        columns in all.
    """
    cols: list[tuple[int, ...]] = []
    col = 0
    for i in config.feature_indices:
        if config.embed_angle and i == THETA_INDEX:
            cols.append((col, col + 1))
            col += 2
        else:
            cols.append((col,))
            col += 1
    for _ in config.input_features:
        cols.append((col,))
        col += 1
    return tuple(cols)


def gp_features(config: GPConfig, x: ArrayLike, u: ArrayLike | None = None) -> FloatArray:
    """GP inputs of one state or a batch.

    Parameters
    ----------
    config : GPConfig
        Learner configuration.
    x : array_like, shape (4,) or (k, 4)
        States ``[p_x, p_y, v, theta]`` (m, m, m/s, rad).
    u : array_like, shape (2,) or (k, 2), optional
        Inputs ``[a, delta]`` (m/s², rad), required when ``config.input_features`` is set.

    Returns
    -------
    ndarray, shape (input_dim,) or (k, input_dim)

    Raises
    ------
    ValueError
        If ``x`` has a wrong shape, or ``u`` is missing while ``config.input_features`` is set.
    """
    xa = np.asarray(x, dtype=np.float64)
    if xa.shape[-1:] != (STATE_DIM,) or xa.ndim > 2:
        raise ValueError(f"states must have shape (4,) or (k, 4), got {xa.shape}")
    parts = []
    for i in config.feature_indices:
        if config.embed_angle and i == THETA_INDEX:
            parts.append(np.cos(xa[..., i]))
            parts.append(np.sin(xa[..., i]))
        else:
            parts.append(xa[..., i])
    if config.input_features:
        if u is None:
            raise ValueError("GPConfig.input_features is set: the input u is required")
        ua = np.broadcast_to(np.asarray(u, dtype=np.float64), (*xa.shape[:-1], INPUT_DIM))
        parts.extend(ua[..., i] for i in config.input_features)
    return np.stack(parts, axis=-1)


def gp_features_one(config: GPConfig, x: FloatArray, u: FloatArray | None = None) -> FloatArray:
    """GP input of one checked state: the per-step fast path of :func:`gp_features`.

    Parameters
    ----------
    config : GPConfig
        Learner configuration.
    x : ndarray, shape (4,)
        State ``[p_x, p_y, v, theta]``, float64 (see :func:`check_state`).
    u : ndarray, shape (2,), optional
        Input ``[a, delta]``, float64, required when ``config.input_features`` is set (see
        :func:`check_input`).

    Returns
    -------
    ndarray, shape (input_dim,)

    Raises
    ------
    ValueError
        If ``u`` is missing while ``config.input_features`` is set.
    """
    out = np.empty(config.input_dim)
    c = 0
    for i in config.feature_indices:
        if config.embed_angle and i == THETA_INDEX:
            out[c] = math.cos(x[i])
            out[c + 1] = math.sin(x[i])
            c += 2
        else:
            out[c] = x[i]
            c += 1
    if config.input_features:
        if u is None:
            raise ValueError("GPConfig.input_features is set: the input u is required")
        for i in config.input_features:
            out[c] = u[i]
            c += 1
    return out


def check_input(config: GPConfig, u: ArrayLike | None, batch: bool = False) -> FloatArray | None:
    """The input(s) ``[a, delta]`` when the GP is conditioned on them (else ``None``).

    Parameters
    ----------
    config : GPConfig
        Learner configuration; without ``input_features`` ``u`` is ignored.
    u : array_like, shape (2,) or, with ``batch``, (k, 2), optional
        Input(s) ``[a, delta]`` (m/s², rad).
    batch : bool, optional
        Accept several inputs, shape (k, 2) with ``k >= 1``.

    Returns
    -------
    ndarray or None
        ``u`` as float64, or ``None`` when ``config.input_features`` is empty.

    Raises
    ------
    ValueError
        If ``u`` is needed and missing, has a wrong shape or non-finite values.
    """
    if not config.input_features:
        return None
    if u is None:
        raise ValueError("GPConfig.input_features is set: the input u is required")
    ua = np.asarray(u, dtype=np.float64)
    ok = ua.shape == (INPUT_DIM,) or (batch and ua.ndim == 2 and ua.shape[1] == INPUT_DIM)
    if not ok or ua.size == 0:
        want = "(2,) or (k, 2)" if batch else "(2,)"
        raise ValueError(f"u must have shape {want}, got {ua.shape}")
    if not np.all(np.isfinite(ua)):
        raise ValueError(f"u has non-finite values: {ua}")
    return ua


def check_state(name: str, value: ArrayLike) -> FloatArray:
    """A state-shaped vector (a state or a residual) as float64, checked.

    Parameters
    ----------
    name : str
        Name of the argument in the error messages.
    value : array_like, shape (4,)
        ``[p_x, p_y, v, theta]`` (m, m, m/s, rad).

    Returns
    -------
    ndarray, shape (4,)

    Raises
    ------
    ValueError
        If the shape is not (4,) or a component is not finite (named in the message).
    """
    arr = np.asarray(value, dtype=np.float64)
    if arr.shape != (STATE_DIM,):
        raise ValueError(f"{name} must have shape (4,), got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        bad = ", ".join(
            f"{STATE_NAMES[i]}={arr[i]}" for i in range(STATE_DIM) if not np.isfinite(arr[i])
        )
        raise ValueError(f"{name} has non-finite values ({bad}): {arr}")
    return arr
