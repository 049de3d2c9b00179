"""The trust gate (``InstructMPC(..., gate=TrustGate(...))``) on a small plant of the tests' own (a
cart pushed or pulled) with readers of the tests' own (scoring backends that answer from a table):
the λ sequence against a plain numpy loop, the gradient against finite differences, λ in [0, 1],
λ → 0 for a reader that is always wrong (and the cost → classic MPC's), λ ≈ 1 for a perfect
reader, the scenario-controller surrogate, per-module λs on an additive JointL2D, resume in
mid-episode, run-directory mismatches, bad input, the docs' example; and, with the bundled
language model, the gate across a DPO round."""

from __future__ import annotations

import itertools
import os
import re
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import scipy.linalg

import instructmpc as im
from instructmpc.errors import InvalidArgumentError, LoopStateError, RunDirMismatchError
from instructmpc.loop import TrustGate
from tests.helpers.deps import require

A = np.array([[1.0, 0.5], [0.0, 1.0]])
B = np.array([[0.0], [0.5]])
Q = np.diag([1.0, 0.1])
R = np.array([[0.1]])
K = 3
KICK = {"calm": 0.0, "push": 1.0, "pull": -1.0}
SCEN = {s: np.array([[0.0, v], [0.0, 0.0], [0.0, 0.0]]) for s, v in KICK.items()}
TASK = "Forecast of the force on a cart"
EPS = 1e-20  # the mass a table reader leaves on a scenario it rules out (below rounding)

# readers: {true scenario: {scenario: p}}
NOISY = {
    "calm": {"calm": 0.8, "push": 0.1, "pull": 0.1},
    "push": {"push": 0.6, "calm": 0.3, "pull": 0.1},
    "pull": {"pull": 0.6, "calm": 0.3, "push": 0.1},
}
PERFECT = {t: {s: 1.0 - 2 * EPS if s == t else EPS for s in KICK} for t in KICK}
WRONG_OF = {"calm": "push", "push": "pull", "pull": "push"}  # always names a wrong scenario
WRONG = {t: {s: 1.0 - 2 * EPS if s == WRONG_OF[t] else EPS for s in KICK} for t in KICK}


class TableReader:
    """A scoring backend: the context names its true scenario per module as ``[module:name]``
    (``[name]`` for a single L2D); the answer is ``log p`` from a fixed table per module, the
    module found by its keyword in the prompt prefix."""

    version = 0
    identifier = "table-reader"

    def __init__(self, tables: dict[str, dict[str, dict[str, float]]]) -> None:
        self.tables = tables  # {keyword in the task ("" for a single L2D): table}

    def score(self, prefix: str, suffixes: list[str], candidates: list[str]) -> np.ndarray:
        key = next(kw for kw in self.tables if kw and kw in prefix) if len(self.tables) > 1 else next(iter(self.tables))
        pattern = rf"\[{key}:(\w+)\]" if key else r"\[(\w+)\]"
        rows = []
        for s in suffixes:
            true = re.search(pattern, s)
            assert true is not None, s
            rows.append([np.log(self.tables[key][true.group(1)][c.strip()]) for c in candidates])
        return np.array(rows)


def make_l2d(table: dict[str, dict[str, float]], scen: dict[str, np.ndarray] | None = None) -> Any:
    lib = im.ScenarioLibrary.from_dict(SCEN if scen is None else scen)
    return im.LanguageToDistribution(lib, TASK, TableReader({"": table}))


def probs(table: dict[str, dict[str, float]], label: str) -> np.ndarray:
    p = np.array([table[label][s] for s in SCEN])
    return p / p.sum()


def make_episode(rng: np.random.Generator, T: int, tag: str) -> tuple[np.ndarray, list[str], list[str]]:
    """w (T, 2), contexts, labels: a push or pull every 4th step, calm otherwise."""
    labels = ["calm"] * T
    for t in range(2, T, 4):
        labels[t] = str(rng.choice(["push", "pull"]))
    w = np.array([[0.0, KICK[lab]] for lab in labels]) + rng.normal(0, 0.05, (T, 2))
    return w, [f"Log {tag}-{t}: [{lab}]" for t, lab in enumerate(labels)], labels


def lq_law() -> tuple[np.ndarray, list[np.ndarray], np.ndarray, list[np.ndarray], np.ndarray]:
    """K, G_j, H, M_j = (F')^j P, P of the plant, from scipy's DARE and the formulas."""
    P = scipy.linalg.solve_discrete_are(A, B, Q, R)
    S = R + B.T @ P @ B
    Kx = np.linalg.solve(S, B.T @ P @ A)
    F = A - B @ Kx
    M = [np.linalg.matrix_power(F.T, j) @ P for j in range(K)]
    G = [np.linalg.solve(S, B.T @ Mj) for Mj in M]
    return Kx, G, B @ np.linalg.solve(S, B.T), M, P


def reference_lambdas(
    parts: np.ndarray,
    w: np.ndarray,
    lengths: list[int],
    *,
    lam0: float,
    rule: str,
    G: float | None = None,
    g0: float | None = None,
    loss: str = "tailored",
) -> tuple[np.ndarray, np.ndarray]:
    """The delayed projected step on λ ∈ [0, 1]^m from the formulas: parts (S, m, K, n) the
    forecast's parts per global step, w (S, n), episodes of ``lengths`` (windows cut at their
    ends). Returns the λ each step was gated with (S, m) and the gradients g_s at λ_s (S, m; NaN
    where not applied before the end)."""
    _, _, H, M, _ = lq_law()
    S_, m = parts.shape[:2]
    D = np.sqrt(m)
    ends = np.repeat(np.cumsum(lengths), lengths)
    lam = np.full(m, lam0)
    lams, grads = np.zeros((S_, m)), np.full((S_, m), np.nan)
    acc, g0_used = 0.0, (g0 if g0 is not None else G)
    for tau in range(S_):
        lams[tau] = lam
        s = tau - K + 1
        if s < 0:
            continue
        h = min(K, ends[s] - s)
        g = grad_at(lams[s], parts[s][:, :h], w[s : s + h], loss, H, M)
        grads[s] = g
        if rule == "paper":
            eta = D / (G * np.sqrt(2 * (2 * K - 1) * (tau + 1)))
        else:
            acc += float(g @ g)
            if g0_used is None:  # the first window's gradient bound: max over the box's vertices
                bound = max(
                    float(np.linalg.norm(grad_at(np.array(v), parts[s][:, :h], w[s : s + h], loss, H, M)))
                    for v in itertools.product((0.0, 1.0), repeat=m)
                )
                g0_used = bound if bound > 0 else None
            total = (g0_used or 0.0) ** 2 + acc
            eta = D / np.sqrt((2 * K - 1) * total) if total > 0 else 0.0
        lam = np.clip(lam - eta * g, 0.0, 1.0)
    return lams, grads


def grad_at(lam: np.ndarray, parts: np.ndarray, window: np.ndarray, loss: str, H: np.ndarray, M: list) -> np.ndarray:
    """dL/dλ (m,) of one window (h, n) with parts (m, h, n) at λ, from the formulas."""
    h = len(window)
    e = window - np.einsum("i,ijn->jn", lam, parts)
    if loss == "tailored":
        psi = sum(M[j] @ e[j] for j in range(h))
        g_w = np.array([-2.0 * M[j].T @ H @ psi for j in range(h)])
    else:
        g_w = -2.0 * e
    return np.einsum("ijn,jn->i", parts, g_w)


def play(
    loop: im.InstructMPC, gate: TrustGate, w: np.ndarray, contexts: list[str]
) -> tuple[np.ndarray, list[Any], np.ndarray, float]:
    """One episode through the loop: λ per step (T, m), the forecasts, inputs (T, 1), the cost
    (stage costs + terminal x'Px)."""
    x = np.zeros(2)
    lams, fc, us, cost = [], [], [], 0.0
    for t in range(len(w)):
        lams.append(gate.lam)
        u = loop.act(x, contexts[t])
        fc.append(loop.last_forecast)
        us.append(u)
        cost += float(x @ Q @ x + u @ R @ u)
        x = A @ x + B @ u + w[t]
        loop.observe(w[t])
    return np.array(lams), fc, np.array(us), cost + float(x @ lq_law()[4] @ x)


def numpy_cost(w: np.ndarray, w_hat: np.ndarray) -> float:
    """The closed-loop cost of predictions w_hat (T, K, n) (rows past the end ignored), from the
    closed form u = −K x − Σ_j G_j ŵ_j."""
    Kx, G, _, _, P = lq_law()
    x, cost, T = np.zeros(2), 0.0, len(w)
    for t in range(T):
        u = -Kx @ x - sum(G[j] @ w_hat[t, j] for j in range(min(K, T - t)))
        cost += float(x @ Q @ x + u @ R @ u)
        x = A @ x + B @ u + w[t]
    return cost + float(x @ P @ x)


def episodes(seed: int, lengths: list[int]) -> list[tuple[np.ndarray, list[str], list[str]]]:
    rng = np.random.default_rng(seed)
    return [make_episode(rng, T, f"e{i}") for i, T in enumerate(lengths)]


def single_parts(table: dict[str, dict[str, float]], labels: list[str]) -> np.ndarray:
    W = np.stack(list(SCEN.values()))
    return np.stack([(probs(table, lab) @ W.reshape(3, -1)).reshape(1, K, 2) for lab in labels])


# -- the λ sequence ------------------------------------------------------------------------------
@pytest.mark.parametrize(("rule", "G"), [("paper", 2.0), ("adaptive", None)])
def test_gate_is_the_delayed_projected_step_of_a_numpy_loop(rule: str, G: float | None) -> None:
    lengths = [14, 9, 11]
    eps = episodes(1, lengths)
    gate = TrustGate(0.7, step=rule, grad_bound=G)  # type: ignore[arg-type]
    loop = im.InstructMPC(im.LqMpc(A, B, Q, R, horizon=K), make_l2d(NOISY), None, learning=False, gate=gate)
    got, forecasts, inputs = [], [], []
    for w, ctx, _ in eps:
        lam, fc, us, _ = play(loop, gate, w, ctx)
        loop.end_episode()
        got.append(lam)
        forecasts += fc
        inputs.append(us)
    w_all = np.concatenate([e[0] for e in eps])
    parts = single_parts(NOISY, [lab for e in eps for lab in e[2]])
    ref, _ = reference_lambdas(parts, w_all, lengths, lam0=0.7, rule=rule, G=G)
    lams = np.concatenate(got)
    np.testing.assert_allclose(lams, ref, rtol=0, atol=1e-12)
    assert np.ptp(lams) > 0.05  # it did move
    assert gate.stats["updates"] == sum(lengths) - K + 1
    # the controller got λ_t ŵ_t, and its inputs are the closed form's on that forecast
    for lam, f, p in zip(lams, forecasts, parts, strict=True):
        np.testing.assert_allclose(f.mean, lam[0] * p[0], rtol=0, atol=1e-14)
        np.testing.assert_allclose(f.trajectories, lam[0] * np.stack(list(SCEN.values())), rtol=0, atol=1e-15)
    Kx, Gj, *_ = lq_law()
    a = 0
    for (w, _, _), us, n in zip(eps, inputs, lengths, strict=True):
        x = np.zeros(2)
        for t in range(n):
            what = lams[a + t, 0] * parts[a + t, 0]
            u = -Kx @ x - sum(Gj[j] @ what[j] for j in range(K))
            np.testing.assert_allclose(us[t], u, rtol=0, atol=1e-10)
            x = A @ x + B @ us[t] + w[t]
        a += n


def test_forecasts_truncated_at_the_episode_end_are_gated_the_same_way() -> None:
    """With ``episode_length`` the last forecasts are shorter; the windows are cut at the same
    place, so the λ sequence is the reference's."""
    lengths = [10, 10, 10]
    eps = episodes(10, lengths)
    gate = TrustGate(0.6)
    loop = im.InstructMPC(
        im.LqMpc(A, B, Q, R, horizon=K), make_l2d(NOISY), None, learning=False, episode_length=10, gate=gate
    )
    lams = []
    for w, ctx, _ in eps:
        lam, fc, _, _ = play(loop, gate, w, ctx)
        loop.end_episode()
        lams.append(lam)
        assert [f.horizon for f in fc[-3:]] == [3, 2, 1]
    parts = single_parts(NOISY, [lab for e in eps for lab in e[2]])
    ref, _ = reference_lambdas(parts, np.concatenate([e[0] for e in eps]), lengths, lam0=0.6, rule="adaptive")
    np.testing.assert_allclose(np.concatenate(lams), ref, rtol=0, atol=1e-12)


def test_gradient_matches_finite_differences() -> None:
    _, _, H, M, _ = lq_law()
    rng = np.random.default_rng(4)
    l2d = joint_l2d()
    for per_module, loss, m in ((False, "tailored", 1), (True, "tailored", 3), (True, "mse", 3)):
        gate = TrustGate(per_module=per_module, loss=loss)  # type: ignore[arg-type]
        im.InstructMPC(im.LqMpc(A, B, Q, R, horizon=K), l2d, None, learning=False, gate=gate)
        for h in (K, 2):
            window = rng.normal(scale=0.5, size=(h, 2))
            parts = rng.normal(scale=0.5, size=(m, h, 2))
            lam = rng.uniform(0, 1, m)

            def L(
                lam: np.ndarray, window: np.ndarray = window, parts: np.ndarray = parts, h: int = h, loss: str = loss
            ) -> float:
                e = window - np.einsum("i,ijn->jn", lam, parts)
                if loss == "mse":
                    return float(np.sum(e * e))
                psi = sum(M[j] @ e[j] for j in range(h))
                return float(psi @ H @ psi)

            val, grad = gate.loss_gradient(window, parts, lam)
            assert val == pytest.approx(L(lam), rel=1e-10)
            d = 1e-6
            fd = np.array([(L(lam + d * np.eye(m)[i]) - L(lam - d * np.eye(m)[i])) / (2 * d) for i in range(m)])
            np.testing.assert_allclose(grad, fd, rtol=1e-6, atol=1e-8)


def test_lambda_stays_in_the_unit_interval() -> None:
    """A wrong reader pushes λ down, a timid one (scenarios 5x too small) pushes it up; with the
    paper step and a small G the steps are long, so both ends are hit and clipped."""
    timid = {s: 0.2 * v for s, v in SCEN.items()}
    for table, scen in ((WRONG, None), (PERFECT, timid)):
        gate = TrustGate(0.5, step="paper", grad_bound=0.05)
        loop = im.InstructMPC(im.LqMpc(A, B, Q, R, horizon=K), make_l2d(table, scen), None, learning=False, gate=gate)
        lams = []
        for w, ctx, _ in episodes(2, [30, 30]):
            lams.append(play(loop, gate, w, ctx)[0])
            loop.end_episode()
        lam = np.concatenate(lams)
        assert np.all((lam >= 0.0) & (lam <= 1.0))
        assert gate.stats["projections"] > 0
        assert lam[-1, 0] == (0.0 if table is WRONG else 1.0)


def test_wrong_reader_drives_lambda_to_zero_and_the_cost_to_classic_mpc() -> None:
    mpc = im.LqMpc(A, B, Q, R, horizon=K)
    gate = TrustGate()  # λ0 = 1, adaptive step: at first the wrong forecast is used as it is
    loop = im.InstructMPC(mpc, make_l2d(WRONG), None, learning=False, gate=gate)
    eps = episodes(3, [40] * 4)
    for w, ctx, _ in eps[:-1]:
        play(loop, gate, w, ctx)
        loop.end_episode()
    w, ctx, labels = eps[-1]
    lams, _, _, gated = play(loop, gate, w, ctx)
    classic = numpy_cost(w, np.zeros((len(w), K, 2)))
    ungated = numpy_cost(w, single_parts(WRONG, labels)[:, 0])
    assert lams[-1, 0] < 0.02 and lams.max() < 0.1
    assert ungated > 2.0 * classic  # the text, read wrongly, hurts a lot
    assert gated <= 1.02 * classic, (gated, classic, ungated)


def test_perfect_reader_keeps_lambda_near_one() -> None:
    mpc = im.LqMpc(A, B, Q, R, horizon=K)
    gate = TrustGate()
    loop = im.InstructMPC(mpc, make_l2d(PERFECT), None, learning=False, gate=gate)
    costs, oracle, lams = [], [], []
    for w, ctx, labels in episodes(5, [40] * 3):
        lam, _, _, cost = play(loop, gate, w, ctx)
        loop.end_episode()
        lams.append(lam)
        costs.append(cost)
        oracle.append(numpy_cost(w, single_parts(PERFECT, labels)[:, 0]))
    lam = np.concatenate(lams)
    assert lam.min() > 0.85 and lam.mean() > 0.95  # the noise in w moves it a little, never far
    np.testing.assert_allclose(costs, oracle, rtol=0.02)  # gated ≈ the perfect reader's own cost


# -- scenario controllers: the surrogate ---------------------------------------------------------
class MostLikely:
    """A scenario controller of the test's own: the LQ law on the most probable scenario's
    trajectory (it reads ``forecast.trajectories``, never the mean)."""

    horizon = K

    def __init__(self) -> None:
        self.mpc = im.LqMpc(A, B, Q, R, horizon=K)
        self.seen: list[Any] = []

    def act(self, x: np.ndarray, forecast: Any) -> np.ndarray:
        self.seen.append(forecast)
        return self.mpc.act(x, forecast.trajectories[int(np.argmax(forecast.probabilities))])


def test_scenario_controller_learns_lambda_from_the_mse_surrogate() -> None:
    from instructmpc.theory import adaptive_regret_bound

    ctrl = MostLikely()
    gate = TrustGate(0.8)
    loop = im.InstructMPC(ctrl, make_l2d(WRONG), None, learning=False, gate=gate)
    assert gate.loss == "mse"
    lengths = [20, 20, 20]
    eps = episodes(6, lengths)
    lams = []
    for w, ctx, _ in eps:
        lams.append(play(loop, gate, w, ctx)[0])
        loop.end_episode()
    lams_all = np.concatenate(lams)
    w_all = np.concatenate([e[0] for e in eps])
    labels = [lab for e in eps for lab in e[2]]
    parts = single_parts(WRONG, labels)
    ref, grads = reference_lambdas(parts, w_all, lengths, lam0=0.8, rule="adaptive", loss="mse")
    np.testing.assert_allclose(lams_all, ref, rtol=0, atol=1e-12)
    # λ scales the scenario trajectories themselves: at λ = 0 the controller is classic
    W = np.stack(list(SCEN.values()))
    for lam, f in zip(lams_all, ctrl.seen, strict=True):
        np.testing.assert_allclose(f.trajectories, lam[0] * W, rtol=0, atol=1e-15)
    assert lams_all[-1, 0] == 0.0
    x = np.array([0.3, -0.2])
    np.testing.assert_allclose(ctrl.act(x, ctrl.seen[-1]), -lq_law()[0] @ x, atol=1e-12)
    # the guarantee is on the surrogate: Σ_{s<T} L_s(λ_s) − min_λ Σ_{s<T} L_s(λ) <= the adaptive
    # bound at every T, L_s(λ) = ‖λ m_s − w_{s..}‖² over its window = a_s λ² − 2 b_s λ + c_s
    ends = np.repeat(np.cumsum(lengths), lengths)
    win = [(parts[s, 0, : min(K, ends[s] - s)], w_all[s : s + min(K, ends[s] - s)]) for s in range(len(w_all))]
    a, b, c = (np.array([float(np.sum(x * y)) for x, y in pairs]) for pairs in (
        [(m, m) for m, _ in win], [(m, v) for m, v in win], [(v, v) for _, v in win]))  # fmt: skip
    lam = lams_all[:, 0]
    online = np.cumsum(a * lam**2 - 2 * b * lam + c)
    g = np.abs(2 * (a * lam - b))  # |dL_s/dλ| at λ_s, every step (the last k − 1 never applied)
    np.testing.assert_allclose(g[~np.isnan(grads[:, 0])], np.abs(grads[~np.isnan(grads[:, 0]), 0]), atol=1e-12)
    g0 = 2 * max(abs(a[0] - b[0]), abs(b[0]))  # the first window's gradient bound, max(|L_0'(0)|, |L_0'(1)|)
    assert gate.g0_used == pytest.approx(g0, rel=1e-12)
    A_, B_, C_ = np.cumsum(a), np.cumsum(b), np.cumsum(c)
    star = np.clip(B_ / A_, 0.0, 1.0)
    best = A_ * star**2 - 2 * B_ * star + C_
    grid = np.linspace(0, 1, 10001)
    assert best[-1] <= min(A_[-1] * grid**2 - 2 * B_[-1] * grid + C_[-1]) + 1e-12  # the closed form is the min
    bound = np.array([adaptive_regret_bound(1.0, g[:T], K, g0).total for T in range(1, len(g) + 1)])
    assert np.all(online - best <= bound + 1e-9)
    assert (online - best)[-1] > 0.0


# -- per-module λ on an additive JointL2D ----------------------------------------------------------
BASE = np.array([[0.0, 0.2]] * K)  # a steady drift on the velocity, in every scenario
PUSH = {"none": BASE, "push": BASE + np.array([[0.0, 1.0], [0, 0], [0, 0]])}
PULL = {"none": BASE, "pull": BASE + np.array([[0.0, -1.0], [0, 0], [0, 0]])}


def joint_l2d() -> im.JointL2D:
    """Two modules whose effects add up on the baseline; the push module is read perfectly, the
    pull module always wrongly."""
    perfect = {t: {s: 1.0 - EPS if s == t else EPS for s in ("none", "push")} for t in ("none", "push")}
    wrong = {t: {s: EPS if s == t else 1.0 - EPS for s in ("none", "pull")} for t in ("none", "pull")}
    reader = TableReader({"pusher": perfect, "puller": wrong})
    mods = {
        "pusher": im.LanguageToDistribution(im.ScenarioLibrary.from_dict(PUSH), "Force of the pusher", reader),
        "puller": im.LanguageToDistribution(im.ScenarioLibrary.from_dict(PULL), "Force of the puller", reader),
    }
    return im.JointL2D(mods, baseline=BASE)


def joint_episode(rng: np.random.Generator, T: int, tag: str) -> tuple[np.ndarray, list[str], np.ndarray]:
    push = rng.random(T) < 0.25
    pull = rng.random(T) < 0.25
    w = np.stack([np.zeros(T), 0.2 + push * 1.0 - pull * 1.0], axis=1) + rng.normal(0, 0.05, (T, 2))
    ctx = [
        f"Log {tag}-{t}: [pusher:{'push' if push[t] else 'none'}] [puller:{'pull' if pull[t] else 'none'}]"
        for t in range(T)
    ]
    # the parts the gate should see: [b, m_push − b, m_pull − b] (the pull module is read wrongly)
    m_push = np.where(push[:, None, None], PUSH["push"], PUSH["none"]) - BASE
    m_pull = np.where(pull[:, None, None], PULL["none"], PULL["pull"]) - BASE
    parts = np.stack([np.broadcast_to(BASE, (T, K, 2)), m_push, m_pull], axis=1)
    return w, ctx, parts


def test_per_module_lambdas_on_an_additive_joint_l2d() -> None:
    l2d = joint_l2d()
    gate = TrustGate(per_module=True)
    loop = im.InstructMPC(im.LqMpc(A, B, Q, R, horizon=K), l2d, None, learning=False, gate=gate)
    assert gate.names == ("baseline", "pusher", "puller")
    rng = np.random.default_rng(7)
    lengths = [30] * 4
    data = [joint_episode(rng, T, f"e{i}") for i, T in enumerate(lengths)]
    lams, forecasts = [], []
    for w, ctx, _ in data:
        lam, fc, _, cost = play(loop, gate, w, ctx)
        loop.end_episode()
        lams.append(lam)
        forecasts += fc
    lams_all = np.concatenate(lams)
    parts = np.concatenate([d[2] for d in data])
    ref, _ = reference_lambdas(parts, np.concatenate([d[0] for d in data]), lengths, lam0=1.0, rule="adaptive")
    np.testing.assert_allclose(lams_all, ref, rtol=0, atol=1e-12)
    # the misread module is switched off, the well-read one kept (the baseline's λ finds its own
    # level: with the pulls no longer forecast, their mean effect is absorbed there)
    assert lams_all[-1, 2] < 0.1 and lams_all[-1, 1] > 0.8
    w, _, p = data[-1]
    classic, ungated = numpy_cost(w, np.zeros((len(w), K, 2))), numpy_cost(w, p.sum(axis=1))
    assert cost < classic < ungated and cost < 1.15 * numpy_cost(w, p[:, 1])  # ≈ trusting the pusher only
    # the forecast: mean Σ λ_i part_i, and joint trajectories λ_b b + Σ_i λ_i (W_i[s_i] − b)
    for lam, f, p in zip(lams_all, forecasts, parts, strict=True):
        np.testing.assert_allclose(f.mean, np.einsum("i,ijn->jn", lam, p), atol=1e-13)
        want = [lam[0] * BASE + lam[1] * (PUSH[a] - BASE) + lam[2] * (PULL[b] - BASE) for a in PUSH for b in PULL]
        np.testing.assert_allclose(f.trajectories, np.stack(want), atol=1e-13)
        np.testing.assert_allclose(f.probabilities @ f.trajectories.reshape(4, -1), f.mean.ravel(), atol=1e-12)


# -- run directory -------------------------------------------------------------------------------
def test_resume_in_mid_episode_is_bit_exact(tmp_path: Path) -> None:
    """Closing the loop in mid-episode ends that episode for the gate; the reopened loop goes on
    exactly as one loop that ended the episode there."""
    mpc = im.LqMpc(A, B, Q, R, horizon=K)
    (w0, c0, _), (w1, c1, _), (w2, c2, _) = episodes(8, [12, 15, 10])
    cut = 7
    straight = TrustGate(0.9, step="adaptive")
    loop = im.InstructMPC(mpc, make_l2d(NOISY), None, learning=False, gate=straight)
    want = []
    for w, c in ((w0, c0), (w1[:cut], c1[:cut]), (w1[cut:], c1[cut:]), (w2, c2)):
        want.append(play(loop, straight, w, c)[0])
        loop.end_episode()
    first = TrustGate(0.9, step="adaptive")
    loop = im.InstructMPC(mpc, make_l2d(NOISY), tmp_path, learning=False, gate=first)
    assert (tmp_path / "gate.npz").is_file()  # the run records its gate from the start
    got = [play(loop, first, w0, c0)[0]]
    loop.end_episode()
    got.append(play(loop, first, w1[:cut], c1[:cut])[0])
    loop.act(np.zeros(2), c1[cut])  # a step in flight when the loop closes is lost
    loop.close()
    again = TrustGate(0.9, step="adaptive")
    loop = im.InstructMPC(mpc, make_l2d(NOISY), tmp_path, learning=False, gate=again)
    assert again.tau == 12 + cut and np.array_equal(again.lam, first.lam)
    for w, c in ((w1[cut:], c1[cut:]), (w2, c2)):
        got.append(play(loop, again, w, c)[0])
        loop.end_episode()
    for a, b in zip(got, want, strict=True):
        assert np.array_equal(a, b)  # bit for bit
    assert again.stats["updates"] == straight.stats["updates"]
    w_all = np.concatenate([w0, w1, w2])
    ref, _ = reference_lambdas(
        single_parts(NOISY, [re.search(r"\[(\w+)\]", c).group(1) for c in [*c0, *c1, *c2]]),  # type: ignore[union-attr]
        w_all, [12, cut, 15 - cut, 10], lam0=0.9, rule="adaptive",
    )  # fmt: skip
    np.testing.assert_allclose(np.concatenate(got), ref, rtol=0, atol=1e-12)


def test_run_dir_with_and_without_a_gate_do_not_mix(tmp_path: Path) -> None:
    mpc = im.LqMpc(A, B, Q, R, horizon=K)
    (w, c, _), = episodes(9, [8])  # fmt: skip
    gated, plain = tmp_path / "gated", tmp_path / "plain"
    loop = im.InstructMPC(mpc, make_l2d(NOISY), gated, learning=False, gate=TrustGate(0.9))
    loop.act(np.zeros(2), c[0])
    loop.observe(w[0])
    loop.close()
    with pytest.raises(RunDirMismatchError, match="made with a TrustGate") as e:
        im.InstructMPC(mpc, make_l2d(NOISY), gated, learning=False)
    assert e.value.argument == "gate"
    with pytest.raises(RunDirMismatchError, match=r"lam0=0\.9") as e:
        im.InstructMPC(mpc, make_l2d(NOISY), gated, learning=False, gate=TrustGate(0.5))
    assert e.value.argument == "gate"
    with pytest.raises(RunDirMismatchError, match="step='adaptive'"):
        im.InstructMPC(mpc, make_l2d(NOISY), gated, learning=False, gate=TrustGate(0.9, step="paper", grad_bound=1.0))
    im.InstructMPC(mpc, make_l2d(NOISY), gated, learning=False, gate=TrustGate(0.9))  # the same settings open
    # a run directory made without a gate (as every one before the gate existed): no gate.npz
    loop = im.InstructMPC(mpc, make_l2d(NOISY), plain, learning=False)
    loop.act(np.zeros(2), c[0])
    loop.observe(w[0])
    loop.end_episode()
    assert not (plain / "gate.npz").exists()
    with pytest.raises(RunDirMismatchError, match="made without a gate") as e:
        im.InstructMPC(mpc, make_l2d(NOISY), plain, learning=False, gate=TrustGate())
    assert e.value.argument == "gate" and not (plain / "gate.npz").exists()
    assert im.InstructMPC(mpc, make_l2d(NOISY), plain, learning=False).episodes == 1  # opens as "no gate"


def test_bad_input_raises_typed_errors_naming_the_argument() -> None:
    mpc = im.LqMpc(A, B, Q, R, horizon=K)
    for value in (1.5, -0.1, float("nan"), True, "1"):
        with pytest.raises(InvalidArgumentError) as e:
            TrustGate(value)  # type: ignore[arg-type]
        assert e.value.argument == "lam0"
    for kwargs, arg in (
        ({"step": "sgd"}, "step"),
        ({"step": "paper"}, "grad_bound"),
        ({"grad_bound": 0.0}, "grad_bound"),
        ({"g0": -1.0}, "g0"),
        ({"loss": "huber"}, "loss"),
        ({"per_module": "yes"}, "per_module"),
    ):
        with pytest.raises(InvalidArgumentError) as e:
            TrustGate(**kwargs)  # type: ignore[arg-type]
        assert e.value.argument == arg, kwargs
    l2d = make_l2d(NOISY)
    cases: list[tuple[Any, Any, Any, str]] = [
        (mpc, l2d, "gate", "expected a TrustGate"),
        (MostLikely(), l2d, TrustGate(loss="tailored"), "needs an LqMpc"),
        (mpc, l2d, TrustGate(per_module=True), "add up"),
        (mpc, explicit_joint(), TrustGate(per_module=True), "add up"),
        (mpc, affine_head(mpc), TrustGate(), "AffineHead"),
    ]
    for ctrl, l2, gate, words in cases:
        with pytest.raises(InvalidArgumentError, match=words) as e:
            im.InstructMPC(ctrl, l2, None, learning=False, gate=gate)
        assert e.value.argument == "gate"
    gate = TrustGate()
    im.InstructMPC(mpc, l2d, None, learning=False, gate=gate)
    with pytest.raises(LoopStateError, match="another loop") as e:
        im.InstructMPC(mpc, l2d, None, learning=False, gate=gate)
    assert e.value.argument == "gate"
    with pytest.raises(LoopStateError, match="not attached"):
        TrustGate().loss_gradient(np.zeros((1, 2)), np.zeros((1, 1, 2)), [1.0])


def explicit_joint() -> im.JointL2D:
    """A JointL2D with explicit joint trajectories (a product of factors, like the robot's)."""
    j = joint_l2d()
    return im.JointL2D(j.modules, trajectories=j.trajectories.reshape(2, 2, K, 2))


def affine_head(mpc: im.LqMpc) -> im.AffineHead:
    class Feats:
        dim, scenarios, names = 3, 3, tuple(SCEN)
        trajectories = np.stack(list(SCEN.values()))

        def features(self, contexts: Any) -> np.ndarray:
            return np.full((len(contexts), 3), 1 / 3)

        def prefetch(self, contexts: Any) -> None:
            pass

        def fingerprint(self) -> str:
            return "feats"

    return im.AffineHead(Feats(), mpc, im.OgdSettings(radius=10.0, grad_bound=1.0))


# -- the docs' example ---------------------------------------------------------------------------
def test_the_docs_example_runs(tmp_path: Path) -> None:
    doc = (Path(__file__).resolve().parents[2] / "docs" / "gate.md").read_text(encoding="utf-8")
    code = doc.split("## Example", 1)[1].split("```python\n", 1)[1].split("```", 1)[0]
    res = subprocess.run(
        [sys.executable, "-c", code], cwd=tmp_path, capture_output=True, text=True, timeout=300, check=False,
        env={**os.environ, "INSTRUCTMPC_TORCH_THREADS": "1"},
    )  # fmt: skip
    assert res.returncode == 0, res.stderr[-3000:]
    rows = [line.split() for line in res.stdout.strip().splitlines()]
    lam = [float(r[3]) for r in rows]
    gated, classic = float(rows[-1][5]), float(rows[-1][7])
    assert lam[-1] < 0.05 and gated <= 1.05 * classic, res.stdout
    assert (tmp_path / "runs" / "cart-gate" / "gate.npz").is_file()


# -- with the bundled language model: the gate across a DPO round ----------------------------------
@pytest.mark.model
def test_gate_keeps_learning_across_a_dpo_round(tmp_path: Path) -> None:
    require("torch")
    mpc = im.LqMpc(A, B, Q, R, horizon=K)
    l2d = im.LanguageToDistribution(im.ScenarioLibrary.from_dict(SCEN), TASK)
    gate = TrustGate(0.8)
    loop = im.InstructMPC(
        mpc, l2d, tmp_path, threshold=16, rounds=1, dpo=im.DpoSettings(max_steps=4, batch_size=4), gate=gate
    )
    assert loop.learners[-1] is gate  # the DPO learner first, the gate last
    rng = np.random.default_rng(0)
    lam_before_round = None
    for e in range(2):
        w, ctx, _ = make_episode(rng, 24, f"m{e}")
        x = np.zeros(2)
        for t in range(24):
            u = loop.act(x, ctx[t].replace("[", "").replace("]", " hits the cart."))
            x = A @ x + B @ u + w[t]
            loop.observe(w[t])
            if loop.rounds_done == 1 and lam_before_round is None:
                lam_before_round, tau_at_round = gate.lam, gate.tau
        loop.end_episode()
    assert loop.rounds_done == 1 and lam_before_round is not None
    assert gate.tau == 48 and gate.stats["updates"] == 48 - K + 1
    assert tau_at_round < 48 and not np.array_equal(gate.lam, lam_before_round)  # it went on learning
    saved = TrustGate(0.8)
    im.InstructMPC(mpc, im.LanguageToDistribution(im.ScenarioLibrary.from_dict(SCEN), TASK), tmp_path, gate=saved)
    assert np.array_equal(saved.lam, gate.lam) and saved.tau == 48
