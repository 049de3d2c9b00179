"""Theory mode (Theorem 1, Corollary 1 of the paper).

An affine L2D ``g_θ(c_t) = Φ(c_t) θ`` trained online by the delayed projected gradient
update with the tailored, MSE or MAE loss; the regret quadratic ``J(θ) − J*``, the exact
hindsight optimum θ*, and Theorem 1's bound and Corollary 1's constant from their formulas.
The numerics on the hot path (loss gradients, the online loop, the tailored loss
discrepancy) are Rust (``instructmpc._core.TheoryCore``). :mod:`.chained` runs the same
learner over episodes played one after another (one θ, step size in global time);
:mod:`.adaptive` bounds the delayed step's regret from the observed gradients, for any
non-increasing steps and for the adaptive (AdaGrad-norm) rule.
"""

from __future__ import annotations

from .adaptive import DelayedRegretBound, adaptive_learning_rates, adaptive_regret_bound, delayed_regret_bound
from .bounds import (
    Corollary1Constant,
    Theorem1Bound,
    corollary1_constant,
    gelfand_constant,
    horizon_rule,
    learning_rates,
    theorem1_bound,
    theorem1_bound_with_rates,
)
from .chained import (
    ChainedRegret,
    episode_slices,
    gradient_bounds_chained,
    loss_discrepancies_chained,
    regret_and_bound_chained,
    regret_quadratic_chained,
    regret_terms_chained,
)
from .hindsight import HindsightSolution, hindsight_theta
from .model import AffineL2D, ParameterBall
from .system import (
    LOSSES,
    OnlineResult,
    RegretQuadratic,
    TheorySystem,
    check_episode_lengths,
    episode_horizons,
)

__all__ = [
    "LOSSES",
    "AffineL2D",
    "ChainedRegret",
    "Corollary1Constant",
    "DelayedRegretBound",
    "HindsightSolution",
    "OnlineResult",
    "ParameterBall",
    "RegretQuadratic",
    "Theorem1Bound",
    "TheorySystem",
    "adaptive_learning_rates",
    "adaptive_regret_bound",
    "check_episode_lengths",
    "corollary1_constant",
    "delayed_regret_bound",
    "episode_horizons",
    "episode_slices",
    "gelfand_constant",
    "gradient_bounds_chained",
    "hindsight_theta",
    "horizon_rule",
    "learning_rates",
    "loss_discrepancies_chained",
    "regret_and_bound_chained",
    "regret_quadratic_chained",
    "regret_terms_chained",
    "theorem1_bound",
    "theorem1_bound_with_rates",
]
