"""Resumes that cannot leak: an episode the run did not finish is taken back to its start on
reopening (its pairs, the seen contexts it added and the rounds trained on its pairs move to
``run_dir/discarded/``), so that replaying it does not score with what it taught.

The references are hand-built run directories (what must stay, what must move) and runs that
were never interrupted; the model test kills a child process right after a DPO round trained on
the unfinished episode's pairs."""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
import textwrap
import warnings
from pathlib import Path
from types import SimpleNamespace
from typing import Any, ClassVar

import numpy as np
import pytest

import instructmpc as im
from instructmpc.errors import InvalidArgumentError, UnfinishedEpisodeWarning
from instructmpc.finetune.pairs import PreferencePair
from instructmpc.finetune.store import PreferenceStore
from instructmpc.loop.resume import base_weights, discard_unfinished, rollback
from instructmpc.loop.rundir import MemoryRunDir, RunDir

# -- a toy plant, its texts and a loop on it (the model test's child process runs the same code)
TOY = """
import numpy as np
A = np.array([[1.0, 0.5], [0.0, 1.0]]); B = np.array([[0.0], [0.5]])
Q = np.diag([1.0, 0.1]); R = np.array([[0.1]])
K, T = 3, 16
KICK = np.array([[0, 1.0], [0, 0], [0, 0]])
SCEN = {"calm": np.zeros((K, 2)), "push": KICK, "pull": -KICK}
TASK = "Forecast of the force on a cart"
QUIET = ["all quiet", "nothing to report", "the cart rests", "no news", "steady", "a calm hour"]

def episode(seed):
    # w (T, 2) and the contexts: a push or a pull every 4th step; calm texts repeat across episodes
    rng = np.random.default_rng(seed)
    labels = ["calm"] * T
    for t in range(3, T, 4):
        labels[t] = str(rng.choice(["push", "pull"]))
    kick = {"calm": 0.0, "push": 1.0, "pull": -1.0}
    w = np.stack([[0.0, kick[lab]] for lab in labels]) + rng.normal(0, 0.02, (T, 2))
    ctx = [f"Log: {rng.choice(QUIET)}. [calm]" if lab == "calm" else f"Log {seed}.{t}: a {lab} hits the cart. [{lab}]"
           for t, lab in enumerate(labels)]
    return w, ctx

def run_episode(loop, seed):
    # (T, S) probabilities and (T, 1) controls of one episode
    w, ctx = episode(seed)
    x = np.zeros(2)
    probs, us = [], []
    for t in range(T):
        u = loop.act(x, ctx[t])
        probs.append(loop.last_forecast.probabilities)
        us.append(u)
        x = A @ x + B @ u + w[t]
        loop.observe(w[t])
    loop.end_episode()
    return np.array(probs), np.array(us)
"""
_ns: dict[str, Any] = {}
exec(TOY, _ns)
A, B, Q, R, K, T, SCEN, TASK = (_ns[k] for k in ("A", "B", "Q", "R", "K", "T", "SCEN", "TASK"))
episode, run_episode = _ns["episode"], _ns["run_episode"]


# -- hand-built run directories ------------------------------------------------------------
def _module() -> Any:
    """What :func:`instructmpc.loop.rundir.fingerprint` reads of an L2D module (no model)."""
    return SimpleNamespace(
        names=("calm", "push"), trajectories=np.zeros((2, 3, 2)), prefix="p", backend=SimpleNamespace(identifier="fake")
    )


def _pair(context: str, episode: int, t: int) -> PreferencePair:
    return PreferencePair(context, "calm", "push", 0.1, 1.0 + t, episode=episode, t=t)


def _line(p: PreferencePair) -> str:
    return json.dumps(p.to_json(), ensure_ascii=False) + "\n"


def _round(run: Path, r: int, pairs_in_store: int) -> Path:
    """A complete adapter directory as a round writes it (the record of today's rounds)."""
    d = run / "adapters" / f"round-{r:04d}"
    d.mkdir(parents=True)
    (d / "adapter_model.safetensors").write_bytes(b"weights %d" % r)
    (d / "adapter_config.json").write_text("{}")
    meta = {"format": "instructmpc.adapter/1", "round": r, "pairs_in_store": pairs_in_store, "seconds": 1.0}
    (d / "instructmpc_adapter.json").write_text(json.dumps({**meta, "metrics": {}}))
    return d


def _open(path: Path) -> RunDir:
    run = RunDir(path)
    run.open_loop({"": _module()}, {})
    return run


def test_discard_on_a_hand_built_run_dir_with_old_round_records(tmp_path: Path) -> None:
    """Two episodes ended, the third was killed after two rounds that counted its pairs; no
    ``episode_start`` record (a run directory from before it): the seen contexts are cut by the
    discarded pairs' contexts."""
    path = tmp_path / "run"
    run = _open(path)
    run.set_episodes(2)  # no store handed out: no episode_start, as in an old loop.json
    assert "episode_start" not in json.loads((path / "loop.json").read_text())
    kept = [_pair("a", 0, 0), _pair("b", 0, 1), _pair("c", 0, 2), _pair("d", 1, 0), _pair("e", 1, 1)]
    gone = [_pair("f", 2, 0), _pair("b", 2, 1), _pair("g", 2, 2)]  # "b" had pairs before: it stays seen
    (path / "pairs.jsonl").write_text("".join(map(_line, kept + gone)))
    seen = ["a", "b", "c", "z", "d", "e", "f", "g", "y"]  # z, y: contexts that formed no pair
    (path / "seen.jsonl").write_text("".join(json.dumps(c) + "\n" for c in seen))
    r1, r2 = _round(path, 1, 3), _round(path, 2, 5)  # 5 = the pairs of episodes 0 and 1: clean
    r3, r4 = _round(path, 3, 7), _round(path, 4, 8)  # trained on episode 2's pairs
    files = {d.name: {f.name: f.read_bytes() for f in d.iterdir()} for d in (r3, r4)}

    d = discard_unfinished(_open(path), ["pairs.jsonl"])

    assert (d.episodes, d.pairs, d.seen, d.rounds, d.exact_seen) == (2, {"pairs.jsonl": 3}, 2, (3, 4), False)
    assert (path / "pairs.jsonl").read_text() == "".join(map(_line, kept))
    assert [json.loads(x) for x in (path / "seen.jsonl").read_text().splitlines()] == list("abczdey")
    assert [r["round"] for r in _open(path).rounds()] == [1, 2] and r1.is_dir() and r2.is_dir()
    assert [p.name for p in (path / "discarded").iterdir()] == [d.path.name] and d.path is not None
    assert re.fullmatch(r"\d{8}T\d{6}Z-episode-0002", d.path.name)
    assert (d.path / "pairs.jsonl").read_text() == "".join(map(_line, gone))
    assert [json.loads(x) for x in (d.path / "seen.jsonl").read_text().splitlines()] == ["f", "g"]
    moved = {p.name: {f.name: f.read_bytes() for f in p.iterdir()} for p in (d.path / "adapters").iterdir()}
    assert moved == files  # moved whole, not rewritten
    manifest = json.loads((d.path / "manifest.json").read_text())
    assert (manifest["pairs"], manifest["rounds"], manifest["episodes_kept"]) == ({"pairs.jsonl": 3}, [3, 4], 2)
    assert len(PreferenceStore(path / "pairs.jsonl")) == 5
    assert _open(path).episodes == 2
    again = discard_unfinished(_open(path), ["pairs.jsonl"])  # nothing left to take back
    assert again.empty and len(list((path / "discarded").iterdir())) == 1


def test_the_seen_contexts_are_cut_where_the_episode_started(tmp_path: Path) -> None:
    """Through :class:`RunDir` as the loop uses it: ``loop.json`` records at each episode end how
    many contexts were seen, so a context the unfinished episode saw without a pair is forgotten
    too, and one an earlier episode saw without a pair is kept; a round started before the episode
    (``pairs_in_store`` = the earlier pairs) stays."""
    path = tmp_path / "run"
    run = _open(path)
    store, seen = run.pair_stores([""])[""], run.seen_contexts()
    store.append([_pair("a", 0, 0), _pair("b", 0, 1)])
    seen.add(["a", "b", "z0"])
    run.set_episodes(1)
    store.append([_pair("c", 1, 0)])
    seen.add(["c", "z1"])
    _round(path, 1, 3)  # at episode 1's end
    run.set_episodes(2)
    store.append([_pair("d", 2, 0), _pair("e", 2, 1)])
    seen.add(["d", "z2", "e"])
    _round(path, 2, 5)
    start = json.loads((path / "loop.json").read_text())["episode_start"]
    assert start == {"episode": 2, "seen": 5, "pairs": {"pairs.jsonl": 3}}

    reopened = _open(path)
    d = reopened.discard_unfinished([""])

    assert reopened.last_discard == d
    assert (d.pairs, d.seen, d.rounds, d.exact_seen) == ({"pairs.jsonl": 2}, 3, (2,), True)
    assert [json.loads(x) for x in (path / "seen.jsonl").read_text().splitlines()] == ["a", "b", "z0", "c", "z1"]
    assert d.path is not None
    assert [json.loads(x) for x in (d.path / "seen.jsonl").read_text().splitlines()] == ["d", "z2", "e"]
    assert [p.context for p in PreferenceStore(path / "pairs.jsonl").pairs()] == ["a", "b", "c"]
    assert [r["round"] for r in reopened.rounds()] == [1]


def test_taking_back_a_finished_episode(tmp_path: Path) -> None:
    """``episodes=`` below the episodes ended takes those back too and sets the counter (what
    :func:`rollback` does for an application that did not record the loop's last episode);
    refused when a gate's or a head's state of a later episode is in the directory, or above the
    count."""
    path = tmp_path / "run"
    run = _open(path)
    store = run.pair_stores([""])[""]
    store.append([_pair("a", 0, 0)])
    run.set_episodes(1)
    store.append([_pair("b", 1, 0)])
    run.set_episodes(2)
    with pytest.raises(InvalidArgumentError, match="cannot keep 3"):
        discard_unfinished(_open(path), ["pairs.jsonl"], episodes=3)
    (path / "gate.npz").write_bytes(b"")
    with pytest.raises(InvalidArgumentError, match=r"gate\.npz"):
        discard_unfinished(_open(path), ["pairs.jsonl"], episodes=1)
    (path / "gate.npz").unlink()
    assert rollback(tmp_path / "elsewhere", 0).empty  # no loop.json: nothing to take back
    assert rollback(path, 2).empty and _open(path).episodes == 2  # the application recorded both
    d = rollback(path, 1)  # it recorded one: the loop's second is taken back (the application replays it)
    assert (d.episodes, d.pairs) == (1, {"pairs.jsonl": 1})
    assert _open(path).episodes == 1
    assert [p.context for p in PreferenceStore(path / "pairs.jsonl").pairs()] == ["a"]
    assert MemoryRunDir().discard_unfinished([""]).empty


def test_with_every_round_discarded_a_model_of_this_process_drops_its_adapter() -> None:
    """A model that holds a discarded round's LoRA (the same process reopening its run) goes back
    to the base weights; a served model cannot be reset from here: a warning says so."""

    class Peft:  # what base_weights recognises a peft model by
        peft_config: ClassVar[dict[str, Any]] = {"default": {}}

        def __init__(self, base: object) -> None:
            self.base = base

        def unload(self) -> object:
            return self.base

    base = object()
    backend = SimpleNamespace(model=Peft(base), invalidated=0)
    backend.invalidate = lambda: setattr(backend, "invalidated", backend.invalidated + 1)
    cleared: list[str] = []
    modules = [SimpleNamespace(backend=backend, clear_cache=lambda n=n: cleared.append(n)) for n in "ab"]
    base_weights(modules, served=False, where=None)  # type: ignore[arg-type]
    assert backend.model is base and backend.invalidated == 1 and cleared == ["a", "b"]
    base_weights(modules, served=False, where=None)  # type: ignore[arg-type]
    assert backend.model is base and backend.invalidated == 1  # a base model stays as it is
    with pytest.warns(UnfinishedEpisodeWarning, match="restart it with the base model"):
        base_weights(modules, served=True, where=None)  # type: ignore[arg-type]


# -- a loop without a model: the gate's state is the episode's start state -------------------
class Reader:
    """A scoring backend: the context names its scenario as ``[name]``; the answer is a fixed
    table's ``log p`` (no model, no training)."""

    version = 0
    identifier = "table-reader"
    TABLE: ClassVar[dict[str, list[float]]] = {
        "calm": [0.8, 0.1, 0.1],
        "push": [0.3, 0.6, 0.1],
        "pull": [0.3, 0.1, 0.6],
    }

    def score(self, prefix: str, suffixes: list[str], candidates: list[str]) -> np.ndarray:
        names = [c.strip() for c in candidates]
        out = []
        for s in suffixes:
            m = re.search(r"\[(\w+)\]", s)
            assert m is not None, s
            out.append([np.log(self.TABLE[m.group(1)][list(SCEN).index(n)]) for n in names])
        return np.array(out)


def _table_loop(run_dir: Path) -> im.InstructMPC:
    l2d = im.LanguageToDistribution(im.ScenarioLibrary.from_dict(SCEN), TASK, Reader())
    # no round is ever due (threshold): the pairs, the seen contexts and the gate are what is checked
    return im.InstructMPC(im.LqMpc(A, B, Q, R, horizon=K), l2d, run_dir, threshold=10**6, gate=im.TrustGate(0.5))


def test_a_killed_episode_with_a_gate_replays_as_if_never_killed(tmp_path: Path) -> None:
    ref = _table_loop(tmp_path / "ref")
    run_episode(ref, 0)
    at_start = {f: (tmp_path / "ref" / f).read_bytes() for f in ("pairs.jsonl", "seen.jsonl")}
    _, u_ref = run_episode(ref, 1)

    killed = _table_loop(tmp_path / "run")
    run_episode(killed, 0)
    w, ctx = episode(1)
    x = np.zeros(2)
    for t in range(T - 4):  # most of episode 1, then the process "dies": nothing more is written
        x = A @ x + B @ killed.act(x, ctx[t]) + w[t]
        killed.observe(w[t])
    partial = (tmp_path / "run" / "pairs.jsonl").read_text().splitlines()[at_start["pairs.jsonl"].count(b"\n") :]
    assert partial and all(json.loads(x)["episode"] == 1 for x in partial)
    del killed

    with pytest.warns(UnfinishedEpisodeWarning, match="taken back to the start of episode 1"):
        again = _table_loop(tmp_path / "run")
    assert again.episodes == 1
    for f, data in at_start.items():  # the files as the uninterrupted run had them when episode 1 began
        assert (tmp_path / "run" / f).read_bytes() == data, f
    (moved,) = (tmp_path / "run" / "discarded").iterdir()
    assert (moved / "pairs.jsonl").read_text().splitlines() == partial
    _, u = run_episode(again, 1)
    np.testing.assert_array_equal(u, u_ref)  # the gate restarted from its state at episode 1's start
    np.testing.assert_array_equal(again.learners[-1].lam, ref.learners[-1].lam)  # type: ignore[attr-defined]
    assert again.learners[-1].tau == ref.learners[-1].tau  # type: ignore[attr-defined]
    for f in ("pairs.jsonl", "seen.jsonl"):
        assert (tmp_path / "run" / f).read_bytes() == (tmp_path / "ref" / f).read_bytes(), f


# -- the bundled model: a run killed right after a round that used the episode's pairs -------
LOOP: dict[str, Any] = {"threshold": 12, "rounds": 3, "dpo": im.DpoSettings(max_steps=2, batch_size=4, max_pairs=24)}
LOOP_SRC = "threshold=12, rounds=3, dpo=im.DpoSettings(max_steps=2, batch_size=4, max_pairs=24)"


def _model_loop(run_dir: Path) -> tuple[im.InstructMPC, im.LanguageToDistribution]:
    l2d = im.LanguageToDistribution(im.ScenarioLibrary.from_dict(SCEN), TASK)  # a model of its own: rounds train it
    return im.InstructMPC(im.LqMpc(A, B, Q, R, horizon=K), l2d, run_dir, **LOOP), l2d


def _stored(run_dir: Path) -> list[dict[str, Any]]:
    return [json.loads(x) for x in (run_dir / "pairs.jsonl").read_text().splitlines()]


def _same_pairs(got: list[dict[str, Any]], want: list[dict[str, Any]]) -> None:
    assert [(p["episode"], p["t"], p["context"], p["chosen"], p["rejected"]) for p in got] == [
        (p["episode"], p["t"], p["context"], p["chosen"], p["rejected"]) for p in want
    ]
    np.testing.assert_allclose([p["dist_rejected"] for p in got], [p["dist_rejected"] for p in want], atol=1e-12)


@pytest.mark.model
@pytest.mark.slow
def test_a_run_killed_after_a_round_on_the_episodes_pairs_replays_it_with_the_adapter_it_started_with(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv("INSTRUCTMPC_TORCH_THREADS", "1")  # the same thread count here and in the child
    # the reference: episodes 0 and 1, never interrupted
    ref, ref_l2d = _model_loop(tmp_path / "ref")
    run_episode(ref, 0)
    pairs_ep0, rounds_ep0 = ref.pairs, ref.rounds_done
    p_ref, u_ref = run_episode(ref, 1)
    ref_rounds = [(r["round"], r["pairs_in_store"]) for r in ref.rounds]
    # the episode-1 round the child is killed after: the first that counted episode 1's pairs
    killed_after = next(r for r, n in ref_rounds if n > pairs_ep0)
    assert rounds_ep0 >= 1, ref_rounds  # a round before the kill too: the resume loads a kept adapter

    run_dir = tmp_path / "run"
    child = TOY + textwrap.dedent(f"""
        import os, instructmpc as im
        import instructmpc.loop.dpo_learner as dl
        real = dl.run_round
        def run_round(*args, **kw):
            res = real(*args, **kw)
            if kw["round_index"] == {killed_after}:  # its adapter is on disk: die before anything else
                print("KILLED", kw["pairs_total"], flush=True)
                os._exit(1)
            return res
        dl.run_round = run_round
        loop = im.InstructMPC(im.LqMpc(A, B, Q, R, horizon=K), im.LanguageToDistribution(SCEN, TASK),
                              {str(run_dir)!r}, {LOOP_SRC})
        run_episode(loop, 0)
        run_episode(loop, 1)
    """)
    pkg = str(Path(im.__file__).resolve().parents[1])  # the child imports the same instructmpc as this test
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([pkg, os.environ.get("PYTHONPATH", "")])}
    res = subprocess.run(
        [sys.executable, "-c", child], check=False, env=env, capture_output=True, text=True, timeout=900
    )
    assert res.returncode == 1 and "KILLED" in res.stdout, res.stderr[-3000:]
    killed_rounds = sorted(p.name for p in (run_dir / "adapters").iterdir())
    assert killed_rounds[-1] == f"round-{killed_after:04d}"
    killed_meta = json.loads((run_dir / "adapters" / killed_rounds[-1] / "instructmpc_adapter.json").read_text())
    assert killed_meta["pairs_in_store"] > pairs_ep0  # it was trained on the unfinished episode's pairs
    partial = [p for p in _stored(run_dir) if p["episode"] == 1]
    assert partial

    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        again, l2d = _model_loop(run_dir)
    assert any(issubclass(w.category, UnfinishedEpisodeWarning) for w in caught)
    assert (again.episodes, again.pairs, again.rounds_done) == (1, pairs_ep0, rounds_ep0)
    (moved,) = (run_dir / "discarded").iterdir()
    assert sorted(p.name for p in (moved / "adapters").iterdir()) == [
        f"round-{r:04d}" for r in range(rounds_ep0 + 1, killed_after + 1)
    ]
    # what the killed run had formed of episode 1 is what the uninterrupted run formed first
    _same_pairs([json.loads(x) for x in (moved / "pairs.jsonl").read_text().splitlines()], partial)
    _same_pairs(partial, [p for p in _stored(tmp_path / "ref") if p["episode"] == 1][: len(partial)])

    p, u = run_episode(again, 1)  # the replay
    assert [(r["round"], r["pairs_in_store"]) for r in again.rounds] == ref_rounds
    _same_pairs(_stored(run_dir), _stored(tmp_path / "ref"))
    np.testing.assert_allclose(p, p_ref, atol=1e-5)
    np.testing.assert_allclose(u, u_ref, atol=1e-5)
    ctx = [c for s in (7, 8) for c in episode(s)[1]]  # contexts of episodes neither run saw
    np.testing.assert_allclose(l2d.probabilities(ctx), ref_l2d.probabilities(ctx), atol=1e-5)
