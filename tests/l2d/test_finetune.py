"""Preference pairs (distance rule), the durable store, DPO rounds and adapters (real model)."""

from __future__ import annotations

import itertools
import json
import warnings

import numpy as np
import pytest

from instructmpc.finetune import PreferencePair, PreferenceStore, preference_pairs, scenario_distances
from instructmpc.finetune.store import TornLineWarning
from instructmpc.l2d import InvalidArgumentError
from tests.helpers.deps import require

TASK = "Robot wind forecast: name the direction a gust hitting the robot at this step comes from, or calm"


def _lib() -> tuple[list[str], np.ndarray]:
    names = ["calm", "north", "west", "east"]
    W = np.zeros((4, 3, 2))
    W[1, 0] = [0, -6]
    W[2, 0] = [5, 0]
    W[3, 0] = [-5, 0.5]
    return names, W


def test_distance_rule_pairs_from_a_known_window() -> None:
    names, W = _lib()
    w = np.array([[4.0, 0.3], [0.1, 0.0], [0.0, -0.1]])  # close to "west"
    # independent distances
    d = np.array([np.sqrt(((w - W[s]) ** 2).sum()) for s in range(4)])
    np.testing.assert_allclose(scenario_distances(w, W), d)
    pairs = preference_pairs("ctx", w, names, W, strategy="all", episode=3, t=7)
    expected = {(names[i], names[j]) for i, j in itertools.permutations(range(4), 2) if d[i] < d[j]}
    assert {(p.chosen, p.rejected) for p in pairs} == expected
    assert len(pairs) == 6
    for p in pairs:
        assert p.dist_chosen < p.dist_rejected
        assert p.context == "ctx" and p.episode == 3 and p.t == 7
    best = names[int(np.argmin(d))]
    assert best == "west"
    bvr = preference_pairs("ctx", w, names, W, strategy="best_vs_rest")
    assert {p.chosen for p in bvr} == {"west"} and {p.rejected for p in bvr} == set(names) - {"west"}
    # "hardest": the closest against the worse scenarios the model found most probable
    probs = np.array([0.1, 0.5, 0.05, 0.35])
    hard = preference_pairs("ctx", w, names, W, strategy="hardest", probabilities=probs, max_pairs=2)
    assert [(p.chosen, p.rejected) for p in hard] == [("west", "north"), ("west", "east")]
    # a truncated window at the episode's end compares the first h steps only
    short = preference_pairs("ctx", w[:1], names, W, strategy="best_vs_rest")
    d1 = np.array([np.linalg.norm(w[0] - W[s, 0]) for s in range(4)])
    assert short[0].chosen == names[int(np.argmin(d1))]
    with pytest.raises(InvalidArgumentError, match="window"):
        scenario_distances(np.zeros((4, 2)), W)
    with pytest.raises(InvalidArgumentError, match="probabilities"):
        preference_pairs("ctx", w, names, W, strategy="hardest")


def test_store_is_durable_deduplicated_and_survives_a_torn_line(tmp_path) -> None:  # type: ignore[no-untyped-def]
    path = tmp_path / "pairs.jsonl"
    store = PreferenceStore(path)
    pairs = [PreferencePair(f"c{i}", "west", "calm", 0.1, 1.0, episode=0, t=i) for i in range(5)]
    assert store.append(pairs[:3]) == 3
    assert store.append(pairs[1:4]) == 1  # duplicates skipped
    # a crash in the middle of a write leaves a torn last line
    with open(path, "a", encoding="utf-8") as fh:
        fh.write(json.dumps(pairs[4].to_json())[:20])
    with pytest.warns(TornLineWarning):
        again = PreferenceStore(path)
    assert [p.context for p in again] == ["c0", "c1", "c2", "c3"]
    assert path.read_text().endswith("\n")
    assert again.append([pairs[4]]) == 1
    assert len(PreferenceStore(path)) == 5


@pytest.fixture(scope="module")
def trained(tmp_path_factory):  # type: ignore[no-untyped-def]
    """One short DPO round on the real model (its own: the round changes its weights); returns
    (l2d, pairs, before, after, adapter dir)."""
    require("peft")
    from instructmpc.finetune import DpoSettings, dpo_round, save_adapter
    from instructmpc.l2d import LanguageToDistribution

    names, W = _lib()
    l2d = LanguageToDistribution(dict(zip(names, W, strict=True)), TASK, batch_size=8)
    contexts = [
        "Weather radar: a strong gust from the west arrives now.",
        "Expect a strong westerly gust this step.",
        "Heads up, moderate wind from the west hitting the robot right now.",
        "The battery is at 40%. Weather radar: a moderate gust from the west arrives now.",
    ]
    pairs = [PreferencePair(c, "west", r, 0.0, 1.0, t=i) for i, c in enumerate(contexts) for r in ("calm", "north")]
    before = l2d.probabilities(contexts)
    metrics = dpo_round(l2d, pairs, DpoSettings(max_steps=4, batch_size=4, seed=1))
    after = l2d.probabilities(contexts)
    adir = save_adapter(
        l2d.backend,
        tmp_path_factory.mktemp("adapters") / "round-0001",
        {"dataset_size": len(pairs), "metrics": {"loss_last": metrics.loss_last}},
    )
    return l2d, contexts, before, after, adir, metrics


@pytest.mark.model
def test_one_short_dpo_round_raises_the_chosen_probability(trained) -> None:  # type: ignore[no-untyped-def]
    l2d, _, before, after, _, metrics = trained
    j = l2d.names.index("west")
    assert np.all(after[:, j] > before[:, j]), (before[:, j], after[:, j])
    assert metrics.steps == 4 and metrics.loss_last < metrics.loss_first
    np.testing.assert_allclose(after.sum(axis=1), 1.0, atol=1e-12)


@pytest.mark.model
def test_adapter_save_and_reload_reproduce_probabilities(trained) -> None:  # type: ignore[no-untyped-def]
    from instructmpc.finetune import load_adapter
    from instructmpc.finetune.dpo import ADAPTER_META, latest_adapter
    from instructmpc.l2d import LanguageToDistribution

    _, contexts, _, after, adir, _ = trained
    meta = json.loads((adir / ADAPTER_META).read_text())
    assert meta["dataset_size"] == 8 and "loss_last" in meta["metrics"]
    assert not [p for p in adir.parent.iterdir() if p.name.startswith(".")]  # no temp dir left
    assert latest_adapter(adir.parent) == adir
    names, W = _lib()
    fresh = LanguageToDistribution(dict(zip(names, W, strict=True)), TASK, batch_size=8)
    load_adapter(fresh.backend, adir)
    np.testing.assert_allclose(fresh.probabilities(contexts), after, atol=1e-5, rtol=0)


@pytest.mark.model
def test_trl_engine_runs_one_round_and_moves_toward_chosen(tmp_path) -> None:  # type: ignore[no-untyped-def]
    """The reference implementation (trl DPOTrainer + peft LoRA) on 2 steps."""
    require("trl")
    from instructmpc.finetune import DpoSettings, dpo_round
    from instructmpc.l2d import LanguageToDistribution

    names, W = _lib()
    l2d = LanguageToDistribution(dict(zip(names, W, strict=True)), TASK, batch_size=8)
    ctx = ["Expect a strong northerly gust this step.", "Weather radar: a strong gust from the north arrives now."]
    pairs = [PreferencePair(c, "north", "calm", 0.0, 1.0, t=i) for i, c in enumerate(ctx)]
    before = l2d.probabilities(ctx)
    m = dpo_round(
        l2d, pairs, DpoSettings(engine="trl", max_steps=2, batch_size=2, learning_rate=3e-3), workdir=tmp_path
    )
    after = l2d.probabilities(ctx)
    assert m.steps == 2
    j = names.index("north")
    assert after[:, j].mean() > before[:, j].mean()


def test_store_keeps_a_valid_last_line_that_lacks_its_newline(tmp_path) -> None:  # type: ignore[no-untyped-def]
    """Only a line that does not parse is torn; a complete record without its newline is data."""
    path = tmp_path / "pairs.jsonl"
    pairs = [PreferencePair(f"c{i}", "west", "calm", 0.1, 1.0, episode=0, t=i) for i in range(4)]
    # written by hand, independently of the store: two full lines, the third without "\n"
    path.write_text("".join(json.dumps(p.to_json()) + "\n" for p in pairs[:2]) + json.dumps(pairs[2].to_json()))
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # a kept line is no repair worth a warning
        store = PreferenceStore(path)
    assert [p.context for p in store] == ["c0", "c1", "c2"]
    assert store.append([pairs[3]]) == 1
    lines = path.read_text().splitlines()
    assert [json.loads(line)["context"] for line in lines] == ["c0", "c1", "c2", "c3"]
    assert [p.context for p in PreferenceStore(path)] == ["c0", "c1", "c2", "c3"]
    # a torn record is dropped, with a warning
    with open(path, "a", encoding="utf-8") as fh:
        fh.write('{"context": "c4", "cho')
    with pytest.warns(TornLineWarning, match="torn"):
        again = PreferenceStore(path)
    assert len(again) == 4 and path.read_text().endswith("}\n")
    # a bad line in the middle is corruption, not a torn write: it raises, naming the line
    path.write_text(json.dumps(pairs[0].to_json()) + "\nnot json\n" + json.dumps(pairs[1].to_json()) + "\n")
    with pytest.raises(InvalidArgumentError, match=r"pairs.jsonl:2"):
        PreferenceStore(path)
