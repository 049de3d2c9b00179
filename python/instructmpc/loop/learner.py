"""What the loop asks of a learner: the :class:`Learner` protocol.

:class:`~instructmpc.InstructMPC` drives one or more learners (today the DPO learner of a
language model, :class:`~instructmpc.loop.dpo_learner.DpoLearner`, or the affine head's online
step, :class:`~instructmpc.loop.head_learner.HeadLearner`). It calls them, in order:

- once, when the loop is built: :meth:`Learner.resume` with the run directory;
- in every ``act``: :meth:`Learner.before_act` before the context is scored, then
  :meth:`Learner.forecast`, which may change the forecast the controller gets (each learner sees
  the previous one's result);
- in every ``observe``: :meth:`Learner.observe` with the revealed disturbance and the step
  windows it completes;
- in ``end_episode``: :meth:`Learner.end_episode` with the windows the episode's end cuts short;
- in ``close``: :meth:`Learner.close`.

A learner gets everything through these arguments and its constructor, never from the loop's
attributes.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Protocol

import numpy as np
from numpy.typing import NDArray

from .forecast import Forecast
from .rundir import RunStorage
from .steps import RevealedWindow, StepRecord

__all__ = ["Learner"]


class Learner(Protocol):
    """A learner inside the closed loop (module docstring for when each method is called)."""

    def resume(self, run: RunStorage) -> int | None:
        """Open the learner's state in ``run`` (resuming what is saved there).

        Returns:
            the number of episodes ended according to that state, or ``None`` if it keeps none.
        """
        ...

    def before_act(self) -> None:
        """Called first in every ``act``, before the context is scored (a finished background
        round's adapter is installed here)."""
        ...

    def forecast(self, step: StepRecord, forecast: Forecast) -> Forecast:
        """The forecast the controller gets at ``step``: ``forecast`` (the forecaster's, or the
        previous learner's result) unchanged, or a changed one (e.g. a scaled mean)."""
        ...

    def observe(self, w: NDArray[np.float64], revealed: Sequence[RevealedWindow], episode: int) -> int:
        """``w``: ``(n,)`` the disturbance revealed after the last ``act``; ``revealed``: the step
        windows it completes; ``episode``: the current episode's index.

        Returns:
            the preference pairs added (0 for a learner without pairs).
        """
        ...

    def end_episode(self, revealed: Sequence[RevealedWindow], episode: int) -> int:
        """Episode ``episode`` has ended (``episode + 1`` episodes are done); ``revealed`` are the
        windows of its last steps, cut short by its end. The learner saves its state here.

        Returns:
            the preference pairs added.
        """
        ...

    def close(self, wait: bool) -> None:
        """The loop closes: with ``wait``, finish any work in progress (no new work starts)."""
        ...
