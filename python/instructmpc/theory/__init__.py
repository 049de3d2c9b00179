"""Theory mode (Theorem 1, Corollary 1 of the paper).

An affine L2D ``g_θ(c_t) = Φ(c_t) θ`` trained online by the delayed projected gradient
update with the tailored, MSE or MAE loss; the regret quadratic ``J(θ) − J*``, the exact
hindsight optimum θ*, and Theorem 1's bound and Corollary 1's constant from their formulas.
The numerics on the hot path (loss gradients, the online loop, the tailored loss
discrepancy) are Rust (``instructmpc._core.TheoryCore``).
"""

from __future__ import annotations

from .bounds import (
    Corollary1Constant,
    Theorem1Bound,
    corollary1_constant,
    gelfand_constant,
    horizon_rule,
    learning_rates,
    theorem1_bound,
)
from .hindsight import HindsightSolution, hindsight_theta
from .model import AffineL2D, ParameterBall
from .system import LOSSES, OnlineResult, RegretQuadratic, TheorySystem

__all__ = [
    "LOSSES",
    "AffineL2D",
    "Corollary1Constant",
    "HindsightSolution",
    "OnlineResult",
    "ParameterBall",
    "RegretQuadratic",
    "Theorem1Bound",
    "TheorySystem",
    "corollary1_constant",
    "gelfand_constant",
    "hindsight_theta",
    "horizon_rule",
    "learning_rates",
    "theorem1_bound",
]
