"""What the L2D hands the controller at one step: probabilities, scenario trajectories, mean."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

__all__ = ["Forecast"]


@dataclass(frozen=True)
class Forecast:
    """The L2D's forecast at step ``t`` of an episode.

    Attributes:
        names: ``S`` scenario names (for a joint L2D, the joint names such as ``"sunny normal"``).
        probabilities: ``(S,)`` ``p(s | c_t)``, sums to 1.
        trajectories: ``(S, h, n)`` scenario disturbance trajectories ``w^s_{t..t+h-1}``, in the
            plant's units (``h <= k``: truncated to the steps left in the episode when the loop
            knows the episode length).
        mean: ``(h, n)`` the paper's prediction ``ŵ = Σ_s p_s w^s`` (what :class:`~instructmpc.LqMpc`
            uses: certainty equivalence).
        t: step index within the episode.
        context: the (sanitized) context the probabilities were computed from.
    """

    names: tuple[str, ...]
    probabilities: NDArray[np.float64]
    trajectories: NDArray[np.float64]
    mean: NDArray[np.float64]
    t: int
    context: str

    @property
    def horizon(self) -> int:
        """``h``, the number of predicted steps."""
        return int(self.trajectories.shape[1])

    def top(self) -> str:
        """The most probable scenario's name."""
        return self.names[int(np.argmax(self.probabilities))]
