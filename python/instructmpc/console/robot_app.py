"""The robot-tracking plant as a console app (:class:`~.apps.ConsoleApp`).

The only console module that imports the robot's texts and scenario builder
(``build_scenario_library``, ``ROBOT_TASK``, ``RobotContextGenerator``, ``TRAIN_FAMILIES``), so
where they live is one import here.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import NDArray

from ..experiments.robot import application as R
from .apps import AppEpisode

if TYPE_CHECKING:
    from .._core import LqMpc
    from ..l2d.scenarios import ScenarioLibrary

__all__ = ["INITIAL_CONTEXT", "RobotApp"]

#: Context in force before the operator sends anything.
INITIAL_CONTEXT = "No wind reports."
# the seed of the simulated history the scenario library is estimated from (the experiment's)
_LIBRARY_SEED = 12345


def _xy(v: NDArray[np.float64]) -> list[float]:
    """A 2-vector as JSON-ready metres (east, north), rounded."""
    return [round(float(v[0]), 5), round(float(v[1]), 5)]


@dataclass(frozen=True)
class RobotApp:
    """The robot of ``envs.robot`` under wind gusts, with the experiment's radar reports.

    The page draws the robot at ``target(t) + x[:2]`` (the state is the tracking error) and a
    disturbance's push on the velocity, ``w[2:]``.

    Attributes:
        T: steps per episode.
        horizon: MPC / scenario horizon k.
    """

    T: int
    horizon: int
    plant: R.RobotTracking = field(init=False)
    _path: NDArray[np.float64] = field(init=False, repr=False)

    def __post_init__(self) -> None:
        plant = R.RobotTracking(T=self.T)
        object.__setattr__(self, "plant", plant)
        object.__setattr__(self, "_path", plant.path())  # (T+1, 2) target positions

    @property
    def state_dim(self) -> int:
        """``n = 4``: position error and velocity, read from the plant's ``A``."""
        return int(self.plant.A.shape[0])

    @property
    def task(self) -> str:
        """The robot's L2D task line."""
        return R.ROBOT_TASK

    @property
    def initial_context(self) -> str:
        """``INITIAL_CONTEXT``."""
        return INITIAL_CONTEXT

    def controller(self) -> LqMpc:
        """A new ``LqMpc`` on the plant's ``(A, B, Q, R)``."""
        from .._core import LqMpc

        p = self.plant
        return LqMpc(p.A, p.B, p.Q, p.R, horizon=self.horizon)

    def scenario_library(self, episodes: int) -> ScenarioLibrary:
        """The experiment's robot library (calm + 8 gust directions) from ``episodes`` episodes."""
        return R.build_scenario_library(self.plant, k=self.horizon, episodes=episodes, seed=_LIBRARY_SEED)

    def draw_episode(self, index: int, seed: list[int]) -> AppEpisode:
        """Wind and disturbances, then the radar's reports (one per step, from the same generator)."""
        rng = np.random.default_rng(seed)
        ep = self.plant.episode(rng)
        gen = R.RobotContextGenerator(families=R.TRAIN_FAMILIES, lead_steps=1, distractor_prob=0.0)
        reports = gen.contexts(ep, rng)
        return AppEpisode(index, seed, ep.w, reports, frozenset(ep.gusts))

    def x0(self) -> NDArray[np.float64]:
        """On the path, at rest."""
        return self.plant.x0()

    def step(self, x: NDArray[np.float64], u: NDArray[np.float64], w: NDArray[np.float64]) -> NDArray[np.float64]:
        """``A x + B u + w`` (the plant's own step)."""
        return self.plant.step(x, u, w)

    def stage_cost(self, x: NDArray[np.float64], u: NDArray[np.float64]) -> float:
        """``x'Qx + u'Ru`` (the plant's own stage cost)."""
        return self.plant.stage_cost(x, u)

    def position(self, t: int, x: NDArray[np.float64]) -> list[float]:
        """The robot's position: the target at ``t`` plus the position error ``x[:2]``."""
        return _xy(self._path[t] + x[:2])

    def target(self, t: int) -> list[float]:
        """The astroid target at step ``min(t, T)``."""
        return _xy(self._path[min(t, self.T)])

    def path(self) -> list[list[float]]:
        """The astroid target of steps ``0..T``."""
        return [_xy(p) for p in self._path]

    def push(self, w: NDArray[np.float64]) -> list[float]:
        """A disturbance's push on the velocity, ``w[2:]`` (m/step², east/north)."""
        return _xy(w[2:])
