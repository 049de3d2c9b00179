"""Noisy-channel reading (Min et al., ACL 2022): the L2D's ``scoring="channel"``.

Instead of asking the LM which scenario name follows the context (``"direct"``,
``log p(" name" | task, context)``), the channel reader asks how likely the context is once the
scenario has been stated::

    score_s = log p(context | prompt_s),   p(s | c) ∝ exp(score_s) · prior_s,

where ``prompt_s`` is :data:`CHANNEL_TEMPLATE` filled with the task line and scenario ``s``'s
name and description, and the score is the sum of the log-probabilities of the context's
tokens (the text ``" " + context``) after it. A small LM that cannot answer a question about a
text can still tell which description makes the text less surprising.

This module holds the prompt and the model-side arithmetic shared by the local Hugging Face
backend (scoring, no gradients, a cached prompt state per scenario) and the DPO engine
(training, gradients through the prompt): :func:`prompt_state` runs a prompt once,
:func:`text_logprobs` scores a batch of texts after it. torch and transformers are imported
inside the functions.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

from .errors import InvalidArgumentError

__all__ = [
    "CHANNEL_TEMPLATE",
    "EXAMPLE_TEMPLATE",
    "PromptState",
    "channel_prompt",
    "check_descriptions",
    "prompt_state",
    "text_logprobs",
]

#: The prompt of scenario ``s``; the context's text ``" " + context`` is scored after it. The
#: scenario is stated before the text, and the prompt ends where a report would begin, so the
#: only thing that differs between the scenarios' prompts is the sentence that states ``s``.
CHANNEL_TEMPLATE = "{task}.\n{examples}The expected scenario is {name}: {description}.\nThe current context:"
#: A few-shot example in a channel prompt: an example context under its own scenario.
EXAMPLE_TEMPLATE = "The expected scenario is {name}: {description}.\nThe current context: {context}\n"


def check_descriptions(names: Sequence[str], descriptions: Mapping[str, str]) -> dict[str, str]:
    """``{name: description}`` for every scenario, stripped, with no trailing period.

    Raises:
        InvalidArgumentError: naming ``descriptions``: not a mapping of strings, or a scenario
            without a (non-empty) description.
    """
    if not isinstance(descriptions, Mapping):
        raise InvalidArgumentError(
            "descriptions", f"expected a mapping scenario name -> text, got {type(descriptions).__name__}"
        )
    out: dict[str, str] = {}
    for name in names:
        text = descriptions.get(name)
        if not isinstance(text, str) or not text.strip():
            raise InvalidArgumentError(
                "descriptions",
                f"scenario {name!r} has no description (scoring='channel' states each scenario in words; "
                "give descriptions={name: text} or a ScenarioLibrary with descriptions)",
            )
        out[name] = " ".join(text.split()).rstrip(".")
    extra = sorted(set(descriptions) - set(names))
    if extra:
        raise InvalidArgumentError("descriptions", f"descriptions of unknown scenarios {extra}")
    return out


def channel_prompt(
    task: str, name: str, descriptions: Mapping[str, str], examples: Sequence[tuple[str, str]] = ()
) -> str:
    """The prompt of scenario ``name`` (:data:`CHANNEL_TEMPLATE`; few-shot ``(context, name)``
    examples, if any, each under its own scenario's sentence, after the task line)."""
    shots = "".join(
        EXAMPLE_TEMPLATE.format(name=s.strip(), description=descriptions[s], context=c) for c, s in examples
    )
    return CHANNEL_TEMPLATE.format(task=task, examples=shots, name=name.strip(), description=descriptions[name])


@dataclass
class PromptState:
    """A prompt run once: what scoring texts after it needs.

    Attributes:
        kv: per layer ``(key, value)``, each ``(1, kv_heads, L, head_dim)``.
        last_logits: ``(V,)`` float32 logits at the prompt's last token (they predict the
            text's first token).
        length: ``L``, the prompt's tokens.
    """

    kv: list[tuple[Any, Any]]
    last_logits: Any
    length: int


def prompt_state(model: Any, prompt_ids: Sequence[int]) -> PromptState:
    """Run ``model`` on ``prompt_ids`` (one row) and keep its KV cache and last logits.

    Follows torch's grad mode: under ``inference_mode`` it is a cacheable constant, with
    gradients enabled it is differentiable (DPO trains through the prompt).

    Raises:
        InvalidArgumentError: an empty prompt (nothing predicts the text's first token).
    """
    import torch

    from .hf import layer_kv

    if len(prompt_ids) == 0:
        raise InvalidArgumentError("prompts", "a channel prompt cannot be empty")
    out = model(input_ids=torch.tensor([list(prompt_ids)]), use_cache=True, logits_to_keep=1)
    cache = getattr(out, "cache", None) or out.past_key_values
    return PromptState(kv=list(layer_kv(cache)), last_logits=out.logits[0, -1].float(), length=len(prompt_ids))


def text_logprobs(
    model: Any, state: PromptState, texts: Sequence[Sequence[int]], *, pad_id: int, cache_kwarg: str
) -> Any:
    """``log p(text_b | prompt)`` for each text: the sum of its tokens' log-probabilities.

    One forward pass for the batch: the texts (without their last token, which predicts
    nothing) are left-padded after the prompt's KV cache, expanded to the batch (pads masked
    out, position ids continuing the prompt). The LM head is applied only at the positions that
    predict a text token, and only the target token's log-probability is gathered from it
    (``logit - logsumexp``): no ``(B, L, V)`` log-softmax is materialised.

    Args:
        model: the causal LM (a peft model too).
        state: the prompt's :class:`PromptState`.
        texts: ``B`` non-empty token-id lists.
        pad_id: the id that fills the padding (masked out).
        cache_kwarg: the model's forward keyword for a KV cache.

    Returns:
        ``(B,)`` float32 tensor of log-probabilities (differentiable if the inputs are).
    """
    import torch
    from transformers import DynamicCache

    if any(len(t) == 0 for t in texts):
        raise InvalidArgumentError("texts", "a text to score needs at least one token")
    first = torch.tensor([t[0] for t in texts], dtype=torch.long)
    out = torch.log_softmax(state.last_logits, dim=-1)[first]  # (B,): first tokens, from the prompt
    rows = [i for i, t in enumerate(texts) if len(t) > 1]
    if not rows:
        return out
    seqs = [list(texts[i][:-1]) for i in rows]
    tgts = [list(texts[i][1:]) for i in rows]
    br, width, n_pre = len(rows), max(len(s) for s in seqs), state.length
    ids = torch.full((br, width), pad_id, dtype=torch.long)
    tgt = torch.zeros((br, width), dtype=torch.long)
    valid = torch.zeros((br, width), dtype=torch.bool)
    mask = torch.zeros((br, n_pre + width), dtype=torch.long)
    mask[:, :n_pre] = 1
    pos = torch.zeros((br, width), dtype=torch.long)
    for i, (s, g) in enumerate(zip(seqs, tgts, strict=True)):
        pad = width - len(s)
        ids[i, pad:] = torch.tensor(s, dtype=torch.long)
        tgt[i, pad:] = torch.tensor(g, dtype=torch.long)
        valid[i, pad:] = True
        mask[i, n_pre + pad :] = 1
        pos[i, pad:] = torch.arange(len(s)) + n_pre
    cache = DynamicCache()
    for li, (k, v) in enumerate(state.kv):
        cache.update(k.expand(br, -1, -1, -1), v.expand(br, -1, -1, -1), li)
    res = model(
        input_ids=ids,
        attention_mask=mask,
        position_ids=pos,
        use_cache=True,
        logits_to_keep=1,  # the model's own head only at the last position; ours below
        output_hidden_states=True,
        **{cache_kwarg: cache},
    )
    hidden = res.hidden_states[-1][valid]  # (N, d): post-norm, what the LM head reads
    logits = model.get_output_embeddings()(hidden).float()  # (N, V)
    lp = logits.gather(1, tgt[valid][:, None])[:, 0] - torch.logsumexp(logits, dim=-1)
    row_of = torch.arange(br)[:, None].expand(br, width)[valid]
    sums = torch.zeros(br, dtype=lp.dtype).index_add(0, row_of, lp)
    return out.index_add(0, torch.tensor(rows, dtype=torch.long), sums)
