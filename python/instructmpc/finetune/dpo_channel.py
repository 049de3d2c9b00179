"""The DPO engine's loss, and the channel reader's pairs: ``log π(s|x)`` replaced by the channel
score ``log π(x | prompt_s)`` (the direct reader's pairs are ``_Task`` in :mod:`.dpo`). Used by
:func:`~instructmpc.finetune.dpo.dpo_round_modules`."""

from __future__ import annotations

from collections.abc import Sequence
from typing import TYPE_CHECKING, Any, Protocol

import numpy as np

from ..l2d.backend import require_trainable
from ..l2d.core import LanguageToDistribution
from .pairs import PreferencePair

if TYPE_CHECKING:
    from .dpo import DpoSettings

__all__: list[str] = []


class _PairTerms(Protocol):
    """A module's pairs in :func:`dpo_round_modules` (its direct ``_Task`` or a :class:`_ChannelTask`)."""

    def terms(self, rows: list[int]) -> tuple[Any, Any, Any, Any]: ...


def _dpo_loss(task: _PairTerms, rows: list[int], beta: float) -> tuple[Any, Any]:
    """trl's sigmoid DPO loss over the pairs of contexts ``rows``: ``(loss, margins)`` with
    ``margin = β [(log π(w) - log π_ref(w)) - (log π(l) - log π_ref(l))]`` per pair and
    ``loss = mean(-log σ(margin))`` (a 0-d tensor, differentiable)."""
    import torch

    lw, ll, rw, rl = task.terms(rows)
    margin = beta * ((lw - rw) - (ll - rl))
    return -torch.nn.functional.logsigmoid(margin).mean(), margin


class _ChannelTask:
    """One channel module's pairs for :func:`dpo_round_modules`: the same interface as its
    direct ``_Task`` (``contexts``, ``used``, ``order``, ``losses``, ``accs``, :meth:`compute_ref`,
    :meth:`terms`), with ``log π(s|x)`` replaced by the channel score ``log π(x | prompt_s)``.

    A step's contexts are grouped by scenario: each scenario's prompt that a pair of the step
    names is run once (differentiable, through
    :func:`~instructmpc.l2d.channel.prompt_state`), and the contexts that need it are scored after
    it in one batch (:func:`~instructmpc.l2d.channel.text_logprobs`) — the token ids the scorer
    uses (:meth:`~instructmpc.l2d.backend.TrainableBackend.encode_suffix` of ``l2d.suffix``).
    """

    def __init__(
        self,
        l2d: LanguageToDistribution,
        pairs: Sequence[PreferencePair],
        settings: DpoSettings,
        rng: np.random.Generator,
        model: Any,
    ) -> None:
        backend = require_trainable(l2d.backend, "parts")
        idx = rng.permutation(len(pairs))  # as _Task: the same draws for the same round
        if settings.max_pairs is not None:
            idx = idx[: settings.max_pairs]
        self.used = [pairs[i] for i in idx]
        self.contexts = list(dict.fromkeys(p.context for p in self.used))
        cpos = {c: i for i, c in enumerate(self.contexts)}
        sidx = {n: j for j, n in enumerate(l2d.names)}
        #: per context, its pairs as (chosen, rejected) scenario indices
        self.by_ctx: list[list[tuple[int, int]]] = [[] for _ in self.contexts]
        for p in self.used:
            self.by_ctx[cpos[p.context]].append((sidx[p.chosen], sidx[p.rejected]))
        self.prompt_ids = [backend.encode(pr) for pr in l2d.channel_prompts]
        self.text_ids = [backend.encode_suffix(l2d.suffix(c)) for c in self.contexts]
        self.backend = backend
        self.model = model
        self.batch = max(1, int(getattr(backend, "batch_size", 16)))
        self.order: list[int] = []
        self.losses: list[float] = []
        self.accs: list[float] = []
        self.ref: dict[tuple[int, int], float] = {}

    def scores(self, rows: Sequence[int]) -> dict[tuple[int, int], Any]:
        """``{(scenario, context): log π(context | prompt_scenario)}`` for every pair of the
        contexts ``rows`` (0-d tensors, differentiable when gradients are enabled)."""
        from ..l2d.channel import prompt_state, text_logprobs

        need: dict[int, list[int]] = {}
        for r in rows:
            for w, l_ in self.by_ctx[r]:
                for s in (w, l_):
                    if r not in need.setdefault(s, []):
                        need[s].append(r)
        out: dict[tuple[int, int], Any] = {}
        b = self.backend
        for s, ctx_rows in sorted(need.items()):
            state = prompt_state(self.model, self.prompt_ids[s])
            for start in range(0, len(ctx_rows), self.batch):
                chunk = ctx_rows[start : start + self.batch]
                lp = text_logprobs(
                    self.model, state, [self.text_ids[r] for r in chunk], pad_id=b.pad_id, cache_kwarg=b.cache_kwarg
                )
                for i, r in enumerate(chunk):
                    out[(s, r)] = lp[i]
        return out

    def compute_ref(self) -> None:
        """The reference scores of every pair (call without gradients)."""
        rows = list(range(len(self.contexts)))
        self.ref = {key: float(v) for key, v in self.scores(rows).items()}

    def terms(self, rows: list[int]) -> tuple[Any, Any, Any, Any]:
        """Policy (differentiable) and reference scores of the chosen and rejected scenarios of
        the pairs of contexts ``rows``: ``(lw, ll, rw, rl)``, one per pair."""
        import torch

        sc = self.scores(rows)
        keys = [(w, l_, r) for r in rows for w, l_ in self.by_ctx[r]]
        lw = torch.stack([sc[(w, r)] for w, _, r in keys])
        ll = torch.stack([sc[(l_, r)] for _, l_, r in keys])
        rw = torch.tensor([self.ref[(w, r)] for w, _, r in keys])
        rl = torch.tensor([self.ref[(l_, r)] for _, l_, r in keys])
        return lw, ll, rw, rl
