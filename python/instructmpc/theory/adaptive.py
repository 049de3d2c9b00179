"""Regret of the delayed projected step from the gradients observed: any non-increasing steps, and
the adaptive (AdaGrad-norm) rule.

Setting (Theorem 1's, with the step sizes left open): convex losses ``f_t`` on a convex set Θ of
diameter D; the learner plays ``x_t`` and the gradient ``g_t = ∇f_t(x_t)`` is applied ``d = k − 1``
steps later, ``x_{t+1} = Π_Θ(x_t − η_t g_{t−d})`` (``t >= d``; nothing moves before). Let
``α_s = η_{s+d}`` be the step that applies ``g_s`` and ``S = T − 1 − d`` the last gradient applied
before T. For every ``u ∈ Θ``, if ``α`` is non-increasing,

    Σ_{t<T} ⟨g_t, x_t − u⟩ ≤ D²/(2α_S) + ½ Σ_{s≤S} α_s ‖g_s‖²                   (OGD on the applied sequence)
                          + Σ_{s≤S} ‖g_s‖ min(D, Σ_{q=s−d}^{s−1} α_q ‖g_q‖)     (drift x_s → x_{s+d})
                          + D Σ_{S<s<T} ‖g_s‖                                   (gradients not applied yet)

(``docs/gate.md`` has the proof; the delayed-feedback reduction is Joulani, György & Szepesvári
2013 and Quanrud & Khashabi 2015, the adaptive analysis with delays Joulani, György &
Szepesvári 2016). With ``f_t = ψ_t'Hψ_t`` (the cost-gap terms) and ``g_t`` the tailored loss's
gradient, the closed-loop cost regret adds ``D Σ_{t<T} LD_t`` (Theorem 1's proof), so this is
Theorem 1's first statement with the measured gradients in place of the bound G.

The adaptive rule ``α_s = D / √((2k−1)(g0² + Σ_{r≤s} ‖g_r‖²))`` gives, with
``A = g0² + Σ_{s≤S} ‖g_s‖²`` and when ``g0² >= (k − 1) max_{s≤S} ‖g_s‖²`` (then
``α_q <= √2 α_s`` for ``s − d <= q < s``), the closed form

    D √((2k−1) A) / 2 + (1 + (k−1)(1+√2)) D (√A − g0) / √(2k−1) + D Σ_{S<s<T} ‖g_s‖ + D Σ LD_t,

``O(D √(k Σ ‖g_t‖²))``: no gradient bound G is needed in advance.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np
from numpy.typing import ArrayLike, NDArray

from ..errors import InvalidParameterError
from .bounds import _ld_sum

__all__ = ["DelayedRegretBound", "adaptive_learning_rates", "adaptive_regret_bound", "delayed_regret_bound"]


@dataclass(frozen=True)
class DelayedRegretBound:
    """The terms of the delayed-step regret bound (module docstring) over T steps.

    Attributes:
        distance_term: ``D²/(2α_S)`` (0 while every applied gradient is 0).
        step_term: ``½ Σ_{s≤S} α_s ‖g_s‖²``.
        drift_term: ``Σ_{s≤S} ‖g_s‖ min(D, Σ_{q=s−d}^{s−1} α_q ‖g_q‖)``.
        pending_term: ``D Σ_{S<s<T} ‖g_s‖`` (the last ``k − 1`` gradients, not applied yet).
        discrepancy_term: ``D Σ_{t<T} LD_t``.
        simplified: the adaptive rule's closed form (module docstring) when its condition on
            ``g0`` holds, else NaN (and NaN for arbitrary steps).
    """

    distance_term: float
    step_term: float
    drift_term: float
    pending_term: float
    discrepancy_term: float
    simplified: float

    @property
    def total(self) -> float:
        """The bound: the sum of the five terms."""
        return self.distance_term + self.step_term + self.drift_term + self.pending_term + self.discrepancy_term


def _check(D: float, grads: ArrayLike, k: int) -> NDArray[np.float64]:
    if isinstance(k, bool) or not isinstance(k, (int, np.integer)) or k < 1:
        raise InvalidParameterError("k", f"must be an integer >= 1, got {k!r}")
    if not (isinstance(D, (int, float, np.floating)) and math.isfinite(D) and D > 0):
        raise InvalidParameterError("D", f"must be a finite number > 0, got {D!r}")
    g = np.asarray(grads, dtype=np.float64)
    if g.ndim != 1 or g.size == 0:
        raise InvalidParameterError("grads", f"must be a non-empty (T,) array of gradient norms, got shape {g.shape}")
    if not (np.all(np.isfinite(g)) and np.all(g >= 0)):
        raise InvalidParameterError("grads", "gradient norms must be finite and >= 0")
    return g


def _check_g0(g0: float) -> float:
    if isinstance(g0, bool) or not isinstance(g0, (int, float, np.floating)) or not (math.isfinite(g0) and g0 >= 0):
        raise InvalidParameterError("g0", f"must be a finite number >= 0, got {g0!r}")
    return float(g0)


def adaptive_learning_rates(D: float, grads: ArrayLike, k: int, g0: float) -> NDArray[np.float64]:
    """The adaptive rule's steps ``α_s = D / √((2k−1)(g0² + Σ_{r≤s} ‖g_r‖²))``.

    Args:
        D: diameter of Θ (> 0). grads: ``(T,)`` gradient norms ``‖g_s‖`` (>= 0), in step order.
        k: the horizon (>= 1; delay k − 1). g0: the initial accumulator (>= 0).

    Returns:
        ``(T,)``: ``α_s``, the step that applies ``g_s`` (at global step ``s + k − 1``); ``inf``
        while the accumulator is 0 (the gradients then are 0 and nothing moves).

    Raises:
        InvalidParameterError: D, k, grads or g0 out of range.
    """
    g = _check(D, grads, k)
    acc = _check_g0(g0) ** 2 + np.cumsum(g * g)
    with np.errstate(divide="ignore"):
        return np.where(acc > 0, D / np.sqrt((2 * k - 1) * np.where(acc > 0, acc, 1.0)), np.inf)


def _bound(D: float, g: NDArray[np.float64], k: int, alpha: NDArray[np.float64], ld_sum: float) -> DelayedRegretBound:
    d = k - 1
    S = g.shape[0] - 1 - d
    pending = D * float(g[max(S + 1, 0) :].sum())
    distance = step = drift = 0.0
    if S >= 0:
        ga, al = g[: S + 1], alpha[: S + 1]
        nz = ga > 0
        moves = np.zeros_like(ga)  # α_s ‖g_s‖: 0 where g_s = 0 (α_s may be inf there)
        moves[nz] = al[nz] * ga[nz]
        if np.any(nz):
            distance = D * D / (2.0 * float(al[-1]))
        step = 0.5 * float(np.sum(moves * ga))
        c = np.concatenate([[0.0], np.cumsum(moves)])
        s = np.arange(S + 1)
        drift = float(np.sum(ga * np.minimum(D, c[s] - c[np.maximum(s - d, 0)])))
    return DelayedRegretBound(distance, step, drift, pending, D * ld_sum, float("nan"))


def delayed_regret_bound(
    D: float, grads: ArrayLike, k: int, steps: ArrayLike, ld: ArrayLike = 0.0
) -> DelayedRegretBound:
    """The delayed-step regret bound (module docstring) for any positive, non-increasing steps.

    Args:
        D: diameter of Θ (> 0).
        grads: ``(T,)`` the norms ``‖g_t‖`` of the gradients at the points played, in step order.
        k: the horizon (>= 1); the delay is ``k − 1``.
        steps: ``(T,)`` ``α_s``, the step that applied ``g_s`` (at global step ``s + k − 1``; for the
            paper's rule ``learning_rates(T + k − 1, k, D, G)[k − 1:]``). Only ``s <= T − k`` are used.
        ld: ``(T,)`` loss discrepancies ``LD_t >= 0``, or their sum (default 0: the bound on the
            linearised regret ``Σ⟨g_t, x_t − u⟩``, and so on ``Σ f_t(x_t) − f_t(u)`` for the loss itself).

    Returns:
        :class:`DelayedRegretBound` (``simplified`` NaN).

    Raises:
        InvalidParameterError: D, k, grads or ld out of range; steps not (T,), not > 0 or increasing
            where used.
    """
    g = _check(D, grads, k)
    T = g.shape[0]
    al = np.asarray(steps, dtype=np.float64)
    if al.shape != (T,):
        raise InvalidParameterError("steps", f"expected shape ({T},), got {al.shape}")
    used = al[: max(T - k + 1, 0)]
    if not (np.all(used > 0) and np.all(np.isfinite(used))):
        raise InvalidParameterError("steps", "the steps used must be finite and > 0")
    rises = np.flatnonzero(used[1:] > used[:-1])
    if rises.size:
        s = int(rises[0]) + 1
        raise InvalidParameterError("steps", f"must be non-increasing, but steps[{s}] > steps[{s - 1}]")
    return _bound(float(D), g, k, al, _ld_sum(ld, T))


def adaptive_regret_bound(D: float, grads: ArrayLike, k: int, g0: float, ld: ArrayLike = 0.0) -> DelayedRegretBound:
    """The delayed-step regret bound for the adaptive rule (AdaGrad-norm on the applied gradients),
    with its closed form as ``simplified`` when ``g0² >= (k − 1) max_{s≤T−k} ‖g_s‖²``.

    Args:
        D: diameter of Θ (> 0). grads: ``(T,)`` gradient norms in step order (>= 0).
        k: the horizon (>= 1). g0: the initial accumulator the run used (>= 0; for a learner that
            took it from the data, the value it took).
        ld: ``(T,)`` loss discrepancies or their sum (default 0).

    Returns:
        :class:`DelayedRegretBound`; ``total`` holds for every T, ``simplified >= total`` when it
        is not NaN.

    Raises:
        InvalidParameterError: D, k, grads, g0 or ld out of range.
    """
    g = _check(D, grads, k)
    z = _check_g0(g0)
    out = _bound(float(D), g, k, adaptive_learning_rates(D, g, k, z), _ld_sum(ld, g.shape[0]))
    S = g.shape[0] - k
    if S < 0:
        return replace(out, simplified=out.total)
    ga = g[: S + 1]
    if z * z < (k - 1) * float(ga.max()) ** 2:
        return out
    A = z * z + float(np.sum(ga * ga))
    c = math.sqrt(2 * k - 1)
    closed = D * c * math.sqrt(A) / 2 + (1 + (k - 1) * (1 + math.sqrt(2))) * D * (math.sqrt(A) - z) / c
    return replace(out, simplified=closed + out.pending_term + out.discrepancy_term)
