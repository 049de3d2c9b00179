"""Language-to-Distribution (L2D): contexts -> scenario probabilities -> disturbance predictions."""

from __future__ import annotations

import os
import re
import unicodedata
import warnings
from collections import OrderedDict
from collections.abc import Mapping, Sequence
from typing import Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from .backend import ChannelBackend, ScoringBackend, fails_loudly, resolve_backend
from .channel import channel_prompt, check_descriptions
from .errors import InvalidArgumentError, ScoringFallbackWarning
from .scenarios import ScenarioLibrary, as_trajectories

__all__ = ["LanguageToDistribution", "sanitize_context"]

_WS = re.compile(r"\s+")


def sanitize_context(text: str, max_chars: int = 2000) -> str:
    """Make a context safe to splice into the prompt template.

    Control and format characters become spaces, whitespace runs collapse to one space (so a
    context cannot fake new prompt lines), and the result is cut to ``max_chars`` characters.
    Non-ASCII letters are kept.
    """
    if not isinstance(text, str):
        raise InvalidArgumentError("contexts", f"each context must be a str, got {type(text).__name__}")
    cleaned = "".join(" " if unicodedata.category(ch) in ("Cc", "Cf", "Cs", "Co", "Zl", "Zp") else ch for ch in text)
    cleaned = _WS.sub(" ", cleaned).strip()
    return cleaned[:max_chars].rstrip()


class LanguageToDistribution:
    """The paper's L2D module ``g_θ``: ``p(s | c)`` from a causal LM, ``ŵ = Σ_s p(s|c) w^s``.

    The prompt of context ``c`` is (the paper's template; see ``docs/design.md``)::

        {task}.\\n
        Given the current context: {example_1}, the expected scenario is {name_1}.\\n   (few-shot)
        ...
        Given the current context: {c}, the expected scenario is

    and the score of scenario ``s`` is the LM's log-probability of the continuation ``" " + s``
    (sum over tokens if several); a softmax over scenarios gives ``p(s|c)``. This is the
    ``"direct"`` reader (the default).

    The ``"channel"`` reader (noisy channel, Min et al. 2022; :mod:`instructmpc.l2d.channel`)
    states each scenario in words and scores the context instead: ``score_s = log p(" " + c |
    prompt_s)`` with one prompt per scenario (:attr:`channel_prompts`)::

        {task}.\n
        The expected scenario is {name}: {description}.\n
        The current context:

    and ``p(s|c) ∝ exp(score_s) · prior_s``. It costs about ``S`` times the direct reader's
    forward work (the context runs once after each scenario's prompt), see ``docs/reading.md``.

    Args:
        scenarios: ``{name: (k, n) trajectory}`` or a :class:`ScenarioLibrary`; columns of
            :meth:`probabilities` follow this order.
        task: task description, the first line of every prompt.
        model: ``None`` (bundled SmolLM2-135M-Instruct), a local Hugging Face checkpoint directory
            or ``.gguf`` file, an ``http(s)://HOST:PORT/v1`` URL of an OpenAI-compatible server
            (:class:`~instructmpc.l2d.served.ServedBackend`), or any object implementing
            :class:`ScoringBackend` (see :func:`~instructmpc.l2d.backend.resolve_backend`).
        examples: few-shot ``(context, scenario name)`` pairs placed before the query.
        batch_size: contexts per forward pass (Hugging Face backend).
        cache_size: number of contexts whose probabilities are cached (0 disables the cache).
        max_context_chars: contexts are cut to this many characters (see :func:`sanitize_context`).
        fallback: prior used, with a :class:`ScoringFallbackWarning`, for contexts that could not
            be scored: ``"uniform"`` (default, ``1/S`` each), ``"safe"`` (all mass on
            ``safe_scenario``) or ``"last_good"`` (the most recent successfully scored row,
            uniform before any; only on request, since it can replay e.g. a gust forecast onto
            unrelated steps).
        safe_scenario: name of the scenario that is safe to assume when nothing is known;
            required by, and only allowed with, ``fallback="safe"``.
        calibration: content-free contexts (e.g. ``("N/A", "")``) for contextual calibration:
            ``p(s|c)`` is divided by the model's mean ``p(s|content-free)`` and renormalised,
            which removes the model's prior bias toward some names (no labels, no training).
            It applies to the base model only: once the backend's weights change (a DPO round,
            a loaded adapter), the scores are used as they are, since DPO learns the bias from
            the pairs and dividing the tuned model by its own content-free probabilities would
            undo what it learned (e.g. that "nothing to report" means calm). In channel mode
            the mean is taken over the likelihoods (``softmax(score(content-free))``, without
            the prior), so the prior survives calibration.
        scoring: ``"direct"`` (default) or ``"channel"`` (see above). Part of the L2D's
            identity: :attr:`prefix`, which a run directory fingerprints, differs between them.
        descriptions: channel mode only: ``{name: text}`` stating each scenario (e.g.
            ``"a gust from the north hits the robot at this step"``); default: the
            :class:`ScenarioLibrary`'s ``descriptions``. Every scenario needs one.
        prior: channel mode only: ``"uniform"`` (default) or ``"counts"`` (``prior_s`` ∝ the
            library's ``counts``, how many historical windows each scenario was estimated from).

    Raises:
        InvalidArgumentError: naming the argument; among others ``descriptions`` when a scenario
            has none in channel mode, ``prior`` when ``"counts"`` has no counts to read, and
            ``scoring`` when the backend cannot score texts (:class:`ChannelBackend`).
    """

    def __init__(
        self,
        scenarios: Mapping[str, ArrayLike] | ScenarioLibrary,
        task: str,
        model: str | os.PathLike[str] | ScoringBackend | None = None,
        *,
        examples: Sequence[tuple[str, str]] = (),
        batch_size: int = 16,
        cache_size: int = 100_000,
        max_context_chars: int = 2000,
        fallback: Literal["uniform", "safe", "last_good"] = "uniform",
        safe_scenario: str | None = None,
        calibration: Sequence[str] = (),
        scoring: Literal["direct", "channel"] = "direct",
        descriptions: Mapping[str, str] | None = None,
        prior: Literal["uniform", "counts"] = "uniform",
    ) -> None:
        if isinstance(scenarios, ScenarioLibrary):
            self.names: tuple[str, ...] = scenarios.names
            self.trajectories: NDArray[np.float64] = np.array(scenarios.trajectories)
        else:
            self.names, self.trajectories = as_trajectories(scenarios)
        if not isinstance(task, str) or not task.strip():
            raise InvalidArgumentError("task", "must be a non-empty string")
        if fallback not in ("uniform", "safe", "last_good"):
            raise InvalidArgumentError("fallback", f"must be 'uniform', 'safe' or 'last_good', got {fallback!r}")
        if fallback == "safe" and safe_scenario not in self.names:
            raise InvalidArgumentError(
                "safe_scenario", f"fallback='safe' needs one of {list(self.names)}, got {safe_scenario!r}"
            )
        if fallback != "safe" and safe_scenario is not None:
            raise InvalidArgumentError("safe_scenario", f"is only used with fallback='safe' (fallback is {fallback!r})")
        if isinstance(calibration, str) or not all(isinstance(c, str) for c in calibration):
            raise InvalidArgumentError("calibration", "expected a sequence of content-free context strings")
        self.calibration: tuple[str, ...] = tuple(calibration)
        self._cf_logp: tuple[int, NDArray[np.float64]] | None = None
        if not isinstance(cache_size, int) or cache_size < 0:
            raise InvalidArgumentError("cache_size", f"must be an int >= 0, got {cache_size!r}")
        if not isinstance(max_context_chars, int) or max_context_chars < 1:
            raise InvalidArgumentError("max_context_chars", f"must be a positive int, got {max_context_chars!r}")
        for i, ex in enumerate(examples):
            if not (isinstance(ex, tuple) and len(ex) == 2 and ex[1] in self.names):
                raise InvalidArgumentError("examples", f"example {i} must be (context, known scenario name): {ex!r}")
        self.task = sanitize_context(task, 10_000).rstrip(".")
        self.examples = tuple((sanitize_context(c, max_context_chars), s) for c, s in examples)
        self.max_context_chars = max_context_chars
        self.fallback = fallback
        self.safe_scenario = safe_scenario
        self.cache_size = cache_size
        self.candidates: tuple[str, ...] = tuple(" " + n.strip() for n in self.names)
        library = scenarios if isinstance(scenarios, ScenarioLibrary) else None
        self._init_reader(scoring, descriptions, prior, library)
        self.backend: ScoringBackend = resolve_backend(model, batch_size=batch_size)
        if self.scoring == "channel" and not isinstance(self.backend, ChannelBackend):
            raise InvalidArgumentError(
                "scoring",
                f"scoring='channel' needs a backend that scores texts (ChannelBackend: a local Hugging Face "
                f"model, or a served one); {type(self.backend).__name__} only scores candidates",
            )
        self._cache: OrderedDict[tuple[int, str], NDArray[np.float64]] = OrderedDict()
        # (backend version, context) -> (d_model,) final hidden state; views share it too
        self._hidden_cache: OrderedDict[tuple[int, str], NDArray[np.float64]] = OrderedDict()
        # calibration is for the base model: the weights this L2D was built on
        self._base_version = int(self.backend.version)
        self._last_good: NDArray[np.float64] | None = None
        self.stats = {"scored": 0, "cache_hits": 0, "fallbacks": 0, "hidden_computed": 0, "hidden_cache_hits": 0}

    def _init_reader(
        self,
        scoring: str,
        descriptions: Mapping[str, str] | None,
        prior: str,
        library: ScenarioLibrary | None,
    ) -> None:
        """Check and set :attr:`scoring`, :attr:`descriptions`, :attr:`prior` and the channel
        prompts (after :attr:`task`, :attr:`examples` and :attr:`names`)."""
        if scoring not in ("direct", "channel"):
            raise InvalidArgumentError("scoring", f"must be 'direct' or 'channel', got {scoring!r}")
        if prior not in ("uniform", "counts"):
            raise InvalidArgumentError("prior", f"must be 'uniform' or 'counts', got {prior!r}")
        #: ``"direct"`` or ``"channel"``: how contexts are read (part of :attr:`prefix`)
        self.scoring: str = scoring
        #: ``"uniform"`` or ``"counts"``: the channel reader's scenario prior
        self.prior: str = prior
        self._log_prior: NDArray[np.float64] = np.zeros(len(self.names))
        #: the channel reader's ``{name: description}`` (empty for the direct reader)
        self.descriptions: dict[str, str] = {}
        #: the channel reader's prompts, one per scenario in :attr:`names` order (``()``: direct)
        self.channel_prompts: tuple[str, ...] = ()
        if scoring == "direct":
            if descriptions is not None:
                raise InvalidArgumentError("descriptions", "are only used with scoring='channel'")
            if prior != "uniform":
                raise InvalidArgumentError(
                    "prior", "is only used with scoring='channel' (a direct reader's scores are p(s|c))"
                )
            return
        given: Mapping[str, str] | None = descriptions
        if given is None:
            if library is None:
                raise InvalidArgumentError(
                    "descriptions",
                    "scoring='channel' needs descriptions={name: text} or a ScenarioLibrary with descriptions",
                )
            given = library.descriptions
        checked = check_descriptions(self.names, given)
        self.descriptions = {n: sanitize_context(t, 10_000).rstrip(".") for n, t in checked.items()}
        if prior == "counts":
            counts = None if library is None else np.asarray(library.counts, dtype=np.float64)
            if counts is None or not counts.any():
                raise InvalidArgumentError(
                    "prior",
                    "prior='counts' needs a ScenarioLibrary that keeps per-scenario counts "
                    "(ScenarioLibrary.from_windows); these scenarios have none",
                )
            if (counts <= 0).any():
                zero = [n for n, c in zip(self.names, counts, strict=True) if c <= 0]
                raise InvalidArgumentError(
                    "prior", f"scenarios {zero} have count 0: prior='counts' would rule them out"
                )
            self._log_prior = np.log(counts / counts.sum())
        self.channel_prompts = tuple(channel_prompt(self.task, n, self.descriptions, self.examples) for n in self.names)

    # -- prompt ---------------------------------------------------------------------------
    _QUERY_HEAD = "Given the current context:"
    _QUERY_TAIL = ", the expected scenario is"

    @property
    def direct_prefix(self) -> str:
        """The direct reader's prompt part shared by every context: task, few-shot examples,
        query head (hidden states read this prompt in both modes).

        Its KV cache is computed once and reused for every context.
        """
        lines = [self.task + "."]
        lines += [f"{self._QUERY_HEAD} {c}{self._QUERY_TAIL} {s.strip()}." for c, s in self.examples]
        lines.append(self._QUERY_HEAD)
        return "\n".join(lines)

    @property
    def prefix(self) -> str:
        """What the scores depend on besides the context: its prompt identity.

        Direct reader: :attr:`direct_prefix`, the prompt part shared by every context. Channel
        reader: the scenario prompts (:attr:`channel_prompts`), joined by blank lines, and a
        last line naming the reader and its prior; it is never sent as one prompt, but a run
        directory's fingerprint hashes it, so a run of one reader cannot resume as the other
        (an old run directory, which stored the direct prefix, reads as direct).
        """
        if self.scoring == "direct":
            return self.direct_prefix
        if self.prior == "counts":
            prior = "counts " + ",".join(f"{p:.6g}" for p in np.exp(self._log_prior))
        else:
            prior = "uniform"
        return "\n\n".join([*self.channel_prompts, f"[scoring=channel prior={prior}]"])

    def _direct_query(self, context: str) -> str:
        """The direct prompt's context-specific end for an already sanitized context."""
        return f" {context}{self._QUERY_TAIL}"

    def _query(self, context: str) -> str:
        """What is sent after the prompt for an already sanitized context: the direct prompt's
        end, or the channel reader's scored text ``" " + context``."""
        return f" {context}" if self.scoring == "channel" else self._direct_query(context)

    def suffix(self, context: str) -> str:
        """The context-specific end of the prompt (after sanitizing); for the channel reader,
        the text scored after each scenario's prompt."""
        return self._query(sanitize_context(context, self.max_context_chars))

    def prompt(self, context: str) -> str:
        """The full prompt for ``context`` (what the LM sees; DPO trains on the same text).

        Raises:
            InvalidArgumentError: for the channel reader, which has one prompt per scenario
                (:meth:`channel_prompt` ``+`` :meth:`suffix`).
        """
        if self.scoring == "channel":
            raise InvalidArgumentError(
                "scoring", "a channel L2D has one prompt per scenario: channel_prompt(name) + suffix(context)"
            )
        return self.prefix + self.suffix(context)

    def channel_prompt(self, name: str) -> str:
        """The channel reader's prompt of scenario ``name`` (the context is scored after it).

        Raises:
            InvalidArgumentError: an unknown name, or a direct L2D (``argument="scoring"``).
        """
        if self.scoring != "channel":
            raise InvalidArgumentError("scoring", "only a channel L2D has per-scenario prompts")
        try:
            return self.channel_prompts[self.names.index(name)]
        except ValueError:
            raise InvalidArgumentError("name", f"unknown scenario {name!r}") from None

    def candidate(self, name: str) -> str:
        """The continuation scored for scenario ``name`` (``" " + name``)."""
        try:
            return self.candidates[self.names.index(name)]
        except ValueError:
            raise InvalidArgumentError("name", f"unknown scenario {name!r}") from None

    # -- scoring --------------------------------------------------------------------------
    @property
    def k(self) -> int:
        return int(self.trajectories.shape[1])

    @property
    def n(self) -> int:
        return int(self.trajectories.shape[2])

    def clear_cache(self) -> None:
        """Forget cached probabilities and hidden states (done automatically when the backend's
        version changes)."""
        self._cache.clear()
        self._hidden_cache.clear()

    def _prior(self) -> NDArray[np.float64]:
        if self.fallback == "last_good" and self._last_good is not None:
            return self._last_good.copy()
        if self.fallback == "safe":
            return np.eye(len(self.names))[self.names.index(str(self.safe_scenario))]
        return np.full(len(self.names), 1.0 / len(self.names))

    def logits(self, contexts: Sequence[str]) -> NDArray[np.float64]:
        """Raw ``(B, S)`` scores from the backend (no cache, no fallback, no prior): candidate
        log-probabilities (direct) or ``log p(context | prompt_s)`` (channel)."""
        return self._raw_scores(self._check_contexts(contexts))

    def _raw_scores(self, ctx: list[str]) -> NDArray[np.float64]:
        """``(B, S)`` scores of sanitized contexts: candidate log-probabilities (direct) or
        ``log p(context | prompt_s)`` (channel), as the backend returns them."""
        if self.scoring == "channel":
            backend = self.backend
            if not isinstance(backend, ChannelBackend):  # checked at construction; a swapped backend
                raise InvalidArgumentError("scoring", f"the backend {type(backend).__name__} cannot score texts")
            return np.asarray(
                backend.score_texts(self.channel_prompts, [self._query(c) for c in ctx]), dtype=np.float64
            )
        return np.asarray(self.backend.score(self.prefix, [self._query(c) for c in ctx], self.candidates))

    def _check_contexts(self, contexts: Sequence[str]) -> list[str]:
        if isinstance(contexts, str):
            raise InvalidArgumentError("contexts", "expected a list of strings, got a single str")
        try:
            items = list(contexts)
        except TypeError:
            raise InvalidArgumentError(
                "contexts", f"expected a list of strings, got {type(contexts).__name__}"
            ) from None
        return [sanitize_context(c, self.max_context_chars) for c in items]

    def probabilities(self, contexts: Sequence[str]) -> NDArray[np.float64]:
        """``p(s | c)`` for a batch of contexts.

        Args:
            contexts: ``B`` strings (any content; see :func:`sanitize_context`).

        Returns:
            ``(B, S)`` float64, each row a probability vector in the scenarios' order.

        A scoring failure does not raise: the rows that could not be scored get the prior
        (``fallback``) and a :class:`ScoringFallbackWarning` is emitted — unless the backend
        sets ``fail_loudly = True`` (a served model), whose errors are raised.
        """
        ctx = self._check_contexts(contexts)
        version = int(self.backend.version)
        out = np.empty((len(ctx), len(self.names)), dtype=np.float64)
        todo: dict[str, list[int]] = {}
        for i, c in enumerate(ctx):
            hit = self._cache.get((version, c)) if self.cache_size else None
            if hit is not None:
                self._cache.move_to_end((version, c))
                out[i] = self._softmax(hit[None], version)[0]
                self.stats["cache_hits"] += 1
            else:
                todo.setdefault(c, []).append(i)
        if todo:
            uniq = list(todo)
            try:
                lp = np.asarray(self._raw_scores(uniq), dtype=np.float64)
                if lp.shape != (len(uniq), len(self.names)) or not np.all(np.isfinite(lp)):
                    raise ValueError(f"backend returned an invalid array of shape {lp.shape}")
            except (KeyboardInterrupt, SystemExit, InvalidArgumentError):
                raise
            except Exception as exc:
                if fails_loudly(self.backend):  # e.g. a served model: never a silent prior
                    raise
                self.stats["fallbacks"] += len(uniq)
                warnings.warn(
                    f"L2D scoring failed ({type(exc).__name__}: {exc}); using the "
                    f"{self.fallback if self.fallback != 'safe' else repr(self.safe_scenario)} prior "
                    f"for {len(uniq)} context(s)",
                    ScoringFallbackWarning,
                    stacklevel=2,
                )
                prior = self._prior()
                for c in uniq:
                    out[todo[c]] = prior
                return out
            z = lp - lp.max(axis=1, keepdims=True)
            p = self._softmax(z, version)
            self.stats["scored"] += len(uniq)
            for row, zc, c in zip(p, z, uniq, strict=True):
                out[todo[c]] = row
                if self.cache_size:  # the raw scores: views with another calibration share them
                    self._cache[(version, c)] = zc
                    if len(self._cache) > self.cache_size:
                        self._cache.popitem(last=False)
            self._last_good = p[-1].copy()
        return out

    def _softmax(self, z: NDArray[np.float64], version: int) -> NDArray[np.float64]:
        """``(B, S)`` probabilities from raw scores (calibrated if asked, for the base model
        only: see ``calibration``; times the channel reader's prior)."""
        if self.calibration and version == self._base_version:
            z = z - self._content_free_logp(version)
        if self.prior != "uniform":
            z = z + self._log_prior
        p = np.exp(z - z.max(axis=1, keepdims=True))
        return p / p.sum(axis=1, keepdims=True)

    def with_calibration(self, calibration: Sequence[str]) -> LanguageToDistribution:
        """A view of this L2D with another contextual calibration (``()`` for none): same model,
        prompt and scenarios, and the same cache of raw scores, so a context scored by one is
        not scored again by the other."""
        import copy

        if isinstance(calibration, str) or not all(isinstance(c, str) for c in calibration):
            raise InvalidArgumentError("calibration", "expected a sequence of content-free context strings")
        view = copy.copy(self)
        view.calibration = tuple(calibration)
        view._cf_logp = None
        view.stats = dict.fromkeys(self.stats, 0)
        view._last_good = None
        return view

    def with_backend(self, backend: ScoringBackend) -> LanguageToDistribution:
        """A view of this L2D scoring with another backend (same prompt, scenarios and
        calibration) and empty caches of its own, so it never reads or writes this one's
        (a training copy of the model, a local copy of a served model)."""
        import copy

        view = copy.copy(self)
        view.backend = backend
        view._cache = OrderedDict()
        view._hidden_cache = OrderedDict()
        view._cf_logp = None
        view.stats = dict.fromkeys(self.stats, 0)
        view._last_good = None
        return view

    def _content_free_logp(self, version: int) -> NDArray[np.float64]:
        """``log p̄(s)``: the model's mean probabilities for the content-free contexts
        (contextual calibration, Zhao et al. 2021: ``p_cal(s|c) ∝ p(s|c) / p̄(s)``), recomputed
        when the backend's version changes (e.g. after a DPO round)."""
        if self._cf_logp is None or self._cf_logp[0] != version:
            cf = [sanitize_context(c, self.max_context_chars) for c in self.calibration]
            lp = self._raw_scores(cf)
            q = np.exp(lp - lp.max(axis=1, keepdims=True))
            q /= q.sum(axis=1, keepdims=True)
            self._cf_logp = (version, np.log(np.maximum(q.mean(axis=0), 1e-300)))
        return self._cf_logp[1]

    def hidden_states(self, contexts: Sequence[str]) -> NDArray[np.float64]:
        """The model's final hidden state at the end of each context's prompt (the frozen
        language-model features of an affine head).

        Args:
            contexts: ``B`` strings, sanitized as in :meth:`probabilities`; the prompt is the
                direct reader's (:attr:`direct_prefix` + the context + the query's end), in
                both modes: the features read the context the same way.

        Returns:
            ``(B, d_model)`` float64, cached per ``(backend version, context)`` (``cache_size``).

        Raises:
            InvalidArgumentError: the backend gives no hidden states (``argument="model"``).
            ScoringError: the backend failed; there is no prior to fall back to for features.
        """
        from .hidden import cached_hidden_states

        return cached_hidden_states(self, contexts)

    def prefetch(self, contexts: Sequence[str]) -> None:
        """Score (and cache) the distinct contexts in batches, ahead of step-by-step use."""
        self.probabilities(list(dict.fromkeys(contexts)))

    def predict(self, contexts: Sequence[str]) -> NDArray[np.float64]:
        """Predicted disturbances ``ŵ = p @ W``: ``(B, k, n)``, ``ŵ[b, j]`` for ``j`` steps ahead."""
        p = self.probabilities(contexts)
        return np.einsum("bs,skn->bkn", p, self.trajectories)
