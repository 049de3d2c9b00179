"""What one application × case measured (the rows of the outputs)."""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from typing import Any

__all__ = ["METHODS", "CaseResult"]

#: The methods of every case, in the order of the outputs: MPC with ŵ = 0, the zero-shot loop
#: without a gate, the same loop with the trust gate.
METHODS: tuple[str, ...] = ("classic", "ungated", "gated")


@dataclass
class CaseResult:
    """One case of one application.

    Attributes:
        app, case: which.
        costs: method -> the evaluation episodes' (robot) or days' (energy) costs, in order.
        gated_warmup: the gated loop's warm-up costs (episodes or days, in order).
        lam_after_warmup, lam_end: the gate's λ at the end of the warm-up and of the evaluation.
        gate_updates: gradients the gate applied in all.
        distinct_texts: distinct texts of the case (warm-up and evaluation).
        seconds: wall time of the case (scoring included).
    """

    app: str
    case: str
    costs: dict[str, list[float]] = field(default_factory=dict)
    gated_warmup: list[float] = field(default_factory=list)
    lam_after_warmup: float = float("nan")
    lam_end: float = float("nan")
    gate_updates: int = 0
    distinct_texts: int = 0
    seconds: float = 0.0

    def mean_cost(self, method: str) -> float:
        """The mean evaluation cost of ``method``: per episode (robot) or per day (energy, CNY)."""
        c = self.costs[method]
        return float(sum(c) / len(c))

    def to_json(self) -> dict[str, Any]:
        return asdict(self)
