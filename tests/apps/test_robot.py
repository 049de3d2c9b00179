"""The robot plant, the context generator, the closed loop and crash + resume (real model, tiny run)."""

from __future__ import annotations

import csv
import re
from dataclasses import replace

import numpy as np
import pytest

from instructmpc import LqMpc
from instructmpc.experiments.robot import application as R


def test_plant_matches_the_paper() -> None:
    env = R.RobotTracking()
    rng = np.random.default_rng(3)
    ep = env.episode(rng)
    t = np.arange(241)
    y = np.stack([2 * np.sin(t / 38.2) ** 3, 2 * np.cos(t / 38.2) ** 3], axis=1)
    A = np.array([[1, 0, 0.2, 0], [0, 1, 0, 0.2], [0, 0, 1, 0], [0, 0, 0, 1.0]])
    for s in (0, 20, 100, 239):
        ybar, ynext = np.r_[y[s], 0, 0], np.r_[y[s + 1], 0, 0]
        ref = A @ ybar - ynext + np.r_[0, 0, -0.2 * ep.wind[s]]
        np.testing.assert_allclose(ep.w[s], ref, atol=1e-12)
    gust = np.array([s in R.GUST_STEPS for s in range(240)])
    assert np.abs(ep.wind[~gust]).max() <= 2.0 and np.abs(ep.wind[gust]).max() <= 45.0
    assert ep.labels[20] == R.compass_direction(ep.wind[20]) and ep.labels[21] == "calm"
    assert R.compass_direction(np.array([0.0, 30.0])) == "north"
    assert R.compass_direction(np.array([-30.0, -29.0])) == "southwest"


def test_contexts_announce_gusts_and_hold_calm_reports() -> None:
    env = R.RobotTracking()
    rng = np.random.default_rng(0)
    ep = env.episode(rng)
    gen = R.RobotContextGenerator(lead_steps=1, distractor_prob=0.0)
    ctx = gen.contexts(ep, rng)
    assert len(ctx) == 240
    for g in R.GUST_STEPS:
        # whole words ("north-easterly" is one): "east" must not match inside "northeast"
        words = set(re.findall(r"[\w-]+", ctx[g]))
        direction = R.compass_direction(ep.wind[g])
        assert direction in words or R._ADJ[direction] in words, (direction, ctx[g])
    assert ctx[50] == ctx[60] == ctx[70]  # the calm report is held between announcements
    assert len(set(ctx)) <= 10 * 2 + 11
    held = R.RobotContextGenerator(families=R.HELD_OUT_FAMILIES, distractor_prob=0.0).contexts(
        ep, np.random.default_rng(0)
    )
    train_words = {"radar", "Heads", "Expect"}
    assert not any(w in c for c in held for w in train_words)
    with pytest.raises(ValueError, match="families"):
        R.RobotContextGenerator(families=("nope",))


@pytest.fixture(scope="module")
def experiment(tmp_path_factory):  # type: ignore[no-untyped-def]
    """The quick experiment; it loads its own model (``l2d``, ``loop``) when a test asks for it."""
    from instructmpc.experiments.robot import RobotExperiment, RobotExperimentConfig

    cfg = RobotExperimentConfig.quick()
    return RobotExperiment(cfg, tmp_path_factory.mktemp("robot-loop"), progress=False, log=lambda m: None)


@pytest.mark.model
def test_closed_loop_without_learning_equals_a_rollout_with_the_same_predictions(experiment) -> None:  # type: ignore[no-untyped-def]
    """The step-by-step loop (act, step the plant) against the Rust rollout with ŵ = p @ W (joint)."""
    import instructmpc as im

    ep, ctx = experiment.episode(0)
    l2d = experiment.l2d("raw")
    res = experiment.run_episode(
        im.InstructMPC(experiment.mpc, l2d, None, learning=False, episode_length=len(ctx)), ep, ctx
    )
    W = l2d.trajectories
    k = experiment.config.horizon
    w_hat = np.einsum("ts,skn->tkn", res.probs, W)
    for t in range(len(ctx)):  # entries beyond the episode are ignored by the controller
        w_hat[t, max(0, len(ctx) - t) :] = 0.0
    env = experiment.env
    r = LqMpc(env.A, env.B, env.Q, env.R, horizon=k).rollout(env.x0(), ep.w, w_hat)
    np.testing.assert_allclose(res.states, r.states, atol=1e-9)
    assert abs(res.cost - r.total_cost) <= 1e-9 * max(1.0, r.total_cost)
    np.testing.assert_allclose(res.probs.sum(axis=1), 1.0, atol=1e-12)


def test_perfect_reader_cost_equals_the_direct_rollout_with_the_true_scenarios(experiment) -> None:  # type: ignore[no-untyped-def]
    """The perfect reader through the loop vs a rollout with ŵ_t = w^{true scenario of c_t}."""
    from instructmpc.experiments.robot import scenarios as F

    env, k = experiment.env, experiment.config.horizon
    for sset in ("direction", "factored"):
        costs = experiment.perfect_reader_costs(sset)
        for e in range(experiment.config.episodes):
            ep, _ = experiment.episode(e)
            if sset == "direction":
                lib = experiment.direction_library
                w_hat = np.stack([lib[lab] for lab in ep.labels])
            else:
                w_hat = np.stack([experiment.factored.trajectory(*lab) for lab in F.factored_labels(ep)])
            for t in range(env.T):
                w_hat[t, max(0, env.T - t) :] = 0.0
            direct = LqMpc(env.A, env.B, env.Q, env.R, horizon=k).rollout(env.x0(), ep.w, w_hat).total_cost
            assert costs[e] == pytest.approx(direct, rel=1e-9)
        if sset == "direction":
            first = costs
    assert np.mean(costs) < np.mean(first)  # the preview and the strength are worth something


def test_factored_scenarios_are_the_mean_windows_of_their_labels() -> None:
    """Each (direction, timing, strength) trajectory against a direct numpy mean over history."""
    from instructmpc.experiments.robot import scenarios as F

    env = R.RobotTracking(T=60)
    fs = F.build_factored_scenarios(env, k=4, episodes=120, seed=5)
    rng = np.random.default_rng(5)
    groups: dict[tuple[str, str, str], list[np.ndarray]] = {}
    for _ in range(120):
        ep = env.episode(rng)
        for t in range(env.T - 4 + 1):
            g = t if t in ep.gusts else (t + 1 if t + 1 in ep.gusts else None)
            key = (
                ("calm", "", "")
                if g is None
                else (R.compass_direction(ep.wind[g]), "now" if g == t else "next", R.gust_strength(ep.wind[g]))
            )
            groups.setdefault(key, []).append(ep.w[t : t + 4])
    for (d, tm, st), wins in groups.items():
        got = fs.trajectory(d, "now", "light") if d == "calm" else fs.trajectory(d, tm, st)
        np.testing.assert_allclose(got, np.mean(wins, axis=0), atol=1e-12)
    # a "next" gust's kick sits at offset 1, a "now" gust's at offset 0
    north_next, north_now = fs.trajectory("north", "next", "strong"), fs.trajectory("north", "now", "strong")
    assert north_next[1, 3] < -5 and abs(north_next[0, 3]) < 1 and north_now[0, 3] < -5


@pytest.mark.model
def test_contextual_calibration_divides_by_the_content_free_probabilities(experiment) -> None:  # type: ignore[no-untyped-def]
    from instructmpc.l2d import LanguageToDistribution

    backend = experiment.l2d("raw").backend
    lib = experiment.direction_library
    cf = ("N/A", "", "Nothing to report.")
    raw = LanguageToDistribution(lib, R.ROBOT_TASK, backend)
    cal = LanguageToDistribution(lib, R.ROBOT_TASK, backend, calibration=cf)
    ctx = ["Weather radar: a strong gust from the west arrives now.", "Expect still air."]
    q = raw.probabilities(list(cf)).mean(axis=0)
    expect = raw.probabilities(ctx) / q
    expect /= expect.sum(axis=1, keepdims=True)
    np.testing.assert_allclose(cal.probabilities(ctx), expect, atol=1e-12)
    view = raw.with_calibration(cf)  # shares the raw scores: nothing is scored again
    np.testing.assert_allclose(view.probabilities(ctx), expect, atol=1e-12)
    assert view.stats["cache_hits"] == len(ctx) and view.stats["scored"] == 0
    backend.invalidate()  # the weights "changed" (as after a DPO round): no calibration any more
    np.testing.assert_allclose(cal.probabilities(ctx), raw.probabilities(ctx), atol=1e-12)
    with pytest.raises(ValueError, match="calibration"):
        LanguageToDistribution(lib, R.ROBOT_TASK, backend, calibration="N/A")  # type: ignore[arg-type]


def test_balanced_pair_selection_gives_every_chosen_class_an_equal_share() -> None:
    from instructmpc.finetune import PreferencePair
    from instructmpc.loop import select_pairs

    pairs = [PreferencePair(f"c{i}", "calm", "west", 0.1, 1.0, t=i) for i in range(90)]
    pairs += [PreferencePair(f"g{i}", "west", "calm", 0.1, 1.0, t=i) for i in range(6)]
    pairs += [PreferencePair(f"n{i}", "north", "calm", 0.1, 1.0, t=i) for i in range(12)]
    got = select_pairs(pairs, replay=None, balance=True, limit=30, seed=0)
    counts = {c: sum(p.chosen == c for p in got) for c in ("calm", "west", "north")}
    assert counts == {"calm": 12, "west": 6, "north": 12}  # west runs out, the others share the rest
    plain = select_pairs(pairs, replay=None, balance=False, limit=30, seed=0)
    assert sum(p.chosen == "calm" for p in plain) > 15
    recent = select_pairs(pairs, replay=18, balance=False, limit=None, seed=0)
    assert {p.context for p in recent} == {p.context for p in pairs[-18:]}


@pytest.mark.model
@pytest.mark.slow
def test_crash_and_resume_keep_every_pair_and_adapter(tmp_path) -> None:  # type: ignore[no-untyped-def]
    from instructmpc.experiments.robot import HEADS, METHODS, CrashForTest, RobotExperiment, RobotExperimentConfig
    from instructmpc.finetune import PreferenceStore

    cfg = replace(RobotExperimentConfig.quick(), threshold=12, dpo_rounds=2, max_warmup_episodes=2)
    out = tmp_path / "run"
    exp = RobotExperiment(cfg, out, progress=False, log=lambda m: None)
    seen_sizes: list[int] = []

    def crash_after(size: int) -> None:
        seen_sizes.append(size)
        if exp.loop.rounds_done >= 1 and size > cfg.threshold + 5:  # after the first round and some more pairs
            raise CrashForTest("simulated kill")

    exp.on_pairs_appended = crash_after
    with pytest.raises(CrashForTest):
        exp.run()
    stores = sorted((out / "run").glob("pairs*.jsonl"))
    before = {(s.name, p.key) for s in stores for p in PreferenceStore(s)}
    assert len(before) == seen_sizes[-1]  # every acknowledged pair is on disk
    assert (out / "run" / "adapters" / "round-0001" / "adapter_model.safetensors").is_file()
    with pytest.raises(ValueError, match="resume"):
        RobotExperiment(cfg, out, progress=False)
    resumed = RobotExperiment(cfg, out, resume=True, progress=False, log=lambda m: None)
    summary = resumed.run()
    after = {(s.name, p.key) for s in stores for p in PreferenceStore(s)}
    assert before <= after
    assert sum(len(s.read_text().splitlines()) for s in stores) == len(after)  # no duplicate line
    rounds = resumed.loop.rounds
    assert [r["round"] for r in rounds] == [1, 2]
    assert cfg.threshold <= rounds[0]["pairs_in_store"] and 2 * cfg.threshold <= rounds[1]["pairs_in_store"]
    with open(out / "summary.csv", newline="") as fh:
        rows = list(csv.DictReader(fh))
    assert [r["method"] for r in rows] == [m for m in METHODS if m not in HEADS]  # quick: not full
    assert list(rows[0]) == ["method", "episodes", "mean_cost", "std_cost"]
    assert all(int(r["episodes"]) == cfg.episodes for r in rows)
    assert (out / "trajectories.png").stat().st_size > 10_000
    assert {r["method"] for r in summary["summary"]} == set(METHODS) - set(HEADS)
    costs = {r["method"]: float(r["mean_cost"]) for r in rows}
    assert costs["oracle"] < costs["classic"]
    with open(out / "rounds.csv", newline="") as fh:
        assert {r["module"] for r in csv.DictReader(fh)} <= {"direction", "timing", "strength"}
    with open(out / "perfect_reader.csv", newline="") as fh:
        assert [r["scenario_set"] for r in csv.DictReader(fh)] == [
            "perfect_reader_direction",
            "perfect_reader_factored",
        ]


def test_cli_registers_robot_command() -> None:
    from instructmpc.cli import build_parser

    args = build_parser().parse_args(["robot", "--quick", "--out", "x", "--resume"])
    assert args.quick and args.resume and args.out == "x" and callable(args.func)


@pytest.mark.model
@pytest.mark.slow
def test_sigkill_mid_run_then_resume_loses_no_pair(tmp_path) -> None:  # type: ignore[no-untyped-def]
    """A real kill (SIGKILL of the CLI process) while pairs are being written, then --resume."""
    import os
    import signal
    import subprocess
    import sys
    import time

    from instructmpc.finetune import PreferenceStore

    out = tmp_path / "killed"
    run = out / "run"
    cmd = [sys.executable, "-m", "instructmpc", "robot", "--quick", "--no-progress", "--out", str(out)]
    env = {**os.environ, "INSTRUCTMPC_TORCH_THREADS": "1"}
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.monotonic() + 600  # a loaded machine: the loop starts after the zero-shot rows

    def stored() -> int:
        return sum(p.read_text().count("\n") for p in run.glob("pairs*.jsonl"))

    try:
        while time.monotonic() < deadline and proc.poll() is None:
            if stored() >= 8:
                break
            time.sleep(0.2)
        assert proc.poll() is None, "the run ended before it could be killed"
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
    stores = sorted(run.glob("pairs*.jsonl"))
    before = {(s.name, p.key) for s in stores for p in PreferenceStore(s)}
    assert len(before) >= 8
    done = subprocess.run([*cmd, "--resume"], env=env, capture_output=True, text=True, timeout=600, check=False)
    assert done.returncode == 0, done.stderr[-2000:]
    after = {(s.name, p.key) for s in stores for p in PreferenceStore(s)}
    assert before <= after and sum(len(s.read_text().splitlines()) for s in stores) == len(after)
    assert (run / "adapters" / "round-0001" / "instructmpc_adapter.json").is_file()
    assert (out / "summary.csv").read_text().startswith("method,episodes,mean_cost,std_cost\n")


@pytest.mark.model
def test_live_mode_turns_typed_lines_into_contexts(experiment, capsys, monkeypatch) -> None:  # type: ignore[no-untyped-def]
    """`--live`: each line read from the stream becomes the context from the next step on, the
    predictions follow it, and the episode's pairs go into the store."""
    import io

    from instructmpc.experiments.robot import run_live

    line = "Weather radar: a strong gust from the west arrives now."
    stream = io.StringIO(line + "\n")
    loop = experiment.loop
    before = loop.pairs
    # each step's context, and the L2D's probabilities of it with the weights of that step (a
    # DPO round may run during the episode and change them)
    given: list[tuple[str, np.ndarray]] = []
    act = loop.act

    def recording_act(x, context, **kw):  # type: ignore[no-untyped-def]
        u = act(x, context, **kw)
        given.append((context, loop.l2d.probabilities([context])[0]))
        return u

    monkeypatch.setattr(loop, "act", recording_act)
    res = run_live(experiment, step_seconds=0.01, stream=stream)
    out = capsys.readouterr().out
    assert f"new context: {line!r}" in out
    first = next(int(s.split("=")[1].split()[0]) for s in out.splitlines() if "new context" in s)
    # From the step the line arrived on, the L2D was given that line, and the forecast is its
    # probabilities for that line, whether or not a DPO round ran meanwhile.
    assert len(given) == len(res.probs) and [c for c, _ in given[first:]] == [line] * (len(given) - first)
    np.testing.assert_allclose(res.probs[first], given[first][1], atol=1e-6)
    np.testing.assert_allclose(res.probs, np.stack([p for _, p in given]), atol=1e-6)
    assert loop.pairs > before
    assert np.isfinite(res.cost)
