"""The best fixed parameter in hindsight, ``θ* = argmin_{‖θ‖≤r} J(θ)``, solved exactly.

By the cost-gap identity ``J(θ) − J* = θ'Gθ − 2b'θ + c`` with G ⪰ 0 (see
:meth:`TheorySystem.regret_quadratic`), so θ* solves a convex trust-region problem:

* if the minimum-norm minimiser ``G⁺b`` lies in the ball, it is θ* (G is singular in general
  — H = B S⁻¹ B' has rank m < n — and then every minimiser has the same cost; we return the
  minimum-norm one);
* otherwise the constraint is active and ``θ(μ) = (G + μI)⁻¹ b`` with the unique μ > 0 such
  that ``‖θ(μ)‖ = r`` (``‖θ(μ)‖`` decreases strictly in μ; since b lies in the range of G the
  "hard case" of trust-region problems cannot occur). μ is found by a safeguarded Newton
  iteration on the secular equation ``1/‖θ(μ)‖ − 1/r = 0`` in the eigenbasis of G.

The KKT conditions are checked on return (:class:`HindsightSolution`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from ..errors import ConvergenceError
from .model import ParameterBall
from .system import RegretQuadratic

__all__ = ["HindsightSolution", "hindsight_theta"]


@dataclass(frozen=True)
class HindsightSolution:
    """θ* (flat, d), its regret value ``J(θ*) − J*``, the multiplier μ (0 if the ball
    constraint is inactive) and the relative KKT residual ``‖(G + μI)θ − b‖ / ‖b‖``."""

    theta: NDArray[np.float64]
    value: float
    multiplier: float
    active: bool
    kkt_residual: float


def hindsight_theta(quad: RegretQuadratic, ball: ParameterBall, tol: float = 1e-12) -> HindsightSolution:
    """Exact minimiser of ``θ'Gθ − 2b'θ + c`` over ``‖θ‖ ≤ radius``."""
    G, b, r = quad.gram, quad.lin, float(ball.radius)
    lam, V = np.linalg.eigh(G)
    lam = np.maximum(lam, 0.0)
    beta = V.T @ b
    bnorm = float(np.linalg.norm(b))
    if bnorm == 0.0:
        theta = np.zeros_like(b)
        return HindsightSolution(theta, quad.value(theta), 0.0, False, 0.0)
    cut = tol * max(float(lam.max()), 1e-300) * 1e3
    pos = lam > cut
    coef = np.zeros_like(beta)
    coef[pos] = beta[pos] / lam[pos]
    if float(np.linalg.norm(coef)) <= r:
        theta = V @ coef
        mu, active = 0.0, False
    else:
        # Newton on φ(μ) = 1/‖θ(μ)‖ − 1/r (concave, increasing): converges monotonically from
        # the left; bisection safeguard between lo and hi.
        def norm_and_deriv(mu: float) -> tuple[float, float]:
            c = beta / (lam + mu)
            nrm = float(np.linalg.norm(c))
            dn = -float(np.sum(c * c / (lam + mu))) / nrm  # d‖θ‖/dμ
            return nrm, dn

        lo, hi = 0.0, bnorm / r  # ‖θ(hi)‖ ≤ ‖b‖/hi = r
        mu = max(cut, 1e-12 * hi)
        for _ in range(200):
            nrm, dn = norm_and_deriv(mu)
            if nrm > r:
                lo = mu
            else:
                hi = mu
            if abs(nrm - r) <= 1e-13 * r:
                break
            # φ' = −dn/nrm²; Newton step on φ
            step = (1.0 / nrm - 1.0 / r) / (-dn / nrm**2)
            cand = mu - step
            mu = cand if lo < cand < hi else 0.5 * (lo + hi)
        else:
            raise ConvergenceError(
                None, "hindsight_theta: secular equation did not converge in 200 iterations", iterations=200
            )
        theta = V @ (beta / (lam + mu))
        active = True
    resid = G @ theta + mu * theta - b
    kkt = float(np.linalg.norm(resid)) / bnorm
    return HindsightSolution(
        theta=theta, value=quad.value(theta), multiplier=float(mu), active=active, kkt_residual=kkt
    )
