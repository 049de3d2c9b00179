"""Theorem 1's regret bound and Corollary 1's constant, evaluated from their formulas.

Nothing here is fitted: every term is computed from (D, G, k, T, LD_t) or (P, H, F, L, W).

Theorem 1 (first statement, any non-increasing η_t; appendix A, eq. (fin)):

    J(θ_{1:T}) − J(θ*) ≤ D²/(2η_{T−1}) + (k − ½) G² Σ_{t<T} η_t + D Σ_{t<T} LD_t + (k−1) G D

and with ``η_t = D / (G √(2(2k−1)(t+1)))`` (second statement, after Σ 1/√t ≤ 2√T)

    J(θ_{1:T}) − J(θ*) ≤ 2 G D √((k − ½) T) + D Σ_t LD_t + (k−1) G D.

Corollary 1 (appendix B) bounds ``LD_t ≤ 2 L W ‖P‖² ‖H‖ ‖F‖^k / (1 − ‖F‖)²`` using
``‖F^j‖ ≤ ‖F‖^j``; that needs the spectral *norm* ‖F‖ < 1, which fails for the robot plant
(‖F‖₂ ≈ 1.62 although ρ(F) ≈ 0.63). Assumption 1's footnote gives the sound version
``‖F^j‖ ≤ C_F ρ^j`` (Gelfand); replacing ``‖F‖^j`` by it throughout the proof gives

    LD_t ≤ C ρ^k,   C = 2 L W ‖P‖² ‖H‖ C_F² / (1 − ρ)²,

which :func:`corollary1_constant` evaluates (``ρ`` may be taken slightly above the spectral
radius when F is defective; we use ρ(F) itself and compute C_F over a long range of powers).
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
from numpy.typing import ArrayLike, NDArray

from ..errors import InvalidParameterError

__all__ = [
    "Corollary1Constant",
    "Theorem1Bound",
    "corollary1_constant",
    "gelfand_constant",
    "horizon_rule",
    "learning_rates",
    "theorem1_bound",
    "theorem1_bound_with_rates",
]


def learning_rates(T: int, k: int, D: float, G: float) -> NDArray[np.float64]:
    """``η_t = D / (G √(2(2k−1)(t+1)))``, t = 0..T−1."""
    for name, value in (("T", T), ("k", k)):
        if value < 1:
            raise InvalidParameterError(name, f"must be >= 1, got {value}")
    for name, bound in (("D", D), ("G", G)):
        if not bound > 0:  # also rejects NaN
            raise InvalidParameterError(name, f"must be > 0, got {bound}")
    return D / (G * np.sqrt(2.0 * (2 * k - 1) * (np.arange(T) + 1.0)))


@dataclass(frozen=True)
class Theorem1Bound:
    """The terms of Theorem 1's bound (first statement) and the simplified second statement.

    ``simplified`` is the second statement ``2GD√((k−½)T) + D Σ LD_t + (k−1)GD``, which only
    exists for the paper's rates; :func:`theorem1_bound_with_rates` (arbitrary rates) sets it
    to NaN.
    """

    distance_term: float  # D²/(2η_{T−1})
    step_term: float  # (k − ½) G² Σ η_t
    discrepancy_term: float  # D Σ LD_t
    delay_term: float  # (k − 1) G D
    simplified: float  # 2GD√((k−½)T) + D Σ LD_t + (k−1)GD, or NaN (arbitrary rates)

    @property
    def total(self) -> float:
        return self.distance_term + self.step_term + self.discrepancy_term + self.delay_term


def _ld_sum(ld: ArrayLike, T: int) -> float:
    ld_arr = np.asarray(ld, dtype=np.float64)
    if ld_arr.ndim > 1:
        raise InvalidParameterError("ld", f"must be (T,) or a scalar sum, got shape {ld_arr.shape}")
    if ld_arr.ndim == 1 and ld_arr.shape[0] != T:
        raise InvalidParameterError("ld", f"expected {T} values, got {ld_arr.shape[0]}")
    if np.any(ld_arr < 0) or not np.all(np.isfinite(ld_arr)):
        raise InvalidParameterError("ld", "loss discrepancies must be finite and >= 0")
    return float(ld_arr.sum())


def theorem1_bound_with_rates(eta: ArrayLike, k: int, D: float, G: float, ld: ArrayLike) -> Theorem1Bound:
    """Theorem 1's first statement for an arbitrary positive, non-increasing step sequence:
    ``D²/(2η_{T−1}) + (k − ½) G² Σ_{t<T} η_t + D Σ_{t<T} LD_t + (k − 1) G D``.

    Args:
        eta: (T,) step sizes η_0..η_{T−1}, all > 0 and finite, non-increasing.
        k: prediction horizon (>= 1). D: diameter of Θ (> 0). G: gradient bound (> 0).
        ld: (T,) loss discrepancies LD_t >= 0, or their sum (scalar).

    Returns:
        :class:`Theorem1Bound` with ``simplified = NaN`` (the second statement needs the
        paper's rates; see :func:`theorem1_bound`).

    Raises:
        InvalidParameterError: eta empty, not 1-D, not finite and > 0, or increasing; k < 1;
            D or G not > 0; bad ld.
    """
    eta_arr = np.asarray(eta, dtype=np.float64)
    if eta_arr.ndim != 1 or eta_arr.size == 0:
        raise InvalidParameterError("eta", f"must be a non-empty 1-D array, got shape {eta_arr.shape}")
    if not (np.all(np.isfinite(eta_arr)) and np.all(eta_arr > 0)):
        raise InvalidParameterError("eta", "step sizes must be finite and > 0")
    rises = np.flatnonzero(eta_arr[1:] > eta_arr[:-1])
    if rises.size:
        t = int(rises[0]) + 1
        raise InvalidParameterError(
            "eta", f"must be non-increasing, but eta[{t}] = {eta_arr[t]} > eta[{t - 1}] = {eta_arr[t - 1]}"
        )
    if isinstance(k, bool) or not isinstance(k, (int, np.integer)) or k < 1:
        raise InvalidParameterError("k", f"must be an integer >= 1, got {k!r}")
    for name, bound in (("D", D), ("G", G)):
        if not bound > 0:  # also rejects NaN
            raise InvalidParameterError(name, f"must be > 0, got {bound}")
    T = eta_arr.shape[0]
    ld_sum = _ld_sum(ld, T)
    return Theorem1Bound(
        distance_term=D * D / (2.0 * float(eta_arr[-1])),
        step_term=(k - 0.5) * G * G * float(eta_arr.sum()),
        discrepancy_term=D * ld_sum,
        delay_term=(k - 1) * G * D,
        simplified=float("nan"),
    )


def theorem1_bound(T: int, k: int, D: float, G: float, ld: ArrayLike) -> Theorem1Bound:
    """Theorem 1 with the paper's learning rate; ``ld`` is LD_t (T,) or its sum (scalar)."""
    eta = learning_rates(T, k, D, G)
    full = theorem1_bound_with_rates(eta, k, D, G, ld)
    return replace(
        full, simplified=float(2.0 * G * D * np.sqrt((k - 0.5) * T)) + full.discrepancy_term + full.delay_term
    )


def gelfand_constant(F: ArrayLike, rho: float | None = None, powers: int = 2000) -> tuple[float, float]:
    """``(C_F, ρ)`` with ``‖F^j‖₂ ≤ C_F ρ^j`` for j = 0..powers (ρ = spectral radius by
    default). For diagonalisable F the sup converges long before ``powers``."""
    Fm = np.asarray(F, dtype=np.float64)
    r = float(np.abs(np.linalg.eigvals(Fm)).max()) if rho is None else float(rho)
    if not 0 < r < 1:
        raise InvalidParameterError("rho", f"the closed loop must be stable with rho in (0, 1), got {r}")
    best, cur = 1.0, np.eye(Fm.shape[0])
    scale = 1.0
    for _ in range(powers):
        cur = cur @ Fm
        scale *= r
        if scale < 1e-280:
            break
        best = max(best, float(np.linalg.norm(cur, 2)) / scale)
    return best, r


@dataclass(frozen=True)
class Corollary1Constant:
    """``LD_t ≤ C ρ^k`` with ``C = 2 L W ‖P‖² ‖H‖ C_F² / (1 − ρ)²``; ``paper_norm_F`` is ‖F‖₂,
    the ratio the paper's literal formula uses (valid only when below 1)."""

    C: float
    rho: float
    C_F: float
    L: float
    W: float
    paper_norm_F: float

    def at(self, k: ArrayLike) -> NDArray[np.float64]:
        return self.C * self.rho ** np.asarray(k, dtype=np.float64)


def corollary1_constant(P: ArrayLike, H: ArrayLike, F: ArrayLike, L: float, W: float) -> Corollary1Constant:
    """Corollary 1's constant with the Gelfand bound (module docstring)."""
    C_F, rho = gelfand_constant(F)
    nP = float(np.linalg.norm(np.asarray(P), 2))
    nH = float(np.linalg.norm(np.asarray(H), 2))
    C = 2.0 * L * W * nP**2 * nH * C_F**2 / (1.0 - rho) ** 2
    return Corollary1Constant(
        C=C, rho=rho, C_F=C_F, L=float(L), W=float(W), paper_norm_F=float(np.linalg.norm(np.asarray(F), 2))
    )


def horizon_rule(T: int, rho: float) -> int:
    """The paper's ``k = log_{1/ρ} T`` (rounded up, at least 1)."""
    return max(1, int(np.ceil(np.log(T) / np.log(1.0 / rho))))
