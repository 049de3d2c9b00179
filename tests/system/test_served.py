"""The served L2D backend against a real llama-cpp-python server on the bundled GGUF.

The server tests (marker ``server``) start ``python -m llama_cpp.server`` on a free loopback
port; without llama_cpp they are skipped, and fail under CI. The reference is the local
transformers backend on the same model (dequantized weights), which is independent of the HTTP
path. A tiny real HTTP handler on loopback stands in for a server only to produce malformed
answers, which a real server does not.
"""

from __future__ import annotations

import json
import os
import pickle
import signal
import threading
import time
from collections.abc import Iterator
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from typing import Any

import numpy as np
import pytest

from instructmpc.envs.robot import COMPASS
from instructmpc.experiments.robot.scenarios import SCENARIO_NAMES
from instructmpc.experiments.robot.texts import (
    _CALM_SENTENCES,
    HELD_OUT_FAMILIES,
    ROBOT_TASK,
    TRAIN_FAMILIES,
    _gust_sentence,
    few_shot_examples,
)
from instructmpc.l2d import LanguageToDistribution, ScenarioLibrary, ScoringError
from instructmpc.l2d.errors import InvalidArgumentError
from instructmpc.l2d.served import (
    CandidateMissingError,
    MalformedResponseError,
    ServedBackend,
    ServedSettings,
    ServerError,
    ServerHTTPError,
    ServerTimeoutError,
    ServerUnreachableError,
)


def _library() -> ScenarioLibrary:
    # Scores depend only on the names; the trajectories are placeholders of the right shape.
    return ScenarioLibrary.from_dict({n: np.zeros((2, 4)) for n in SCENARIO_NAMES})


def robot_contexts(n: int, seed: int = 0) -> list[str]:
    """``n`` distinct robot contexts: every family (held-out ones too), directions, strengths,
    leads, and calm reports."""
    rng = np.random.default_rng(seed)
    families = TRAIN_FAMILIES + HELD_OUT_FAMILIES
    out: list[str] = []
    for fam in families:
        out += list(_CALM_SENTENCES[fam])
    while len(out) < n * 3:
        fam = families[int(rng.integers(len(families)))]
        out.append(
            _gust_sentence(
                fam,
                COMPASS[int(rng.integers(8))],
                ("light", "moderate", "strong")[int(rng.integers(3))],
                int(rng.integers(3)),
            )
        )
    uniq = list(dict.fromkeys(out))
    picked = [uniq[i] for i in rng.permutation(len(uniq))[:n]]
    return picked


# -- always: settings, URLs, error types ------------------------------------------------------
def test_settings_and_urls_are_validated() -> None:
    with pytest.raises(InvalidArgumentError, match="timeout"):
        ServedSettings(timeout=0)
    with pytest.raises(InvalidArgumentError, match="concurrency"):
        ServedSettings(concurrency=0)
    with pytest.raises(InvalidArgumentError, match="mode"):
        ServedSettings(mode="beam")  # type: ignore[arg-type]
    with pytest.raises(InvalidArgumentError, match="model"):
        ServedBackend("ftp://127.0.0.1:1/v1")
    with pytest.raises(InvalidArgumentError, match="model"):
        ServedBackend("http://127.0.0.1:notaport/v1")
    assert ServedBackend("http://127.0.0.1:9/").url == "http://127.0.0.1:9/v1"
    assert ServedBackend("http://127.0.0.1:9/v1/").url == "http://127.0.0.1:9/v1"
    assert ServedBackend("http://h:9/prefix").url == "http://h:9/prefix/v1"


def test_server_errors_carry_url_and_reason_and_pickle() -> None:
    errors = [
        ServerUnreachableError("http://h/v1/models", "connection refused"),
        ServerTimeoutError("http://h/v1/completions", "no answer within 1 s"),
        ServerHTTPError("http://h/v1/completions", "HTTP 400: bad", 400, "bad"),
        CandidateMissingError("http://h/v1/completions", "missing", " calm"),
    ]
    for err in errors:
        assert isinstance(err, ServerError) and isinstance(err, ScoringError)
        assert err.url.startswith("http://h/") and err.reason and err.url in str(err)
        back = pickle.loads(pickle.dumps(err))
        assert type(back) is type(err) and str(back) == str(err) and back.url == err.url
    assert isinstance(errors[0], ConnectionError) and isinstance(errors[1], TimeoutError)
    assert isinstance(errors[2], ServerHTTPError) and errors[2].status == 400
    assert isinstance(errors[3], CandidateMissingError) and errors[3].candidate == " calm"


def test_refused_connection_is_typed_immediate_and_never_a_prior() -> None:
    from instructmpc.serve_model import free_port

    url = f"http://127.0.0.1:{free_port()}/v1"  # nothing listens there
    t0 = time.perf_counter()
    with pytest.raises(ServerUnreachableError) as info:
        # the L2D asks the server for its model id (part of the cache key) when it is built
        LanguageToDistribution(_library(), ROBOT_TASK, model=url)
    assert time.perf_counter() - t0 < 2.0  # refused is not transient: no back-off
    assert info.value.url == url + "/models" and "refused" in info.value.reason
    backend = ServedBackend(url, ServedSettings(max_retries=3))
    with pytest.raises(ServerUnreachableError):
        backend.score("Wind:", [" calm"], [" calm"])


# -- a tiny loopback handler for malformed answers -------------------------------------------
class _Scripted(BaseHTTPRequestHandler):
    """Answers /v1/models like llama-cpp-python, and /v1/completions with ``answer``."""

    answer: Any = None
    status = 200
    hits = 0

    def log_message(self, *args: Any) -> None:
        pass

    def _send(self, status: int, body: bytes) -> None:
        self.send_response(status)
        self.send_header("Content-Type", "application/json")
        self.send_header("Content-Length", str(len(body)))
        self.end_headers()
        self.wfile.write(body)

    def do_GET(self) -> None:
        self._send(
            200,
            json.dumps(
                {"object": "list", "data": [{"id": "m", "object": "model", "owned_by": "me", "permissions": []}]}
            ).encode(),
        )

    def do_POST(self) -> None:
        type(self).hits += 1
        self.rfile.read(int(self.headers.get("Content-Length", 0)))
        a = type(self).answer
        self._send(type(self).status, a if isinstance(a, bytes) else json.dumps(a).encode())


@pytest.fixture
def scripted() -> Iterator[tuple[type[_Scripted], str]]:
    handler = type("Handler", (_Scripted,), {"hits": 0, "status": 200, "answer": None})
    httpd = ThreadingHTTPServer(("127.0.0.1", 0), handler)
    th = threading.Thread(target=httpd.serve_forever, daemon=True)
    th.start()
    try:
        yield handler, f"http://127.0.0.1:{httpd.server_address[1]}/v1"
    finally:
        httpd.shutdown()
        httpd.server_close()


def _choice(top: dict[str, Any]) -> dict[str, Any]:
    return {
        "index": 0,
        "text": " calm",
        "logprobs": {"tokens": [" calm"], "token_logprobs": [-0.1], "top_logprobs": [top]},
    }


@pytest.mark.parametrize(
    ("answer", "error", "needle"),
    [
        (b"<html>oops</html>", MalformedResponseError, "not JSON"),
        ({"id": "x"}, MalformedResponseError, "choices"),
        ({"choices": [{"index": 0, "text": ""}]}, MalformedResponseError, "logprobs"),
        ({"choices": [_choice({" calm": -0.1, " north": "high"})]}, MalformedResponseError, "not a number"),
        ({"choices": [_choice({" calm": 0.7, " north": -1.0})]}, MalformedResponseError, "positive"),
        ({"choices": [_choice({" calm": -0.1}), _choice({" calm": -0.2})]}, MalformedResponseError, "choice"),
        ({"choices": [_choice({" calm": -0.1})]}, CandidateMissingError, "north"),
    ],
)
def test_malformed_answers_are_typed_errors(scripted, answer, error, needle) -> None:  # type: ignore[no-untyped-def]
    handler, url = scripted
    handler.answer = answer
    backend = ServedBackend(url, ServedSettings(max_retries=0, max_top_logprobs=20, mode="next_token"))
    with pytest.raises(error, match=needle) as info:
        backend.score("Forecast:", [" x, the expected scenario is"], [" calm", " north"])
    assert info.value.url == url + "/completions"


def test_http_client_error_is_typed_and_not_retried(scripted) -> None:  # type: ignore[no-untyped-def]
    handler, url = scripted
    handler.status, handler.answer = 422, {"detail": "bad request"}
    backend = ServedBackend(url, ServedSettings(max_retries=3, backoff=0.05, mode="next_token"))
    with pytest.raises(ServerHTTPError) as info:
        backend.score("Forecast:", [" x"], [" calm"])
    assert info.value.status == 422 and "bad request" in info.value.body
    assert handler.hits == 1


# -- a real llama-cpp-python server -----------------------------------------------------------
# (marker `server`: llama_cpp is checked before each test, tests/conftest.py; `model` where the
# local transformers model is loaded too, as the reference or as the model to fine-tune)
@pytest.fixture(scope="module")
def server() -> Iterator[Any]:
    from instructmpc.serve_model import LlamaServerProcess, ServeSettings

    proc = LlamaServerProcess(ServeSettings(port=0, threads=2, n_ctx=2048), ready_timeout=180)
    proc.start()
    try:
        yield proc
    finally:
        proc.stop()


@pytest.fixture(scope="module")
def server_f32() -> Iterator[Any]:
    """The bundled model dequantized to float32: the local backend's exact weights."""
    from instructmpc.serve_model import LlamaServerProcess, ServeSettings

    proc = LlamaServerProcess(ServeSettings(port=0, threads=2, dequantize=True), ready_timeout=180)
    proc.start()
    try:
        yield proc
    finally:
        proc.stop()


@pytest.fixture(scope="module")
def local_l2d(bundled_backend) -> LanguageToDistribution:  # type: ignore[no-untyped-def]
    return LanguageToDistribution(_library(), ROBOT_TASK, bundled_backend, examples=few_shot_examples())


@pytest.mark.server
@pytest.mark.model
def test_served_probabilities_match_the_local_model(server, local_l2d) -> None:  # type: ignore[no-untyped-def]
    contexts = robot_contexts(24, seed=1)
    served = LanguageToDistribution(_library(), ROBOT_TASK, model=server.url, examples=few_shot_examples())
    assert served.backend.kind == "llama-cpp-python" and served.backend.mode_for(served.candidates) == "next_token"
    p_srv = served.probabilities(contexts)
    p_loc = local_l2d.probabilities(contexts)
    assert p_srv.shape == p_loc.shape == (24, len(SCENARIO_NAMES))
    np.testing.assert_allclose(p_srv.sum(axis=1), 1.0, atol=1e-9)
    diff = np.abs(p_srv - p_loc).max()
    top1 = float(np.mean(p_srv.argmax(1) == p_loc.argmax(1)))
    print(f"served vs local: max |dp| = {diff:.4f}, top-1 agreement {top1:.0%} on {len(contexts)} contexts")
    assert diff < 0.05
    assert top1 >= 0.9
    # the L2D's cache is keyed by the server's model id: a second call is answered from it
    before = served.backend.stats["requests"]
    np.testing.assert_array_equal(served.probabilities(contexts), p_srv)
    assert served.backend.stats["requests"] == before
    assert "SmolLM2" in served.backend.identifier


@pytest.mark.server
@pytest.mark.model
def test_dequantized_server_matches_the_local_model_closely(server_f32, local_l2d) -> None:  # type: ignore[no-untyped-def]
    """With the same (float32) weights on both sides, the served path (prompt text, server-side
    tokenization, top-N parsing, softmax) reproduces the local scores to float rounding; the raw
    log-probs match too, so the server's are normalised over the whole vocabulary."""
    contexts = robot_contexts(20, seed=7)
    served = LanguageToDistribution(_library(), ROBOT_TASK, model=server_f32.url, examples=few_shot_examples())
    p_srv, p_loc = served.probabilities(contexts), local_l2d.probabilities(contexts)
    diff = np.abs(p_srv - p_loc).max()
    print(f"float32 served vs local: max |dp| = {diff:.5f} on {len(contexts)} contexts")
    assert diff < 5e-3
    lp_srv, lp_loc = served.logits(contexts[:6]), local_l2d.logits(contexts[:6])
    assert np.all(lp_srv <= 0)
    np.testing.assert_allclose(lp_srv, lp_loc, atol=0.02)  # llama.cpp keeps its KV cache in float16


@pytest.mark.server
@pytest.mark.model
def test_multi_token_candidates_are_chained(server_f32, bundled_backend) -> None:  # type: ignore[no-untyped-def]
    """Names of several tokens (llama-cpp-python has no usable echo): a next-token request per
    candidate token prefix, summed, equals the local backend's multi-token score."""
    names = ["calm", "strong gust", "north-easterly wind", "gust from the south"]
    lib = ScenarioLibrary.from_dict({n: np.zeros((2, 4)) for n in names})
    local = LanguageToDistribution(lib, ROBOT_TASK, bundled_backend)
    served = LanguageToDistribution(lib, ROBOT_TASK, model=server_f32.url)
    assert served.backend.mode_for(served.candidates) == "chain"
    assert served.backend.pieces(" north-easterly wind") == [" north", "-", "e", "aster", "ly", " wind"]
    contexts = robot_contexts(5, seed=8)
    np.testing.assert_allclose(served.logits(contexts), local.logits(contexts), atol=0.02)


@pytest.mark.server
@pytest.mark.model
def test_candidates_outside_the_first_top_n_are_asked_again(server, local_l2d) -> None:  # type: ignore[no-untyped-def]
    contexts = robot_contexts(3, seed=3)
    narrow = ServedBackend(server.url, ServedSettings(top_logprobs=1))
    wide = ServedBackend(server.url)
    args = (local_l2d.prefix, [local_l2d.suffix(c) for c in contexts], local_l2d.candidates)
    np.testing.assert_allclose(narrow.score(*args), wide.score(*args), atol=1e-5)
    # the first prompt is asked again with every token; later ones with the depth it showed
    assert 1 <= narrow.stats["retried_top_n"] <= len(contexts)
    assert narrow._top_hint[tuple(local_l2d.candidates)] > 1
    capped = ServedBackend(server.url, ServedSettings(top_logprobs=1, max_top_logprobs=2))
    with pytest.raises(CandidateMissingError):
        capped.score(*args)


@pytest.mark.server
def test_too_long_prompt_is_an_http_error(server) -> None:  # type: ignore[no-untyped-def]
    backend = ServedBackend(server.url, ServedSettings(max_retries=2, backoff=0.05))
    with pytest.raises(ServerHTTPError) as info:
        backend.score("wind " * 3000, [" now, the expected scenario is"], [" calm"])
    assert 400 <= info.value.status < 600 and info.value.status not in (502, 503, 504)
    assert backend.stats["requests"] == 1


@pytest.mark.server
def test_stalled_server_times_out_after_retries_with_backoff() -> None:
    from instructmpc.serve_model import LlamaServerProcess, ServeSettings

    with LlamaServerProcess(ServeSettings(port=0, threads=1)) as proc:
        backend = ServedBackend(proc.url, ServedSettings(timeout=0.5, max_retries=2, backoff=0.2, max_backoff=1.0))
        backend.probe()
        assert proc.pid is not None
        os.kill(proc.pid, signal.SIGSTOP)  # the server still accepts connections but never answers
        try:
            t0 = time.perf_counter()
            with pytest.raises(ServerTimeoutError) as info:
                backend.score("Wind:", [" calm, the expected scenario is"], [" calm"])
            elapsed = time.perf_counter() - t0
        finally:
            os.kill(proc.pid, signal.SIGCONT)
        assert "after 2 retries" in info.value.reason
        # three time-outs of 0.5 s plus back-offs of 0.2 and 0.4 s (+ up to 25 % jitter)
        assert 2.0 <= elapsed < 6.0


@pytest.mark.server
@pytest.mark.model
def test_killed_server_gives_typed_errors_not_a_prior(local_l2d) -> None:  # type: ignore[no-untyped-def]
    from instructmpc.serve_model import LlamaServerProcess, ServeSettings

    proc = LlamaServerProcess(ServeSettings(port=0, threads=1)).start()
    l2d = LanguageToDistribution(_library(), ROBOT_TASK, model=proc.url)
    ctx = robot_contexts(4, seed=4)
    assert l2d.probabilities(ctx[:2]).shape == (2, len(SCENARIO_NAMES))
    proc.kill()
    with pytest.raises(ServerUnreachableError) as info:
        l2d.probabilities(ctx[2:])
    assert info.value.url.startswith(proc.url.rsplit("/v1", 1)[0])
    assert l2d.stats["fallbacks"] == 0


@pytest.mark.server
@pytest.mark.model
def test_dpo_adapter_reaches_the_server(tmp_path, local_l2d) -> None:  # type: ignore[no-untyped-def]
    """A LoRA trained by DPO (locally), converted to GGUF and loaded by a restarted server,
    gives the tuned model's probabilities (float32 server, so that quantization error does not
    hide a conversion error)."""
    from instructmpc.finetune import DpoSettings, PreferencePair, dpo_round, save_adapter
    from instructmpc.l2d.hf import HFCausalLMBackend
    from instructmpc.serve_model import LlamaServerProcess, ServeSettings

    tuned = LanguageToDistribution(_library(), ROBOT_TASK, model=HFCausalLMBackend(None), examples=few_shot_examples())
    train = robot_contexts(12, seed=5)
    pairs = [PreferencePair(c, "north", r, 0.0, 1.0, t=i) for i, c in enumerate(train) for r in ("calm", "south")]
    dpo_round(tuned, pairs, DpoSettings(max_steps=3, batch_size=6, learning_rate=5e-4, seed=0))
    adapter = save_adapter(tuned.backend, tmp_path / "round-0001", {"round": 1})

    test = robot_contexts(20, seed=6)
    p_tuned = tuned.probabilities(test)
    p_base = local_l2d.probabilities(test)
    assert np.abs(p_tuned - p_base).max() > 0.2  # the adapter matters, so agreement below means something
    assert p_tuned.max(1).min() < 0.99  # and it does not saturate every row

    with LlamaServerProcess(ServeSettings(port=0, threads=2, dequantize=True)) as proc:
        backend = ServedBackend(proc.url, process=proc)
        served = LanguageToDistribution(_library(), ROBOT_TASK, model=backend, examples=few_shot_examples())
        p_before = served.probabilities(test)
        v0 = backend.version
        name = backend.load_adapter(adapter)
        assert backend.version != v0 and name in backend.identifier
        assert proc.settings.lora_path is not None and proc.settings.lora_path.endswith(".gguf")
        p_after = served.probabilities(test)  # new version: not answered from the cache
        lp_after = served.logits(test)
    assert np.abs(p_before - p_base).max() < 5e-3
    diff = np.abs(p_after - p_tuned).max()
    # log-probs of every candidate, also the unlikely ones a saturated softmax would hide
    lp_diff = np.abs(lp_after - tuned.logits(test)).max()
    print(f"float32 served + GGUF LoRA vs local tuned (peft): max |dp| = {diff:.5f}, max |dlogp| = {lp_diff:.4f}")
    assert diff < 5e-3
    assert lp_diff < 0.02  # a wrong q/k row permutation or LoRA scale would show far above this


@pytest.mark.server
@pytest.mark.model
def test_adapter_without_a_managed_server_is_refused(server, tmp_path) -> None:  # type: ignore[no-untyped-def]
    from instructmpc.finetune import DpoSettings, attach_lora, save_adapter
    from instructmpc.l2d.hf import HFCausalLMBackend
    from instructmpc.l2d.served import AdapterUnsupportedError

    hf = HFCausalLMBackend(None)
    attach_lora(hf, DpoSettings())
    adapter = save_adapter(hf, tmp_path / "round-0001", {})
    backend = ServedBackend(server.url)
    with pytest.raises(AdapterUnsupportedError, match="lora_path"):
        backend.load_adapter(adapter)
    # the loop's helper then switches the L2D to the local (tuned) backend, and says so
    from instructmpc.l2d.served import AdapterFallbackWarning, push_adapter

    l2d = LanguageToDistribution(_library(), ROBOT_TASK, model=backend)
    with pytest.warns(AdapterFallbackWarning, match="scoring locally"):
        assert push_adapter(l2d, adapter, hf) == "local"
    assert l2d.backend is hf


@pytest.mark.server
@pytest.mark.model
def test_the_loop_fine_tunes_a_served_l2d_through_a_local_copy(tmp_path) -> None:  # type: ignore[no-untyped-def]
    """im.InstructMPC with a served L2D and a local train_backend: the round trains locally, the
    adapter reaches the (restarted) server, and the served scores follow the tuned local model."""
    import instructmpc as im
    from instructmpc.l2d.hf import HFCausalLMBackend
    from instructmpc.serve_model import LlamaServerProcess, ServeSettings

    A, B = np.array([[1.0, 0.5], [0.0, 1.0]]), np.array([[0.0], [0.5]])
    mpc = im.LqMpc(A, B, np.diag([1.0, 0.1]), np.array([[0.1]]), horizon=3)
    kick = np.array([[0, 1.0], [0, 0], [0, 0]])
    scen = {"calm": np.zeros((3, 2)), "push": kick, "pull": -kick}
    rng = np.random.default_rng(0)
    with LlamaServerProcess(ServeSettings(port=0, threads=2, dequantize=True)) as proc:
        served = LanguageToDistribution(
            scen, "Forecast of the force on a cart", model=ServedBackend(proc.url, process=proc)
        )
        local = HFCausalLMBackend(None)
        loop = im.InstructMPC(mpc, served, tmp_path / "run", threshold=24, rounds=1, train_backend=local,
                              dpo=im.DpoSettings(max_steps=6, batch_size=8))  # fmt: skip
        x = np.zeros(2)
        for t in range(40):
            s = "calm" if t % 4 else str(rng.choice(["push", "pull"]))
            text = {"calm": "all quiet.", "push": "a push hits the cart now.", "pull": "a pull hits the cart now."}[s]
            u = loop.act(x, f"Log {t}: {text}")
            w = np.array([0.0, {"calm": 0.0, "push": 1.0, "pull": -1.0}[s]])
            x = A @ x + B @ u + w
            loop.observe(w)
        loop.end_episode()
        assert loop.rounds_done == 1
        assert isinstance(served.backend, ServedBackend)  # the server took the adapter
        probe = ["Log 99: a push hits the cart now.", "Log 98: all quiet."]
        tuned_local = LanguageToDistribution(scen, "Forecast of the force on a cart", model=local)
        np.testing.assert_allclose(served.probabilities(probe), tuned_local.probabilities(probe), atol=5e-3)


@pytest.mark.server
@pytest.mark.model
@pytest.mark.slow
def test_quick_robot_experiment_runs_on_a_served_model(server, tmp_path) -> None:  # type: ignore[no-untyped-def]
    """`instructmpc robot --quick --full --model URL` against the real server: every row that needs only
    probabilities runs (its DPO round trains a local copy), the affine heads, whose features are
    hidden states a server does not give, are reported unavailable with the reason."""
    import csv
    import json

    from instructmpc.cli import main
    from instructmpc.experiments.robot import HEADS, METHODS

    out = tmp_path / "robot"
    assert main(["robot", "--quick", "--full", "--quiet", "--model", server.url, "--out", str(out)]) == 0
    with open(out / "summary.csv", newline="") as fh:
        rows = {r["method"]: r for r in csv.DictReader(fh)}
    assert list(rows) == [m for m in METHODS if m not in HEADS]
    assert all(int(r["episodes"]) == 2 and np.isfinite(float(r["mean_cost"])) for r in rows.values())
    info = json.loads((out / "run_info.json").read_text())
    assert set(info["unavailable"]) == set(HEADS)
    assert all("ServedBackend gives no hidden states" in why for why in info["unavailable"].values())
    assert len(info["rounds"]) == 1  # the round trained the local copy
