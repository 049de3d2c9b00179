"""Fuzzing every binding of the control core with random shapes and values: only the
package's typed exceptions may come out, never a crash, a panic or another exception type."""

from __future__ import annotations

from typing import Any

import numpy as np
from hypothesis import given
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

import instructmpc as im
from instructmpc._core import TheoryCore

floats = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True, width=64),
    st.floats(-3, 3),
    st.sampled_from([0.0, 1.0, -1.0, 1e300, -1e-300]),
)
dims = st.integers(0, 5)


def arrays(max_dims: int = 4) -> st.SearchStrategy[Any]:
    arr = hnp.arrays(
        dtype=st.sampled_from([np.float64, np.float32, np.int64, np.bool_]),
        shape=hnp.array_shapes(min_dims=0, max_dims=max_dims, min_side=0, max_side=5),
        elements=None,
    )
    f64 = hnp.arrays(
        np.float64, hnp.array_shapes(min_dims=0, max_dims=max_dims, min_side=0, max_side=5), elements=floats
    )
    odd = st.sampled_from([None, "abc", [[1, 2], [3]], np.array([1j]), object(), 3, 2.5])
    return st.one_of(f64, f64, arr, odd)


def square(n: int) -> st.SearchStrategy[np.ndarray]:
    return hnp.arrays(np.float64, (n, n), elements=floats)


def call(f, *args, **kw) -> None:
    try:
        f(*args, **kw)
    except im.MpcError as e:
        if not str(e):  # typed errors carry a message
            raise AssertionError(f"{type(e).__name__} without a message") from e
    except TypeError:
        # Wrong Python types for non-array parameters (e.g. a str for threads) stay TypeErrors.
        pass


@given(arrays(3), arrays(3), arrays(3), arrays(3))
def test_fuzz_solve_dare_any_input(A, B, Q, R) -> None:
    call(im.solve_dare, A, B, Q, R)


@given(
    st.integers(1, 5).flatmap(
        lambda n: st.tuples(square(n), hnp.arrays(np.float64, (n, 2), elements=floats), square(n), square(2))
    )
)
def test_fuzz_solve_dare_well_shaped(mats) -> None:
    call(im.solve_dare, *mats)


@given(st.one_of(st.integers(-3, 12), st.floats(), st.none(), st.booleans(), st.integers(2**62, 2**70)))
def test_fuzz_horizon(horizon) -> None:
    A, B = np.eye(2), np.eye(2)
    call(im.LqMpc, A, B, np.eye(2), np.eye(2), horizon)


MPC = im.LqMpc(
    np.array([[1, 0, 0.2, 0], [0, 1, 0, 0.2], [0, 0, 1, 0], [0, 0, 0, 1.0]]),
    np.array([[0, 0], [0, 0], [0.2, 0], [0, 0.2]]),
    np.diag([1.0, 1, 0, 0]),
    0.01 * np.eye(2),
    horizon=3,
)


def episode(e: int | None = None) -> st.SearchStrategy[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """Mostly well-shaped (sometimes off by one) episodes with arbitrary values."""

    def build(T: int, dx: int, dk: int, dn: int):
        lead = () if e is None else (e,)
        return st.tuples(
            hnp.arrays(np.float64, (*lead, 4 + dx), elements=floats),
            hnp.arrays(np.float64, (*lead, T, 4), elements=floats),
            hnp.arrays(np.float64, (*lead, T, 3 + dk, 4 + dn), elements=floats),
        )

    off = st.sampled_from([0, 0, 0, 0, 1, -1])
    return st.tuples(st.integers(0, 6), off, off, off).flatmap(lambda a: build(*a))


@given(episode())
def test_fuzz_rollout(ep) -> None:
    x0, w, w_hat = ep
    call(MPC.rollout, x0, w, w_hat)
    call(MPC.optimal_cost, x0, w)
    call(MPC.regret_terms, w, w_hat)


@given(episode(e=2), st.one_of(st.none(), st.integers(-2, 4), st.just("two")))
def test_fuzz_rollout_batch(ep, threads) -> None:
    x0, w, w_hat = ep
    call(MPC.rollout_batch, x0, w, w_hat, threads=threads)


@given(arrays(2), st.one_of(st.none(), arrays(3)))
def test_fuzz_act(x, w_hat) -> None:
    call(MPC.act, x, w_hat)


@given(arrays(), arrays(), arrays())
def test_fuzz_rollout_any_input(x0, w, w_hat) -> None:
    call(MPC.rollout, x0, w, w_hat)
    call(MPC.rollout_batch, x0, w, w_hat)


scalars = st.one_of(floats, st.integers(-3, 30), st.sampled_from([None, True, "x", 2.5, -1, 0]))


@given(scalars, scalars, scalars, st.one_of(st.none(), scalars), st.one_of(st.none(), scalars))
def test_fuzz_battery_constructor(horizon, capacity, power, dt, efficiency) -> None:
    kw = {k: v for k, v in (("dt_h", dt), ("efficiency", efficiency)) if v is not None}
    call(im.BatteryMpc, horizon=horizon, capacity_kwh=capacity, max_power_kw=power, **kw)


BATTERY = im.BatteryMpc(horizon=4, capacity_kwh=10.0, max_power_kw=3.0)


@given(scalars, arrays(2), arrays(2))
def test_fuzz_battery_solve(soc, w_hat, prices) -> None:
    try:
        plan = BATTERY.solve(soc, w_hat, prices)
    except (im.MpcError, TypeError):
        return
    # Whatever the inputs, a returned plan is finite (a failed solve falls back, never NaN).
    for part in (plan.u, plan.soc, plan.grid_serve, plan.spill):
        assert np.all(np.isfinite(part))
    assert np.isfinite(plan.cost)


@given(scalars, arrays(3), arrays(2), arrays(2))
def test_fuzz_battery_solve_scenarios_any_input(soc, w_scen, weights, prices) -> None:
    try:
        plan = BATTERY.solve_scenarios(soc, w_scen, weights, prices)
    except (im.MpcError, TypeError):
        return
    for part in (plan.u, plan.soc, plan.grid_serve, plan.spill, plan.scenario_costs, plan.weights):
        assert np.all(np.isfinite(part))
    assert np.isfinite(plan.cost)


@given(
    st.floats(0, 1),
    hnp.arrays(np.float64, st.tuples(st.integers(1, 6), st.just(4)), elements=floats),
    st.data(),
)
def test_fuzz_battery_solve_scenarios_well_shaped(soc, w_scen, data) -> None:
    """Right shapes, wild values (huge, tiny, NaN/inf, zero weights): a typed error or a finite
    plan whose rows start at u0 and whose weights sum to 1."""
    S = w_scen.shape[0]
    weights = data.draw(hnp.arrays(np.float64, (S,), elements=st.one_of(floats, st.floats(0, 5))))
    prices = data.draw(hnp.arrays(np.float64, (4,), elements=st.one_of(floats, st.floats(-1, 2))))
    try:
        plan = BATTERY.solve_scenarios(soc, w_scen, weights, prices)
    except im.MpcError as e:
        if not (isinstance(e, ValueError) and e.argument in ("w_scen", "weights", "prices", "cost")):
            raise AssertionError(f"unexpected {type(e).__name__} naming {e.argument!r}") from e
        return
    assert np.isfinite(plan.cost)
    for part in (plan.u, plan.soc, plan.grid_serve, plan.spill, plan.scenario_costs):
        assert np.all(np.isfinite(part))
    assert np.all(plan.u[:, 0] == plan.u0) and abs(plan.weights.sum() - 1) < 1e-12


@given(
    st.tuples(st.integers(1, 4), st.integers(0, 8), st.integers(0, 4), st.integers(1, 3)).flatmap(
        lambda a: st.tuples(
            hnp.arrays(np.float64, (a[0], a[1], 4), elements=floats),
            hnp.arrays(np.float64, (a[0], a[1], a[3] + a[2] % 2), elements=floats),
            hnp.arrays(np.float64, (a[3], 3, 4 - a[2] // 4), elements=floats),
        )
    ),
    st.sampled_from(["tailored", "mse", "mae", "l2", 3]),
    scalars,
    scalars,
)
def test_fuzz_theory_core(data, loss, radius, grad_bound) -> None:
    w, phi, theta0 = data
    core = TheoryCore(MPC.A, MPC.B, MPC.Q, MPC.R, 3)
    call(core.online_batch, loss, w, phi, theta0, radius, grad_bound)
    call(core.disturbance_sums, w[0])
    call(core.loss_grad, loss, w[0][:3], phi[0][0] if phi.shape[1] else phi[0], theta0)
    with np.errstate(over="ignore", invalid="ignore"):
        norms = np.abs(phi[0]).sum(axis=-1)
    call(core.tailored_loss_discrepancy, w[0], norms)


@given(arrays(), arrays(), arrays(), arrays())
def test_fuzz_theory_core_any_input(w, phi, theta0, phi_norms) -> None:
    core = TheoryCore(MPC.A, MPC.B, MPC.Q, MPC.R, 3)
    call(core.online_batch, "tailored", w, phi, theta0, 1.0, 1.0)
    call(core.loss_grad, "mse", w, phi, theta0)
    call(core.tailored_loss_discrepancy, w, phi_norms)
    call(core.disturbance_sums, w)
