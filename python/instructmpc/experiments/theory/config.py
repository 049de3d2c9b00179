"""The regret experiment's grid (:class:`RegretConfig`) and its result rows."""

from __future__ import annotations

from dataclasses import dataclass

from ...errors import InvalidParameterError, check_int, check_real
from ...theory import LOSSES

__all__ = ["LdRow", "RegretConfig", "RegretRow"]


@dataclass(frozen=True)
class RegretConfig:
    """The experiment grid. ``radius_scale``: Θ is the ball of radius
    ``radius_scale · W √(p k)`` (it holds every library with ‖θ_{s,j}‖ ≤ W)."""

    T_values: tuple[int, ...] = (100, 316, 1000, 3162, 10000)
    episodes: int = 4
    seed: int = 0
    losses: tuple[str, ...] = LOSSES
    fixed_k: tuple[int, ...] = (1, 4)
    radius_scale: float = 1.0
    ld_k_max: int = 30
    ld_T: int = 2000
    threads: int | None = None

    def __post_init__(self) -> None:
        if not self.T_values or min(self.T_values) < 2:
            raise InvalidParameterError("T_values", f"need T >= 2, got {self.T_values}")
        check_int("episodes", self.episodes, error=InvalidParameterError)
        for loss in self.losses:
            if loss not in LOSSES:
                raise InvalidParameterError("losses", f"unknown loss {loss!r}; choose from {LOSSES}")
        for k in self.fixed_k:
            check_int("fixed_k", k, error=InvalidParameterError)
        check_real("radius_scale", self.radius_scale, minimum=0.0, strict_minimum=True, error=InvalidParameterError)


@dataclass(frozen=True)
class RegretRow:
    """One (plant, k rule, loss, T) cell, averaged over episodes (``*_max``: worst episode).

    ``regret``/``bound``: means of ``J(θ_{1:T}) − J(θ*)`` and of Theorem 1's bound (first
    statement, the paper's η_t); ``holds``: regret ≤ bound in every episode;
    ``identity_gap``: max |direct cost difference − cost-gap identity| over episodes;
    ``cost_gap``: mean ``J(θ_{1:T}) − J*`` (vs the offline optimum); ``hindsight_gap``: mean
    ``J(θ*) − J*``."""

    loss: str
    T: int
    k: int
    regret: float
    bound: float
    plant: str
    k_rule: str
    episodes: int
    regret_std: float
    regret_max: float
    bound_simplified: float
    max_regret_over_bound: float
    holds: bool
    identity_gap: float
    cost_gap: float
    hindsight_gap: float
    G: float
    D: float
    ld_sum: float
    bound_distance: float
    bound_step: float
    bound_discrepancy: float
    bound_delay: float
    max_grad_norm: float
    seconds: float


@dataclass(frozen=True)
class LdRow:
    """Tailored-loss discrepancy at horizon k: max and mean over t (and episodes) of the exact
    LD_t, Corollary 1's ``C ρ^k`` (Gelfand form) and the paper's literal formula (NaN when
    ‖F‖₂ ≥ 1, where it does not apply)."""

    plant: str
    k: int
    ld_max: float
    ld_mean: float
    c_rho_k: float
    paper_formula: float
    C: float
    rho: float
    C_F: float
    norm_F: float
