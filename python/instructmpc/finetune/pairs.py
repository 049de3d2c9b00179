"""Preference pairs by the paper's distance rule (§4.1).

Once ``w_{t..T}`` (``T = min(t+k-1, T_end-1)``) is revealed, scenario ``s1`` is preferred to
``s2`` at ``t`` iff ``||w_{t:T} - w^{s1}_{t:T}|| < ||w_{t:T} - w^{s2}_{t:T}||`` (Frobenius norm over
the revealed window; scenario trajectories are truncated to its length ``h``).
"""

from __future__ import annotations

import hashlib
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from typing import Any, Literal

import numpy as np
from numpy.typing import ArrayLike

from ..l2d.errors import InvalidArgumentError
from ..l2d.scenarios import scenario_distances

__all__ = ["PreferencePair", "preference_pairs", "scenario_distances"]

Strategy = Literal["all", "best_vs_rest", "hardest"]


@dataclass(frozen=True)
class PreferencePair:
    """One comparison ``(c_t, s_w, s_l)`` with ``dist_chosen < dist_rejected``."""

    context: str
    chosen: str
    rejected: str
    dist_chosen: float
    dist_rejected: float
    episode: int = 0
    t: int = 0
    meta: dict[str, Any] = field(default_factory=dict)

    @property
    def key(self) -> str:
        """Identity used to de-duplicate pairs across crash/resume."""
        h = hashlib.sha1(self.context.encode("utf-8", "surrogatepass")).hexdigest()[:16]
        return f"{self.episode}:{self.t}:{self.chosen}:{self.rejected}:{h}"

    def to_json(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_json(cls, d: dict[str, Any]) -> PreferencePair:
        return cls(**d)


def preference_pairs(
    context: str,
    window: ArrayLike,
    names: Sequence[str],
    trajectories: ArrayLike,
    *,
    strategy: Strategy = "all",
    probabilities: ArrayLike | None = None,
    max_pairs: int | None = None,
    episode: int = 0,
    t: int = 0,
) -> list[PreferencePair]:
    """Pairs for one revealed window by the distance rule.

    Strategies (all only emit pairs with ``dist_chosen < dist_rejected`` strictly):

    - ``"all"``: every ordered pair ``s1 ≻ s2`` (``S(S-1)/2`` without ties);
    - ``"best_vs_rest"``: the closest scenario against every other one;
    - ``"hardest"``: the closest scenario against the ``max_pairs`` (default 1) scenarios the
      model currently finds most probable among the worse ones (needs ``probabilities``, ``(S,)``).

    ``max_pairs`` caps the number of pairs (for ``all``/``best_vs_rest``: the ones with the largest
    distance gap are kept).
    """
    d = scenario_distances(window, trajectories)
    names = list(names)
    if len(names) != d.shape[0]:
        raise InvalidArgumentError("names", f"expected {d.shape[0]} names, got {len(names)}")
    order = np.argsort(d, kind="stable")
    best = int(order[0])
    cand: list[tuple[int, int]]
    if strategy == "all":
        cand = [(int(i), int(j)) for a, i in enumerate(order) for j in order[a + 1 :] if d[i] < d[j]]
    elif strategy == "best_vs_rest":
        cand = [(best, int(j)) for j in order[1:] if d[best] < d[j]]
    elif strategy == "hardest":
        if probabilities is None:
            raise InvalidArgumentError("probabilities", "strategy 'hardest' needs the model's probabilities")
        p = np.asarray(probabilities, dtype=np.float64)
        if p.shape != d.shape:
            raise InvalidArgumentError("probabilities", f"expected shape {d.shape}, got {p.shape}")
        worse = [int(j) for j in np.argsort(-p, kind="stable") if d[best] < d[j]]
        cand = [(best, j) for j in worse[: (1 if max_pairs is None else max_pairs)]]
    else:
        raise InvalidArgumentError("strategy", f"unknown strategy {strategy!r}")
    if max_pairs is not None and strategy != "hardest":
        if max_pairs < 0:
            raise InvalidArgumentError("max_pairs", f"must be >= 0, got {max_pairs}")
        cand = sorted(cand, key=lambda ij: d[ij[0]] - d[ij[1]])[:max_pairs]
    return [
        PreferencePair(
            context=context,
            chosen=names[i],
            rejected=names[j],
            dist_chosen=float(d[i]),
            dist_rejected=float(d[j]),
            episode=episode,
            t=t,
        )
        for i, j in cand
    ]
