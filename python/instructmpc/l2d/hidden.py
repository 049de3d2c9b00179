"""The L2D's language-model features: the final hidden state at the end of each context's
prompt, cached per ``(backend version, context)`` (:meth:`LanguageToDistribution.hidden_states`
calls this; :mod:`instructmpc.l2d.features` builds the affine head's features on it)."""

from __future__ import annotations

from collections.abc import Sequence
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import NDArray

from ..errors import InvalidArgumentError, ScoringError
from .backend import HiddenStateBackend

if TYPE_CHECKING:
    from .core import LanguageToDistribution

__all__ = ["cached_hidden_states"]


def cached_hidden_states(l2d: LanguageToDistribution, contexts: Sequence[str]) -> NDArray[np.float64]:
    """``(B, d_model)`` float64 hidden states of ``l2d``'s backend for ``contexts`` (sanitized as
    in :meth:`~LanguageToDistribution.probabilities`), through ``l2d``'s cache; the errors of
    :meth:`~LanguageToDistribution.hidden_states`."""
    backend = l2d.backend
    if not isinstance(backend, HiddenStateBackend):
        raise InvalidArgumentError(
            "model",
            f"the backend {type(l2d.backend).__name__} gives no hidden states "
            "(a local Hugging Face model is needed for language-model features)",
        )
    ctx = l2d._check_contexts(contexts)
    version = int(backend.version)
    rows: dict[str, NDArray[np.float64]] = {}
    for c in ctx:
        hit = l2d._hidden_cache.get((version, c)) if l2d.cache_size else None
        if hit is not None:
            l2d._hidden_cache.move_to_end((version, c))
            rows[c] = hit
            l2d.stats["hidden_cache_hits"] += 1
    todo = [c for c in dict.fromkeys(ctx) if c not in rows]
    if todo:
        h = np.asarray(backend.hidden_states(l2d.direct_prefix, [l2d._direct_query(c) for c in todo]), dtype=np.float64)
        if h.ndim != 2 or h.shape[0] != len(todo) or not np.all(np.isfinite(h)):
            raise ScoringError(f"the backend returned an invalid hidden-state array of shape {h.shape}")
        l2d.stats["hidden_computed"] += len(todo)
        for c, row in zip(todo, h, strict=True):
            row.setflags(write=False)  # cached rows are shared: never handed out writable
            rows[c] = row
            if l2d.cache_size:
                l2d._hidden_cache[(version, c)] = row
                if len(l2d._hidden_cache) > l2d.cache_size:
                    l2d._hidden_cache.popitem(last=False)
    if not ctx:  # (0, d_model): the backend knows d_model
        return np.asarray(backend.hidden_states(l2d.direct_prefix, []), dtype=np.float64)
    return np.stack([rows[c] for c in ctx])
