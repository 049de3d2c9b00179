"""One day on the plant: the receding-horizon loop of 24 hourly steps, whatever decides ``u``.

:func:`simulate_day` runs a day for a policy ``act(x, t) -> [u, g]`` (and optionally reports each
revealed ``w_t`` to ``observe(t, w_t)``: the closed loop's :meth:`~instructmpc.InstructMPC.observe`).
:func:`fixed_forecast_policy` makes such a policy from fixed scenario probabilities (the
context-free rows and the "perfect reader" references).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from ...envs.energy import RintBattery
from ...loop import Forecast
from .config import HOURS, EnergyConfig
from .controllers import BatteryController

__all__ = ["DayResult", "fixed_forecast_policy", "simulate_day"]


@dataclass
class DayResult:
    """One simulated day of one method (CNY, SoC fraction, kWh).

    Attributes:
        cost: purchases + settlement.
        purchases: grid energy bought over the 24 hours.
        settlement: ``(soc0 - x_24) E_cap p_valley / η``: refilling at night what the day took.
        soc_end: ``x_24``.
        fallbacks: solver fallbacks of the day.
        max_balance_residual: largest energy-balance residual of the plant's steps (kWh).
    """

    cost: float
    purchases: float
    settlement: float
    soc_end: float
    fallbacks: int
    max_balance_residual: float

    def to_json(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_json(cls, d: dict[str, Any]) -> DayResult:
        return cls(**d)


def simulate_day(
    config: EnergyConfig,
    plant: RintBattery,
    pv: NDArray[np.float64],
    load: NDArray[np.float64],
    prices: NDArray[np.float64],
    act: Callable[[NDArray[np.float64], int], ArrayLike],
    observe: Callable[[int, NDArray[np.float64]], None] | None = None,
    controller: BatteryController | None = None,
) -> DayResult:
    """Run one day from SoC ``config.soc0``.

    Args:
        config: soc0, capacity, tariff, η.
        plant: the Rint battery.
        pv, load: ``(24,)`` kWh of the day's hours.
        prices: ``(>= 24,)`` price per kWh of the day's hours.
        act: ``act(x (1,), t) -> [u, g]`` for hour ``t``.
        observe: called with ``(t, w_t (1,))`` after hour ``t``, ``w_t = (PV_t - load_t) / E_cap``.
        controller: whose ``fallbacks`` counter is read (solver fallbacks of the day).
    """
    cap = config.battery.capacity_kwh
    x = config.soc0
    purchases, resid = 0.0, 0.0
    fb0 = controller.fallbacks if controller is not None else 0
    if controller is not None:
        controller.reset()
    for t in range(HOURS):
        u = np.asarray(act(np.array([x]), t), dtype=np.float64)
        x, flows = plant.step(x, float(u[0]), float(u[1]), float(pv[t]), float(load[t]), float(prices[t]))
        purchases += flows.cost
        resid = max(resid, abs(flows.balance_residual()))
        if observe is not None:
            observe(t, np.array([(pv[t] - load[t]) / cap]))
    valley = config.tariff.flat * config.tariff.valley_ratio
    settlement = (config.soc0 - x) * cap * valley / config.controller_efficiency
    fb = (controller.fallbacks - fb0) if controller is not None else 0
    return DayResult(purchases + settlement, purchases, settlement, x, int(fb), resid)


def fixed_forecast_policy(
    controller: BatteryController,
    trajectories: ArrayLike,
    probabilities: ArrayLike,
    names: tuple[str, ...] | None = None,
) -> Callable[[NDArray[np.float64], int], NDArray[np.float64]]:
    """A policy that hands ``controller`` the same scenario forecast at every hour.

    Args:
        controller: a battery controller (``.act(x, forecast)``).
        trajectories: ``(S, >= 24 + h - 1)`` scenario trajectories of the day (SoC units; today
            then tomorrow), sliced to ``t .. t + h - 1`` at hour ``t``.
        probabilities: ``(S,)`` scenario weights (one-hot for the references).
        names: scenario names (default ``s0, s1, ...``).
    """
    W = np.atleast_2d(np.asarray(trajectories, dtype=np.float64))
    p = np.asarray(probabilities, dtype=np.float64)
    p = p / p.sum()
    h = controller.horizon
    nm = names or tuple(f"s{i}" for i in range(len(W)))

    def act(x: NDArray[np.float64], t: int) -> NDArray[np.float64]:
        Wt = W[:, t : t + h, None]
        return controller.act(x, Forecast(nm, p, Wt, np.einsum("s,skn->kn", p, Wt), t, ""))

    return act
