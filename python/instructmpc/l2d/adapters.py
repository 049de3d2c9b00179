"""LoRA adapters on the scoring side: load a finished round's adapter where scoring happens.

Training and writing adapters is :mod:`instructmpc.finetune`'s job (:func:`~instructmpc.finetune.dpo.save_adapter`);
this module reads them back (the local model, or a served model through
:func:`instructmpc.l2d.served.push_adapter`), so the loop installs an adapter through the L2D and
``l2d`` never imports ``finetune``.
"""

from __future__ import annotations

import json
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any, Literal

from ..errors import InvalidArgumentError, ModelLoadError
from .backend import BackendHolder, TrainableBackend, is_served

__all__ = ["ADAPTER_META", "install_adapter", "latest_adapter", "load_adapter"]

#: The metadata file every complete adapter directory holds (written last, before the rename).
ADAPTER_META = "instructmpc_adapter.json"


def load_adapter(backend: TrainableBackend, directory: str | os.PathLike[str]) -> dict[str, Any]:
    """Load a LoRA adapter written by :func:`~instructmpc.finetune.dpo.save_adapter` into
    ``backend``'s local model (replacing any).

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


def install_adapter(
    l2ds: Sequence[BackendHolder],
    adapter_dir: str | os.PathLike[str],
    *,
    train_backend: TrainableBackend | None = None,
) -> Literal["local", "served"]:
    """Make every L2D in ``l2ds`` score with the adapter in ``adapter_dir``.

    The L2Ds share one backend (the modules of one loop, and their joint). A local backend loads
    the adapter once. A served backend needs ``train_backend``, the local copy the round trained:
    the adapter is loaded into it (it holds the tuned weights) and put on the server
    (:func:`~instructmpc.l2d.served.push_adapter`); when the server cannot take it, every L2D
    switches to ``train_backend`` and scores locally from then on.

    Returns:
        ``"served"`` if scoring stays on the server, ``"local"`` otherwise.

    Raises:
        InvalidArgumentError: ``l2ds`` empty, or a served backend without ``train_backend``.
        ModelLoadError: ``adapter_dir`` is not a complete adapter.
    """
    if not l2ds:
        raise InvalidArgumentError("l2ds", "needs at least one L2D")
    first = l2ds[0]
    if not is_served(first.backend):
        load_adapter(first.backend, adapter_dir)
        return "local"
    if train_backend is None:
        raise InvalidArgumentError("train_backend", "a served L2D needs the local copy the round trained")
    from .served import push_adapter

    load_adapter(train_backend, adapter_dir)  # the local copy holds the tuned weights
    where = push_adapter(first, adapter_dir, train_backend)
    if where == "local":  # the server cannot take it: every L2D scores locally from now on
        for m in l2ds:
            m.backend = train_backend
    return "served" if where == "served" else "local"
