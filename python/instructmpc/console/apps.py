"""What the console needs of a plant (:class:`ConsoleApp`) and the factory naming them.

The driver thread and the snapshots are plant-agnostic: dimensions, dynamics, stage cost, the
scenario library, the scripted contexts (the "radar" reports) and where the page draws things
all come from the app. :mod:`.robot_app` is the one implementation today.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Protocol

import numpy as np
from numpy.typing import NDArray

from ..errors import InvalidArgumentError

if TYPE_CHECKING:
    from .._core import LqMpc
    from ..l2d.scenarios import ScenarioLibrary
    from .config import ConsoleConfig

__all__ = ["AppEpisode", "ConsoleApp", "make_app"]


@dataclass(frozen=True)
class AppEpisode:
    """One episode drawn by an app.

    Attributes:
        index: episode number (0, 1, ...).
        seed: the seed it was drawn with (``[console seed, index]``).
        w: ``(T, n)`` disturbances ``w_t``.
        reports: ``(T,)`` the scripted context of each step (what the radar relay sends).
        marked_steps: steps the page flags (the robot's gust steps).
    """

    index: int
    seed: list[int]
    w: NDArray[np.float64]
    reports: list[str]
    marked_steps: frozenset[int]


class ConsoleApp(Protocol):
    """A plant the console drives: its model, its texts and how the page draws it."""

    @property
    def T(self) -> int:
        """Steps per episode."""
        ...

    @property
    def state_dim(self) -> int:
        """``n``, the length of the state ``x`` and of a disturbance ``w_t``."""
        ...

    @property
    def task(self) -> str:
        """The L2D's task line (what the language model is asked)."""
        ...

    @property
    def initial_context(self) -> str:
        """The context in force before anyone sends an instruction."""
        ...

    def controller(self) -> LqMpc:
        """A new MPC for the plant (horizon of the config); one for the loop, one for the shadow."""
        ...

    def scenario_library(self, episodes: int) -> ScenarioLibrary:
        """The scenarios, estimated from ``episodes`` simulated history episodes."""
        ...

    def draw_episode(self, index: int, seed: list[int]) -> AppEpisode:
        """The disturbances and scripted contexts of one episode, drawn with ``seed``."""
        ...

    def x0(self) -> NDArray[np.float64]:
        """Initial state ``(n,)``."""
        ...

    def step(self, x: NDArray[np.float64], u: NDArray[np.float64], w: NDArray[np.float64]) -> NDArray[np.float64]:
        """The plant's next state under input ``u`` and disturbance ``w``."""
        ...

    def stage_cost(self, x: NDArray[np.float64], u: NDArray[np.float64]) -> float:
        """Stage cost of one step."""
        ...

    def position(self, t: int, x: NDArray[np.float64]) -> list[float]:
        """Where the page draws state ``x`` at step ``t`` (rounded, JSON-ready)."""
        ...

    def target(self, t: int) -> list[float]:
        """The reference the page draws at step ``t`` (``t`` clipped to ``0..T``)."""
        ...

    def path(self) -> list[list[float]]:
        """The whole reference, steps ``0..T``."""
        ...

    def push(self, w: NDArray[np.float64]) -> list[float]:
        """The part of a disturbance (or of its forecast) the page draws as an arrow."""
        ...


def make_app(config: ConsoleConfig) -> ConsoleApp:
    """The app ``config.app`` names, sized by the config (``T``, ``horizon``).

    Raises:
        InvalidArgumentError: no app of that name (the config already checks this).
    """
    if config.app == "robot":
        from .robot_app import RobotApp

        return RobotApp(T=config.T, horizon=config.horizon)
    raise InvalidArgumentError("app", f"no console app named {config.app!r}")
