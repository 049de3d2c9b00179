"""``instructmpc/BuildingEnergy-v0``: the building battery + PV application as a Gymnasium environment.

An episode is a run of ``days`` consecutive experiment days (default 30) of the energy
experiment's record (:class:`~instructmpc.experiments.energy.Experiment`: the real NSRDB PV of
Golden, CO, the seeded loads, events and daily contexts, the chronological scenarios), 24 hourly
steps each, on the nonlinear :class:`~instructmpc.envs.energy.RintBattery`. With the default
configuration every day of the record from the burn-in on (2011-01-31 .. 2013-12-30) is an
experiment day, so the days of an episode follow each other in the calendar.

Units and shapes (``docs/energy.md``; SoC is a fraction of the 20 kWh capacity):

- observation ``{"soc": (1,) in [0, 1], "hour": int 0..23, "prices": (h,) CNY/kWh of hours
  hour .. hour + h - 1 (the daily tariff repeats), "context": str}``; ``context`` is the day's
  text (weather forecast, load event, sometimes a news item).
- action (``action="u_g"``, the default) ``(2,) float64`` in ``[0, 1]²``: ``[u, g]`` = the
  grid-charging rate of the battery (1 = ``max_grid_charge_kw``) and the grid-serve (SoC units
  per hour: load bought from the grid directly, 1 = 20 kWh); the plant clips ``g`` to the hour's
  actual deficit, buys what the battery cannot give (empty, or at its discharge limit) and spills
  what it cannot take, as in :func:`~instructmpc.experiments.energy.simulate.simulate_day`.
  ``action="u"``: ``(1,)`` in ``[0, 1]``, the battery's grid-charging rate alone; ``g = 0``, so
  the battery serves every deficit it can and the plant's deficit recourse buys the rest. Finite
  values outside the box are clipped (:func:`~instructmpc.gym.spaces.check_action`).
- reward ``-`` the hour's grid purchases (CNY); the settlement ``(soc0 - x) E_cap p_valley / η``
  (refilling at night what was taken) ends the episode (``carry_soc=True``: the SoC carries over
  from day to day) or every day (``carry_soc=False``: each day restarts at ``soc0``, the
  runner's protocol), so an episode's rewards sum to minus the runner's cost of its days.
- ``info``: ``trajectories`` (the next step's scenario trajectories from the days before this
  one only, as ``loop.act(..., trajectories=...)`` takes them), and after a step ``w`` ``(1,)``
  (``(PV - load) / E_cap`` of the hour, revealed now), ``components`` (its PV and load parts,
  for ``loop.observe(w, components=...)``), ``flows`` (kWh of the hour), ``day``, ``date``,
  ``hour``, ``day_end``, ``clipped``, ``settlement`` when one was charged.
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Sequence
from typing import Any, Literal

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from numpy.typing import NDArray

from ..errors import InvalidArgumentError, check_bool, check_int
from ..experiments.energy.config import HOURS, EnergyConfig
from ..experiments.energy.runner import Experiment
from .spaces import check_action, clean_context, context_space

__all__ = ["ACTIONS", "ALL_DAYS", "BuildingEnergyEnv", "EnergyAction", "experiment"]

#: Experiment days when every day of the 1,096-day record after the 30 burn-in days is one (the
#: last day is never one: the horizon reaches into the next day).
ALL_DAYS = 1096 - 1 - 30
_OPTIONS = frozenset({"episode", "start", "contexts"})
EnergyAction = Literal["u_g", "u"]
#: The action layouts: ``"u_g"`` = ``[u, g]`` (the runner's controllers' inputs), ``"u"`` = ``[u]``.
ACTIONS: tuple[str, ...] = ("u_g", "u")


@functools.lru_cache(maxsize=4)
def experiment(config: EnergyConfig) -> Experiment:
    """The runner's :class:`~instructmpc.experiments.energy.Experiment` of ``config`` (its data
    built once per process: pvlib on 1,096 days takes a few seconds; four configurations are kept)."""
    from ..experiments.energy.data import build_data

    return Experiment(config, build_data(config))


class BuildingEnergyEnv(gym.Env[dict[str, Any], NDArray[np.float64]]):
    """The building's battery, hour by hour, with the day's context.

    Args:
        config: the energy experiment's settings (default ``EnergyConfig(days=ALL_DAYS)``: every
            day an experiment day); ``seed`` is the default seed, ``horizon`` the length of the
            price window, ``soc0``, the battery, tariff and η as in the runner.
        days: experiment days per episode.
        carry_soc: ``True``: the SoC carries over from one day to the next and the settlement ends
            the episode; ``False``: each day starts at ``soc0`` and ends with its own settlement
            (the runner's protocol: the rewards of a day sum to minus its ``DayResult.cost``).
        action: ``"u_g"`` (default): ``[u, g]``, battery grid-charging and grid-serve, the inputs
            the runner's MPC plans (so only this layout reproduces its costs); ``"u"``: ``[u]``,
            the battery alone, ``g = 0`` (what the battery cannot give, the plant's deficit
            recourse buys at the hour's price).

    ``reset(seed=None, options=None)``: a ``seed`` is the energy experiment's seed (loads,
    events, contexts: ``dataclasses.replace(config, seed=seed)``; a new seed builds its data
    once, a few seconds); without one the previous seed stays (first: ``config.seed``). Options
    (all optional):

    - ``"episode"``: ``e`` in ``0 .. episodes - 1``: experiment days ``e·days .. (e+1)·days - 1``
      in calendar order (default: the one after the previous episode, wrapping around; 0 after
      a seeded reset);
    - ``"start"``: an ISO date ``"YYYY-MM-DD"``: the episode starts at the first experiment day on
      or after it (instead of ``"episode"``);
    - ``"contexts"``: ``days`` strings that replace the days' contexts.
    """

    metadata: dict[str, Any] = {"render_modes": []}  # noqa: RUF012  (gymnasium's class attribute)

    def __init__(
        self,
        config: EnergyConfig | None = None,
        days: int = 30,
        carry_soc: bool = True,
        action: EnergyAction = "u_g",
    ) -> None:
        cfg = EnergyConfig(days=ALL_DAYS) if config is None else config
        if not isinstance(cfg, EnergyConfig):
            raise InvalidArgumentError("config", f"expected an EnergyConfig, got {type(cfg).__name__}")
        check_int("days", days, maximum=cfg.days)
        self.days = int(days)
        self.carry_soc = check_bool("carry_soc", carry_soc)
        self.config = cfg
        tariff = cfg.tariff.hourly()
        self._prices = np.tile(tariff, 3)[: HOURS + cfg.horizon]  # = controllers.day_prices(config)
        if action not in ACTIONS:
            raise InvalidArgumentError("action", f"must be one of {list(ACTIONS)}, got {action!r}")
        self.action: EnergyAction = action
        self._box = spaces.Box(0.0, 1.0, shape=(2 if action == "u_g" else 1,), dtype=np.float64)
        self.action_space = self._box
        self.observation_space = spaces.Dict(
            {
                "soc": spaces.Box(0.0, 1.0, shape=(1,), dtype=np.float64),
                "hour": spaces.Discrete(HOURS),
                "prices": spaces.Box(0.0, float(tariff.max()), shape=(cfg.horizon,), dtype=np.float64),
                "context": context_space(),
            }
        )
        self._seed = cfg.seed
        self._next_episode = 0
        self._exp: Experiment | None = None
        self._days: list[int] = []
        self._contexts: list[str] = []
        self._d = self._hour = 0
        self._soc = cfg.soc0

    # -- what the episode runs on (privileged: the oracle baseline and tests) -----------------
    @property
    def experiment(self) -> Experiment:
        """The runner's experiment of the current seed (data, chronological scenarios, plant)."""
        if self._exp is None:
            raise InvalidArgumentError(None, "no episode yet: call reset()")
        return self._exp

    @property
    def episode_days(self) -> list[int]:
        """The current episode's day numbers in the record (a copy)."""
        return list(self._days)

    @property
    def episodes(self) -> int:
        """Episodes of ``days`` experiment days (needs the data: builds it for the current seed)."""
        return len(self._experiment_of(self._seed).days) // self.days

    def _experiment_of(self, seed: int) -> Experiment:
        cfg = self.config if seed == self.config.seed else dataclasses.replace(self.config, seed=seed)
        return experiment(cfg)

    # -- the Gymnasium API ---------------------------------------------------------------------
    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[dict[str, Any], dict[str, Any]]:
        """Start an episode; see the class docstring.

        Raises:
            InvalidArgumentError: an unknown option, an episode out of range, a start that is not
                an ISO date or leaves fewer than ``days`` experiment days, contexts that are not
                ``days`` strings.
        """
        super().reset(seed=seed)
        opts = {} if options is None else options
        if not isinstance(opts, dict) or set(opts) - _OPTIONS or {"episode", "start"} <= set(opts):
            raise InvalidArgumentError(
                "options", f"expected a dict with keys among {sorted(_OPTIONS)} ('episode' or 'start'), got {opts!r}"
            )
        if seed is not None:
            self._seed = int(seed)
            self._next_episode = 0
        exp = self._experiment_of(self._seed)
        all_days = exp.days
        n = len(all_days) // self.days
        e: int | None
        if "start" in opts:
            i0 = self._start_index(exp, opts["start"])
            e, nxt = None, i0 // self.days + 1
        else:
            e = check_int("options['episode']", opts.get("episode", self._next_episode % n), minimum=0, maximum=n - 1)
            assert e is not None
            i0, nxt = e * self.days, e + 1
        days = all_days[i0 : i0 + self.days]
        contexts = [exp.data.contexts[d].text for d in days]
        if "contexts" in opts:
            given = opts["contexts"]
            if isinstance(given, str) or not isinstance(given, Sequence) or len(given) != self.days:
                raise InvalidArgumentError("options['contexts']", f"expected a sequence of {self.days} str")
            contexts = list(given)
        self._contexts = [clean_context(c, "options['contexts']") for c in contexts]
        self._exp, self._days, self._next_episode = exp, days, nxt
        self._d, self._hour, self._soc = 0, 0, self.config.soc0
        info: dict[str, Any] = {
            "seed": self._seed,
            "episode": e,  # None for an episode given by its start date
            "first": i0,  # index of the first day in the experiment's day order
            "days": list(days),
            "dates": [exp.data.dates[d] for d in days],
            "trajectories": exp.scenarios.step_trajectories(days[0], 0),
        }
        return self._obs(), info

    def _start_index(self, exp: Experiment, start: Any) -> int:
        dates = [exp.data.dates[d] for d in exp.days]  # ISO strings sort as dates
        if not isinstance(start, str) or len(start) != 10 or start[4] != "-" or start[7] != "-":
            raise InvalidArgumentError("options['start']", f"expected an ISO date 'YYYY-MM-DD', got {start!r}")
        i0 = int(np.searchsorted(np.array(dates), start))
        if i0 + self.days > len(dates):
            raise InvalidArgumentError(
                "options['start']",
                f"fewer than {self.days} experiment days from {start} (the last is {dates[-1]})",
            )
        return i0

    def step(self, action: Any) -> tuple[dict[str, Any], float, bool, bool, dict[str, Any]]:
        """One hour: the plant step, the purchases as reward, the day's or episode's settlement.

        Raises:
            InvalidArgumentError: before :meth:`reset` or after the episode's last hour; an action
                that is not real numbers.
            ShapeError, NonFiniteError: an action not of the space's shape (``(2,)``, or ``(1,)``
                with ``action="u"``), or NaN/inf in it.
        """
        exp = self._exp
        if exp is None or self._d >= len(self._days):
            raise InvalidArgumentError(None, "step() needs a running episode: call reset()")
        a, clipped = check_action(action, self._box)
        day, h, data = self._days[self._d], self._hour, exp.data
        pv, load = float(data.pv[day, h]), float(data.load[day, h])
        g = float(a[1]) if self.action == "u_g" else 0.0  # "u": no grid-serve, the deficit recourse buys
        x, flows = exp.plant.step(self._soc, float(a[0]), g, pv, load, float(self._prices[h]))
        reward = -flows.cost
        info: dict[str, Any] = {
            "w": np.array([(data.pv[day, h] - data.load[day, h]) / self.config.battery.capacity_kwh]),
            "components": exp.scenarios.components(day, h),
            "flows": dataclasses.asdict(flows),
            "day": day,
            "date": data.dates[day],
            "hour": h,
            "day_end": h == HOURS - 1,
            "clipped": clipped,
        }
        self._soc, self._hour = x, h + 1
        if info["day_end"]:
            last = self._d == len(self._days) - 1
            if not self.carry_soc or last:
                info["settlement"] = self._settlement(x)
                reward -= info["settlement"]
            if not self.carry_soc:
                self._soc = self.config.soc0
            self._d, self._hour = self._d + 1, 0
        terminated = self._d == len(self._days)
        if not terminated:
            info["trajectories"] = exp.scenarios.step_trajectories(self._days[self._d], self._hour)
        return self._obs(), reward, terminated, False, info

    def _settlement(self, x: float) -> float:
        """``(soc0 - x) E_cap p_valley / η`` (CNY), in ``simulate_day``'s order of operations."""
        c = self.config
        valley = c.tariff.flat * c.tariff.valley_ratio
        return (c.soc0 - x) * c.battery.capacity_kwh * valley / c.controller_efficiency

    def _obs(self) -> dict[str, Any]:
        d = min(self._d, len(self._days) - 1)  # after the last hour the last day's context stays
        h = self._hour
        return {
            "soc": np.array([self._soc]),
            "hour": h,
            "prices": self._prices[h : h + self.config.horizon].copy(),
            "context": self._contexts[d],
        }
