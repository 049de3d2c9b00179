"""Contexts and bounded disturbances for the theory experiments.

A scenario process in the spirit of the paper's L2D (§3.1): a hidden scenario
``s_t ∈ {0..p-1}`` follows a sticky Markov chain (stay with probability ``stay``, otherwise
jump to a uniformly random *other* scenario); the disturbance is

    w_t = μ_{s_t} + ξ_t,    ξ_t ~ U([-noise, noise]^n) restricted to the support ``support``,

so ``‖w_t‖ ≤ W = max_s ‖μ_s‖ + noise √|support|`` (Assumption: bounded disturbances). The
context features are the output of a simulated, imperfect language model,
``φ_t = p(·|c_t) = (1 − ε) onehot(ŝ_t) + ε/p`` with ``ŝ_t = s_t`` with probability
``accuracy`` and a uniformly random scenario otherwise. φ_t is a probability vector
(``‖φ_t‖ ≤ 1``), so ``g_θ(c_t) = Φ(c_t) θ = Σ_s p(s|c_t) θ_s`` is exactly the paper's L2D
prediction with a *learned* scenario library ``θ_s`` (k, n) — affine in θ (Assumption 2,
``L = max_t ‖φ_t‖ ≤ 1``).

Because scenarios persist, the context at t is informative about ``w_{t..t+k-1}`` *and*
about the disturbances beyond the window, which is what separates the decision-focused
(tailored) loss from MSE/MAE.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from ..errors import InvalidParameterError, ShapeError

__all__ = ["ScenarioProcess", "ScenarioSample"]


@dataclass(frozen=True)
class ScenarioSample:
    """E episodes of T steps.

    Attributes:
        w: (E, T, n) disturbances.
        phi: (E, T, p) context features p(·|c_t).
        scenario: (E, T) hidden scenario index s_t.
    """

    w: NDArray[np.float64]
    phi: NDArray[np.float64]
    scenario: NDArray[np.int64]


@dataclass(frozen=True)
class ScenarioProcess:
    """Scenario means ``means`` (p, n), noise half-width ``noise`` on the coordinates in
    ``support`` (default: all), chain persistence ``stay``, classifier ``accuracy`` and
    smoothing ``epsilon``."""

    means: NDArray[np.float64]
    noise: float
    stay: float = 0.9
    accuracy: float = 0.85
    epsilon: float = 0.1
    support: tuple[int, ...] = field(default=())

    def __post_init__(self) -> None:
        mu = np.asarray(self.means, dtype=np.float64)
        if mu.ndim != 2 or mu.shape[0] < 1 or mu.shape[1] < 1:
            raise ShapeError("means", f"expected shape (p, n) with p, n >= 1, got {mu.shape}")
        if not np.all(np.isfinite(mu)):
            raise InvalidParameterError("means", "contains NaN or inf")
        for name, lo, hi in (("stay", 0.0, 1.0), ("accuracy", 0.0, 1.0), ("epsilon", 0.0, 1.0)):
            v = float(getattr(self, name))
            if not (lo <= v <= hi):
                raise InvalidParameterError(name, f"must be in [{lo}, {hi}], got {v!r}")
        if not (np.isfinite(self.noise) and self.noise >= 0):
            raise InvalidParameterError("noise", f"must be finite and >= 0, got {self.noise!r}")
        if any((not 0 <= i < mu.shape[1]) for i in self.support):
            raise InvalidParameterError("support", f"indices must be in [0, {mu.shape[1]}), got {self.support}")

    @property
    def p(self) -> int:
        return int(np.asarray(self.means).shape[0])

    @property
    def n(self) -> int:
        return int(np.asarray(self.means).shape[1])

    @property
    def noise_support(self) -> tuple[int, ...]:
        return self.support if self.support else tuple(range(self.n))

    @property
    def W(self) -> float:
        """A priori bound on ‖w_t‖₂."""
        mu = np.asarray(self.means, dtype=np.float64)
        return float(np.linalg.norm(mu, axis=1).max() + self.noise * np.sqrt(len(self.noise_support)))

    def sample(self, episodes: int, T: int, rng: np.random.Generator) -> ScenarioSample:
        """Draws E episodes of T steps: w (E, T, n), phi (E, T, p), scenario (E, T)."""
        for name, value in (("episodes", episodes), ("T", T)):
            if value < 1:
                raise InvalidParameterError(name, f"must be >= 1, got {value}")
        p = self.p
        mu = np.asarray(self.means, dtype=np.float64)
        s = np.empty((episodes, T), dtype=np.int64)
        s[:, 0] = rng.integers(0, p, size=episodes)
        jump = rng.random((episodes, T)) >= self.stay
        offs = rng.integers(1, max(p, 2), size=(episodes, T))
        for t in range(1, T):
            nxt = (s[:, t - 1] + offs[:, t]) % p if p > 1 else s[:, t - 1]
            s[:, t] = np.where(jump[:, t], nxt, s[:, t - 1])
        w = mu[s].copy()
        idx = list(self.noise_support)
        w[:, :, idx] += rng.uniform(-self.noise, self.noise, size=(episodes, T, len(idx)))
        right = rng.random((episodes, T)) < self.accuracy
        guess = np.where(right, s, rng.integers(0, p, size=(episodes, T)))
        phi = np.full((episodes, T, p), self.epsilon / p)
        np.put_along_axis(phi, guess[:, :, None], 1.0 - self.epsilon + self.epsilon / p, axis=2)
        return ScenarioSample(w=w, phi=phi, scenario=s)
