"""The affine head (``im.AffineHead``): Θ_0 is the paper's L2D, its gradient is the tailored
loss's, and inside ``im.InstructMPC`` over chained episodes it is exactly the delayed projected
online step (a plain numpy loop written here, and the Rust chained loop)."""

from __future__ import annotations

import hashlib
import itertools
from pathlib import Path
from typing import Any

import numpy as np
import pytest

import instructmpc as im
from instructmpc.experiments.robot import application as R
from instructmpc.loop import AffineHead, InstructMPC, LoopInputError, OgdSettings, RunDirMismatchError
from tests.helpers.paths import DOCS

K = 4


class TableFeatures:
    """A fixed feature table (the head's input, not the component under test): context ``"c<i>"``
    maps to row i of ``table``; the first ``S`` columns are a probability vector."""

    def __init__(self, table: np.ndarray, trajectories: np.ndarray) -> None:
        self.table = table
        self._W = trajectories

    @property
    def dim(self) -> int:
        return int(self.table.shape[1])

    @property
    def scenarios(self) -> int:
        return int(self._W.shape[0])

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(f"s{i}" for i in range(self.scenarios))

    @property
    def trajectories(self) -> np.ndarray:
        return self._W

    def features(self, contexts: Any) -> np.ndarray:
        return np.stack([self.table[int(c[1:])] for c in contexts])

    def prefetch(self, contexts: Any) -> None:
        pass

    def fingerprint(self) -> str:
        return hashlib.sha256(self.table.tobytes() + self._W.tobytes()).hexdigest()[:16]


@pytest.fixture(scope="module")
def plant() -> Any:
    env = R.RobotTracking(T=30)
    return env, im.LqMpc(env.A, env.B, env.Q, env.R, horizon=K)


def _table(rng: np.random.Generator, steps: int, S: int = 3, q: int = 2) -> np.ndarray:
    p = rng.dirichlet(np.ones(S), size=steps)
    return np.concatenate([p, rng.normal(size=(steps, q))], axis=1)


def _numpy_reference(mpc: Any, phi: np.ndarray, w: np.ndarray, lengths: list[int], theta0: np.ndarray, s: OgdSettings):
    """Delayed projected OGD with the tailored loss over chained episodes, from the formulas."""
    P, F, H = mpc.P, mpc.F, mpc.H
    n = P.shape[0]
    M = [np.linalg.matrix_power(F.T, j) @ P for j in range(K)]
    ends = np.repeat(np.cumsum(lengths), lengths)
    thetas, w_hat = [theta0.copy()], np.zeros((len(w), K, n))
    for tau in range(len(w)):
        h = min(K, ends[tau] - tau)
        w_hat[tau, :h] = np.einsum("p,pjn->jn", phi[tau], thetas[tau])[:h]
        theta = thetas[tau].copy()
        sidx = tau - K + 1
        if sidx >= 0:
            hs = min(K, ends[sidx] - sidx)
            e = w[sidx : sidx + hs] - np.einsum("p,pjn->jn", phi[sidx], thetas[sidx])[:hs]
            psi = sum(M[j] @ e[j] for j in range(hs))
            g = np.zeros((K, n))
            for j in range(hs):
                g[j] = -2.0 * M[j].T @ H @ psi
            eta = 2 * s.radius / (s.grad_bound * np.sqrt(2 * (2 * K - 1) * (tau + 1)))
            theta = theta - eta * np.einsum("p,jn->pjn", phi[sidx], g)
            nrm = np.linalg.norm(theta)
            if nrm > s.radius:
                theta *= s.radius / nrm
        thetas.append(theta)
    return w_hat, thetas[-1]


def _run_loop(loop: InstructMPC, env: Any, contexts: list[list[str]], ws: list[np.ndarray]) -> np.ndarray:
    out = []
    for ctx, w in zip(contexts, ws, strict=True):
        x = env.x0()
        for t, c in enumerate(ctx):
            u = loop.act(x, c)
            out.append(np.pad(loop.last_forecast.mean, ((0, K - len(loop.last_forecast.mean)), (0, 0))))
            x = env.A @ x + env.B @ u + w[t]
            loop.observe(w[t])
        loop.end_episode()
    return np.array(out)


def test_head_in_the_loop_is_the_delayed_projected_step(plant: Any) -> None:
    env, mpc = plant
    rng = np.random.default_rng(3)
    lengths = [9, 13, 7]
    total = sum(lengths)
    W = rng.normal(scale=0.3, size=(3, K, 4))
    feats = TableFeatures(_table(rng, total), W)
    w = rng.normal(scale=0.2, size=(total, 4))
    # a small ball, so projections happen; a modest G, so steps are large enough to matter
    settings = OgdSettings(radius=1.05 * float(np.linalg.norm(W)), grad_bound=0.5)
    head = AffineHead(feats, mpc, settings)
    starts = np.concatenate([[0], np.cumsum(lengths)])
    contexts = [[f"c{i}" for i in range(a, b)] for a, b in itertools.pairwise(starts)]
    ws = [w[a:b] for a, b in itertools.pairwise(starts)]
    loop = InstructMPC(mpc, head, None)
    used = _run_loop(loop, env, contexts, ws)
    ref_hat, ref_theta = _numpy_reference(mpc, feats.table, w, lengths, head.theta0, settings)
    ends = np.repeat(np.cumsum(lengths), lengths)
    mask = np.arange(K)[None, :] < np.minimum(K, ends - np.arange(total))[:, None]
    np.testing.assert_allclose(used * mask[:, :, None], ref_hat, atol=1e-12, rtol=0)
    np.testing.assert_allclose(head.theta, ref_theta, atol=1e-12, rtol=0)
    assert head.stats["projections"] > 0 and head.stats["updates"] == total - K + 1
    # the Rust chained loop on the same data (what the experiment replays for the regret)
    from instructmpc.theory import ParameterBall, TheorySystem

    system = TheorySystem(env.A, env.B, env.Q, env.R, K, feats.dim)
    rust = system.online(
        "tailored", w, feats.table, ParameterBall(settings.radius), settings.grad_bound, theta0=head.theta0,
        episode_lengths=lengths,
    )  # fmt: skip
    np.testing.assert_allclose(np.asarray(rust.w_hat).reshape(ref_hat.shape) * mask[:, :, None], ref_hat, atol=1e-12)


def test_resume_between_episodes_continues_the_same_run(plant: Any, tmp_path: Path) -> None:
    env, mpc = plant
    rng = np.random.default_rng(5)
    W = rng.normal(scale=0.3, size=(3, K, 4))
    feats = TableFeatures(_table(rng, 30), W)
    w = rng.normal(scale=0.2, size=(30, 4))
    settings = OgdSettings(radius=2.0 * float(np.linalg.norm(W)), grad_bound=1.0)
    ctx = [[f"c{i}" for i in range(10 * e, 10 * e + 10)] for e in range(3)]
    ws = [w[10 * e : 10 * e + 10] for e in range(3)]
    straight = AffineHead(feats, mpc, settings)
    _run_loop(InstructMPC(mpc, straight, None), env, ctx, ws)
    first = AffineHead(feats, mpc, settings)
    _run_loop(InstructMPC(mpc, first, tmp_path), env, ctx[:2], ws[:2])
    assert (tmp_path / "head.npz").exists()
    again = AffineHead(feats, mpc, settings)
    loop = InstructMPC(mpc, again, tmp_path)  # picks up Θ, τ and the pending gradients
    assert loop.episodes == 2 and again.tau == 20
    _run_loop(loop, env, ctx[2:], ws[2:])
    np.testing.assert_allclose(again.theta, straight.theta, atol=1e-13, rtol=0)
    other = AffineHead(feats, mpc, OgdSettings(radius=settings.radius, grad_bound=2.0))
    with pytest.raises(RunDirMismatchError, match="other features"):
        InstructMPC(mpc, other, tmp_path)


def test_bad_arguments_raise_typed_errors(plant: Any) -> None:
    env, mpc = plant
    rng = np.random.default_rng(0)
    W = rng.normal(size=(3, K, 4))
    feats = TableFeatures(_table(rng, 5), W)
    with pytest.raises(ValueError, match="radius"):
        OgdSettings(radius=0.0, grad_bound=1.0)
    with pytest.raises(ValueError, match="grad_bound"):
        OgdSettings(radius=1.0, grad_bound=float("nan"))
    with pytest.raises(ValueError, match="loss"):
        OgdSettings(radius=1.0, grad_bound=1.0, loss="huber")
    with pytest.raises(ValueError, match="does not hold theta0"):
        AffineHead(feats, mpc, OgdSettings(radius=0.5 * float(np.linalg.norm(W)), grad_bound=1.0))
    with pytest.raises(ValueError, match="LqMpc"):
        AffineHead(feats, "mpc", OgdSettings(radius=100.0, grad_bound=1.0))
    head = AffineHead(feats, mpc, OgdSettings(radius=100.0, grad_bound=1.0))
    loop = InstructMPC(mpc, head, None)
    loop.act(env.x0(), "c0")
    with pytest.raises(LoopInputError, match="w"):
        loop.observe([np.nan, 0.0, 0.0, 0.0])
    with pytest.raises(LoopInputError, match="trajectories"):
        InstructMPC(mpc, AffineHead(feats, mpc, OgdSettings(radius=100.0, grad_bound=1.0)), None).act(
            env.x0(), "c0", trajectories=W
        )


def test_tailored_gradient_matches_finite_differences(plant: Any) -> None:
    _env, mpc = plant
    rng = np.random.default_rng(11)
    W = rng.normal(scale=0.3, size=(3, K, 4))
    feats = TableFeatures(_table(rng, 4), W)
    head = AffineHead(feats, mpc, OgdSettings(radius=100.0, grad_bound=1.0))
    P, F, H = mpc.P, mpc.F, mpc.H
    M = [np.linalg.matrix_power(F.T, j) @ P for j in range(K)]
    phi = feats.table[1]
    for h in (K, 2):
        window = rng.normal(scale=0.3, size=(h, 4))

        def loss(theta: np.ndarray, window: np.ndarray = window, h: int = h) -> float:
            e = window - np.einsum("p,pjn->jn", phi, theta)[:h]
            psi = sum(M[j] @ e[j] for j in range(h))
            return float(psi @ H @ psi)

        theta = head.theta0 + rng.normal(scale=0.1, size=head.shape)
        val, grad = head.core.loss_grad("tailored", window, phi, theta)
        assert val == pytest.approx(loss(theta), rel=1e-12)
        fd = np.zeros(head.shape)
        eps = 1e-6
        for idx in np.ndindex(*head.shape):
            d = np.zeros(head.shape)
            d[idx] = eps
            fd[idx] = (loss(theta + d) - loss(theta - d)) / (2 * eps)
        np.testing.assert_allclose(np.asarray(grad), fd, rtol=1e-6, atol=1e-8)


@pytest.mark.model
def test_head_at_theta0_reproduces_the_l2d_on_the_bundled_model(plant: Any, bundled_backend: Any) -> None:
    from instructmpc.l2d import LanguageFeatures

    env, _ = plant
    lib = R.build_scenario_library(env, k=K, episodes=30, seed=1)
    mpc = im.LqMpc(env.A, env.B, env.Q, env.R, horizon=K)
    l2d = im.LanguageToDistribution(lib, R.ROBOT_TASK, bundled_backend, calibration=("N/A",))
    basis = [
        "Weather radar: a gust from the north is coming.",
        "Expect a strong westerly gust this step.",
        "All quiet, no wind hitting the robot.",
        "The operator is drinking coffee.",
        "Heads up, light wind from the south hitting the robot next step.",
        "Anemometer report: calm conditions.",
    ]
    feats = LanguageFeatures(l2d, basis, components=3)
    head = AffineHead(feats, mpc, OgdSettings(radius=2.0 * float(np.linalg.norm(lib.trajectories)), grad_bound=1.0))
    contexts = [*basis[:3], "A blast from the east, now.", "Nothing to report."]
    np.testing.assert_allclose(head.predict(contexts, head.theta0), l2d.predict(contexts), rtol=0, atol=1e-12)
    # and through the loop: the first forecast is the L2D's ŵ, the probabilities the L2D's
    loop = InstructMPC(mpc, head, None)
    loop.act(env.x0(), contexts[3])
    np.testing.assert_allclose(loop.last_forecast.mean, l2d.predict(contexts[3:4])[0], rtol=0, atol=1e-12)
    np.testing.assert_allclose(loop.last_forecast.probabilities, l2d.probabilities(contexts[3:4])[0], atol=1e-15)


@pytest.mark.model
def test_the_docs_example_runs(tmp_path: Path) -> None:
    import os
    import subprocess
    import sys

    doc = (DOCS / "loop.md").read_text()
    code = doc.split("## The provable learner", 1)[1].split("```python\n", 1)[1].split("```", 1)[0]
    env = {**os.environ, "INSTRUCTMPC_TORCH_THREADS": "1"}
    res = subprocess.run(
        [sys.executable, "-c", code], cwd=tmp_path, capture_output=True, text=True, timeout=300, check=False, env=env
    )
    assert res.returncode == 0, res.stderr[-3000:]
    words = res.stdout.split()
    assert words[0] == "updates" and int(words[1]) == 3 * 60 - 3 + 1  # every step from the k-th on
    assert words[2] == "moved" and float(words[3]) > 0.0
    assert (tmp_path / "runs" / "cart-head" / "head.npz").is_file()
