"""The battery controllers the closed loop drives (``.horizon`` and ``.act(x, forecast)``).

Both wrap one :class:`~instructmpc.BatteryMpc` and their own price schedule (hourly prices over
today and tomorrow, indexed by ``forecast.t``, the hour of the day). ``act`` returns the input
vector ``[u, g]``: the grid-charging rate in [0, 1] and the grid-serve in SoC units (the plant
clips it to the actual deficit).

- :class:`CertaintyEquivalentBattery`: the paper's controller, ``BatteryMpc.solve`` on the
  forecast's mean ``ŵ = Σ_s p_s w^s``.
- :class:`ScenarioBattery`: ``BatteryMpc.solve_scenarios`` on the scenario trajectories with the
  L2D probabilities as weights (two-stage: one shared first charging decision, per-scenario
  recourse). The applied grid-serve is the probability-weighted recourse (``"mean"``) or the
  largest one of a positive-weight scenario (``"max"``).
"""

from __future__ import annotations

import abc
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from ..._core import BatteryMpc
from ...l2d.errors import InvalidArgumentError
from ...loop import Forecast
from .config import HOURS, EnergyConfig

__all__ = ["BatteryController", "CertaintyEquivalentBattery", "ScenarioBattery", "day_prices", "make_mpc"]


def make_mpc(config: EnergyConfig) -> BatteryMpc:
    """The experiment's ``BatteryMpc`` (h = ``config.horizon``, the plant's capacity and power)."""
    b = config.battery
    return BatteryMpc(
        horizon=config.horizon,
        capacity_kwh=b.capacity_kwh,
        max_power_kw=b.max_grid_charge_kw,
        dt_h=1.0,
        efficiency=config.controller_efficiency,
        spill_penalty=config.spill_penalty,
        regularization=config.regularization,
    )


class BatteryController(abc.ABC):
    """Common part: the MPC, the price schedule, counters.

    Args:
        mpc: the battery QP (its horizon is the controller's).
        prices: ``(>= t_max + h,)`` price per kWh of each hour from the start of the episode
            (today and tomorrow: 48 values for a day of 24 steps and h = 24).
    """

    def __init__(self, mpc: BatteryMpc, prices: ArrayLike) -> None:
        self.mpc = mpc
        self.horizon: int = int(mpc.horizon)
        p = np.asarray(prices, dtype=np.float64)
        if p.ndim != 1 or p.shape[0] < self.horizon or not np.all(np.isfinite(p)):
            raise InvalidArgumentError("prices", f"expected a finite 1-D schedule of >= {self.horizon} hours")
        self.prices = p
        self.fallbacks = 0
        self.solves = 0

    def reset(self) -> None:
        """Start of a day: forget the previous plan (the QP's warm fallback)."""
        self.mpc.reset()

    def prices_at(self, t: int) -> NDArray[np.float64]:
        """``(h,)`` prices of hours ``t .. t + h - 1``."""
        if t < 0 or t + self.horizon > len(self.prices):
            raise InvalidArgumentError(
                "forecast", f"step t = {t} is past the price schedule ({len(self.prices)} hours)"
            )
        return self.prices[t : t + self.horizon]

    def _check(self, forecast: Forecast) -> None:
        if forecast.horizon != self.horizon or forecast.trajectories.shape[2] != 1:
            raise InvalidArgumentError(
                "forecast", f"expected trajectories (S, {self.horizon}, 1), got {forecast.trajectories.shape}"
            )

    @abc.abstractmethod
    def act(self, x: Any, forecast: Forecast) -> NDArray[np.float64]:
        """``[u, g]``: battery power and grid-served load of hour ``forecast.t``."""


class CertaintyEquivalentBattery(BatteryController):
    """The paper's controller: ``BatteryMpc.solve(x, forecast.mean, prices)``; returns ``[u0, g0]``."""

    def act(self, x: Any, forecast: Forecast) -> NDArray[np.float64]:
        """``[u, g]`` for SoC ``x[0]`` (fraction) and the forecast of hour ``forecast.t``."""
        self._check(forecast)
        plan = self.mpc.solve(float(np.asarray(x)[0]), forecast.mean[:, 0], self.prices_at(forecast.t))
        self.solves += 1
        self.fallbacks += bool(plan.is_fallback)
        return np.array([float(plan.u[0]), float(plan.grid_serve[0])])


class ScenarioBattery(BatteryController):
    """Scenario-weighted: ``BatteryMpc.solve_scenarios(x, W, p, prices)``; returns ``[u0, g0]``.

    Args:
        mpc, prices: as :class:`BatteryController`.
        grid_serve: ``"mean"`` applies ``Σ_s p_s g^s_0``, ``"max"`` the largest ``g^s_0`` of a
            positive-weight scenario.
    """

    def __init__(self, mpc: BatteryMpc, prices: ArrayLike, grid_serve: str = "mean") -> None:
        super().__init__(mpc, prices)
        if grid_serve not in ("mean", "max"):
            raise InvalidArgumentError("grid_serve", f"must be 'mean' or 'max', got {grid_serve!r}")
        self.grid_serve = grid_serve

    def act(self, x: Any, forecast: Forecast) -> NDArray[np.float64]:
        """``[u0, g0]`` of the two-stage plan for SoC ``x[0]`` and the forecast of hour ``forecast.t``."""
        self._check(forecast)
        plan = self.mpc.solve_scenarios(
            float(np.asarray(x)[0]), forecast.trajectories[:, :, 0], forecast.probabilities, self.prices_at(forecast.t)
        )
        self.solves += 1
        self.fallbacks += bool(plan.is_fallback)
        g0 = np.asarray(plan.grid_serve)[:, 0]
        w = np.asarray(plan.weights)
        g = float(w @ g0) if self.grid_serve == "mean" else float(g0[w > 0].max())
        return np.array([float(plan.u0), g])


def day_prices(config: EnergyConfig) -> NDArray[np.float64]:
    """``(48,)`` today's and tomorrow's hourly prices (the tariff repeats daily)."""
    return np.tile(config.tariff.hourly(), 3)[: HOURS + config.horizon]
