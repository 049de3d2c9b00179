"""How well a reader reads: metrics of scenario probabilities against true scenarios.

Every function takes ``probabilities`` ``(N, S)`` (rows are probability vectors over the ``S``
scenarios, as :meth:`~instructmpc.l2d.LanguageToDistribution.probabilities` returns them) and
``truth`` ``(N,)`` (the index of each row's true scenario). Bad shapes, empty input, rows that are
not probability vectors and indices out of range are an
:class:`~instructmpc.errors.InvalidArgumentError` naming the argument.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

from ..errors import InvalidArgumentError

__all__ = ["ReadingScores", "accuracy", "brier_score", "expected_calibration_error", "log_loss", "reading_scores"]

#: Probabilities are clipped to this floor in :func:`log_loss` (a reader that gives the true
#: scenario exactly 0 costs ``-log(1e-12) ≈ 27.6`` nats, not infinity).
_LOG_FLOOR = 1e-12


def _checked(probabilities: ArrayLike, truth: ArrayLike) -> tuple[NDArray[np.float64], NDArray[np.int64]]:
    """``(p, y)`` as arrays after the shape, range and normalisation checks."""
    p = np.asarray(probabilities, dtype=np.float64)
    if p.ndim != 2 or p.shape[0] == 0 or p.shape[1] == 0:
        raise InvalidArgumentError("probabilities", f"must be a non-empty (N, S) array, got shape {p.shape}")
    if not np.all(np.isfinite(p)) or (p < 0).any() or not np.allclose(p.sum(axis=1), 1.0, atol=1e-6):
        raise InvalidArgumentError("probabilities", "every row must be a finite probability vector (>= 0, sum 1)")
    y_raw = np.asarray(truth)
    if y_raw.shape != (p.shape[0],):
        raise InvalidArgumentError("truth", f"must have shape ({p.shape[0]},), got {y_raw.shape}")
    if y_raw.dtype.kind not in "iu":
        raise InvalidArgumentError("truth", f"must hold integer scenario indices, got dtype {y_raw.dtype}")
    y = y_raw.astype(np.int64)
    if (y < 0).any() or (y >= p.shape[1]).any():
        raise InvalidArgumentError("truth", f"indices must lie in [0, {p.shape[1]})")
    return p, y


def accuracy(probabilities: ArrayLike, truth: ArrayLike) -> float:
    """Share of rows whose most probable scenario (first one on ties) is the true one, in [0, 1]."""
    p, y = _checked(probabilities, truth)
    return float(np.mean(np.argmax(p, axis=1) == y))


def log_loss(probabilities: ArrayLike, truth: ArrayLike) -> float:
    """Mean negative log-probability of the true scenario (nats; probabilities floored at 1e-12)."""
    p, y = _checked(probabilities, truth)
    return float(-np.mean(np.log(np.maximum(p[np.arange(len(y)), y], _LOG_FLOOR))))


def brier_score(probabilities: ArrayLike, truth: ArrayLike) -> float:
    """Mean over rows of ``Σ_s (p_s − 1[s = true])²`` (the multi-class Brier score, in [0, 2])."""
    p, y = _checked(probabilities, truth)
    onehot = np.zeros_like(p)
    onehot[np.arange(len(y)), y] = 1.0
    return float(np.mean(np.sum((p - onehot) ** 2, axis=1)))


def expected_calibration_error(probabilities: ArrayLike, truth: ArrayLike, bins: int = 10) -> float:
    """Expected calibration error of the top prediction, in [0, 1].

    The rows are put in ``bins`` equal-width bins of their top probability (``(0, 1/bins]``, ...,
    the last bin closed at 1); the ECE is ``Σ_b (n_b / N) |accuracy_b − mean confidence_b|``.
    """
    p, y = _checked(probabilities, truth)
    if isinstance(bins, bool) or not isinstance(bins, int) or bins < 1:
        raise InvalidArgumentError("bins", f"must be an int >= 1, got {bins!r}")
    conf = p.max(axis=1)
    right = (np.argmax(p, axis=1) == y).astype(np.float64)
    # bin b holds conf in (b/bins, (b+1)/bins]; conf >= 1/S > 0, so no row falls below bin 0
    idx = np.clip(np.ceil(conf * bins).astype(np.int64) - 1, 0, bins - 1)
    total = 0.0
    for b in range(bins):
        mask = idx == b
        if mask.any():
            total += float(mask.sum()) * abs(float(right[mask].mean()) - float(conf[mask].mean()))
    return total / len(y)


class ReadingScores(dict[str, float]):
    """``{"contexts", "accuracy", "log_loss", "brier", "ece"}`` of one set of rows (a dict, so
    a report can write it as a CSV row)."""


def reading_scores(probabilities: ArrayLike, truth: ArrayLike) -> ReadingScores:
    """All four metrics of the rows, plus their number (``contexts``)."""
    p, y = _checked(probabilities, truth)
    return ReadingScores(
        contexts=float(len(y)),
        accuracy=accuracy(p, y),
        log_loss=log_loss(p, y),
        brier=brier_score(p, y),
        ece=expected_calibration_error(p, y),
    )
