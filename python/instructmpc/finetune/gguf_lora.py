"""The GGUF LoRA writer lives in :mod:`instructmpc.l2d.served.gguf_lora` (putting an adapter on
a server is the served backend's job); re-exported here so old imports keep working."""

from ..l2d.served.gguf_lora import SUPPORTED_ARCHITECTURES, base_hparams, convert_lora_to_gguf

__all__ = ["SUPPORTED_ARCHITECTURES", "base_hparams", "convert_lora_to_gguf"]
