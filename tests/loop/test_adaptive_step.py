"""The adaptive step (AdaGrad-norm with delayed gradients) of ``im.AffineHead`` and the trust gate,
and the regret bounds of both step rules: the head's adaptive step against a plain numpy loop, the
paper step's files unchanged; on a small LQ plant the measured regret against the best fixed λ
(closed form, checked on a grid) or Θ (cvxpy) in hindsight stays below the bound at every T; the
bound functions against brute-force delayed AdaGrad runs."""

from __future__ import annotations

import hashlib
import itertools
import json
import re
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import scipy.linalg

import instructmpc as im
from instructmpc.errors import InvalidArgumentError, InvalidParameterError, RunDirMismatchError
from instructmpc.loop import AffineHead, OgdSettings, TrustGate
from instructmpc.theory import (
    adaptive_learning_rates,
    adaptive_regret_bound,
    delayed_regret_bound,
    learning_rates,
    theorem1_bound,
)
from tests.helpers.cart import A, B, K, Q, R
from tests.helpers.deps import require

N = 2
KICK = {"calm": 0.0, "push": 1.0, "pull": -1.0}
W = np.stack([np.array([[0.0, v], [0.0, 0.0], [0.0, 0.0]]) for v in KICK.values()])  # (S, K, n)
# a reader that sees the kicks but raises false alarms when all is calm: the best fixed trust is
# in between
HALF = {
    "calm": {"calm": 0.5, "push": 0.4, "pull": 0.1},
    "push": {"push": 0.9, "pull": 0.05, "calm": 0.05},
    "pull": {"pull": 0.9, "push": 0.05, "calm": 0.05},
}


def law() -> tuple[list[np.ndarray], np.ndarray, np.ndarray, np.ndarray]:
    """(F')^j P for all j < 400, H, P and F, from scipy's DARE and the formulas."""
    P = scipy.linalg.solve_discrete_are(A, B, Q, R)
    S = R + B.T @ P @ B
    F = A - B @ np.linalg.solve(S, B.T @ P @ A)
    powers = [P]
    for _ in range(399):
        powers.append(F.T @ powers[-1])
    return powers, B @ np.linalg.solve(S, B.T), P, F


def cost_gap_parts(w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per step t of one episode: v_t = Σ_{τ≥t} (F')^{τ−t} P w_τ (the whole future) and
    v̂_t = Σ_{j<h_t} (F')^j P w_{t+j} (the window), both (T, n)."""
    M, *_ = law()
    T = len(w)
    v = np.array([sum(M[j] @ w[t + j] for j in range(T - t)) for t in range(T)])
    vh = np.array([sum(M[j] @ w[t + j] for j in range(min(K, T - t))) for t in range(T)])
    return v, vh


class Reader:
    """A scoring backend: the context names its true scenario, ``[name]``; the answer is log p
    from a table."""

    version = 0

    def __init__(self, table: dict[str, dict[str, float]]) -> None:
        self.table = table

    def score(self, prefix: str, suffixes: list[str], candidates: list[str]) -> np.ndarray:
        return np.array(
            [[np.log(self.table[re.search(r"\[(\w+)\]", s).group(1)][c.strip()]) for c in candidates] for s in suffixes]  # type: ignore[union-attr]
        )


def cart_episode(seed: int, T: int) -> tuple[np.ndarray, list[str], list[str]]:
    rng = np.random.default_rng(seed)
    labels = ["calm"] * T
    for t in range(1, T, 3):
        labels[t] = str(rng.choice(["push", "pull"]))
    w = np.array([[0.0, KICK[lab]] for lab in labels]) + rng.normal(0, 0.1, (T, N))
    return w, [f"Log {t}: [{lab}]" for t, lab in enumerate(labels)], labels


def run(
    loop: im.InstructMPC, w: np.ndarray, ctx: list[str], gate: TrustGate | None = None
) -> tuple[np.ndarray, float, np.ndarray]:
    """One episode: the forecasts the controller used (T, K, n, zero-padded), the cost, and the
    gate's λ per step (T,) if a gate is given."""
    x, used, cost, lams = np.zeros(N), [], 0.0, []
    for t in range(len(w)):
        if gate is not None:
            lams.append(float(gate.lam[0]))
        u = loop.act(x, ctx[t])
        f = loop.last_forecast
        used.append(np.pad(f.mean, ((0, K - len(f.mean)), (0, 0))))
        cost += float(x @ Q @ x + u @ R @ u)
        x = A @ x + B @ u + w[t]
        loop.observe(w[t])
    loop.end_episode()
    return np.array(used), cost + float(x @ law()[2] @ x), np.array(lams)


# -- the trust gate's regret -------------------------------------------------------------------
@pytest.mark.parametrize("rule", ["paper", "adaptive"])
def test_gate_cost_regret_stays_below_its_bound_at_every_T(rule: str) -> None:
    T = 60
    w, ctx, labels = cart_episode(1, T)
    M, H, *_ = law()
    p = np.array([[HALF[lab][s] for s in KICK] for lab in labels])
    wh = np.einsum("ts,skn->tkn", p, W)  # ŵ^{L2D}_t (T, K, n)
    hs = np.minimum(K, T - np.arange(T))
    u = np.array([sum(M[j] @ wh[t, j] for j in range(hs[t])) for t in range(T)])
    v, vh = cost_gap_parts(w)
    a, b, c = (np.einsum("ti,ij,tj->t", x, H, y) for x, y in ((u, u), (u, v), (v, v)))  # f_t = aλ² − 2bλ + c
    bh = np.einsum("ti,ij,tj->t", u, H, vh)
    grad = lambda lam: 2 * (a * lam - bh)  # noqa: E731  dL_t/dλ of the tailored loss (window only)
    G = float(np.max(np.abs(np.stack([grad(0.0), grad(1.0)]))))  # sup over [0, 1] of |L_t'|
    gate = TrustGate(1.0, step=rule, grad_bound=G if rule == "paper" else None)  # type: ignore[arg-type]
    mpc = im.LqMpc(A, B, Q, R, horizon=K)
    loop = im.InstructMPC(mpc, im.LanguageToDistribution(dict(zip(KICK, W, strict=True)), "Cart", Reader(HALF)), None,
                          learning=False, gate=gate)  # fmt: skip
    used, cost, lam = run(loop, w, ctx, gate)
    np.testing.assert_allclose(used, lam[:, None, None] * wh, atol=1e-12)  # the controller got λ_t ŵ_t
    f_online = a * lam**2 - 2 * b * lam + c
    assert f_online.sum() == pytest.approx(cost - mpc.optimal_cost(np.zeros(N), w), rel=1e-9)  # the cost-gap identity
    online = np.cumsum(f_online)
    A_, B_, C_ = np.cumsum(a), np.cumsum(b), np.cumsum(c)
    star = np.clip(np.divide(B_, A_, out=np.zeros(T), where=A_ > 0), 0.0, 1.0)  # best fixed λ of each prefix
    best = A_ * star**2 - 2 * B_ * star + C_
    grid = np.linspace(0.0, 1.0, 2001)
    assert np.all(best <= (A_[:, None] * grid**2 - 2 * B_[:, None] * grid + C_[:, None]).min(axis=1) + 1e-9)
    assert 0.05 < star[-1] < 0.95  # an interior trust: neither ignoring nor trusting fully is best
    regret = online - best
    g = np.abs(grad(lam))
    ld = 2 * np.abs(np.einsum("ti,ij,tj->t", u, H, v - vh))  # LD_t = |∇L_t − ∇f_t|, λ-independent
    if rule == "paper":
        bound = np.array([theorem1_bound(n, K, 1.0, G, ld[:n]).total for n in range(1, T + 1)])
        steps = learning_rates(T + K - 1, K, 1.0, G)[K - 1 :]
        realised = np.array([delayed_regret_bound(1.0, g[:n], K, steps[:n], ld[:n]).total for n in range(1, T + 1)])
        assert np.all(realised <= bound + 1e-9)  # with ‖g‖ <= G the realised bound is below Theorem 1's
    else:
        first = next(s for s in range(T) if max(abs(grad(0.0)[s]), abs(grad(1.0)[s])) > 0)
        g0 = max(abs(grad(0.0)[first]), abs(grad(1.0)[first]))  # the first window's gradient bound
        assert gate.g0_used == pytest.approx(g0, rel=1e-12)
        bound = np.array([adaptive_regret_bound(1.0, g[:n], K, g0, ld[:n]).total for n in range(1, T + 1)])
    assert np.all(regret <= bound + 1e-9), float(np.max(regret - bound))
    assert regret.max() > 0.0


# -- the affine head's adaptive step ---------------------------------------------------------------
class TableFeatures:
    """A fixed feature table: context ``"c<i>"`` is row i; the first S columns are probabilities."""

    def __init__(self, table: np.ndarray) -> None:
        self.table = table

    dim = property(lambda self: int(self.table.shape[1]))
    scenarios = property(lambda self: int(W.shape[0]))
    names = property(lambda self: tuple(KICK))
    trajectories = property(lambda self: W)

    def features(self, contexts: Any) -> np.ndarray:
        return np.stack([self.table[int(c[1:])] for c in contexts])

    def prefetch(self, contexts: Any) -> None:
        pass

    def fingerprint(self) -> str:
        return hashlib.sha256(self.table.tobytes()).hexdigest()[:16]


def features(rng: np.random.Generator, steps: int) -> np.ndarray:
    return np.concatenate([rng.dirichlet(np.ones(3), size=steps), rng.normal(size=(steps, 1))], axis=1)


def numpy_adaptive_head(
    phi: np.ndarray, w: np.ndarray, lengths: list[int], theta0: np.ndarray, radius: float, g0: float
):  # type: ignore[no-untyped-def]
    """Delayed projected AdaGrad-norm with the tailored loss over chained episodes, from the formulas."""
    M, H, *_ = law()
    D = 2 * radius
    ends = np.repeat(np.cumsum(lengths), lengths)
    thetas, acc, norms = [theta0.copy()], 0.0, []
    for tau in range(len(w)):
        theta = thetas[tau].copy()
        s = tau - K + 1
        if s >= 0:
            h = min(K, ends[s] - s)
            e = w[s : s + h] - np.einsum("p,pjn->jn", phi[s], thetas[s])[:h]
            psi = sum(M[j] @ e[j] for j in range(h))
            g = np.zeros((K, N))
            for j in range(h):
                g[j] = -2.0 * M[j].T @ H @ psi
            grad = np.einsum("p,jn->pjn", phi[s], g)
            norms.append(float(np.linalg.norm(grad)))
            acc += norms[-1] ** 2
            theta = theta - D / np.sqrt((2 * K - 1) * (g0**2 + acc)) * grad
            nrm = np.linalg.norm(theta)
            if nrm > radius:
                theta *= radius / nrm
        thetas.append(theta)
    return thetas, np.array(norms)


@pytest.mark.parametrize("g0", [None, 0.3])
def test_adaptive_head_is_adagrad_norm_of_a_numpy_loop(g0: float | None) -> None:
    rng = np.random.default_rng(2)
    lengths = [11, 8, 13]
    total = sum(lengths)
    phi = features(rng, total)
    w = rng.normal(scale=0.4, size=(total, N))
    radius = 1.05 * float(np.linalg.norm(W))  # a tight ball: projections happen
    settings = OgdSettings(radius=radius, grad_bound=0.8, step="adaptive", g0=g0)
    head = AffineHead(TableFeatures(phi), im.LqMpc(A, B, Q, R, horizon=K), settings)
    loop = im.InstructMPC(im.LqMpc(A, B, Q, R, horizon=K), head, None)
    starts = np.concatenate([[0], np.cumsum(lengths)])
    for a, b in itertools.pairwise(starts):
        run(loop, w[a:b], [f"c{i}" for i in range(a, b)])
    thetas, _ = numpy_adaptive_head(phi, w, lengths, head.theta0, radius, 0.8 if g0 is None else g0)
    np.testing.assert_allclose(head.theta, thetas[-1], rtol=0, atol=1e-12)
    assert head.stats["projections"] > 0 and head.stats["updates"] == total - K + 1
    assert np.linalg.norm(head.theta - head.theta0) > 0.1


def test_head_adaptive_regret_stays_below_the_bound_at_every_T() -> None:
    cp = require("cvxpy")
    rng = np.random.default_rng(3)
    T = 40
    phi = features(rng, T)
    w = rng.normal(scale=0.4, size=(T, N))
    radius = 2.0 * float(np.linalg.norm(W))
    settings = OgdSettings(radius=radius, grad_bound=1.0, step="adaptive")
    mpc = im.LqMpc(A, B, Q, R, horizon=K)
    head = AffineHead(TableFeatures(phi), mpc, settings)
    used, _, _ = run(im.InstructMPC(mpc, head, None), w, [f"c{i}" for i in range(T)])
    M, H, *_ = law()
    v, vh = cost_gap_parts(w)
    hs = np.minimum(K, T - np.arange(T))
    # ψ_t(θ) = v_t − U_t θ, θ = vec Θ in (p, k, n) order: U_t[:, (i, j, :)] = φ_{t,i} (F')^j P, j < h_t
    p = phi.shape[1]
    U = np.zeros((T, N, p, K, N))
    for t in range(T):
        for i, j in itertools.product(range(p), range(hs[t])):
            U[t, :, i, j, :] = phi[t, i] * M[j]
    U = U.reshape(T, N, -1)
    evals, evecs = np.linalg.eigh(H)
    Hh = evecs @ np.diag(np.sqrt(np.clip(evals, 0, None))) @ evecs.T  # H^{1/2}
    used_sum = np.array([sum(M[j] @ used[t, j] for j in range(hs[t])) for t in range(T)])
    f_online = np.einsum("ti,ij,tj->t", v - used_sum, H, v - used_sum)
    g_w = [np.array([-2 * M[j].T @ H @ (vh[t] - used_sum[t]) for j in range(hs[t])]) for t in range(T)]
    g = np.array([np.linalg.norm(phi[t]) * np.linalg.norm(g_w[t]) for t in range(T)])  # ‖∇_Θ L_t(Θ_t)‖
    ld = np.array([np.linalg.norm(phi[t]) * np.linalg.norm([2 * M[j].T @ H @ (v[t] - vh[t]) for j in range(hs[t])])
                   for t in range(T)])  # fmt: skip
    theta = cp.Variable(U.shape[2])
    for n in range(1, T + 1):
        Z = np.concatenate([Hh @ U[t] for t in range(n)])
        y = np.concatenate([Hh @ v[t] for t in range(n)])
        prob = cp.Problem(cp.Minimize(cp.sum_squares(Z @ theta - y)), [cp.norm(theta, 2) <= radius])
        best = prob.solve()
        bound = adaptive_regret_bound(2 * radius, g[:n], K, settings.grad_bound, ld[:n])
        assert f_online[:n].sum() - best <= bound.total + 1e-6, n


# -- what the paper step keeps ---------------------------------------------------------------------
def test_paper_step_files_are_unchanged_and_rules_do_not_mix(tmp_path: Path) -> None:
    rng = np.random.default_rng(4)
    phi = features(rng, 30)
    feats = TableFeatures(phi)
    mpc = im.LqMpc(A, B, Q, R, horizon=K)
    paper = OgdSettings(radius=5.0, grad_bound=1.0)
    assert paper.step == "paper" and paper.fingerprint() == {"radius": 5.0, "grad_bound": 1.0, "loss": "tailored"}
    head = AffineHead(feats, mpc, paper)
    run(im.InstructMPC(mpc, head, tmp_path), rng.normal(size=(10, N)), [f"c{i}" for i in range(10)])
    state = dict(np.load(tmp_path / "head.npz"))
    assert not any(key.startswith("head_step") for key in state)
    # the fingerprint as the code before the step rule wrote it (dataclasses.asdict of the settings)
    old = {
        "features": feats.fingerprint(),
        "theta0_sha256": hashlib.sha256(np.ascontiguousarray(np.round(head.theta0, 12) + 0.0).tobytes()).hexdigest()[
            :16
        ],
        "settings": {"radius": 5.0, "grad_bound": 1.0, "loss": "tailored"},
        "shape": [4, K, N],
    }
    assert json.loads(str(state["head_fingerprint"])) == old
    fresh = AffineHead(feats, mpc, paper)
    fresh.restore(state)
    np.testing.assert_array_equal(fresh.theta, head.theta)
    adaptive = OgdSettings(radius=5.0, grad_bound=1.0, step="adaptive")
    assert adaptive.fingerprint()["step"] == "adaptive"
    with pytest.raises(RunDirMismatchError):
        im.InstructMPC(mpc, AffineHead(feats, mpc, adaptive), tmp_path)
    # an adaptive head resumes its accumulator exactly
    d2 = tmp_path / "adaptive"
    ws = [rng.normal(size=(10, N)) for _ in range(3)]
    ctx = [[f"c{i}" for i in range(10 * e, 10 * e + 10)] for e in range(3)]
    straight = AffineHead(feats, mpc, adaptive)
    loop = im.InstructMPC(mpc, straight, None)
    for e in range(3):
        run(loop, ws[e], ctx[e])
    first = AffineHead(feats, mpc, adaptive)
    loop = im.InstructMPC(mpc, first, d2)
    for e in range(2):
        run(loop, ws[e], ctx[e])
    again = AffineHead(feats, mpc, adaptive)
    run(im.InstructMPC(mpc, again, d2), ws[2], ctx[2])
    np.testing.assert_array_equal(again.theta, straight.theta)
    with pytest.raises(RunDirMismatchError):
        im.InstructMPC(mpc, AffineHead(feats, mpc, OgdSettings(5.0, 1.0, step="adaptive", g0=2.0)), d2)
    with pytest.raises(RunDirMismatchError):
        im.InstructMPC(mpc, AffineHead(feats, mpc, paper), d2)


def test_bad_step_settings_raise_typed_errors() -> None:
    for kwargs, arg in (
        ({"step": "sgd"}, "step"),
        ({"step": "adaptive", "g0": -1.0}, "g0"),
        ({"g0": float("inf")}, "g0"),
    ):
        with pytest.raises(InvalidArgumentError) as e:
            OgdSettings(radius=1.0, grad_bound=1.0, **kwargs)  # type: ignore[arg-type]
        assert e.value.argument == arg


# -- the bound functions ---------------------------------------------------------------------------
def test_adaptive_rates_are_the_formula() -> None:
    g = np.array([0.0, 0.0, 2.0, 0.5, 0.0, 1.0])
    for g0 in (0.0, 0.7):
        got = adaptive_learning_rates(2.0, g, 3, g0)
        acc = g0**2 + np.cumsum(g**2)
        with np.errstate(divide="ignore"):
            np.testing.assert_allclose(got, 2.0 / np.sqrt(5 * acc), rtol=1e-15)
    assert np.isinf(adaptive_learning_rates(1.0, g, 2, 0.0)[:2]).all()


def test_the_bound_holds_for_brute_force_delayed_adagrad_and_its_closed_form_is_above_it() -> None:
    """Delayed projected AdaGrad-norm on random separable quadratics over [0, 1]^m (written here),
    regret against the exact best point in hindsight: below the realised bound, which is below
    the closed form when its condition on g0 holds; and the paper rule's realised bound is below
    Theorem 1's."""
    rng = np.random.default_rng(5)
    for trial in range(150):
        k, T, m = int(rng.integers(1, 6)), int(rng.integers(1, 60)), int(rng.integers(1, 3))
        D = np.sqrt(m)
        a, c = rng.uniform(0.1, 3, size=(T, m)), rng.normal(0.5, 1.0, size=(T, m))
        big = trial % 2 == 0
        g0 = float(np.sqrt(k) * 2 * 3 * 2.5) if big else float(rng.choice([0.0, 0.5]))  # big: >= √(k−1) max‖g‖
        x, xs, gs, acc = np.full(m, rng.uniform(0, 1)), [], [], 0.0
        for t in range(T):
            xs.append(x.copy())
            gs.append(2 * a[t] * (x - c[t]))
            if t - k + 1 >= 0:
                gv = gs[t - k + 1]
                acc += float(gv @ gv)
                tot = g0**2 + acc
                x = np.clip(x - (D / np.sqrt((2 * k - 1) * tot) if tot > 0 else 0.0) * gv, 0.0, 1.0)
        xstar = np.clip((a * c).sum(0) / a.sum(0), 0.0, 1.0)
        X = np.array(xs)
        regret = float(np.sum(a * (X - c) ** 2) - np.sum(a * (xstar - c) ** 2))
        norms = np.linalg.norm(np.array(gs), axis=1)
        out = adaptive_regret_bound(D, norms, k, g0)
        assert regret <= out.total + 1e-9, (trial, regret, out)
        if big and k <= T:
            assert out.total <= out.simplified + 1e-9, (trial, out)
        G = float(norms.max()) + 1e-12
        paper = delayed_regret_bound(D, norms, k, learning_rates(T + k - 1, k, D, G)[k - 1 :])
        assert paper.total <= theorem1_bound(T, k, D, G, 0.0).total + 1e-9


def test_bound_functions_reject_bad_input() -> None:
    g = np.ones(5)
    cases = [
        (lambda: adaptive_regret_bound(0.0, g, 2, 1.0), "D"),
        (lambda: adaptive_regret_bound(1.0, g, 0, 1.0), "k"),
        (lambda: adaptive_regret_bound(1.0, -g, 2, 1.0), "grads"),
        (lambda: adaptive_regret_bound(1.0, np.ones((5, 2)), 2, 1.0), "grads"),
        (lambda: adaptive_regret_bound(1.0, g, 2, -1.0), "g0"),
        (lambda: adaptive_regret_bound(1.0, g, 2, 1.0, ld=-g), "ld"),
        (lambda: delayed_regret_bound(1.0, g, 2, np.arange(1.0, 6.0)), "steps"),
        (lambda: delayed_regret_bound(1.0, g, 2, np.ones(4)), "steps"),
        (lambda: delayed_regret_bound(1.0, g, 2, np.zeros(5)), "steps"),
    ]
    for call, arg in cases:
        with pytest.raises(InvalidParameterError) as e:
            call()
        assert e.value.argument == arg
