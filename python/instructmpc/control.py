"""Helpers that build prediction tensors for :class:`instructmpc.LqMpc` rollouts.

``w_hat`` tensors have shape (T, k, n) with ``w_hat[t, j]`` the prediction of ``w[t + j]``
made at time t; entries with ``t + j > T - 1`` are ignored by the controller (zero here).
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike, NDArray

from .errors import InvalidHorizonError, ShapeError

__all__ = ["perfect_predictions", "zero_predictions"]


def _check(w: ArrayLike, horizon: int) -> NDArray[np.float64]:
    arr = np.asarray(w, dtype=np.float64)
    if arr.ndim != 2:
        raise ShapeError("w", f"must be 2-dimensional (T, n), got shape {arr.shape}")
    _check_horizon(horizon)
    return arr


def _check_horizon(horizon: float) -> None:
    # int() of NaN / inf would raise a bare ValueError / OverflowError, not the typed error.
    integral = isinstance(horizon, (int, float, np.integer, np.floating)) and math.isfinite(horizon)
    if integral:
        integral = int(horizon) == horizon
    if not integral or horizon < 1:
        value = int(horizon) if integral else None
        raise InvalidHorizonError("horizon", f"must be an integer >= 1, got {horizon!r}", value=value)


def perfect_predictions(w: ArrayLike, horizon: int) -> NDArray[np.float64]:
    """Exact predictions of the disturbances ``w`` (T, n): returns (T, horizon, n) with
    ``out[t, j] = w[t + j]`` where ``t + j < T`` and 0 beyond the episode.

    Raises:
        ShapeError: ``w`` is not 2-dimensional.
        InvalidHorizonError: ``horizon`` is not an integer >= 1.
    """
    arr = _check(w, horizon)
    steps, n = arr.shape
    out = np.zeros((steps, int(horizon), n))
    for j in range(int(horizon)):
        if j < steps:
            out[: steps - j, j] = arr[j:]
    return out


def zero_predictions(steps: int, horizon: int, n: int) -> NDArray[np.float64]:
    """All-zero predictions (T, horizon, n): classic MPC, i.e. LQR for this problem.

    Raises:
        InvalidHorizonError: ``horizon`` is not an integer >= 1.
    """
    _check_horizon(horizon)
    return np.zeros((int(steps), int(horizon), int(n)))
