"""The battery QP written in cvxpy from its statement in ``docs/energy.md``, not from the Rust
code: the independent reference of ``BatteryMpc.solve`` and ``BatteryMpc.solve_scenarios``."""

from __future__ import annotations

import numpy as np

from .deps import require

__all__ = ["CAP", "DT", "ETA", "LAM", "PMAX", "RHO", "cvxpy_battery_qp"]

# capacity (kWh), max power (kW), step (h), efficiency, spill penalty, regularization
CAP, PMAX, DT, ETA, LAM, RHO = 20.0, 5.0, 1.0, 0.92, 0.05, 1e-3


def cvxpy_battery_qp(
    soc: float,
    w: np.ndarray,
    prices: np.ndarray,
    weights: np.ndarray | None = None,
    *,
    u0: float | None = None,
    cap: float = CAP,
    pmax: float = PMAX,
    dt: float = DT,
    eta: float = ETA,
    lam: float = LAM,
    rho: float = RHO,
) -> tuple[float, np.ndarray]:
    """The (expected-cost, two-stage) battery QP; returns (optimal objective, u of shape (S, h)).

    Every scenario ``s`` of ``w`` (``(h,)`` for one, ``(S, h)`` for several) has its own
    ``u^s, g^s, e^s, x^s`` with the single-scenario dynamics and bounds; for ``S > 1`` the first
    moves are tied by explicit non-anticipativity constraints ``u^s_0 == u^0_0``. The objective is
    ``Σ_s p_s J_s`` with ``p = weights / Σ weights`` (one scenario: ``J``). ``u0`` fixes the
    first move (then each scenario's recourse is optimal on its own)."""
    cp = require("cvxpy")
    w = np.atleast_2d(np.asarray(w, dtype=np.float64))
    S, h = w.shape
    p = np.ones(S) if weights is None else np.asarray(weights, dtype=np.float64)
    p = p / p.sum()
    kappa = pmax * dt / cap
    cons, obj, us = [], 0, []
    for s in range(S):
        u, g, e, x = cp.Variable(h), cp.Variable(h), cp.Variable(h), cp.Variable(h + 1)
        us.append(u)
        cons += [
            x[0] == soc,
            x[1:] == x[:-1] + kappa * eta * u + w[s] + g - e,
            u >= 0,
            u <= 1,
            g >= 0,
            g <= np.maximum(0.0, -w[s]),
            e >= 0,
            x[1:] >= 0,
            x[1:] <= 1,
        ]
        J = cp.sum(cp.multiply(prices, pmax * dt * u + cap * g)) + lam * cp.sum(e) + rho * cp.sum_squares(u)
        obj = obj + p[s] * J
    cons += [us[s][0] == us[0][0] for s in range(1, S)]
    if u0 is not None:
        cons.append(us[0][0] == u0)
    prob = cp.Problem(cp.Minimize(obj), cons)
    prob.solve(solver=cp.CLARABEL, tol_gap_abs=1e-10, tol_gap_rel=1e-10, tol_feas=1e-10)
    assert prob.status == "optimal", prob.status
    return float(prob.value), np.stack([np.asarray(u.value) for u in us])
