"""Data of the energy experiment: the real record, loads, contexts, and chronological scenarios.

:func:`build_data` turns the NSRDB record into hourly PV, samples the loads and events, picks the
experiment days (run in calendar order) and writes each day's context. :class:`ChronoScenarios`
estimates the scenario trajectories of day ``d`` from the days *before* ``d`` only (an expanding
window: every past day within ±``season_window`` days of the year), so no scenario uses the
future; its :meth:`~ChronoScenarios.step_trajectories` gives the per-hour windows the closed loop
needs.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from ...envs.energy import hourly_days, load_weather, pv_power, sample_load
from ...l2d.errors import InvalidArgumentError
from .config import EVENT_PROBS, HOURS, EnergyConfig
from .contexts import EVENT_NAMES, WEATHER, DayContext, make_context, weather_class

__all__ = ["ChronoScenarios", "DayScenarios", "EnergyData", "build_data"]


@dataclass
class EnergyData:
    """All days of the NSRDB record (index = day number since 2011-01-01; ``D`` = 1096).

    Attributes:
        pv, load: ``(D, 24)`` kWh per hour.
        clearness: ``(D,)`` daily GHI / clear-sky GHI.
        weather: ``D`` weather classes of the real clearness.
        events: ``D`` load events.
        doy: ``(D,)`` day of the year, 0..365.
        dates: ``D`` ISO dates.
        test_days: ``(days,)`` the experiment days, ascending (calendar order).
        contexts: experiment day -> its context.
    """

    pv: NDArray[np.float64]
    load: NDArray[np.float64]
    clearness: NDArray[np.float64]
    weather: list[str]
    events: list[str]
    doy: NDArray[np.int64]
    dates: list[str]
    test_days: NDArray[np.int64]
    contexts: dict[int, DayContext]

    def copy(self) -> EnergyData:
        """A deep copy (arrays and lists), e.g. to perturb some days in a test."""
        return EnergyData(
            self.pv.copy(), self.load.copy(), self.clearness.copy(), list(self.weather), list(self.events),
            self.doy.copy(), list(self.dates), self.test_days.copy(), dict(self.contexts),
        )  # fmt: skip


def build_data(config: EnergyConfig) -> EnergyData:
    """Weather -> PV, loads, events, experiment days and contexts, all seeded by ``config.seed``.

    Experiment days are ``config.days`` distinct days drawn from ``burn_in_days .. D-2`` (the
    next day, which the horizon reaches into, exists), sorted into calendar order.
    """
    weather = load_weather()
    pv = hourly_days(pv_power(weather, config.pv))
    ghi, ghi_cs = hourly_days(weather["ghi"]), hourly_days(weather["ghi_clear"])
    clearness = ghi.sum(1) / np.maximum(ghi_cs.sum(1), 1e-9)
    n = pv.shape[0]
    hi = n - 1 - config.burn_in_days
    if not 1 <= config.days <= hi:
        raise InvalidArgumentError("days", f"must lie in [1, {hi}], got {config.days}")
    rng = np.random.default_rng(config.seed)
    names, probs = list(EVENT_PROBS), np.array(list(EVENT_PROBS.values()))
    events = [names[int(i)] for i in rng.choice(np.arange(len(names)), size=n, p=probs)]
    load = np.stack([sample_load(rng, e) for e in events])
    pool = np.arange(config.burn_in_days, n - 1)
    test = np.sort(rng.choice(pool, config.days, replace=False)).astype(np.int64)
    day0 = weather.index[0].normalize()
    dates = [(day0 + np.timedelta64(d, "D")).date().isoformat() for d in range(n)]
    doy = np.array([(day0 + np.timedelta64(d, "D")).day_of_year - 1 for d in range(n)], dtype=np.int64)
    ctx_rng = np.random.default_rng(config.seed + 1)
    contexts = {int(d): make_context(ctx_rng, float(clearness[d]), events[d], config.forecast_error) for d in test}
    return EnergyData(
        pv, load, clearness, [weather_class(float(k)) for k in clearness], events, doy, dates, test, contexts
    )


@dataclass(frozen=True)
class DayScenarios:
    """Scenario estimates for one day, from the days before it (kWh per hour unless noted).

    Attributes:
        pv_by_weather: ``(3, 24)`` mean PV of the past days of each weather class (WEATHER order).
        load_by_event: ``(4, 24)`` mean load of the past days with each event (EVENT_NAMES order).
        pv_mean, load_mean: ``(24,)`` context-free seasonal means.
        tomorrow: ``(24,)`` the next day's context-free ``w`` in SoC units (no context for it yet).
        past_days: how many past days the estimates could use (the expanding window's size).
        newest_day: the latest day index that entered any estimate (``< day``).
    """

    pv_by_weather: NDArray[np.float64]
    load_by_event: NDArray[np.float64]
    pv_mean: NDArray[np.float64]
    load_mean: NDArray[np.float64]
    tomorrow: NDArray[np.float64]
    past_days: int
    newest_day: int


class ChronoScenarios:
    """Chronological scenario trajectories: day ``d`` uses only days ``< d`` of ``data``.

    Args:
        data: the record (read at call time: perturbing days ``>= d`` cannot change day ``d``).
        config: ``season_window``, ``min_class_days``, the battery capacity and the horizon.
    """

    def __init__(self, data: EnergyData, config: EnergyConfig) -> None:
        self.data, self.config = data, config
        self.cap = float(config.battery.capacity_kwh)
        self._cache: dict[int, DayScenarios] = {}

    def _seasonal(self, past: NDArray[np.int64], doy: int, width: int) -> NDArray[np.int64]:
        dist = np.abs(self.data.doy[past] - doy)
        dist = np.minimum(dist, 365 - dist)
        return past[dist <= width]

    def day(self, day: int) -> DayScenarios:
        """The estimates for ``day`` from days ``0 .. day-1`` (cached per day).

        Raises:
            InvalidArgumentError: ``day`` has no past day of some weather class or event.
        """
        if day in self._cache:
            return self._cache[day]
        d, cfg = self.data, self.config
        past = np.arange(day, dtype=np.int64)
        if len(past) == 0:
            raise InvalidArgumentError("day", "day 0 has no past to estimate scenarios from")
        weather = np.array(d.weather, dtype=object)
        events = np.array(d.events, dtype=object)
        season = self._seasonal(past, int(d.doy[day]), cfg.season_window)
        if len(season) == 0:
            season = past
        pv_w = []
        for w in WEATHER:
            width = cfg.season_window
            sel = season[weather[season] == w]
            while len(sel) < cfg.min_class_days and width < 183:  # rare class: widen the window
                width += 15
                cand = self._seasonal(past, int(d.doy[day]), width)
                sel = cand[weather[cand] == w]
            if len(sel) == 0:
                raise InvalidArgumentError("day", f"day {day} has no past day of weather class {w!r}")
            pv_w.append(d.pv[sel].mean(0))
        load_e = []
        for e in EVENT_NAMES:
            sel = past[events[past] == e]
            if len(sel) == 0:
                raise InvalidArgumentError("day", f"day {day} has no past day with event {e!r}")
            load_e.append(d.load[sel].mean(0))
        load_mean = d.load[past].mean(0)
        nxt = self._seasonal(past, int(d.doy[min(day + 1, len(d.doy) - 1)]), cfg.season_window)
        if len(nxt) == 0:
            nxt = past
        tomorrow = (d.pv[nxt].mean(0) - load_mean) / self.cap
        out = DayScenarios(
            np.stack(pv_w), np.stack(load_e), d.pv[season].mean(0), load_mean, tomorrow, len(past), int(past[-1])
        )
        self._cache[day] = out
        return out

    # -- trajectories in SoC units ----------------------------------------------------------
    def joint_day(self, day: int) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """``(12, 48)`` joint scenario trajectories (SCENARIO_NAMES order: today per scenario, then
        tomorrow's prior) and the ``(48,)`` context-free prior, SoC units."""
        s = self.day(day)
        today = (s.pv_by_weather[:, None, :] - s.load_by_event[None, :, :]).reshape(-1, HOURS) / self.cap
        traj = np.concatenate([today, np.broadcast_to(s.tomorrow, today.shape)], axis=1)
        prior = np.r_[(s.pv_mean - s.load_mean) / self.cap, s.tomorrow]
        return traj, prior

    def module_day(self, day: int) -> dict[str, NDArray[np.float64]]:
        """48-hour per-module trajectories for the loop's :class:`~instructmpc.JointL2D`
        (SoC units): ``weather`` ``(3, 48)`` = PV of the class minus the mean load, ``event``
        ``(4, 48)`` = mean PV minus the event's load, ``baseline`` ``(48,)`` = mean PV minus mean
        load; hours 24..47 are tomorrow's prior in every row. Joint = baseline + Σ (module -
        baseline) = PV_c - load_e."""
        s = self.day(day)
        cap = self.cap
        tom = s.tomorrow
        weather = np.stack([np.r_[(p - s.load_mean) / cap, tom] for p in s.pv_by_weather])
        event = np.stack([np.r_[(s.pv_mean - ld) / cap, tom] for ld in s.load_by_event])
        baseline = np.r_[(s.pv_mean - s.load_mean) / cap, tom]
        return {"weather": weather, "event": event, "baseline": baseline}

    def step_trajectories(self, day: int, hour: int) -> dict[str, Any]:
        """The loop's ``act(..., trajectories=...)`` at ``hour`` of ``day``: every array sliced
        to hours ``hour .. hour + horizon - 1`` and given a trailing axis ``n = 1``:
        ``{"weather": (3, h, 1), "event": (4, h, 1), "baseline": (h, 1)}``."""
        h = self.config.horizon
        m = self.module_day(day)
        return {
            "weather": m["weather"][:, hour : hour + h, None],
            "event": m["event"][:, hour : hour + h, None],
            "baseline": m["baseline"][hour : hour + h, None],
        }

    def components(self, day: int, hour: int) -> dict[str, NDArray[np.float64]]:
        """What each module predicts of hour ``hour``'s revealed ``w`` (SoC units, shape ``(1,)``):
        the weather module the real PV minus the mean load, the event module the mean PV minus the
        real load (PV and load are metered separately)."""
        s, d = self.day(day), self.data
        return {
            "weather": np.array([(d.pv[day, hour] - s.load_mean[hour]) / self.cap]),
            "event": np.array([(s.pv_mean[hour] - d.load[day, hour]) / self.cap]),
        }

    def true_w(self, day: int) -> NDArray[np.float64]:
        """``(48,)`` the real ``w`` of ``day`` and the next day (SoC units): the oracle."""
        d = self.data
        return np.r_[d.pv[day] - d.load[day], d.pv[day + 1] - d.load[day + 1]] / self.cap
