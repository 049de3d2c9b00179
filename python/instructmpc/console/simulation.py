"""The console's plant simulation: the loop's plant and its classic-MPC shadow through one episode.

Each step both states advance under the same disturbance ``w_t``: ``x`` under the loop's input
``u``, the shadow's ``x_c`` under ``u_c = mpc.act(x_c, 0)`` (a separate controller with ŵ = 0).
Running costs are ``sum x'Qx + u'Ru`` over the steps taken; the step that ends the episode adds
the terminal cost ``x_T' P x_T``, so a finished episode's cost is the experiment's episode cost.

:class:`PlantState` is immutable: the driver computes the next one outside its lock and swaps it
in under the lock, so a snapshot never sees half a step.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from .apps import AppEpisode, ConsoleApp

__all__ = ["PlantState", "ShadowedPlant"]


@dataclass(frozen=True)
class PlantState:
    """Both plants after ``t`` steps of an episode.

    Attributes:
        episode: the episode being run.
        t: steps taken (the states are ``x_t``, ``x_c,t``).
        x, xc: the loop's and the shadow's state ``(n,)``.
        cost, classic_cost: running costs (terminal cost included once ``t == T``).
        trail, classic_trail: page positions of steps ``0..t``.
        forecast_push: the drawn part of the forecast ŵ used at step ``t - 1``.
        wind_push: the drawn part of ``w_{t-1}``.
    """

    episode: AppEpisode
    t: int
    x: NDArray[np.float64]
    xc: NDArray[np.float64]
    cost: float
    classic_cost: float
    trail: tuple[list[float], ...]
    classic_trail: tuple[list[float], ...]
    forecast_push: list[float]
    wind_push: list[float]


class ShadowedPlant:
    """Steps an app's plant under the loop's input and a classic MPC shadow (module docstring).

    Args:
        app: the plant; its :meth:`~.apps.ConsoleApp.controller` gives the shadow's own MPC (the
            loop's controller stays the loop's).
    """

    def __init__(self, app: ConsoleApp) -> None:
        self.app = app
        self._shadow = app.controller()
        self._P: NDArray[np.float64] = np.asarray(self._shadow.P)
        self._zero_forecast = np.zeros((self._shadow.horizon, app.state_dim))

    def start(self, episode: AppEpisode) -> PlantState:
        """Both plants at ``x0``, nothing pushed yet."""
        app = self.app
        x0 = app.x0()
        start = app.position(0, x0)
        still = app.push(np.zeros(app.state_dim))
        return PlantState(episode, 0, x0, app.x0(), 0.0, 0.0, (start,), (start,), still, list(still))

    def ended(self, s: PlantState) -> bool:
        """Whether the episode's ``T`` steps are taken."""
        return s.t >= self.app.T

    def advance(self, s: PlantState, u: NDArray[np.float64], forecast_mean: NDArray[np.float64]) -> PlantState:
        """The state one step on: the loop's plant under ``u``, the shadow under its own MPC.

        Args:
            s: the state at step ``t``.
            u: the loop's input at ``t``.
            forecast_mean: ``(k, n)`` the forecast ŵ the loop acted on (its first row is drawn).
        """
        app, t = self.app, s.t
        uc = np.asarray(self._shadow.act(s.xc, self._zero_forecast), dtype=np.float64)
        w = s.episode.w[t]
        x_next = app.step(s.x, u, w)
        xc_next = app.step(s.xc, uc, w)
        t1 = t + 1
        ended = t1 >= app.T
        cost = s.cost + app.stage_cost(s.x, u) + (float(x_next @ self._P @ x_next) if ended else 0.0)
        cost_c = s.classic_cost + app.stage_cost(s.xc, uc) + (float(xc_next @ self._P @ xc_next) if ended else 0.0)
        forecast = app.push(forecast_mean[0]) if forecast_mean.shape[0] else app.push(np.zeros(app.state_dim))
        return PlantState(
            s.episode,
            t1,
            x_next,
            xc_next,
            cost,
            cost_c,
            (*s.trail, app.position(t1, x_next)),
            (*s.classic_trail, app.position(t1, xc_next)),
            forecast,
            app.push(w),
        )
