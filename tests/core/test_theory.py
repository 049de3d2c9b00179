"""Theory mode (``docs/results-theory.md``): gradients, the delayed update, the cost-gap identity, θ* in
hindsight, Theorem 1's bound and Corollary 1's constant, typed errors, the CLI."""

from __future__ import annotations

import csv
import math
from pathlib import Path

import numpy as np
import pytest

from instructmpc._core import TheoryCore
from instructmpc.errors import InvalidParameterError, NonFiniteError, ShapeError
from instructmpc.experiments import theory as exp
from instructmpc.theory import (
    LOSSES,
    AffineL2D,
    ParameterBall,
    TheorySystem,
    corollary1_constant,
    gelfand_constant,
    hindsight_theta,
    horizon_rule,
    learning_rates,
    theorem1_bound,
)
from instructmpc.theory.scenarios import ScenarioProcess
from tests.helpers.deps import require


@pytest.fixture(scope="module")
def robot() -> exp.Plant:
    return exp.robot_plant()


def _system(plant: exp.Plant, k: int) -> TheorySystem:
    return TheorySystem(plant.A, plant.B, plant.Q, plant.R, k, plant.process.p)


def _episode(plant: exp.Plant, T: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    s = plant.process.sample(1, T, np.random.default_rng(seed))
    return s.w[0], s.phi[0]


# ---------------------------------------------------------------- gradients
@pytest.mark.parametrize("h", [5, 3, 1])
def test_tailored_gradient_matches_finite_differences(robot: exp.Plant, h: int) -> None:
    k = 5
    sys = _system(robot, k)
    rng = np.random.default_rng(h)
    w_win = rng.standard_normal((h, 4))
    phi = rng.dirichlet(np.ones(5))
    theta = rng.standard_normal((5, k, 4))
    val, grad = sys.loss_grad("tailored", w_win, phi, theta)
    # the Rust loss equals an independent numpy evaluation of ψ̂'Hψ̂
    assert val == pytest.approx(sys.loss_reference("tailored", w_win, phi, theta), rel=1e-12)
    eps = 1e-6
    fd = np.zeros_like(theta)
    for idx in np.ndindex(*theta.shape):
        tp, tm = theta.copy(), theta.copy()
        tp[idx] += eps
        tm[idx] -= eps
        fd[idx] = (sys.loss_reference("tailored", w_win, phi, tp) - sys.loss_reference("tailored", w_win, phi, tm)) / (
            2 * eps
        )
    np.testing.assert_allclose(grad, fd, rtol=1e-6, atol=1e-6 * float(np.abs(fd).max()))
    assert np.all(grad[:, h:] == 0.0)


@pytest.mark.parametrize("loss", ["mse", "mae"])
def test_mse_mae_gradients_match_finite_differences(robot: exp.Plant, loss: str) -> None:
    k = 3
    sys = _system(robot, k)
    rng = np.random.default_rng(7)
    w_win = rng.standard_normal((k, 4))
    phi = rng.dirichlet(np.ones(5))
    theta = rng.standard_normal((5, k, 4))
    val, grad = sys.loss_grad(loss, w_win, phi, theta)
    assert val == pytest.approx(sys.loss_reference(loss, w_win, phi, theta), rel=1e-12)
    eps = 1e-7  # MAE is smooth away from e = 0, which a random point avoids
    fd = np.zeros_like(theta)
    for idx in np.ndindex(*theta.shape):
        tp, tm = theta.copy(), theta.copy()
        tp[idx] += eps
        tm[idx] -= eps
        fd[idx] = (sys.loss_reference(loss, w_win, phi, tp) - sys.loss_reference(loss, w_win, phi, tm)) / (2 * eps)
    np.testing.assert_allclose(grad, fd, rtol=1e-5, atol=1e-6)


# ---------------------------------------------------------------- the online algorithm
@pytest.mark.parametrize("loss", LOSSES)
def test_rust_online_equals_numpy_reference(robot: exp.Plant, loss: str) -> None:
    """The Rust loop (no θ history) equals the textbook loop keeping θ_{t−k+1} explicitly;
    the radius is small so that the projection is active."""
    k, T = 3, 80
    sys = _system(robot, k)
    w, phi = _episode(robot, T, 1)
    ball = ParameterBall(0.3)
    G = float(sys.gradient_bounds(loss, w, phi, ball).max())
    res = sys.online(loss, w, phi, ball, G)
    ref = sys.online_reference(loss, w, phi, ball, G)
    np.testing.assert_allclose(res.w_hat[0], ref, rtol=1e-12, atol=1e-14)
    assert np.linalg.norm(res.theta_final[0]) <= 0.3 * (1 + 1e-12)
    assert float(np.linalg.norm(ref[-1])) > 0  # it learned something
    assert np.nanmax(res.grad_norms) <= G * (1 + 1e-12)


def test_learning_rate_formula() -> None:
    eta = learning_rates(4, 3, 2.0, 5.0)
    np.testing.assert_allclose(eta, [2.0 / (5.0 * math.sqrt(2 * 5 * (t + 1))) for t in range(4)], rtol=1e-15)


# ---------------------------------------------------------------- the cost-gap identity and θ*
def test_regret_identity_equals_direct_cost_difference(robot: exp.Plant) -> None:
    k, T = 4, 120
    sys = _system(robot, k)
    w, phi = _episode(robot, T, 2)
    ball = ParameterBall(robot.process.W * math.sqrt(5 * k))
    G = float(sys.gradient_bounds("tailored", w, phi, ball).max())
    wh_online = sys.online("tailored", w, phi, ball, G).w_hat[0]
    quad = sys.regret_quadratic(w, phi)
    hs = hindsight_theta(quad, ball)
    wh_star = sys.model.predict(phi, hs.theta.reshape(sys.model.shape))
    x0 = np.array([0.3, -0.2, 0.1, 0.0])
    direct = sys.mpc.rollout(x0, w, wh_online).total_cost - sys.mpc.rollout(x0, w, wh_star).total_cost
    identity = sys.mpc.regret_terms(w, wh_online).sum() - quad.value(hs.theta)
    assert identity == pytest.approx(direct, rel=1e-9, abs=1e-9)
    # J(θ) − J* as the quadratic equals the closed-loop cost minus the offline optimum
    theta = np.random.default_rng(3).standard_normal(sys.model.shape)
    j = sys.mpc.rollout(x0, w, sys.model.predict(phi, theta)).total_cost
    assert quad.value(theta) == pytest.approx(j - sys.mpc.optimal_cost(x0, w), rel=1e-9)


@pytest.mark.parametrize("radius", [0.05, 100.0])
def test_hindsight_theta_matches_cvxpy(robot: exp.Plant, radius: float) -> None:
    cp = require("cvxpy")
    k, T = 2, 60
    sys = _system(robot, k)
    w, phi = _episode(robot, T, 4)
    quad = sys.regret_quadratic(w, phi)
    ball = ParameterBall(radius)
    hs = hindsight_theta(quad, ball)
    assert hs.active == (radius == 0.05)
    assert hs.kkt_residual < 1e-9
    th = cp.Variable(quad.lin.shape[0])
    L = np.linalg.cholesky(quad.gram + 1e-12 * np.eye(quad.gram.shape[0]))
    prob = cp.Problem(
        cp.Minimize(cp.sum_squares(L.T @ th) - 2 * quad.lin @ th + quad.const), [cp.norm(th, 2) <= radius]
    )
    prob.solve(solver=cp.CLARABEL)
    assert hs.value <= prob.value + 1e-7 * max(1.0, abs(prob.value))
    assert hs.value == pytest.approx(prob.value, rel=1e-6, abs=1e-8)
    assert np.linalg.norm(hs.theta) <= radius * (1 + 1e-10)


# ---------------------------------------------------------------- Theorem 1's constants and bound
def test_theorem1_bound_by_hand() -> None:
    """T = 3, k = 2, D = 1, G = 2, LD = (0.1, 0.2, 0): η_t = 1 / (2 √(6 (t+1)))."""
    b = theorem1_bound(3, 2, 1.0, 2.0, [0.1, 0.2, 0.0])
    eta = [1 / (2 * math.sqrt(6)), 1 / (2 * math.sqrt(12)), 1 / (2 * math.sqrt(18))]
    assert b.distance_term == pytest.approx(1.0 / (2 * eta[2]), rel=1e-14)  # = √18
    assert b.distance_term == pytest.approx(math.sqrt(18), rel=1e-14)
    assert b.step_term == pytest.approx(1.5 * 4 * sum(eta), rel=1e-14)
    assert b.discrepancy_term == pytest.approx(0.3, rel=1e-14)
    assert b.delay_term == pytest.approx(2.0, rel=1e-14)
    assert b.total == pytest.approx(math.sqrt(18) + 6 * sum(eta) + 0.3 + 2.0, rel=1e-14)
    assert b.simplified == pytest.approx(2 * 2 * 1 * math.sqrt(1.5 * 3) + 0.3 + 2.0, rel=1e-14)
    assert b.total <= b.simplified


@pytest.mark.parametrize("loss", LOSSES)
def test_gradient_and_discrepancy_bounds_hold_at_random_points(robot: exp.Plant, loss: str) -> None:
    """G_t ≥ ‖∇L_t(θ)‖ and LD_t ≥ ‖∇L_t(θ) − ∇ψ_t'Hψ_t(θ)‖ on Θ (the tailored LD is exact)."""
    k, T = 3, 25
    sys = _system(robot, k)
    w, phi = _episode(robot, T, 5)
    ball = ParameterBall(2.0)
    Gt = sys.gradient_bounds(loss, w, phi, ball)
    LDt = sys.loss_discrepancies(loss, w, phi, ball)
    v = sys.disturbance_sums(w)
    rng = np.random.default_rng(6)
    for _ in range(20):
        th = rng.standard_normal(sys.model.shape)
        th *= ball.radius * rng.random() ** (1 / th.size) / np.linalg.norm(th)
        wh = sys.model.predict(phi, th)
        for t in range(T):
            h = min(k, T - t)
            _, g = sys.loss_grad(loss, w[t : t + h], phi[t], th)
            assert np.linalg.norm(g) <= Gt[t] * (1 + 1e-12)
            psi = v[t] - np.einsum("jab,jb->a", sys.M[:h], wh[t, :h])
            g_true = -2.0 * np.einsum(
                "p,jba,b->pja", phi[t], np.pad(sys.M[:h], ((0, k - h), (0, 0), (0, 0))), sys.H @ psi
            )
            gap = float(np.linalg.norm(g - g_true))
            if loss == "tailored":
                assert gap == pytest.approx(LDt[t], rel=1e-9, abs=1e-12)
            else:
                assert gap <= LDt[t] * (1 + 1e-12)


def test_corollary1_constant_dominates_exact_discrepancy(robot: exp.Plant) -> None:
    w, phi = _episode(robot, 300, 8)
    base = _system(robot, 1)
    cst = corollary1_constant(base.P, base.H, base.F, L=float(np.linalg.norm(phi, axis=1).max()), W=robot.process.W)
    F = base.F
    for j in range(0, 60, 7):
        assert np.linalg.norm(np.linalg.matrix_power(F, j), 2) <= cst.C_F * cst.rho**j * (1 + 1e-9)
    for k in (1, 4, 9):
        ld = _system(robot, k).loss_discrepancies("tailored", w, phi, ParameterBall(1.0))
        assert ld.max() <= cst.at(k) * (1 + 1e-12)
    assert cst.paper_norm_F > 1  # the paper's ‖F‖-based formula does not apply to this plant


def test_horizon_rule() -> None:
    assert horizon_rule(10_000, 0.1) == 4
    assert horizon_rule(1001, 0.1) == 4
    assert horizon_rule(100, 0.5) == 7  # log2(100) = 6.64
    assert horizon_rule(2, 0.9) == 7
    with pytest.raises(InvalidParameterError):
        gelfand_constant(np.diag([1.0, 0.5]))


def test_experiment_cell_bound_is_the_formula_and_holds(robot: exp.Plant) -> None:
    """The `bound` the experiment reports equals Theorem 1 recomputed from its own G, D, LD."""
    config = exp.RegretConfig(T_values=(60,), episodes=2, fixed_k=(), ld_k_max=2)
    s = robot.process.sample(2, 60, np.random.default_rng(0))
    row, per = exp.regret_cell(robot, "tailored", 3, "fixed", s.w, s.phi, config)
    T, k, D, G = 60, 3, row.D, row.G
    eta = [D / (G * math.sqrt(2 * (2 * k - 1) * (t + 1))) for t in range(T)]
    for ep in per:
        by_hand = D * D / (2 * eta[-1]) + (k - 0.5) * G * G * sum(eta) + D * ep["ld_sum"] + (k - 1) * G * D
        assert ep["bound"] == pytest.approx(by_hand, rel=1e-12)
        assert ep["regret"] <= ep["bound"]
        assert ep["regret"] == pytest.approx(ep["regret_identity"], rel=1e-8, abs=1e-8)
    assert row.holds and row.identity_gap < 1e-6 * max(1.0, abs(row.regret))


# ---------------------------------------------------------------- typed errors
def test_bad_inputs_raise_typed_errors(robot_lq: tuple[np.ndarray, ...]) -> None:
    A, B, Q, R = robot_lq
    core = TheoryCore(A, B, Q, R, 3)
    w = np.zeros((2, 10, 4))
    phi = np.ones((2, 10, 2))
    th0 = np.zeros((2, 3, 4))
    cases = [
        (lambda: core.online_batch("huber", w, phi, th0, 1.0, 1.0), InvalidParameterError, "loss"),
        (lambda: core.online_batch(3, w, phi, th0, 1.0, 1.0), InvalidParameterError, "loss"),  # type: ignore[arg-type]
        (lambda: core.online_batch("mse", w, phi, th0, -1.0, 1.0), InvalidParameterError, "radius"),
        (lambda: core.online_batch("mse", w, phi, th0, "big", 1.0), InvalidParameterError, "radius"),  # type: ignore[arg-type]
        (lambda: core.online_batch("mse", w, phi, th0, 1.0, 0.0), InvalidParameterError, "grad_bound"),
        (lambda: core.online_batch("mse", w, phi, th0, 1.0, float("nan")), InvalidParameterError, "grad_bound"),
        (lambda: core.online_batch("mse", w, phi, th0, 1.0, 1.0, threads=0), InvalidParameterError, "threads"),
        (lambda: core.online_batch("mse", w, phi, th0, 1.0, 1.0, threads=-2), InvalidParameterError, "threads"),
        (lambda: core.online_batch("mse", w, phi, th0 + 1.0, 1.0, 1.0), InvalidParameterError, "theta0"),
        (lambda: core.online_batch("mse", w[:, :, :3], phi, th0, 1.0, 1.0), ShapeError, "w"),
        (lambda: core.online_batch("mse", w, phi[:, :5], th0, 1.0, 1.0), ShapeError, "phi"),
        (lambda: core.online_batch("mse", w, phi, np.zeros((2, 2, 4)), 1.0, 1.0), ShapeError, "theta0"),
        (lambda: core.online_batch("mse", np.full_like(w, np.nan), phi, th0, 1.0, 1.0), NonFiniteError, "w"),
        (lambda: core.loss_grad("tailored", np.zeros((4, 4)), np.ones(2), np.zeros((2, 3, 4))), ShapeError, "w_window"),
        (lambda: core.loss_grad("tailored", np.zeros((0, 4)), np.ones(2), np.zeros((2, 3, 4))), ShapeError, "w_window"),
        (lambda: core.loss_grad("tailored", np.zeros((2, 4)), np.ones(3), np.zeros((2, 3, 4))), ShapeError, "theta"),
        (lambda: core.tailored_loss_discrepancy(np.zeros((5, 4)), np.ones(4)), ShapeError, "phi_norms"),
        (lambda: TheoryCore(A, B, Q, R, True), InvalidParameterError, "horizon"),
        (lambda: TheoryCore(A, B, Q, R, 0), ValueError, "horizon"),
        (lambda: ParameterBall(0.0), InvalidParameterError, "radius"),
        (lambda: TheorySystem(A, B, Q, R, 2, 0), InvalidParameterError, "features"),
        (lambda: AffineL2D(4, 0, 2), InvalidParameterError, "k"),
        (lambda: ScenarioProcess(means=np.zeros((2, 3)), noise=-1.0), InvalidParameterError, "noise"),
        (lambda: ScenarioProcess(means=np.zeros((2, 3)), noise=0.1, stay=1.5), InvalidParameterError, "stay"),
        (lambda: exp.RegretConfig(losses=("huber",)), InvalidParameterError, "losses"),
        (lambda: theorem1_bound(3, 2, 1.0, 2.0, [0.1, -0.2, 0.0]), InvalidParameterError, "ld"),
        (lambda: theorem1_bound(3, 2, 1.0, 2.0, [0.1, 0.2]), InvalidParameterError, "ld"),
        (lambda: theorem1_bound(3, 2, 1.0, 2.0, [0.1, np.nan, 0.0]), InvalidParameterError, "ld"),
        (lambda: learning_rates(0, 2, 1.0, 1.0), InvalidParameterError, "T"),
        (lambda: learning_rates(5, 0, 1.0, 1.0), InvalidParameterError, "k"),
        (lambda: learning_rates(5, 2, 0.0, 1.0), InvalidParameterError, "D"),
        (lambda: learning_rates(5, 2, 1.0, float("nan")), InvalidParameterError, "G"),
        (lambda: gelfand_constant(np.diag([1.0, 0.5])), InvalidParameterError, "rho"),
        (lambda: ParameterBall(float("inf")), InvalidParameterError, "radius"),
        (lambda: AffineL2D(0, 2, 2), InvalidParameterError, "n"),
        (lambda: AffineL2D(4, 2, True), InvalidParameterError, "p"),  # type: ignore[arg-type]
        (lambda: AffineL2D(4, 3, 2).check_theta(np.zeros((2, 3, 3))), ShapeError, "theta"),
        (lambda: AffineL2D(4, 3, 2).check_theta(np.full((2, 3, 4), np.inf)), NonFiniteError, "theta"),
        (lambda: AffineL2D(4, 3, 2).check_phi(np.ones((5, 3))), ShapeError, "phi"),
        (lambda: AffineL2D(4, 3, 2).check_phi(np.full((5, 2), np.nan)), NonFiniteError, "phi"),
        (lambda: AffineL2D(4, 3, 2).predict(np.ones((2, 5, 2)), np.zeros((2, 3, 4))), ShapeError, "phi"),
        (lambda: ScenarioProcess(means=np.zeros(3), noise=0.1), ShapeError, "means"),
        (lambda: ScenarioProcess(means=np.full((2, 3), np.nan), noise=0.1), InvalidParameterError, "means"),
        (lambda: ScenarioProcess(means=np.zeros((2, 3)), noise=0.1, epsilon=-0.1), InvalidParameterError, "epsilon"),
        (lambda: ScenarioProcess(means=np.zeros((2, 3)), noise=0.1, support=(3,)), InvalidParameterError, "support"),
        (lambda: _process().sample(0, 5, np.random.default_rng(0)), InvalidParameterError, "episodes"),
        (lambda: _process().sample(2, 0, np.random.default_rng(0)), InvalidParameterError, "T"),
        (lambda: exp.RegretConfig(T_values=(1, 10)), InvalidParameterError, "T_values"),
        (lambda: exp.RegretConfig(episodes=0), InvalidParameterError, "episodes"),
        (lambda: exp.RegretConfig(fixed_k=(2, 0)), InvalidParameterError, "fixed_k"),
        (lambda: exp.RegretConfig(radius_scale=0.0), InvalidParameterError, "radius_scale"),
    ]
    sys = TheorySystem(A, B, Q, R, 2, 2)
    cases += [
        (lambda: sys.loss_grad("l2", np.zeros((1, 4)), np.ones(2), np.zeros((2, 2, 4))), InvalidParameterError, "loss"),
        (lambda: sys.regret_quadratic(np.zeros((5, 4)), np.ones((4, 2))), ShapeError, "phi"),
        (lambda: sys.regret_quadratic(np.zeros((5, 3)), np.ones((5, 2))), ShapeError, "w"),
    ]
    for fn, cls, arg in cases:
        with pytest.raises(cls) as info:
            fn()
        err = info.value
        assert isinstance(err, ValueError)
        # the argument is a structured attribute, and the message does not repeat it
        assert err.argument == arg, (arg, err.argument, str(err))
        assert str(err) == f"{arg}: {err.message}" and not err.message.startswith(f"{arg}:"), str(err)


def _process() -> ScenarioProcess:
    return ScenarioProcess(means=np.eye(2), noise=0.1)


# ---------------------------------------------------------------- the CLI
def test_cli_regret_small_run(tmp_path: Path, robot: exp.Plant) -> None:
    import argparse

    # Only this module's subcommand: the full CLI also imports the other experiments.
    parser = argparse.ArgumentParser(prog="instructmpc")
    exp.register(parser.add_subparsers(dest="command", required=True))
    args = parser.parse_args(
        ["regret", "--out", str(tmp_path), "--T-max", "200", "--T-points", "2", "--episodes", "1", "--fixed-k", "2"]
    )
    assert args.func is not None and args.T_max == 200 and args.fixed_k == [2]
    config = exp.RegretConfig(T_values=(60, 120), episodes=1, fixed_k=(2,), ld_k_max=3, ld_T=100)
    summary = exp.run(config, tmp_path, plants=[robot, exp.random_stable_plant()], log=False)
    with (tmp_path / "regret.csv").open() as fh:
        rows = list(csv.DictReader(fh))
    assert list(rows[0].keys())[:5] == ["loss", "T", "k", "regret", "bound"]
    assert len(rows) == 2 * 2 * 2 * 3
    assert all(r["holds"] == "True" for r in rows)
    for name in (
        "regret_vs_T.png",
        "k_rule_vs_fixed.png",
        "loss_discrepancy_vs_k.png",
        "summary.json",
        "loss_discrepancy.csv",
    ):
        assert (tmp_path / name).stat().st_size > 0
    assert all(s["bound_holds"] for s in summary["loss_discrepancy"])
