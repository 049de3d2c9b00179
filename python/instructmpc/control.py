"""Helpers that build prediction tensors for :class:`instructmpc.LqMpc` rollouts.

``w_hat`` tensors have shape (T, k, n) with ``w_hat[t, j]`` the prediction of ``w[t + j]``
made at time t; entries with ``t + j > T - 1`` are ignored by the controller (zero here).
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

from .errors import InvalidHorizonError, ShapeError

__all__ = ["perfect_predictions", "zero_predictions"]


def _check(w: ArrayLike, horizon: int) -> NDArray[np.float64]:
    arr = np.asarray(w, dtype=np.float64)
    if arr.ndim != 2:
        raise ShapeError(f"w: must be 2-dimensional (T, n), got shape {arr.shape}")
    if int(horizon) != horizon or horizon < 1:
        raise InvalidHorizonError(f"horizon: must be an integer >= 1, got {horizon!r}")
    return arr


def perfect_predictions(w: ArrayLike, horizon: int) -> NDArray[np.float64]:
    """Exact predictions of the disturbances ``w`` (T, n): returns (T, horizon, n) with
    ``out[t, j] = w[t + j]`` where ``t + j < T`` and 0 beyond the episode."""
    arr = _check(w, horizon)
    steps, n = arr.shape
    out = np.zeros((steps, int(horizon), n))
    for j in range(int(horizon)):
        if j < steps:
            out[: steps - j, j] = arr[j:]
    return out


def zero_predictions(steps: int, horizon: int, n: int) -> NDArray[np.float64]:
    """All-zero predictions (T, horizon, n): classic MPC, i.e. LQR for this problem."""
    if horizon < 1:
        raise InvalidHorizonError(f"horizon: must be an integer >= 1, got {horizon!r}")
    return np.zeros((int(steps), int(horizon), int(n)))
