"""How the served backend talks to its server (:class:`ServedSettings`), and what each kind of
server can do (:data:`SERVER_CAPS`)."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

from ...errors import InvalidArgumentError, check_int, check_real

__all__ = ["API_KEY_ENV", "SERVER_CAPS", "SERVER_KINDS", "ServedSettings", "ServerCaps", "ServerKind"]

ServerKind = Literal["llama-cpp-python", "llama.cpp", "vllm", "openai"]
SERVER_KINDS: tuple[str, ...] = ("llama-cpp-python", "llama.cpp", "vllm", "openai")
#: The environment variable read for the API key when :attr:`ServedSettings.api_key` is ``None``.
API_KEY_ENV = "INSTRUCTMPC_SERVER_API_KEY"
_MODES = ("auto", "next_token", "echo", "chain")


@dataclass(frozen=True)
class ServedSettings:
    """How :class:`~instructmpc.l2d.served.ServedBackend` talks to its server.

    Attributes:
        timeout: seconds for one HTTP request (connect, and each wait for data).
        max_retries: retries of a request after a transient failure (connection reset,
            time-out, HTTP 502/503/504); other failures are not retried.
        backoff: seconds before the first retry; doubles on each further one (with up to 25 %
            random jitter), capped at ``max_backoff``.
        max_backoff: cap of one back-off sleep, seconds.
        concurrency: requests in flight at once (threads of the bounded pool).
        prompts_per_request: prompts sent in one request's ``prompt`` list; ``None`` picks per
            server (1 for llama-cpp-python, whose server takes one prompt, 16 otherwise).
        top_logprobs: ``N`` of the first next-token request.
        max_top_logprobs: largest ``N`` asked for when a candidate is not among the first
            top-``N``; ``None`` picks per server (the vocabulary for llama.cpp-based servers,
            20 for vLLM's default ``--max-logprobs``, 5 for other OpenAI-compatible servers).
        mode: ``"auto"``, ``"next_token"``, ``"echo"`` or ``"chain"`` (see
            :mod:`instructmpc.l2d.served`).
        server: ``"auto"`` (detected from ``/v1/models``) or one of ``"llama-cpp-python"``,
            ``"llama.cpp"``, ``"vllm"``, ``"openai"``.
        model_name: the ``model`` field of requests; ``None`` uses the first model the server
            lists.
        api_key: sent as ``Authorization: Bearer``; ``None`` reads ``$INSTRUCTMPC_SERVER_API_KEY``.

    Raises:
        InvalidArgumentError: naming the field, for a value out of its range.
    """

    timeout: float = 60.0
    max_retries: int = 3
    backoff: float = 0.25
    max_backoff: float = 4.0
    concurrency: int = 4
    prompts_per_request: int | None = None
    top_logprobs: int = 20
    max_top_logprobs: int | None = None
    mode: Literal["auto", "next_token", "echo", "chain"] = "auto"
    server: Literal["auto", "llama-cpp-python", "llama.cpp", "vllm", "openai"] = "auto"
    model_name: str | None = None
    api_key: str | None = field(default=None, repr=False)

    def __post_init__(self) -> None:
        for name in ("timeout", "backoff", "max_backoff"):
            check_real(name, getattr(self, name), minimum=0, strict_minimum=True)
        for name in ("concurrency", "top_logprobs"):
            check_int(name, getattr(self, name), minimum=1)
        check_int("max_retries", self.max_retries, minimum=0)
        for name in ("prompts_per_request", "max_top_logprobs"):
            check_int(name, getattr(self, name), minimum=1, allow_none=True)
        if self.mode not in _MODES:
            raise InvalidArgumentError("mode", f"must be 'auto', 'next_token', 'echo' or 'chain', got {self.mode!r}")
        if self.server != "auto" and self.server not in SERVER_KINDS:
            raise InvalidArgumentError("server", f"must be 'auto' or one of {list(SERVER_KINDS)}, got {self.server!r}")


@dataclass(frozen=True)
class ServerCaps:
    """What one kind of server can do (read from its source; see ``docs/served.md``).

    Attributes:
        prompt_lists: takes a list of prompts in one request.
        echo: ``echo`` + ``logprobs`` gives correctly aligned prompt log-probabilities.
        max_top: largest top-N of next-token log-probabilities.
        fmt: shape of ``choices[i].logprobs``.
        tokenize: path (from the server root) of a tokenize endpoint, if it has one.
    """

    prompt_lists: bool
    echo: bool
    max_top: int
    fmt: Literal["openai", "llama.cpp"]
    tokenize: str | None


_VOCAB_ALL = 1_000_000  # "every token": llama.cpp-based servers clip N to the vocabulary
#: Server kind -> its capabilities.
SERVER_CAPS: dict[str, ServerCaps] = {
    "llama-cpp-python": ServerCaps(False, False, _VOCAB_ALL, "openai", "/extras/tokenize"),
    "llama.cpp": ServerCaps(True, False, _VOCAB_ALL, "llama.cpp", "/tokenize"),
    "vllm": ServerCaps(True, True, 20, "openai", "/tokenize"),
    "openai": ServerCaps(True, True, 5, "openai", None),
}
