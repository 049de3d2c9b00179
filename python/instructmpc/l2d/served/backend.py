"""Served language models: the L2D scored by an OpenAI-compatible completions server over HTTP.

``LanguageToDistribution(lib, task, model="http://HOST:PORT/v1")`` selects
:class:`ServedBackend`. It sends the same prompt text as the local backend
(``prefix + suffix``) to ``POST /v1/completions`` and reads the log-probabilities of the
candidates (``" " + name``), so the L2D's softmax and cache work unchanged. Two scoring modes:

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

Failures are typed (:class:`ServerError` and subclasses, each with ``.url`` and ``.reason``),
transient ones (connection reset, time-out, HTTP 502/503/504) are retried with exponential
back-off, and the backend sets ``fail_loudly = True`` so that the L2D raises them instead of
falling back to its prior. Only the standard library is used (``http.client`` with one
keep-alive connection per worker thread of a bounded pool).
"""

from __future__ import annotations

import http.client
import json
import os
import random
import threading
import time
import urllib.parse
import zlib
from collections.abc import Callable, Mapping, Sequence
from concurrent.futures import FIRST_EXCEPTION, Future, ThreadPoolExecutor, wait
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np
from numpy.typing import NDArray

from ...errors import (
    AdapterFallbackWarning,
    AdapterUnsupportedError,
    CandidateMissingError,
    InvalidArgumentError,
    MalformedResponseError,
    ServerCapabilityError,
    ServerError,
    ServerHTTPError,
    ServerStartError,
    ServerTimeoutError,
    ServerUnreachableError,
)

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
    "ServerStartError",
    "ServerTimeoutError",
    "ServerUnreachableError",
    "is_server_url",
    "push_adapter",
]

ServerKind = Literal["llama-cpp-python", "llama.cpp", "vllm", "openai"]
_KINDS: tuple[str, ...] = ("llama-cpp-python", "llama.cpp", "vllm", "openai")
_TRANSIENT_STATUS = frozenset({502, 503, 504})
_API_KEY_ENV = "INSTRUCTMPC_SERVER_API_KEY"


def is_server_url(model: object) -> bool:
    """``True`` if ``model`` is a string naming an HTTP(S) server (``http://...``, ``https://...``)."""
    return isinstance(model, str) and model.lower().startswith(("http://", "https://"))


# -- settings -----------------------------------------------------------------------------
@dataclass(frozen=True)
class ServedSettings:
    """How :class:`ServedBackend` talks to its server.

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
        mode: ``"auto"``, ``"next_token"``, ``"echo"`` or ``"chain"`` (see the module docstring).
        server: ``"auto"`` (detected from ``/v1/models``) or one of ``"llama-cpp-python"``,
            ``"llama.cpp"``, ``"vllm"``, ``"openai"``.
        model_name: the ``model`` field of requests; ``None`` uses the first model the server
            lists.
        api_key: sent as ``Authorization: Bearer``; ``None`` reads ``$INSTRUCTMPC_SERVER_API_KEY``.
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
            v = getattr(self, name)
            if not isinstance(v, (int, float)) or not np.isfinite(v) or v <= 0:
                raise InvalidArgumentError(name, f"must be a finite number > 0, got {v!r}")
        for name in ("concurrency", "top_logprobs"):
            v = getattr(self, name)
            if not isinstance(v, int) or isinstance(v, bool) or v < 1:
                raise InvalidArgumentError(name, f"must be an int >= 1, got {v!r}")
        if not isinstance(self.max_retries, int) or isinstance(self.max_retries, bool) or self.max_retries < 0:
            raise InvalidArgumentError("max_retries", f"must be an int >= 0, got {self.max_retries!r}")
        for name in ("prompts_per_request", "max_top_logprobs"):
            v = getattr(self, name)
            if v is not None and (not isinstance(v, int) or isinstance(v, bool) or v < 1):
                raise InvalidArgumentError(name, f"must be None or an int >= 1, got {v!r}")
        if self.mode not in ("auto", "next_token", "echo", "chain"):
            raise InvalidArgumentError("mode", f"must be 'auto', 'next_token', 'echo' or 'chain', got {self.mode!r}")
        if self.server != "auto" and self.server not in _KINDS:
            raise InvalidArgumentError("server", f"must be 'auto' or one of {list(_KINDS)}, got {self.server!r}")


@dataclass(frozen=True)
class _Caps:
    """What one kind of server can do (read from its source; see ``docs/served.md``)."""

    prompt_lists: bool  # takes a list of prompts in one request
    echo: bool  # echo + logprobs gives correctly aligned prompt log-probabilities
    max_top: int  # largest top-N of next-token log-probabilities
    fmt: Literal["openai", "llama.cpp"]  # shape of choices[i].logprobs
    tokenize: str | None  # path (from the server root) of a tokenize endpoint


_VOCAB_ALL = 1_000_000  # "every token": llama.cpp-based servers clip N to the vocabulary
_CAPS: dict[str, _Caps] = {
    "llama-cpp-python": _Caps(False, False, _VOCAB_ALL, "openai", "/extras/tokenize"),
    "llama.cpp": _Caps(True, False, _VOCAB_ALL, "llama.cpp", "/tokenize"),
    "vllm": _Caps(True, True, 20, "openai", "/tokenize"),
    "openai": _Caps(True, True, 5, "openai", None),
}


# -- HTTP ---------------------------------------------------------------------------------
class _Http:
    """JSON over HTTP/1.1 with one keep-alive connection per thread, retries and typed errors."""

    def __init__(self, root: str, settings: ServedSettings) -> None:
        parts = urllib.parse.urlsplit(root)
        self.scheme = parts.scheme.lower()
        self.host = parts.hostname or ""
        self.port = parts.port
        self.root_path = parts.path.rstrip("/")
        self.settings = settings
        key = settings.api_key if settings.api_key is not None else os.environ.get(_API_KEY_ENV)
        self._headers = {"Content-Type": "application/json", "Accept": "application/json"}
        if key:
            self._headers["Authorization"] = f"Bearer {key}"
        self._local = threading.local()
        self._base = f"{self.scheme}://{parts.netloc}"

    def url(self, path: str) -> str:
        return f"{self._base}{self.root_path}{path}"

    def _connection(self) -> tuple[http.client.HTTPConnection, bool]:
        """This thread's connection and whether it was used before (may have gone stale)."""
        conn = getattr(self._local, "conn", None)
        if conn is not None:
            return conn, True
        cls = http.client.HTTPSConnection if self.scheme == "https" else http.client.HTTPConnection
        conn = cls(self.host, self.port, timeout=self.settings.timeout)
        self._local.conn = conn
        return conn, False

    def _drop(self) -> None:
        conn = getattr(self._local, "conn", None)
        self._local.conn = None
        if conn is not None:
            conn.close()

    def close(self) -> None:
        """Close this thread's connection (other threads' close when they end)."""
        self._drop()

    def call(self, method: str, path: str, payload: Any = None) -> Any:
        """``method path`` with a JSON body; returns the decoded JSON answer.

        Raises:
            ServerUnreachableError, ServerTimeoutError, ServerHTTPError, MalformedResponseError.
        """
        url = self.url(path)
        body = None if payload is None else json.dumps(payload).encode("utf-8")
        s = self.settings
        attempt = 0
        while True:
            conn, reused = self._connection()
            transient: ServerError
            try:
                conn.request(method, self.root_path + path, body=body, headers=self._headers)
                resp = conn.getresponse()
                data = resp.read()
                status = resp.status
                if resp.will_close:
                    self._drop()
            except ConnectionRefusedError as exc:
                self._drop()
                raise ServerUnreachableError(url, f"connection refused ({exc.strerror or exc})") from exc
            except TimeoutError as exc:  # socket.timeout is an alias
                self._drop()
                transient = ServerTimeoutError(url, f"no answer within {s.timeout:g} s")
                cause: BaseException = exc
            except (
                ConnectionResetError,
                ConnectionAbortedError,
                BrokenPipeError,
                http.client.RemoteDisconnected,
            ) as exc:
                self._drop()
                if reused:  # a keep-alive connection the server had closed: reconnect at once
                    reused = False
                    continue
                transient = ServerUnreachableError(url, f"connection reset ({type(exc).__name__}: {exc})")
                cause = exc
            except http.client.HTTPException as exc:
                self._drop()
                raise MalformedResponseError(url, f"not a valid HTTP answer ({type(exc).__name__}: {exc})") from exc
            except OSError as exc:  # DNS failure, no route to host, ...
                self._drop()
                raise ServerUnreachableError(url, f"{type(exc).__name__}: {exc}") from exc
            else:
                if status in _TRANSIENT_STATUS:
                    transient = ServerHTTPError(url, f"HTTP {status}", status, _snippet(data))
                    cause = transient
                elif status >= 400:
                    raise ServerHTTPError(url, f"HTTP {status}: {_snippet(data)}", status, _snippet(data))
                else:
                    try:
                        return json.loads(data)
                    except (ValueError, UnicodeDecodeError) as exc:
                        raise MalformedResponseError(url, f"the answer is not JSON: {_snippet(data)!r}") from exc
            if attempt >= s.max_retries:
                if attempt:
                    more = f", after {attempt} retr{'y' if attempt == 1 else 'ies'}"
                    args = transient._ctor_args()
                    transient = type(transient)(args[0], args[1] + more, *args[2:])
                raise transient from cause
            delay = min(s.max_backoff, s.backoff * 2**attempt) * (1.0 + 0.25 * random.random())
            attempt += 1
            time.sleep(delay)


def _snippet(data: bytes, n: int = 300) -> str:
    return data[:n].decode("utf-8", errors="replace").strip()


# -- parsing ------------------------------------------------------------------------------
def _lp(value: Any, url: str, what: str) -> float:
    """A log-probability from JSON: a finite number <= 0 (tiny positive rounding allowed)."""
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise MalformedResponseError(url, f"{what} is not a number: {value!r}")
    v = float(value)
    if not np.isfinite(v) and v != -np.inf:
        raise MalformedResponseError(url, f"{what} is not finite: {value!r}")
    if v > 1e-4:
        raise MalformedResponseError(url, f"{what} is a positive log-probability: {value!r}")
    return min(v, 0.0)


def _choices(answer: Any, url: str, n: int) -> list[dict[str, Any]]:
    """The ``n`` choices of a completions answer, in prompt order (by ``index``)."""
    if not isinstance(answer, dict) or not isinstance(answer.get("choices"), list):
        raise MalformedResponseError(url, "the answer has no 'choices' list")
    ch = answer["choices"]
    if len(ch) != n or not all(isinstance(c, dict) for c in ch):
        raise MalformedResponseError(url, f"expected {n} choice(s), got {len(ch)}")
    idx = [c.get("index", i) for i, c in enumerate(ch)]
    if sorted(idx) != list(range(n)):
        raise MalformedResponseError(url, f"choice indices {idx} are not 0..{n - 1}")
    return [c for _, c in sorted(zip(idx, ch, strict=True), key=lambda t: t[0])]


def _top_next(choice: dict[str, Any], fmt: str, url: str) -> dict[str, float]:
    """``{token text: log-prob}`` of the first generated position of a choice."""
    lp = choice.get("logprobs")
    if not isinstance(lp, dict):
        raise MalformedResponseError(url, "a choice has no 'logprobs' object")
    out: dict[str, float] = {}
    if fmt == "llama.cpp":
        content = lp.get("content")
        if not isinstance(content, list) or not content or not isinstance(content[0], dict):
            raise MalformedResponseError(url, "'logprobs.content' is missing or empty")
        top = content[0].get("top_logprobs")
        if not isinstance(top, list):
            raise MalformedResponseError(url, "'logprobs.content[0].top_logprobs' is not a list")
        for t in top:
            if not isinstance(t, dict) or not isinstance(t.get("token"), str):
                raise MalformedResponseError(url, f"malformed top_logprobs entry {t!r}")
            out.setdefault(t["token"], _lp(t.get("logprob"), url, f"log-prob of {t['token']!r}"))
        return out
    top_list = lp.get("top_logprobs")
    if not isinstance(top_list, list) or not top_list or not isinstance(top_list[0], dict):
        raise MalformedResponseError(url, "'logprobs.top_logprobs' is missing or empty")
    for tok, v in top_list[0].items():
        out[str(tok)] = _lp(v, url, f"log-prob of {tok!r}")
    return out


def _echo_candidate_lp(choice: dict[str, Any], candidate: str, generated: int, url: str) -> float:
    """Sum of the log-probs of the echoed tokens that spell ``candidate`` at the prompt's end.

    The echoed tokens are the prompt's, then up to ``generated`` generated ones; the candidate
    is the run of tokens that ends right before the generated ones and concatenates to exactly
    ``candidate``.
    """
    lp = choice.get("logprobs")
    if not isinstance(lp, dict):
        raise MalformedResponseError(url, "a choice has no 'logprobs' object")
    toks, lps = lp.get("tokens"), lp.get("token_logprobs")
    if not isinstance(toks, list) or not isinstance(lps, list) or len(toks) != len(lps):
        raise MalformedResponseError(url, "'logprobs.tokens' / 'token_logprobs' missing or of different lengths")
    for g in range(generated, -1, -1):
        end = len(toks) - g
        text = ""
        for start in range(end - 1, 0, -1):  # position 0 has no log-prob (nothing before it)
            piece = toks[start]
            if not isinstance(piece, str):
                raise MalformedResponseError(url, f"token {start} is not a string: {piece!r}")
            text = piece + text
            if text == candidate:
                return float(sum(_lp(lps[i], url, f"log-prob of token {i}") for i in range(start, end)))
            if len(text) >= len(candidate) or not candidate.endswith(text):
                break
    raise CandidateMissingError(url, f"the echoed tokens do not end with the candidate {candidate!r}", candidate)


# -- backend ------------------------------------------------------------------------------
class ServedBackend:
    """:class:`~instructmpc.l2d.ScoringBackend` on an OpenAI-compatible completions server.

    Args:
        url: the server's API base, ``http(s)://HOST:PORT/v1`` (``/v1`` is appended when the
            path does not end with it).
        settings: time-outs, retries, pool size, scoring mode (:class:`ServedSettings`).
        process: optional handle of a server this process started (see
            :class:`instructmpc.serve_model.LlamaServerProcess`); lets :meth:`load_adapter`
            restart a llama-cpp-python server with a LoRA adapter.

    Attributes:
        fail_loudly: ``True``: the L2D re-raises this backend's errors instead of falling back
            to a prior (an unreachable server must not look like an uninformed model).
        stats: request counters (``requests``, ``retried_top_n``).

    The server is asked what it is (``GET /v1/models``) on first use; :attr:`version` and
    :attr:`identifier` include its model id and the adapter in use, so the L2D's cache keys do.
    """

    fail_loudly = True

    def __init__(self, url: str, settings: ServedSettings | None = None, *, process: Any = None) -> None:
        if not is_server_url(url):
            raise InvalidArgumentError(
                "model", f"a served model's URL must start with http:// or https://, got {url!r}"
            )
        parts = urllib.parse.urlsplit(url)
        if not parts.hostname:
            raise InvalidArgumentError("model", f"no host in {url!r}")
        try:
            parts.port  # noqa: B018 - raises ValueError for a malformed port
        except ValueError as exc:
            raise InvalidArgumentError("model", f"bad port in {url!r}: {exc}") from None
        path = parts.path.rstrip("/")
        api = path if path.endswith("/v1") else path + "/v1"
        root = api[: -len("/v1")]
        self.settings = settings if settings is not None else ServedSettings()
        if not isinstance(self.settings, ServedSettings):
            raise InvalidArgumentError("settings", f"expected ServedSettings, got {type(settings).__name__}")
        self.url = urllib.parse.urlunsplit((parts.scheme, parts.netloc, api, "", ""))
        self.process = process
        self._http = _Http(urllib.parse.urlunsplit((parts.scheme, parts.netloc, root, "", "")), self.settings)
        self._lock = threading.Lock()
        self._pool: ThreadPoolExecutor | None = None
        self._kind: str | None = None
        self._model_id: str | None = None
        self._adapter: str = ""
        self._generation = 0
        self._single: dict[tuple[str, ...], bool] = {}
        self._piece_cache: dict[str, list[str]] = {}
        self._top_hint: dict[tuple[str, ...], int] = {}  # candidates -> N that covered them so far
        self.stats = {"requests": 0, "retried_top_n": 0}

    # -- identity -----------------------------------------------------------------------
    def probe(self, *, refresh: bool = False) -> tuple[str, str]:
        """``(server kind, model id)`` from ``GET /v1/models`` (cached unless ``refresh``)."""
        with self._lock:
            if self._kind is not None and not refresh:
                return self._kind, str(self._model_id)
            answer = self._http.call("GET", "/v1/models")
            url = self._http.url("/v1/models")
            data = answer.get("data") if isinstance(answer, dict) else None
            if not isinstance(data, list) or not data or not all(isinstance(d, dict) for d in data):
                raise MalformedResponseError(url, "the answer has no non-empty 'data' list of models")
            ids = [d.get("id") for d in data]
            if not all(isinstance(i, str) and i for i in ids):
                raise MalformedResponseError(url, f"model ids are not strings: {ids!r}")
            wanted = self.settings.model_name
            if wanted is not None and wanted not in ids:
                raise ServerCapabilityError(url, f"the server has no model {wanted!r} (it lists {ids})")
            first = data[0]
            kind = self.settings.server
            if kind == "auto":
                owner = first.get("owned_by")
                if owner == "llamacpp" or "models" in answer:
                    kind = "llama.cpp"
                elif owner == "vllm":
                    kind = "vllm"
                elif owner == "me" and "permissions" in first:
                    kind = "llama-cpp-python"
                else:
                    kind = "openai"
            self._kind = kind
            self._model_id = wanted if wanted is not None else ids[0]
            return kind, self._model_id

    @property
    def kind(self) -> str:
        """The server kind (``"llama-cpp-python"``, ``"llama.cpp"``, ``"vllm"`` or ``"openai"``)."""
        return self.probe()[0]

    @property
    def model_id(self) -> str:
        """The model id the requests name (the server's first model unless ``model_name``)."""
        return self.probe()[1]

    @property
    def identifier(self) -> str:
        """``URL#model id`` (plus ``+adapter`` when one is in use): what scored, for run records."""
        return f"{self.url}#{self.model_id}" + (f"+{self._adapter}" if self._adapter else "")

    @property
    def version(self) -> int:
        """Changes whenever scores may change: another model id, adapter, or :meth:`invalidate`.

        It is a hash of :attr:`identifier` plus a counter; assigning a value sets the counter so
        that reading gives that value back (until the identifier changes).
        """
        return zlib.crc32(self.identifier.encode()) + self._generation

    @version.setter
    def version(self, value: int) -> None:
        self._generation = int(value) - zlib.crc32(self.identifier.encode())

    def invalidate(self) -> None:
        """Declare that the server's scores may have changed (new weights): bump :attr:`version`."""
        self._generation += 1

    def close(self) -> None:
        """Stop the worker threads (their connections close with them)."""
        pool, self._pool = self._pool, None
        if pool is not None:
            pool.submit(self._http.close)
            pool.shutdown(wait=True)

    def __del__(self) -> None:  # pragma: no cover - interpreter shutdown order varies
        pool = getattr(self, "_pool", None)
        if pool is not None:
            pool.shutdown(wait=False)

    # -- scoring ------------------------------------------------------------------------
    def _caps(self) -> _Caps:
        return _CAPS[self.kind]

    def mode_for(self, candidates: Sequence[str]) -> str:
        """The scoring mode used for these candidates: ``"next_token"``, ``"echo"``, or
        ``"chain"`` (multi-token candidates on a server without a usable ``echo``: one
        next-token request per candidate token prefix)."""
        if self.settings.mode != "auto":
            return self.settings.mode
        caps = self._caps()
        if self._all_single_tokens(tuple(candidates)):
            return "next_token"
        if caps.echo:
            return "echo"
        return "chain" if caps.tokenize is not None else "next_token"

    def _all_single_tokens(self, candidates: tuple[str, ...]) -> bool:
        """Whether the server's tokenizer makes each candidate one token (unknown: ``False``)."""
        known = self._single.get(candidates)
        if known is None:
            known = self._caps().tokenize is not None and all(len(self._pieces(c)) == 1 for c in candidates)
            self._single[candidates] = known
        return known

    def _pieces(self, text: str) -> list[str]:
        """The server's tokens of ``text`` (without special tokens), as text pieces that
        concatenate to ``text``.

        Raises:
            ServerCapabilityError: the server has no tokenize endpoint, or its pieces do not
                spell ``text`` (a candidate splitting inside a UTF-8 character).
        """
        cached = self._piece_cache.get(text)
        if cached is not None:
            return cached
        path = self._caps().tokenize
        url = self._http.url(path or "/tokenize")
        if path is None:
            raise ServerCapabilityError(url, f"a {self.kind} server has no tokenize endpoint")
        pieces: list[str] = []
        if self.kind == "llama.cpp":
            ans = self._http.call("POST", path, {"content": text, "add_special": False, "with_pieces": True})
            toks = ans.get("tokens") if isinstance(ans, dict) else None
            if not isinstance(toks, list) or not all(
                isinstance(t, dict) and isinstance(t.get("piece"), str) for t in toks
            ):
                raise MalformedResponseError(url, "the tokenize answer has no 'tokens' list of pieces")
            pieces = [t["piece"] for t in toks]
        elif self.kind == "llama-cpp-python":
            ans = self._http.call("POST", path, {"input": text})
            ids = ans.get("tokens") if isinstance(ans, dict) else None
            if not isinstance(ids, list) or not all(isinstance(i, int) for i in ids):
                raise MalformedResponseError(url, "the tokenize answer has no 'tokens' list of ids")
            for i in ids:
                d = self._http.call("POST", "/extras/detokenize", {"tokens": [i]})
                if not isinstance(d, dict) or not isinstance(d.get("text"), str):
                    raise MalformedResponseError(self._http.url("/extras/detokenize"), "no 'text' in the answer")
                pieces.append(d["text"])
        else:  # vLLM: ids only; a count is all that is needed to choose the mode
            ans = self._http.call("POST", path, {"model": self.model_id, "prompt": text, "add_special_tokens": False})
            ids = ans.get("tokens") if isinstance(ans, dict) else None
            if not isinstance(ids, list):
                raise MalformedResponseError(url, "the tokenize answer has no 'tokens' list")
            pieces = [text] if len(ids) == 1 else [""] * len(ids)
        if len(pieces) > 1 and "".join(pieces) != text and "".join(pieces[1:]) == text:
            pieces = pieces[1:]  # a BOS token the tokenizer added
        if self.kind != "vllm" and "".join(pieces) != text:
            raise ServerCapabilityError(url, f"the server's tokens {pieces!r} do not spell {text!r}")
        self._piece_cache[text] = pieces
        return pieces

    def _completions(self, payload: dict[str, Any]) -> Any:
        self.stats["requests"] += 1
        return self._http.call("POST", "/v1/completions", payload)

    def _run(self, jobs: Sequence[Callable[[], None]]) -> None:
        """Run ``jobs`` on the bounded pool; the first failure is raised, the rest cancelled."""
        if len(jobs) <= 1 or self.settings.concurrency == 1:
            for job in jobs:
                job()
            return
        if self._pool is None:
            self._pool = ThreadPoolExecutor(
                max_workers=self.settings.concurrency, thread_name_prefix="instructmpc-served"
            )
        futures: list[Future[None]] = [self._pool.submit(job) for job in jobs]
        _, pending = wait(futures, return_when=FIRST_EXCEPTION)
        for f in pending:
            f.cancel()
        for f in futures:
            if f.done() and not f.cancelled() and f.exception() is not None:
                wait(pending)  # let in-flight requests finish before the caller moves on
                raise f.exception()  # type: ignore[misc]

    def _next_token_payload(self, prompts: Sequence[str], n: int) -> dict[str, Any]:
        payload: dict[str, Any] = {
            "model": self.model_id,
            "prompt": list(prompts) if len(prompts) > 1 or self._caps().prompt_lists else prompts[0],
            "max_tokens": 1,
            "temperature": 0.0,
            "logprobs": n,
        }
        # The generated token must not be end-of-text: llama-cpp-python then returns no
        # log-probs at all. These settings act on the sampler only; the log-probs reported
        # are the model's unmodified ones on each server.
        if self.kind == "llama.cpp":
            payload["n_probs"] = n  # its native name; the OpenAI alias maps to it too
            payload["cache_prompt"] = True
            payload["ignore_eos"] = True
        else:
            payload["min_tokens"] = 1
        return payload

    def _score_next_token(self, prompts: list[str], candidates: Sequence[str]) -> NDArray[np.float64]:
        caps = self._caps()
        url = self._http.url("/v1/completions")
        s = self.settings
        per = s.prompts_per_request or (16 if caps.prompt_lists else 1)
        if not caps.prompt_lists:
            per = 1
        n_max = min(caps.max_top, s.max_top_logprobs or caps.max_top)
        key = tuple(candidates)
        out = np.empty((len(prompts), len(candidates)), dtype=np.float64)

        def fill(row: int, top: dict[str, float], final: bool) -> bool:
            missing = [c for c in candidates if c not in top]
            if missing and final:
                raise CandidateMissingError(
                    url,
                    f"candidate {missing[0]!r} is not among the top {n_max} next tokens"
                    " (is it more than one token? mode='auto' finds out where the server can tokenize)",
                    missing[0],
                )
            if missing:
                return False
            out[row] = [top[c] for c in candidates]
            # Learn how deep the candidates sit, so later requests ask for enough at once (a
            # large N costs the server time: it detokenizes and sends every listed token).
            worst = float(out[row].min())
            rank = 1 + sum(1 for v in top.values() if v > worst)
            with self._lock:
                self._top_hint[key] = min(n_max, max(self._top_hint.get(key, 0), 2 * rank))
            return True

        def n_first() -> int:
            return min(max(s.top_logprobs, len(candidates), self._top_hint.get(key, 0)), n_max)

        retry: list[int] = []
        retry_lock = threading.Lock()

        def first(start: int) -> Callable[[], None]:
            def job() -> None:
                chunk = prompts[start : start + per]
                n = n_first()
                ans = self._completions(self._next_token_payload(chunk, n))
                for i, ch in enumerate(_choices(ans, url, len(chunk))):
                    if not fill(start + i, _top_next(ch, caps.fmt, url), final=n >= n_max):
                        with retry_lock:
                            retry.append(start + i)

            return job

        jobs = [first(st) for st in range(0, len(prompts), per)]
        if key not in self._top_hint and len(jobs) > 1:
            self._run(jobs[:1])  # learns the depth of the candidates before the rest go out
            self._run(self._retry_full(retry, prompts, n_max, fill, caps.fmt, url))
            retry.clear()
            jobs = jobs[1:]
        self._run(jobs)
        self._run(self._retry_full(retry, prompts, n_max, fill, caps.fmt, url))
        return out

    def _retry_full(
        self,
        rows: list[int],
        prompts: list[str],
        n_max: int,
        fill: Callable[[int, dict[str, float], bool], bool],
        fmt: str,
        url: str,
    ) -> list[Callable[[], None]]:
        """Jobs that ask again, with the largest N, for the prompts whose candidates were missing."""
        self.stats["retried_top_n"] += len(rows)

        def again(row: int) -> Callable[[], None]:
            def job() -> None:
                ans = self._completions(self._next_token_payload([prompts[row]], n_max))
                fill(row, _top_next(_choices(ans, url, 1)[0], fmt, url), True)

            return job

        return [again(r) for r in sorted(rows)]

    def _score_chain(self, prompts: list[str], candidates: Sequence[str]) -> NDArray[np.float64]:
        """Multi-token candidates by next-token requests: ``log p(t1..tq | x) = Σ_k log p(t_k |
        x + t1..t_{k-1})``, one request per prompt and distinct candidate prefix (shared by
        candidates that start alike). The server tokenizes ``x + t1..t_{k-1}`` as text; with a
        BPE tokenizer that splits before spaces and punctuation this gives the same tokens."""
        pieces = {c: self._pieces(c) for c in candidates}
        needed: dict[str, set[str]] = {}
        for p in pieces.values():
            for k, piece in enumerate(p):
                needed.setdefault("".join(p[:k]), set()).add(piece)
        tables: dict[str, tuple[list[str], NDArray[np.float64]]] = {}
        for ext, nexts in needed.items():
            order = sorted(nexts)
            tables[ext] = (order, self._score_next_token([pr + ext for pr in prompts], order))
        out = np.zeros((len(prompts), len(candidates)), dtype=np.float64)
        for j, c in enumerate(candidates):
            p = pieces[c]
            for k, piece in enumerate(p):
                order, lp = tables["".join(p[:k])]
                out[:, j] += lp[:, order.index(piece)]
        return out

    def _score_echo(self, prompts: list[str], candidates: Sequence[str]) -> NDArray[np.float64]:
        caps = self._caps()
        url = self._http.url("/v1/completions")
        if not caps.echo:
            raise ServerCapabilityError(
                url, f"a {self.kind} server cannot score by echo (see docs/served.md); use mode='next_token'"
            )
        out = np.empty((len(prompts), len(candidates)), dtype=np.float64)
        pairs = [(i, j) for i in range(len(prompts)) for j in range(len(candidates))]
        per = max(1, self.settings.prompts_per_request or 16)

        def job_for(chunk: list[tuple[int, int]]) -> Callable[[], None]:
            def job() -> None:
                texts = [prompts[i] + candidates[j] for i, j in chunk]
                payload = {
                    "model": self.model_id,
                    "prompt": texts if len(texts) > 1 else texts[0],
                    "max_tokens": 1,
                    "temperature": 0.0,
                    "logprobs": 1,
                    "echo": True,
                }
                ans = self._completions(payload)
                for (i, j), ch in zip(chunk, _choices(ans, url, len(chunk)), strict=True):
                    out[i, j] = _echo_candidate_lp(ch, candidates[j], 1, url)

            return job

        self._run([job_for(pairs[k : k + per]) for k in range(0, len(pairs), per)])
        return out

    def score(self, prefix: str, suffixes: Sequence[str], candidates: Sequence[str]) -> NDArray[np.float64]:
        """See :meth:`ScoringBackend.score`: ``(B, S)`` log-probabilities of ``candidates``
        after ``prefix + suffixes[b]``, read from the server.

        Raises:
            InvalidArgumentError: no candidates, or an empty prompt.
            ServerError: a subclass naming the URL and the reason (see the module docstring).
        """
        if len(candidates) == 0:
            raise InvalidArgumentError("candidates", "at least one candidate is required")
        if len(set(candidates)) != len(candidates):
            raise InvalidArgumentError("candidates", "candidates must be distinct")
        prompts = [prefix + s for s in suffixes]
        if any(not p for p in prompts):
            raise InvalidArgumentError("suffixes", "an empty prompt cannot be scored")
        if not prompts:
            return np.empty((0, len(candidates)), dtype=np.float64)
        mode = self.mode_for(candidates)
        if mode == "echo":
            out = self._score_echo(prompts, candidates)
        elif mode == "chain":
            out = self._score_chain(prompts, candidates)
        else:
            out = self._score_next_token(prompts, candidates)
        if not np.all(np.isfinite(out)):
            raise MalformedResponseError(self._http.url("/v1/completions"), "a candidate has log-probability -inf")
        return out

    # -- adapters -----------------------------------------------------------------------
    def load_adapter(
        self, adapter_dir: str | os.PathLike[str], *, base_config: str | os.PathLike[str] | None = None
    ) -> str:
        """Make the server score with the LoRA adapter in ``adapter_dir`` (a peft directory,
        as :func:`instructmpc.finetune.dpo.save_adapter` writes).

        * vLLM: ``POST /v1/load_lora_adapter`` with the directory (the server must see the same
          path; it must run with ``--enable-lora`` and runtime LoRA updating allowed); requests
          then name the adapter as their model.
        * llama-cpp-python: converted to GGUF (:mod:`instructmpc.finetune.gguf_lora`); its
          server loads LoRA only at start-up, so this needs ``process`` (a server this process
          started), which is restarted with ``--lora_path``.
        * llama.cpp's server: converted to GGUF; it loads LoRA files only at start-up
          (``--lora``), and ``POST /lora-adapters`` sets the scales of those: the adapter is
          enabled if the server was started with this file, else :class:`AdapterUnsupportedError`.

        Returns:
            the adapter's name in :attr:`identifier`.

        Raises:
            AdapterUnsupportedError: this server cannot take the adapter (score locally).
            ModelLoadError: the directory is not a convertible adapter.
        """
        path = Path(adapter_dir).resolve()
        kind = self.kind
        name = f"{path.name}-{_dir_digest(path)}"
        if kind == "vllm":
            self._http.call("POST", "/v1/load_lora_adapter", {"lora_name": name, "lora_path": str(path)})
            self.settings = _replace(self.settings, model_name=name)
            self.probe(refresh=True)
        elif kind in ("llama-cpp-python", "llama.cpp"):
            from .gguf_lora import convert_lora_to_gguf

            gguf = convert_lora_to_gguf(path, path / "adapter.gguf", base_config=base_config)
            if kind == "llama-cpp-python":
                if self.process is None or not hasattr(self.process, "restart"):
                    raise AdapterUnsupportedError(
                        self.url,
                        "llama-cpp-python's server loads a LoRA only at start-up (--lora_path) and has no"
                        f" endpoint to change it; start it with --lora_path {gguf}, or score locally",
                    )
                self.process.restart(lora_path=gguf)
                self.probe(refresh=True)
            else:
                self._enable_llama_cpp_lora(gguf)
        else:
            raise AdapterUnsupportedError(self.url, "this OpenAI-compatible server has no known way to load an adapter")
        self._adapter = name
        self.invalidate()
        return name

    def _enable_llama_cpp_lora(self, gguf: Path) -> None:
        url = self._http.url("/lora-adapters")
        listed = self._http.call("GET", "/lora-adapters")
        if not isinstance(listed, list):
            raise MalformedResponseError(url, "GET /lora-adapters did not return a list")
        match = [a for a in listed if isinstance(a, dict) and Path(str(a.get("path", ""))).resolve() == gguf.resolve()]
        if not match:
            raise AdapterUnsupportedError(
                url,
                f"llama.cpp's server loads LoRA files only at start-up; restart it with --lora {gguf},"
                " or score locally",
            )
        scales = [{"id": a.get("id"), "scale": 1.0 if a in match else 0.0} for a in listed if isinstance(a, dict)]
        self._http.call("POST", "/lora-adapters", scales)


def push_adapter(
    l2d: Any,
    adapter_dir: str | os.PathLike[str],
    local_backend: Any,
    *,
    base_config: str | os.PathLike[str] | None = None,
) -> str:
    """After a DPO round, make ``l2d`` score with the new adapter: on its server if the server
    can take it (:meth:`ServedBackend.load_adapter`), else locally.

    Args:
        l2d: a :class:`~instructmpc.l2d.LanguageToDistribution` (or anything with a ``backend``
            attribute) that scores with a :class:`ServedBackend`.
        adapter_dir: the adapter :func:`~instructmpc.finetune.dpo.save_adapter` wrote.
        local_backend: the local backend that was trained (it holds the tuned model); the L2D
            switches to it when the server cannot take the adapter.
        base_config: passed to :meth:`ServedBackend.load_adapter`.

    Returns:
        ``"served"`` or ``"local"``; the switch to local scoring is announced with an
        :class:`AdapterFallbackWarning` naming the reason.
    """
    import warnings

    backend = l2d.backend
    if not isinstance(backend, ServedBackend):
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


def _replace(settings: ServedSettings, **changes: Any) -> ServedSettings:
    from dataclasses import replace

    return replace(settings, **changes)


def _dir_digest(path: Path) -> str:
    """Short digest of an adapter's weights file, so two rounds' adapters get distinct names."""
    weights = path / "adapter_model.safetensors"
    h = zlib.crc32(weights.read_bytes()) if weights.is_file() else zlib.crc32(str(path).encode())
    return f"{h:08x}"


def backend_from_url(url: str, options: Mapping[str, Any] | None = None) -> ServedBackend:
    """A :class:`ServedBackend` for ``url`` with :class:`ServedSettings` fields from ``options``."""
    try:
        settings = ServedSettings(**dict(options or {}))
    except TypeError as exc:
        raise InvalidArgumentError("served_options", str(exc)) from None
    return ServedBackend(url, settings)
