"""Configuration of the energy experiment: one frozen dataclass, the method rows and constants."""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from typing import Any

from ...envs.energy import PvSystemConfig, RintParams, Tariff
from ...errors import InvalidArgumentError, check_int, check_real

__all__ = ["EVENT_PROBS", "HOURS", "LM_METHODS", "METHODS", "NO_LM_METHODS", "EnergyConfig"]

#: Method rows of ``summary.csv``, in order. ``classic``: ŵ = 0 (the paper's classic MPC);
#: ``prior``: the season's context-free average; ``zero_shot`` / ``instructmpc``: the paper's
#: certainty-equivalent controller on the L2D mean (un-tuned / fine-tuned in closed loop);
#: ``*_scenario``: the scenario-weighted controller on the L2D probabilities; ``*_gated``: the same
#: loop's forecast through a trust gate (:mod:`.gated`); ``oracle``: true w.
METHODS: tuple[str, ...] = (
    "classic",
    "prior",
    "zero_shot",
    "zero_shot_gated",
    "instructmpc",
    "instructmpc_gated",
    "zero_shot_scenario",
    "zero_shot_scenario_gated",
    "instructmpc_scenario",
    "instructmpc_scenario_gated",
    "oracle",
)
NO_LM_METHODS: tuple[str, ...] = ("classic", "prior", "oracle")
LM_METHODS: tuple[str, ...] = tuple(m for m in METHODS if m not in NO_LM_METHODS)
HOURS = 24
#: Probability of each load event per day (the paper's examples; docs/energy.md).
EVENT_PROBS: dict[str, float] = {"normal": 0.4, "deadline": 0.2, "training": 0.2, "event": 0.2}


@dataclass(frozen=True)
class EnergyConfig:
    """Everything that defines a run (units in docs/energy.md).

    Attributes:
        days: experiment days, sampled without replacement from the record (after
            ``burn_in_days``) and run in calendar order.
        seed: seeds the loads, events, day sample and contexts.
        horizon: MPC horizon (hours); the scenario trajectories have this many steps.
        soc0: SoC at the start of every day (fraction of the capacity).
        controller_efficiency, spill_penalty, regularization: the ``BatteryMpc`` parameters
            (η, λ in CNY per SoC unit, ρ in CNY).
        season_window: ± days of the year of the past days a scenario mean is taken over.
        min_class_days: a weather class mean needs at least this many past days; the seasonal
            window widens by 15 days until it has them.
        burn_in_days: the first days of the record are never experiment days (the chronological
            scenarios need some past).
        forecast_error: standard deviation of the clearness error of the forecast sentence.
        grid_serve_rule: how the scenario controller turns its per-scenario grid-serve recourse
            into the one it applies: ``"mean"`` (probability-weighted) or ``"max"`` (largest over
            the positive-weight scenarios; the plant clips it to the actual deficit).
        dpo_threshold: new preference pairs (both modules) per DPO round; rounds repeat
            (``rounds=None`` in the loop).
        dpo_steps: optimizer steps per module and round; dpo_batch: contexts per step.
        dpo_learning_rate, dpo_beta: DPO settings of a round.
        dpo_max_pairs: pairs a round samples per module (``None``: all selected).
        pair_rule, pairs_per_step, balance, replay, repeats, validation: the loop's pair selection
            and round validation (see docs/loop.md; ``repeats=0`` and ``validation=None``, the
            committed run's: a text forms pairs once, rounds are not validated).
        few_shot: put the family-0 few-shot examples before the query.
        model: local checkpoint path (``None``: the bundled SmolLM2-135M).
        gate_lam0, gate_step: the gated rows' :class:`~instructmpc.TrustGate` (start value of
            every λ in [0, 1]; ``"adaptive"`` or ``"paper"`` step); one λ per module and one for
            the baseline (the joint is additive), learned from the mse surrogate.
    """

    days: int = 500
    seed: int = 0
    horizon: int = 24
    soc0: float = 0.5
    controller_efficiency: float = 0.95
    spill_penalty: float = 0.01
    regularization: float = 1e-3
    season_window: int = 30
    min_class_days: int = 3
    burn_in_days: int = 30
    forecast_error: float = 0.1
    grid_serve_rule: str = "mean"
    dpo_threshold: int = 80
    dpo_steps: int = 6
    dpo_batch: int = 6
    dpo_learning_rate: float = 2e-3
    dpo_beta: float = 0.5
    dpo_max_pairs: int | None = 96
    pair_rule: str = "hardest"
    pairs_per_step: int | None = 2
    balance: bool = False
    replay: int | None = None
    repeats: int = 0
    validation: float | None = None
    few_shot: bool = False
    model: str | None = None
    gate_lam0: float = 1.0
    gate_step: str = "adaptive"
    battery: RintParams = field(default_factory=RintParams)
    pv: PvSystemConfig = field(default_factory=PvSystemConfig)
    tariff: Tariff = field(default_factory=Tariff)

    def __post_init__(self) -> None:
        for name in ("days", "horizon", "season_window", "min_class_days", "dpo_threshold", "dpo_steps", "dpo_batch"):
            check_int(name, getattr(self, name))
        if self.horizon > 2 * HOURS - 1:
            raise InvalidArgumentError(
                "horizon", f"must be at most {2 * HOURS - 1} (today and tomorrow), got {self.horizon}"
            )
        check_real("soc0", self.soc0, minimum=0.0, maximum=1.0)
        if self.grid_serve_rule not in ("mean", "max"):
            raise InvalidArgumentError("grid_serve_rule", f"must be 'mean' or 'max', got {self.grid_serve_rule!r}")
        if self.pair_rule not in ("hardest", "best_vs_rest", "all"):
            raise InvalidArgumentError(
                "pair_rule", f"must be 'hardest', 'best_vs_rest' or 'all', got {self.pair_rule!r}"
            )
        check_int("burn_in_days", self.burn_in_days)
        check_int("repeats", self.repeats, minimum=0)
        if self.validation is not None:
            check_real("validation", self.validation, minimum=0.0, maximum=0.9)
        check_real("gate_lam0", self.gate_lam0, minimum=0.0, maximum=1.0)
        if self.gate_step not in ("adaptive", "paper"):
            raise InvalidArgumentError("gate_step", f"must be 'adaptive' or 'paper', got {self.gate_step!r}")

    def to_json(self) -> dict[str, Any]:
        """A JSON-able dict of every field (nested dataclasses as dicts)."""
        return {k: (asdict(v) if hasattr(v, "__dataclass_fields__") else v) for k, v in asdict(self).items()}

    def lm_fingerprint(self) -> dict[str, Any]:
        """The fields a resumed run must share with the run it continues (everything)."""
        return self.to_json()
