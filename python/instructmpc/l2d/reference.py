"""A reference scoring backend: the perfect reader, who knows what each context means.

It is not a language model: it answers from a table ``{task prompt prefix: {context: scenario}}``
with log-probability 0 for the true scenario and ``-margin`` for every other one, so the L2D's
softmax puts (almost) all mass on the truth. The experiments use it for the "perfect reader"
reference costs: the best any reader can do with a given scenario set.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np
from numpy.typing import NDArray

from .errors import InvalidArgumentError, ScoringError

__all__ = ["PerfectReader"]


class PerfectReader:
    """Scores from known truth (see the module docstring).

    Args:
        truth: ``{prefix: {suffix: candidate}}``: for the module whose prompt prefix is ``prefix``,
            the true candidate (``" name"``) of each prompt suffix (``l2d.suffix(context)``).
        margin: log-probability gap between the truth and the other candidates (``exp(-margin)``
            is the mass left on each wrong scenario).
    """

    identifier = "perfect-reader"
    fail_loudly = True  # an unknown context is a bug in the caller, never a silent prior

    def __init__(self, truth: Mapping[str, Mapping[str, str]], margin: float = 60.0) -> None:
        if not (margin > 0 and np.isfinite(margin)):
            raise InvalidArgumentError("margin", f"must be a finite number > 0, got {margin!r}")
        self.truth = {p: dict(t) for p, t in truth.items()}
        self.margin = float(margin)
        self.version = 0

    def score(self, prefix: str, suffixes: Sequence[str], candidates: Sequence[str]) -> NDArray[np.float64]:
        """``(B, S)`` log-probabilities: 0 for the true candidate, ``-margin`` otherwise."""
        table = self.truth.get(prefix)
        if table is None:
            raise ScoringError("the perfect reader has no truth for this task prompt")
        out = np.full((len(suffixes), len(candidates)), -self.margin)
        for i, s in enumerate(suffixes):
            true = table.get(s)
            if true is None or true not in candidates:
                raise ScoringError(f"the perfect reader does not know the context {s!r}")
            out[i, list(candidates).index(true)] = 0.0
        return out
