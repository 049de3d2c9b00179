"""DPO rounds of the closed loop: which pairs a round uses, and where it runs.

A round fine-tunes every module with pairs on the pairs chosen by :func:`select_pairs` (the
whole store, or its ``replay`` most recent pairs; optionally class-balanced over the chosen
scenario), the reference model being the model at the round's start (the DPO engines of
:mod:`instructmpc.finetune.dpo`). The new adapter is written atomically to
``run_dir/adapters/round-NNNN``. With ``validation`` a fixed share of the store's distinct texts
never trains, and a round that lowers the preference accuracy on them is rejected
(:mod:`.round_check`).

- ``inline``: the round runs inside :meth:`InstructMPC.observe`, so the experiment is
  deterministic (the next ``act`` uses the new adapter).
- ``background``: a worker thread trains a *copy* of the model while ``act`` keeps answering with
  the previous adapter; when the round is finished, the next ``act`` loads the new adapter (a
  LoRA weight swap, about one scoring call's time) and drops the cached probabilities.
"""

from __future__ import annotations

import copy
import threading
import time
from collections.abc import Sequence
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np

from ..finetune.dpo import DpoSettings
from ..finetune.pairs import PreferencePair
from .round_check import RoundCheck, preference_accuracy, split_heldout

__all__ = ["BackgroundTrainer", "RoundResult", "recent_windows", "run_round", "select_pairs"]


def select_pairs(
    pairs: Sequence[PreferencePair],
    *,
    replay: int | None,
    balance: bool,
    limit: int | None,
    seed: int,
    per_text: int | None = None,
) -> list[PreferencePair]:
    """The pairs one round trains on.

    Args:
        pairs: the store, oldest first.
        per_text: keep, of each distinct text, only the pairs of its ``per_text`` most recent
            windows (by episode, then step), so that a text that repeats does not drown the rest
            (:mod:`.repeats`; ``None``: every pair). Applied first.
        replay: keep only the ``replay`` most recent pairs (``None``: all).
        balance: draw round-robin over the chosen scenario so that a frequent class (``calm``)
            cannot drown the rare ones: every class contributes equally until it runs out.
        limit: at most this many pairs (``None``: no cap).
        seed: shuffling seed.
    """
    pool = list(pairs) if per_text is None else recent_windows(pairs, per_text)
    pool = pool[-replay:] if replay else pool
    rng = np.random.default_rng(seed)
    if not balance:
        idx = rng.permutation(len(pool))
        chosen = [pool[i] for i in idx]
        return chosen[:limit] if limit is not None else chosen
    by_class: dict[str, list[PreferencePair]] = {}
    for p in pool:
        by_class.setdefault(p.chosen, []).append(p)
    queues = [[cls_pairs[i] for i in rng.permutation(len(cls_pairs))] for _, cls_pairs in sorted(by_class.items())]
    out: list[PreferencePair] = []
    cap = len(pool) if limit is None else min(limit, len(pool))
    while len(out) < cap:
        for q in queues:
            if q and len(out) < cap:
                out.append(q.pop())
    order = rng.permutation(len(out))  # shuffle across classes (no runs of one class; docs/design.md, DPO)
    return [out[i] for i in order]


def recent_windows(pairs: Sequence[PreferencePair], n: int) -> list[PreferencePair]:
    """The pairs of each text's ``n`` most recent windows ``(episode, t)``, in store order."""
    windows: dict[str, set[tuple[int, int]]] = {}
    for p in pairs:
        windows.setdefault(p.context, set()).add((p.episode, p.t))
    keep = {c: set(sorted(w)[-n:]) for c, w in windows.items()}
    return [p for p in pairs if (p.episode, p.t) in keep[p.context]]


class RoundResult:
    """What one round produced: its index, per-module metrics, the adapter directory and the
    round's validation (``None`` without held-out texts)."""

    def __init__(
        self,
        round_index: int,
        metrics: dict[str, Any],
        adapter: Path | None,
        seconds: float,
        check: RoundCheck | None = None,
    ) -> None:
        self.round_index = round_index
        self.metrics = metrics
        self.adapter = adapter
        self.seconds = seconds
        self.check = check


def run_round(
    modules: dict[str, Any],
    stores: dict[str, Any],
    settings: DpoSettings,
    *,
    round_index: int,
    replay: int | None,
    balance: bool,
    adapter_dir: Path | None,
    pairs_total: int,
    per_text: int | None = None,
    counted_pairs: int | None = None,
    validation: float | None = None,
    tolerance: float = 0.0,
) -> RoundResult:
    """Train every module that has pairs (in place, on the modules' shared backend), validate the
    round on the held-out texts (``validation``: :mod:`.round_check`; a rejected round's weights
    go back to the previous ones), then save the adapter to ``adapter_dir`` (if given). Returns
    the round's result."""
    from ..finetune.dpo import attach_lora, dpo_round, dpo_round_modules, save_adapter

    t0 = time.perf_counter()
    metrics: dict[str, Any] = {}
    split = {name: split_heldout(stores[name].pairs(), validation) for name in modules}
    if not any(train for train, _ in split.values()):  # too few texts to hold any out
        split = {name: (stores[name].pairs(), []) for name in modules}
    parts = []
    for name, module in modules.items():
        chosen = select_pairs(
            split[name][0],
            replay=replay,
            balance=balance,
            limit=settings.max_pairs,
            seed=settings.seed + round_index,
            per_text=per_text,
        )
        if chosen:
            parts.append((name, module, chosen))
    backend = parts[0][1].backend if parts else None
    held = {name: h for name, (_, h) in split.items() if h}
    before = preference_accuracy(modules, held) if held and parts else None
    snapshot = None
    if before is not None and backend is not None:
        model = attach_lora(backend, settings)  # what training attaches too (a fresh LoRA is zero)
        snapshot = {n: q.detach().clone() for n, q in model.named_parameters() if "lora_" in n}
    single = all(len(m.backend.encode(c)) == 1 for _, m, _ in parts for c in m.candidates) if parts else False
    if len(parts) > 1 and settings.engine == "prompt_shared" and single:
        # one round over all modules, steps interleaved: no module's training comes last
        res = dpo_round_modules(
            [(m, ps) for _, m, ps in parts], settings, round_index=round_index,
            pairs_in_store=[len(stores[name]) for name, _, _ in parts],
        )  # fmt: skip
        metrics = {name: asdict(r) for (name, _, _), r in zip(parts, res, strict=True)}
    else:
        for name, module, chosen in parts:
            m = dpo_round(module, chosen, settings, round_index=round_index, pairs_in_store=len(stores[name]))
            metrics[name or "l2d"] = asdict(m)
    check = None
    if before is not None and snapshot is not None:  # snapshot: there was something to validate
        after = preference_accuracy(modules, held)  # the same held-out pairs: not None
        after_acc = before[0] if after is None else after[0]
        check = RoundCheck(before[0], after_acc, before[1], tolerance, after_acc < before[0] - tolerance)
        if check.rejected:
            _restore_lora(backend, snapshot, modules)
    seconds = time.perf_counter() - t0
    path = None
    if adapter_dir is not None and backend is not None:
        meta = {
            "round": round_index, "pairs_in_store": pairs_total, "counted_pairs": counted_pairs,
            "seconds": seconds, "metrics": metrics, "validation": None if check is None else check.as_json(),
        }  # fmt: skip
        path = save_adapter(backend, adapter_dir, meta)
    return RoundResult(round_index, metrics, path, seconds, check)


def _restore_lora(backend: Any, snapshot: dict[str, Any], modules: dict[str, Any]) -> None:
    """Put the LoRA weights of ``snapshot`` back into ``backend.model`` (a rejected round)."""
    import torch

    with torch.no_grad():
        for n, q in backend.model.named_parameters():
            if n in snapshot:
                q.copy_(snapshot[n])
    backend.invalidate()
    for m in modules.values():
        m.clear_cache()


def _training_copy(modules: dict[str, Any]) -> dict[str, Any]:
    """Shallow copies of the modules sharing one deep copy of their backend's model."""
    src = next(iter(modules.values())).backend
    backend = copy.copy(src)
    backend.model = copy.deepcopy(src.model)
    backend.invalidate()
    return {name: m.with_backend(backend) for name, m in modules.items()}


class BackgroundTrainer:
    """Runs one round at a time in a daemon thread on a copy of the model."""

    def __init__(self) -> None:
        self._thread: threading.Thread | None = None
        self._result: RoundResult | None = None
        self._error: BaseException | None = None
        self._lock = threading.Lock()

    @property
    def busy(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    def start(self, modules: dict[str, Any], stores: dict[str, Any], settings: DpoSettings, **kw: Any) -> None:
        """Start a round (the stores' pairs are snapshotted now)."""
        frozen = {name: _Snapshot(s.pairs()) for name, s in stores.items()}

        def work() -> None:
            try:
                # the copy is made here, not in the caller, so that act() is not held up; the
                # live model only runs forward passes while a round is in progress (read-only)
                res = run_round(_training_copy(modules), frozen, settings, **kw)
                with self._lock:
                    self._result = res
            except BaseException as exc:
                with self._lock:
                    self._error = exc

        self._thread = threading.Thread(target=work, name=f"instructmpc-dpo-round-{kw.get('round_index')}", daemon=True)
        self._thread.start()

    def poll(self) -> tuple[RoundResult | None, BaseException | None]:
        """The finished round's result or error (each returned once), else ``(None, None)``."""
        with self._lock:
            res, err = self._result, self._error
            self._result = self._error = None
        return res, err

    def join(self, timeout: float | None = None) -> None:
        if self._thread is not None:
            self._thread.join(timeout)


class _Snapshot:
    """A frozen list of pairs with the store interface :func:`run_round` uses."""

    def __init__(self, pairs: list[PreferencePair]) -> None:
        self._pairs = pairs

    def pairs(self) -> list[PreferencePair]:
        return list(self._pairs)

    def __len__(self) -> int:
        return len(self._pairs)
