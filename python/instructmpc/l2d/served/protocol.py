"""Reading the servers' answers: the model list, tokenize answers, completions choices and their
log-probabilities. Anything that is not what the API promises is a
:class:`~instructmpc.errors.MalformedResponseError` naming the URL."""

from __future__ import annotations

from typing import Any

import numpy as np

from ...errors import CandidateMissingError, MalformedResponseError

__all__ = [
    "choices",
    "detect_server_kind",
    "echo_candidate_lp",
    "log_prob",
    "model_ids",
    "token_ids",
    "token_pieces",
    "top_next",
]


def log_prob(value: Any, url: str, what: str) -> float:
    """A log-probability from JSON: a finite number <= 0 (tiny positive rounding allowed)."""
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise MalformedResponseError(url, f"{what} is not a number: {value!r}")
    v = float(value)
    if not np.isfinite(v) and v != -np.inf:
        raise MalformedResponseError(url, f"{what} is not finite: {value!r}")
    if v > 1e-4:
        raise MalformedResponseError(url, f"{what} is a positive log-probability: {value!r}")
    return min(v, 0.0)


# -- /v1/models -----------------------------------------------------------------------------
def model_ids(answer: Any, url: str) -> list[str]:
    """The model ids a ``GET /v1/models`` answer lists (at least one), in its order."""
    data = answer.get("data") if isinstance(answer, dict) else None
    if not isinstance(data, list) or not data or not all(isinstance(d, dict) for d in data):
        raise MalformedResponseError(url, "the answer has no non-empty 'data' list of models")
    ids = [d.get("id") for d in data]
    if not all(isinstance(i, str) and i for i in ids):
        raise MalformedResponseError(url, f"model ids are not strings: {ids!r}")
    return [str(i) for i in ids]


def detect_server_kind(answer: dict[str, Any]) -> str:
    """The server kind a (valid, see :func:`model_ids`) ``/v1/models`` answer shows: its first
    model's ``owned_by`` (``"llamacpp"``, ``"vllm"``, or ``"me"`` with ``permissions`` for
    llama-cpp-python), or llama.cpp's extra ``models`` list; ``"openai"`` otherwise."""
    first = answer["data"][0]
    owner = first.get("owned_by")
    if owner == "llamacpp" or "models" in answer:
        return "llama.cpp"
    if owner == "vllm":
        return "vllm"
    if owner == "me" and "permissions" in first:
        return "llama-cpp-python"
    return "openai"


# -- tokenize endpoints -----------------------------------------------------------------------
def token_pieces(answer: Any, url: str) -> list[str]:
    """The text pieces of llama.cpp's ``POST /tokenize`` answer (``with_pieces``)."""
    toks = answer.get("tokens") if isinstance(answer, dict) else None
    if not isinstance(toks, list) or not all(isinstance(t, dict) and isinstance(t.get("piece"), str) for t in toks):
        raise MalformedResponseError(url, "the tokenize answer has no 'tokens' list of pieces")
    return [t["piece"] for t in toks]


def token_ids(answer: Any, url: str, *, ints: bool = True) -> list[Any]:
    """The ``tokens`` list of a tokenize answer (checked to be ints when ``ints``)."""
    ids = answer.get("tokens") if isinstance(answer, dict) else None
    if ints:
        if not isinstance(ids, list) or not all(isinstance(i, int) for i in ids):
            raise MalformedResponseError(url, "the tokenize answer has no 'tokens' list of ids")
    elif not isinstance(ids, list):
        raise MalformedResponseError(url, "the tokenize answer has no 'tokens' list")
    return ids


# -- /v1/completions ------------------------------------------------------------------------
def choices(answer: Any, url: str, n: int) -> list[dict[str, Any]]:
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


def top_next(choice: dict[str, Any], fmt: str, url: str) -> dict[str, float]:
    """``{token text: log-prob}`` of the first generated position of a choice.

    Args:
        fmt: ``"openai"`` (``logprobs.top_logprobs[0]`` is a mapping) or ``"llama.cpp"``
            (``logprobs.content[0].top_logprobs`` is a list of ``{token, logprob}``).
    """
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
            out.setdefault(t["token"], log_prob(t.get("logprob"), url, f"log-prob of {t['token']!r}"))
        return out
    top_list = lp.get("top_logprobs")
    if not isinstance(top_list, list) or not top_list or not isinstance(top_list[0], dict):
        raise MalformedResponseError(url, "'logprobs.top_logprobs' is missing or empty")
    for tok, v in top_list[0].items():
        out[str(tok)] = log_prob(v, url, f"log-prob of {tok!r}")
    return out


def echo_candidate_lp(choice: dict[str, Any], candidate: str, generated: int, url: str) -> float:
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
                return float(sum(log_prob(lps[i], url, f"log-prob of token {i}") for i in range(start, end)))
            if len(text) >= len(candidate) or not candidate.endswith(text):
                break
    raise CandidateMissingError(url, f"the echoed tokens do not end with the candidate {candidate!r}", candidate)
