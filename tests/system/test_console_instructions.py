"""Console instructions apply for a number of steps, then the feed's context returns.

The API tests run the real console (Starlette's TestClient, the loop and the bundled model) and
read what the loop was given from the loop itself: ``loop.act`` is wrapped to record each
step's context, independent of what the console reports about it. The radar feed is checked
against the robot app's reports drawn again from the episode seed. The history's bookkeeping is
also tested on its own, without a model.
"""

from __future__ import annotations

import importlib.util
import os
import threading
import time
from collections.abc import Callable, Iterator
from typing import Any

import pytest

from instructmpc.console.history import InstructionHistory


def _need(module: str) -> None:
    if importlib.util.find_spec(module) is None:
        if os.environ.get("CI", "").strip().lower() not in ("", "0", "false", "no"):
            pytest.fail(f"CI must run this test, but {module} is not installed", pytrace=False)
        pytest.skip(f"{module} is not installed")


# -- the history alone -------------------------------------------------------------------------
def _run_steps(h: InstructionHistory, n: int, start: int = 0) -> list[tuple[int | None, int | None]]:
    """``n`` steps: (id of the instruction each used or None, its steps left after the step)."""
    out = []
    for t in range(start, start + n):
        entry, new = h.for_next_step()
        h.step_done(entry, new, t, 0)
        out.append((None, None) if entry is None else (entry["id"], entry["steps_left"]))
    return out


def test_an_instruction_is_in_force_for_its_steps_then_expires() -> None:
    h = InstructionHistory(10)
    a = h.add("a gust from the west hits now", 0, 4, 3)
    assert a["status"] == "pending" and a["steps"] == 3 and a["steps_left"] is None
    assert _run_steps(h, 5, start=4) == [(1, 2), (1, 1), (1, 0), (None, None), (None, None)]
    assert a["status"] == "expired" and a["applied_step"] == 4 and a["ended_step"] == 6
    assert h.active is None and h.pending is None


def test_a_newer_instruction_replaces_the_one_in_force_and_one_step_ends_at_once() -> None:
    h = InstructionHistory(10)
    a = h.add("calm for a while", 0, 0, 100)
    _run_steps(h, 2)
    b = h.add("gust now", 0, 2, 1)
    entry, new = h.for_next_step()
    assert entry is b and new
    assert h.step_done(entry, new, 2, 0) == [a, b]  # a replaced; b (one step) already over
    assert (a["status"], a["steps_left"], a["ended_step"]) == ("replaced", 98, 2)
    assert (b["status"], b["steps_left"], b["applied_step"]) == ("expired", 0, 2)
    assert h.for_next_step() == (None, False)


def test_restore_brings_back_the_instruction_in_force_with_its_steps_left() -> None:
    h = InstructionHistory(10)
    h.add("gust now", 0, 0, 5)
    _run_steps(h, 2)
    saved = [dict(e) for e in h.saved()]
    h2 = InstructionHistory(10)
    active = h2.restore(saved, default_steps=10)
    assert active is not None and active["steps_left"] == 3
    assert [i for i, _ in _run_steps(h2, 4)] == [1, 1, 1, None]
    # a console.json written before instructions expired: applied entries have no count (they
    # do not come back), a pending one gets the default
    old = [
        {"id": 1, "text": "x", "status": "applied", "applied_step": 3, "received_step": 2, "episode": 0},
        {"id": 2, "text": "y", "status": "pending", "applied_step": None, "received_step": 5, "episode": 0},
    ]
    h3 = InstructionHistory(10)
    assert h3.restore(old, default_steps=7) is None
    assert h3.pending is not None and h3.pending["steps"] == 7
    assert _run_steps(h3, 1) == [(2, 6)]


# -- the running console -----------------------------------------------------------------------
T = 40
SEED = 7
TEXT = "Operator: a strong gust from the west hits the robot now."


class Recorded:
    """What the loop was given (``act``'s context) and the step events, in step order."""

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.contexts: list[str] = []
        self.steps: list[dict[str, Any]] = []
        self.events: list[dict[str, Any]] = []
        self.offset = 0  # step events recorded before act was wrapped

    def since(self, n: int) -> list[tuple[str, dict[str, Any]]]:
        """(context given to act, the step's event) of the steps from the ``n``-th act on."""
        with self.lock:
            return list(zip(self.contexts[n:], self.steps[n + self.offset :], strict=False))


@pytest.fixture(scope="module")
def console() -> Iterator[tuple[Any, Recorded]]:
    _need("starlette")
    _need("httpx")
    _need("torch")
    _need("transformers")
    import tempfile

    from starlette.testclient import TestClient

    from instructmpc.console import ConsoleConfig, create_app

    with tempfile.TemporaryDirectory() as run_dir:
        cfg = ConsoleConfig(
            run_dir=run_dir, steps_per_second=40.0, seed=SEED, T=T, threshold=10_000, history_episodes=50
        )
        app = create_app(cfg)
        driver = app.state.driver
        rec = Recorded()
        publish = driver.publish

        def recording_publish(event: dict[str, Any]) -> None:
            with rec.lock:
                if event["type"] == "step":
                    rec.steps.append(event)
                else:
                    rec.events.append(event)
            publish(event)

        driver.publish = recording_publish
        with TestClient(app, base_url="http://127.0.0.1") as client:
            # past the first, slow steps (cold scoring), then paused: no step in flight
            _wait(lambda: client.get("/api/state").json(), lambda s: s["steps_total"] >= 3, 240)
            _paused(client)
            loop = driver.loop
            act = loop.act

            def recording_act(x: Any, context: str) -> Any:
                with rec.lock:
                    rec.contexts.append(context)
                return act(x, context)

            loop.act = recording_act  # instance attribute: the driver calls this one
            rec.offset = len(rec.steps)
            client.post("/api/pause", json={"paused": False})
            yield client, rec


def _wait(get: Callable[[], dict[str, Any]], pred: Callable[[dict[str, Any]], bool], timeout: float) -> dict[str, Any]:
    deadline = time.monotonic() + timeout
    while True:
        s = get()
        if pred(s):
            return s
        assert s.get("status") != "error", s.get("error")
        assert time.monotonic() < deadline, f"timed out; status={s.get('status')} t={s.get('t')}"
        time.sleep(0.05)


def _paused(client: Any) -> dict[str, Any]:
    """Pauses and returns the state once no step is in flight."""
    assert client.post("/api/pause", json={"paused": True}).status_code == 200
    s = client.get("/api/state").json()
    while True:
        time.sleep(0.3)
        s2 = client.get("/api/state").json()
        if s2["steps_total"] == s["steps_total"]:
            return s2
        s = s2


def _instruct_and_run(client: Any, rec: Recorded, body: dict[str, Any], steps: int) -> list[tuple[str, dict[str, Any]]]:
    """Posts ``body`` while paused, resumes, and returns the recorded steps from the next one
    on, at least ``steps`` of them."""
    _paused(client)
    deadline = time.monotonic() + 5
    while True:  # the last step's event is published just after its count: wait for both
        with rec.lock:
            n = len(rec.contexts)
            if len(rec.steps) == n + rec.offset:
                break
        assert time.monotonic() < deadline, "step events and act calls do not match"
        time.sleep(0.05)
    r = client.post("/api/instruction", json=body)
    assert r.status_code == 202, r.text
    client.post("/api/pause", json={"paused": False})
    deadline = time.monotonic() + 30
    while len(rec.since(n)) < steps:
        assert time.monotonic() < deadline, "the loop did not step"
        time.sleep(0.05)
    _paused(client)
    return rec.since(n)


@pytest.mark.model
def test_instruction_applies_for_exactly_its_steps_then_the_initial_context_returns(
    console: tuple[Any, Recorded],
) -> None:
    from instructmpc.console.robot_app import INITIAL_CONTEXT

    client, rec = console
    client.post("/api/radar", json={"enabled": False})
    run = _instruct_and_run(client, rec, {"text": TEXT, "steps": 3}, 6)
    used = [c for c, _ in run]
    assert used[:3] == [TEXT] * 3 and used[3:] == [INITIAL_CONTEXT] * (len(used) - 3)
    # the console reports the same, and counts down
    reported = [(e["context"], e["context_source"], e["context_steps_left"]) for _, e in run]
    operator = [(TEXT, "operator", left) for left in (2, 1, 0)]
    assert reported[:4] == [*operator, (INITIAL_CONTEXT, "initial", None)]
    s = client.get("/api/state").json()
    entry = s["history"][-1]
    assert entry["text"] == TEXT and entry["status"] == "expired" and entry["steps"] == 3
    assert s["instruction"] is None and s["context"] == INITIAL_CONTEXT and s["context_steps_left"] is None
    with rec.lock:
        ended = [e for e in rec.events if e["type"] == "ended" and e["entry"]["id"] == entry["id"]]
    assert [e["entry"]["status"] for e in ended] == ["expired"]
    client.post("/api/pause", json={"paused": False})


@pytest.mark.model
def test_after_an_instruction_the_radar_relay_returns(console: tuple[Any, Recorded]) -> None:
    from instructmpc.console.robot_app import RobotApp

    client, rec = console
    assert client.post("/api/radar", json={"enabled": True}).json() == {"enabled": True}
    try:
        run = _instruct_and_run(client, rec, {"text": TEXT, "steps": 2}, 5)
    finally:
        client.post("/api/radar", json={"enabled": False})
    app = RobotApp(T=T, horizon=10)
    for i, (context, event) in enumerate(run):
        t = event["t"] - 1  # the step that used `context` (`t` counts the steps taken, 1..T)
        if i < 2:
            assert context == TEXT and event["context_source"] == "operator" and event["radar_enabled"]
        else:
            radar = app.draw_episode(event["episode"], [SEED, event["episode"]]).reports[t]
            assert context == radar and event["context_source"] == "radar", (i, context, radar)
    client.post("/api/pause", json={"paused": False})


@pytest.mark.model
def test_the_default_is_the_horizon_and_steps_are_validated(console: tuple[Any, Recorded]) -> None:
    client, _ = console
    s = client.get("/api/state").json()
    assert s["limits"]["instruction_steps"] == 10 and s["limits"]["max_instruction_steps"] == 14_400
    r = client.post("/api/instruction", json={"text": "Expect still air."})
    assert r.status_code == 202 and r.json()["entry"]["steps"] == 10 and r.json()["applies_for_steps"] == 10
    assert client.post("/api/instruction", json={"text": "x", "steps": None}).json()["entry"]["steps"] == 10
    for bad in (0, -1, 14_401, 2.5, "3", True, [3]):
        r = client.post("/api/instruction", json={"text": "Expect still air.", "steps": bad})
        assert r.status_code == 422 and r.json()["argument"] == "steps", (bad, r.text)
    assert client.post("/api/instruction", json={"text": "x", "steps": 14_400}).status_code == 202


def test_config_bounds_the_steps() -> None:
    from instructmpc.console import ConsoleConfig
    from instructmpc.errors import InvalidArgumentError

    with pytest.raises(InvalidArgumentError, match="max_instruction_steps"):
        ConsoleConfig(run_dir="unused", horizon=10, max_instruction_steps=9)
    with pytest.raises(InvalidArgumentError, match="max_instruction_steps"):
        ConsoleConfig(run_dir="unused", max_instruction_steps=0)
