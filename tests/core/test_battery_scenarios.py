"""BatteryMpc.solve_scenarios (Rust + Clarabel) against the two-stage problem written
independently in cvxpy (per-scenario charging variables tied at τ = 0 by explicit
non-anticipativity constraints), plus S = 1 == solve, weight handling and every bad input."""

from __future__ import annotations

import math

import numpy as np
import pytest

import instructmpc as im
from instructmpc.errors import InvalidParameterError, NonFiniteError, ShapeError
from tests.helpers.battery import CAP, DT, ETA, LAM, PMAX, RHO, cvxpy_battery_qp


def _mpc(h: int, **kw: object) -> im.BatteryMpc:
    return im.BatteryMpc(
        horizon=h,
        capacity_kwh=CAP,
        max_power_kw=PMAX,
        dt_h=DT,
        efficiency=ETA,
        spill_penalty=LAM,
        regularization=RHO,
        **kw,
    )


def _case(rng: np.random.Generator, S: int, h: int) -> tuple[float, np.ndarray, np.ndarray, np.ndarray]:
    soc = float(rng.choice([0.0, 1.0, rng.uniform(0, 1)], p=[0.15, 0.15, 0.7]))
    # scenarios around a common mean, some sunny (surplus) and some cloudy (deficit)
    w = rng.normal(rng.uniform(-0.15, 0.1, (S, 1)), 0.12, (S, h))
    p = rng.uniform(0.05, 3.0, S)  # deliberately not normalised
    prices = rng.choice([0.26, 0.68, 1.16], h) * rng.uniform(0.5, 2.0)
    return soc, w, p, prices


def _check_plan(plan: im.BatteryScenarioPlan, soc: float, w: np.ndarray, p: np.ndarray, prices: np.ndarray) -> None:
    """Feasibility of every recourse row and the reported costs recomputed from the rows."""
    S, h = w.shape
    kappa = PMAX * DT / CAP
    assert plan.u.shape == (S, h) and plan.soc.shape == (S, h + 1)
    assert plan.grid_serve.shape == (S, h) and plan.spill.shape == (S, h) and plan.scenario_costs.shape == (S,)
    np.testing.assert_allclose(plan.weights, p / p.sum(), rtol=1e-14)
    assert np.all(plan.u[:, 0] == plan.u0) and np.all(plan.soc[:, 0] == soc)
    np.testing.assert_allclose(
        plan.soc[:, 1:], plan.soc[:, :-1] + kappa * ETA * plan.u + w + plan.grid_serve - plan.spill, atol=1e-7
    )
    assert np.all((plan.u >= 0) & (plan.u <= 1)) and np.all((plan.soc >= 0) & (plan.soc <= 1))
    assert np.all(plan.grid_serve >= 0) and np.all(plan.grid_serve <= np.maximum(0, -w) + 1e-12)
    assert np.all(plan.spill >= 0)
    J = (
        (prices * (PMAX * DT * plan.u + CAP * plan.grid_serve)).sum(1)
        + LAM * plan.spill.sum(1)
        + RHO * (plan.u**2).sum(1)
    )
    np.testing.assert_allclose(plan.scenario_costs, J, rtol=1e-12, atol=1e-12)
    assert math.isclose(plan.cost, float(plan.weights @ J), rel_tol=1e-12, abs_tol=1e-12)


@pytest.mark.parametrize(("S", "h", "seed"), [(2, 1, 0), (2, 5, 1), (3, 12, 2), (5, 24, 3), (12, 24, 4), (12, 6, 5)])
def test_expected_cost_matches_cvxpy(S: int, h: int, seed: int) -> None:
    rng = np.random.default_rng(seed)
    mpc = _mpc(h)  # one controller over several cases: the in-place updates are exercised too
    for _ in range(4):
        soc, w, p, prices = _case(rng, S, h)
        plan = mpc.solve_scenarios(soc, w, p, prices)
        assert plan.status == "solved" and not plan.is_fallback, plan
        ref, u_ref = cvxpy_battery_qp(soc, w, prices, p)
        u0_ref = u_ref[0, 0]
        assert math.isclose(plan.cost, ref, rel_tol=1e-6, abs_tol=1e-9), (plan.cost, ref)
        assert abs(plan.u0 - u0_ref) < 2e-4, (plan.u0, u0_ref)
        _check_plan(plan, soc, w, p, prices)


def test_hedging_differs_from_the_mean_and_is_bounded_by_perfect_information() -> None:
    """The expected cost lies between the perfect-information bound Σ p_s J*_s (each scenario
    solved alone) and the cost of committing to the mean forecast's u0 (computed by cvxpy)."""
    h = 24
    prices = np.r_[np.full(8, 0.25), np.full(16, 1.1)]
    sunny = np.r_[np.full(8, -0.02), np.full(8, 0.15), np.full(8, -0.1)]
    cloudy = np.r_[np.full(8, -0.02), np.full(8, -0.03), np.full(8, -0.1)]
    w = np.stack([sunny, cloudy])
    p = np.array([0.5, 0.5])
    mpc = _mpc(h)
    plan = mpc.solve_scenarios(0.2, w, p, prices)
    bound = sum(pi * _mpc(h).solve(0.2, ws, prices).cost for pi, ws in zip(p, w, strict=True))
    assert plan.cost >= bound - 1e-7
    u0_mean = _mpc(h).solve(0.2, p @ w, prices).u[0]

    # the expected cost of fixing u0 to the mean-forecast decision, recourse optimal per scenario
    total, _ = cvxpy_battery_qp(0.2, w, prices, p, u0=u0_mean)
    assert plan.cost <= total + 1e-6
    # on this instance the hedge is a different decision, and strictly cheaper in expectation
    assert abs(plan.u0 - u0_mean) > 1e-2 and plan.cost < total - 1e-4, (plan.u0, u0_mean, plan.cost, total)


def test_one_scenario_equals_solve() -> None:
    rng = np.random.default_rng(11)
    for h in (1, 7, 24):
        mpc = _mpc(h)
        for _ in range(5):
            soc, w, _, prices = _case(rng, 1, h)
            single = mpc.solve(soc, w[0], prices)
            one = mpc.solve_scenarios(soc, w, [2.5], prices)  # any positive weight: normalised to 1
            assert one.u0 == single.u[0]
            np.testing.assert_allclose(one.u[0], single.u, rtol=0, atol=1e-14)
            np.testing.assert_allclose(one.soc[0], single.soc, rtol=0, atol=1e-14)
            np.testing.assert_allclose(one.grid_serve[0], single.grid_serve, rtol=0, atol=1e-14)
            np.testing.assert_allclose(one.spill[0], single.spill, rtol=0, atol=1e-14)
            assert math.isclose(one.cost, single.cost, rel_tol=1e-13, abs_tol=1e-14)
            assert one.weights.tolist() == [1.0] and one.status == single.status


def test_zero_weight_scenarios_drop_out() -> None:
    """A scenario of weight 0 does not move the optimum (every scenario stays feasible for any
    u0): the plan equals the one without it, and its own row is a feasible plan starting at u0."""
    rng = np.random.default_rng(12)
    h = 12
    mpc = _mpc(h)
    soc, w, p, prices = _case(rng, 4, h)
    p[[1, 3]] = 0.0
    plan = mpc.solve_scenarios(soc, w, p, prices)
    kept = _mpc(h).solve_scenarios(soc, w[[0, 2]], p[[0, 2]], prices)
    assert plan.u0 == kept.u0 and math.isclose(plan.cost, kept.cost, rel_tol=1e-14)
    ref, u_ref = cvxpy_battery_qp(soc, w[[0, 2]], prices, p[[0, 2]])
    u0_ref = u_ref[0, 0]
    assert math.isclose(plan.cost, ref, rel_tol=1e-6, abs_tol=1e-9) and abs(plan.u0 - u0_ref) < 2e-4
    assert plan.weights[1] == 0.0 and plan.weights[3] == 0.0
    _check_plan(plan, soc, w, p, prices)
    # one positive weight among zeros: the deterministic solve of that scenario
    only = mpc.solve_scenarios(soc, w, [0.0, 0.0, 1.0, 0.0], prices)
    assert math.isclose(only.cost, mpc.solve(soc, w[2], prices).cost, rel_tol=1e-13)


def test_weights_are_normalised_and_reuse_equals_a_fresh_solver() -> None:
    rng = np.random.default_rng(13)
    h, S = 24, 6
    reused = _mpc(h)
    for _ in range(8):
        soc, w, p, prices = _case(rng, S, h)
        a = reused.solve_scenarios(soc, w, p, prices)
        b = _mpc(h).solve_scenarios(soc, w, p * 1e6, prices)
        assert math.isclose(a.cost, b.cost, rel_tol=1e-7, abs_tol=1e-9)
        assert abs(a.u0 - b.u0) < 1e-6
        assert math.isclose(float(a.weights.sum()), 1.0, rel_tol=1e-15)
    # huge finite weights do not overflow the normalisation
    big = reused.solve_scenarios(0.5, np.zeros((2, h)), [1e308, 1e308], np.ones(h))
    assert big.weights.tolist() == [0.5, 0.5]


def test_non_contiguous_and_list_inputs() -> None:
    h = 6
    mpc = _mpc(h)
    w = np.linspace(-0.2, 0.2, 3 * h * 2).reshape(3, 2 * h)[:, ::2]  # strided
    p = np.asarray([[1.0, 9.0]] * 3)[:, 0]
    prices = np.linspace(0.3, 1.2, h)
    a = mpc.solve_scenarios(0.4, w, p, prices)
    b = mpc.solve_scenarios(0.4, np.ascontiguousarray(w).tolist(), [1, 1, 1], list(prices))
    assert math.isclose(a.cost, b.cost, rel_tol=1e-12) and a.u0 == b.u0


H4 = 4
GOOD_W = [[0.0] * H4, [-0.1] * H4]


@pytest.mark.parametrize(
    ("soc", "w", "p", "prices", "exc", "arg"),
    [
        (0.5, np.zeros((0, H4)), [], [1.0] * H4, ShapeError, "w_scen"),  # S = 0
        (0.5, [[0.0] * 3] * 2, [1, 1], [1.0] * H4, ShapeError, "w_scen"),  # wrong horizon
        (0.5, [0.0] * H4, [1.0], [1.0] * H4, ShapeError, "w_scen"),  # 1-D
        (0.5, [GOOD_W], [1, 1], [1.0] * H4, ShapeError, "w_scen"),  # 3-D
        (0.5, GOOD_W, [1.0], [1.0] * H4, ShapeError, "weights"),  # mismatched length
        (0.5, GOOD_W, [1.0, 1.0, 1.0], [1.0] * H4, ShapeError, "weights"),
        (0.5, GOOD_W, [[1.0, 1.0]], [1.0] * H4, ShapeError, "weights"),
        (0.5, GOOD_W, [1.0, -0.5], [1.0] * H4, InvalidParameterError, "weights"),  # negative
        (0.5, GOOD_W, [0.0, 0.0], [1.0] * H4, InvalidParameterError, "weights"),  # zero sum
        (0.5, GOOD_W, [1.0, float("nan")], [1.0] * H4, NonFiniteError, "weights"),
        (0.5, GOOD_W, [1.0, float("inf")], [1.0] * H4, NonFiniteError, "weights"),
        (0.5, [[0.0, float("nan"), 0.0, 0.0], [0.0] * H4], [1, 1], [1.0] * H4, NonFiniteError, "w_scen"),
        (0.5, [[0.0] * H4, [0.0, 0.0, 0.0, -float("inf")]], [1, 1], [1.0] * H4, NonFiniteError, "w_scen"),
        (0.5, GOOD_W, [1, 1], [1.0] * 5, ShapeError, "prices"),  # wrong horizon
        (0.5, GOOD_W, [1, 1], [1.0, float("nan"), 1.0, 1.0], NonFiniteError, "prices"),
        (1.5, GOOD_W, [1, 1], [1.0] * H4, InvalidParameterError, "soc"),
        (float("nan"), GOOD_W, [1, 1], [1.0] * H4, InvalidParameterError, "soc"),
        ("x", GOOD_W, [1, 1], [1.0] * H4, InvalidParameterError, "soc"),
        (0.5, [["a"] * H4] * 2, [1, 1], [1.0] * H4, InvalidParameterError, "w_scen"),
    ],
)
def test_bad_inputs_raise_typed_value_errors(
    soc: object, w: object, p: object, prices: object, exc: type, arg: str
) -> None:
    mpc = _mpc(H4)
    with pytest.raises(exc, match=arg) as info:
        mpc.solve_scenarios(soc, w, p, prices)
    assert isinstance(info.value, ValueError) and isinstance(info.value, im.MpcError)
    assert info.value.argument == arg


def test_nonfinite_error_reports_the_flat_index() -> None:
    w = np.zeros((3, H4))
    w[2, 1] = np.nan
    with pytest.raises(NonFiniteError) as info:
        _mpc(H4).solve_scenarios(0.5, w, [1, 1, 1], np.ones(H4))
    assert info.value.index == 2 * H4 + 1


def test_failed_solve_returns_safe_fallback() -> None:
    h = 24
    w = np.stack([np.r_[np.full(8, -0.05), np.full(16, -0.1)], np.r_[np.full(8, 0.02), np.full(16, 0.1)]])
    prices = np.r_[np.full(8, 0.3), np.full(16, 1.2)]
    bad = _mpc(h, max_iter=1)
    p = bad.solve_scenarios(0.1, w, [0.3, 0.7], prices)
    assert p.status == "fallback_zero" and p.is_fallback and p.solver_status == "MaxIterations"
    assert p.u0 == 0.0 and np.all(p.u == 0)
    for arr in (p.u, p.soc, p.grid_serve, p.spill, p.scenario_costs):
        assert np.all(np.isfinite(arr))
    assert np.all((p.soc >= 0) & (p.soc <= 1)) and math.isfinite(p.cost)
    # a previous plan (from `solve` or `solve_scenarios`) of the same controller is shifted
    assert bad.solve_scenarios(0.1, w, [0.3, 0.7], prices).status == "fallback_shifted"
    bad.reset()
    assert bad.solve_scenarios(0.1, w, [0.3, 0.7], prices).status == "fallback_zero"
    # one controller: a solved plan, then a failed solve (prices so badly scaled that Clarabel
    # declares the problem infeasible) falls back to that plan's u shifted by one step
    mpc = _mpc(h)
    good = mpc.solve(0.1, w[0], prices)
    assert good.status == "solved"
    assert np.any(good.u[1:] > 0.1)  # a plan whose shift differs from u = 0
    shifted = mpc.solve_scenarios(0.1, w, [0.3, 0.7], prices * 1e12)
    assert shifted.status == "fallback_shifted" and shifted.is_fallback, shifted.solver_status
    assert shifted.u0 == good.u[1]
    np.testing.assert_allclose(shifted.u, np.tile(np.r_[good.u[1:], 0.0], (2, 1)), rtol=0, atol=1e-12)
    assert np.all((shifted.soc >= 0) & (shifted.soc <= 1)) and math.isfinite(shifted.cost)
