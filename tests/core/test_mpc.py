"""LqMpc against independent references: a dense least-squares solution of the finite-horizon
problem, scipy's DARE, the cost-gap identity, and the offline optimum as one big QP."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
import scipy.linalg as sl

import instructmpc as im

K = 10


def _psd_sqrt(M: np.ndarray) -> np.ndarray:
    vals, vecs = np.linalg.eigh((M + M.T) / 2)
    return (vecs * np.sqrt(np.clip(vals, 0, None))) @ vecs.T


def dense_finite_horizon(A, B, Q, R, P, x0, w_hat) -> np.ndarray:
    """All h inputs of min sum_{j<h} x_j'Qx_j + u_j'Ru_j + x_h'Px_h, x_{j+1} = A x_j + B u_j + w_j,
    solved as one weighted least-squares problem over the stacked inputs."""
    n, m = B.shape
    h = w_hat.shape[0]
    # x_j = Phi_j x0 + sum_i Gam_{j,i} u_i + c_j, built column by column.
    Phi = [np.linalg.matrix_power(A, j) for j in range(h + 1)]
    rows_u, rows_c = [], []
    for j in range(h + 1):
        Gu = np.zeros((n, h * m))
        c = Phi[j] @ x0
        for i in range(j):
            Gu[:, i * m : (i + 1) * m] = Phi[j - 1 - i] @ B
            c = c + Phi[j - 1 - i] @ w_hat[i]
        rows_u.append(Gu)
        rows_c.append(c)
    blocks, rhs = [], []
    for j in range(h + 1):
        W = _psd_sqrt(P if j == h else Q)
        blocks.append(W @ rows_u[j])
        rhs.append(-W @ rows_c[j])
    Rs = np.linalg.cholesky(R).T
    for i in range(h):
        blk = np.zeros((m, h * m))
        blk[:, i * m : (i + 1) * m] = Rs
        blocks.append(blk)
        rhs.append(np.zeros(m))
    U, *_ = np.linalg.lstsq(np.vstack(blocks), np.concatenate(rhs), rcond=None)
    return U.reshape(h, m)


@pytest.fixture(scope="module")
def mpc(robot_lq) -> im.LqMpc:
    return im.LqMpc(*robot_lq, horizon=K)


def test_matrices_match_their_definitions(mpc, robot_lq) -> None:
    A, B, Q, R = robot_lq
    P = sl.solve_discrete_are(A, B, Q, R)
    S = R + B.T @ P @ B
    Kg = np.linalg.solve(S, B.T @ P @ A)
    F = A - B @ Kg
    assert np.allclose(mpc.P, P, rtol=1e-9, atol=1e-12)
    assert np.allclose(mpc.S, S, rtol=1e-9)
    assert np.allclose(mpc.K, Kg, rtol=1e-9, atol=1e-12)
    assert np.allclose(mpc.F, F, rtol=1e-9, atol=1e-12)
    assert np.allclose(mpc.H, B @ np.linalg.solve(S, B.T), rtol=1e-9, atol=1e-14)
    for j in range(K):
        Gj = np.linalg.solve(S, B.T @ np.linalg.matrix_power(F.T, j) @ P)
        assert np.allclose(mpc.gains[j], Gj, rtol=1e-8, atol=1e-12)
    assert mpc.horizon == K and mpc.state_dim == 4 and mpc.input_dim == 2


@pytest.mark.parametrize("h", [0, 1, 4, K])
def test_act_equals_dense_finite_horizon_problem(mpc, robot_lq, h: int) -> None:
    A, B, Q, R = robot_lq
    rng = np.random.default_rng(h)
    P = sl.solve_discrete_are(A, B, Q, R)
    for _ in range(5):
        x = rng.normal(size=4)
        w_hat = rng.normal(scale=0.5, size=(h, 4))
        u = mpc.act(x, w_hat)
        if h == 0:
            ref = -np.linalg.solve(R + B.T @ P @ B, B.T @ P @ A @ x)  # one step, terminal P
        else:
            ref = dense_finite_horizon(A, B, Q, R, P, x, w_hat)[0]
        assert np.allclose(u, ref, rtol=1e-9, atol=1e-9)


def test_act_random_system_dense(robot_lq) -> None:
    rng = np.random.default_rng(7)
    n, m, k = 5, 3, 6
    A = rng.normal(size=(n, n))
    A *= 1.3 / np.abs(np.linalg.eigvals(A)).max()
    B, Q, R = rng.normal(size=(n, m)), np.eye(n), 0.5 * np.eye(m)
    mpc = im.LqMpc(A, B, Q, R, horizon=k)
    P = sl.solve_discrete_are(A, B, Q, R)
    x, w_hat = rng.normal(size=n), rng.normal(size=(k, n))
    assert np.allclose(mpc.act(x, w_hat), dense_finite_horizon(A, B, Q, R, P, x, w_hat)[0], rtol=1e-9, atol=1e-9)


def robot_wind(T: int, rng: np.random.Generator) -> np.ndarray:
    """Disturbances of the paper's robot plant (path increments plus wind gusts)."""
    gusts = (20, 25, 32, 35, 40, 84, 133, 145, 158, 215)
    t = np.arange(T + 1)
    y = np.stack([2 * np.sin(t / 38.2) ** 3, 2 * np.cos(t / 38.2) ** 3], 1)
    z = rng.uniform(-2, 2, size=(T, 2))
    for g in gusts:
        if g < T:
            z[g] = rng.uniform(-45, 45, size=2)
    w = np.zeros((T, 4))
    w[:, :2] = y[:-1] - y[1:]
    w[:, 2:] = -0.2 * z
    return w


def test_cost_gap_identity_with_noisy_predictions(mpc) -> None:
    rng = np.random.default_rng(1)
    T = 240
    w = robot_wind(T, rng)
    w_hat = im.perfect_predictions(w, K) + rng.normal(scale=0.3, size=(T, K, 4))
    x0 = np.array([0.5, -0.3, 0.1, 0.0])
    r = mpc.rollout(x0, w, w_hat)
    J = mpc.optimal_cost(x0, w)
    gap = mpc.regret_terms(w, w_hat)
    assert gap.shape == (T,) and np.all(gap >= 0)
    assert abs((r.total_cost - J) - gap.sum()) <= 1e-8 * r.total_cost
    assert r.states.shape == (T + 1, 4) and r.inputs.shape == (T, 2) and r.stage_costs.shape == (T,)
    # Total = stage costs + terminal cost, recomputed independently from the trajectory.
    xs, us = r.states, r.inputs
    stage = np.einsum("ti,ij,tj->t", xs[:-1], mpc.Q, xs[:-1]) + np.einsum("ti,ij,tj->t", us, mpc.R, us)
    assert np.allclose(r.stage_costs, stage, rtol=1e-12)
    assert np.isclose(r.total_cost, stage.sum() + xs[-1] @ mpc.P @ xs[-1], rtol=1e-12)
    # The trajectory follows the plant.
    assert np.allclose(xs[1:], xs[:-1] @ mpc.A.T + us @ mpc.B.T + w, atol=1e-12)


def test_optimal_cost_is_the_offline_qp(robot_lq) -> None:
    """J* equals the minimum over all T inputs of the full-information problem (one dense LS)."""
    A, B, Q, R = robot_lq
    T = 40
    mpc = im.LqMpc(A, B, Q, R, horizon=3)
    rng = np.random.default_rng(2)
    w = robot_wind(T, rng)
    x0 = np.array([0.2, 0.1, 0.0, -0.1])
    P = sl.solve_discrete_are(A, B, Q, R)
    U = dense_finite_horizon(A, B, Q, R, P, x0, w)
    x, cost = x0.copy(), 0.0
    for t in range(T):
        cost += x @ Q @ x + U[t] @ R @ U[t]
        x = A @ x + B @ U[t] + w[t]
    cost += x @ P @ x
    assert np.isclose(mpc.optimal_cost(x0, w), cost, rtol=1e-9)


def test_exact_predictions_with_horizon_at_least_T_reach_optimum(robot_lq) -> None:
    rng = np.random.default_rng(3)
    T = 60
    w = robot_wind(T, rng)
    for k in (T, T + 5):
        mpc = im.LqMpc(*robot_lq, horizon=k)
        x0 = np.zeros(4)
        r = mpc.rollout(x0, w, im.perfect_predictions(w, k))
        assert np.isclose(r.total_cost, mpc.optimal_cost(x0, w), rtol=1e-10)


def test_more_exact_predictions_never_hurt(robot_lq) -> None:
    rng = np.random.default_rng(4)
    T = 240
    w = robot_wind(T, rng)
    x0 = np.zeros(4)
    costs = [
        im.LqMpc(*robot_lq, horizon=k).rollout(x0, w, im.perfect_predictions(w, k)).total_cost for k in range(1, 11)
    ]
    classic = im.LqMpc(*robot_lq, horizon=1).rollout(x0, w, np.zeros((T, 1, 4))).total_cost
    J = im.LqMpc(*robot_lq, horizon=1).optimal_cost(x0, w)
    assert classic > costs[0]
    assert all(a >= b - 1e-9 for a, b in itertools.pairwise(costs))
    assert costs[-1] >= J - 1e-9


def test_strided_and_fortran_inputs_match_c_order(mpc, robot_lq) -> None:
    rng = np.random.default_rng(5)
    T = 50
    w = robot_wind(T, rng)
    w_hat = rng.normal(size=(T, K, 4))
    x0 = rng.normal(size=4)
    ref = mpc.rollout(x0, w, w_hat)
    # Fortran order, a strided view of a larger array, and a reversed view.
    w_f = np.asfortranarray(w)
    big = np.zeros((T, 2 * K, 8))
    big[:, ::2, ::2] = w_hat
    w_hat_view = big[:, ::2, ::2]
    x0_view = np.concatenate([x0[::-1], x0[::-1]])[3::-1]
    assert not w_hat_view.flags.c_contiguous and not w_f.flags.c_contiguous
    got = mpc.rollout(x0_view, w_f, w_hat_view)
    assert np.array_equal(got.states, ref.states)
    assert got.total_cost == ref.total_cost
    assert np.array_equal(mpc.regret_terms(w_f, w_hat_view), mpc.regret_terms(w, w_hat))
    assert mpc.optimal_cost(x0_view, w_f) == mpc.optimal_cost(x0, w)
    A, B, Q, R = robot_lq
    assert np.array_equal(im.LqMpc(np.asfortranarray(A), B.copy(order="F"), Q, R, horizon=K).P, mpc.P)
    assert np.array_equal(mpc.act(x0_view, w_hat_view[0, :3]), mpc.act(x0, w_hat[0, :3].copy()))


def test_rollout_batch_equals_single_rollouts_and_threads(mpc) -> None:
    rng = np.random.default_rng(6)
    E, T = 12, 80
    w = np.stack([robot_wind(T, rng) for _ in range(E)])
    w_hat = rng.normal(scale=0.2, size=(E, T, K, 4))
    x0 = rng.normal(size=(E, 4))
    costs = mpc.rollout_batch(x0, w, w_hat)
    single = [mpc.rollout(x0[e], w[e], w_hat[e]).total_cost for e in range(E)]
    assert np.array_equal(costs, single)
    assert np.array_equal(mpc.rollout_batch(x0, w, w_hat, threads=1), costs)
    assert np.array_equal(mpc.rollout_batch(x0, w, w_hat, threads=2), costs)


def test_bad_inputs_name_the_argument(mpc) -> None:
    T = 5
    w, w_hat, x0 = np.zeros((T, 4)), np.zeros((T, K, 4)), np.zeros(4)
    with pytest.raises(im.ShapeError, match=r"w_hat.*horizon"):
        mpc.rollout(x0, w, np.zeros((T, K - 1, 4)))
    with pytest.raises(im.ShapeError, match="w_hat"):
        mpc.rollout(x0, w, np.zeros((T + 1, K, 4)))
    with pytest.raises(im.ShapeError, match="x0"):
        mpc.rollout(np.zeros(3), w, w_hat)
    with pytest.raises(im.ShapeError, match="w"):
        mpc.optimal_cost(x0, np.zeros((T, 3)))
    bad = w_hat.copy()
    bad[2, 3, 1] = np.nan
    with pytest.raises(im.NonFiniteError, match="w_hat"):
        mpc.rollout(x0, w, bad)
    with pytest.raises(im.ShapeError, match="w_hat"):
        mpc.act(x0, np.zeros((K + 1, 4)))
    with pytest.raises(im.NonFiniteError, match="x"):
        mpc.act(np.array([0, np.inf, 0, 0]))
    with pytest.raises(im.InvalidHorizonError):
        im.LqMpc(mpc.A, mpc.B, mpc.Q, mpc.R, horizon=0)
    with pytest.raises(im.InvalidParameterError, match="horizon"):
        im.LqMpc(mpc.A, mpc.B, mpc.Q, mpc.R, horizon=2.5)
    with pytest.raises(im.InvalidParameterError, match="threads"):
        mpc.rollout_batch(x0[None], w[None], w_hat[None], threads=0)
    with pytest.raises(im.ShapeError, match="w"):
        mpc.rollout_batch(np.zeros((2, 4)), np.zeros((3, T, 4)), np.zeros((2, T, K, 4)))
    with pytest.raises(im.NumericalOverflowError):
        mpc.rollout(np.full(4, 1e300), w, w_hat)
    for err in (im.ShapeError, im.NonFiniteError, im.InvalidHorizonError, im.NotStabilizableError):
        assert issubclass(err, im.MpcError) and issubclass(err, ValueError)


def test_zero_length_episode(mpc) -> None:
    x0 = np.array([1.0, 0, 0, 0])
    r = mpc.rollout(x0, np.zeros((0, 4)), np.zeros((0, K, 4)))
    assert r.states.shape == (1, 4) and r.inputs.shape == (0, 2)
    assert np.isclose(r.total_cost, x0 @ mpc.P @ x0)
