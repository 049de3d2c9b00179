"""The served backend's scoring modes: ``next_token`` (top-N of the next token), ``echo`` (the
prompt's own log-probabilities) and ``chain`` (next-token requests along a multi-token
candidate); see :mod:`instructmpc.l2d.served` for when each is used.

Each mode turns ``B`` full prompts and ``S`` candidates into a ``(B, S)`` float64 array of
log-probabilities, sending its requests through a :class:`CompletionsClient`.
"""

from __future__ import annotations

import threading
from collections.abc import Callable, Sequence
from typing import Any, Protocol

import numpy as np
from numpy.typing import NDArray

from ...errors import CandidateMissingError, ServerCapabilityError
from .protocol import choices, echo_candidate_lp, top_next
from .settings import ServedSettings, ServerCaps

__all__ = ["CompletionsClient", "TopNDepths", "next_token_payload", "score_chain", "score_echo", "score_next_token"]


class CompletionsClient(Protocol):
    """What the scoring modes need from a served backend (:class:`~.backend.ServedBackend`)."""

    @property
    def settings(self) -> ServedSettings: ...

    @property
    def kind(self) -> str: ...

    @property
    def model_id(self) -> str: ...

    @property
    def caps(self) -> ServerCaps: ...

    @property
    def completions_url(self) -> str: ...

    @property
    def stats(self) -> dict[str, int]: ...

    def complete(self, payload: dict[str, Any]) -> Any:
        """``POST /v1/completions`` with ``payload``; the decoded answer."""
        ...

    def run_jobs(self, jobs: Sequence[Callable[[], None]]) -> None:
        """Run ``jobs`` on the bounded pool (the first failure is raised)."""
        ...

    def pieces(self, text: str) -> list[str]:
        """The server's tokens of ``text``, as text pieces."""
        ...


class TopNDepths(dict[tuple[str, ...], int]):
    """Candidates -> the ``N`` that covered them so far: later requests ask for that many at once
    (a large ``N`` costs the server time: it detokenizes and sends every listed token)."""

    def __init__(self) -> None:
        super().__init__()
        self._lock = threading.Lock()

    def learn(self, key: tuple[str, ...], n: int, cap: int) -> None:
        """Remember that ``n`` top tokens are needed for ``key`` (the largest seen is kept, at
        most ``cap``: the server's largest ``N``)."""
        with self._lock:
            self[key] = min(cap, max(self.get(key, 0), n))


def next_token_payload(client: CompletionsClient, prompts: Sequence[str], n: int) -> dict[str, Any]:
    """The request body asking for the top-``n`` log-probabilities of the token after each prompt."""
    payload: dict[str, Any] = {
        "model": client.model_id,
        "prompt": list(prompts) if len(prompts) > 1 or client.caps.prompt_lists else prompts[0],
        "max_tokens": 1,
        "temperature": 0.0,
        "logprobs": n,
    }
    # The generated token must not be end-of-text: llama-cpp-python then returns no
    # log-probs at all. These settings act on the sampler only; the log-probs reported
    # are the model's unmodified ones on each server.
    if client.kind == "llama.cpp":
        payload["n_probs"] = n  # its native name; the OpenAI alias maps to it too
        payload["cache_prompt"] = True
        payload["ignore_eos"] = True
    else:
        payload["min_tokens"] = 1
    return payload


def score_next_token(
    client: CompletionsClient, depths: TopNDepths, prompts: list[str], candidates: Sequence[str]
) -> NDArray[np.float64]:
    """``(B, S)``: each candidate's log-probability as the token after each prompt (every
    candidate must be one token); a prompt whose candidates are not all in the first top-``N``
    is asked again with the largest ``N`` the server allows.

    Raises:
        CandidateMissingError: a candidate is not among the largest top-``N``.
    """
    caps = client.caps
    url = client.completions_url
    s = client.settings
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
        # learn how deep the candidates sit, so later requests ask for enough at once
        worst = float(out[row].min())
        rank = 1 + sum(1 for v in top.values() if v > worst)
        depths.learn(key, 2 * rank, n_max)
        return True

    def n_first() -> int:
        return min(max(s.top_logprobs, len(candidates), depths.get(key, 0)), n_max)

    retry: list[int] = []
    retry_lock = threading.Lock()

    def first(start: int) -> Callable[[], None]:
        def job() -> None:
            chunk = prompts[start : start + per]
            n = n_first()
            ans = client.complete(next_token_payload(client, chunk, n))
            for i, ch in enumerate(choices(ans, url, len(chunk))):
                if not fill(start + i, top_next(ch, caps.fmt, url), final=n >= n_max):
                    with retry_lock:
                        retry.append(start + i)

        return job

    jobs = [first(st) for st in range(0, len(prompts), per)]
    if key not in depths and len(jobs) > 1:
        client.run_jobs(jobs[:1])  # learns the depth of the candidates before the rest go out
        client.run_jobs(_retry_full(client, retry, prompts, n_max, fill))
        retry.clear()
        jobs = jobs[1:]
    client.run_jobs(jobs)
    client.run_jobs(_retry_full(client, retry, prompts, n_max, fill))
    return out


def _retry_full(
    client: CompletionsClient,
    rows: list[int],
    prompts: list[str],
    n_max: int,
    fill: Callable[[int, dict[str, float], bool], bool],
) -> list[Callable[[], None]]:
    """Jobs that ask again, with the largest N, for the prompts whose candidates were missing."""
    client.stats["retried_top_n"] += len(rows)
    url, fmt = client.completions_url, client.caps.fmt

    def again(row: int) -> Callable[[], None]:
        def job() -> None:
            ans = client.complete(next_token_payload(client, [prompts[row]], n_max))
            fill(row, top_next(choices(ans, url, 1)[0], fmt, url), True)

        return job

    return [again(r) for r in sorted(rows)]


def score_chain(
    client: CompletionsClient, depths: TopNDepths, prompts: list[str], candidates: Sequence[str]
) -> NDArray[np.float64]:
    """Multi-token candidates by next-token requests: ``log p(t1..tq | x) = Σ_k log p(t_k |
    x + t1..t_{k-1})``, one request per prompt and distinct candidate prefix (shared by
    candidates that start alike). The server tokenizes ``x + t1..t_{k-1}`` as text; with a
    BPE tokenizer that splits before spaces and punctuation this gives the same tokens."""
    pieces = {c: client.pieces(c) for c in candidates}
    needed: dict[str, set[str]] = {}
    for p in pieces.values():
        for k, piece in enumerate(p):
            needed.setdefault("".join(p[:k]), set()).add(piece)
    tables: dict[str, tuple[list[str], NDArray[np.float64]]] = {}
    for ext, nexts in needed.items():
        order = sorted(nexts)
        tables[ext] = (order, score_next_token(client, depths, [pr + ext for pr in prompts], order))
    out = np.zeros((len(prompts), len(candidates)), dtype=np.float64)
    for j, c in enumerate(candidates):
        p = pieces[c]
        for k, piece in enumerate(p):
            order, lp = tables["".join(p[:k])]
            out[:, j] += lp[:, order.index(piece)]
    return out


def score_echo(client: CompletionsClient, prompts: list[str], candidates: Sequence[str]) -> NDArray[np.float64]:
    """One request per (prompt, candidate) on ``prompt + candidate`` with ``echo``: the sum of
    the echoed log-probabilities of the candidate's tokens.

    Raises:
        ServerCapabilityError: the server's echo is not usable (see ``docs/served.md``).
    """
    caps = client.caps
    url = client.completions_url
    if not caps.echo:
        raise ServerCapabilityError(
            url, f"a {client.kind} server cannot score by echo (see docs/served.md); use mode='next_token'"
        )
    out = np.empty((len(prompts), len(candidates)), dtype=np.float64)
    pairs = [(i, j) for i in range(len(prompts)) for j in range(len(candidates))]
    per = max(1, client.settings.prompts_per_request or 16)

    def job_for(chunk: list[tuple[int, int]]) -> Callable[[], None]:
        def job() -> None:
            texts = [prompts[i] + candidates[j] for i, j in chunk]
            payload = {
                "model": client.model_id,
                "prompt": texts if len(texts) > 1 else texts[0],
                "max_tokens": 1,
                "temperature": 0.0,
                "logprobs": 1,
                "echo": True,
            }
            ans = client.complete(payload)
            for (i, j), ch in zip(chunk, choices(ans, url, len(chunk)), strict=True):
                out[i, j] = echo_candidate_lp(ch, candidates[j], 1, url)

        return job

    client.run_jobs([job_for(pairs[k : k + per]) for k in range(0, len(pairs), per)])
    return out
