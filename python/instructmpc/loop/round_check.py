"""Rounds that do not lose what they learned: each DPO round is validated on store texts it never
trained on, and a round that makes them worse is rejected.

- **Held-out texts.** A distinct text is held out of every round when the hash of its text falls
  in the first ``validation`` fraction (:func:`is_heldout`: a fixed split, the same in every round
  and after a resume, so a held-out text never trains). Its pairs stay in the store.
- **The measure.** Preference accuracy on the held-out pairs: the fraction of pairs
  ``(c, s_w, s_l)`` whose module gives ``p(s_w|c) > p(s_l|c)`` (a tie counts ½), pooled over the
  modules, on the held-out texts of the most recent ``max_contexts`` windows. It is the
  quantity DPO moves (the sign of its margin), on texts the round did not see.
- **The decision.** Measured before the round (the adapter in force) and after it; if after <
  before − ``tolerance`` the round is *rejected*: the LoRA weights go back to what they were before
  the round, and the round's adapter directory holds those weights, so a resumed run loads the
  adapter in force. A rejected round counts toward ``rounds`` (the budget counts rounds run).
"""

from __future__ import annotations

import hashlib
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

from ..finetune.pairs import PreferencePair

__all__ = ["RoundCheck", "is_heldout", "preference_accuracy", "split_heldout"]


def is_heldout(context: str, fraction: float) -> bool:
    """Whether ``context`` is a held-out text for a validation ``fraction`` in ``[0, 1)``."""
    digest = hashlib.sha1(context.encode("utf-8", "surrogatepass")).digest()
    return int.from_bytes(digest[:8], "big") / 2**64 < fraction


def split_heldout(
    pairs: Sequence[PreferencePair], fraction: float | None
) -> tuple[list[PreferencePair], list[PreferencePair]]:
    """``(train, held_out)`` of ``pairs`` by text (``fraction=None``: nothing held out)."""
    if not fraction:
        return list(pairs), []
    train: list[PreferencePair] = []
    held: list[PreferencePair] = []
    for p in pairs:
        (held if is_heldout(p.context, fraction) else train).append(p)
    return train, held


def preference_accuracy(
    modules: Mapping[str, Any], pairs: Mapping[str, Sequence[PreferencePair]], max_contexts: int = 200
) -> tuple[float, int] | None:
    """Pooled preference accuracy of ``modules`` (``{name: LanguageToDistribution}``) on their
    held-out ``pairs`` (``{name: pairs}``, oldest first): ``(accuracy, pairs measured)``, or
    ``None`` when there is no held-out pair. Each module scores the distinct texts of its
    ``max_contexts`` most recent held-out pairs' texts once."""
    hits, n = 0.0, 0
    for name, ps in pairs.items():
        if not ps:
            continue
        module = modules[name]
        contexts = list(dict.fromkeys(p.context for p in reversed(ps)))[:max_contexts]
        row = {c: i for i, c in enumerate(contexts)}
        probs = np.asarray(module.probabilities(contexts), dtype=np.float64).reshape(len(contexts), -1)
        col = {s: j for j, s in enumerate(module.names)}
        for p in ps:
            i = row.get(p.context)
            if i is None:
                continue
            pw, pl = probs[i, col[p.chosen]], probs[i, col[p.rejected]]
            hits += 1.0 if pw > pl else 0.5 if pw == pl else 0.0
            n += 1
    return (hits / n, n) if n else None


@dataclass(frozen=True)
class RoundCheck:
    """One round's validation: the held-out measure before and after, and the decision."""

    before: float
    after: float
    pairs: int
    tolerance: float
    rejected: bool

    def as_json(self) -> dict[str, Any]:
        """As the round's metadata records it."""
        return asdict(self)
