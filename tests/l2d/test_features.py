"""Language-model features: hidden states of the bundled SmolLM2-135M, ``LanguageFeatures``.

References are independent of the code under test: hidden states against a plain forward of the
full prompt (no KV-cache reuse, no padding), the principal basis against ``numpy.linalg.eigh`` of
the covariance, the probability part against ``l2d.probabilities``.
"""

from __future__ import annotations

import warnings

import numpy as np
import pytest

from instructmpc.l2d import InvalidArgumentError, LanguageFeatures, LanguageToDistribution
from instructmpc.l2d.hf import SuffixTruncatedWarning
from instructmpc.l2d.reference import PerfectReader
from instructmpc.loop.joint import JointL2D

pytestmark = pytest.mark.model

TASK = "Robot wind forecast: name the direction a gust hitting the robot at this step comes from, or calm"
SCENARIOS = {
    "calm": np.zeros((3, 2)),
    "north": np.array([[0.0, -6.0], [0.0, 0.1], [0.0, 0.0]]),
    "west": np.array([[5.0, 0.0], [0.2, 0.0], [0.0, 0.0]]),
}
CONTEXTS = [
    "Weather radar: a strong gust from the west arrives now.",
    "All quiet.",
    "Heads up, strong wind from the north hitting the robot right now. Lunch is at noon, bring a coat.",
    "Expect a moderate gust this step.",
    "",
    "Nothing to report from the radar.",
    "Gust from the north!",
    "The west door is open and a draft comes in.",
]


@pytest.fixture(scope="module")
def l2d(bundled_backend) -> LanguageToDistribution:  # type: ignore[no-untyped-def]
    return LanguageToDistribution(SCENARIOS, TASK, model=bundled_backend)


def _plain_last_hidden(l2d: LanguageToDistribution, ids: list[int]) -> np.ndarray:
    """The reference: one unpadded forward of the whole prompt, no cache."""
    import torch

    with torch.no_grad():
        out = l2d.backend.model(input_ids=torch.tensor([ids]), output_hidden_states=True)
    return np.asarray(out.hidden_states[-1][0, -1].double().numpy())


def test_batched_hidden_states_equal_a_plain_full_prompt_forward(l2d: LanguageToDistribution) -> None:
    backend = l2d.backend
    h = l2d.hidden_states(CONTEXTS)  # different lengths in one batch: left padding
    assert h.shape == (len(CONTEXTS), backend.model.config.hidden_size) and h.dtype == np.float64
    for i, c in enumerate(CONTEXTS):
        ref = _plain_last_hidden(l2d, backend.encode(l2d.prefix) + backend.encode(l2d.suffix(c)))
        np.testing.assert_allclose(h[i], ref, atol=1e-4, rtol=0, err_msg=repr(c))
    # the post-norm state is what the LM head reads: it reproduces the scores' logits
    import torch

    with torch.no_grad():
        logits = backend.model.lm_head(torch.tensor(h[:1], dtype=torch.float32))[0].double()
    lp = torch.log_softmax(logits, -1)
    want = l2d.logits(CONTEXTS[:1])[0]
    got = [float(lp[backend.encode(cand)[0]]) for cand in l2d.candidates]
    np.testing.assert_allclose(got, want, atol=2e-4)


def test_empty_and_truncated_suffixes(l2d: LanguageToDistribution) -> None:
    backend = l2d.backend
    long = " gust" * (backend.max_suffix_tokens + 20)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        h = backend.hidden_states(l2d.prefix, ["", " calm here", long])
    assert any(issubclass(w.category, SuffixTruncatedWarning) for w in caught)
    pre = backend.encode(l2d.prefix)
    np.testing.assert_allclose(h[0], _plain_last_hidden(l2d, pre), atol=1e-4, rtol=0)
    np.testing.assert_allclose(h[1], _plain_last_hidden(l2d, pre + backend.encode(" calm here")), atol=1e-4, rtol=0)
    kept = backend.encode(long)[-backend.max_suffix_tokens :]
    np.testing.assert_allclose(h[2], _plain_last_hidden(l2d, pre + kept), atol=1e-4, rtol=0)
    with pytest.raises(InvalidArgumentError):
        backend.hidden_states("", [""])


def test_the_cache_answers_a_second_call_without_the_model(
    l2d: LanguageToDistribution,
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    backend = l2d.backend
    calls: list[int] = []
    real = backend.hidden_states

    def counting(prefix: str, suffixes: list[str]) -> np.ndarray:
        calls.append(len(suffixes))
        return real(prefix, suffixes)

    monkeypatch.setattr(backend, "hidden_states", counting)
    ctx = ["A fresh context for the cache test.", "Another one.", "A fresh context for the cache test."]
    first = l2d.hidden_states(ctx)
    assert calls == [2]  # the duplicate is computed once
    np.testing.assert_array_equal(first[0], first[2])
    again = l2d.hidden_states(ctx[::-1])
    view = l2d.with_calibration(("N/A",))
    from_view = view.hidden_states(ctx[:2])
    assert calls == [2]  # neither the second call nor the calibration view ran the model
    np.testing.assert_array_equal(again, first[::-1])
    np.testing.assert_array_equal(from_view, first[:2])
    again[:] = 0.0  # callers get copies: the cache is untouched
    np.testing.assert_array_equal(l2d.hidden_states(ctx[:1])[0], first[0])
    backend.version += 1  # a weight change invalidates the cache
    try:
        l2d.hidden_states(ctx[:1])
        assert calls == [2, 1]
    finally:
        backend.version -= 1
        backend._prefix_key = None


def test_language_features_probabilities_and_principal_basis(l2d: LanguageToDistribution) -> None:
    q = 3
    basis = CONTEXTS + CONTEXTS[:2]  # duplicates count once
    f = LanguageFeatures(l2d, basis, components=q)
    S = len(SCENARIOS)
    assert (f.dim, f.scenarios, f.components, f.names) == (S + q, S, q, l2d.names)
    np.testing.assert_array_equal(f.trajectories, l2d.trajectories)
    phi = f.features(CONTEXTS)
    assert phi.shape == (len(CONTEXTS), S + q)
    np.testing.assert_array_equal(phi[:, :S], l2d.probabilities(CONTEXTS))  # the head at Θ_0 is the L2D
    # an independent PCA: eigh of the population covariance of the plain-forward hidden states
    H = np.stack(
        [_plain_last_hidden(l2d, l2d.backend.encode(l2d.prefix) + l2d.backend.encode(l2d.suffix(c))) for c in CONTEXTS]
    )
    X = H - H.mean(axis=0)
    lam, vec = np.linalg.eigh(X.T @ X / len(CONTEXTS))
    lam, vec = lam[::-1][:q], vec[:, ::-1][:, :q]
    np.testing.assert_allclose(f.mean, H.mean(axis=0), atol=1e-4, rtol=0)
    np.testing.assert_allclose(f.scale, np.sqrt(lam.sum()), rtol=1e-4)
    np.testing.assert_allclose(np.abs(f.basis.T @ vec), np.eye(q), atol=1e-3)  # same directions
    np.testing.assert_allclose(f.basis.T @ f.basis, np.eye(q), atol=1e-12)
    big = np.argmax(np.abs(f.basis), axis=0)
    assert np.all(f.basis[big, np.arange(q)] > 0)  # the sign convention
    z = phi[:, S:]
    assert np.isclose(np.mean(np.sum(z**2, axis=1)), 1.0, atol=1e-12)
    np.testing.assert_allclose(z, (H - H.mean(axis=0)) @ f.basis / f.scale, atol=1e-4)
    # reproducible, and exactly restorable from the saved basis
    again = LanguageFeatures(l2d, list(reversed(basis)), components=q)
    np.testing.assert_allclose(np.abs(again.basis.T @ f.basis), np.eye(q), atol=1e-6)
    np.testing.assert_allclose(again.basis, f.basis, atol=1e-6)
    restored = LanguageFeatures.from_basis(l2d, f.mean, f.basis, f.scale)
    assert restored.fingerprint() == f.fingerprint()
    np.testing.assert_array_equal(restored.features(CONTEXTS), phi)
    other = LanguageFeatures(l2d, basis, components=q - 1)
    assert other.fingerprint() != f.fingerprint()


def test_two_modules_concatenate_their_hidden_states(l2d: LanguageToDistribution) -> None:
    events = {"normal": np.zeros((3, 2)), "busy": np.ones((3, 2))}
    second = LanguageToDistribution(events, "Robot floor traffic: name how busy the floor is", model=l2d.backend)
    joint = JointL2D({"wind": l2d, "floor": second})
    f = LanguageFeatures(joint, CONTEXTS, components=2)
    d = l2d.backend.model.config.hidden_size
    assert f.mean.shape == (2 * d,) and f.basis.shape == (2 * d, 2)
    np.testing.assert_array_equal(f.h(CONTEXTS[:2])[:, :d], l2d.hidden_states(CONTEXTS[:2]))
    np.testing.assert_array_equal(f.h(CONTEXTS[:2])[:, d:], second.hidden_states(CONTEXTS[:2]))
    assert not np.allclose(l2d.hidden_states(CONTEXTS[:1]), second.hidden_states(CONTEXTS[:1]))  # own prompts
    phi = f.features(CONTEXTS)
    assert f.dim == len(SCENARIOS) * len(events) + 2 == phi.shape[1]
    np.testing.assert_array_equal(phi[:, : f.scenarios], joint.probabilities(CONTEXTS))


def test_typed_errors(l2d: LanguageToDistribution) -> None:
    def arg(exc: pytest.ExceptionInfo[InvalidArgumentError]) -> str | None:
        return exc.value.argument

    with pytest.raises(InvalidArgumentError) as e:
        LanguageFeatures(l2d, CONTEXTS[:3] + CONTEXTS[:3], components=3)  # 3 distinct: q <= 2
    assert arg(e) == "components"
    with pytest.raises(InvalidArgumentError) as e:
        LanguageFeatures(l2d, CONTEXTS, components=0)
    assert arg(e) == "components"
    with pytest.raises(InvalidArgumentError) as e:
        LanguageFeatures(l2d, [], components=1)
    assert arg(e) == "basis_contexts"
    with pytest.raises(InvalidArgumentError) as e:
        LanguageFeatures(object(), CONTEXTS, components=1)
    assert arg(e) == "l2d"
    reader = PerfectReader({})
    perfect = LanguageToDistribution(SCENARIOS, TASK, model=reader)
    with pytest.raises(InvalidArgumentError, match="no hidden states") as e:
        perfect.hidden_states(CONTEXTS[:1])
    assert arg(e) == "model"
    with pytest.raises(InvalidArgumentError) as e:
        LanguageFeatures(perfect, CONTEXTS, components=1)
    assert arg(e) == "model"
    f = LanguageFeatures(l2d, CONTEXTS[:3], components=1)
    l2d.backend.version += 1  # the model is frozen: a weight change is refused, not mixed in
    try:
        with pytest.raises(InvalidArgumentError) as e:
            f.features(CONTEXTS[:1])
        assert arg(e) == "l2d"
    finally:
        l2d.backend.version -= 1
        l2d.backend._prefix_key = None
