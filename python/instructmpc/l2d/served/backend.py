"""The served backend: :class:`ServedBackend`, a :class:`~instructmpc.l2d.ScoringBackend` whose
model runs on an OpenAI-compatible completions server (see :mod:`instructmpc.l2d.served`)."""

from __future__ import annotations

import os
import threading
import urllib.parse
import zlib
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import numpy as np
from numpy.typing import NDArray

from ...errors import InvalidArgumentError, MalformedResponseError, ServerCapabilityError
from ..backend import is_server_url
from . import modes
from .protocol import detect_server_kind, model_ids, token_ids, token_pieces
from .settings import SERVER_CAPS, ServedSettings, ServerCaps
from .transport import HttpTransport, JobPool

__all__ = ["ServedBackend", "backend_from_url"]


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
        self.transport = HttpTransport(
            urllib.parse.urlunsplit((parts.scheme, parts.netloc, root, "", "")), self.settings
        )
        self._lock = threading.Lock()
        self._pool = JobPool(self.settings.concurrency)
        self._kind: str | None = None
        self._model_id: str | None = None
        self._adapter: str = ""
        self._generation = 0
        self._single: dict[tuple[str, ...], bool] = {}
        self._piece_cache: dict[str, list[str]] = {}
        self._top_hint = modes.TopNDepths()  # candidates -> N that covered them so far
        self.stats = {"requests": 0, "retried_top_n": 0}

    # -- identity -----------------------------------------------------------------------
    def probe(self, *, refresh: bool = False) -> tuple[str, str]:
        """``(server kind, model id)`` from ``GET /v1/models`` (cached unless ``refresh``)."""
        with self._lock:
            if self._kind is not None and not refresh:
                return self._kind, str(self._model_id)
            answer = self.transport.call("GET", "/v1/models")
            url = self.transport.url("/v1/models")
            ids = model_ids(answer, url)
            wanted = self.settings.model_name
            if wanted is not None and wanted not in ids:
                raise ServerCapabilityError(url, f"the server has no model {wanted!r} (it lists {ids})")
            kind: str = self.settings.server
            if kind == "auto":
                kind = detect_server_kind(answer)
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
        self._pool.close(on_worker=self.transport.close)

    # -- what the scoring modes use (modes.CompletionsClient) ----------------------------
    @property
    def caps(self) -> ServerCaps:
        """What this kind of server can do."""
        return SERVER_CAPS[self.kind]

    @property
    def completions_url(self) -> str:
        """The URL of ``POST /v1/completions`` (as errors name it)."""
        return self.transport.url("/v1/completions")

    def complete(self, payload: dict[str, Any]) -> Any:
        """``POST /v1/completions`` with ``payload``; the decoded answer (counted in ``stats``)."""
        self.stats["requests"] += 1
        return self.transport.call("POST", "/v1/completions", payload)

    def run_jobs(self, jobs: Sequence[Callable[[], None]]) -> None:
        """Run ``jobs`` on the bounded pool; the first failure is raised, the rest cancelled."""
        self._pool.run(jobs)

    def pieces(self, text: str) -> list[str]:
        """The server's tokens of ``text`` (without special tokens), as text pieces that
        concatenate to ``text`` (vLLM gives ids only: there, only their count is right).

        Raises:
            ServerCapabilityError: the server has no tokenize endpoint, or its pieces do not
                spell ``text`` (a candidate splitting inside a UTF-8 character).
        """
        cached = self._piece_cache.get(text)
        if cached is not None:
            return cached
        path = self.caps.tokenize
        url = self.transport.url(path or "/tokenize")
        if path is None:
            raise ServerCapabilityError(url, f"a {self.kind} server has no tokenize endpoint")
        pieces: list[str] = []
        if self.kind == "llama.cpp":
            ans = self.transport.call("POST", path, {"content": text, "add_special": False, "with_pieces": True})
            pieces = token_pieces(ans, url)
        elif self.kind == "llama-cpp-python":
            ids = token_ids(self.transport.call("POST", path, {"input": text}), url)
            for i in ids:
                d = self.transport.call("POST", "/extras/detokenize", {"tokens": [i]})
                if not isinstance(d, dict) or not isinstance(d.get("text"), str):
                    raise MalformedResponseError(self.transport.url("/extras/detokenize"), "no 'text' in the answer")
                pieces.append(d["text"])
        else:  # vLLM: ids only; a count is all that is needed to choose the mode
            payload = {"model": self.model_id, "prompt": text, "add_special_tokens": False}
            ids = token_ids(self.transport.call("POST", path, payload), url, ints=False)
            pieces = [text] if len(ids) == 1 else [""] * len(ids)
        if len(pieces) > 1 and "".join(pieces) != text and "".join(pieces[1:]) == text:
            pieces = pieces[1:]  # a BOS token the tokenizer added
        if self.kind != "vllm" and "".join(pieces) != text:
            raise ServerCapabilityError(url, f"the server's tokens {pieces!r} do not spell {text!r}")
        self._piece_cache[text] = pieces
        return pieces

    # -- scoring ------------------------------------------------------------------------
    def mode_for(self, candidates: Sequence[str]) -> str:
        """The scoring mode used for these candidates: ``"next_token"``, ``"echo"``, or
        ``"chain"`` (multi-token candidates on a server without a usable ``echo``: one
        next-token request per candidate token prefix)."""
        if self.settings.mode != "auto":
            return self.settings.mode
        caps = self.caps
        if self._all_single_tokens(tuple(candidates)):
            return "next_token"
        if caps.echo:
            return "echo"
        return "chain" if caps.tokenize is not None else "next_token"

    def _all_single_tokens(self, candidates: tuple[str, ...]) -> bool:
        """Whether the server's tokenizer makes each candidate one token (unknown: ``False``)."""
        known = self._single.get(candidates)
        if known is None:
            known = self.caps.tokenize is not None and all(len(self.pieces(c)) == 1 for c in candidates)
            self._single[candidates] = known
        return known

    def score(self, prefix: str, suffixes: Sequence[str], candidates: Sequence[str]) -> NDArray[np.float64]:
        """See :meth:`ScoringBackend.score`: ``(B, S)`` log-probabilities of ``candidates``
        after ``prefix + suffixes[b]``, read from the server.

        Raises:
            InvalidArgumentError: no candidates, or an empty prompt.
            ServerError: a subclass naming the URL and the reason (see :mod:`instructmpc.l2d.served`).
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
            out = modes.score_echo(self, prompts, candidates)
        elif mode == "chain":
            out = modes.score_chain(self, self._top_hint, prompts, candidates)
        else:
            out = modes.score_next_token(self, self._top_hint, prompts, candidates)
        if not np.all(np.isfinite(out)):
            raise MalformedResponseError(self.completions_url, "a candidate has log-probability -inf")
        return out

    def score_texts(self, prompts: Sequence[str], texts: Sequence[str]) -> NDArray[np.float64]:
        """See :meth:`~instructmpc.l2d.backend.ChannelBackend.score_texts` (the channel reader):
        ``(B, P)`` with ``[b, p] = log p(texts[b] | prompts[p])``, read by ``echo`` (one
        completion of ``prompts[p] + texts[b]`` per pair, the echoed log-probs of the text's
        tokens summed), whatever :attr:`ServedSettings.mode` says (that chooses how candidates
        are scored).

        Raises:
            InvalidArgumentError: no prompts, or an empty prompt.
            ServerCapabilityError: the server has no usable ``echo`` (llama-cpp-python, whose
                echoed log-probs are shifted by one position for models without a BOS token,
                and llama.cpp's server, which has none): a context of ``L`` tokens would cost
                ``L`` next-token requests per scenario over the whole vocabulary (``chain``),
                so it is refused; score the channel reader locally (a Hugging Face model) or on
                vLLM.
            ServerError: a subclass naming the URL and the reason.
        """
        if len(prompts) == 0:
            raise InvalidArgumentError("prompts", "at least one prompt is required")
        if any(not p for p in prompts):
            raise InvalidArgumentError("prompts", "a channel prompt cannot be empty")
        if len(texts) == 0:
            return np.empty((0, len(prompts)), dtype=np.float64)
        if any(not t for t in texts):
            raise InvalidArgumentError("texts", "a text to score cannot be empty")
        if not self.caps.echo:
            raise ServerCapabilityError(
                self.completions_url,
                f"a {self.kind} server cannot score whole contexts for scoring='channel': it has no usable echo "
                "(see docs/served.md), and chaining next-token requests costs one request per context token "
                "and scenario; score the channel reader with a local model or on vLLM",
            )
        out = modes.score_echo(self, list(prompts), list(texts)).T.copy()
        if not np.all(np.isfinite(out)):
            raise MalformedResponseError(self.completions_url, "a text has log-probability -inf")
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
        * llama-cpp-python: converted to GGUF (:mod:`instructmpc.l2d.served.gguf_lora`); its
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
        from .adapters import put_on_server

        self._adapter = put_on_server(self, adapter_dir, base_config=base_config)
        self.invalidate()
        return self._adapter


def backend_from_url(url: str, options: Mapping[str, Any] | None = None) -> ServedBackend:
    """A :class:`ServedBackend` for ``url`` with :class:`ServedSettings` fields from ``options``."""
    try:
        settings = ServedSettings(**dict(options or {}))
    except TypeError as exc:
        raise InvalidArgumentError("served_options", str(exc)) from None
    return ServedBackend(url, settings)
