"""Round validation (``loop/round_check.py``): the held-out split, the measure by hand, and, on the
bundled model, a round that unlearns the held-out texts is rejected (its weights go back, its
adapter directory holds the previous weights) while a round that teaches them is kept."""

from __future__ import annotations

import numpy as np
import pytest

import instructmpc as im
from instructmpc.errors import InvalidArgumentError
from instructmpc.finetune.pairs import PreferencePair
from instructmpc.l2d.adapters import load_adapter
from instructmpc.loop.dpo_learner import DpoLearnerSettings
from instructmpc.loop.round_check import is_heldout, preference_accuracy, split_heldout
from instructmpc.loop.rundir import MemoryPairStore
from instructmpc.loop.training import run_round
from tests.helpers.cart import SCEN, TASK

WORDS = {
    "push": ("a push hits the cart now", "a shove forward now", "the cart is pushed now"),
    "pull": ("a pull hits the cart now", "a tug backward now", "the cart is pulled now"),
}


def test_the_split_is_by_text_stable_and_near_its_fraction() -> None:
    texts = [f"report {i}" for i in range(20_000)]
    share = np.mean([is_heldout(t, 0.2) for t in texts])
    assert 0.19 < share < 0.21
    assert [is_heldout(t, 0.2) for t in texts[:50]] == [is_heldout(t, 0.2) for t in texts[:50]]
    assert not any(is_heldout(t, 0.0) for t in texts[:100])
    pairs = [PreferencePair(t, "push", "calm", 0.1, 0.9, episode=e, t=e) for t in texts[:200] for e in range(2)]
    train, held = split_heldout(pairs, 0.2)
    assert {p.context for p in train}.isdisjoint({p.context for p in held})
    assert len(train) + len(held) == len(pairs) and held
    assert split_heldout(pairs, None) == (pairs, [])


class _Table:
    """A reader given by a table of probabilities (the measure's input, by hand)."""

    names = ("calm", "push", "pull")

    def __init__(self, table: dict[str, list[float]]) -> None:
        self.table = table

    def probabilities(self, contexts: list[str]) -> np.ndarray:
        return np.array([self.table[c] for c in contexts])


def test_preference_accuracy_by_hand() -> None:
    reader = _Table({"a": [0.2, 0.7, 0.1], "b": [0.5, 0.25, 0.25]})
    pairs = {
        "m": [
            PreferencePair("a", "push", "calm", 0, 1),  # 0.7 > 0.2: right
            PreferencePair("a", "pull", "push", 0, 1),  # 0.1 < 0.7: wrong
            PreferencePair("b", "push", "pull", 0, 1),  # tie: 1/2
            PreferencePair("b", "calm", "pull", 0, 1),  # right
        ]
    }
    assert preference_accuracy({"m": reader}, pairs) == (pytest.approx(2.5 / 4), 4)
    assert preference_accuracy({"m": reader}, {"m": []}) is None


def test_bad_settings_name_the_argument() -> None:
    for kw, name in (
        ({"validation": 1.5}, "validation"),
        ({"validation": -0.1}, "validation"),
        ({"tolerance": -1.0}, "tolerance"),
    ):
        with pytest.raises(InvalidArgumentError, match=name):
            DpoLearnerSettings(**kw)  # type: ignore[arg-type]


def _store(flip_train: bool) -> tuple[MemoryPairStore, list[str]]:
    """Pairs on many distinct texts: the held-out texts' pairs are right; the training texts'
    are right too, or all reversed (``flip_train``: the round unlearns what held-out says)."""
    store, held = MemoryPairStore(), []
    pairs = []
    for i in range(120):
        label = ("push", "pull")[i % 2]
        text = f"Log {i}: {WORDS[label][i % 3]}."
        other = "pull" if label == "push" else "push"
        if is_heldout(text, 0.25):
            held.append(text)
            chosen, rejected = label, other
        else:
            chosen, rejected = (other, label) if flip_train else (label, other)
        pairs += [PreferencePair(text, chosen, rejected, 0.1, 0.9, episode=0, t=i)]
    store.append(pairs)
    assert 15 <= len(held) <= 45
    return store, held


@pytest.mark.model
@pytest.mark.parametrize("flip_train", [True, False])
def test_a_round_that_unlearns_the_held_out_texts_is_rejected(tmp_path, flip_train: bool) -> None:  # type: ignore[no-untyped-def]
    l2d = im.LanguageToDistribution(im.ScenarioLibrary.from_dict(SCEN), TASK)  # its own model
    store, held = _store(flip_train)
    before = l2d.probabilities(held)
    dpo = im.DpoSettings(max_steps=12, batch_size=8, learning_rate=5e-3)
    res = run_round(
        {"": l2d}, {"": store}, dpo, round_index=1, replay=None, balance=False,
        adapter_dir=tmp_path / "round-0001", pairs_total=len(store), validation=0.25, tolerance=0.02,
    )  # fmt: skip
    assert res.check is not None
    assert res.check.pairs == len(held)
    assert res.metrics["l2d"]["pairs_used"] == len(store) - len(held)  # the held-out texts never train
    after = l2d.probabilities(held)
    if flip_train:
        assert res.check.rejected and res.check.after < res.check.before - 0.02
        np.testing.assert_allclose(after, before, atol=1e-6)  # the weights went back
        fresh = im.LanguageToDistribution(im.ScenarioLibrary.from_dict(SCEN), TASK)
        meta = load_adapter(fresh.backend, tmp_path / "round-0001")  # what a resumed run loads
        assert meta["validation"]["rejected"] is True
        np.testing.assert_allclose(fresh.probabilities(held), before, atol=1e-5)
    else:
        assert not res.check.rejected and res.check.after >= res.check.before
        assert np.abs(after - before).max() > 0.05
