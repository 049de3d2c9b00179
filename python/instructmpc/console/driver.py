"""The console's driver: a background thread that steps the robot plant in closed loop.

Each step ``t`` of an episode (``T`` steps, wind seed ``[seed, episode]``):

1. the context in force is the operator's latest instruction (or, with the radar relay on, the
   radar report of step ``t``); an instruction received during step ``t - 1`` applies from
   step ``t`` on;
2. ``u = loop.act(x, context)`` (``im.InstructMPC``: L2D -> forecast -> MPC), and a shadow
   classic MPC ``u_c = mpc.act(x_c, 0)`` (ŵ = 0) on its own state ``x_c``;
3. both states advance under the same disturbance ``w_t``:
   ``x <- A x + B u + w_t``, ``x_c <- A x_c + B u_c + w_t``; then ``loop.observe(w_t)``.

Running costs are ``sum x'Qx + u'Ru`` over the steps taken; when the episode ends the terminal
cost ``x_T' P x_T`` is added (so a finished episode's cost is the experiment's episode cost),
``loop.end_episode()`` is called and a new episode starts with the next seed.

All loop calls happen on the driver thread; the web app only reads snapshots (under a lock)
and leaves requests (instruction, rate, pause, radar relay) for the thread to pick up.
"""

from __future__ import annotations

import json
import os
import threading
import time
import traceback
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

import numpy as np
from numpy.typing import NDArray

from .._durable import atomic_write_text
from ..envs import robot as R
from ..errors import InstructionTooLongError, InvalidArgumentError
from ..l2d.core import sanitize_context
from .config import ConsoleConfig

__all__ = ["INITIAL_CONTEXT", "ClosedLoop", "ConsoleDriver", "InstructionTooLongError"]

#: Context in force before the operator sends anything.
INITIAL_CONTEXT = "No wind reports."
_CONSOLE_FILE = "console.json"


class ClosedLoop(Protocol):
    """What the driver needs of ``im.InstructMPC``."""

    last_forecast: Any

    @property
    def pairs(self) -> int: ...
    @property
    def rounds_done(self) -> int: ...
    @property
    def training_in_progress(self) -> bool: ...
    def act(self, x: NDArray[np.float64], context: str) -> NDArray[np.float64]: ...
    def observe(self, w: NDArray[np.float64]) -> object: ...
    def end_episode(self) -> object: ...
    def close(self) -> None: ...


@dataclass
class _Episode:
    index: int
    seed: list[int]
    w: NDArray[np.float64]  # (T, 4)
    wind: NDArray[np.float64]  # (T, 2)
    gusts: frozenset[int]
    radar: list[str]  # (T,) generated reports, one per step


def _xy(v: NDArray[np.float64]) -> list[float]:
    return [round(float(v[0]), 5), round(float(v[1]), 5)]


class ConsoleDriver:
    """Runs the robot closed loop live for the console (see the module docstring).

    Args:
        config: the console settings.
        publish: called on the driver thread with each event dict (``{"type": "step"|...}``);
            must not block (the web app hands events to per-client queues).

    The model loads in the thread (``status`` is ``"loading"`` meanwhile), so the page is
    served at once. :meth:`stop` is idempotent: it ends the thread, finishes the partial
    episode (``end_episode``), saves ``console.json`` and calls ``loop.close()``.
    """

    def __init__(self, config: ConsoleConfig, publish: Callable[[dict[str, Any]], None] | None = None) -> None:
        self.config = config
        self.publish = publish or (lambda event: None)
        self.run_dir = Path(config.run_dir)
        self.env = R.RobotTracking(T=config.T)
        self._k = config.horizon
        self._path = self.env.path()  # (T+1, 2) target positions
        self._lock = threading.Lock()
        self._wake = threading.Event()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._closed = False
        self._close_lock = threading.Lock()
        # requests from the web app (read by the driver thread)
        self._rate = float(config.steps_per_second)
        self._paused = False
        self._radar = False
        self._pending: dict[str, Any] | None = None
        # loop objects (built on the thread)
        self.loop: ClosedLoop | None = None
        self.names: tuple[str, ...] = ()
        self._shadow: Any = None
        self._P: NDArray[np.float64] = np.zeros((4, 4))
        # live state (driver thread writes under the lock)
        self._status = "loading"
        self._error: str | None = None
        self._context = INITIAL_CONTEXT
        self._context_source = "initial"
        self._history: deque[dict[str, Any]] = deque(maxlen=config.history_size)
        self._episodes: deque[dict[str, Any]] = deque(maxlen=20)
        self._next_id = 1
        self._seed = config.seed
        self._next_episode = 0
        self._episode: _Episode | None = None
        self._t = 0
        self._steps_total = 0
        self._x = self.env.x0()
        self._xc = self.env.x0()
        self._cost = 0.0
        self._classic_cost = 0.0
        self._trail: list[list[float]] = []
        self._classic_trail: list[list[float]] = []
        self._probabilities: list[float] = []
        self._forecast_push = [0.0, 0.0]
        self._wind_push = [0.0, 0.0]
        self._learning = {"pairs": 0, "rounds": 0, "training": False}
        self._measured_rate = 0.0
        self._step_ms = 0.0

    # -- lifecycle ------------------------------------------------------------------------
    def start(self) -> None:
        """Starts the driver thread (once)."""
        if self._thread is not None:
            return
        self._thread = threading.Thread(target=self._main, name="instructmpc-console-driver", daemon=True)
        self._thread.start()

    def stop(self, timeout: float | None = None) -> None:
        """Stops stepping, then closes the loop so its run directory is left consistent.

        Args:
            timeout: seconds to wait for the step in flight (or the model still loading, or an
                inline DPO round); ``None`` waits as long as it takes. If the thread is still
                busy then, it closes the loop itself when it gets there.
        """
        self._stop.set()
        self._wake.set()
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(timeout)
            if self._thread.is_alive():
                return
        self._shutdown()

    def _shutdown(self) -> None:
        """Ends the partial episode, saves ``console.json``, closes the loop (once)."""
        with self._close_lock:
            if self._closed:
                return
            self._closed = True
        loop = self.loop
        try:
            # after a failure inside a step the loop may be mid-step: leave its episode open
            if loop is not None and self._t > 0 and self._status != "error":
                loop.end_episode()  # the partial episode's open windows become pairs
        finally:
            try:
                if loop is not None:
                    self._save()
            finally:
                if loop is not None:
                    loop.close()
                    # close() loads a finished background round and may start the next one that
                    # is already due; wait for those too, so no training thread outlives the
                    # console (they are bounded: the store no longer grows)
                    while loop.training_in_progress:
                        loop.close()
                with self._lock:
                    if self._status != "error":
                        self._status = "stopped"
                self.publish({"type": "status", "status": "stopped"})

    @property
    def running(self) -> bool:
        """Whether the driver thread is alive."""
        return self._thread is not None and self._thread.is_alive()

    def _main(self) -> None:
        try:
            self._setup()
            self._run()
        except BaseException as exc:  # the page must show why control stopped
            with self._lock:
                self._status = "error"
                self._error = f"{type(exc).__name__}: {exc}"
            traceback.print_exc()
            self.publish({"type": "status", "status": "error", "error": self._error})
        finally:
            if self._stop.is_set():  # stop() gave up waiting for this thread: close here
                self._shutdown()

    def _setup(self) -> None:
        import instructmpc as im

        from .._core import LqMpc

        cfg = self.config
        self._restore()
        library = R.build_scenario_library(self.env, k=self._k, episodes=cfg.history_episodes, seed=12345)
        l2d = im.LanguageToDistribution(library, R.ROBOT_TASK, model=cfg.model)
        mpc = LqMpc(self.env.A, self.env.B, self.env.Q, self.env.R, horizon=self._k)
        # a separate controller object for the shadow: the loop's own one stays the loop's
        self._shadow = LqMpc(self.env.A, self.env.B, self.env.Q, self.env.R, horizon=self._k)
        self._P = np.asarray(self._shadow.P)
        self.run_dir.mkdir(parents=True, exist_ok=True)
        self.loop = im.InstructMPC(
            mpc,
            l2d,
            self.run_dir,
            threshold=cfg.threshold,
            rounds=cfg.max_rounds,
            dpo=cfg.dpo,
            training=cfg.training,
            episode_length=cfg.T,
        )
        self.names = tuple(library.names)
        with self._lock:
            self._probabilities = [1.0 / len(self.names)] * len(self.names)
            self._learning = self._learning_state()
        self._new_episode()
        with self._lock:
            self._status = "paused" if self._paused else "running"
        self.publish({"type": "status", "status": self._status})

    def _restore(self) -> None:
        """Reads ``console.json`` of a previous session in the run directory (if any)."""
        path = self.run_dir / _CONSOLE_FILE
        if not path.exists():
            if self._seed is None:
                self._seed = int.from_bytes(os.urandom(4), "little")
            self._next_episode = 0
            return
        saved = json.loads(path.read_text())
        if self._seed is None:
            self._seed = int(saved["seed"])
        self._next_episode = int(saved["next_episode"])
        self._episodes.extend(saved.get("episodes", []))
        self._history.extend(saved.get("history", []))
        self._next_id = 1 + max((int(h["id"]) for h in self._history), default=0)
        # an instruction still waiting for its step when the console stopped applies first now
        waiting = [h for h in self._history if h.get("status") == "pending"]
        for h in waiting[:-1]:
            h["status"] = "superseded"
        if waiting:
            self._pending = waiting[-1]
        if self._history:
            last = [h for h in self._history if h.get("applied_step") is not None]
            if last:
                self._context, self._context_source = last[-1]["text"], "operator"

    def _save(self) -> None:
        with self._lock:
            data = {
                "seed": self._seed,
                "next_episode": self._next_episode,
                "episodes": list(self._episodes),
                "history": list(self._history),
            }
        atomic_write_text(self.run_dir / _CONSOLE_FILE, json.dumps(data, indent=1))

    # -- requests from the web app (any thread) ---------------------------------------------
    def submit_instruction(self, text: Any) -> dict[str, Any]:
        """Queues an operator instruction; it becomes the context from the next step on.

        Args:
            text: the instruction (at most ``config.max_instruction_chars`` characters).

        Returns:
            the history entry (``id``, ``text`` as the model will see it, ``received_step``,
            ``episode``).

        Raises:
            InvalidArgumentError: ``text`` is not a string or is blank.
            InstructionTooLongError: ``text`` is over the limit.
        """
        if not isinstance(text, str):
            raise InvalidArgumentError("text", f"must be a string, got {type(text).__name__}")
        limit = self.config.max_instruction_chars
        if len(text) > limit:
            raise InstructionTooLongError(len(text), limit)
        clean = sanitize_context(text, limit)
        if not clean:
            raise InvalidArgumentError("text", "is empty (after removing control characters and extra spaces)")
        with self._lock:
            if self._pending is not None:
                self._pending["status"] = "superseded"
            entry = {
                "id": self._next_id,
                "text": clean,
                "episode": self._episode.index if self._episode is not None else None,
                "received_step": self._t,
                "applied_step": None,
                "status": "pending",
                "time": round(time.time(), 3),
            }
            self._next_id += 1
            self._pending = entry
            self._radar = False  # the operator speaks: the radar relay yields to them
            self._history.append(entry)
            event = {"type": "instruction", "entry": dict(entry)}
        self.publish(event)
        return dict(entry)

    def set_rate(self, steps_per_second: Any) -> float:
        """Sets the control rate (steps/s, within ``[config.min_rate, config.max_rate]``)."""
        lo, hi = self.config.min_rate, self.config.max_rate
        if (
            isinstance(steps_per_second, bool)
            or not isinstance(steps_per_second, (int, float))
            or not (lo <= steps_per_second <= hi)
        ):
            raise InvalidArgumentError(
                "steps_per_second", f"must be a number in [{lo}, {hi}] steps/s, got {steps_per_second!r}"
            )
        with self._lock:
            self._rate = float(steps_per_second)
        self._wake.set()
        self._publish_controls()
        return self._rate

    def set_paused(self, paused: Any) -> bool:
        """Pauses (``True``) or resumes (``False``) stepping."""
        if not isinstance(paused, bool):
            raise InvalidArgumentError("paused", f"must be true or false, got {paused!r}")
        with self._lock:
            self._paused = paused
            if self._status in ("running", "paused"):
                self._status = "paused" if paused else "running"
        self._wake.set()
        self._publish_controls()
        return paused

    def set_radar(self, enabled: Any) -> bool:
        """Turns the radar relay on or off: while on, each step's generated weather report (the
        scripted context of the experiment) becomes the context; an instruction turns it off."""
        if not isinstance(enabled, bool):
            raise InvalidArgumentError("enabled", f"must be true or false, got {enabled!r}")
        with self._lock:
            self._radar = enabled
        self._publish_controls()
        return enabled

    def _publish_controls(self) -> None:
        """Tells every page about a control change at once (also while paused)."""
        with self._lock:
            event = {
                "type": "controls",
                "status": self._status,
                "paused": self._paused,
                "rate": self._rate,
                "radar_enabled": self._radar,
            }
        self.publish(event)

    # -- snapshots ------------------------------------------------------------------------
    def _learning_state(self) -> dict[str, Any]:
        loop = self.loop
        if loop is None:
            return {"pairs": 0, "rounds": 0, "training": False}
        return {"pairs": int(loop.pairs), "rounds": int(loop.rounds_done), "training": bool(loop.training_in_progress)}

    def _step_view(self) -> dict[str, Any]:
        """The per-step part of the state (caller holds the lock)."""
        ep = self._episode
        t = self._t
        return {
            "status": self._status,
            "episode": ep.index if ep is not None else None,
            "t": t,
            "T": self.config.T,
            "steps_total": self._steps_total,
            "position": self._trail[-1] if self._trail else _xy(self._path[0]),
            "classic_position": self._classic_trail[-1] if self._classic_trail else _xy(self._path[0]),
            "target": _xy(self._path[min(t, self.config.T)]),
            "probabilities": list(self._probabilities),
            "forecast_push": list(self._forecast_push),
            "wind_push": list(self._wind_push),
            "gust": ep is not None and (t - 1) in ep.gusts,
            "context": self._context,
            "context_source": self._context_source,
            "radar": ep.radar[t] if ep is not None and t < len(ep.radar) else None,
            "radar_enabled": self._radar,
            "cost": round(self._cost, 6),
            "classic_cost": round(self._classic_cost, 6),
            **self._learning,
            "rate": self._rate,
            "measured_rate": round(self._measured_rate, 3),
            "step_ms": round(self._step_ms, 2),
            "paused": self._paused,
        }

    def state(self) -> dict[str, Any]:
        """Everything the page shows, as JSON-ready values.

        ``t`` is the number of steps taken in the current episode (the state is ``x_t``); the
        ``probabilities`` (S,), ``forecast_push`` (the forecast ŵ_t's push on the velocity,
        m/step², east/north) and ``context`` are those used at step ``t - 1``; positions are in
        metres (east, north); ``trail``/``classic_trail`` are ``(t+1, 2)``, ``path`` ``(T+1, 2)``.
        """
        loop = self.loop
        training = bool(loop.training_in_progress) if loop is not None else False  # live, also when paused
        with self._lock:
            out = self._step_view()
            out["training"] = training
            out.update(
                {
                    "scenarios": list(self.names),
                    "error": self._error,
                    "trail": list(self._trail),
                    "classic_trail": list(self._classic_trail),
                    "path": [_xy(p) for p in self._path],
                    "gust_steps": sorted(self._episode.gusts) if self._episode is not None else [],
                    "history": [dict(h) for h in self._history],
                    "pending": dict(self._pending) if self._pending is not None else None,
                    "episodes": list(self._episodes),
                    "threshold": self.config.threshold,
                    "seed": self._seed,
                    "run_dir": str(self.run_dir),
                    "limits": {
                        "max_instruction_chars": self.config.max_instruction_chars,
                        "min_rate": self.config.min_rate,
                        "max_rate": self.config.max_rate,
                    },
                }
            )
        return out

    # -- the loop -------------------------------------------------------------------------
    def _new_episode(self) -> None:
        e = self._next_episode
        seed = [int(self._seed or 0), e]
        rng = np.random.default_rng(seed)
        ep = self.env.episode(rng)
        gen = R.RobotContextGenerator(families=R.TRAIN_FAMILIES, lead_steps=1, distractor_prob=0.0)
        radar = gen.contexts(ep, rng)
        with self._lock:
            self._episode = _Episode(e, seed, ep.w, ep.wind, frozenset(ep.gusts), radar)
            self._next_episode = e + 1
            self._t = 0
            self._x = self.env.x0()
            self._xc = self.env.x0()
            self._cost = 0.0
            self._classic_cost = 0.0
            start = _xy(self._path[0] + self._x[:2])
            self._trail = [start]
            self._classic_trail = [start]
            self._forecast_push = [0.0, 0.0]
            self._wind_push = [0.0, 0.0]
        self.publish({"type": "episode", "episode": e})

    def _run(self) -> None:
        last = time.monotonic()
        while not self._stop.is_set():
            with self._lock:
                paused, rate = self._paused, self._rate
            if paused:
                self._wake.wait(0.5)
                self._wake.clear()
                last = time.monotonic()
                continue
            delay = last + 1.0 / rate - time.monotonic()
            if delay > 0:
                self._wake.wait(delay)  # woken early by a rate change, pause or stop
                self._wake.clear()
                continue
            now = time.monotonic()
            self._measured_rate = 1.0 / max(now - last, 1e-6) if self._steps_total else 0.0
            last = now
            self._step()
            self._step_ms = 1e3 * (time.monotonic() - now)

    def _step(self) -> None:
        loop, ep = self.loop, self._episode
        assert loop is not None and ep is not None
        env, t = self.env, self._t
        applied: dict[str, Any] | None = None
        with self._lock:
            context, source = self._context, self._context_source
            if self._radar:
                context, source = ep.radar[t], "radar"
            elif self._pending is not None:
                applied = self._pending
                self._pending = None
                context, source = applied["text"], "operator"
        x, xc = self._x, self._xc
        u = np.asarray(loop.act(x, context), dtype=np.float64)
        fc = loop.last_forecast
        p = np.asarray(fc.probabilities, dtype=np.float64)
        mean = np.asarray(fc.mean, dtype=np.float64)
        uc = np.asarray(self._shadow.act(xc, np.zeros((self._k, 4))), dtype=np.float64)
        w = ep.w[t]
        stage = env.stage_cost(x, u)
        stage_c = env.stage_cost(xc, uc)
        x_next = env.step(x, u, w)
        xc_next = env.step(xc, uc, w)
        loop.observe(w)
        t1 = t + 1
        ended = t1 >= self.config.T
        cost = self._cost + stage + (float(x_next @ self._P @ x_next) if ended else 0.0)
        cost_c = self._classic_cost + stage_c + (float(xc_next @ self._P @ xc_next) if ended else 0.0)
        learning = self._learning_state()
        with self._lock:
            # the context in force changes together with the probabilities it produced
            self._context, self._context_source = context, source
            if applied is not None:
                applied.update(status="applied", applied_step=t, applied_episode=ep.index)
            self._x, self._xc, self._t = x_next, xc_next, t1
            self._steps_total += 1
            self._cost, self._classic_cost = cost, cost_c
            self._trail.append(_xy(self._path[t1] + x_next[:2]))
            self._classic_trail.append(_xy(self._path[t1] + xc_next[:2]))
            self._probabilities = [round(float(v), 6) for v in p]
            self._forecast_push = _xy(mean[0, 2:]) if mean.shape[0] else [0.0, 0.0]
            self._wind_push = _xy(w[2:])
            self._learning = learning
            event = {"type": "step", **self._step_view()}
        if applied is not None:
            self.publish({"type": "applied", "entry": dict(applied)})
        self.publish(event)
        if ended:
            loop.end_episode()
            with self._lock:
                self._episodes.append(
                    {"episode": ep.index, "seed": ep.seed, "cost": round(cost, 4), "classic_cost": round(cost_c, 4)}
                )
                self._learning = self._learning_state()
            self._save()
            self._new_episode()
        elif applied is not None:
            self._save()  # an instruction took effect: keep the history durable
