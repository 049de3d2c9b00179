"""Theory mode on chained episodes: one learner over episodes played one after another.

Checked against independent references: a plain numpy loop of the algorithm, the cost-gap
terms of ``LqMpc.regret_terms`` / closed-loop rollouts, cvxpy for θ* in hindsight, and
Theorem 1's formula written out by hand."""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np
import pytest

from instructmpc.errors import InvalidParameterError, ShapeError
from instructmpc.experiments import theory as exp
from instructmpc.theory import (
    LOSSES,
    ParameterBall,
    TheorySystem,
    gradient_bounds_chained,
    hindsight_theta,
    learning_rates,
    loss_discrepancies_chained,
    regret_and_bound_chained,
    regret_quadratic_chained,
    regret_terms_chained,
    theorem1_bound,
    theorem1_bound_with_rates,
)
from tests.helpers.deps import require

K = 4
LENGTHS = (7, 12, 9)


@pytest.fixture(scope="module")
def plant() -> exp.Plant:
    return exp.robot_plant()


def _system(plant: exp.Plant, p: int, k: int = K) -> TheorySystem:
    return TheorySystem(plant.A, plant.B, plant.Q, plant.R, k, p)


def _data(plant: exp.Plant, lengths: tuple[int, ...], p: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Robot wind disturbances of each episode (own sample per episode) and small random
    features, concatenated in play order: w (S, n), phi (S, p)."""
    rng = np.random.default_rng(seed)
    ws = [plant.process.sample(1, T, rng).w[0] for T in lengths]
    w = np.concatenate(ws)
    phi = rng.uniform(-1.0, 1.0, size=(w.shape[0], p))
    return w, phi


def _slices(lengths: tuple[int, ...]) -> list[slice]:
    ends = np.cumsum(lengths)
    return [slice(int(b - n), int(b)) for n, b in zip(lengths, ends, strict=True)]


def _v_numpy(sys: TheorySystem, w_e: np.ndarray) -> np.ndarray:
    """v_t = P w_t + F' v_{t+1} within one episode, (T_e, n) (independent of Rust)."""
    v = np.zeros((w_e.shape[0] + 1, sys.n))
    for t in range(w_e.shape[0] - 1, -1, -1):
        v[t] = sys.P @ w_e[t] + sys.F.T @ v[t + 1]
    return v[:-1]


# ---------------------------------------------------------------- the online loop
@pytest.mark.parametrize("loss", LOSSES)
def test_chained_rust_loop_equals_numpy_reference(plant: exp.Plant, loss: str) -> None:
    p = 4
    sys = _system(plant, p)
    w, phi = _data(plant, LENGTHS, p, 1)
    ball = ParameterBall(0.3)  # small: the projection is active
    G = float(gradient_bounds_chained(sys, loss, w, phi, LENGTHS, ball).max())
    theta0 = ball.project(np.random.default_rng(2).standard_normal(sys.model.shape))
    res = sys.online(loss, w, phi, ball, G, theta0=theta0, episode_lengths=LENGTHS)
    ref_w_hat, ref_theta = sys.online_reference_chained(loss, w, phi, LENGTHS, ball, G, theta0=theta0)
    assert res.w_hat.shape == (1, sum(LENGTHS), K, 4) and res.theta_final.shape == (1, p, K, 4)
    np.testing.assert_allclose(res.w_hat[0], ref_w_hat, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(res.theta_final[0], ref_theta, rtol=1e-12, atol=1e-12)
    assert np.linalg.norm(res.theta_final[0]) <= 0.3 * (1 + 1e-12)
    assert np.nanmax(res.grad_norms) <= G * (1 + 1e-12)
    # the window is cut at each episode's end: the last step of episode 0 predicts one step
    assert np.all(res.w_hat[0, LENGTHS[0] - 1, 1:] == 0.0) and np.any(res.w_hat[0, LENGTHS[0] - 1, 0] != 0.0)
    # θ carries over: episode 1 of the chain is not a fresh run from θ_0
    s1 = _slices(LENGTHS)[1]
    fresh = sys.online(loss, w[s1], phi[s1], ball, G, theta0=theta0).w_hat[0]
    assert not np.allclose(fresh, res.w_hat[0, s1])
    # losses of every step: L_t(θ_t) on the cut window, from the predictions made
    for t, h in enumerate(np.concatenate([np.minimum(K, n - np.arange(n)) for n in LENGTHS])):
        ww = w[t : t + h]
        e = ww - res.w_hat[0, t, :h]
        if loss == "tailored":
            psi = np.einsum("jab,jb->a", sys.M[:h], e)
            want = psi @ sys.H @ psi
        elif loss == "mse":
            want = np.sum(e * e)
        else:
            want = np.sum(np.abs(e))
        assert res.losses[0, t] == pytest.approx(want, rel=1e-10, abs=1e-14)


@pytest.mark.parametrize("loss", LOSSES)
def test_one_episode_chain_equals_single_episode_run(plant: exp.Plant, loss: str) -> None:
    p = 3
    sys = _system(plant, p)
    w, phi = _data(plant, (23,), p, 3)
    ball = ParameterBall(0.5)
    G = float(sys.gradient_bounds(loss, w, phi, ball).max())
    a = sys.online(loss, w, phi, ball, G)
    b = sys.online(loss, w, phi, ball, G, episode_lengths=[23])
    for name in ("w_hat", "losses", "grad_norms", "theta_final"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)


def test_loss_grad_prediction_is_the_theta_gradient_per_feature(plant: exp.Plant) -> None:
    p = 5
    sys = _system(plant, p)
    rng = np.random.default_rng(4)
    phi = rng.standard_normal(p)
    theta = rng.standard_normal(sys.model.shape)
    for h in (K, 2):
        ww = rng.standard_normal((h, 4))
        w_hat = np.einsum("p,pjn->jn", phi, theta)[:h]
        for loss in LOSSES:
            val, g_pred = sys.core.loss_grad_prediction(loss, ww, w_hat)
            val_t, g_theta = sys.loss_grad(loss, ww, phi, theta)
            assert val == pytest.approx(sys.loss_reference(loss, ww, phi, theta), rel=1e-12)
            assert val == pytest.approx(val_t, rel=1e-12)
            np.testing.assert_allclose(np.einsum("p,jn->pjn", phi, g_pred), g_theta[:, :h], rtol=1e-12, atol=1e-14)


# ---------------------------------------------------------------- the regret quadratic
@pytest.mark.parametrize("upto", [None, 19, 13, 3])
def test_regret_quadratic_chained_value_equals_cost_gap_terms(plant: exp.Plant, upto: int | None) -> None:
    """19 = end of episode 1, 13 and 3 are inside episodes 1 and 0."""
    p = 5
    sys = _system(plant, p)
    w, phi = _data(plant, LENGTHS, p, 5)
    quad = regret_quadratic_chained(sys, w, phi, LENGTHS, upto=upto)
    cut = sum(LENGTHS) if upto is None else upto
    rng = np.random.default_rng(6)
    for _ in range(3):
        theta = rng.standard_normal(sys.model.shape)
        terms = np.concatenate(
            [np.asarray(sys.mpc.regret_terms(w[s], sys.model.predict(phi[s], theta))) for s in _slices(LENGTHS)]
        )
        want = float(terms[:cut].sum())
        assert quad.value(theta) == pytest.approx(want, rel=1e-10)
    np.testing.assert_array_equal(quad.gram, quad.gram.T)


def test_regret_quadratic_chained_is_the_sum_of_episode_quadratics(plant: exp.Plant) -> None:
    """On whole episodes: the sum of ``regret_quadratic`` per episode, and J(θ) − J* of the
    closed loops from the rollouts."""
    p = 3
    sys = _system(plant, p)
    w, phi = _data(plant, LENGTHS, p, 7)
    quad = regret_quadratic_chained(sys, w, phi, LENGTHS)
    per = [sys.regret_quadratic(w[s], phi[s]) for s in _slices(LENGTHS)]
    np.testing.assert_allclose(quad.gram, sum(q.gram for q in per), rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(quad.lin, sum(q.lin for q in per), rtol=1e-12, atol=1e-12)
    assert quad.const == pytest.approx(sum(q.const for q in per), rel=1e-12)
    theta = np.random.default_rng(8).standard_normal(sys.model.shape)
    x0 = np.array([0.2, -0.1, 0.0, 0.3])
    direct = sum(
        sys.mpc.rollout(x0, w[s], sys.model.predict(phi[s], theta)).total_cost - sys.mpc.optimal_cost(x0, w[s])
        for s in _slices(LENGTHS)
    )
    assert quad.value(theta) == pytest.approx(direct, rel=1e-9)


@pytest.mark.parametrize(("radius", "active"), [(0.05, True), (100.0, False)])
@pytest.mark.parametrize("upto", [None, 13])
def test_hindsight_of_chained_quadratic_matches_cvxpy(
    plant: exp.Plant, radius: float, active: bool, upto: int | None
) -> None:
    cp = require("cvxpy")
    p = 3
    sys = _system(plant, p)
    w, phi = _data(plant, LENGTHS, p, 9)
    ball = ParameterBall(radius)
    hs = hindsight_theta(regret_quadratic_chained(sys, w, phi, LENGTHS, upto=upto), ball)
    assert hs.active == active and hs.kkt_residual < 1e-9
    # Independent objective: Σ_{t<upto} ‖L_H'(v_t − A_t θ)‖², H = L_H L_H', A_t = Σ_{j<h_t} φ_t' ⊗ M_j
    lam, V = np.linalg.eigh(sys.H)
    LH = V * np.sqrt(np.maximum(lam, 0.0))
    n, d = sys.n, sys.model.dim
    rows_A, rows_v = [], []
    for s in _slices(LENGTHS):
        v = _v_numpy(sys, w[s])
        for i, t in enumerate(range(s.start, s.stop)):
            if upto is not None and t >= upto:
                break
            h = min(K, s.stop - t)
            A = np.zeros((n, p, K, n))
            for j in range(h):
                A[:, :, j, :] = np.einsum("q,ab->aqb", phi[t], sys.M[j])
            rows_A.append(LH.T @ A.reshape(n, d))
            rows_v.append(LH.T @ v[i])
    Abig, vbig = np.concatenate(rows_A), np.concatenate(rows_v)
    th = cp.Variable(d)
    prob = cp.Problem(cp.Minimize(cp.sum_squares(vbig - Abig @ th)), [cp.norm(th, 2) <= radius])
    prob.solve(solver=cp.CLARABEL)
    assert hs.value == pytest.approx(prob.value, rel=1e-6, abs=1e-8)
    assert hs.value <= prob.value + 1e-7 * max(1.0, abs(prob.value))
    assert np.linalg.norm(hs.theta) <= radius * (1 + 1e-10)
    if active:  # unique minimiser on the sphere; G is ill-conditioned, so the conic solver's
        # point is only ~1e-5 accurate although its objective agrees to ~1e-9
        np.testing.assert_allclose(hs.theta, th.value, atol=1e-4 * radius)


# ---------------------------------------------------------------- Theorem 1
def test_theorem1_bound_with_rates_by_hand() -> None:
    T, k, D, G = 50, 4, 1.5, 3.0
    ld = np.linspace(0.0, 0.2, T)
    paper = theorem1_bound(T, k, D, G, ld)
    general = theorem1_bound_with_rates(learning_rates(T, k, D, G), k, D, G, ld)
    assert general.total == pytest.approx(paper.total, rel=1e-14)
    assert math.isnan(general.simplified) and paper.total <= paper.simplified
    eta = np.full(T, 0.01)  # constant rates
    b = theorem1_bound_with_rates(eta, k, D, G, float(ld.sum()))
    by_hand = D**2 / (2 * 0.01) + (k - 0.5) * G**2 * T * 0.01 + D * float(ld.sum()) + (k - 1) * G * D
    assert b.total == pytest.approx(by_hand, rel=1e-13)


@pytest.mark.parametrize("loss", ["tailored", "mse"])
def test_measured_chained_regret_is_below_theorem1(plant: exp.Plant, loss: str) -> None:
    p = 4
    lengths = (60, 90, 50)
    sys = _system(plant, p)
    w, phi = _data(plant, lengths, p, 10)
    ball = ParameterBall(plant.process.W * math.sqrt(p * K))
    G = float(gradient_bounds_chained(sys, loss, w, phi, lengths, ball).max())
    res = sys.online(loss, w, phi, ball, G, episode_lengths=lengths)
    assert np.nanmax(res.grad_norms) <= G * (1 + 1e-12)
    for upto in (None, 150, 75):
        r = regret_and_bound_chained(sys, loss, w, phi, lengths, res.w_hat[0], ball, G, upto=upto)
        assert r.regret <= r.bound.total, (upto, r.regret, r.bound.total)
        ld = loss_discrepancies_chained(sys, loss, w, phi, lengths, ball)[: r.T]
        assert r.bound.total == pytest.approx(theorem1_bound(r.T, K, ball.diameter, G, ld).total, rel=1e-14)
    # at the whole chain the measured regret is closed-loop cost differences (rollouts)
    r = regret_and_bound_chained(sys, loss, w, phi, lengths, res.w_hat[0], ball, G)
    theta_star = r.hindsight.theta.reshape(sys.model.shape)
    x0 = np.zeros(4)
    direct = sum(
        sys.mpc.rollout(x0, w[s], res.w_hat[0, s]).total_cost
        - sys.mpc.rollout(x0, w[s], sys.model.predict(phi[s], theta_star)).total_cost
        for s in _slices(lengths)
    )
    assert r.regret == pytest.approx(direct, rel=1e-8, abs=1e-8)
    terms = regret_terms_chained(sys, w, res.w_hat[0], lengths)
    assert r.online == pytest.approx(float(terms.sum()), rel=1e-14)


# ---------------------------------------------------------------- typed errors
def test_bad_inputs_raise_typed_errors(plant: exp.Plant) -> None:
    p = 3
    sys = _system(plant, p)
    w, phi = _data(plant, LENGTHS, p, 11)
    ball = ParameterBall(1.0)
    th0 = np.zeros(sys.model.shape)
    eta = learning_rates(5, K, 1.0, 1.0)
    cases: list[tuple[Callable[[], object], type[Exception], str]] = [
        (lambda: sys.online("mse", w, phi, ball, 1.0, episode_lengths=[7, 12, 8]), ShapeError, "episode_lengths"),
        (lambda: sys.core.online_chained("mse", w, phi, [7, 12, 8], th0, 1.0, 1.0), ShapeError, "episode_lengths"),
        (
            lambda: sys.online("mse", w, phi, ball, 1.0, episode_lengths=[7, 0, 21]),
            InvalidParameterError,
            "episode_lengths",
        ),
        (
            lambda: sys.core.online_chained("mse", w, phi, [7, 0, 21], th0, 1.0, 1.0),
            InvalidParameterError,
            "episode_lengths",
        ),
        (lambda: sys.core.online_chained("mse", w, phi, [], th0, 1.0, 1.0), InvalidParameterError, "episode_lengths"),
        (
            lambda: sys.core.online_chained("mse", w, phi, [7.0, 21], th0, 1.0, 1.0),  # type: ignore[list-item]
            InvalidParameterError,
            "episode_lengths",
        ),
        (lambda: sys.core.online_chained("mse", w, phi, "28", th0, 1.0, 1.0), InvalidParameterError, "episode_lengths"),  # type: ignore[arg-type]
        (lambda: sys.core.online_chained("mse", w, phi[:5], [28], th0, 1.0, 1.0), ShapeError, "phi"),
        (lambda: sys.core.online_chained("mse", w, phi, [28], th0 + 1.0, 1.0, 1.0), InvalidParameterError, "theta0"),
        (
            lambda: sys.online("mse", w, phi, ball, 1.0, episode_lengths=[7.5, 20.5]),  # type: ignore[list-item]
            InvalidParameterError,
            "episode_lengths",
        ),
        (lambda: sys.online("mse", w[None], phi[None], ball, 1.0, episode_lengths=[28]), ShapeError, "w"),
        (lambda: regret_quadratic_chained(sys, w, phi, [10, 10]), ShapeError, "episode_lengths"),
        (lambda: regret_quadratic_chained(sys, w, phi, LENGTHS, upto=29), InvalidParameterError, "upto"),
        (lambda: regret_quadratic_chained(sys, w, phi, LENGTHS, upto=-1), InvalidParameterError, "upto"),
        (lambda: regret_quadratic_chained(sys, w, phi, [28, -0]), InvalidParameterError, "episode_lengths"),
        (lambda: regret_terms_chained(sys, w, np.zeros((28, K, 3)), LENGTHS), ShapeError, "w_hat"),
        (lambda: gradient_bounds_chained(sys, "huber", w, phi, LENGTHS, ball), InvalidParameterError, "loss"),
        (
            lambda: regret_and_bound_chained(sys, "mse", w, phi, LENGTHS, np.zeros((28, K, 4)), ball, 1e-6),
            InvalidParameterError,
            "grad_bound",
        ),
        (lambda: theorem1_bound_with_rates(eta[::-1], K, 1.0, 1.0, 0.0), InvalidParameterError, "eta"),
        (lambda: theorem1_bound_with_rates(np.array([0.1, 0.0]), K, 1.0, 1.0, 0.0), InvalidParameterError, "eta"),
        (lambda: theorem1_bound_with_rates(np.array([]), K, 1.0, 1.0, 0.0), InvalidParameterError, "eta"),
        (lambda: theorem1_bound_with_rates(eta, 0, 1.0, 1.0, 0.0), InvalidParameterError, "k"),
        (lambda: theorem1_bound_with_rates(eta, K, 1.0, float("nan"), 0.0), InvalidParameterError, "G"),
        (lambda: theorem1_bound_with_rates(eta, K, 1.0, 1.0, np.zeros(4)), InvalidParameterError, "ld"),
    ]
    for fn, cls, arg in cases:
        with pytest.raises(cls) as info:
            fn()
        err = info.value
        assert getattr(err, "argument", None) == arg, (arg, str(err))
