"""The two applications as reading benchmarks: their L2D modules (task line, scenario names,
channel descriptions), the held-out contexts with the true scenario of each module, and the
joint scenario distribution the modules' product gives.

Robot joint (49 scenarios): ``calm`` (probability ``p_direction(calm)``: a calm step has one
trajectory whatever the timing and strength) and each ``(direction, timing, strength)`` gust
(``p_direction(d) p_timing(t) p_strength(s)``). Energy joint (12): ``p_weather(w) p_event(e)``.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from ...errors import InvalidArgumentError
from ..energy.contexts import EVENT_NAMES, EVENT_TASK, WEATHER, WEATHER_TASK
from ..robot.scenarios import SCENARIO_NAMES, STRENGTHS, TIMINGS
from ..robot.texts import DIRECTION_TASK, STRENGTH_TASK, TIMING_TASK
from .descriptions import EVENT_DESCRIPTIONS, STRENGTH_DESCRIPTIONS, TIMING_DESCRIPTIONS, WEATHER_DESCRIPTIONS
from .families import energy_contexts, robot_contexts

__all__ = ["APPS", "AppBenchmark", "ReadingModule", "app_benchmark"]

APPS: tuple[str, ...] = ("robot", "energy")


@dataclass(frozen=True)
class ReadingModule:
    """One L2D module of an application: what the committed runs' loops read with."""

    name: str
    task: str
    names: tuple[str, ...]
    descriptions: Mapping[str, str]


@dataclass(frozen=True)
class AppBenchmark:
    """An application's held-out contexts and their labels.

    Attributes:
        app: ``"robot"`` or ``"energy"``.
        modules: the L2D modules, in the committed runs' order.
        texts: ``N`` contexts.
        families: ``N`` paraphrase family names.
        truth: per module, ``(N,)`` index of the true scenario, ``-1`` where the module has
            nothing to read (the timing and strength of a calm robot context).
        calm: ``(N,)`` the contexts that must read as calm (robot: direction ``calm``; energy:
            event ``normal``).
        gust: ``(N,)`` the robot's gust contexts (energy: all ``False``).
        joint_truth: ``(N,)`` index of the true joint scenario (see :meth:`joint`).
        calm_module: the module whose calm scenario :attr:`calm` contexts must read.
    """

    app: str
    modules: tuple[ReadingModule, ...]
    texts: list[str]
    families: list[str]
    truth: dict[str, NDArray[np.int64]]
    calm: NDArray[np.bool_]
    gust: NDArray[np.bool_]
    joint_truth: NDArray[np.int64]
    calm_module: str

    def subset(self, limit: int | None) -> AppBenchmark:
        """``limit`` calm and ``limit`` other contexts, evenly spaced in the fixed order (so
        they spread over the families and labels), for quick runs; ``None``: all."""
        if limit is None:
            return self
        keep = np.zeros(len(self.texts), dtype=bool)
        for kind in (self.calm, ~self.calm):
            rows = np.flatnonzero(kind)
            keep[rows[np.unique(np.linspace(0, len(rows) - 1, min(limit, len(rows))).round().astype(int))]] = True
        idx = np.flatnonzero(keep)
        return AppBenchmark(
            self.app,
            self.modules,
            [self.texts[i] for i in idx],
            [self.families[i] for i in idx],
            {m: t[idx] for m, t in self.truth.items()},
            self.calm[idx],
            self.gust[idx],
            self.joint_truth[idx],
            self.calm_module,
        )

    def joint(self, probs: Mapping[str, NDArray[np.float64]]) -> NDArray[np.float64]:
        """``(N, J)`` joint scenario probabilities from each module's ``(N, S_m)`` rows."""
        if self.app == "robot":
            d, t, s = probs["direction"], probs["timing"], probs["strength"]
            gusts = np.einsum("nd,nt,ns->ndts", d[:, 1:], t, s).reshape(len(d), -1)
            return np.concatenate([d[:, :1], gusts], axis=1)
        w, e = probs["weather"], probs["event"]
        return np.einsum("nw,ne->nwe", w, e).reshape(len(w), -1)


def _index(names: Sequence[str], labels: Sequence[str | None]) -> NDArray[np.int64]:
    return np.array([-1 if x is None else names.index(x) for x in labels], dtype=np.int64)


def _robot(direction_descriptions: Mapping[str, str]) -> AppBenchmark:
    ctx = robot_contexts()
    dirs = SCENARIO_NAMES
    modules = (
        ReadingModule("direction", DIRECTION_TASK, dirs, direction_descriptions),
        ReadingModule("timing", TIMING_TASK, TIMINGS, TIMING_DESCRIPTIONS),
        ReadingModule("strength", STRENGTH_TASK, STRENGTHS, STRENGTH_DESCRIPTIONS),
    )
    truth = {
        "direction": _index(dirs, [c.direction for c in ctx]),
        "timing": _index(TIMINGS, [c.timing for c in ctx]),
        "strength": _index(STRENGTHS, [c.strength for c in ctx]),
    }
    calm = np.array([c.calm for c in ctx])
    n_ts = len(TIMINGS) * len(STRENGTHS)
    # joint index: 0 calm, then (direction - 1, timing, strength) in row-major order
    joint = np.where(
        calm,
        0,
        1 + (truth["direction"] - 1) * n_ts + truth["timing"] * len(STRENGTHS) + truth["strength"],
    )
    return AppBenchmark(
        "robot",
        modules,
        [c.text for c in ctx],
        [c.family for c in ctx],
        truth,
        calm,
        ~calm,
        joint.astype(np.int64),
        "direction",
    )


def _energy() -> AppBenchmark:
    ctx = energy_contexts()
    modules = (
        ReadingModule("weather", WEATHER_TASK, WEATHER, WEATHER_DESCRIPTIONS),
        ReadingModule("event", EVENT_TASK, EVENT_NAMES, EVENT_DESCRIPTIONS),
    )
    truth = {"weather": _index(WEATHER, [c.weather for c in ctx]), "event": _index(EVENT_NAMES, [c.event for c in ctx])}
    calm = np.array([c.event == EVENT_NAMES[0] for c in ctx])
    joint = truth["weather"] * len(EVENT_NAMES) + truth["event"]
    return AppBenchmark(
        "energy",
        modules,
        [c.text for c in ctx],
        [c.family for c in ctx],
        truth,
        calm,
        np.zeros(len(ctx), dtype=bool),
        joint,
        "event",
    )


def app_benchmark(app: str, direction_descriptions: Mapping[str, str] | None = None) -> AppBenchmark:
    """The benchmark of ``app``; the robot's direction module needs its library's descriptions
    (``direction_descriptions``, one per name of
    :data:`~instructmpc.experiments.robot.scenarios.SCENARIO_NAMES`)."""
    if app == "energy":
        return _energy()
    if app != "robot":
        raise InvalidArgumentError("apps", f"unknown application {app!r}; known: {list(APPS)}")
    if direction_descriptions is None or set(direction_descriptions) != set(SCENARIO_NAMES):
        raise InvalidArgumentError("direction_descriptions", f"needs one sentence for each of {list(SCENARIO_NAMES)}")
    return _robot(direction_descriptions)
