"""The channel reader (``scoring="channel"``) on the real bundled SmolLM2-135M model.

References are independent of the code under test: each score is recomputed by a plain full
forward pass of ``prompt_s + " " + context`` (no KV cache, no padding, no batching, the full
log-softmax), probabilities by the formula ``p ∝ exp(score) · prior`` written out here, and
the DPO loss and its gradient by a plain-PyTorch loss on those full forwards.
"""

from __future__ import annotations

import copy
import json
import threading
import warnings
from collections.abc import Sequence
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from typing import Any, ClassVar

import numpy as np
import pytest

from instructmpc.finetune import DpoSettings, PreferencePair, dpo_round
from instructmpc.l2d import (
    InvalidArgumentError,
    LanguageToDistribution,
    ScenarioLibrary,
    ScoringFallbackWarning,
)
from instructmpc.l2d.joint import JointL2D
from instructmpc.l2d.reference import PerfectReader

TASK = "Robot wind forecast: name the direction a gust hitting the robot at this step comes from, or calm"
DESCRIPTIONS = {
    "calm": "no gust hits the robot at this step",
    "north": "a gust from the north hits the robot at this step",
    "west": "a gust from the west hits the robot at this step",
    "east": "a gust from the east hits the robot at this step",
}
CONTEXTS = [
    "Weather radar: a strong gust from the west arrives now.",
    "All quiet, no wind hitting the robot.",
    "Expect a moderate easterly gust this step. Lunch is at noon.",
]


def _library(counts: Sequence[int] = (0, 0, 0, 0), descriptions: dict[str, str] | None = None) -> ScenarioLibrary:
    rng = np.random.default_rng(3)
    return ScenarioLibrary(
        names=tuple(DESCRIPTIONS),
        trajectories=rng.normal(0, 2, (4, 3, 2)),
        counts=np.asarray(counts, dtype=np.int64),
        descriptions=DESCRIPTIONS if descriptions is None else descriptions,
    )


def _plain_text_logprob(model: Any, backend: Any, prompt: str, text: str) -> Any:
    """``log p(text | prompt)`` by one full forward of the concatenated ids (prompt and text
    encoded separately, as the reader does), differentiable."""
    import torch

    p_ids, t_ids = backend.encode(prompt), backend.encode(text)
    logits = model(input_ids=torch.tensor([p_ids + t_ids])).logits[0].float()
    lp = torch.log_softmax(logits, dim=-1)
    return sum(lp[len(p_ids) - 1 + j, t] for j, t in enumerate(t_ids))


@pytest.fixture(scope="module")
def channel(bundled_backend) -> LanguageToDistribution:  # type: ignore[no-untyped-def]
    return LanguageToDistribution(_library(), TASK, model=bundled_backend, scoring="channel")


@pytest.mark.model
def test_channel_scores_match_plain_full_forwards(channel: LanguageToDistribution, bundled_backend) -> None:  # type: ignore[no-untyped-def]
    import torch

    assert channel.scoring == "channel" and len(channel.channel_prompts) == 4
    assert channel.channel_prompt("west").endswith(
        "The expected scenario is west: a gust from the west hits the robot at this step.\nThe current context:"
    )
    # more contexts than a batch holds (8), of mixed lengths: batches are formed by length
    many = [
        *CONTEXTS,
        "Calm.",
        "Anemometer report: wind negligible.",
        "The battery is at 40%. No blast is coming.",
        "A strong blast will shove the robot toward the east at this very step.",
        "Expect still air.",
        "Gust!",
    ]
    assert bundled_backend.batch_size < len(many)
    got_many = channel.logits(many)  # batched, cached prompt states, gathered head
    with torch.inference_mode():
        ref_many = np.array(
            [
                [
                    float(_plain_text_logprob(bundled_backend.model, bundled_backend, pr, " " + c))
                    for pr in channel.channel_prompts
                ]
                for c in many
            ]
        )
    np.testing.assert_allclose(got_many, ref_many, atol=2e-3)
    got, ref = got_many[: len(CONTEXTS)], ref_many[: len(CONTEXTS)]
    p = channel.probabilities(CONTEXTS)
    z = np.exp(ref - ref.max(axis=1, keepdims=True))
    np.testing.assert_allclose(p, z / z.sum(axis=1, keepdims=True), atol=2e-3)
    # a context alone in its batch scores as in a batch (padding is masked out)
    np.testing.assert_allclose(channel.logits(CONTEXTS[1:2]), got[1:2], atol=1e-3)
    # the reader reads: the west report is read as west, the quiet one as calm
    assert channel.names[int(p[0].argmax())] == "west"
    assert channel.names[int(p[1].argmax())] == "calm"


@pytest.mark.model
def test_counts_prior_and_calibration(channel: LanguageToDistribution, bundled_backend) -> None:  # type: ignore[no-untyped-def]
    counts = np.array([90, 4, 3, 3])
    with_prior = LanguageToDistribution(
        _library(counts), TASK, model=bundled_backend, scoring="channel", prior="counts"
    )
    raw = channel.logits(CONTEXTS)
    z = raw + np.log(counts / counts.sum())
    want = np.exp(z - z.max(axis=1, keepdims=True))
    np.testing.assert_allclose(with_prior.probabilities(CONTEXTS), want / want.sum(axis=1, keepdims=True), atol=1e-9)
    # contextual calibration: divided by the mean likelihood-softmax of the content-free contexts
    cf = ("N/A", "")
    cal = with_prior.with_calibration(cf)
    s_cf = channel.logits(list(cf))
    q = np.exp(s_cf - s_cf.max(axis=1, keepdims=True))
    q /= q.sum(axis=1, keepdims=True)
    zc = z - np.log(q.mean(axis=0))
    want_c = np.exp(zc - zc.max(axis=1, keepdims=True))
    np.testing.assert_allclose(cal.probabilities(CONTEXTS), want_c / want_c.sum(axis=1, keepdims=True), atol=1e-9)
    # the prior is part of the identity a run directory fingerprints
    assert with_prior.prefix != channel.prefix


@pytest.mark.model
def test_descriptions_prior_and_backend_are_checked(bundled_backend) -> None:  # type: ignore[no-untyped-def]
    partial = {"calm": "no gust", "north": "a gust from the north"}
    with pytest.raises(InvalidArgumentError) as info:
        LanguageToDistribution(_library(descriptions=partial), TASK, model=bundled_backend, scoring="channel")
    assert info.value.argument == "descriptions" and "'west'" in str(info.value)
    with pytest.raises(InvalidArgumentError) as info:
        LanguageToDistribution(
            {n: np.zeros((3, 2)) for n in DESCRIPTIONS}, TASK, model=bundled_backend, scoring="channel"
        )
    assert info.value.argument == "descriptions"
    # the argument overrides the library's descriptions
    own = {n: f"the scenario {n}" for n in DESCRIPTIONS}
    m = LanguageToDistribution(
        _library(descriptions=partial), TASK, model=bundled_backend, scoring="channel", descriptions=own
    )
    assert m.descriptions == own and "The expected scenario is east: the scenario east." in m.channel_prompt("east")
    with pytest.raises(InvalidArgumentError) as info:
        LanguageToDistribution(_library(), TASK, model=bundled_backend, scoring="channel", prior="counts")
    assert info.value.argument == "prior"
    with pytest.raises(InvalidArgumentError) as info:
        LanguageToDistribution(_library((5, 0, 1, 1)), TASK, model=bundled_backend, scoring="channel", prior="counts")
    assert info.value.argument == "prior" and "north" in str(info.value)
    for kwargs, arg in (
        ({"descriptions": own}, "descriptions"),
        ({"prior": "counts"}, "prior"),
        ({"scoring": "noisy"}, "scoring"),
    ):
        with pytest.raises(InvalidArgumentError) as info:
            LanguageToDistribution(_library(), TASK, model=bundled_backend, **kwargs)  # type: ignore[arg-type]
        assert info.value.argument == arg
    with pytest.raises(InvalidArgumentError) as info:  # a backend that only scores candidates
        LanguageToDistribution(_library(), TASK, model=PerfectReader({}), scoring="channel")
    assert info.value.argument == "scoring"


@pytest.mark.model
def test_direct_is_unchanged_and_the_modes_differ_in_identity(channel: LanguageToDistribution, bundled_backend) -> None:  # type: ignore[no-untyped-def]
    from instructmpc.loop.rundir import fingerprint

    direct = LanguageToDistribution(_library(), TASK, model=bundled_backend)
    assert direct.scoring == "direct"
    # the direct prompt is the paper's template, as before the channel reader existed
    assert direct.prefix == TASK + ".\nGiven the current context:"
    assert direct.prompt("x") == direct.prefix + " x, the expected scenario is"
    fp_d, fp_c = fingerprint({"m": direct})["m"], fingerprint({"m": channel})["m"]
    assert fp_d["model"] == fp_c["model"] and fp_d["scenarios"] == fp_c["scenarios"]
    assert fp_d["prompt_sha256"] != fp_c["prompt_sha256"]
    with pytest.raises(InvalidArgumentError):
        channel.prompt("x")  # one prompt per scenario: there is no single prompt to give
    # hidden states read the direct prompt in both modes
    np.testing.assert_allclose(channel.hidden_states(CONTEXTS[:1]), direct.hidden_states(CONTEXTS[:1]), atol=1e-5)


@pytest.mark.model
def test_a_joint_l2d_may_mix_readers(channel: LanguageToDistribution, bundled_backend) -> None:  # type: ignore[no-untyped-def]
    timing = LanguageToDistribution(
        {"now": np.zeros((3, 2)), "next": np.ones((3, 2))}, "Does the gust hit now or next", model=bundled_backend
    )
    joint = JointL2D({"direction": channel, "timing": timing})
    p = joint.probabilities(CONTEXTS[:2])
    want = (channel.probabilities(CONTEXTS[:2])[:, :, None] * timing.probabilities(CONTEXTS[:2])[:, None, :]).reshape(
        2, -1
    )
    np.testing.assert_allclose(p, want, atol=1e-12)


class _BrokenChannelBackend:
    """Scores nothing: every call fails (the fallback rules' input)."""

    version = 0

    def score(self, prefix: str, suffixes: Sequence[str], candidates: Sequence[str]) -> np.ndarray:
        raise RuntimeError("no model")

    def score_texts(self, prompts: Sequence[str], texts: Sequence[str]) -> np.ndarray:
        raise RuntimeError("no model")


def test_a_failing_channel_backend_falls_back_to_the_prior() -> None:
    m = LanguageToDistribution(
        _library(), TASK, model=_BrokenChannelBackend(), scoring="channel", fallback="safe", safe_scenario="calm"
    )
    with pytest.warns(ScoringFallbackWarning):
        p = m.probabilities(["a gust"])
    np.testing.assert_array_equal(p, [[1.0, 0.0, 0.0, 0.0]])


# -- DPO on the channel scores ------------------------------------------------------------------
PAIRS = [
    PreferencePair(CONTEXTS[0], "west", "calm", 0.1, 2.0),
    PreferencePair(CONTEXTS[0], "west", "east", 0.1, 3.0),
    PreferencePair(CONTEXTS[1], "calm", "north", 0.2, 1.5),
]


@pytest.fixture(scope="module")
def own_backend() -> Any:
    """A model of this module's own: DPO changes its weights."""
    from instructmpc.l2d.hf import HFCausalLMBackend

    return HFCausalLMBackend(None, batch_size=8)


@pytest.mark.model
@pytest.mark.slow
def test_channel_dpo_loss_and_gradient_match_a_plain_reference(own_backend) -> None:  # type: ignore[no-untyped-def]
    import torch

    from instructmpc.finetune.dpo import _ChannelTask, _dpo_loss, attach_lora

    backend = copy.copy(own_backend)
    backend.model = copy.deepcopy(own_backend.model)
    backend.invalidate()
    l2d = LanguageToDistribution(_library(), TASK, model=backend, scoring="channel")
    settings = DpoSettings(beta=0.5, lora_r=4)
    model = attach_lora(backend, settings)
    task = _ChannelTask(l2d, PAIRS, settings, np.random.default_rng(0), model)
    model.eval()
    with torch.no_grad():
        task.compute_ref()
        ref_scores = {
            (c, s): float(_plain_text_logprob(model, backend, l2d.channel_prompt(s), " " + c))
            for p in PAIRS
            for c, s in ((p.context, p.chosen), (p.context, p.rejected))
        }
    # move the LoRA off zero, so the policy differs from the reference and B gets gradients
    gen = torch.Generator().manual_seed(1)
    with torch.no_grad():
        for name, prm in model.named_parameters():
            if "lora_B" in name:
                prm.copy_(0.02 * torch.randn(prm.shape, generator=gen))
    params = [p for p in model.parameters() if p.requires_grad]
    rows = list(range(len(task.contexts)))
    loss, margin = _dpo_loss(task, rows, settings.beta)
    grads = torch.autograd.grad(loss, params)
    # the reference: plain full forwards, the DPO loss written out
    terms = []
    for c in task.contexts:  # the engine's pair order: by context, then the pairs' drawn order
        for p in [q for q in task.used if q.context == c]:
            w = _plain_text_logprob(model, backend, l2d.channel_prompt(p.chosen), " " + c)
            lo = _plain_text_logprob(model, backend, l2d.channel_prompt(p.rejected), " " + c)
            terms.append(settings.beta * ((w - ref_scores[(c, p.chosen)]) - (lo - ref_scores[(c, p.rejected)])))
    ref_margin = torch.stack(terms)
    ref_loss = -torch.nn.functional.logsigmoid(ref_margin).mean()
    ref_grads = torch.autograd.grad(ref_loss, params)
    np.testing.assert_allclose(margin.detach().numpy(), ref_margin.detach().numpy(), atol=2e-3)
    assert abs(float(loss.detach()) - float(ref_loss.detach())) < 1e-3
    for g, rg in zip(grads, ref_grads, strict=True):
        np.testing.assert_allclose(g.numpy(), rg.numpy(), atol=1e-4 + 2e-3 * float(rg.abs().max()))
    assert any(float(g.abs().max()) > 0 for g in grads)


@pytest.mark.model
@pytest.mark.slow
def test_one_short_round_raises_the_chosen_probability(own_backend) -> None:  # type: ignore[no-untyped-def]
    l2d = LanguageToDistribution(_library(), TASK, model=own_backend, scoring="channel")
    before = l2d.probabilities(CONTEXTS[:2])
    idx = {n: i for i, n in enumerate(l2d.names)}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        m = dpo_round(l2d, PAIRS, DpoSettings(max_steps=4, batch_size=2, learning_rate=2e-3))
    assert m.steps == 4 and m.pairs_used == len(PAIRS)
    after = l2d.probabilities(CONTEXTS[:2])
    for p in PAIRS:
        r = CONTEXTS.index(p.context)
        # chosen over rejected: the log-ratio DPO trains went up on every pair
        gain = np.log(after[r, idx[p.chosen]] / after[r, idx[p.rejected]]) - np.log(
            before[r, idx[p.chosen]] / before[r, idx[p.rejected]]
        )
        assert gain > 0, (p, gain)
    assert after[0, idx["west"]] > before[0, idx["west"]]
    assert after[1, idx["calm"]] > before[1, idx["calm"]]
    with pytest.raises(InvalidArgumentError) as info:
        dpo_round(l2d, PAIRS, DpoSettings(engine="trl"))
    assert info.value.argument == "engine"


# -- served models -----------------------------------------------------------------------------
@pytest.mark.server
def test_llama_cpp_python_refuses_the_channel_reader() -> None:
    """Its echoed log-probs are shifted for the bundled model (no BOS): a typed refusal, never
    a silent prior."""
    from instructmpc.l2d.served import ServerCapabilityError
    from instructmpc.serve_model import LlamaServerProcess, ServeSettings

    with LlamaServerProcess(ServeSettings(port=0, threads=1), ready_timeout=180) as proc:
        served = LanguageToDistribution(_library(), TASK, model=proc.url, scoring="channel")
        assert served.backend.kind == "llama-cpp-python"
        with pytest.raises(ServerCapabilityError) as info:
            served.probabilities(CONTEXTS[:1])
        assert "channel" in info.value.reason and info.value.url.endswith("/v1/completions")


class _VllmEcho(BaseHTTPRequestHandler):
    """Answers like vLLM's ``/v1/models`` and ``/v1/completions`` with ``echo``, the echoed
    log-probs computed by plain full forwards of the bundled model (the reference): a stand-in
    for a vLLM server, which needs a GPU. The prompt is tokenized as one text, as a server does."""

    backend: Any = None
    requests: ClassVar[list[dict[str, Any]]] = []

    def log_message(self, *args: Any) -> None:
        pass

    def _send(self, body: Any) -> None:
        data = json.dumps(body).encode()
        self.send_response(200)
        self.send_header("Content-Type", "application/json")
        self.send_header("Content-Length", str(len(data)))
        self.end_headers()
        self.wfile.write(data)

    def do_GET(self) -> None:
        self._send({"object": "list", "data": [{"id": "smol", "object": "model", "owned_by": "vllm"}]})

    def do_POST(self) -> None:
        import torch

        body = json.loads(self.rfile.read(int(self.headers.get("Content-Length", 0))))
        type(self).requests.append(body)
        prompts = body["prompt"] if isinstance(body["prompt"], list) else [body["prompt"]]
        tok, model = self.backend.tokenizer, self.backend.model
        out = []
        for i, text in enumerate(prompts):
            ids = tok(text, add_special_tokens=False).input_ids
            with torch.inference_mode():
                lp = torch.log_softmax(model(input_ids=torch.tensor([ids])).logits[0].float(), dim=-1)
            nxt = int(lp[-1].argmax())
            toks = [tok.decode([t]) for t in [*ids, nxt]]
            lps = [None] + [float(lp[j - 1, ids[j]]) for j in range(1, len(ids))] + [float(lp[-1, nxt])]
            out.append({"index": i, "text": text + toks[-1], "logprobs": {"tokens": toks, "token_logprobs": lps}})
        self._send({"choices": out})


@pytest.mark.model
def test_vllm_echo_scores_the_channel_reader(channel: LanguageToDistribution, bundled_backend) -> None:  # type: ignore[no-untyped-def]
    handler = type("Handler", (_VllmEcho,), {"backend": bundled_backend, "requests": []})
    httpd = ThreadingHTTPServer(("127.0.0.1", 0), handler)
    threading.Thread(target=httpd.serve_forever, daemon=True).start()
    try:
        url = f"http://127.0.0.1:{httpd.server_address[1]}/v1"
        served = LanguageToDistribution(_library(), TASK, model=url, scoring="channel")
        p = served.probabilities(CONTEXTS[:2])
        assert all(r["echo"] is True for r in handler.requests)
        np.testing.assert_allclose(served.logits(CONTEXTS[:2]), channel.logits(CONTEXTS[:2]), atol=2e-3)
        np.testing.assert_allclose(p, channel.probabilities(CONTEXTS[:2]), atol=2e-3)
        served.backend.close()
    finally:
        httpd.shutdown()


def test_library_descriptions_are_checked_and_persisted(tmp_path) -> None:  # type: ignore[no-untyped-def]
    from instructmpc.l2d import ScenarioError

    lib = _library((9, 1, 1, 1))
    back = ScenarioLibrary.load(lib.save(tmp_path / "lib"))
    assert back.descriptions == DESCRIPTIONS and list(back.counts) == [9, 1, 1, 1]
    own = lib.with_descriptions({"calm": "still air"})
    assert own.descriptions == {"calm": "still air"} and lib.descriptions == DESCRIPTIONS
    with pytest.raises(ScenarioError) as info:
        lib.with_descriptions({"gale": "a gale"})
    assert info.value.argument == "descriptions" and "gale" in str(info.value)
    with pytest.raises(ScenarioError):
        lib.with_descriptions({"calm": 3})  # type: ignore[dict-item]
