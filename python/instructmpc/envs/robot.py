"""Application 1 of the paper: 2-D robot tracking of an astroid path under wind gusts.

State ``x_t = [p_t - y_t ; v_t]`` (position error, m; velocity, m/step units of the paper),
input ``u_t`` (2,), dynamics ``x_{t+1} = A x_t + B u_t + w_t`` with

    A = [[1,0,.2,0],[0,1,0,.2],[0,0,1,0],[0,0,0,1]],   B = [[0,0],[0,0],[.2,0],[0,.2]],
    Q = diag(1,1,0,0),   R = diag(1e-2, 1e-2),
    w_t = A ȳ_t - ȳ_{t+1} + [0, 0, -0.2 Z_t^(1), -0.2 Z_t^(2)],   ȳ_t = [y_t ; 0, 0],
    y_t = [2 sin^3(t/38.2), 2 cos^3(t/38.2)],

and wind ``Z_t ~ U(-45, 45)^2`` at the gust steps ``{20, 25, 32, 35, 40, 84, 133, 145, 158, 215}``,
``U(-2, 2)^2`` otherwise (the paper's values).

Compass convention: axis 1 is east, axis 2 is north. The wind force on the velocity is
``-0.2 Z_t``, so ``Z_t`` points to where the wind comes *from*: ``Z = (0, +45)`` is a wind
from the north that pushes the robot south. A gust's direction is the compass octant of ``Z_t``
(:func:`compass_direction`), which each episode records per step (:attr:`RobotEpisode.labels`).

The plant knows no language: the texts that announce the gusts, the scenario sets estimated from
its episodes and the tasks the language model is given live in :mod:`instructmpc.experiments.robot`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from ..errors import InvalidArgumentError, check_int

__all__ = [
    "CALM",
    "COMPASS",
    "GUST_STEPS",
    "RobotEpisode",
    "RobotTracking",
    "compass_direction",
]

GUST_STEPS: tuple[int, ...] = (20, 25, 32, 35, 40, 84, 133, 145, 158, 215)
#: The compass octants, counter-clockwise from east (the order of :func:`compass_direction`'s angle bins).
COMPASS: tuple[str, ...] = ("east", "northeast", "north", "northwest", "west", "southwest", "south", "southeast")
#: The label of a step without a gust.
CALM = "calm"


def compass_direction(z: NDArray[np.float64]) -> str:
    """Compass octant of the vector ``z = (east, north)`` (where the wind comes from)."""
    ang = float(np.degrees(np.arctan2(z[1], z[0]))) % 360.0
    return COMPASS[int(((ang + 22.5) % 360.0) // 45.0)]


@dataclass(frozen=True)
class RobotEpisode:
    """One simulated episode.

    Attributes:
        wind: ``(T, 2)`` wind ``Z_t`` (east, north).
        w: ``(T, 4)`` disturbances ``w_t`` of the error dynamics.
        gusts: the gust steps of this episode.
        labels: ``(T,)`` at each step the compass octant the gust comes from (a gust step) or
            ``"calm"``; the direction-only scenario set of the experiments uses these names.
    """

    wind: NDArray[np.float64]
    w: NDArray[np.float64]
    gusts: tuple[int, ...]
    labels: tuple[str, ...]


@dataclass(frozen=True)
class RobotTracking:
    """The robot-tracking plant of the paper (matrices above; ``T`` steps)."""

    T: int = 240
    period: float = 38.2
    amplitude: float = 2.0
    dt: float = 0.2
    gust_steps: tuple[int, ...] = GUST_STEPS
    gust_bound: float = 45.0
    noise_bound: float = 2.0

    def __post_init__(self) -> None:
        check_int("T", self.T)

    @property
    def A(self) -> NDArray[np.float64]:
        d = self.dt
        return np.array([[1, 0, d, 0], [0, 1, 0, d], [0, 0, 1, 0], [0, 0, 0, 1]], dtype=np.float64)

    @property
    def B(self) -> NDArray[np.float64]:
        d = self.dt
        return np.array([[0, 0], [0, 0], [d, 0], [0, d]], dtype=np.float64)

    @property
    def Q(self) -> NDArray[np.float64]:
        return np.diag([1.0, 1.0, 0.0, 0.0])

    @property
    def R(self) -> NDArray[np.float64]:
        return np.diag([1e-2, 1e-2])

    def path(self, T: int | None = None) -> NDArray[np.float64]:
        """Astroid target ``y_t`` for ``t = 0..T`` (``(T+1, 2)``)."""
        t = np.arange((self.T if T is None else T) + 1, dtype=np.float64)
        s = t / self.period
        return np.stack([self.amplitude * np.sin(s) ** 3, self.amplitude * np.cos(s) ** 3], axis=1)

    def sample_wind(self, rng: np.random.Generator) -> NDArray[np.float64]:
        """``(T, 2)`` wind: ``U(-45,45)^2`` at the gust steps, ``U(-2,2)^2`` otherwise."""
        z = rng.uniform(-self.noise_bound, self.noise_bound, size=(self.T, 2))
        for g in self.gust_steps:
            if g < self.T:
                z[g] = rng.uniform(-self.gust_bound, self.gust_bound, size=2)
        return z

    def disturbances(self, wind: NDArray[np.float64]) -> NDArray[np.float64]:
        """``w_t = A ȳ_t - ȳ_{t+1} + [0, 0, -0.2 Z_t]``, shape ``(T, 4)``."""
        wind = np.asarray(wind, dtype=np.float64)
        if wind.shape != (self.T, 2):
            raise InvalidArgumentError("wind", f"expected shape ({self.T}, 2), got {wind.shape}")
        y = self.path()
        ybar = np.concatenate([y, np.zeros_like(y)], axis=1)
        w = ybar[:-1] @ self.A.T - ybar[1:]
        w[:, 2:] += -self.dt * wind
        return w

    def episode(self, rng: np.random.Generator) -> RobotEpisode:
        """Sample one episode (wind, disturbances, the gust direction of each step)."""
        wind = self.sample_wind(rng)
        gusts = tuple(g for g in self.gust_steps if g < self.T)
        labels = [CALM] * self.T
        for g in gusts:
            labels[g] = compass_direction(wind[g])
        return RobotEpisode(wind=wind, w=self.disturbances(wind), gusts=gusts, labels=tuple(labels))

    def x0(self) -> NDArray[np.float64]:
        """Initial state: on the path, at rest."""
        return np.zeros(4)

    def step(self, x: NDArray[np.float64], u: NDArray[np.float64], w: NDArray[np.float64]) -> NDArray[np.float64]:
        """One plant step ``x_{t+1} = A x_t + B u_t + w_t``: state ``(4,)``, input ``(2,)``, disturbance ``(4,)``."""
        return self.A @ x + self.B @ u + w

    def stage_cost(self, x: NDArray[np.float64], u: NDArray[np.float64]) -> float:
        """Stage cost ``x'Qx + u'Ru`` of one step (the terminal cost ``x_T'Px_T`` is the controller's)."""
        return float(x @ self.Q @ x + u @ self.R @ u)
