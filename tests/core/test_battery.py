"""BatteryMpc (Rust + Clarabel) against the same QP written independently in cvxpy, plus its
input validation and safe fallback."""

from __future__ import annotations

import math

import numpy as np
import pytest

import instructmpc as im
from instructmpc.errors import InvalidHorizonError, InvalidParameterError, NonFiniteError, ShapeError
from tests.helpers.battery import CAP, DT, ETA, LAM, PMAX, RHO, cvxpy_battery_qp


def _instance(rng: np.random.Generator, h: int) -> tuple[float, np.ndarray, np.ndarray]:
    soc = float(rng.choice([0.0, 1.0, rng.uniform(0, 1)], p=[0.15, 0.15, 0.7]))
    w = rng.normal(rng.uniform(-0.15, 0.1), 0.15, h)
    prices = rng.choice([0.26, 0.68, 1.16], h) * rng.uniform(0.5, 2.0)
    return soc, w, prices


def test_optimum_matches_cvxpy_on_random_instances() -> None:
    rng = np.random.default_rng(42)
    worst = 0.0
    seen = {"u_at_1": 0, "u_at_0": 0, "soc_at_0": 0, "soc_at_1": 0, "grid_serve": 0, "spill": 0}
    for trial in range(60):
        h = int(rng.choice([1, 2, 5, 12, 24]))
        soc, w, prices = _instance(rng, h)
        mpc = im.BatteryMpc(
            horizon=h,
            capacity_kwh=CAP,
            max_power_kw=PMAX,
            dt_h=DT,
            efficiency=ETA,
            spill_penalty=LAM,
            regularization=RHO,
        )
        plan = mpc.solve(soc, w, prices)
        assert plan.status == "solved", plan
        ref, (u_ref,) = cvxpy_battery_qp(soc, w, prices)
        # 1e-6 relative; an absolute floor of 1e-9 (currency) for optima at 0 (all demand met by PV).
        assert math.isclose(plan.cost, ref, rel_tol=1e-6, abs_tol=1e-9), (trial, plan.cost, ref)
        worst = max(worst, abs(plan.cost - ref) / max(abs(ref), 1e-300)) if abs(ref) > 1e-6 else worst
        # The plan is feasible for the QP and its reported cost is its objective.
        kappa = PMAX * DT / CAP
        np.testing.assert_allclose(
            plan.soc[1:], plan.soc[:-1] + kappa * ETA * plan.u + w + plan.grid_serve - plan.spill, atol=1e-7
        )
        assert plan.soc[0] == soc
        assert np.all((plan.u >= 0) & (plan.u <= 1)) and np.all((plan.soc >= 0) & (plan.soc <= 1))
        assert (
            np.all(plan.grid_serve >= 0)
            and np.all(plan.grid_serve <= np.maximum(0, -w) + 1e-12)
            and np.all(plan.spill >= 0)
        )
        obj = float(
            np.sum(prices * (PMAX * DT * plan.u + CAP * plan.grid_serve))
            + LAM * plan.spill.sum()
            + RHO * np.sum(plan.u**2)
        )
        assert math.isclose(plan.cost, obj, rel_tol=1e-12, abs_tol=1e-12)
        # u is unique (rho > 0): it agrees with cvxpy's up to solver tolerance.
        np.testing.assert_allclose(plan.u, u_ref, atol=2e-4)
        seen["u_at_1"] += int(np.any(plan.u > 1 - 1e-6))
        seen["u_at_0"] += int(np.any(plan.u < 1e-6))
        seen["soc_at_0"] += int(np.any(plan.soc[1:] < 1e-6))
        seen["soc_at_1"] += int(np.any(plan.soc[1:] > 1 - 1e-6))
        seen["grid_serve"] += int(np.any(plan.grid_serve > 1e-4))
        seen["spill"] += int(np.any(plan.spill > 1e-4))
    assert all(v >= 3 for v in seen.values()), seen  # every bound / flow was exercised
    print(f"worst relative objective difference vs cvxpy: {worst:.2e}; active-set counts {seen}")


def test_in_place_updates_equal_fresh_solver() -> None:
    """One solver re-used over many solves gives the same optimum as a freshly built one."""
    rng = np.random.default_rng(3)
    kw = {
        "horizon": 24,
        "capacity_kwh": CAP,
        "max_power_kw": PMAX,
        "dt_h": DT,
        "efficiency": ETA,
        "spill_penalty": LAM,
        "regularization": RHO,
    }
    reused = im.BatteryMpc(**kw)
    for _ in range(20):
        soc, w, prices = _instance(rng, 24)
        a = reused.solve(soc, w, prices)
        b = im.BatteryMpc(**kw).solve(soc, w, prices)
        assert math.isclose(a.cost, b.cost, rel_tol=1e-7, abs_tol=1e-9)


def test_non_contiguous_and_list_inputs() -> None:
    mpc = im.BatteryMpc(horizon=6, capacity_kwh=CAP, max_power_kw=PMAX)
    w = np.linspace(-0.2, 0.2, 12)[::2]
    prices = np.asarray([[1.0, 0.3]] * 6)[:, 0]
    a = mpc.solve(0.4, w, prices)
    b = mpc.solve(0.4, np.ascontiguousarray(w), list(prices))
    assert math.isclose(a.cost, b.cost, rel_tol=1e-9)


@pytest.mark.parametrize(
    ("kwargs", "exc", "arg"),
    [
        ({"horizon": 0}, InvalidHorizonError, "horizon"),
        ({"horizon": -3}, InvalidHorizonError, "horizon"),
        ({"horizon": 2.0}, InvalidParameterError, "horizon"),
        ({"capacity_kwh": 0.0}, InvalidParameterError, "capacity_kwh"),
        ({"capacity_kwh": -1.0}, InvalidParameterError, "capacity_kwh"),
        ({"capacity_kwh": float("nan")}, InvalidParameterError, "capacity_kwh"),
        ({"max_power_kw": 0.0}, InvalidParameterError, "max_power_kw"),
        ({"dt_h": float("inf")}, InvalidParameterError, "dt_h"),
        ({"efficiency": 1.2}, InvalidParameterError, "efficiency"),
        ({"efficiency": 0.0}, InvalidParameterError, "efficiency"),
        ({"spill_penalty": -1.0}, InvalidParameterError, "spill_penalty"),
        ({"regularization": 0.0}, InvalidParameterError, "regularization"),
        ({"max_iter": 0}, InvalidParameterError, "max_iter"),
    ],
)
def test_bad_parameters_raise_value_errors(kwargs: dict, exc: type, arg: str) -> None:
    full = {"horizon": 4, "capacity_kwh": 10.0, "max_power_kw": 2.0} | kwargs
    with pytest.raises(exc, match=arg) as info:
        im.BatteryMpc(**full)
    assert isinstance(info.value, ValueError) and isinstance(info.value, im.MpcError)


@pytest.mark.parametrize(
    ("soc", "w", "prices", "exc", "arg"),
    [
        (1.5, [0.0] * 4, [1.0] * 4, InvalidParameterError, "soc"),
        (-0.1, [0.0] * 4, [1.0] * 4, InvalidParameterError, "soc"),
        (float("nan"), [0.0] * 4, [1.0] * 4, InvalidParameterError, "soc"),
        (0.5, [0.0] * 3, [1.0] * 4, ShapeError, "w_hat"),
        (0.5, [0.0] * 4, [1.0] * 5, ShapeError, "prices"),
        (0.5, [[0.0] * 4], [1.0] * 4, ShapeError, "w_hat"),
        (0.5, [0.0] * 4, [1.0, float("nan"), 1.0, 1.0], NonFiniteError, "prices"),
        (0.5, [0.0, float("inf"), 0.0, 0.0], [1.0] * 4, NonFiniteError, "w_hat"),
    ],
)
def test_bad_solve_inputs_raise_value_errors(soc: float, w: list, prices: list, exc: type, arg: str) -> None:
    mpc = im.BatteryMpc(horizon=4, capacity_kwh=10.0, max_power_kw=2.0)
    with pytest.raises(exc, match=arg) as info:
        mpc.solve(soc, w, prices)
    assert isinstance(info.value, ValueError)


def test_failed_solve_returns_safe_fallback() -> None:
    w = np.r_[np.full(8, -0.05), np.full(16, -0.1)]
    prices = np.r_[np.full(8, 0.3), np.full(16, 1.2)]
    bad = im.BatteryMpc(horizon=24, capacity_kwh=CAP, max_power_kw=PMAX, max_iter=1)
    p = bad.solve(0.1, w, prices)
    assert p.status == "fallback_zero" and p.is_fallback and p.solver_status == "MaxIterations"
    assert np.all(p.u == 0)
    for arr in (p.u, p.soc, p.grid_serve, p.spill):
        assert np.all(np.isfinite(arr))
    assert np.all((p.soc >= 0) & (p.soc <= 1)) and math.isfinite(p.cost)
    p2 = bad.solve(0.1, w, prices)  # previous plan exists now: shifted fallback
    assert p2.status == "fallback_shifted"
    bad.reset()
    assert bad.solve(0.1, w, prices).status == "fallback_zero"
