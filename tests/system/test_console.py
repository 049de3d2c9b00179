"""The operator console's API (Starlette's TestClient, the real loop and the bundled model).

References are independent of the console: the classic shadow robot against the Rust
``LqMpc.rollout`` with ŵ = 0, the InstructMPC robot (constant context) against a rollout with
ŵ = p @ W from the L2D, the scenario names against the robot library, probabilities against the
L2D itself (loop paused, so no step runs meanwhile).
"""

# ruff: noqa: E402
from __future__ import annotations

import argparse
import contextlib
import json
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from tests.helpers.deps import require

# the console's web stack, checked before its imports (hence ruff: noqa: E402 above)
require("starlette")
require("httpx")  # TestClient's transport

from starlette.testclient import TestClient

from instructmpc import LqMpc
from instructmpc.console import MAX_INSTRUCTION_CHARS, ConsoleConfig, create_app, default_run_dir
from instructmpc.console import server as console_server
from instructmpc.console.app import MAX_BODY_BYTES, STATIC_DIR
from instructmpc.console.robot_app import INITIAL_CONTEXT
from instructmpc.experiments.robot import application as R
from instructmpc.finetune.dpo import DpoSettings
from instructmpc.l2d.errors import InvalidArgumentError

BASE = "http://127.0.0.1"
T = 40
SEED = 3


def wait_for(
    get: Callable[[], dict[str, Any]], pred: Callable[[dict[str, Any]], bool], timeout: float = 60.0
) -> dict[str, Any]:
    """Polls ``get()`` until ``pred`` holds; fails after ``timeout`` seconds."""
    deadline = time.monotonic() + timeout
    while True:
        s = get()
        if pred(s):
            return s
        if s.get("status") == "error":
            pytest.fail(f"console error: {s.get('error')}")
        if time.monotonic() > deadline:
            pytest.fail(f"timed out; last state status={s.get('status')} t={s.get('t')} episode={s.get('episode')}")
        time.sleep(0.05)


def reference_cost(w: np.ndarray, w_hat: np.ndarray) -> float:
    """The Rust closed-loop rollout's total cost (stage costs + terminal x_T' P x_T)."""
    env = R.RobotTracking(T=T)
    return float(LqMpc(env.A, env.B, env.Q, env.R, horizon=10).rollout(env.x0(), w, w_hat).total_cost)


class Console:
    """A running console: the client, the app, and what the fixture measured before any test."""

    def __init__(self, client: TestClient, app: Any) -> None:
        self.client, self.app = client, app
        self.driver = app.state.driver
        self.p_initial: np.ndarray = np.zeros(0)

    def state(self) -> dict[str, Any]:
        r = self.client.get("/api/state")
        assert r.status_code == 200
        return r.json()

    def post(self, path: str, body: Any) -> Any:
        return self.client.post(path, json=body)

    def pause(self) -> dict[str, Any]:
        """Pauses and returns the state once the step in flight (if any) has finished."""
        assert self.post("/api/pause", {"paused": True}).status_code == 200
        s = self.state()
        while True:
            time.sleep(0.3)
            s2 = self.state()
            if s2["steps_total"] == s["steps_total"]:
                return s2
            s = s2

    def resume(self) -> None:
        assert self.post("/api/pause", {"paused": False}).status_code == 200


@pytest.fixture(scope="module")
def console(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Console]:
    run_dir = tmp_path_factory.mktemp("console-run")
    cfg = ConsoleConfig(
        run_dir=str(run_dir), steps_per_second=50.0, seed=SEED, T=T, threshold=6, max_subscribers=4,
        dpo=DpoSettings(max_steps=2, batch_size=4), max_rounds=1, history_episodes=100,
    )  # fmt: skip
    app = create_app(cfg)
    with TestClient(app, base_url=BASE) as client:
        c = Console(client, app)
        wait_for(c.state, lambda s: s["status"] == "running", timeout=180)
        # episode 0 runs under the initial context only (nobody has posted yet)
        wait_for(c.state, lambda s: len(s["episodes"]) >= 1, timeout=60)
        c.pause()
        c.p_initial = c.driver.loop.l2d.probabilities([INITIAL_CONTEXT])[0]
        c.resume()
        yield c


def test_config_rejects_bad_values_naming_the_argument() -> None:
    cases: list[tuple[dict[str, Any], str]] = [
        ({"port": 70000}, "port"),
        ({"app": "energy"}, "app"),
        ({"steps_per_second": 0.0}, "steps_per_second"),
        ({"T": 5, "horizon": 10}, "horizon"),
        ({"T": 30}, "T"),
        ({"training": "later"}, "training"),
        ({"threshold": 0}, "threshold"),
    ]
    for kw, arg in cases:
        with pytest.raises(InvalidArgumentError) as err:
            ConsoleConfig(**kw)
        assert err.value.argument == arg
    assert ConsoleConfig().host == "127.0.0.1"  # loopback unless told otherwise


def test_default_run_dir_is_in_the_user_data_directory(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    home, data, xdg = tmp_path / "home", tmp_path / "data", tmp_path / "xdg"
    monkeypatch.setenv("HOME", str(home))
    monkeypatch.delenv("INSTRUCTMPC_DATA", raising=False)
    monkeypatch.delenv("XDG_DATA_HOME", raising=False)
    fallback = home / ".local" / "share" / "instructmpc" / "console-run"
    assert default_run_dir() == fallback
    # read when the config is built: never a path inside a checkout (results/robot/ is committed)
    assert ConsoleConfig().run_dir == str(fallback) and Path(ConsoleConfig().run_dir).is_absolute()
    monkeypatch.setenv("XDG_DATA_HOME", "relative/dir")  # the XDG spec: relative paths are ignored
    assert default_run_dir() == fallback
    monkeypatch.setenv("XDG_DATA_HOME", str(xdg))
    assert default_run_dir() == xdg / "instructmpc" / "console-run"
    monkeypatch.setenv("INSTRUCTMPC_DATA", "")  # empty counts as unset
    assert default_run_dir() == xdg / "instructmpc" / "console-run"
    monkeypatch.setenv("INSTRUCTMPC_DATA", str(data))
    assert default_run_dir() == data / "console-run" == Path(ConsoleConfig().run_dir)
    assert default_run_dir({"INSTRUCTMPC_DATA": "/srv/im"}) == Path("/srv/im/console-run")
    assert default_run_dir({"XDG_DATA_HOME": "/x"}) == Path("/x/instructmpc/console-run")
    # the CLI: its help names the rule, and without --run-dir the config's default is used
    parser = argparse.ArgumentParser(prog="instructmpc")
    console_server.register(parser.add_subparsers())
    seen: list[ConsoleConfig] = []
    monkeypatch.setattr(console_server, "serve", lambda cfg, log_level: seen.append(cfg) or 0)
    args = parser.parse_args(["console"])
    assert args.func(args) == 0 and seen[-1].run_dir == str(data / "console-run")
    args = parser.parse_args(["console", "--run-dir", str(tmp_path / "mine")])
    assert args.func(args) == 0 and seen[-1].run_dir == str(tmp_path / "mine")
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction)).choices["console"]
    assert "$INSTRUCTMPC_DATA/console-run" in sub.format_help() and "$XDG_DATA_HOME" in sub.format_help()


@pytest.mark.model
def test_state_has_the_documented_fields_and_advances(console: Console) -> None:
    s = console.state()
    documented = "t scenarios probabilities context cost classic_cost pairs rounds training position"
    documented += " classic_position trail classic_trail path history forecast_push rate"
    for key in documented.split():
        assert key in s, key
    assert tuple(s["scenarios"]) == R.SCENARIO_NAMES
    assert len(s["probabilities"]) == len(R.SCENARIO_NAMES)
    assert abs(sum(s["probabilities"]) - 1.0) < 1e-4
    assert len(s["path"]) == T + 1 and len(s["trail"]) == s["t"] + 1
    later = wait_for(console.state, lambda x: x["steps_total"] > s["steps_total"] + 3, timeout=20)
    assert later["steps_total"] > s["steps_total"]


@pytest.mark.model
def test_finished_episode_costs_match_independent_rollouts(console: Console) -> None:
    ep0 = console.state()["episodes"][0]
    assert ep0["episode"] == 0 and ep0["seed"] == [SEED, 0]
    env = R.RobotTracking(T=T)
    ep = env.episode(np.random.default_rng(ep0["seed"]))
    k = 10
    # classic shadow: ŵ = 0
    assert ep0["classic_cost"] == pytest.approx(reference_cost(ep.w, np.zeros((T, k, 4))), rel=1e-6, abs=1e-3)
    # InstructMPC under one held context: ŵ_t = p @ W, truncated to the steps left in the episode
    lib = R.build_scenario_library(env, k=k, episodes=100, seed=12345)
    mean = np.einsum("s,skn->kn", console.p_initial, lib.trajectories)
    w_hat = np.zeros((T, k, 4))
    for t in range(T):
        h = min(k, T - t)
        w_hat[t, :h] = mean[:h]
    assert ep0["cost"] == pytest.approx(reference_cost(ep.w, w_hat), rel=1e-6, abs=1e-3)


@pytest.mark.model
def test_shadow_trail_is_the_classic_rollout_of_the_current_episode(console: Console) -> None:
    s = console.pause()
    try:
        env = R.RobotTracking(T=T)
        ep = env.episode(np.random.default_rng([SEED, s["episode"]]))
        r = LqMpc(env.A, env.B, env.Q, env.R, horizon=10).rollout(env.x0(), ep.w, np.zeros((T, 10, 4)))
        expected = np.asarray(r.states)[: s["t"] + 1, :2] + env.path()[: s["t"] + 1]
        np.testing.assert_allclose(np.array(s["classic_trail"]), expected, atol=2e-5)
    finally:
        console.resume()


@pytest.mark.model
def test_instruction_becomes_the_context_from_the_next_step(console: Console) -> None:
    text = "Weather radar: a strong gust from the west arrives now."
    before = console.pause()
    try:
        r = console.post("/api/instruction", {"text": text})
        assert r.status_code == 202
        entry = r.json()["entry"]
        assert entry["text"] == text and entry["status"] == "pending" and entry["received_step"] == before["t"]
        time.sleep(0.2)
        held = console.state()
        assert held["t"] == before["t"] and held["pending"]["id"] == entry["id"]  # paused: nothing applied yet
    finally:
        console.resume()
    s = wait_for(console.state, lambda x: x["context"] == text, timeout=20)
    assert s["context_source"] == "operator"
    applied = next(h for h in s["history"] if h["id"] == entry["id"])
    assert applied["status"] == "applied" and applied["applied_step"] in (entry["received_step"], 0)
    s = console.pause()
    try:
        assert s["context"] == text
        ref = console.driver.loop.l2d.probabilities([text])[0]
        np.testing.assert_allclose(s["probabilities"], ref, atol=2e-6)
        assert np.abs(ref - console.p_initial).max() > 1e-4  # the bars moved
    finally:
        console.resume()


@pytest.mark.model
def test_a_newer_instruction_supersedes_a_pending_one(console: Console) -> None:
    console.pause()
    try:
        a = console.post("/api/instruction", {"text": "Expect still air."}).json()["entry"]
        b = console.post(
            "/api/instruction", {"text": "Heads up, strong wind from the north hitting the robot right now."}
        ).json()["entry"]
    finally:
        console.resume()
    s = wait_for(console.state, lambda x: x["context"] == b["text"], timeout=20)
    status = {h["id"]: h["status"] for h in s["history"]}
    assert status[a["id"]] == "superseded" and status[b["id"]] == "applied"


@pytest.mark.model
def test_instruction_limits_and_bad_payloads(console: Console) -> None:
    limit = MAX_INSTRUCTION_CHARS
    assert limit == 500 and console.state()["limits"]["max_instruction_chars"] == limit
    r = console.post("/api/instruction", {"text": "w" * (limit + 1)})
    assert r.status_code == 413
    assert r.json()["limit"] == limit and r.json()["length"] == limit + 1 and "500" in r.json()["error"]
    assert console.post("/api/instruction", {"text": "n" * limit}).status_code == 202
    c = console.client
    assert (
        c.post("/api/instruction", content=b'{"text": "hi"}', headers={"content-type": "text/plain"}).status_code == 415
    )
    assert (
        c.post("/api/instruction", content=b"{not json", headers={"content-type": "application/json"}).status_code
        == 400
    )
    for body, arg in (({}, "text"), ({"text": 5}, "text"), ({"text": "   \n\t "}, "text")):
        r = console.post("/api/instruction", body)
        assert r.status_code == 422 and r.json()["argument"] == arg, body
    assert console.post("/api/instruction", ["text"]).status_code == 422
    big = json.dumps({"text": "x" * (MAX_BODY_BYTES + 10)}).encode()
    assert c.post("/api/instruction", content=big, headers={"content-type": "application/json"}).status_code == 413


@pytest.mark.model
def test_rate_control(console: Console) -> None:
    lo, hi = console.state()["limits"]["min_rate"], console.state()["limits"]["max_rate"]
    for bad in (0, lo / 2, hi * 2, "fast", True, None):
        r = console.post("/api/rate", {"steps_per_second": bad})
        assert r.status_code == 422 and r.json()["argument"] == "steps_per_second", bad
    try:
        assert console.post("/api/rate", {"steps_per_second": 2.0}).json() == {"steps_per_second": 2.0}
        time.sleep(0.6)  # a step already scheduled at the old rate may still run
        n0 = console.state()["steps_total"]
        time.sleep(2.0)
        n1 = console.state()["steps_total"]
        assert n1 - n0 <= 6  # 2 steps/s over 2 s, with slack for timer jitter
        assert console.state()["rate"] == 2.0
    finally:
        console.post("/api/rate", {"steps_per_second": 50.0})
    wait_for(console.state, lambda s: s["steps_total"] > n1 + 10, timeout=20)


@pytest.mark.model
def test_event_stream_sends_state_then_steps_and_disconnects_cleanly(console: Console) -> None:
    broadcaster = console.app.state.broadcaster
    for _ in range(3):  # clients that read a little and vanish
        with console.client.stream("GET", "/api/events") as r:
            assert r.status_code == 200 and r.headers["content-type"].startswith("text/event-stream")
            events: list[tuple[str, dict[str, Any]]] = []
            kind = None
            for line in r.iter_lines():
                if line.startswith("event: "):
                    kind = line[7:]
                elif line.startswith("data: ") and kind:
                    events.append((kind, json.loads(line[6:])))
                    if sum(k == "step" for k, _ in events) >= 2:
                        break
        assert events[0][0] == "state" and tuple(events[0][1]["state"]["scenarios"]) == R.SCENARIO_NAMES
        steps = [e for k, e in events if k == "step"]
        assert all(len(e["probabilities"]) == len(R.SCENARIO_NAMES) for e in steps)
    wait_for(lambda: {"n": len(broadcaster)}, lambda d: d["n"] == 0, timeout=10)
    n = console.state()["steps_total"]
    wait_for(console.state, lambda s: s["steps_total"] > n + 5, timeout=20)  # the loop kept running


@pytest.mark.model
def test_stream_limit_returns_503(console: Console) -> None:
    limit = console.app.state.broadcaster.max_subscribers
    with contextlib.ExitStack() as stack:
        for _ in range(limit):
            r = stack.enter_context(console.client.stream("GET", "/api/events"))
            assert r.status_code == 200
        extra = console.client.get("/api/events")
        assert extra.status_code == 503


@pytest.mark.model
def test_flood_is_limited_and_does_not_stop_the_loop(console: Console) -> None:
    flooder = TestClient(console.app, base_url=BASE, client=("127.0.0.9", 40000))  # its own bucket
    n0 = console.state()["steps_total"]
    replies = [flooder.post("/api/instruction", json={"text": f"spam {i}"}) for i in range(60)]
    codes = [r.status_code for r in replies]
    assert codes.count(202) >= 1 and codes.count(429) >= 20, codes
    limited = next(r for r in replies if r.status_code == 429)
    assert int(limited.headers["retry-after"]) >= 1 and limited.json()["retry_after_s"] > 0
    for _ in range(100):  # reads are not limited and never block the loop
        assert flooder.get("/api/state").status_code == 200
    wait_for(console.state, lambda s: s["steps_total"] > n0 + 10, timeout=20)
    assert console.post("/api/rate", {"steps_per_second": 50.0}).status_code == 200  # other clients unaffected


@pytest.mark.model
def test_page_and_assets_are_local_and_locked_down(console: Console) -> None:
    r = console.client.get("/")
    assert r.status_code == 200 and 'id="plant-canvas"' in r.text and 'id="bars"' in r.text
    csp = r.headers["content-security-policy"]
    assert "script-src 'self'" in csp and "default-src 'none'" in csp
    assert r.headers["x-content-type-options"] == "nosniff"
    for name in ("console.js", "console.css"):
        assert console.client.get(f"/static/{name}").status_code == 200
    for f in STATIC_DIR.iterdir():
        text = f.read_text()
        assert "://" not in text, f"{f.name} points outside the package"
    js = (STATIC_DIR / "console.js").read_text()
    for sink in ("innerHTML", "outerHTML", "insertAdjacentHTML", "document.write", "eval("):
        assert sink not in js, sink
    # a page on another host name (DNS rebinding) is refused
    assert console.client.get("/api/state", headers={"host": "evil.example"}).status_code == 400


@pytest.mark.model
def test_learning_state_and_control_during_a_background_round(tmp_path: Path) -> None:
    """A console of its own, so that its one DPO round runs during this test (the module's
    console has rounds of its own, which could all be over by now): the operator's initial
    context alone gives fewer pairs than the threshold, the radar relay's reports reach it."""
    threshold = 6
    cfg = ConsoleConfig(
        run_dir=str(tmp_path), steps_per_second=50.0, seed=SEED, T=T, threshold=threshold, max_subscribers=4,
        dpo=DpoSettings(max_steps=2, batch_size=4), max_rounds=1, history_episodes=100,
    )  # fmt: skip
    app = create_app(cfg)
    with TestClient(app, base_url=BASE) as client:
        console = Console(client, app)
        start = wait_for(console.state, lambda s: s["status"] == "running", timeout=180)
        assert start["rounds"] == 0 and not start["training"], start  # nothing to learn from yet
        assert console.post("/api/radar", {"enabled": "yes"}).status_code == 422
        assert console.post("/api/radar", {"enabled": True}).json() == {"enabled": True}
        try:
            s = wait_for(console.state, lambda x: x["context_source"] == "radar", timeout=20)
            seen_training = wait_for(console.state, lambda x: x["training"] or x["rounds"] >= 1, timeout=120)
            # the round ran here, and was seen training (a round takes seconds; states are read every 50 ms)
            assert seen_training["training"] and seen_training["rounds"] == 0, seen_training
            # control keeps stepping while the round trains (the previous adapter answers)
            stepped = wait_for(
                console.state,
                lambda x: x["steps_total"] > seen_training["steps_total"] + 3 or not x["training"],
                timeout=30,
            )
            assert stepped["training"], "the round ended before control took 4 steps"
            done = wait_for(console.state, lambda x: x["rounds"] >= 1 and not x["training"], timeout=180)
            assert done["pairs"] >= threshold
            time.sleep(1.0)
            assert console.state()["rounds"] == 1 and not console.state()["training"]  # max_rounds=1
            assert (Path(done["run_dir"]) / "adapters" / "round-0001").is_dir()
        finally:
            console.post("/api/radar", {"enabled": False})
        # an instruction turns the relay off and takes over
        console.post("/api/radar", {"enabled": True})
        # (a text the radar never sends: a radar step with the same text would pass the wait below)
        text = "Operator: calm air here for the next minute."
        console.post("/api/instruction", {"text": text})
        s = wait_for(console.state, lambda x: x["context"] == text, timeout=20)
        assert s["radar_enabled"] is False and s["context_source"] == "operator"


@pytest.mark.model
def test_stop_leaves_a_consistent_run_dir_and_reopening_resumes(tmp_path: Path) -> None:
    cfg = ConsoleConfig(
        run_dir=str(tmp_path), steps_per_second=50.0, seed=11, T=T, threshold=10_000, history_episodes=100
    )
    text = "Expect a strong westerly gust this step."
    waiting = "Weather radar: the air is calm."
    app = create_app(cfg)
    with TestClient(app, base_url=BASE) as c:
        get = lambda: c.get("/api/state").json()  # noqa: E731
        wait_for(get, lambda s: s["status"] == "running" and len(s["episodes"]) >= 1, timeout=180)
        assert c.post("/api/instruction", json={"text": text}).status_code == 202
        wait_for(get, lambda s: s["context"] == text and s["t"] >= 5, timeout=20)
        c.post("/api/pause", json={"paused": True})
        time.sleep(0.3)
        assert c.post("/api/instruction", json={"text": waiting}).status_code == 202  # pending at stop
    driver = app.state.driver
    assert not driver.running and driver.state()["status"] == "stopped"
    before = driver.state()
    saved = json.loads((tmp_path / "console.json").read_text())
    assert saved["seed"] == 11 and saved["next_episode"] == before["episode"] + 1
    assert [(h["text"], h["status"]) for h in saved["history"]] == [(text, "applied"), (waiting, "pending")]
    pairs_before = driver.loop.pairs
    # the instruction's step was revealed (in the episode, or by end_episode() on stop)
    assert text in {p.context for p in driver.loop.stored_pairs()[""]}
    # reopen the same run directory: history, context, episode counter and pairs come back
    app2 = create_app(cfg)
    with TestClient(app2, base_url=BASE) as c2:
        c2.post("/api/pause", json={"paused": True})
        s = wait_for(lambda: c2.get("/api/state").json(), lambda x: x["status"] in ("running", "paused"), timeout=180)
        assert s["episode"] == saved["next_episode"]
        assert [h["text"] for h in s["history"]] == [text, waiting] and s["context"] == text
        assert s["pairs"] == pairs_before
        assert s["pending"]["text"] == waiting  # the instruction that was waiting applies first
        c2.post("/api/pause", json={"paused": False})
        s = wait_for(lambda: c2.get("/api/state").json(), lambda x: x["context"] == waiting, timeout=20)
        assert s["history"][-1]["status"] == "applied" and s["history"][-1]["applied_step"] == 0
