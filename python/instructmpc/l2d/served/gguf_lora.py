"""Convert a peft LoRA adapter (as :func:`instructmpc.finetune.dpo.save_adapter` writes it) to
the GGUF LoRA format that llama.cpp and llama-cpp-python load (``--lora`` / ``--lora_path``).

The format is the one of llama.cpp's ``convert_lora_to_gguf.py``: metadata
``general.type = "adapter"``, ``adapter.type = "lora"``, ``adapter.lora.alpha``,
``general.architecture``; per adapted matrix ``W`` (GGUF name, e.g. ``blk.3.attn_q.weight``)
two tensors ``<name>.lora_a`` (peft's ``lora_A``, ``(r, in)``) and ``<name>.lora_b`` (peft's
``lora_B``, ``(out, r)``), float32. llama.cpp applies ``W x + (alpha / r) B A x``, as peft does.

LLaMA-family GGUFs store the query and key projections with their rows permuted (the rotary
embedding's pairs interleaved the other way than in Hugging Face checkpoints); ``lora_B`` of
``q_proj``/``k_proj`` gets the same row permutation, so ``B A`` lines up with the GGUF's ``W``.
rsLoRA (``alpha / sqrt(r)``) is folded into the stored alpha.

Only numpy, safetensors and the ``gguf`` package are needed (no torch).
"""

from __future__ import annotations

import json
import math
import os
import re
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from ..._durable import publish, temp_sibling
from ...errors import ModelLoadError

__all__ = ["SUPPORTED_ARCHITECTURES", "base_hparams", "convert_lora_to_gguf"]

#: Hugging Face architecture -> (GGUF architecture, whether q/k rows are permuted in the GGUF).
SUPPORTED_ARCHITECTURES: dict[str, tuple[str, bool]] = {
    "LlamaForCausalLM": ("llama", True),
    "MistralForCausalLM": ("llama", True),
    "Qwen2ForCausalLM": ("qwen2", False),
}
_MODULES = {
    "q_proj": "attn_q",
    "k_proj": "attn_k",
    "v_proj": "attn_v",
    "o_proj": "attn_output",
    "gate_proj": "ffn_gate",
    "up_proj": "ffn_up",
    "down_proj": "ffn_down",
}
_KEY = re.compile(r"(?:^|\.)layers\.(\d+)\.(?:self_attn|mlp)\.(\w+)\.lora_([AB])(?:\.default)?\.weight$")


def base_hparams(base: str | os.PathLike[str]) -> dict[str, Any]:
    """``architecture``, ``num_attention_heads``, ``num_key_value_heads`` of a base model.

    Args:
        base: a Hugging Face checkpoint directory (its ``config.json``), a ``config.json``
            file, or a ``.gguf`` model file (its metadata).

    Raises:
        ModelLoadError: the file is missing, unreadable, or lacks these fields.
    """
    path = Path(base)
    if path.suffix == ".gguf":
        try:
            from gguf import GGUFReader

            fields = GGUFReader(str(path)).fields
            arch = str(fields["general.architecture"].contents())
            heads = int(fields[f"{arch}.attention.head_count"].contents())
            kv_field = fields.get(f"{arch}.attention.head_count_kv")
            kv = int(kv_field.contents()) if kv_field is not None else heads
        except Exception as exc:  # gguf raises KeyError/ValueError/OSError for bad files
            raise ModelLoadError(str(path), f"cannot read the GGUF's metadata ({type(exc).__name__}: {exc})") from exc
        hf = {"llama": "LlamaForCausalLM", "qwen2": "Qwen2ForCausalLM"}.get(arch)
        if hf is None:
            raise ModelLoadError(str(path), f"GGUF architecture {arch!r} is not supported")
        return {"architecture": hf, "num_attention_heads": heads, "num_key_value_heads": kv}
    cfg_file = path / "config.json" if path.is_dir() else path
    try:
        cfg = json.loads(cfg_file.read_text(encoding="utf-8"))
    except (OSError, ValueError) as exc:
        raise ModelLoadError(str(cfg_file), f"cannot read the base model's config ({exc})") from exc
    archs = cfg.get("architectures") or []
    heads = cfg.get("num_attention_heads")
    if not archs or not isinstance(heads, int):
        raise ModelLoadError(str(cfg_file), "config.json lacks 'architectures' or 'num_attention_heads'")
    return {
        "architecture": str(archs[0]),
        "num_attention_heads": heads,
        "num_key_value_heads": int(cfg.get("num_key_value_heads") or heads),
    }


def _permute_rows(b: NDArray[np.float32], n_head: int) -> NDArray[np.float32]:
    """The row permutation llama.cpp's converter applies to LLaMA q/k weights (per head, the
    two halves of the rotary dimension interleaved)."""
    out_dim = b.shape[0]
    return b.reshape(n_head, 2, out_dim // n_head // 2, *b.shape[1:]).swapaxes(1, 2).reshape(b.shape)


def _load_tensors(path: Path) -> Mapping[str, NDArray[Any]]:
    try:
        from safetensors.numpy import load_file

        return load_file(str(path))
    except Exception as numpy_exc:  # e.g. bfloat16, which numpy has no dtype for
        try:
            from safetensors.torch import load_file as load_torch

            return {k: v.float().numpy() for k, v in load_torch(str(path)).items()}
        except Exception as exc:
            raise ModelLoadError(str(path), f"cannot read the adapter weights ({numpy_exc}; {exc})") from exc


def convert_lora_to_gguf(
    adapter_dir: str | os.PathLike[str],
    out_path: str | os.PathLike[str] | None = None,
    *,
    base_config: str | os.PathLike[str] | None = None,
) -> Path:
    """Write the adapter in ``adapter_dir`` as a GGUF LoRA file (atomically); returns its path.

    Args:
        adapter_dir: a peft adapter directory (``adapter_config.json``,
            ``adapter_model.safetensors``).
        out_path: the ``.gguf`` to write; default ``adapter_dir / "adapter.gguf"``.
        base_config: where the base model's head counts are read (see :func:`base_hparams`);
            default: the adapter's ``base_model_name_or_path``.

    Raises:
        ModelLoadError: naming the path, for a missing or unsupported adapter (DoRA, biases,
            extra saved modules, an architecture not in :data:`SUPPORTED_ARCHITECTURES`).
    """
    from gguf import GGUFType, GGUFWriter, Keys

    src = Path(adapter_dir)
    cfg_path, weights = src / "adapter_config.json", src / "adapter_model.safetensors"
    if not cfg_path.is_file() or not weights.is_file():
        raise ModelLoadError(str(src), "not a complete peft LoRA adapter directory")
    try:
        cfg = json.loads(cfg_path.read_text(encoding="utf-8"))
    except (OSError, ValueError) as exc:
        raise ModelLoadError(str(cfg_path), f"unreadable adapter config ({exc})") from exc
    if cfg.get("peft_type", "LORA") != "LORA":
        raise ModelLoadError(str(src), f"not a LoRA adapter (peft_type {cfg.get('peft_type')!r})")
    if cfg.get("use_dora"):
        raise ModelLoadError(str(src), "DoRA adapters have no GGUF LoRA form")
    if cfg.get("bias", "none") != "none" or cfg.get("modules_to_save"):
        raise ModelLoadError(str(src), "adapters with trained biases or extra saved modules are not supported")
    r, alpha = int(cfg["r"]), float(cfg["lora_alpha"])
    if cfg.get("use_rslora"):
        alpha = alpha * math.sqrt(r)  # llama.cpp scales by alpha / r; rsLoRA by alpha / sqrt(r)
    base = base_config if base_config is not None else cfg.get("base_model_name_or_path")
    if not base:
        raise ModelLoadError(str(src), "the adapter names no base model; pass base_config")
    hp = base_hparams(base)
    arch_info = SUPPORTED_ARCHITECTURES.get(hp["architecture"])
    if arch_info is None:
        raise ModelLoadError(str(base), f"architecture {hp['architecture']!r} is not supported for GGUF LoRA")
    arch, permute = arch_info

    pairs: dict[str, dict[str, NDArray[Any]]] = {}  # GGUF name -> {"A": lora_A, "B": lora_B}
    modules: dict[str, str] = {}  # GGUF name -> Hugging Face module (q_proj, ...)
    for key, value in _load_tensors(weights).items():
        m = _KEY.search(key)
        if m is None or m.group(2) not in _MODULES:
            raise ModelLoadError(str(weights), f"unsupported adapter tensor {key!r}")
        name = f"blk.{int(m.group(1))}.{_MODULES[m.group(2)]}.weight"
        pairs.setdefault(name, {})[m.group(3)] = np.ascontiguousarray(value, dtype=np.float32)
        modules[name] = m.group(2)
    if not pairs:
        raise ModelLoadError(str(weights), "the adapter has no LoRA tensors")

    out = Path(out_path) if out_path is not None else src / "adapter.gguf"
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = temp_sibling(out)
    try:
        writer = GGUFWriter(str(tmp), arch)
        writer.add_type(GGUFType.ADAPTER)
        writer.add_string(Keys.Adapter.TYPE, "lora")
        writer.add_float32(Keys.Adapter.LORA_ALPHA, alpha)
        for name in sorted(pairs, key=_tensor_order):
            p = pairs[name]
            if "A" not in p or "B" not in p:
                raise ModelLoadError(str(weights), f"{name}: lora_A or lora_B is missing")
            a, b, module = p["A"], p["B"], modules[name]
            if a.ndim != 2 or b.ndim != 2 or a.shape[0] != b.shape[1]:
                raise ModelLoadError(str(weights), f"{name}: lora_A {a.shape} and lora_B {b.shape} do not match")
            if permute and module == "q_proj":
                b = _permute_rows(b, hp["num_attention_heads"])
            elif permute and module == "k_proj":
                b = _permute_rows(b, hp["num_key_value_heads"])
            writer.add_tensor(name + ".lora_a", a)
            writer.add_tensor(name + ".lora_b", np.ascontiguousarray(b))
        writer.write_header_to_file()
        writer.write_kv_data_to_file()
        writer.write_tensors_to_file()
        writer.close()
        publish(tmp, out)
    finally:
        if tmp.exists():
            tmp.unlink()
    return out


def _tensor_order(name: str) -> tuple[int, str]:
    """Block number, then name: a stable order that reads like the model's."""
    m = re.match(r"blk\.(\d+)\.(.*)", name)
    return (int(m.group(1)), m.group(2)) if m else (-1, name)
