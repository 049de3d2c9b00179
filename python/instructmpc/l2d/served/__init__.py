"""Served language models: the L2D scored by an OpenAI-compatible completions server over HTTP.

``LanguageToDistribution(lib, task, model="http://HOST:PORT/v1")`` selects
:class:`ServedBackend`. It sends the same prompt text as the local backend
(``prefix + suffix``) to ``POST /v1/completions`` and reads the log-probabilities of the
candidates (``" " + name``), so the L2D's softmax and cache work unchanged. Three scoring modes
(:mod:`.modes`):

``next_token``
    one request per prompt with ``max_tokens: 1`` and ``logprobs: N``: the top-``N``
    log-probabilities of the token that follows the prompt. Exact when every candidate is one
    token and is among the top ``N``; a candidate that is not is asked for again with a larger
    ``N`` (up to ``max_top_logprobs``), then a :class:`CandidateMissingError`.
``echo``
    one request per (prompt, candidate) on ``prompt + candidate`` with ``echo: true``: the
    server returns the log-probability of every prompt token, and the candidate's tokens are
    summed. Works for multi-token candidates, on servers that echo correctly.
``chain``
    multi-token candidates on servers without a usable ``echo``: ``next_token`` requests on
    ``prompt``, ``prompt + t1``, ``prompt + t1 t2``, ... (the server's own tokens of the
    candidate, from its tokenize endpoint), summed.

Which mode a server gets (``mode="auto"``) is decided from what its ``/v1/models`` answer says
it is (see ``docs/served.md``): ``next_token`` when the server's tokenizer makes every candidate
one token; otherwise ``echo`` on vLLM, and ``chain`` on llama-cpp-python and llama.cpp's own
server (llama.cpp has no ``echo``; llama-cpp-python's shifts the log-probabilities by one
position for models without a BOS token, such as the bundled SmolLM2).

The channel reader (``scoring="channel"``, :mod:`instructmpc.l2d.channel`) needs the
log-probability of a whole context after each scenario's prompt
(:meth:`ServedBackend.score_texts`): it is read by ``echo`` on vLLM and OpenAI-compatible
servers, and refused with a :class:`ServerCapabilityError` on llama-cpp-python and llama.cpp
(no usable echo; a chain over every context token would cost one request per token and
scenario).

Failures are typed (:class:`ServerError` and subclasses, each with ``.url`` and ``.reason``),
transient ones (connection reset, time-out, HTTP 502/503/504) are retried with exponential
back-off, and the backend sets ``fail_loudly = True`` so that the L2D raises them instead of
falling back to its prior. Only the standard library is used (``http.client`` with one
keep-alive connection per worker thread of a bounded pool).

The package's rooms: :mod:`.settings` (:class:`ServedSettings`, what each server kind can do),
:mod:`.transport` (HTTP, the pool, retries), :mod:`.protocol` (reading the answers),
:mod:`.modes` (the three scoring modes), :mod:`.backend` (:class:`ServedBackend`),
:mod:`.adapters` (fine-tuned adapters on a server, :func:`push_adapter`) and :mod:`.gguf_lora`
(peft LoRA -> GGUF). The error classes live in :mod:`instructmpc.errors` and are re-exported
here.
"""

from ...errors import (
    AdapterFallbackWarning,
    AdapterUnsupportedError,
    CandidateMissingError,
    MalformedResponseError,
    ServerCapabilityError,
    ServerError,
    ServerHTTPError,
    ServerStartError,
    ServerTimeoutError,
    ServerUnreachableError,
)
from ..backend import is_server_url
from .adapters import push_adapter
from .backend import ServedBackend, backend_from_url
from .settings import ServedSettings, ServerKind

__all__ = [
    "AdapterFallbackWarning",
    "AdapterUnsupportedError",
    "CandidateMissingError",
    "MalformedResponseError",
    "ServedBackend",
    "ServedSettings",
    "ServerCapabilityError",
    "ServerError",
    "ServerHTTPError",
    "ServerKind",
    "ServerStartError",
    "ServerTimeoutError",
    "ServerUnreachableError",
    "backend_from_url",
    "is_server_url",
    "push_adapter",
]
