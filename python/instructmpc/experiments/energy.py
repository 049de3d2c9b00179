"""The paper's Application 2: building energy management over 500 real Golden, CO days.

Every method runs the same receding-horizon :class:`~instructmpc.BatteryMpc` (h = 24 hourly
steps, reaching into the next day) on the same nonlinear Rint plant, the same PV (pvlib on the
real NSRDB record) and the same sampled loads; they differ only in the predictions ``ŵ``:

- ``classic``: ``ŵ = 0`` (the paper's classic MPC; it never sees a deficit coming, so it never
  grid-charges or grid-serves);
- ``prior`` (extra baseline, not in the paper): the historical-average ``ŵ`` of the season,
  without context;
- ``zero_shot``: ``ŵ = Σ_s p(s|c) w^s`` with ``p`` from the un-tuned language model;
- ``instructmpc``: the same, but closed loop: after each day the revealed ``w`` ranks the
  scenarios, the preference pairs go to a store, and at 500 pairs the model is fine-tuned with
  DPO (one round); later days use the fine-tuned model;
- ``oracle``: the true ``w`` over the whole horizon.

Scenario trajectories ``w^s`` (SoC units) come from history (the 596 NSRDB days not sampled for
the experiment): for weather class ``c`` the mean hourly PV of history days of that class within
±30 days of the year, minus the mean load of history days with event ``e``. Hours past the day's
end use the season's context-free historical average (there is no context for tomorrow yet).

A day starts at SoC 0.5 and its cost is the grid purchases over 24 h plus the settlement of the
SoC difference at the valley price: ``(0.5 - x_24) E_cap p_valley / η`` (so leaving the battery
empty is not free). Outputs (``results/energy``): ``summary.csv``, ``daily_costs.csv``,
``daily_costs.png`` (500 days), ``daily_costs_zoom.png`` (40 days), ``run.json``.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from .._core import BatteryMpc
from ..envs.energy import (
    EVENTS,
    PvSystemConfig,
    RintBattery,
    RintParams,
    Tariff,
    hourly_days,
    load_weather,
    pv_power,
    sample_load,
)
from .contexts_energy import (
    EVENT_NAMES,
    EVENT_TASK,
    FEW_SHOT_EVENT,
    FEW_SHOT_WEATHER,
    SCENARIO_NAMES,
    WEATHER_TASK,
    WEATHER,
    DayContext,
    make_context,
    scenario_name,
    weather_class,
)

__all__ = [
    "EnergyConfig",
    "EnergyData",
    "DayResult",
    "METHODS",
    "build_data",
    "closed_loop_benchmark",
    "register",
    "replot",
    "run_experiment",
    "simulate_day",
]

METHODS: tuple[str, ...] = ("classic", "prior", "zero_shot", "instructmpc", "oracle")
HOURS = 24
EVENT_PROBS = {"normal": 0.4, "deadline": 0.2, "training": 0.2, "event": 0.2}


@dataclass(frozen=True)
class EnergyConfig:
    """Everything that defines a run (units in docs/energy.md)."""

    days: int = 500
    seed: int = 0
    horizon: int = 24
    soc0: float = 0.5
    controller_efficiency: float = 0.95
    spill_penalty: float = 0.01
    regularization: float = 1e-3
    season_window: int = 30
    forecast_error: float = 0.1
    dpo_threshold: int = 500
    dpo_steps: int = 84  # ~1 epoch over the 500 pairs at batch 6
    dpo_batch: int = 6
    few_shot: bool = False
    dpo_learning_rate: float = 5e-4
    model: str | None = None
    battery: RintParams = field(default_factory=RintParams)
    pv: PvSystemConfig = field(default_factory=PvSystemConfig)
    tariff: Tariff = field(default_factory=Tariff)


@dataclass
class EnergyData:
    """All days of the NSRDB record (index = day number since 2011-01-01)."""

    pv: NDArray[np.float64]          # (D, 24) kWh per hour
    load: NDArray[np.float64]        # (D, 24) kWh per hour
    clearness: NDArray[np.float64]   # (D,)
    weather: list[str]               # (D,) class of the real clearness
    events: list[str]                # (D,)
    doy: NDArray[np.int64]           # (D,) day of year 0..365
    dates: list[str]                 # (D,) ISO dates
    test_days: NDArray[np.int64]     # (days,) sampled experiment days, in experiment order
    history: NDArray[np.int64]       # the other days (scenario source)
    contexts: dict[int, DayContext]  # test day -> its context


def build_data(config: EnergyConfig) -> EnergyData:
    """Weather -> PV, loads, events, test/history split and contexts, all seeded by ``config.seed``."""
    weather = load_weather()
    pv = hourly_days(pv_power(weather, config.pv))
    ghi, ghi_cs = hourly_days(weather["ghi"]), hourly_days(weather["ghi_clear"])
    clearness = ghi.sum(1) / np.maximum(ghi_cs.sum(1), 1e-9)
    n = pv.shape[0]
    rng = np.random.default_rng(config.seed)
    names, probs = list(EVENT_PROBS), np.array(list(EVENT_PROBS.values()))
    events = [names[int(i)] for i in rng.choice(np.arange(len(names)), size=n, p=probs)]
    load = np.stack([sample_load(rng, e) for e in events])
    if not (1 <= config.days <= n - 1 - 100):
        raise ValueError(f"days: must lie in [1, {n - 101}], got {config.days}")
    test = rng.choice(n - 1, config.days, replace=False).astype(np.int64)  # n-1: the next day exists
    history = np.setdiff1d(np.arange(n), test)
    day0 = weather.index[0].normalize()
    dates = [(day0 + np.timedelta64(d, "D")).date().isoformat() for d in range(n)]
    doy = np.array([(day0 + np.timedelta64(d, "D")).day_of_year - 1 for d in range(n)], dtype=np.int64)
    ctx_rng = np.random.default_rng(config.seed + 1)
    contexts = {int(d): make_context(ctx_rng, float(clearness[d]), events[d], config.forecast_error) for d in test}
    return EnergyData(pv, load, clearness, [weather_class(float(k)) for k in clearness], events, doy, dates, test, history, contexts)


class ScenarioLibrary:
    """Seasonal scenario trajectories from history (SoC units), per test day."""

    def __init__(self, data: EnergyData, config: EnergyConfig) -> None:
        self.data, self.config = data, config
        self.cap = config.battery.capacity_kwh
        hist = data.history
        self.load_by_event = {e: data.load[[d for d in hist if data.events[d] == e]].mean(0) for e in EVENT_NAMES}
        self.load_mean = data.load[hist].mean(0)
        self._cache: dict[int, tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]] = {}

    def _season(self, day: int) -> NDArray[np.int64]:
        d = self.data
        dist = np.abs(d.doy[d.history] - d.doy[day])
        dist = np.minimum(dist, 365 - dist)
        return d.history[dist <= self.config.season_window]

    def components(self, day: int) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
        """For test day ``day`` (kWh per hour): PV profile per weather class ``(3, 24)``, load
        profile per event ``(4, 24)``, the season's mean PV ``(24,)`` and tomorrow's
        context-free ``w`` in SoC units ``(24,)``."""
        if day in self._cache:
            return self._cache[day]
        d = self.data
        season = self._season(day)
        pv_by_w = []
        for w in WEATHER:
            sel = [s for s in season if d.weather[s] == w]
            width = self.config.season_window
            while len(sel) < 3 and width < 183:  # widen the window for rare classes
                width += 15
                dist = np.abs(d.doy[d.history] - d.doy[day])
                dist = np.minimum(dist, 365 - dist)
                sel = [s for s in d.history[dist <= width] if d.weather[s] == w]
            pv_by_w.append(d.pv[sel].mean(0))
        nxt = self._season(day + 1)
        tomorrow = (d.pv[nxt].mean(0) - self.load_mean) / self.cap
        out = (np.stack(pv_by_w), np.stack([self.load_by_event[e] for e in EVENT_NAMES]), d.pv[season].mean(0), tomorrow)
        self._cache[day] = out
        return out

    def for_day(self, day: int) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """``(S, 48)`` scenario trajectories in SoC units, ``S`` = 12 in :data:`SCENARIO_NAMES`
        order (today per scenario, then tomorrow's prior), and the ``(48,)`` context-free prior."""
        pv_w, load_e, pv_all, tomorrow = self.components(day)
        traj = np.stack([np.r_[(pv_w[i] - load_e[j]) / self.cap, tomorrow] for i in range(len(WEATHER)) for j in range(len(EVENT_NAMES))])
        prior = np.r_[(pv_all - self.load_mean) / self.cap, tomorrow]
        return traj, prior


@dataclass
class DayResult:
    """One simulated day of one method."""

    cost: float          # purchases + settlement
    purchases: float
    settlement: float
    soc_end: float
    fallbacks: int
    max_balance_residual: float


def simulate_day(mpc: BatteryMpc, plant: RintBattery, pv: NDArray[np.float64], load: NDArray[np.float64],
                 w_hat48: NDArray[np.float64], prices48: NDArray[np.float64], config: EnergyConfig) -> DayResult:
    """Receding horizon over one day: at hour ``t`` the MPC sees ``w_hat48[t:t+h]``.

    ``pv``, ``load`` (24,) kWh of the day; ``w_hat48`` (>= 24 + h - 1,) SoC units; ``prices48``
    likewise. Returns the day's costs (currency)."""
    h = config.horizon
    x = config.soc0
    mpc.reset()
    purchases, fallbacks, resid = 0.0, 0, 0.0
    for t in range(HOURS):
        plan = mpc.solve(x, w_hat48[t:t + h], prices48[t:t + h])
        fallbacks += plan.is_fallback
        x, flows = plant.step(x, float(plan.u[0]), float(plan.grid_serve[0]), float(pv[t]), float(load[t]), float(prices48[t]))
        purchases += flows.cost
        resid = max(resid, abs(flows.balance_residual()))
    valley = config.tariff.flat * config.tariff.valley_ratio
    settlement = (config.soc0 - x) * config.battery.capacity_kwh * valley / config.controller_efficiency
    return DayResult(purchases + settlement, purchases, settlement, x, fallbacks, resid)


def _controller(config: EnergyConfig) -> BatteryMpc:
    b = config.battery
    return BatteryMpc(horizon=config.horizon, capacity_kwh=b.capacity_kwh, max_power_kw=b.max_grid_charge_kw, dt_h=1.0,
                      efficiency=config.controller_efficiency, spill_penalty=config.spill_penalty,
                      regularization=config.regularization)


def _progress(total: int, desc: str, enabled: bool) -> Any:
    try:
        from tqdm import tqdm

        return tqdm(total=total, desc=desc, disable=not enabled, file=sys.stderr, dynamic_ncols=True)
    except ImportError:  # pragma: no cover
        class _Bar:
            def __init__(self) -> None:
                self.n = 0

            def update(self, k: int = 1) -> None:
                self.n += k
                if enabled and (self.n % 20 == 0 or self.n == total):
                    print(f"{desc}: {self.n}/{total}", file=sys.stderr)

            def set_postfix_str(self, s: str) -> None:
                pass

            def close(self) -> None:
                pass

        return _Bar()


class _Runner:
    """Shared state of one experiment run."""

    def __init__(self, config: EnergyConfig, data: EnergyData | None = None) -> None:
        self.config = config
        self.data = data if data is not None else build_data(config)
        self.lib = ScenarioLibrary(self.data, config)
        self.plant = RintBattery(config.battery)
        self.mpc = _controller(config)
        day_prices = config.tariff.hourly()
        self.prices48 = np.r_[day_prices, day_prices]

    def true_w48(self, day: int) -> NDArray[np.float64]:
        d, cap = self.data, self.config.battery.capacity_kwh
        return np.r_[d.pv[day] - d.load[day], d.pv[day + 1] - d.load[day + 1]] / cap

    def run(self, day: int, w_hat48: NDArray[np.float64]) -> DayResult:
        d = self.data
        return simulate_day(self.mpc, self.plant, d.pv[day], d.load[day], w_hat48, self.prices48, self.config)

    def predictions(self, method: str, day: int, probs: NDArray[np.float64] | None = None) -> NDArray[np.float64]:
        traj, prior = self.lib.for_day(day)
        if method == "classic":
            return np.zeros(48)
        if method == "prior":
            return prior
        if method == "oracle":
            return self.true_w48(day)
        assert probs is not None
        return probs @ traj


def closed_loop_benchmark(days: int = 500, seed: int = 0) -> tuple[float, int]:
    """Seconds per method of the 500-day closed loop without the language model (mean of
    classic and oracle, data building excluded), and the number of days."""
    runner = _Runner(EnergyConfig(days=days, seed=seed))
    t0 = time.perf_counter()
    for method in ("classic", "oracle"):
        for day in runner.data.test_days:
            runner.run(int(day), runner.predictions(method, int(day)))
    return (time.perf_counter() - t0) / 2, days


# --------------------------------------------------------------------------------------------
# Language-model methods
# --------------------------------------------------------------------------------------------
def _make_l2d(config: EnergyConfig, runner: _Runner) -> tuple[Any, Any]:
    """The two L2D modules (weather -> PV, news -> load) sharing one language model."""
    from ..l2d import LanguageToDistribution

    pv_w, load_e, pv_all, _ = runner.lib.components(int(runner.data.test_days[0]))
    cap, load_mean = runner.lib.cap, runner.lib.load_mean
    weather = LanguageToDistribution({w: ((pv_w[i] - load_mean) / cap)[:, None] for i, w in enumerate(WEATHER)},
                                     WEATHER_TASK, config.model, examples=FEW_SHOT_WEATHER if config.few_shot else ())
    event = LanguageToDistribution({e: ((pv_all - load_e[j]) / cap)[:, None] for j, e in enumerate(EVENT_NAMES)},
                                   EVENT_TASK, weather.backend, examples=FEW_SHOT_EVENT if config.few_shot else ())
    return weather, event


def _joint(p_weather: NDArray[np.float64], p_event: NDArray[np.float64]) -> NDArray[np.float64]:
    """(B, 12) p(weather) p(event) in SCENARIO_NAMES order."""
    return (p_weather[:, :, None] * p_event[:, None, :]).reshape(len(p_weather), -1)


def _score(weather: Any, event: Any, contexts: Sequence[str], bar: Any = None, chunk: int = 32) -> NDArray[np.float64]:
    """Joint probabilities (B, 12). Module-major order (all contexts through the weather module,
    then the event module), so each module's prompt prefix is encoded once, not per chunk."""
    ctx = list(contexts)
    if not ctx:
        return np.empty((0, len(SCENARIO_NAMES)))
    parts = []
    for module in (weather, event):
        rows = []
        for i in range(0, len(ctx), chunk):
            rows.append(module.probabilities(ctx[i:i + chunk]))
            if bar is not None:
                bar.update(len(ctx[i:i + chunk]) / 2)
        parts.append(np.vstack(rows))
    return _joint(parts[0], parts[1])


def _true_scenario(data: EnergyData, day: int) -> str:
    return scenario_name(data.weather[day], data.events[day])


def run_lm_methods(runner: _Runner, out: Path, progress: bool = True, log: Callable[[str], None] = print) -> dict[str, Any]:
    """zero_shot and instructmpc over the test days. Returns per-method day results and LM stats.

    instructmpc: after each day the revealed PV and load rank the weather and event scenarios
    (distance rule, ``best_vs_rest``: the closest against each other one); pairs from contexts of
    held-out paraphrase families are not stored. When the store reaches ``dpo_threshold`` pairs,
    one DPO round per module fine-tunes the shared model (LoRA); later days use the tuned model.
    With a single round the tuned model does not change afterwards, so the remaining days are
    scored in one batch (the same numbers as scoring them one by one).
    """
    from ..finetune import DpoSettings, PreferenceStore, dpo_round, preference_pairs, save_adapter

    config, data = runner.config, runner.data
    cap = runner.lib.cap
    days = [int(d) for d in data.test_days]
    contexts = [data.contexts[d].text for d in days]
    weather, event = _make_l2d(config, runner)
    t0 = time.perf_counter()
    bar = _progress(len(days), "zero-shot scoring", progress)
    p_zero = _score(weather, event, contexts, bar)
    bar.close()
    score_seconds = time.perf_counter() - t0
    zero = [runner.run(d, runner.predictions("zero_shot", d, p_zero[i])) for i, d in enumerate(days)]

    out.mkdir(parents=True, exist_ok=True)
    stores = {}
    for name in ("weather", "event"):
        path = out / f"preferences_{name}.jsonl"
        if path.exists():
            path.unlink()
        stores[name] = PreferenceStore(path)
    tuned_from = len(days)
    dpo_metrics: list[dict[str, Any]] = []
    for i, d in enumerate(days):
        if data.contexts[d].held_out:
            continue
        pv_w, load_e, _, _ = runner.lib.components(d)
        stores["weather"].append(preference_pairs(contexts[i], (data.pv[d] / cap)[:, None], WEATHER, (pv_w / cap)[:, :, None],
                                                  strategy="best_vs_rest", episode=i))
        stores["event"].append(preference_pairs(contexts[i], (data.load[d] / cap)[:, None], EVENT_NAMES, (load_e / cap)[:, :, None],
                                                strategy="best_vs_rest", episode=i))
        if sum(len(s) for s in stores.values()) >= config.dpo_threshold:
            tuned_from = i + 1
            break
    n_pairs = {k: len(v) for k, v in stores.items()}
    t1 = time.perf_counter()
    if tuned_from < len(days):
        for r, (name, module) in enumerate((("weather", weather), ("event", event)), 1):
            # The CPU budget: dpo_steps optimizer steps in all, split by the modules' pair counts;
            # each module trains on share x batch pairs sampled from its store.
            share = max(1, round(config.dpo_steps * n_pairs[name] / max(1, sum(n_pairs.values()))))
            settings = DpoSettings(learning_rate=config.dpo_learning_rate, max_steps=share, batch_size=config.dpo_batch,
                                   max_pairs=min(n_pairs[name], share * config.dpo_batch), seed=config.seed)
            if progress:
                print(f"DPO round ({name}): {n_pairs[name]} pairs, {share} steps of {config.dpo_batch}", file=sys.stderr)
            m = dpo_round(module, list(stores[name]), settings, round_index=r, pairs_in_store=n_pairs[name])
            dpo_metrics.append({"module": name, **asdict(m)})
            log(f"DPO {name}: {m.steps} steps, {m.seconds:.0f} s, loss {m.loss_first:.3f} -> {m.loss_last:.3f}")
        try:
            save_adapter(weather.backend, out / "adapter", {"pairs": n_pairs, "tuned_after_day_index": tuned_from})
        except Exception as exc:  # noqa: BLE001 - saving is a convenience, not the result
            log(f"adapter not saved: {exc}")
    dpo_seconds = time.perf_counter() - t1
    bar = _progress(len(days) - tuned_from, "instructmpc (tuned) scoring", progress)
    p_inst = p_zero.copy()
    if tuned_from < len(days):
        p_inst[tuned_from:] = _score(weather, event, contexts[tuned_from:], bar)
    bar.close()
    inst = zero[:tuned_from] + [runner.run(d, runner.predictions("instructmpc", d, p_inst[i])) for i, d in enumerate(days) if i >= tuned_from]

    def accuracy(p: NDArray[np.float64], sel: Sequence[int], part: str = "joint") -> float:
        if not sel:
            return float("nan")
        hits = []
        for j in sel:
            guess = SCENARIO_NAMES[int(np.argmax(p[j]))].split()
            true = _true_scenario(data, days[j]).split()
            hits.append(guess == true if part == "joint" else guess[0 if part == "weather" else 1] == true[0 if part == "weather" else 1])
        return float(np.mean(hits))

    after = list(range(tuned_from, len(days)))
    seen = [j for j in after if not data.contexts[days[j]].held_out]
    held = [j for j in after if data.contexts[days[j]].held_out]
    acc = {f"{m}_{fam}_{part}": accuracy(p, sel, part)
           for m, p in (("zero_shot", p_zero), ("instructmpc", p_inst))
           for fam, sel in (("seen", seen), ("held_out", held)) for part in ("joint", "weather", "event")}
    true_idx = np.array([SCENARIO_NAMES.index(_true_scenario(data, d)) for d in days])
    stats = {
        "zero_shot_scoring_seconds": score_seconds,
        "dpo_seconds": dpo_seconds,
        "pairs": n_pairs,
        "dpo": dpo_metrics,
        "tuned_from_day_index": tuned_from,
        "days_after_tuning": len(after),
        "accuracy_after_tuning_days": acc,
        "mean_prob_true_after_tuning": {
            "zero_shot": float(p_zero[after, true_idx[after]].mean()) if after else float("nan"),
            "instructmpc": float(p_inst[after, true_idx[after]].mean()) if after else float("nan"),
        },
    }
    np.savez_compressed(out / "probabilities.npz", zero_shot=p_zero, instructmpc=p_inst, names=np.array(SCENARIO_NAMES),
                        true_index=true_idx)
    return {"zero_shot": zero, "instructmpc": inst, "stats": stats}


# --------------------------------------------------------------------------------------------
# The experiment
# --------------------------------------------------------------------------------------------
def run_experiment(config: EnergyConfig, out: Path, *, with_lm: bool = True, progress: bool = True,
                   log: Callable[[str], None] = print) -> dict[str, Any]:
    """Runs every method over ``config.days`` days and writes the outputs into ``out``."""
    out.mkdir(parents=True, exist_ok=True)
    t_start = time.perf_counter()
    runner = _Runner(config)
    data = runner.data
    days = [int(d) for d in data.test_days]
    results: dict[str, list[DayResult]] = {}
    timings: dict[str, float] = {}
    for method in ("classic", "prior", "oracle"):
        t0 = time.perf_counter()
        bar = _progress(len(days), method, progress)
        res = []
        for d in days:
            res.append(runner.run(d, runner.predictions(method, d)))
            bar.update(1)
        bar.close()
        results[method] = res
        timings[method] = time.perf_counter() - t0
    lm_stats: dict[str, Any] = {}
    if with_lm:
        t0 = time.perf_counter()
        lm = run_lm_methods(runner, out, progress, log)
        results["zero_shot"], results["instructmpc"] = lm["zero_shot"], lm["instructmpc"]
        lm_stats = lm["stats"]
        timings["zero_shot+instructmpc"] = time.perf_counter() - t0
    order = [m for m in METHODS if m in results]
    base = sum(r.cost for r in results["classic"])
    rows = []
    for m in order:
        total = sum(r.cost for r in results[m])
        rows.append({"method": m, "days": len(days), "total_cost": round(total, 4), "reduction_pct": round(100.0 * (base - total) / base, 3)})
    with open(out / "summary.csv", "w", newline="") as fh:
        dw = csv.DictWriter(fh, fieldnames=["method", "days", "total_cost", "reduction_pct"])
        dw.writeheader()
        dw.writerows(rows)
    with open(out / "daily_costs.csv", "w", newline="") as fh:
        wr = csv.writer(fh)
        wr.writerow(["day_index", "date", "weather", "forecast", "event", "family", "held_out", "context"]
                    + [f"{m}_{k}" for m in order for k in ("cost", "purchases", "soc_end")])
        for i, d in enumerate(days):
            c = data.contexts[d]
            wr.writerow([i, data.dates[d], data.weather[d], c.forecast_weather, c.event, c.family, int(c.held_out), c.text]
                        + [v for m in order for v in (round(results[m][i].cost, 5), round(results[m][i].purchases, 5), round(results[m][i].soc_end, 5))])
    _plots(out, order, {m: [r.cost for r in results[m]] for m in order}, int(lm_stats.get("tuned_from_day_index") or 0))
    run = {
        "config": {k: (asdict(v) if hasattr(v, "__dataclass_fields__") else v) for k, v in asdict(config).items()},
        "summary": rows,
        "seconds": timings,
        "total_seconds": time.perf_counter() - t_start,
        "fallbacks": {m: int(sum(r.fallbacks for r in results[m])) for m in order},
        "max_energy_balance_residual_kwh": max(r.max_balance_residual for m in order for r in results[m]),
        "pv_kwh_per_day_mean": float(data.pv[days].sum(1).mean()),
        "load_kwh_per_day_mean": float(data.load[days].sum(1).mean()),
        "weather_counts": {w: sum(data.weather[d] == w for d in days) for w in WEATHER},
        "event_counts": {e: sum(data.events[d] == e for d in days) for e in EVENTS},
        "forecast_accuracy": float(np.mean([data.contexts[d].forecast_weather == data.weather[d] for d in days])),
        "lm": lm_stats,
    }
    (out / "run.json").write_text(json.dumps(run, indent=2, default=float))
    return run


def _plots(out: Path, order: Sequence[str], costs: dict[str, list[float]], zoom_start: int = 0) -> None:
    """``daily_costs.png`` (every day) and ``daily_costs_zoom.png`` (40 days from ``zoom_start``,
    by default the first day after the DPO round)."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:  # pragma: no cover
        return
    colors = {"classic": "tab:gray", "prior": "tab:olive", "zero_shot": "tab:blue", "instructmpc": "tab:red", "oracle": "tab:green"}
    n = len(costs["classic"])
    z0 = min(max(0, zoom_start), max(0, n - 40))
    totals = {m: sum(costs[m]) for m in order}
    for name, rng_days, title in (
        ("daily_costs.png", range(n), f"Daily electricity cost over {n} days"),
        ("daily_costs_zoom.png", range(z0, min(n, z0 + 40)), f"Daily electricity cost, days {z0}-{min(n, z0 + 40) - 1}"),
    ):
        fig, ax = plt.subplots(figsize=(12 if len(rng_days) > 40 else 8, 4))
        for m in order:
            y = [costs[m][i] for i in rng_days]
            label = f"{m} ({totals[m]:.0f} CNY in all)" if name == "daily_costs.png" else m
            ax.plot(list(rng_days), y, label=label, color=colors.get(m), lw=0.7 if len(rng_days) > 40 else 1.4,
                    marker=None if len(rng_days) > 40 else "o", ms=3, alpha=0.85)
        if name == "daily_costs.png" and 0 < zoom_start < n:
            ax.axvline(zoom_start - 0.5, color="k", ls="--", lw=0.8)
            ax.text(zoom_start, ax.get_ylim()[1] * 0.92, " DPO round", fontsize=8)
        ax.set_xlabel("experiment day")
        ax.set_ylabel("cost (CNY / day)")
        ax.set_title(title)
        ax.legend(ncol=3 if name == "daily_costs.png" else len(order), fontsize=8, loc="upper right")
        ax.grid(alpha=0.3)
        fig.tight_layout()
        fig.savefig(out / name, dpi=130)
        plt.close(fig)


def replot(out: Path) -> None:
    """Redraw both plots from ``daily_costs.csv`` and ``run.json`` in ``out``."""
    with open(out / "daily_costs.csv", newline="") as fh:
        rows = list(csv.DictReader(fh))
    order = [m for m in METHODS if f"{m}_cost" in rows[0]]
    costs = {m: [float(r[f"{m}_cost"]) for r in rows] for m in order}
    run = json.loads((out / "run.json").read_text())
    tuned = (run.get("lm") or {}).get("tuned_from_day_index") or 0
    _plots(out, order, costs, int(tuned))


def _run(args: argparse.Namespace) -> int:
    # Quick runs scale the DPO threshold with the number of days (500 pairs at 500 days, the
    # paper); the default step budget is one epoch over the threshold's pairs.
    threshold = args.dpo_threshold if args.dpo_threshold is not None else max(10, round(500 * args.days / 500))
    steps = args.dpo_steps if args.dpo_steps is not None else max(1, math.ceil(threshold / args.dpo_batch))
    config = EnergyConfig(days=args.days, seed=args.seed, model=args.model, dpo_threshold=threshold,
                          dpo_steps=steps, dpo_batch=args.dpo_batch)
    out = Path(args.out)
    run = run_experiment(config, out, with_lm=not args.no_lm, progress=not args.quiet)
    print(f"Energy management, {config.days} days (seed {config.seed}); outputs in {out}")
    print(f"{'method':<14}{'total cost':>14}{'reduction %':>14}")
    for r in run["summary"]:
        print(f"{r['method']:<14}{r['total_cost']:>14.2f}{r['reduction_pct']:>14.2f}")
    return 0


def register(subparsers: Any) -> None:
    """Adds ``instructmpc energy``."""
    p = subparsers.add_parser("energy", help="building energy management experiment (paper, Application 2)",
                              description=__doc__.split("\n\n")[0])
    p.add_argument("--days", type=int, default=500, help="number of sampled days (500 = the paper; 20 = quick mode)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--model", default=None, help="local Hugging Face checkpoint or .gguf (default: bundled SmolLM2-135M)")
    p.add_argument("--dpo-threshold", type=int, default=None,
                   help="preference pairs that trigger the DPO round (default: as many as days, i.e. 500 for the paper's run)")
    p.add_argument("--dpo-steps", type=int, default=None,
                   help="DPO optimizer steps in all, split over the two modules (default: one epoch over the threshold's pairs)")
    p.add_argument("--dpo-batch", type=int, default=EnergyConfig.dpo_batch, help="pairs per DPO step")
    p.add_argument("--no-lm", action="store_true", help="skip zero_shot and instructmpc (no language model)")
    p.add_argument("--out", default="results/energy", help="output directory")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    p.set_defaults(func=_run)
