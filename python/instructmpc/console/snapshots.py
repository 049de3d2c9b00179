"""What the driver thread shares with the web app (:class:`LiveState`) and its JSON views.

The driver writes a :class:`LiveState` under its lock; :func:`step_view` (the ``step`` event)
and :func:`full_view` (``GET /api/state``, the ``state`` event) read it under the same lock.
Field meanings: docs/console.md, "The JSON API".
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from .apps import ConsoleApp
from .config import ConsoleConfig
from .history import InstructionHistory
from .persistence import SavedConsole
from .simulation import PlantState

__all__ = ["LiveState", "full_view", "step_view"]

# finished episodes kept in the state (and in console.json)
_EPISODES_KEPT = 20


def _idle_learning() -> dict[str, Any]:
    return {"pairs": 0, "rounds": 0, "training": False}


@dataclass
class LiveState:
    """The console's live state (the driver thread and the web app access it under one lock).

    Attributes:
        rate: requested control rate (steps/s).
        context: the context in force (used at the last step).
        history: the operator's instructions.
        status: ``loading``, ``running``, ``paused``, ``stopped`` or ``error``.
        error: why control stopped (status ``error``).
        paused: whether stepping is paused.
        radar: whether the radar relay is on.
        context_source: ``initial``, ``operator`` or ``radar``.
        context_steps_left: for an operator instruction, the steps it still applies for after
            the last one (0: that was its last; the feed's context comes back); ``None`` for the
            feed (radar relay or the initial context).
        names: the scenario names, in library order (known once the model is loaded).
        probabilities: ``p(s | c)`` at the last step.
        learning: ``pairs``, ``rounds``, ``training`` of the loop at the last step.
        seed: the wind seed (``None`` until the driver has read or drawn it).
        next_episode: index of the next episode to draw.
        episodes: finished episodes' costs, oldest first.
        steps_total: steps taken in this session.
        measured_rate: steps/s between the last two steps.
        step_ms: duration of the last step (ms).
        plant: both plants in the current episode (``None`` until the first episode starts).
    """

    rate: float
    context: str
    history: InstructionHistory
    status: str = "loading"
    error: str | None = None
    paused: bool = False
    radar: bool = False
    context_source: str = "initial"
    context_steps_left: int | None = None
    names: tuple[str, ...] = ()
    probabilities: list[float] = field(default_factory=list)
    learning: dict[str, Any] = field(default_factory=_idle_learning)
    seed: int | None = None
    next_episode: int = 0
    episodes: deque[dict[str, Any]] = field(default_factory=lambda: deque(maxlen=_EPISODES_KEPT))
    steps_total: int = 0
    measured_rate: float = 0.0
    step_ms: float = 0.0
    plant: PlantState | None = None

    def restore(self, saved: SavedConsole, default_steps: int) -> None:
        """Takes back a previous session's ``console.json`` (a seed given in the config wins over
        the saved one); the instruction in force then is in force again for its steps left.

        Args:
            default_steps: steps of a pending instruction saved without a count.
        """
        if self.seed is None:
            self.seed = saved.seed
        self.next_episode = saved.next_episode
        self.episodes.extend(saved.episodes)
        active = self.history.restore(saved.history, default_steps)
        if active is not None:
            self.context, self.context_source = str(active["text"]), "operator"
            self.context_steps_left = int(active["steps_left"])

    def saved(self) -> SavedConsole:
        """What ``console.json`` keeps of this state."""
        return SavedConsole(
            0 if self.seed is None else self.seed, self.next_episode, list(self.episodes), self.history.saved()
        )


def step_view(live: LiveState, app: ConsoleApp) -> dict[str, Any]:
    """The per-step part of the state (the ``step`` event); the caller holds the driver's lock."""
    s = live.plant
    ep = s.episode if s is not None else None
    t = s.t if s is not None else 0
    still = app.push(np.zeros(app.state_dim))
    return {
        "status": live.status,
        "episode": ep.index if ep is not None else None,
        "t": t,
        "T": app.T,
        "steps_total": live.steps_total,
        "position": s.trail[-1] if s is not None else app.target(0),
        "classic_position": s.classic_trail[-1] if s is not None else app.target(0),
        "target": app.target(t),
        "probabilities": list(live.probabilities),
        "forecast_push": list(s.forecast_push) if s is not None else still,
        "wind_push": list(s.wind_push) if s is not None else list(still),
        "gust": ep is not None and (t - 1) in ep.marked_steps,
        "context": live.context,
        "context_source": live.context_source,
        "context_steps_left": live.context_steps_left,
        "radar": ep.reports[t] if ep is not None and t < len(ep.reports) else None,
        "radar_enabled": live.radar,
        "cost": round(s.cost, 6) if s is not None else 0.0,
        "classic_cost": round(s.classic_cost, 6) if s is not None else 0.0,
        **live.learning,
        "rate": live.rate,
        "measured_rate": round(live.measured_rate, 3),
        "step_ms": round(live.step_ms, 2),
        "paused": live.paused,
    }


def full_view(live: LiveState, app: ConsoleApp, config: ConsoleConfig, run_dir: str, training: bool) -> dict[str, Any]:
    """Everything the page shows (``GET /api/state``); the caller holds the driver's lock.

    Args:
        training: whether a DPO round is training now (read from the loop, live also when paused).
    """
    out = step_view(live, app)
    out["training"] = training
    s = live.plant
    pending = live.history.pending
    active = live.history.active
    out.update(
        {
            "scenarios": list(live.names),
            "error": live.error,
            "trail": list(s.trail) if s is not None else [],
            "classic_trail": list(s.classic_trail) if s is not None else [],
            "path": app.path(),
            "gust_steps": sorted(s.episode.marked_steps) if s is not None else [],
            "history": live.history.entries(),
            "pending": dict(pending) if pending is not None else None,
            "instruction": dict(active) if active is not None else None,
            "episodes": list(live.episodes),
            "threshold": config.threshold,
            "seed": live.seed,
            "run_dir": run_dir,
            "limits": {
                "max_instruction_chars": config.max_instruction_chars,
                "instruction_steps": config.horizon,
                "max_instruction_steps": config.max_instruction_steps,
                "min_rate": config.min_rate,
                "max_rate": config.max_rate,
            },
        }
    )
    return out
