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

from ..l2d.errors import InvalidArgumentError, ModelLoadError
from .pairs import PreferencePair

__all__ = ["DpoSettings", "DpoMetrics", "attach_lora", "dpo_round", "save_adapter", "load_adapter", "latest_adapter"]

ADAPTER_META = "instructmpc_adapter.json"


@dataclass(frozen=True)
class DpoSettings:
    """Settings of one DPO round (DESIGN §4 pitfalls are handled: fp32, no checkpointing, real LR).

    Attributes:
        learning_rate: AdamW learning rate for the LoRA weights.
        beta: DPO temperature.
        max_steps: optimizer steps per round.
        batch_size: pairs per step.
        max_pairs: pairs sampled (without replacement, shuffled across scenarios) from the store
            for one round; ``None`` uses all of them.
        lora_r, lora_alpha, lora_dropout, target_modules: the LoRA adapter.
        seed: shuffling/initialisation seed.
    """

    learning_rate: float = 5e-4
    beta: float = 0.1
    max_steps: int = 30
    batch_size: int = 8
    max_pairs: int | None = 480
    lora_r: int = 8
    lora_alpha: int = 16
    lora_dropout: float = 0.0
    target_modules: tuple[str, ...] = ("q_proj", "k_proj", "v_proj", "o_proj")
    seed: int = 0

    def __post_init__(self) -> None:
        if not (self.learning_rate > 0):
            raise InvalidArgumentError("learning_rate", f"must be > 0, got {self.learning_rate}")
        if not (self.beta > 0):
            raise InvalidArgumentError("beta", f"must be > 0, got {self.beta}")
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


def attach_lora(backend: Any, settings: DpoSettings) -> Any:
    """Wrap ``backend.model`` with a fresh LoRA adapter if it has none; returns the peft model."""
    from peft import LoraConfig, PeftModel, get_peft_model

    model = backend.model
    if isinstance(model, PeftModel):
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
    l2d: Any,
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
    completion). After training the backend's caches are invalidated.
    """
    if len(pairs) == 0:
        raise InvalidArgumentError("pairs", "a DPO round needs at least one preference pair")
    import tempfile

    import torch
    from datasets import Dataset
    from trl import DPOConfig, DPOTrainer

    backend = l2d.backend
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

        trainer.train_dataset = trainer.train_dataset.map(strip_eos)
        model.train()
        trainer.train()
    model.eval()
    seconds = time.perf_counter() - t0
    logs = [h for h in trainer.state.log_history if "loss" in h]
    acc_key = next((k for k in ("rewards/accuracies", "train/rewards/accuracies") if logs and k in logs[-1]), None)
    shutil.rmtree(tmp, ignore_errors=True)
    backend.invalidate()
    if hasattr(l2d, "clear_cache"):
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


def _fsync_tree(root: Path) -> None:
    for dirpath, _dirs, files in os.walk(root):
        for f in files:
            with open(Path(dirpath) / f, "rb") as fh:
                os.fsync(fh.fileno())
    fd = os.open(root, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def save_adapter(backend: Any, directory: str | os.PathLike[str], metadata: dict[str, Any]) -> Path:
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
        meta = {"format": "instructmpc.adapter/1", "base_model": getattr(backend, "identifier", None), **metadata}
        with open(tmp / ADAPTER_META, "w", encoding="utf-8") as fh:
            json.dump(meta, fh, indent=2, default=float)
        _fsync_tree(tmp)
        if target.exists():  # replace: move the old one aside first (rename is atomic per step)
            old = target.parent / f".{target.name}.old-{uuid.uuid4().hex[:8]}"
            os.rename(target, old)
            os.rename(tmp, target)
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.rename(tmp, target)
        fd = os.open(target.parent, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)
    return target


def load_adapter(backend: Any, directory: str | os.PathLike[str]) -> dict[str, Any]:
    """Load a LoRA adapter written by :func:`save_adapter` into ``backend`` (replacing any).

    Returns the adapter's metadata. Raises :class:`ModelLoadError` naming the path if the
    directory is not a complete adapter.
    """
    from peft import LoraConfig, PeftModel, get_peft_model, set_peft_model_state_dict
    from safetensors.torch import load_file

    path = Path(directory)
    weights = path / "adapter_model.safetensors"
    if not (path / "adapter_config.json").is_file() or not weights.is_file():
        raise ModelLoadError(str(path), "not a complete LoRA adapter directory")
    try:
        cfg = LoraConfig.from_pretrained(str(path))
        model = backend.model
        if isinstance(model, PeftModel):
            model = model.unload()  # drop the current adapter, keep the base weights
        peft_model = get_peft_model(model, cfg)
        state = load_file(str(weights))
        res = set_peft_model_state_dict(peft_model, state)
        unexpected = getattr(res, "unexpected_keys", [])
        if unexpected:
            raise ModelLoadError(str(path), f"unexpected adapter keys {unexpected[:3]}")
    except ModelLoadError:
        raise
    except Exception as exc:
        raise ModelLoadError(str(path), f"{type(exc).__name__}: {exc}") from exc
    peft_model.eval()
    backend.model = peft_model
    backend.invalidate()
    meta_path = path / ADAPTER_META
    return json.loads(meta_path.read_text()) if meta_path.exists() else {}


def latest_adapter(root: str | os.PathLike[str]) -> Path | None:
    """The complete adapter directory ``round-NNNN`` with the highest round under ``root``."""
    r = Path(root)
    if not r.is_dir():
        return None
    done = sorted(p for p in r.glob("round-*") if (p / ADAPTER_META).is_file())
    return done[-1] if done else None
