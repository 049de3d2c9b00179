"""The loop's step records: what it keeps of an acted step, and its window once revealed.

Step ``s``'s window is ``w_{s..s+k-1}``: complete at ``t = s + k - 1``, or, for the last
``k - 1`` steps of an episode, cut short by the episode's end. :class:`OpenWindows` holds the
acted steps and the revealed disturbances until then and hands each step over once, as a
:class:`RevealedWindow`, to the learners.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from .forecast import Forecast

__all__ = ["OpenWindows", "RevealedWindow", "StepRecord"]


@dataclass(frozen=True)
class StepRecord:
    """One acted step, as the loop's forecaster produced it (before any learner changed it).

    Attributes:
        t: step index within the episode.
        context: the sanitized context.
        forecast: the forecaster's :class:`Forecast` (truncated to the steps left, if known).
        probabilities: per L2D module, ``(S_i,)`` ``p(s | c_t)`` (``{}`` for an AffineHead).
        trajectories: per L2D module, ``(S_i, k, n)`` the step's scenario trajectories.
        joint: ``(S, k, n)`` the full-horizon trajectories the forecast's scenarios have.
        baseline: ``(k, n)`` a JointL2D's baseline at this step, else ``None``.
    """

    t: int
    context: str
    forecast: Forecast
    probabilities: dict[str, NDArray[np.float64]]
    trajectories: dict[str, NDArray[np.float64]]
    joint: NDArray[np.float64]
    baseline: NDArray[np.float64] | None


@dataclass(frozen=True)
class RevealedWindow:
    """A step whose window of realised disturbances is known.

    Attributes:
        step: the step's record.
        window: ``(h, n)`` ``w_{s..s+h-1}``, ``1 <= h <= k`` (shorter at the episode's end).
        components: per step of the window, ``{module: (n,)}`` the part of ``w`` each JointL2D
            module predicts (empty mappings when none were given).
    """

    step: StepRecord
    window: NDArray[np.float64]
    components: list[Mapping[str, NDArray[np.float64]]]


class OpenWindows:
    """The acted steps of the current episode whose windows are not complete yet.

    Args:
        k: the window length (the scenario trajectories' horizon).
    """

    def __init__(self, k: int) -> None:
        self.k = k
        self._steps: dict[int, StepRecord] = {}
        self._w: dict[int, NDArray[np.float64]] = {}
        self._components: dict[int, Mapping[str, NDArray[np.float64]]] = {}

    def add(
        self, step: StepRecord, w: NDArray[np.float64], components: Mapping[str, NDArray[np.float64]]
    ) -> list[RevealedWindow]:
        """Record ``step`` with its realised ``w`` (``(n,)``) and ``components``; returns the window
        this completes (step ``t - k + 1``'s), if any."""
        t = step.t
        self._steps[t] = step
        self._w[t] = w
        if components:
            self._components[t] = components
        s = t - self.k + 1
        return self._reveal([s] if s >= 0 else [])

    def close(self) -> list[RevealedWindow]:
        """The episode ends: the steps still open, with the shorter windows that remain, in step
        order. Afterwards nothing is open."""
        out = self._reveal(sorted(self._steps))
        self._steps.clear()
        self._w.clear()
        self._components.clear()
        return out

    def _reveal(self, steps: list[int]) -> list[RevealedWindow]:
        T_end = max(self._w) + 1 if self._w else 0
        out = []
        for s in steps:
            step = self._steps.pop(s, None)
            if step is None:
                continue
            h = min(self.k, T_end - s)
            if h < 1:
                continue
            window = np.stack([self._w[j] for j in range(s, s + h)])
            comps = [self._components.get(j, {}) for j in range(s, s + h)]
            self._w.pop(s, None)  # later windows start after s
            self._components.pop(s, None)
            out.append(RevealedWindow(step, window, comps))
        return out
