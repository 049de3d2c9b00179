"""The plants of the regret experiment: LQ systems (A, B, Q, R) with a scenario process."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from ...theory import TheorySystem
from ...theory.scenarios import ScenarioProcess

__all__ = ["Plant", "random_stable_plant", "robot_plant"]


@dataclass(frozen=True)
class Plant:
    """An LQ plant (A, B, Q, R) with its scenario process."""

    name: str
    A: NDArray[np.float64]
    B: NDArray[np.float64]
    Q: NDArray[np.float64]
    R: NDArray[np.float64]
    process: ScenarioProcess

    def rho(self) -> float:
        """Spectral radius of the closed loop F = A − BK."""
        sys = TheorySystem(self.A, self.B, self.Q, self.R, 1, self.process.p)
        return float(np.abs(np.linalg.eigvals(sys.F)).max())


def robot_plant() -> Plant:
    """The paper's robot plant (``envs.robot``) with wind scenarios: calm, and a steady wind
    of strength 10 from N, E, S or W (force ``−0.2 Z`` on the velocity), plus ``U(−2, 2)²``
    wind noise — so ``w_t`` acts on the velocity coordinates only and ``‖w_t‖ ≤ 2 + 0.4√2``."""
    from ...envs.robot import RobotTracking

    env = RobotTracking()
    dirs = np.array([[0.0, 0.0], [0.0, 1.0], [1.0, 0.0], [0.0, -1.0], [-1.0, 0.0]])
    means = np.zeros((5, 4))
    means[:, 2:] = -env.dt * 10.0 * dirs
    proc = ScenarioProcess(means=means, noise=env.dt * 2.0, support=(2, 3))
    return Plant("robot", env.A, env.B, env.Q, env.R, proc)


def random_stable_plant(seed: int = 0, n: int = 4, m: int = 2, p: int = 4, spectral_radius: float = 0.95) -> Plant:
    """A random open-loop-stable system: ``A = ρ_A A₀/ρ(A₀)`` with A₀, B Gaussian, Q = I,
    R = I; p scenario means of unit norm in random directions, noise U(−0.3, 0.3)ⁿ."""
    rng = np.random.default_rng(seed)
    A0 = rng.standard_normal((n, n))
    A = spectral_radius * A0 / float(np.abs(np.linalg.eigvals(A0)).max())
    B = rng.standard_normal((n, m))
    mu = rng.standard_normal((p, n))
    mu /= np.linalg.norm(mu, axis=1, keepdims=True)
    proc = ScenarioProcess(means=mu, noise=0.3)
    return Plant(f"random(n={n},m={m},seed={seed})", A, B, np.eye(n), np.eye(m), proc)
