"""The console's driver: a background thread that steps the app's plant in closed loop.

Each step ``t`` of an episode (``T`` steps, disturbances drawn with seed ``[seed, episode]``):

1. the context in force is the operator's instruction while it lasts (an instruction received
   during step ``t - 1`` applies from step ``t`` on, for its ``steps``, default the horizon k),
   else the feed: with the radar relay on, the app's scripted report of step ``t``, otherwise
   the app's initial context ("no reports");
2. ``u = loop.act(x, context)`` (``im.InstructMPC``: L2D -> forecast -> MPC), then both the
   loop's plant and its classic-MPC shadow advance under the same ``w_t``
   (:class:`~.simulation.ShadowedPlant`); then ``loop.observe(w_t)``.

When the episode ends (its cost then includes the terminal cost), ``loop.end_episode()`` is
called, ``console.json`` is saved and a new episode starts with the next seed.

All loop calls happen on the driver thread; the web app only reads snapshots (under a lock)
and leaves requests (instruction, rate, pause, radar relay) for the thread to pick up.
"""

from __future__ import annotations

import os
import threading
import time
import traceback
from collections.abc import Callable
from pathlib import Path
from typing import Any, Protocol

import numpy as np
from numpy.typing import NDArray

from ..errors import InstructionTooLongError, check_bool, check_int, check_real
from .apps import ConsoleApp, make_app
from .config import ConsoleConfig
from .history import InstructionHistory, clean_instruction
from .persistence import load_console, save_console
from .simulation import ShadowedPlant
from .snapshots import LiveState, full_view, step_view

__all__ = ["ClosedLoop", "ConsoleDriver", "InstructionTooLongError"]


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


class ConsoleDriver:
    """Runs the app's closed loop live for the console (see the module docstring).

    Args:
        config: the console settings.
        publish: called on the driver thread with each event dict (``{"type": "step"|...}``);
            must not block (the web app hands events to per-client queues).
        app: the plant to drive; ``None`` builds the one ``config.app`` names.

    The model loads in the thread (``status`` is ``"loading"`` meanwhile), so the page is
    served at once. :meth:`stop` is idempotent: it ends the thread, finishes the partial
    episode (``end_episode``), saves ``console.json`` and calls ``loop.close()``.
    """

    def __init__(
        self,
        config: ConsoleConfig,
        publish: Callable[[dict[str, Any]], None] | None = None,
        app: ConsoleApp | None = None,
    ) -> None:
        self.config = config
        self.publish = publish or (lambda event: None)
        self.run_dir = Path(config.run_dir)
        self.app = app if app is not None else make_app(config)
        self._lock = threading.Lock()
        self._wake = threading.Event()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._closed = False
        self._close_lock = threading.Lock()
        # loop objects (built on the thread)
        self.loop: ClosedLoop | None = None
        self._plant: ShadowedPlant | None = None
        # live state: the driver thread writes it, requests from the web app leave theirs in it
        self._live = LiveState(
            rate=float(config.steps_per_second),
            context=self.app.initial_context,
            history=InstructionHistory(config.history_size),
            seed=config.seed,
        )

    @property
    def names(self) -> tuple[str, ...]:
        """The scenario names (empty until the model is loaded)."""
        return self._live.names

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
        loop, live = self.loop, self._live
        try:
            # after a failure inside a step the loop may be mid-step: leave its episode open
            if loop is not None and live.plant is not None and live.plant.t > 0 and live.status != "error":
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
                    if live.status != "error":
                        live.status = "stopped"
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
                self._live.status = "error"
                self._live.error = f"{type(exc).__name__}: {exc}"
            traceback.print_exc()
            self.publish({"type": "status", "status": "error", "error": self._live.error})
        finally:
            if self._stop.is_set():  # stop() gave up waiting for this thread: close here
                self._shutdown()

    def _setup(self) -> None:
        import instructmpc as im

        cfg, app, live = self.config, self.app, self._live
        saved = load_console(self.run_dir)
        with self._lock:
            if saved is not None:
                live.restore(saved, cfg.horizon)
            if live.seed is None:
                live.seed = int.from_bytes(os.urandom(4), "little")
        library = app.scenario_library(cfg.history_episodes)
        l2d = im.LanguageToDistribution(library, app.task, model=cfg.model)
        mpc = app.controller()
        self._plant = ShadowedPlant(app)  # the shadow's own controller: the loop's stays the loop's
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
        names = tuple(library.names)
        learning = self._learning_state()
        with self._lock:
            live.names = names
            live.probabilities = [1.0 / len(names)] * len(names)
            live.learning = learning
        self._new_episode()
        with self._lock:
            live.status = "paused" if live.paused else "running"
            status = live.status
        self.publish({"type": "status", "status": status})

    def _save(self) -> None:
        with self._lock:
            saved = self._live.saved()
        save_console(self.run_dir, saved)

    # -- requests from the web app (any thread) ---------------------------------------------
    def submit_instruction(self, text: Any, steps: Any = None) -> dict[str, Any]:
        """Queues an operator instruction; it becomes the context from the next step on, for
        ``steps`` steps, and then the feed's context (radar relay or initial) returns.

        Args:
            text: the instruction (at most ``config.max_instruction_chars`` characters).
            steps: how many steps it applies for, ``1..config.max_instruction_steps``; ``None``
                is the horizon k (what the forecast of one step covers).

        Returns:
            the history entry (``id``, ``text`` as the model will see it, ``received_step``,
            ``steps``, ``episode``).

        Raises:
            InvalidArgumentError: ``text`` is not a string or is blank, or ``steps`` is not an
                int in range.
            InstructionTooLongError: ``text`` is over the limit.
        """
        clean = clean_instruction(text, self.config.max_instruction_chars)
        count = check_int("steps", steps, maximum=self.config.max_instruction_steps, allow_none=True)
        count = self.config.horizon if count is None else count
        live = self._live
        with self._lock:
            s = live.plant
            episode, step = (s.episode.index, s.t) if s is not None else (None, 0)
            entry = live.history.add(clean, episode, step, count)
            event = {"type": "instruction", "entry": dict(entry)}
        self.publish(event)
        return dict(entry)

    def set_rate(self, steps_per_second: Any) -> float:
        """Sets the control rate (steps/s, within ``[config.min_rate, config.max_rate]``)."""
        rate = check_real(
            "steps_per_second", steps_per_second, minimum=self.config.min_rate, maximum=self.config.max_rate
        )
        with self._lock:
            self._live.rate = rate
        self._wake.set()
        self._publish_controls()
        return rate

    def set_paused(self, paused: Any) -> bool:
        """Pauses (``True``) or resumes (``False``) stepping."""
        paused = check_bool("paused", paused)
        live = self._live
        with self._lock:
            live.paused = paused
            if live.status in ("running", "paused"):
                live.status = "paused" if paused else "running"
        self._wake.set()
        self._publish_controls()
        return paused

    def set_radar(self, enabled: Any) -> bool:
        """Turns the radar relay on or off: while on, each step's scripted report (the
        experiment's generated context) is the feed, the context whenever no operator
        instruction is in force."""
        enabled = check_bool("enabled", enabled)
        with self._lock:
            self._live.radar = enabled
        self._publish_controls()
        return enabled

    def _publish_controls(self) -> None:
        """Tells every page about a control change at once (also while paused)."""
        live = self._live
        with self._lock:
            event = {
                "type": "controls",
                "status": live.status,
                "paused": live.paused,
                "rate": live.rate,
                "radar_enabled": live.radar,
            }
        self.publish(event)

    # -- snapshots ------------------------------------------------------------------------
    def _learning_state(self) -> dict[str, Any]:
        loop = self.loop
        if loop is None:
            return {"pairs": 0, "rounds": 0, "training": False}
        return {"pairs": int(loop.pairs), "rounds": int(loop.rounds_done), "training": bool(loop.training_in_progress)}

    def state(self) -> dict[str, Any]:
        """Everything the page shows, as JSON-ready values.

        ``t`` is the number of steps taken in the current episode (the state is ``x_t``); the
        ``probabilities`` (S,), ``forecast_push`` (the forecast ŵ_t's push, as the app draws it)
        and ``context`` are those used at step ``t - 1``; ``trail``/``classic_trail`` are the
        page positions of steps ``0..t``, ``path`` those of the reference, steps ``0..T``.
        """
        loop = self.loop
        training = bool(loop.training_in_progress) if loop is not None else False  # live, also when paused
        with self._lock:
            return full_view(self._live, self.app, self.config, str(self.run_dir), training)

    # -- the loop -------------------------------------------------------------------------
    def _new_episode(self) -> None:
        plant, live = self._plant, self._live
        assert plant is not None
        e = live.next_episode
        episode = self.app.draw_episode(e, [int(live.seed or 0), e])
        start = plant.start(episode)
        with self._lock:
            live.plant = start
            live.next_episode = e + 1
        self.publish({"type": "episode", "episode": e})

    def _run(self) -> None:
        live = self._live
        last = time.monotonic()
        while not self._stop.is_set():
            with self._lock:
                paused, rate = live.paused, live.rate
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
            live.measured_rate = 1.0 / max(now - last, 1e-6) if live.steps_total else 0.0
            last = now
            self._step()
            live.step_ms = 1e3 * (time.monotonic() - now)

    def _step(self) -> None:
        loop, plant, live = self.loop, self._plant, self._live
        assert loop is not None and plant is not None and live.plant is not None
        s = live.plant
        ep, t = s.episode, s.t
        with self._lock:
            instruction, new = live.history.for_next_step()
            if instruction is not None:
                context, source = str(instruction["text"]), "operator"
            elif live.radar:
                context, source = ep.reports[t], "radar"
            else:  # no instruction in force, no relay: the feed says nothing
                context, source = self.app.initial_context, "initial"
        u = np.asarray(loop.act(s.x, context), dtype=np.float64)
        fc = loop.last_forecast
        p = np.asarray(fc.probabilities, dtype=np.float64)
        mean = np.asarray(fc.mean, dtype=np.float64)
        nxt = plant.advance(s, u, mean)
        loop.observe(ep.w[t])
        ended = plant.ended(nxt)
        learning = self._learning_state()
        with self._lock:
            # the context in force changes together with the probabilities it produced
            finished = live.history.step_done(instruction, new, t, ep.index)
            live.context, live.context_source = context, source
            live.context_steps_left = int(instruction["steps_left"]) if instruction is not None else None
            applied = dict(instruction) if new and instruction is not None else None
            ended_entries = [dict(h) for h in finished]
            live.plant = nxt
            live.steps_total += 1
            live.probabilities = [round(float(v), 6) for v in p]
            live.learning = learning
            event = {"type": "step", **step_view(live, self.app)}
        for h in ended_entries:  # (a new one with steps=1 ends at once: its `applied` event says so)
            if applied is None or h["id"] != applied["id"]:
                self.publish({"type": "ended", "entry": h})
        if applied is not None:
            self.publish({"type": "applied", "entry": applied})
        self.publish(event)
        if ended:
            loop.end_episode()
            with self._lock:
                live.episodes.append(
                    {
                        "episode": ep.index,
                        "seed": ep.seed,
                        "cost": round(nxt.cost, 4),
                        "classic_cost": round(nxt.classic_cost, 4),
                    }
                )
                live.learning = self._learning_state()
            self._save()
            self._new_episode()
        elif applied is not None or ended_entries:
            self._save()  # an instruction took effect or ended: keep the history durable
