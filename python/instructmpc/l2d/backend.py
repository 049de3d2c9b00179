"""Scoring backends: the protocol every backend implements, the capabilities some have, and
:func:`resolve_backend`, which turns the L2D's ``model`` argument into a backend.

A backend only has to implement :meth:`ScoringBackend.score` (and carry a ``version``). The
prompt is split into a ``prefix`` shared by every prompt of a call (task description and
few-shot examples) and one ``suffix`` per context, so that backends can reuse work on the shared
prefix (KV cache).

Capabilities beyond scoring are protocols of their own, checked with ``isinstance`` (they name
methods and plain attributes only, so a check never contacts a server):

* :class:`HiddenStateBackend`: final hidden states, for language-model features;
* :class:`ChannelBackend`: log-probabilities of whole texts after prompts, for the channel
  reader (``scoring="channel"``, :mod:`instructmpc.l2d.channel`);
* :class:`TrainableBackend`: a local model DPO can train (the Hugging Face backend);
* :class:`AdapterTarget`: a model on a server that takes a fine-tuned adapter
  (:func:`is_served`).

Optional flags a backend may set: ``fail_loudly`` (:func:`fails_loudly`) and ``identifier``
(:func:`backend_identifier`).
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from typing import Any, Protocol, runtime_checkable

import numpy as np
from numpy.typing import NDArray

from ..errors import InvalidArgumentError

__all__ = [
    "AdapterTarget",
    "BackendHolder",
    "ChannelBackend",
    "HiddenStateBackend",
    "ScoringBackend",
    "TrainableBackend",
    "backend_identifier",
    "fails_loudly",
    "is_served",
    "is_server_url",
    "require_trainable",
    "resolve_backend",
]


@runtime_checkable
class ScoringBackend(Protocol):
    """Anything that returns ``log p(candidate | prefix + suffix)`` for a batch.

    Attributes:
        version: an integer that changes whenever the backend's scores may change (e.g. a new
            adapter was trained or loaded); callers use it to invalidate their caches.
    """

    version: int

    def score(self, prefix: str, suffixes: Sequence[str], candidates: Sequence[str]) -> NDArray[np.float64]:
        """Log-probabilities of each candidate continuation.

        Args:
            prefix: text shared by every prompt.
            suffixes: ``B`` prompt endings; prompt ``i`` is ``prefix + suffixes[i]``.
            candidates: ``S`` continuations (e.g. ``" calm"``); a multi-token candidate scores the
                sum of its tokens' log-probabilities.

        Returns:
            ``(B, S)`` float64 array of log-probabilities (finite, <= 0).
        """
        ...


@runtime_checkable
class HiddenStateBackend(Protocol):
    """A backend that also gives the model's final hidden state at the end of each prompt."""

    def hidden_states(self, prefix: str, suffixes: Sequence[str]) -> NDArray[np.float64]:
        """``(B, d_model)`` float64: the final hidden state at the last token of each prompt
        ``prefix + suffixes[i]`` (unitless)."""
        ...


@runtime_checkable
class ChannelBackend(Protocol):
    """A backend that scores whole texts after prompts (the channel reader's
    ``log p(context | prompt_s)``; :mod:`instructmpc.l2d.channel`)."""

    def score_texts(self, prompts: Sequence[str], texts: Sequence[str]) -> NDArray[np.float64]:
        """Log-probabilities of each text after each prompt.

        Args:
            prompts: ``P`` prompts (one per scenario), each non-empty.
            texts: ``B`` texts (``" " + context``); text ``b`` follows prompt ``p`` directly,
                the two encoded separately.

        Returns:
            ``(B, P)`` float64: ``[b, p] = log p(texts[b] | prompts[p])``, the sum of the log-
            probabilities of the text's tokens (finite, <= 0).
        """
        ...


@runtime_checkable
class TrainableBackend(Protocol):
    """A backend with a local model that DPO can train in place (LoRA on :attr:`model`).

    Training must see the token ids scoring sees, and the same batched layout: the shared
    prefix run once, its KV cache expanded to the batch, left-padded suffixes after it.

    Attributes:
        model: the causal LM (a torch module; a peft model once an adapter is attached).
        tokenizer: its tokenizer.
        pad_id: the token id that pads a batch's suffixes.
        cache_kwarg: the model's forward keyword for a KV cache (``past_key_values`` or ``cache``).

    (``version`` and ``identifier`` are not members: on a served backend they are properties
    that ask the server, and an ``isinstance`` check must not.)
    """

    model: Any
    tokenizer: Any
    pad_id: int
    cache_kwarg: str

    def encode(self, text: str) -> list[int]:
        """Token ids of ``text`` without special tokens."""
        ...

    def encode_suffix(self, suffix: str) -> list[int]:
        """Token ids of a prompt suffix, cut as scoring cuts it."""
        ...

    def prefix_cache(self, prefix_ids: Sequence[int], batch: int) -> Any:
        """The model's KV cache of ``prefix_ids``, expanded to ``batch`` rows (differentiable
        when gradients are enabled); passed to the model as ``cache_kwarg``."""
        ...

    def invalidate(self) -> None:
        """Declare that the model's weights changed (drops caches, bumps :attr:`version`)."""
        ...


@runtime_checkable
class AdapterTarget(Protocol):
    """A backend whose model runs on a server: a fine-tuned adapter is put there with
    :meth:`load_adapter` (the server's weights cannot be trained from here).

    Attributes:
        url: the server's API base.
    """

    url: str

    def load_adapter(
        self, adapter_dir: str | os.PathLike[str], *, base_config: str | os.PathLike[str] | None = None
    ) -> str:
        """Make the server score with the peft adapter in ``adapter_dir``; returns its name."""
        ...


class BackendHolder(Protocol):
    """Anything that scores with a backend it holds (an L2D module, a joint L2D)."""

    backend: Any


def is_server_url(model: object) -> bool:
    """``True`` if ``model`` is a string naming an HTTP(S) server (``http://...``, ``https://...``)."""
    return isinstance(model, str) and model.lower().startswith(("http://", "https://"))


def is_served(backend: object) -> bool:
    """Whether ``backend`` scores on an inference server (no model in this process): DPO then
    needs a local copy of the model, and adapters go to the server (:class:`AdapterTarget`)."""
    return isinstance(backend, AdapterTarget)


def fails_loudly(backend: object) -> bool:
    """Whether the L2D must raise ``backend``'s scoring errors instead of using its prior (the
    optional ``fail_loudly`` flag: a served model, the perfect reader)."""
    return bool(getattr(backend, "fail_loudly", False))


def backend_identifier(backend: object) -> str:
    """What ``backend`` scores with: its optional ``identifier``, else its class name."""
    return str(getattr(backend, "identifier", type(backend).__name__))


def require_trainable(backend: object, argument: str) -> TrainableBackend:
    """``backend`` if DPO can train it (:class:`TrainableBackend`).

    Raises:
        InvalidArgumentError: naming ``argument``, for e.g. a served model (train a local copy).
    """
    if not isinstance(backend, TrainableBackend):
        raise InvalidArgumentError(
            argument,
            f"the backend {type(backend).__name__} has no local model to train "
            "(a served L2D trains a local copy: HFCausalLMBackend)",
        )
    return backend


def resolve_backend(model: str | os.PathLike[str] | ScoringBackend | None, *, batch_size: int = 16) -> ScoringBackend:
    """The backend the L2D's ``model`` argument names.

    Args:
        model: a :class:`ScoringBackend` (used as it is); an ``http(s)://HOST:PORT/v1`` URL
            (:class:`~instructmpc.l2d.served.ServedBackend`); ``None`` (the bundled
            SmolLM2-135M-Instruct), a Hugging Face checkpoint directory or a ``.gguf`` file
            (:class:`~instructmpc.l2d.hf.HFCausalLMBackend`).
        batch_size: contexts per forward pass of a Hugging Face backend.

    Raises:
        InvalidArgumentError: a malformed URL or ``batch_size``.
        ModelLoadError: the model files are missing or unreadable.
        ServerError: not raised here: a served backend contacts its server on first use.
    """
    if isinstance(model, ScoringBackend):
        return model
    if is_server_url(model):
        from .served import ServedBackend

        return ServedBackend(str(model))
    from .hf import HFCausalLMBackend

    return HFCausalLMBackend(model, batch_size=batch_size)
