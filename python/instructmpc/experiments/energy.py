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
    ENERGY_TASK,
    EVENT_NAMES,
    FEW_SHOT,
    SCENARIO_NAMES,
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
    dpo_steps: int = 60
    dpo_batch: int = 8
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
    events = [names[i] for i in rng.choice(len(names), n, p=probs)]
    load = np.stack([sample_load(rng, e) for e in events])
    if not (1 <= config.days <= n - 1 - 100):
        raise ValueError(f"days: must lie in [1, {n - 101}], got {config.days}")
    test = rng.choice(n - 1, config.days, replace=False).astype(np.int64)  # n-1: the next day exists
    history = np.setdiff1d(np.arange(n), test)
    day0 = weather.index[0].normalize()
    dates = [(day0 + np.timedelta64(d, "D")).date().isoformat() for d in range(n)]
    doy = np.array([(day0 + np.timedelta64(d, "D")).dayofyear - 1 for d in range(n)], dtype=np.int64)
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
        self._cache: dict[int, tuple[NDArray[np.float64], NDArray[np.float64]]] = {}

    def _season(self, day: int) -> NDArray[np.int64]:
        d = self.data
        dist = np.abs(d.doy[d.history] - d.doy[day])
        dist = np.minimum(dist, 365 - dist)
        return d.history[dist <= self.config.season_window]

    def for_day(self, day: int) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """``(S, 48)`` scenario trajectories (today per scenario + tomorrow's prior) and the
        ``(48,)`` context-free prior, for test day ``day``."""
        if day in self._cache:
            return self._cache[day]
        d = self.data
        season = self._season(day)
        pv_all = d.pv[season].mean(0)
        pv_by_w = {}
        for w in WEATHER:
            sel = [s for s in season if d.weather[s] == w]
            width = self.config.season_window
            while len(sel) < 3 and width < 183:  # widen the window for rare classes
                width += 15
                dist = np.abs(d.doy[d.history] - d.doy[day])
                dist = np.minimum(dist, 365 - dist)
                sel = [s for s in d.history[dist <= width] if d.weather[s] == w]
            pv_by_w[w] = d.pv[sel].mean(0)
        nxt = self._season(day + 1)
        tomorrow = (d.pv[nxt].mean(0) - self.load_mean) / self.cap
        traj = np.stack([np.r_[(pv_by_w[w] - self.load_by_event[e]) / self.cap, tomorrow] for w in WEATHER for e in EVENT_NAMES])
        prior = np.r_[(pv_all - self.load_mean) / self.cap, tomorrow]
        self._cache[day] = (traj, prior)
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
def _make_l2d(config: EnergyConfig, runner: _Runner) -> Any:
    from ..l2d import LanguageToDistribution

    traj, _ = runner.lib.for_day(int(runner.data.test_days[0]))
    scenarios = {name: traj[i, :, None] for i, name in enumerate(SCENARIO_NAMES)}
    return LanguageToDistribution(scenarios, ENERGY_TASK, config.model, examples=FEW_SHOT)


def _true_scenario(data: EnergyData, day: int) -> str:
    return scenario_name(data.weather[day], data.events[day])


def run_lm_methods(runner: _Runner, out: Path, progress: bool = True, log: Callable[[str], None] = print) -> dict[str, Any]:
    """zero_shot and instructmpc over the test days. Returns per-method day results and LM stats."""
    from ..finetune import DpoSettings, PreferenceStore, dpo_round, preference_pairs, save_adapter

    config, data = runner.config, runner.data
    days = [int(d) for d in data.test_days]
    contexts = [data.contexts[d].text for d in days]
    l2d = _make_l2d(config, runner)
    t0 = time.perf_counter()
    p_zero = np.empty((len(days), len(SCENARIO_NAMES)))
    bar = _progress(len(days), "zero-shot scoring", progress)
    for i in range(0, len(days), 16):
        p_zero[i:i + 16] = l2d.probabilities(contexts[i:i + 16])
        bar.update(min(16, len(days) - i))
    bar.close()
    score_seconds = time.perf_counter() - t0
    zero = [runner.run(d, runner.predictions("zero_shot", d, p_zero[i])) for i, d in enumerate(days)]

    store_path = out / "preferences.jsonl"
    if store_path.exists():
        store_path.unlink()
    store = PreferenceStore(store_path)
    p_inst = np.empty_like(p_zero)
    inst: list[DayResult] = []
    tuned_from: int | None = None
    dpo_metrics: dict[str, Any] | None = None
    bar = _progress(len(days), "instructmpc closed loop", progress)
    for i, d in enumerate(days):
        if tuned_from is None:
            p = p_zero[i]
        else:
            p = l2d.probabilities([contexts[i]])[0]
        p_inst[i] = p
        inst.append(runner.run(d, runner.predictions("instructmpc", d, p)))
        # The day is over: w is revealed; rank scenarios by distance over today's 24 hours.
        if tuned_from is None and not data.contexts[d].held_out:
            traj, _ = runner.lib.for_day(d)
            window = runner.true_w48(d)[:HOURS, None]
            pairs = preference_pairs(contexts[i], window, SCENARIO_NAMES, traj[:, :HOURS, None], strategy="best_vs_rest",
                                     episode=i, t=0)
            store.append(pairs)
            if len(store) >= config.dpo_threshold:
                bar.set_postfix_str(f"DPO on {len(store)} pairs")
                settings = DpoSettings(learning_rate=config.dpo_learning_rate, max_steps=config.dpo_steps,
                                       batch_size=config.dpo_batch, max_pairs=None, seed=config.seed)
                m = dpo_round(l2d, list(store), settings, round_index=1, pairs_in_store=len(store))
                dpo_metrics = asdict(m)
                tuned_from = i + 1
                try:
                    save_adapter(l2d.backend, out / "adapter", {"pairs": len(store), "day_index": i})
                except Exception as exc:  # noqa: BLE001 - saving is a convenience, not the result
                    log(f"adapter not saved: {exc}")
                log(f"DPO round after day {i + 1}: {m.steps} steps, {m.seconds:.0f} s, loss {m.loss_first:.3f} -> {m.loss_last:.3f}")
        bar.update(1)
    bar.close()

    def accuracy(p: NDArray[np.float64], sel: Sequence[int]) -> float:
        if not sel:
            return float("nan")
        hits = [SCENARIO_NAMES[int(np.argmax(p[j]))] == _true_scenario(data, days[j]) for j in sel]
        return float(np.mean(hits))

    after = range(tuned_from if tuned_from is not None else len(days), len(days))
    seen = [j for j in after if not data.contexts[days[j]].held_out]
    held = [j for j in after if data.contexts[days[j]].held_out]
    stats = {
        "zero_shot_scoring_seconds": score_seconds,
        "pairs": len(store),
        "dpo": dpo_metrics,
        "tuned_from_day_index": tuned_from,
        "accuracy_after_tuning_days": {
            "zero_shot_seen_families": accuracy(p_zero, seen), "zero_shot_held_out_families": accuracy(p_zero, held),
            "instructmpc_seen_families": accuracy(p_inst, seen), "instructmpc_held_out_families": accuracy(p_inst, held),
        },
        "mean_prob_true_after_tuning": {
            "zero_shot": float(np.mean([p_zero[j, SCENARIO_NAMES.index(_true_scenario(data, days[j]))] for j in after])) if after else float("nan"),
            "instructmpc": float(np.mean([p_inst[j, SCENARIO_NAMES.index(_true_scenario(data, days[j]))] for j in after])) if after else float("nan"),
        },
    }
    np.savez_compressed(out / "probabilities.npz", zero_shot=p_zero, instructmpc=p_inst, names=np.array(SCENARIO_NAMES))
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
        wr = csv.DictWriter(fh, fieldnames=["method", "days", "total_cost", "reduction_pct"])
        wr.writeheader()
        wr.writerows(rows)
    with open(out / "daily_costs.csv", "w", newline="") as fh:
        wr = csv.writer(fh)
        wr.writerow(["day_index", "date", "weather", "forecast", "event", "family", "held_out", "context"]
                    + [f"{m}_{k}" for m in order for k in ("cost", "purchases", "soc_end")])
        for i, d in enumerate(days):
            c = data.contexts[d]
            wr.writerow([i, data.dates[d], data.weather[d], c.forecast_weather, c.event, c.family, int(c.held_out), c.text]
                        + [v for m in order for v in (round(results[m][i].cost, 5), round(results[m][i].purchases, 5), round(results[m][i].soc_end, 5))])
    _plots(out, order, results)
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


def _plots(out: Path, order: Sequence[str], results: dict[str, list[DayResult]]) -> None:
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:  # pragma: no cover
        return
    colors = {"classic": "tab:gray", "prior": "tab:olive", "zero_shot": "tab:blue", "instructmpc": "tab:red", "oracle": "tab:green"}
    n = len(results["classic"])
    for name, rng_days, title in (("daily_costs.png", range(n), f"Daily electricity cost over {n} days"),
                                  ("daily_costs_zoom.png", range(min(40, n)), "Daily electricity cost, first 40 days")):
        fig, ax = plt.subplots(figsize=(12 if len(rng_days) > 40 else 8, 4))
        for m in order:
            y = [results[m][i].cost for i in rng_days]
            ax.plot(list(rng_days), y, label=m, color=colors.get(m), lw=0.8 if len(rng_days) > 40 else 1.4,
                    marker=None if len(rng_days) > 40 else "o", ms=3)
        ax.set_xlabel("experiment day")
        ax.set_ylabel("cost (CNY / day)")
        ax.set_title(title)
        ax.legend(ncol=len(order), fontsize=8)
        ax.grid(alpha=0.3)
        fig.tight_layout()
        fig.savefig(out / name, dpi=130)
        plt.close(fig)


def _run(args: argparse.Namespace) -> int:
    config = EnergyConfig(days=args.days, seed=args.seed, model=args.model, dpo_threshold=args.dpo_threshold)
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
    p.add_argument("--dpo-threshold", type=int, default=500, help="preference pairs that trigger the DPO round")
    p.add_argument("--no-lm", action="store_true", help="skip zero_shot and instructmpc (no language model)")
    p.add_argument("--out", default="results/energy", help="output directory")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    p.set_defaults(func=_run)
