"""The robot plant, the context generator, the closed loop and crash + resume (real model, tiny run)."""

from __future__ import annotations

import csv
import json
from dataclasses import replace

import numpy as np
import pytest

from instructmpc import LqMpc
from instructmpc.envs import robot as R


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
        assert R.compass_direction(ep.wind[g]) in ctx[g] or R._ADJ[R.compass_direction(ep.wind[g])] in ctx[g]
    assert ctx[50] == ctx[60] == ctx[70]  # the calm report is held between announcements
    assert len(set(ctx)) <= 10 * 2 + 11
    held = R.RobotContextGenerator(families=R.HELD_OUT_FAMILIES, distractor_prob=0.0).contexts(ep, np.random.default_rng(0))
    train_words = {"radar", "Heads", "Expect"}
    assert not any(w in c for c in held for w in train_words)
    with pytest.raises(ValueError, match="families"):
        R.RobotContextGenerator(families=("nope",))


@pytest.fixture(scope="module")
def experiment(tmp_path_factory):  # type: ignore[no-untyped-def]
    pytest.importorskip("torch")
    from instructmpc.experiments.robot import RobotExperiment, RobotExperimentConfig

    cfg = RobotExperimentConfig.quick()
    return RobotExperiment(cfg, tmp_path_factory.mktemp("robot-loop"), progress=False, log=lambda m: None)


def test_closed_loop_without_learning_equals_a_rollout_with_the_same_predictions(experiment) -> None:  # type: ignore[no-untyped-def]
    """The step-by-step loop (act, step the plant) against the Rust rollout with ŵ = p @ W."""
    ep, ctx = experiment.episode(0)
    res = experiment.closed_loop(ep, ctx, learn=False)
    W = experiment.library.trajectories
    k = experiment.config.horizon
    w_hat = np.einsum("ts,skn->tkn", res.probs, W)
    for t in range(len(ctx)):  # entries beyond the episode are ignored by the controller
        w_hat[t, max(0, len(ctx) - t) :] = 0.0
    env = experiment.env
    r = LqMpc(env.A, env.B, env.Q, env.R, horizon=k).rollout(env.x0(), ep.w, w_hat)
    np.testing.assert_allclose(res.states, r.states, atol=1e-9)
    assert abs(res.cost - r.total_cost) <= 1e-9 * max(1.0, r.total_cost)
    np.testing.assert_allclose(res.probs.sum(axis=1), 1.0, atol=1e-12)


def test_crash_and_resume_keep_every_pair_and_adapter(tmp_path) -> None:  # type: ignore[no-untyped-def]
    pytest.importorskip("torch")
    from instructmpc.experiments.robot import METHODS, CrashForTest, RobotExperiment, RobotExperimentConfig
    from instructmpc.finetune import PreferenceStore

    cfg = replace(RobotExperimentConfig.quick(), threshold=12, dpo_rounds=2, max_warmup_episodes=2)
    out = tmp_path / "run"
    exp = RobotExperiment(cfg, out, progress=False, log=lambda m: None)
    seen_sizes: list[int] = []

    def crash_after(size: int) -> None:
        seen_sizes.append(size)
        if size > cfg.threshold + 5:  # after the first DPO round and some more pairs
            raise CrashForTest("simulated kill")

    exp.on_pairs_appended = crash_after
    with pytest.raises(CrashForTest):
        exp.run()
    before = {p.key for p in PreferenceStore(out / "run" / "pairs.jsonl")}
    assert len(before) == seen_sizes[-1]  # every acknowledged pair is on disk
    assert (out / "run" / "adapters" / "round-0001" / "adapter_model.safetensors").is_file()
    with pytest.raises(ValueError, match="resume"):
        RobotExperiment(cfg, out, progress=False)
    resumed = RobotExperiment(cfg, out, resume=True, progress=False, log=lambda m: None)
    summary = resumed.run()
    after = {p.key for p in PreferenceStore(out / "run" / "pairs.jsonl")}
    assert before <= after
    lines = (out / "run" / "pairs.jsonl").read_text().splitlines()
    assert len(lines) == len(after)  # no duplicate line
    rounds = json.loads((out / "run" / "state.json").read_text())["rounds"]
    assert [r["round"] for r in rounds] == [1, 2]
    assert rounds[0]["dataset_size"] == cfg.threshold and rounds[1]["dataset_size"] == 2 * cfg.threshold
    for r in (1, 2):
        meta = json.loads((out / "run" / "adapters" / f"round-{r:04d}" / "instructmpc_adapter.json").read_text())
        assert meta["dataset_size"] == r * cfg.threshold
    with open(out / "summary.csv", newline="") as fh:
        rows = list(csv.DictReader(fh))
    assert [r["method"] for r in rows] == list(METHODS)
    assert list(rows[0]) == ["method", "episodes", "mean_cost", "std_cost"]
    assert all(int(r["episodes"]) == cfg.episodes for r in rows)
    assert (out / "trajectories.png").stat().st_size > 10_000
    assert {r["method"] for r in summary["summary"]} == set(METHODS)
    costs = {r["method"]: float(r["mean_cost"]) for r in rows}
    assert costs["oracle"] < costs["classic"]


def test_cli_registers_robot_command() -> None:
    from instructmpc.cli import build_parser

    args = build_parser().parse_args(["robot", "--quick", "--out", "x", "--resume"])
    assert args.quick and args.resume and args.out == "x" and callable(args.func)


def test_sigkill_mid_run_then_resume_loses_no_pair(tmp_path) -> None:  # type: ignore[no-untyped-def]
    """A real kill (SIGKILL of the CLI process) while pairs are being written, then --resume."""
    pytest.importorskip("torch")
    import os
    import signal
    import subprocess
    import sys
    import time

    out = tmp_path / "killed"
    pairs = out / "run" / "pairs.jsonl"
    cmd = [sys.executable, "-m", "instructmpc", "robot", "--quick", "--no-progress", "--out", str(out)]
    env = {**os.environ, "INSTRUCTMPC_TORCH_THREADS": "1"}
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.monotonic() + 240
    try:
        while time.monotonic() < deadline and proc.poll() is None:
            if pairs.exists() and pairs.read_text().count("\n") >= 8:
                break
            time.sleep(0.2)
        assert proc.poll() is None, "the run ended before it could be killed"
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
    from instructmpc.finetune import PreferenceStore

    before = {p.key for p in PreferenceStore(pairs)}
    assert len(before) >= 8
    done = subprocess.run(cmd + ["--resume"], env=env, capture_output=True, text=True, timeout=400)
    assert done.returncode == 0, done.stderr[-2000:]
    after_lines = pairs.read_text().splitlines()
    after = {p.key for p in PreferenceStore(pairs)}
    assert before <= after and len(after_lines) == len(after)
    assert (out / "run" / "adapters" / "round-0001" / "instructmpc_adapter.json").is_file()
    assert (out / "summary.csv").read_text().startswith("method,episodes,mean_cost,std_cost\n")


def test_live_mode_turns_typed_lines_into_contexts(experiment, capsys) -> None:  # type: ignore[no-untyped-def]
    """`--live`: each line read from the stream becomes the context from the next step on, the
    predictions follow it, and the episode's pairs go into the store."""
    import io

    from instructmpc.experiments.robot import run_live

    line = "Weather radar: a strong gust from the west arrives now."
    stream = io.StringIO(line + "\n")
    before, rounds_before = len(experiment.store), experiment._rounds_done
    res = run_live(experiment, step_seconds=0.01, stream=stream)
    out = capsys.readouterr().out
    assert f"new context: {line!r}" in out
    first = next(int(s.split("=")[1].split()[0]) for s in out.splitlines() if "new context" in s)
    # From the step the line arrived on, the L2D was given that line (a DPO round may have
    # run later in the episode, so compare only up to the first one).
    if rounds_before == experiment._rounds_done:
        expect = experiment.l2d.probabilities([line])[0]
        np.testing.assert_allclose(res.probs[first], expect, atol=1e-6)
    assert len(experiment.store) > before
    assert np.isfinite(res.cost)
