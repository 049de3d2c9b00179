"""The energy experiment's runs: context-free rows, references, and the language-model rows on
the closed loop :class:`~instructmpc.InstructMPC`.

Language-model rows (one loop episode = one day of 24 hourly steps, horizon 24):

1. **Zero-shot pass** (un-tuned model): two loops with ``learning=False`` on one
   :class:`~instructmpc.JointL2D` (weather -> PV, event -> load), one with the
   certainty-equivalent controller (``zero_shot``), one with the scenario-weighted controller
   (``zero_shot_scenario``).
2. **Closed-loop pass**: the learning loop drives the scenario-weighted controller
   (``instructmpc_scenario``) with a run directory (``<out>/loop``): per day the revealed PV and
   load rank each module's scenarios (``observe(w, components=...)``), pairs go to the store and a
   DPO round runs inline every ``dpo_threshold`` new pairs (``rounds=None``). The
   certainty-equivalent ``instructmpc`` row is a second loop with ``learning=False`` on the *same*
   JointL2D, stepped through each day before the learning loop: it uses exactly the model the
   learning loop has at the start of that day. The pairs depend only on the context, the
   probabilities and the revealed PV and load, never on the battery's actions, so a learning loop
   with the certainty-equivalent controller would form the same pairs and rounds (tested); one
   learning loop instead of two halves the DPO time.

With a served model (``--model http://...``) the learning loop trains a local copy of the
bundled model (``train_backend``, as the robot runner does): each round's adapter is put on the
server, or, if the server cannot take it, both loops score locally from then on.

Every finished day is appended to ``<out>/lm_days.jsonl`` (fsync per line); ``resume`` keeps the
finished days and reopens the loop's run directory (its pairs, rounds and newest adapter); the day
in flight is run again from its start (its pairs and the rounds trained on them are moved to
``loop/discarded/``, :mod:`instructmpc.loop.resume`, also when the loop had ended it but the journal
had not recorded it).
"""

from __future__ import annotations

import json
import os
import time
import warnings
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from ...envs.energy import RintBattery
from ...errors import InvalidArgumentError
from ..progress import progress
from .config import HOURS, EnergyConfig
from .contexts import (
    EVENT_NAMES,
    EVENT_TASK,
    FEW_SHOT_EVENT,
    FEW_SHOT_WEATHER,
    SCENARIO_NAMES,
    WEATHER,
    WEATHER_TASK,
)
from .controllers import BatteryController, CertaintyEquivalentBattery, ScenarioBattery, day_prices, make_mpc
from .data import ChronoScenarios, EnergyData
from .simulate import DayResult, fixed_forecast_policy, simulate_day

__all__ = ["PREFETCH_DAYS", "REFERENCES", "Experiment", "LmDay"]

#: Days whose contexts are scored in one batch ahead of use (the model does not change between
#: rounds; after a round the cache is dropped and the next days are scored again).
PREFETCH_DAYS = 8
#: Reference rows (no language model): ``reader_true`` puts p = 1 on the true scenario;
#: ``reader_forecast`` p = 1 on the forecast sentence's class and the true event;
#: ``reader_calibrated`` p(weather | forecast class) counted over the earlier experiment days
#: (add-½ smoothing) and the true event. Each with both controllers.
REFERENCES: tuple[str, ...] = ("reader_true", "reader_forecast", "reader_calibrated")


@dataclass
class LmDay:
    """One finished day of a language-model pass (a line of ``lm_days.jsonl``)."""

    phase: str  # "zero_shot" or "closed_loop"
    index: int  # position in the experiment's day order
    day: int  # day number in the record
    results: dict[str, DayResult]
    p_weather: list[float]
    p_event: list[float]
    rounds: int = 0  # DPO rounds finished before the day started
    pairs: int = 0  # pairs in the store before the day started
    seconds: float = 0.0

    def to_json(self) -> dict[str, Any]:
        d = dict(self.__dict__)
        d["results"] = {k: v.to_json() for k, v in self.results.items()}
        return d

    @classmethod
    def from_json(cls, d: dict[str, Any]) -> LmDay:
        d = dict(d)
        d["results"] = {k: DayResult.from_json(v) for k, v in d["results"].items()}
        return cls(**d)


class Journal:
    """Append-only, fsynced JSON lines of finished days; a torn last line is dropped on load."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.days: list[LmDay] = []
        if path.exists():
            data = path.read_bytes()
            lines = data.split(b"\n")
            good = 0
            for i, line in enumerate(lines):
                if not line.strip():
                    good += len(line) + 1
                    continue
                try:
                    self.days.append(LmDay.from_json(json.loads(line)))
                    good += len(line) + 1
                except (json.JSONDecodeError, UnicodeDecodeError, TypeError, KeyError):
                    if i != len(lines) - 1:
                        raise
                    warnings.warn(f"{path}: dropped a torn last line (a day in flight)", RuntimeWarning, stacklevel=2)
                    with open(path, "r+b") as fh:
                        fh.truncate(min(good, len(data)))
                        fh.flush()
                        os.fsync(fh.fileno())

    def done(self, phase: str) -> dict[int, LmDay]:
        return {d.index: d for d in self.days if d.phase == phase}

    def append(self, day: LmDay) -> None:
        with open(self.path, "a", encoding="utf-8") as fh:
            fh.write(json.dumps(day.to_json(), default=float) + "\n")
            fh.flush()
            os.fsync(fh.fileno())
        self.days.append(day)


@dataclass
class Experiment:
    """Shared state of one run: data, chronological scenarios, plant, prices."""

    config: EnergyConfig
    data: EnergyData
    scenarios: ChronoScenarios = field(init=False)
    plant: RintBattery = field(init=False)
    prices: NDArray[np.float64] = field(init=False)
    #: the local copy a served model's rounds train (built once, by :meth:`train_backend`)
    _local_copy: Any = field(default=None, init=False, repr=False)

    def __post_init__(self) -> None:
        self.scenarios = ChronoScenarios(self.data, self.config)
        self.plant = RintBattery(self.config.battery)
        self.prices = day_prices(self.config)

    @property
    def days(self) -> list[int]:
        return [int(d) for d in self.data.test_days]

    def controller(self, kind: str) -> BatteryController:
        """A fresh ``"ce"`` (certainty-equivalent) or ``"scenario"`` controller."""
        if kind == "ce":
            return CertaintyEquivalentBattery(make_mpc(self.config), self.prices)
        return ScenarioBattery(make_mpc(self.config), self.prices, self.config.grid_serve_rule)

    def run_fixed(self, day: int, controller: BatteryController, W: Any, p: Any) -> DayResult:
        """One day with the same scenario forecast every hour (``W`` ``(S, 48)``, ``p`` ``(S,)``)."""
        d = self.data
        pol = fixed_forecast_policy(controller, W, p)
        return simulate_day(self.config, self.plant, d.pv[day], d.load[day], self.prices, pol, controller=controller)

    # -- rows without a language model ------------------------------------------------------
    def no_lm(self, show: bool = True) -> tuple[dict[str, list[DayResult]], dict[str, float]]:
        """``classic`` (ŵ = 0), ``prior`` (the season's context-free mean), ``oracle`` (true w)."""
        out: dict[str, list[DayResult]] = {}
        secs: dict[str, float] = {}
        sc = self.scenarios
        ce = self.controller("ce")
        zero = np.zeros((1, HOURS + self.config.horizon))
        preds: dict[str, Callable[[int], Any]] = {
            "classic": lambda d: zero,
            "prior": lambda d: sc.joint_day(d)[1][None],
            "oracle": lambda d: sc.true_w(d)[None],
        }
        for m, pred in preds.items():
            t0 = time.perf_counter()
            bar = progress(len(self.days), m, show)
            res = []
            for d in self.days:
                res.append(self.run_fixed(d, ce, pred(d), [1.0]))
                bar.update(1)
            bar.close()
            out[m], secs[m] = res, time.perf_counter() - t0
        return out, secs

    def reference_probabilities(self, name: str, index: int) -> NDArray[np.float64]:
        """``(12,)`` joint probabilities of a reference row on the ``index``-th experiment day."""
        d, days = self.data, self.days
        day = days[index]
        pe = np.zeros(len(EVENT_NAMES))
        pe[EVENT_NAMES.index(d.events[day])] = 1.0
        pw = np.zeros(len(WEATHER))
        if name == "reader_true":
            pw[WEATHER.index(d.weather[day])] = 1.0
        elif name == "reader_forecast":
            pw[WEATHER.index(d.contexts[day].forecast_weather)] = 1.0
        elif name == "reader_calibrated":
            f = d.contexts[day].forecast_weather
            pw[:] = 0.5
            for q in days[:index]:  # earlier days only: their weather is known by now
                if d.contexts[q].forecast_weather == f:
                    pw[WEATHER.index(d.weather[q])] += 1.0
            pw /= pw.sum()
        else:
            raise InvalidArgumentError("references", f"unknown reference {name!r}")
        return np.outer(pw, pe).ravel()

    def references(self, show: bool = True) -> dict[str, list[DayResult]]:
        """The reference rows of :data:`REFERENCES`, each with both controllers (``<name>_ce``,
        ``<name>_scenario``)."""
        out: dict[str, list[DayResult]] = {}
        for name in REFERENCES:
            for kind in ("ce", "scenario"):
                ctrl = self.controller(kind)
                bar = progress(len(self.days), f"{name}_{kind}", show)
                res = []
                for i, day in enumerate(self.days):
                    W, _ = self.scenarios.joint_day(day)
                    res.append(self.run_fixed(day, ctrl, W, self.reference_probabilities(name, i)))
                    bar.update(1)
                bar.close()
                out[f"{name}_{kind}"] = res
        return out

    # -- language-model rows ----------------------------------------------------------------
    def make_l2d(self, model: Any = None) -> Any:
        """The two L2D modules sharing one language model, as one :class:`~instructmpc.JointL2D`.

        The modules' own trajectories (what the run directory's fingerprint hashes) are those of
        the first experiment day; every step passes its own (``act(..., trajectories=...)``)."""
        from ...l2d import LanguageToDistribution
        from ...loop import JointL2D

        cfg = self.config
        m = self.scenarios.module_day(self.days[0])
        h = cfg.horizon
        weather = LanguageToDistribution(
            {w: m["weather"][i, :h, None] for i, w in enumerate(WEATHER)},
            WEATHER_TASK,
            cfg.model if model is None else model,
            examples=FEW_SHOT_WEATHER if cfg.few_shot else (),
        )
        event = LanguageToDistribution(
            {e: m["event"][j, :h, None] for j, e in enumerate(EVENT_NAMES)},
            EVENT_TASK,
            weather.backend,
            examples=FEW_SHOT_EVENT if cfg.few_shot else (),
        )
        return JointL2D({"weather": weather, "event": event}, baseline=m["baseline"][:h, None])

    def dpo_settings(self) -> Any:
        from ...finetune.dpo import DpoSettings

        c = self.config
        return DpoSettings(
            learning_rate=c.dpo_learning_rate,
            beta=c.dpo_beta,
            max_steps=c.dpo_steps,
            batch_size=c.dpo_batch,
            max_pairs=c.dpo_max_pairs,
            seed=c.seed,
        )

    def train_backend(self, joint: Any) -> Any:
        """What a served ``joint``'s DPO rounds train: a local copy of the bundled model (the
        server must serve the bundled model: ``instructmpc serve-model``), loaded once per
        experiment; ``None`` for a local model (the rounds train it in place)."""
        from ...l2d import is_served

        if not is_served(joint.backend):
            return None
        if self._local_copy is None:
            from ...l2d.hf import HFCausalLMBackend

            self._local_copy = HFCausalLMBackend(None)
        return self._local_copy

    def learning_loop(self, joint: Any, run_dir: Path | None, controller: BatteryController) -> Any:
        """The closed loop that learns (``rounds=None``: a round every ``dpo_threshold`` pairs;
        a served ``joint`` trains :meth:`train_backend`)."""
        from ...loop import InstructMPC

        c = self.config
        return InstructMPC(
            controller,
            joint,
            run_dir,
            threshold=c.dpo_threshold,
            rounds=None,
            dpo=self.dpo_settings(),
            training="inline",
            pair_rule=c.pair_rule,  # type: ignore[arg-type]
            pairs_per_step=c.pairs_per_step,
            balance=c.balance,
            replay=c.replay,
            repeats=c.repeats,
            validation=c.validation,
            train_backend=self.train_backend(joint),
        )

    def loop_day(self, loop: Any, day: int, controller: BatteryController, learn: bool) -> DayResult:
        """One day (one episode) of ``loop``: 24 ``act``/``observe`` steps, then ``end_episode``."""
        d, sc = self.data, self.scenarios
        ctx = d.contexts[day].text

        def act(x: NDArray[np.float64], t: int) -> Any:
            return loop.act(x, ctx, trajectories=sc.step_trajectories(day, t))

        def observe(t: int, w: NDArray[np.float64]) -> None:
            loop.observe(w, components=sc.components(day, t) if learn else None)

        res = simulate_day(self.config, self.plant, d.pv[day], d.load[day], self.prices, act, observe, controller)
        loop.end_episode()
        return res

    def gated_days(self, gated: Any, day: int) -> dict[str, DayResult]:
        """One day of each of ``gated``'s loops (a :class:`~.gated.GatedLoops`), then their states saved."""
        out = {row: self.loop_day(loop, day, gated.controllers[row], learn=False) for row, loop in gated.loops.items()}
        gated.save()
        return out

    def lm(
        self,
        journal: Journal,
        run_dir: Path | None,
        show: bool = True,
        log: Callable[[str], None] = print,
        model: Any = None,
    ) -> dict[str, Any]:
        """Both language-model passes, continuing from what ``journal`` holds. Returns timings and
        the learning loop's facts (rounds, pairs)."""
        from ...loop import InstructMPC
        from ...loop.resume import rollback
        from .gated import GatedLoops

        gates_dir = journal.path.parent / "gates"
        days = self.days
        contexts = [self.data.contexts[d].text for d in days]
        t0 = time.perf_counter()
        joint = self.make_l2d(model)
        load_seconds = time.perf_counter() - t0

        # 1. zero-shot pass: the un-tuned model, both controllers
        t1 = time.perf_counter()
        done = journal.done("zero_shot")
        todo = [i for i in range(len(days)) if i not in done]
        ce, scn = self.controller("ce"), self.controller("scenario")
        zs_ce = InstructMPC(ce, joint, None, learning=False)
        zs_scn = InstructMPC(scn, joint, None, learning=False)
        zs_gated = GatedLoops(
            self.config,
            joint,
            {"zero_shot_gated": self.controller("ce"), "zero_shot_scenario_gated": self.controller("scenario")},
            gates_dir,
        )
        if todo:
            bar = progress(len(todo), "zero-shot scoring", show)
            uniq = list(dict.fromkeys(contexts[i] for i in todo))
            for s in range(0, len(uniq), 32):
                zs_ce.prefetch(uniq[s : s + 32])
                bar.update(min(32, len(uniq) - s) * len(todo) / len(uniq))
            bar.close()
            bar = progress(len(todo), "zero-shot days", show)
            for i in todo:
                ts = time.perf_counter()
                probs = joint.module_probabilities([contexts[i]])
                r_ce = self.loop_day(zs_ce, days[i], ce, learn=False)
                r_scn = self.loop_day(zs_scn, days[i], scn, learn=False)
                gated = self.gated_days(zs_gated, days[i])
                journal.append(
                    LmDay("zero_shot", i, days[i], {"zero_shot": r_ce, "zero_shot_scenario": r_scn, **gated},
                          probs["weather"][0].tolist(), probs["event"][0].tolist(),
                          seconds=time.perf_counter() - ts)
                )  # fmt: skip
                bar.update(1)
            bar.close()
        zero_seconds = time.perf_counter() - t1

        # 2. closed-loop pass: one learning loop (scenario controller) + the CE row on the same model
        t2 = time.perf_counter()
        ce2, scn2 = self.controller("ce"), self.controller("scenario")
        done = journal.done("closed_loop")
        if run_dir is not None:  # a day the loop ended but the journal did not record is run again: from its start
            back = rollback(run_dir, len(done))
            if not back.empty:
                log(f"resume: {back.describe()}")
        learner = self.learning_loop(joint, run_dir, scn2)
        follower = InstructMPC(ce2, joint, None, learning=False)
        cl_gated = GatedLoops(
            self.config,
            joint,
            {"instructmpc_gated": self.controller("ce"), "instructmpc_scenario_gated": self.controller("scenario")},
            gates_dir,
        )
        todo = [i for i in range(len(days)) if i not in done]
        bar = progress(len(todo), "closed loop", show)
        for i in todo:
            ts = time.perf_counter()
            joint.prefetch([contexts[j] for j in range(i, min(len(days), i + PREFETCH_DAYS))])
            probs = joint.module_probabilities([contexts[i]])
            rounds, pairs = learner.rounds_done, learner.pairs
            r_ce = self.loop_day(follower, days[i], ce2, learn=False)
            gated = self.gated_days(cl_gated, days[i])  # the model the learning loop starts the day with
            r_scn = self.loop_day(learner, days[i], scn2, learn=True)
            journal.append(
                LmDay("closed_loop", i, days[i], {"instructmpc": r_ce, "instructmpc_scenario": r_scn, **gated},
                      probs["weather"][0].tolist(), probs["event"][0].tolist(), rounds, pairs,
                      time.perf_counter() - ts)
            )  # fmt: skip
            bar.update(1)
            if learner.rounds_done > rounds:
                log(f"DPO round {learner.rounds_done} after day {i} ({learner.pairs} pairs in the store)")
            bar.set_postfix(rounds=learner.rounds_done, pairs=learner.pairs)
        bar.close()
        closed_seconds = time.perf_counter() - t2
        return {
            "model_load_seconds": load_seconds,
            "zero_shot_seconds": zero_seconds,
            "closed_loop_seconds": closed_seconds,
            "rounds": learner.rounds,
            "rounds_done": learner.rounds_done,
            "pairs": {k: len(v) for k, v in learner.stored_pairs().items()},
            "episodes": learner.episodes,
            "gates": {**zs_gated.lambdas(), **cl_gated.lambdas()},
            "joint": joint,
        }


def true_joint_index(data: EnergyData, day: int) -> int:
    """Index of the day's true scenario in :data:`SCENARIO_NAMES`."""
    return SCENARIO_NAMES.index(f"{data.weather[day]} {data.events[day]}")
