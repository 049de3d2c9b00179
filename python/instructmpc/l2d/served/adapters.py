"""Fine-tuned LoRA adapters on a server: what each kind of server needs to score with one
(:func:`put_on_server`, behind :meth:`ServedBackend.load_adapter`), and the loop's helper
:func:`push_adapter` that falls back to local scoring when the server cannot take it.

The GGUF conversion llama.cpp-based servers need is :mod:`.gguf_lora`.
"""

from __future__ import annotations

import os
import warnings
import zlib
from dataclasses import replace
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal, Protocol, runtime_checkable

from ...errors import AdapterFallbackWarning, AdapterUnsupportedError, InvalidArgumentError, MalformedResponseError
from ..backend import AdapterTarget
from .transport import HttpTransport

if TYPE_CHECKING:
    from .backend import ServedBackend

__all__ = ["ManagedServer", "adapter_name", "push_adapter", "put_on_server"]


@runtime_checkable
class ManagedServer(Protocol):
    """A server this process started and can restart with other settings (e.g.
    :class:`instructmpc.serve_model.LlamaServerProcess`)."""

    def restart(self, **changes: Any) -> Any:
        """Stop, apply ``changes`` (e.g. ``lora_path=...``), start again on the same port."""
        ...


def adapter_name(path: Path) -> str:
    """``<dir name>-<crc32 of its weights>``: two rounds' adapters get distinct names."""
    weights = path / "adapter_model.safetensors"
    h = zlib.crc32(weights.read_bytes()) if weights.is_file() else zlib.crc32(str(path).encode())
    return f"{path.name}-{h:08x}"


def put_on_server(
    backend: ServedBackend, adapter_dir: str | os.PathLike[str], *, base_config: str | os.PathLike[str] | None = None
) -> str:
    """Make ``backend``'s server score with the LoRA adapter in ``adapter_dir``; returns the
    adapter's name. See :meth:`ServedBackend.load_adapter` for what each server needs.

    Raises:
        AdapterUnsupportedError: this server cannot take the adapter (score locally).
        ModelLoadError: the directory is not a convertible adapter.
    """
    path = Path(adapter_dir).resolve()
    kind = backend.kind
    name = adapter_name(path)
    if kind == "vllm":
        backend.transport.call("POST", "/v1/load_lora_adapter", {"lora_name": name, "lora_path": str(path)})
        backend.settings = replace(backend.settings, model_name=name)
        backend.probe(refresh=True)
    elif kind in ("llama-cpp-python", "llama.cpp"):
        from .gguf_lora import convert_lora_to_gguf

        gguf = convert_lora_to_gguf(path, path / "adapter.gguf", base_config=base_config)
        if kind == "llama-cpp-python":
            process = backend.process
            if not isinstance(process, ManagedServer):
                raise AdapterUnsupportedError(
                    backend.url,
                    "llama-cpp-python's server loads a LoRA only at start-up (--lora_path) and has no"
                    f" endpoint to change it; start it with --lora_path {gguf}, or score locally",
                )
            process.restart(lora_path=gguf)
            backend.probe(refresh=True)
        else:
            _enable_llama_cpp_lora(backend.transport, gguf)
    else:
        raise AdapterUnsupportedError(backend.url, "this OpenAI-compatible server has no known way to load an adapter")
    return name


def _enable_llama_cpp_lora(http: HttpTransport, gguf: Path) -> None:
    """Scale 1 for ``gguf`` and 0 for every other LoRA llama.cpp's server was started with."""
    url = http.url("/lora-adapters")
    listed = http.call("GET", "/lora-adapters")
    if not isinstance(listed, list):
        raise MalformedResponseError(url, "GET /lora-adapters did not return a list")
    match = [a for a in listed if isinstance(a, dict) and Path(str(a.get("path", ""))).resolve() == gguf.resolve()]
    if not match:
        raise AdapterUnsupportedError(
            url,
            f"llama.cpp's server loads LoRA files only at start-up; restart it with --lora {gguf}, or score locally",
        )
    scales = [{"id": a.get("id"), "scale": 1.0 if a in match else 0.0} for a in listed if isinstance(a, dict)]
    http.call("POST", "/lora-adapters", scales)


def push_adapter(
    l2d: Any,
    adapter_dir: str | os.PathLike[str],
    local_backend: Any,
    *,
    base_config: str | os.PathLike[str] | None = None,
) -> Literal["served", "local"]:
    """After a DPO round, make ``l2d`` score with the new adapter: on its server if the server
    can take it (:meth:`ServedBackend.load_adapter`), else locally.

    Args:
        l2d: a :class:`~instructmpc.l2d.LanguageToDistribution` (or anything with a ``backend``
            attribute) that scores with a served model (:class:`~instructmpc.l2d.backend.AdapterTarget`,
            e.g. a :class:`ServedBackend`).
        adapter_dir: the adapter :func:`~instructmpc.finetune.dpo.save_adapter` wrote.
        local_backend: the local backend that was trained (it holds the tuned model); the L2D
            switches to it when the server cannot take the adapter.
        base_config: passed to :meth:`ServedBackend.load_adapter`.

    Returns:
        ``"served"`` or ``"local"``; the switch to local scoring is announced with an
        :class:`AdapterFallbackWarning` naming the reason.

    Raises:
        InvalidArgumentError: ``l2d`` does not score with a served model.
    """
    backend = l2d.backend
    if not isinstance(backend, AdapterTarget):
        raise InvalidArgumentError(
            "l2d", f"does not score with a served model (its backend is {type(backend).__name__})"
        )
    try:
        backend.load_adapter(adapter_dir, base_config=base_config)
    except AdapterUnsupportedError as exc:
        warnings.warn(
            f"the adapter {adapter_dir} cannot be put on {backend.url} ({exc.reason}); scoring locally from now on",
            AdapterFallbackWarning,
            stacklevel=2,
        )
        l2d.backend = local_backend
        if hasattr(l2d, "clear_cache"):
            l2d.clear_cache()
        return "local"
    return "served"
