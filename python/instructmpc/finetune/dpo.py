"""DPO fine-tuning of the L2D language model (trl ``DPOTrainer`` + peft LoRA), and adapters.

Heavy imports (torch, trl, peft, datasets) happen inside the functions.
"""

from __future__ import annotations

import json
import os
import shutil
import time
import uuid
import warnings
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from .._durable import fsync_dir, fsync_tree
from ..errors import InvalidArgumentError
from ..l2d.adapters import ADAPTER_META, latest_adapter, load_adapter
from ..l2d.backend import TrainableBackend, backend_identifier, require_trainable
from ..l2d.core import LanguageToDistribution
from .dpo_channel import _ChannelTask, _dpo_loss
from .pairs import PreferencePair

__all__ = [
    "DpoMetrics",
    "DpoSettings",
    "attach_lora",
    "dpo_round",
    "dpo_round_modules",
    "latest_adapter",
    "load_adapter",
    "save_adapter",
]


@dataclass(frozen=True)
class DpoSettings:
    """Settings of one DPO round (trl's pitfalls, ``docs/design.md``, are handled: fp32, no checkpointing, real LR).

    Attributes:
        learning_rate: AdamW learning rate for the LoRA weights.
        beta: DPO temperature.
        max_steps: optimizer steps per round.
        batch_size: pairs per step.
        max_pairs: pairs sampled (without replacement, shuffled across scenarios) from the store
            for one round; ``None`` uses all of them.
        engine: ``"prompt_shared"`` (default): the DPO loss of trl (sigmoid, ``beta``) computed
            by this module, exploiting that every completion is one scenario token — one forward
            per *prompt* scores the chosen and rejected completions of all its pairs, the shared
            prompt prefix is run once per step and its (differentiable) KV cache reused, and the
            reference log-probs come from one no-grad pass at the round's start. About 6x less
            compute than ``"trl"`` (trl's ``DPOTrainer``, two full sequences per pair plus a
            reference forward), which is kept for multi-token candidates and as the reference
            implementation. ``batch_size`` counts pairs for trl and prompts for
            ``prompt_shared``.
        lora_r, lora_alpha, lora_dropout, target_modules: the LoRA adapter.
        seed: shuffling/initialisation seed.
    """

    learning_rate: float = 2e-3
    beta: float = 0.5
    max_steps: int = 24
    batch_size: int = 8
    max_pairs: int | None = 480
    lora_r: int = 8
    lora_alpha: int = 16
    lora_dropout: float = 0.0
    target_modules: tuple[str, ...] = ("q_proj", "k_proj", "v_proj", "o_proj")
    seed: int = 0
    engine: str = "prompt_shared"

    def __post_init__(self) -> None:
        if not (self.learning_rate > 0):
            raise InvalidArgumentError("learning_rate", f"must be > 0, got {self.learning_rate}")
        if not (self.beta > 0):
            raise InvalidArgumentError("beta", f"must be > 0, got {self.beta}")
        if self.engine not in ("prompt_shared", "trl"):
            raise InvalidArgumentError("engine", f"must be 'prompt_shared' or 'trl', got {self.engine!r}")
        for name in ("max_steps", "batch_size", "lora_r"):
            v = getattr(self, name)
            if not isinstance(v, int) or v < 1:
                raise InvalidArgumentError(name, f"must be a positive int, got {v!r}")


@dataclass
class DpoMetrics:
    """What one round did (written next to the adapter)."""

    round: int
    pairs_in_store: int
    pairs_used: int
    steps: int
    seconds: float
    loss_first: float
    loss_last: float
    reward_accuracy_last: float
    settings: dict[str, Any] = field(default_factory=dict)


def attach_lora(backend: TrainableBackend, settings: DpoSettings) -> Any:
    """Wrap ``backend.model`` with a fresh LoRA adapter if it has none; returns the peft model."""
    from peft import LoraConfig, PeftModel, get_peft_model

    model = backend.model
    if isinstance(model, PeftModel):
        # an adapter loaded from disk is frozen (peft saves inference_mode=True): unfreeze it
        for name, param in model.named_parameters():
            if "lora_" in name:
                param.requires_grad_(True)
        return model
    cfg = LoraConfig(
        r=settings.lora_r,
        lora_alpha=settings.lora_alpha,
        lora_dropout=settings.lora_dropout,
        target_modules=list(settings.target_modules),
        bias="none",
        task_type="CAUSAL_LM",
    )
    import torch

    torch.manual_seed(settings.seed)
    peft_model = get_peft_model(model, cfg)
    peft_model.eval()
    backend.model = peft_model
    backend.invalidate()  # a zero-initialised LoRA changes nothing, but be safe
    return peft_model


def dpo_round(
    l2d: LanguageToDistribution,
    pairs: Sequence[PreferencePair],
    settings: DpoSettings = DpoSettings(),
    *,
    round_index: int = 1,
    pairs_in_store: int | None = None,
    workdir: str | os.PathLike[str] | None = None,
) -> DpoMetrics:
    """Fine-tune the L2D model on preference pairs with trl's ``DPOTrainer`` + LoRA, in place.

    The prompt of a pair is ``l2d.prompt(pair.context)``; completions are the scenario
    candidates (``" " + name``) without the EOS token trl appends (it would dominate a one-word
    completion). After training the backend's caches are invalidated. A channel L2D
    (``scoring="channel"``) is trained by the ``prompt_shared`` engine on its own scores (see
    :func:`dpo_round_modules`).

    Raises:
        InvalidArgumentError: no pairs, or an ``l2d`` whose backend has no local model
            (:class:`~instructmpc.l2d.backend.TrainableBackend`; a served L2D trains a local copy).
    """
    if len(pairs) == 0:
        raise InvalidArgumentError("pairs", "a DPO round needs at least one preference pair")
    backend = require_trainable(l2d.backend, "l2d")
    if l2d.scoring == "channel":
        if settings.engine != "prompt_shared":
            raise InvalidArgumentError(
                "engine",
                "trl's DPOTrainer cannot train the channel reader (a pair there is two prompts and one "
                "completion); use engine='prompt_shared'",
            )
        return _dpo_round_shared(l2d, pairs, settings, round_index, pairs_in_store)
    single = all(len(backend.encode(c)) == 1 for c in l2d.candidates)
    if settings.engine == "prompt_shared" and single:
        return _dpo_round_shared(l2d, pairs, settings, round_index, pairs_in_store)
    import tempfile

    import torch
    from datasets import Dataset
    from trl import DPOConfig, DPOTrainer

    tok = backend.tokenizer
    model = attach_lora(backend, settings)
    rng = np.random.default_rng(settings.seed + round_index)
    idx = rng.permutation(len(pairs))
    if settings.max_pairs is not None:
        idx = idx[: settings.max_pairs]
    rows = {
        "prompt": [l2d.prompt(pairs[i].context) for i in idx],
        "chosen": [l2d.candidate(pairs[i].chosen) for i in idx],
        "rejected": [l2d.candidate(pairs[i].rejected) for i in idx],
    }
    ds = Dataset.from_dict(rows)
    eos = tok.eos_token_id
    tmp = tempfile.mkdtemp(prefix="instructmpc-dpo-", dir=None if workdir is None else str(workdir))
    args = DPOConfig(
        output_dir=tmp,
        per_device_train_batch_size=settings.batch_size,
        max_steps=settings.max_steps,
        learning_rate=settings.learning_rate,
        beta=settings.beta,
        bf16=False,
        fp16=False,
        gradient_checkpointing=False,
        logging_steps=1,
        save_strategy="no",
        report_to=[],
        seed=settings.seed + round_index,
        lr_scheduler_type="constant",
        warmup_steps=0,
        use_cpu=True,
        dataloader_num_workers=0,
        disable_tqdm=True,
        max_length=None,
    )
    if tok.pad_token is None:
        tok.pad_token = tok.eos_token
    t0 = time.perf_counter()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        trainer = DPOTrainer(model=model, args=args, train_dataset=ds, processing_class=tok)

        def strip_eos(ex: dict[str, Any]) -> dict[str, Any]:
            for key in ("chosen_ids", "rejected_ids"):
                ids = list(ex[key])
                if len(ids) > 1 and ids[-1] == eos:
                    ids = ids[:-1]
                ex[key] = ids
            return ex

        trainer.train_dataset = trainer.train_dataset.map(strip_eos)  # type: ignore[union-attr]
        model.train()
        trainer.train()
    model.eval()
    seconds = time.perf_counter() - t0
    logs = [h for h in trainer.state.log_history if "loss" in h]
    acc_key = next((k for k in ("rewards/accuracies", "train/rewards/accuracies") if logs and k in logs[-1]), None)
    shutil.rmtree(tmp, ignore_errors=True)
    backend.invalidate()
    l2d.clear_cache()
    torch.set_grad_enabled(True)
    return DpoMetrics(
        round=round_index,
        pairs_in_store=len(pairs) if pairs_in_store is None else pairs_in_store,
        pairs_used=len(idx),
        steps=int(trainer.state.global_step),
        seconds=seconds,
        loss_first=float(logs[0]["loss"]) if logs else float("nan"),
        loss_last=float(logs[-1]["loss"]) if logs else float("nan"),
        reward_accuracy_last=float(logs[-1][acc_key]) if acc_key else float("nan"),
        settings={k: (list(v) if isinstance(v, tuple) else v) for k, v in asdict(settings).items()},
    )


def _dpo_round_shared(
    l2d: LanguageToDistribution,
    pairs: Sequence[PreferencePair],
    settings: DpoSettings,
    round_index: int,
    pairs_in_store: int | None,
) -> DpoMetrics:
    """DPO with single-token completions for one module; see :func:`dpo_round_modules`."""
    return dpo_round_modules([(l2d, pairs)], settings, round_index=round_index, pairs_in_store=[pairs_in_store])[0]


def dpo_round_modules(
    parts: Sequence[tuple[LanguageToDistribution, Sequence[PreferencePair]]],
    settings: DpoSettings = DpoSettings(),
    *,
    round_index: int = 1,
    pairs_in_store: Sequence[int | None] | None = None,
) -> list[DpoMetrics]:
    """One DPO round over several L2D modules that share one model and one LoRA adapter.

    ``parts`` is ``[(module, pairs), ...]``; every direct module's candidates must be single
    tokens (the ``prompt_shared`` engine of :class:`DpoSettings`); channel modules
    (``scoring="channel"``) may have any names, and the two kinds may be mixed. The optimizer steps go round-robin over
    the modules (``settings.max_steps`` steps per module, one AdamW state), so no module's
    training comes last and overwrites the others' (training them one after the other on the
    shared adapter does: the later module's prompts pull the weights its way).

    Loss per pair: ``-log σ(β [(log π(w|x) - log π_ref(w|x)) - (log π(l|x) - log π_ref(l|x))])``,
    the reference being the policy at the start of the round. Token ids are exactly those the
    scorer uses (prefix and suffix encoded separately), so training and scoring agree. For a
    channel module ``log π(s|x)`` is replaced by its channel score ``log π(x | prompt_s)``: the
    softmax's normaliser and the prior are the same for ``s_w`` and ``s_l`` and cancel in the
    margin, so the loss trains ``score_{s_w} - score_{s_l}`` (:class:`_ChannelTask`).

    Returns one :class:`DpoMetrics` per part, in order.

    Raises:
        InvalidArgumentError: no parts, a part without pairs, modules with different backends,
            or a backend without a local model (:class:`~instructmpc.l2d.backend.TrainableBackend`).
    """
    import torch

    if not parts:
        raise InvalidArgumentError("parts", "a DPO round needs at least one (module, pairs) part")
    shared = parts[0][0].backend
    if any(m.backend is not shared for m, _ in parts):
        raise InvalidArgumentError("parts", "all modules of one round must share one backend")
    if any(len(ps) == 0 for _, ps in parts):
        raise InvalidArgumentError("parts", "every part needs at least one preference pair")
    backend = require_trainable(shared, "parts")
    model = attach_lora(backend, settings)
    torch.manual_seed(settings.seed + round_index)
    rng = np.random.default_rng(settings.seed + round_index)

    class _Task:
        """One module's prompts, pairs and reference log-probs."""

        def __init__(self, l2d: LanguageToDistribution, pairs: Sequence[PreferencePair]) -> None:
            idx = rng.permutation(len(pairs))
            if settings.max_pairs is not None:
                idx = idx[: settings.max_pairs]
            self.used = [pairs[i] for i in idx]
            self.contexts = list(dict.fromkeys(p.context for p in self.used))
            cpos = {c: i for i, c in enumerate(self.contexts)}
            cand = {n: backend.encode(l2d.candidate(n))[0] for n in l2d.names}
            self.by_ctx: list[list[tuple[int, int]]] = [[] for _ in self.contexts]
            for p in self.used:
                self.by_ctx[cpos[p.context]].append((cand[p.chosen], cand[p.rejected]))
            self.prefix_ids = backend.encode(l2d.prefix)
            self.suffix_ids = [backend.encode_suffix(l2d.suffix(c)) for c in self.contexts]
            self.order: list[int] = []
            self.losses: list[float] = []
            self.accs: list[float] = []
            self.ref: Any = None

        def last_logprobs(self, rows: list[int]) -> Any:
            """(len(rows), V) log-softmax at the end of prompts ``rows`` (differentiable)."""
            seqs = [self.suffix_ids[r] for r in rows]
            n_pre = len(self.prefix_ids)
            b, width = len(seqs), max(len(s) for s in seqs)
            kwargs: dict[str, Any] = {"logits_to_keep": 1}
            if n_pre:  # the shared prefix once per step, its cache expanded to the batch
                kwargs[backend.cache_kwarg] = backend.prefix_cache(self.prefix_ids, b)
                kwargs["use_cache"] = True
            ids = torch.full((b, width), backend.pad_id, dtype=torch.long)
            mask = torch.zeros((b, n_pre + width), dtype=torch.long)
            mask[:, :n_pre] = 1
            pos = torch.zeros((b, width), dtype=torch.long)
            for i, sq in enumerate(seqs):
                pad = width - len(sq)
                ids[i, pad:] = torch.tensor(sq, dtype=torch.long)
                mask[i, n_pre + pad :] = 1
                pos[i, pad:] = torch.arange(len(sq)) + n_pre
            out = model(input_ids=ids, attention_mask=mask, position_ids=pos, **kwargs)
            return torch.log_softmax(out.logits[:, -1].float(), dim=-1)

        def pair_terms(self, rows: list[int], lp: Any) -> tuple[Any, Any]:
            r_idx, w_tok, l_tok = [], [], []
            for j, r in enumerate(rows):
                for w, l_ in self.by_ctx[r]:
                    r_idx.append(j)
                    w_tok.append(w)
                    l_tok.append(l_)
            ri = torch.tensor(r_idx)
            return lp[ri, torch.tensor(w_tok)], lp[ri, torch.tensor(l_tok)]

        def compute_ref(self) -> None:
            """The reference log-probs of every context (call without gradients)."""
            chunks = []
            for start in range(0, len(self.contexts), 16):
                chunks.append(self.last_logprobs(list(range(start, min(start + 16, len(self.contexts))))))
            self.ref = torch.cat(chunks)

        def terms(self, rows: list[int]) -> tuple[Any, Any, Any, Any]:
            """Policy (differentiable) and reference log-probs of the chosen and rejected
            scenarios of the pairs of contexts ``rows``: ``(lw, ll, rw, rl)``, one per pair."""
            lw, ll = self.pair_terms(rows, self.last_logprobs(rows))
            rw, rl = self.pair_terms(rows, self.ref[torch.tensor(rows)])
            return lw, ll, rw, rl

    tasks: list[_Task | _ChannelTask] = [
        _ChannelTask(m, ps, settings, rng, model) if m.scoring == "channel" else _Task(m, ps) for m, ps in parts
    ]
    t0 = time.perf_counter()
    model.eval()
    with torch.no_grad():  # reference log-probs: the policy at the start of the round
        for task in tasks:
            task.compute_ref()
    params = [p for p in model.parameters() if p.requires_grad]
    opt = torch.optim.AdamW(params, lr=settings.learning_rate, weight_decay=0.0)
    model.train()
    for step in range(settings.max_steps * len(tasks)):
        task = tasks[step % len(tasks)]
        if not task.order:
            task.order = list(rng.permutation(len(task.contexts)))
        rows = [int(task.order.pop()) for _ in range(min(settings.batch_size, len(task.order)))]
        loss, margin = _dpo_loss(task, rows, settings.beta)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        task.losses.append(float(loss.detach()))
        task.accs.append(float((margin.detach() > 0).float().mean()))
    model.eval()
    seconds = time.perf_counter() - t0
    backend.invalidate()
    for m, _ in parts:
        m.clear_cache()
    stored = list(pairs_in_store) if pairs_in_store is not None else [None] * len(parts)
    conf = {k: (list(v) if isinstance(v, tuple) else v) for k, v in asdict(settings).items()}
    return [
        DpoMetrics(
            round=round_index,
            pairs_in_store=len(ps) if n is None else n,
            pairs_used=len(task.used),
            steps=len(task.losses),
            seconds=seconds / len(tasks),
            loss_first=task.losses[0],
            loss_last=float(np.mean(task.losses[-3:])),
            reward_accuracy_last=float(np.mean(task.accs[-3:])),
            settings=conf,
        )
        for (_, ps), task, n in zip(parts, tasks, stored, strict=True)
    ]


def save_adapter(backend: TrainableBackend, directory: str | os.PathLike[str], metadata: dict[str, Any]) -> Path:
    """Write the LoRA adapter of ``backend.model`` to ``directory`` atomically.

    The adapter and ``instructmpc_adapter.json`` (``metadata``: dataset size, metrics, ...) are
    written to a temporary sibling directory, fsynced, then renamed to ``directory``: a crash
    leaves either no adapter or a complete one.
    """
    from peft import PeftModel

    model = backend.model
    if not isinstance(model, PeftModel):
        raise InvalidArgumentError("backend", "the model has no LoRA adapter to save (run a DPO round first)")
    target = Path(directory)
    target.parent.mkdir(parents=True, exist_ok=True)
    tmp = target.parent / f".{target.name}.tmp-{os.getpid()}-{uuid.uuid4().hex[:8]}"
    try:
        model.save_pretrained(str(tmp))
        meta = {"format": "instructmpc.adapter/1", "base_model": backend_identifier(backend), **metadata}
        with open(tmp / ADAPTER_META, "w", encoding="utf-8") as fh:
            json.dump(meta, fh, indent=2, default=float)
        fsync_tree(tmp)
        if target.exists():  # replace: move the old one aside first (rename is atomic per step)
            old = target.parent / f".{target.name}.old-{uuid.uuid4().hex[:8]}"
            os.rename(target, old)
            os.rename(tmp, target)
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.rename(tmp, target)
        fsync_dir(target.parent)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)
    return target
