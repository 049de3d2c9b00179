"""The closed loop `im.InstructMPC` on a small plant of the tests' own (a cart pushed or pulled),
with the bundled language model: learning, resume, SIGKILL, background rounds, bad input."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
import time
import warnings

import numpy as np
import pytest

import instructmpc as im
from tests.helpers.cart import SCEN, TASK, A, B, K, Q, R
from tests.helpers.paths import DOCS

T = 48
CART = """
import numpy as np
A = np.array([[1.0, 0.5], [0.0, 1.0]]); B = np.array([[0.0], [0.5]])
def episode(seed, T=48):
    rng = np.random.default_rng(seed)
    labels = ["calm"] * T
    for t in range(4, T, 6):
        labels[t] = str(rng.choice(["push", "pull"]))
    kick = {"calm": 0.0, "push": 1.0, "pull": -1.0}
    w = np.stack([[0.0, kick[lab]] for lab in labels]) + rng.normal(0, 0.02, (T, 2))
    ctx = []
    for t, lab in enumerate(labels):
        if lab == "calm":
            ctx.append(f"Log {t}: {rng.choice(['all quiet', 'nothing to report', 'the cart rests'])}.")
        else:
            what = rng.choice({"push": ["a push", "a shove forward"], "pull": ["a pull", "a tug backward"]}[lab])
            ctx.append(f"Log {t}: {what} hits the cart now.")
    return w, ctx, labels
"""
_ns: dict = {}
exec(CART, _ns)  # the same episode generator the child process of the SIGKILL test uses
episode = _ns["episode"]


@pytest.fixture(scope="module")
def mpc() -> im.LqMpc:
    return im.LqMpc(A, B, Q, R, horizon=K)


@pytest.fixture(scope="module")
def l2d(bundled_backend) -> im.LanguageToDistribution:  # type: ignore[no-untyped-def]
    """On the shared model: for loops that do not train (no DPO round, no adapter loaded)."""
    return im.LanguageToDistribution(im.ScenarioLibrary.from_dict(SCEN), TASK, bundled_backend)


def run_episode(loop: im.InstructMPC, seed: int) -> tuple[float, float, np.ndarray]:
    """Cost of one episode, mean p(true scenario) at event steps, the (T, S) probabilities."""
    w, ctx, labels = episode(seed)
    x = np.zeros(2)
    cost, p_true, probs = 0.0, [], []
    for t in range(T):
        u = loop.act(x, ctx[t])
        f = loop.last_forecast
        assert f is not None
        probs.append(f.probabilities)
        if labels[t] != "calm":
            p_true.append(f.probabilities[f.names.index(labels[t])])
        cost += float(x @ Q @ x + u @ R @ u)
        x = A @ x + B @ u + w[t]
        loop.observe(w[t])
    loop.end_episode()
    return cost + float(x @ loop.controller.P @ x), float(np.mean(p_true)), np.array(probs)


@pytest.fixture(scope="module")
def trained(tmp_path_factory, mpc):  # type: ignore[no-untyped-def]
    """Zero-shot on the evaluation episode, then two learning episodes (one DPO round), then the
    same evaluation episode again; on a model of its own (the round changes its weights)."""
    l2d = im.LanguageToDistribution(im.ScenarioLibrary.from_dict(SCEN), TASK)
    run_dir = tmp_path_factory.mktemp("loop") / "run"
    zero = run_episode(im.InstructMPC(mpc, l2d, None, learning=False), 99)
    loop = im.InstructMPC(
        mpc, l2d, run_dir, threshold=60, rounds=1, dpo=im.DpoSettings(max_steps=16, batch_size=8), balance=True
    )
    for e in range(2):
        run_episode(loop, e)
    after = run_episode(im.InstructMPC(mpc, l2d, None, learning=False), 99)
    return {"zero": zero, "after": after, "loop": loop, "run_dir": run_dir, "l2d": l2d}


@pytest.mark.model
def test_one_dpo_round_raises_p_true_at_events_and_lowers_cost(trained) -> None:  # type: ignore[no-untyped-def]
    (c0, p0, _), (c1, p1, _) = trained["zero"], trained["after"]
    assert trained["loop"].rounds_done == 1
    assert p1 > p0 + 0.2, (p0, p1)
    assert c1 < c0, (c0, c1)
    # the oracle cost (exact forecasts) bounds what any forecast can do
    w, _, _ = episode(99)
    oracle = im.LqMpc(A, B, Q, R, horizon=K).rollout(np.zeros(2), w, im.perfect_predictions(w, K)).total_cost
    assert oracle <= c1 + 1e-9


@pytest.mark.model
def test_reopening_the_run_dir_resumes_rounds_pairs_and_adapter(trained, mpc) -> None:  # type: ignore[no-untyped-def]
    loop = trained["loop"]
    ctx = episode(99)[1]
    expect = trained["l2d"].probabilities(ctx)  # the tuned model (the adapter is loaded in its backend)
    fresh = im.LanguageToDistribution(im.ScenarioLibrary.from_dict(SCEN), TASK)  # a new process would do this
    before = fresh.probabilities(ctx)
    again = im.InstructMPC(mpc, fresh, trained["run_dir"], threshold=60, rounds=1)
    assert again.rounds_done == loop.rounds_done == 1
    assert again.pairs == loop.pairs > 60
    assert again.episodes == 2
    np.testing.assert_allclose(fresh.probabilities(ctx), expect, atol=1e-5)
    assert np.abs(before - expect).max() > 0.1  # the resume really loaded the adapter
    stored = [json.loads(line) for line in (trained["run_dir"] / "pairs.jsonl").read_text().splitlines()]
    assert len(stored) == again.pairs


@pytest.mark.model
def test_loop_without_learning_equals_a_rust_rollout_with_the_same_predictions(mpc, l2d) -> None:  # type: ignore[no-untyped-def]
    loop = im.InstructMPC(mpc, l2d, None, learning=False, episode_length=T)
    w, ctx, _ = episode(5)
    x = np.zeros(2)
    states = [x]
    probs = []
    for t in range(T):
        u = loop.act(x, ctx[t])
        probs.append(loop.last_forecast.probabilities)  # type: ignore[union-attr]
        x = A @ x + B @ u + w[t]
        states.append(x)
        loop.observe(w[t])
    w_hat = np.einsum("ts,skn->tkn", np.array(probs), l2d.trajectories)
    for t in range(T):
        w_hat[t, max(0, T - t) :] = 0.0
    r = mpc.rollout(np.zeros(2), w, w_hat)
    np.testing.assert_allclose(np.array(states), r.states, atol=1e-10)


@pytest.mark.model
def test_pairs_follow_the_distance_rule_including_the_shorter_tail_windows(mpc, l2d) -> None:  # type: ignore[no-untyped-def]
    loop = im.InstructMPC(mpc, l2d, None, threshold=10_000, pair_rule="all", pairs_per_step=None)
    w, ctx, _ = episode(7)
    x = np.zeros(2)
    for t in range(T):
        u = loop.act(x, ctx[t])
        x = A @ x + B @ u + w[t]
        loop.observe(w[t])
    assert max(p.t for p in loop.stored_pairs()[""]) == T - K  # windows of the last K-1 steps still open
    loop.end_episode()
    pairs = loop.stored_pairs()[""]
    assert {p.t for p in pairs} >= {T - 2, T - 1}
    names = list(SCEN)
    Wt = np.stack([SCEN[n] for n in names])
    for p in pairs:
        h = min(K, T - p.t)
        d = np.linalg.norm((w[p.t : p.t + h][None] - Wt[:, :h]).reshape(len(names), -1), axis=1)
        assert p.dist_chosen == pytest.approx(d[names.index(p.chosen)], abs=1e-12)
        assert p.dist_rejected == pytest.approx(d[names.index(p.rejected)], abs=1e-12)
        assert d[names.index(p.chosen)] < d[names.index(p.rejected)]
    assert len({p.context for p in pairs}) == len(set(ctx))  # one set of pairs per new context


@pytest.mark.model
def test_bad_input_is_a_typed_value_error_naming_the_argument(mpc, l2d) -> None:  # type: ignore[no-untyped-def]
    from instructmpc.loop import LoopInputError, LoopStateError

    loop = im.InstructMPC(mpc, l2d, None, learning=False)
    with pytest.raises(LoopStateError, match="`w`"):
        loop.observe(np.zeros(2))
    with pytest.raises(LoopInputError, match=r"`x`.*NaN"):
        loop.act(np.array([np.nan, 0.0]), "calm")
    with pytest.raises(LoopInputError, match="`x`"):
        loop.act(np.zeros((2, 1)), "calm")
    with pytest.raises(LoopInputError, match="`context`"):
        loop.act(np.zeros(2), 3)  # type: ignore[arg-type]
    with pytest.raises(LoopInputError, match="`trajectories`"):
        loop.act(np.zeros(2), "calm", trajectories=np.zeros((3, K, 5)))
    loop.act(np.zeros(2), "calm")
    with pytest.raises(LoopStateError):
        loop.act(np.zeros(2), "calm")
    for bad in (np.zeros(3), np.array([np.inf, 0.0]), "ab"):
        with pytest.raises(ValueError, match="`w`"):
            loop.observe(bad)
    loop.observe(np.zeros(2))
    for kwargs in ({"threshold": 0}, {"rounds": -1}, {"training": "later"}, {"pair_rule": "nearest"}, {"replay": 0}):
        with pytest.raises(ValueError, match=next(iter(kwargs))):
            im.InstructMPC(mpc, l2d, None, **kwargs)
    with pytest.raises(ValueError, match="controller"):
        im.InstructMPC(object(), l2d, None)
    with pytest.raises(ValueError, match="horizon"):
        im.InstructMPC(im.LqMpc(A, B, Q, R, horizon=K + 1), l2d, None)


@pytest.mark.model
def test_another_scenario_set_or_prompt_on_the_same_run_dir_is_an_error(tmp_path, mpc, l2d) -> None:  # type: ignore[no-untyped-def]
    from instructmpc.loop import RunDirMismatchError

    im.InstructMPC(mpc, l2d, tmp_path / "r")
    same = im.LanguageToDistribution({**SCEN, "calm": -SCEN["calm"]}, TASK, l2d.backend)  # -0.0 is 0.0
    im.InstructMPC(mpc, same, tmp_path / "r")
    other = im.LanguageToDistribution({**SCEN, "pull": -2 * SCEN["push"]}, TASK, l2d.backend)
    with pytest.raises(RunDirMismatchError, match="trajectories"):
        im.InstructMPC(mpc, other, tmp_path / "r")
    reworded = im.LanguageToDistribution(SCEN, "Forecast of the wind", l2d.backend)
    with pytest.raises(RunDirMismatchError, match="prompt"):
        im.InstructMPC(mpc, reworded, tmp_path / "r")


@pytest.mark.model
def test_a_torn_last_line_of_the_seen_file_is_dropped_with_a_warning(tmp_path, mpc, l2d) -> None:  # type: ignore[no-untyped-def]
    loop = im.InstructMPC(mpc, l2d, tmp_path / "r", threshold=10_000)
    run_episode(loop, 3)
    seen = tmp_path / "r" / "seen.jsonl"
    n = len(seen.read_text().splitlines())
    with open(seen, "a") as fh:
        fh.write('"Log 99: half a wri')
    with pytest.warns(RuntimeWarning, match="torn"):
        again = im.InstructMPC(mpc, l2d, tmp_path / "r", threshold=10_000)
    assert len(seen.read_text().splitlines()) == n and again.pairs == loop.pairs


@pytest.mark.model
def test_sigkill_mid_run_loses_no_reported_pair(tmp_path) -> None:  # type: ignore[no-untyped-def]
    """A child process runs the loop and prints the store size after each acknowledged batch; it
    is killed with SIGKILL while a (background) DPO round trains; reopening the run_dir finds every
    pair it had reported, and the killed round left nothing that counts as a round."""
    run_dir = tmp_path / "killed"
    child = CART + textwrap.dedent(f"""
        import sys, instructmpc as im
        kick = np.array([[0, 1.0], [0, 0], [0, 0]])
        scen = {{"calm": np.zeros((3, 2)), "push": kick, "pull": -kick}}
        Q = np.diag([1.0, 0.1]); R = np.array([[0.1]])
        loop = im.InstructMPC(im.LqMpc(A, B, Q, R, horizon=3), im.LanguageToDistribution(scen, {TASK!r}),
                              {str(run_dir)!r}, threshold=40, rounds=1, dpo=im.DpoSettings(max_steps=200, batch_size=4),
                              training="background")
        for e in range(50):
            w, ctx, _ = episode(e)
            x = np.zeros(2)
            for t in range(48):
                u = loop.act(x, ctx[t])
                x = A @ x + B @ u + w[t]
                if loop.observe(w[t]):
                    print("PAIRS", loop.pairs, flush=True)
            loop.end_episode()
    """)
    env = {**os.environ, "INSTRUCTMPC_TORCH_THREADS": "1"}
    proc = subprocess.Popen(
        [sys.executable, "-c", child], env=env, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True
    )
    assert proc.stdout is not None
    reported = 0
    deadline = time.monotonic() + 240
    try:
        for line in proc.stdout:
            if line.startswith("PAIRS"):
                reported = int(line.split()[1])
            if reported >= 40 or time.monotonic() > deadline:  # the threshold: a long round trains in the background
                break
        assert proc.poll() is None, "the child ended before it could be killed"
        time.sleep(2.0)  # let it get into the DPO round
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
        proc.stdout.close()
    assert reported >= 40
    mpc = im.LqMpc(A, B, Q, R, horizon=K)
    fresh = im.LanguageToDistribution(SCEN, TASK)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # a torn last line may be reported
        again = im.InstructMPC(mpc, fresh, run_dir, threshold=40, rounds=1)
    # the killed episode's pairs were moved to discarded/ (tests/loop/test_resume_leak.py), not lost
    moved = sum(len(f.read_text().splitlines()) for f in run_dir.glob("discarded/*/pairs.jsonl"))
    assert again.pairs + moved >= reported
    lines = (run_dir / "pairs.jsonl").read_text().splitlines()
    assert len(lines) == again.pairs  # no duplicate, nothing torn left behind
    assert again.rounds_done == 0  # the round was killed: no half-written adapter counts as a round
    assert not list((run_dir / "adapters").glob("round-*")) if (run_dir / "adapters").exists() else True


@pytest.mark.model
def test_background_round_keeps_act_answering_and_swaps_the_adapter(tmp_path, mpc) -> None:  # type: ignore[no-untyped-def]
    l2d = im.LanguageToDistribution(SCEN, TASK)
    loop = im.InstructMPC(mpc, l2d, tmp_path / "bg", threshold=40, rounds=1, training="background",
                          dpo=im.DpoSettings(max_steps=12, batch_size=8), balance=True)  # fmt: skip
    acts_while_training = 0
    latencies = []
    probe = "Log 1000: a push hits the cart now."
    before = l2d.probabilities([probe])[0]
    for e in range(6):
        w, ctx, _ = episode(20 + e)
        x = np.zeros(2)
        for t in range(T):
            t0 = time.perf_counter()
            u = loop.act(x, ctx[t])
            latencies.append(time.perf_counter() - t0)
            if loop.training_in_progress:
                acts_while_training += 1
            x = A @ x + B @ u + w[t]
            loop.observe(w[t])
        loop.end_episode()
        if loop.rounds_done == 1:
            break
    loop.close()
    assert not loop.training_in_progress  # close() waited and started no new round
    assert acts_while_training >= 3, "act() must keep answering while the round trains"
    assert loop.rounds_done == 1 and loop.stats["adapter_swaps"] == 1
    after = l2d.probabilities([probe])[0]
    assert np.abs(after - before).max() > 0.05  # the live model now has the new adapter
    assert (tmp_path / "bg" / "adapters" / "round-0001" / "adapter_model.safetensors").is_file()


@pytest.mark.model
def test_joint_l2d_is_the_product_of_its_modules(l2d) -> None:  # type: ignore[no-untyped-def]
    k, n = 2, 1
    base = np.full((k, n), 0.5)
    a = im.LanguageToDistribution({"sunny": base + 1, "cloudy": base - 1}, "Weather", l2d.backend)
    b = im.LanguageToDistribution({"normal": base, "busy": base - 2, "idle": base + 0.5}, "Load", l2d.backend)
    joint = im.JointL2D({"weather": a, "event": b}, baseline=base)
    assert joint.names == ("sunny normal", "sunny busy", "sunny idle", "cloudy normal", "cloudy busy", "cloudy idle")
    ctx = ["Sunny day, a conference in the hall.", "Rain all day."]
    pa, pb = a.probabilities(ctx), b.probabilities(ctx)
    expect = np.array([[pa[i, s] * pb[i, e] for s in range(2) for e in range(3)] for i in range(2)])
    np.testing.assert_allclose(joint.probabilities(ctx), expect, atol=1e-15)
    W = joint.trajectories
    np.testing.assert_allclose(W[joint.names.index("cloudy busy")], base - 1 - 2)
    np.testing.assert_allclose(W[joint.names.index("sunny idle")], base + 1 + 0.5)
    # pairs per module: with components, each module ranks its own trajectories
    ctrl = _HorizonController(k)
    loop = im.InstructMPC(ctrl, joint, None, threshold=10_000, pair_rule="best_vs_rest", pairs_per_step=None)
    comps = {"weather": np.array([1.5]), "event": np.array([-1.5])}
    for _ in range(2):
        loop.act(np.zeros(1), ctx[0])
        loop.observe(np.array([base[0, 0] + 1 - 2]), components=comps)
    loop.end_episode()
    got = loop.stored_pairs()
    assert {(p.chosen, p.rejected) for p in got["weather"]} == {("sunny", "cloudy")}
    assert {(p.chosen, p.rejected) for p in got["event"]} == {("busy", "normal"), ("busy", "idle")}
    # without components: a module's alternatives are ranked with the others at their best
    for _ in range(2):
        loop.act(np.zeros(1), ctx[1])
        loop.observe(np.array([-2.5]))  # exactly "cloudy busy"
    loop.end_episode()
    got = loop.stored_pairs()
    assert {(p.chosen, p.rejected) for p in got["weather"] if p.context == ctx[1]} == {("cloudy", "sunny")}
    assert {(p.chosen, p.rejected) for p in got["event"] if p.context == ctx[1]} == {
        ("busy", "normal"),
        ("busy", "idle"),
    }
    assert ctrl.seen[0].mean.shape == (k, n) and ctrl.seen[0].trajectories.shape == (6, k, n)
    np.testing.assert_allclose(ctrl.seen[0].mean, np.einsum("s,skn->kn", joint.probabilities([ctx[0]])[0], W))


class _HorizonController:
    """A scenario-weighted controller stand-in that records what it is given."""

    def __init__(self, horizon: int) -> None:
        self.horizon = horizon
        self.seen: list[im.Forecast] = []

    def act(self, x: np.ndarray, forecast: im.Forecast) -> np.ndarray:
        self.seen.append(forecast)
        return -forecast.mean[0]


@pytest.mark.model
@pytest.mark.slow
def test_the_docs_example_runs(tmp_path) -> None:  # type: ignore[no-untyped-def]
    doc = (DOCS / "loop.md").read_text()
    code = doc.split("```python\n", 1)[1].split("```", 1)[0]
    res = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, capture_output=True, text=True,
                         timeout=300, check=False,
                         env={**os.environ, "INSTRUCTMPC_TORCH_THREADS": "1"})  # fmt: skip
    assert res.returncode == 0, res.stderr[-3000:]
    pairs, rounds = (int(v) for v in res.stdout.split()[1::2])
    assert 1 <= rounds <= pairs // 30, res.stdout  # a round every 30 new pairs


def test_with_backend_views_score_with_their_own_backend_and_caches() -> None:
    from instructmpc.l2d.reference import PerfectReader

    lib = im.ScenarioLibrary.from_dict({"calm": [[0.0, 0.0]], "push": [[0.0, 1.0]]})
    north = PerfectReader({})
    l2d = im.LanguageToDistribution(lib, "Cart force", north)
    north.truth = {l2d.prefix: {l2d.suffix("a push"): " push"}}
    south = PerfectReader({l2d.prefix: {l2d.suffix("a push"): " calm"}})
    p_live = l2d.probabilities(["a push"])[0]
    view = l2d.with_backend(south)
    p_view = view.probabilities(["a push"])[0]
    assert p_live.argmax() == 1 and p_view.argmax() == 0  # each its own backend
    assert view._cache is not l2d._cache and view._hidden_cache is not l2d._hidden_cache
    assert len(l2d._cache) == 1 and len(view._cache) == 1  # neither wrote into the other
    assert view.stats["scored"] == 1 and l2d.stats["scored"] == 1
    assert view.prefix == l2d.prefix and view.names == l2d.names
