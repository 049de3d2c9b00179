"""The affine head's learner: the delayed projected step of an :class:`AffineHead` in the loop.

The head predicts in ``act`` (:class:`~instructmpc.loop.forecasters.HeadForecaster`); this
learner reveals each ``w_t`` to it (the head applies ``∇L_{t−k+1}`` at its scheduled step, across
episodes), closes its windows at an episode's end and saves its state, ``head.npz`` (Θ, τ, the
pending gradients and a fingerprint), in the run directory; reopening resumes it. No preference
pairs, no DPO rounds.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from numpy.typing import NDArray

from .affine_head import STATE_FILE, AffineHead
from .forecast import Forecast
from .rundir import MemoryRunDir, RunStorage
from .steps import RevealedWindow, StepRecord

__all__ = ["HeadLearner"]


class HeadLearner:
    """Online learning of an :class:`AffineHead` inside the loop.

    Args:
        head: the head (also the loop's forecaster).
        learning: ``False``: the windows are kept but no step is applied.
    """

    def __init__(self, head: AffineHead, *, learning: bool) -> None:
        self.head = head
        self.learning = learning
        self._run: RunStorage = MemoryRunDir()  # until resume(): an empty run in memory

    def resume(self, run: RunStorage) -> int | None:
        """Restore ``head.npz`` if ``run`` holds one (:class:`RunDirMismatchError` if another head
        saved it); returns the head's episodes then, else ``None``."""
        self._run = run
        state = run.load_arrays(STATE_FILE)
        if state is None:
            return None
        self.head.restore(state)
        return self.head.episodes

    def before_act(self) -> None:
        """Nothing to do: the head predicts with its current Θ."""

    def forecast(self, step: StepRecord, forecast: Forecast) -> Forecast:
        """Unchanged: the head's prediction is already the forecast."""
        return forecast

    def observe(self, w: NDArray[np.float64], revealed: Sequence[RevealedWindow], episode: int) -> int:
        """Reveal ``w`` to the head (its step for ``t − k + 1`` if learning); no pairs."""
        self.head.observe(w, learning=self.learning)
        return 0

    def end_episode(self, revealed: Sequence[RevealedWindow], episode: int) -> int:
        """Close the head's windows and save its state; no pairs."""
        self.head.end_episode()
        self._run.save_arrays(STATE_FILE, self.head.state())
        return 0

    def close(self, wait: bool) -> None:
        """Nothing runs in the background."""
