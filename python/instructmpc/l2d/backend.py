"""The scoring-backend protocol: score (prompt, candidate) pairs with log-probabilities.

A backend only has to implement :meth:`ScoringBackend.score`. The prompt is split into a
``prefix`` shared by every prompt of a call (task description and few-shot examples) and one
``suffix`` per context, so that backends can reuse work on the shared prefix (KV cache).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Protocol, runtime_checkable

import numpy as np
from numpy.typing import NDArray

__all__ = ["ScoringBackend"]


@runtime_checkable
class ScoringBackend(Protocol):
    """Anything that returns ``log p(candidate | prefix + suffix)`` for a batch.

    Attributes:
        version: an integer that changes whenever the backend's scores may change (e.g. a new
            adapter was trained or loaded); callers use it to invalidate their caches.
    """

    version: int

    def score(self, prefix: str, suffixes: Sequence[str], candidates: Sequence[str]) -> NDArray[np.float64]:
        """Log-probabilities of each candidate continuation.

        Args:
            prefix: text shared by every prompt.
            suffixes: ``B`` prompt endings; prompt ``i`` is ``prefix + suffixes[i]``.
            candidates: ``S`` continuations (e.g. ``" calm"``); a multi-token candidate scores the
                sum of its tokens' log-probabilities.

        Returns:
            ``(B, S)`` float64 array of log-probabilities (finite, <= 0).
        """
        ...
