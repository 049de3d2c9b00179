"""Pairs from texts that repeat (``InstructMPC(repeats=...)``, ``loop/repeats.py``), on a plant of
the tests' own whose feed has only twelve distinct texts: which windows form pairs, what
``threshold`` counts, which pairs a round uses, and that such a loop keeps learning."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

import instructmpc as im
from instructmpc.errors import InvalidArgumentError
from instructmpc.finetune.pairs import PreferencePair
from instructmpc.loop.dpo_learner import DpoLearnerSettings
from instructmpc.loop.repeats import RepeatIndex
from instructmpc.loop.training import recent_windows, select_pairs
from tests.helpers.cart import SCEN, TASK, A, B, K, Q, R

T = 36
#: the feed's whole vocabulary: four reports per label, twelve texts
TEXTS = {
    "calm": ("All quiet.", "Nothing to report.", "The cart rests.", "No force on the cart."),
    "push": ("A push hits the cart now.", "A shove forward now.", "The cart is pushed now.", "Push now."),
    "pull": ("A pull hits the cart now.", "A tug backward now.", "The cart is pulled now.", "Pull now."),
}


def episode(seed: int) -> tuple[np.ndarray, list[str]]:
    """Disturbances ``(T, 2)`` and one text per step; a calm report is held until the next event."""
    rng = np.random.default_rng(seed)
    labels = ["calm"] * T
    for t in range(4, T, 6):
        labels[t] = str(rng.choice(["push", "pull"]))
    kick = {"calm": 0.0, "push": 1.0, "pull": -1.0}
    w = np.array([[0.0, kick[lab]] for lab in labels]) + rng.normal(0, 0.02, (T, 2))
    texts, calm = [], None
    for lab in labels:
        if lab == "calm":
            calm = calm or str(rng.choice(TEXTS["calm"]))
            texts.append(calm)
        else:
            calm = None
            texts.append(str(rng.choice(TEXTS[lab])))
    return w, texts


def run(loop: im.InstructMPC, seeds: range) -> list[list[str]]:
    """Episodes ``seeds`` through the loop; returns their texts."""
    out = []
    for seed in seeds:
        w, texts = episode(seed)
        x = np.zeros(2)
        for t in range(T):
            u = loop.act(x, texts[t])
            x = A @ x + B @ u + w[t]
            loop.observe(w[t])
        loop.end_episode()
        out.append(texts)
    return out


def library() -> im.ScenarioLibrary:
    return im.ScenarioLibrary.from_dict(SCEN)


def pair(context: str, episode: int, t: int, chosen: str = "push", rejected: str = "calm") -> PreferencePair:
    return PreferencePair(context, chosen, rejected, 0.1, 0.9, episode=episode, t=t)


# -- the rule by hand, no model ---------------------------------------------------------------
def test_the_index_admits_n_windows_per_text_and_episode_and_counts_first_windows() -> None:
    idx = RepeatIndex(2)
    assert idx.admits("a", 0, 5)
    assert idx.record("", [pair("a", 0, 5), pair("a", 0, 5, "pull")]) != []
    assert idx.first_window_pairs == 2
    assert idx.admits("a", 0, 7)  # one window so far
    idx.record("", [pair("a", 0, 7)])
    assert not idx.admits("a", 0, 9)  # two windows of "a" in episode 0: no third
    assert idx.admits("a", 0, 7)  # a window already indexed is re-admitted (a replay adds nothing)
    assert idx.record("", [pair("a", 0, 7)]) == []
    assert idx.admits("a", 1, 3) and idx.admits("b", 0, 9)  # another episode, another text
    idx.record("", [pair("a", 1, 3)])
    assert idx.first_window_pairs == 3  # first windows: (a, 0, t=5) twice, (a, 1, t=3) once
    again = RepeatIndex(2)
    again.rebuild({"": [pair("a", 0, 5), pair("a", 0, 5, "pull"), pair("a", 0, 7), pair("a", 1, 3)]})
    assert again.first_window_pairs == idx.first_window_pairs
    assert not again.admits("a", 0, 9)


def test_a_round_keeps_each_texts_most_recent_windows() -> None:
    rng = np.random.default_rng(0)
    pairs = [
        pair(str(rng.choice(["a", "b", "c"])), int(e), int(t), str(ch))
        for e, t, ch in itertools.product(range(3), range(6), ("push", "pull"))
        if rng.random() < 0.7
    ]
    for n in (1, 2, 5):
        kept = recent_windows(pairs, n)
        for text in "abc":  # brute force: the n largest (episode, t) of the text's pairs
            wins = sorted({(p.episode, p.t) for p in pairs if p.context == text})[-n:]
            assert [p for p in kept if p.context == text] == [
                p for p in pairs if p.context == text and (p.episode, p.t) in wins
            ]
        picked = select_pairs(pairs, replay=None, balance=False, limit=None, seed=1, per_text=n)
        assert sorted(p.key for p in picked) == sorted(p.key for p in kept)


def test_repeats_is_checked() -> None:
    with pytest.raises(InvalidArgumentError, match="repeats"):
        DpoLearnerSettings(repeats=-1)


# -- on the bundled model ---------------------------------------------------------------------
@pytest.fixture(scope="module")
def shared_l2d(bundled_backend) -> im.LanguageToDistribution:  # type: ignore[no-untyped-def]
    return im.LanguageToDistribution(library(), TASK, bundled_backend)


@pytest.mark.model
def test_repeated_texts_form_pairs_at_their_first_windows_of_each_episode(shared_l2d) -> None:  # type: ignore[no-untyped-def]
    mpc = im.LqMpc(A, B, Q, R, horizon=K)
    once = im.InstructMPC(mpc, shared_l2d, None, threshold=10_000, repeats=0)
    texts = run(once, range(3))
    assert len(set(itertools.chain(*texts))) <= 12
    by_text: dict[str, set[tuple[int, int]]] = {}
    for p in once.stored_pairs()[""]:
        by_text.setdefault(p.context, set()).add((p.episode, p.t))
    assert all(len(w) == 1 for w in by_text.values())  # repeats=0: one window per text, ever

    n = 3
    loop = im.InstructMPC(mpc, shared_l2d, None, threshold=10_000, repeats=n)
    run(loop, range(3))
    pairs = loop.stored_pairs()[""]
    windows: dict[tuple[str, int], set[int]] = {}
    for p in pairs:
        windows.setdefault((p.context, p.episode), set()).add(p.t)
    for e, ep_texts in enumerate(texts):  # brute force: the first n steps of each text in each episode
        for text in set(ep_texts):
            steps = [t for t, c in enumerate(ep_texts) if c == text][:n]
            assert windows.get((text, e), set()) == set(steps)
    first = {key: min(ts) for key, ts in windows.items()}
    counted = sum(1 for p in pairs if p.t == first[(p.context, p.episode)])
    assert loop.counted_pairs == counted
    assert counted > once.pairs  # texts seen again in later episodes count again
    assert loop.pairs > counted  # later windows add evidence that threshold does not count


@pytest.mark.model
def test_a_feed_of_twelve_texts_keeps_learning(tmp_path) -> None:  # type: ignore[no-untyped-def]
    """The stall of the first-seen rule: with twelve distinct texts it never reaches a threshold
    of 40; with repeats it does, runs a round, and a reopened run counts the same."""
    mpc = im.LqMpc(A, B, Q, R, horizon=K)
    dpo = im.DpoSettings(max_steps=2, batch_size=4)
    l2d = im.LanguageToDistribution(library(), TASK)  # its own model: the round changes its weights
    stalled = im.InstructMPC(mpc, l2d, None, threshold=40, rounds=1, dpo=dpo, repeats=0)
    run(stalled, range(4))
    assert stalled.rounds_done == 0 and stalled.pairs < 40
    loop = im.InstructMPC(mpc, l2d, tmp_path / "run", threshold=40, rounds=1, dpo=dpo, repeats=4)
    run(loop, range(4))
    assert loop.rounds_done == 1
    assert loop.rounds[0]["counted_pairs"] >= 40
    reopened = im.InstructMPC(mpc, l2d, tmp_path / "run", threshold=40, rounds=1, dpo=dpo, repeats=4)
    assert reopened.counted_pairs == loop.counted_pairs
    assert reopened.pairs == loop.pairs
