"""The ``instructmpc_ogd`` method of the robot experiment, and Theorem 1 measured on it.

The head (:class:`~instructmpc.AffineHead`) is built from what is known before the run:

- features ``φ(c) = [p(s|c); z(c)]`` of the bundled model (the calibrated L2D's joint scenario
  probabilities and ``ogd_components`` principal components of its last hidden state at the end of
  each module's prompt), the components fixed on the contexts of ``ogd_basis_episodes`` historical
  episodes (fresh seeds);
- ``Θ_0`` = the paper's L2D, the ball ``‖Θ‖ ≤ ogd_radius_scale · ‖Θ_0‖``;
- the gradient bound G of the step size, measured on the same historical episodes
  (:meth:`~instructmpc.theory.TheorySystem.gradient_bounds`, the sup over the ball).

It runs through the warm-up episodes and then the evaluation episodes on
:class:`~instructmpc.InstructMPC`, learning at every step. Afterwards the chain of its episodes
is replayed through the theory code: the realised cost-gap terms ``ψ_t(Θ_t)'Hψ_t(Θ_t)`` (whose
per-episode sum is the closed-loop cost minus J*, checked), the best fixed head in hindsight
over the first T steps (exact: the loss is quadratic in Θ) and Theorem 1's bound with the
measured constants (D, the G measured on the run, the exact loss discrepancies, the step sizes
used), for T from 100 steps to the whole chain.
"""

from __future__ import annotations

import itertools
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from ..._durable import atomic_savez
from ...loop.steps_rule import StepRule
from .runner import quadratic_cost

__all__ = [
    "ADAPTIVE",
    "PAPER",
    "OgdRule",
    "OgdSetup",
    "heads_unavailable",
    "make_head",
    "ogd_regret",
    "regret_grid",
    "run_ogd",
]

_BASIS_STREAM = 300_000  # episode seeds of the historical episodes (eval: 0.., warm-up: 100_000..)


@dataclass(frozen=True)
class OgdRule:
    """One head row: its method name, the head's step rule and the experiment-state key."""

    method: str
    step: StepRule
    state_key: str


#: ``instructmpc_ogd``: Theorem 1's step ``η_τ = D/(G√(2(2k−1)(τ+1)))``.
PAPER = OgdRule("instructmpc_ogd", "paper", "ogd")
#: ``instructmpc_ogd_adaptive``: AdaGrad-norm on the applied gradients with ``g0 = G`` (the
#: gradient bound measured on the historical episodes), so its first step is the paper's first
#: step times √2 and it shrinks only as the observed gradients add up.
ADAPTIVE = OgdRule("instructmpc_ogd_adaptive", "adaptive", "ogd_adaptive")
METHOD = PAPER.method


@dataclass
class OgdSetup:
    """The head and what its step size and bound are built from."""

    head: Any  # AffineHead
    system: Any  # TheorySystem (same plant and horizon)
    ball: Any  # ParameterBall
    grad_bound_history: float  # G used in η (historical episodes)
    basis_contexts: int  # distinct contexts the principal components were fitted on
    seconds: float


def make_head(exp: Any, rule: OgdRule = PAPER) -> OgdSetup:
    """Features, Θ_0, ball and G from historical episodes (module docstring); the head's step rule
    is ``rule.step``."""
    from ...l2d.features import LanguageFeatures
    from ...loop import AffineHead, OgdSettings
    from ...theory import ParameterBall, TheorySystem

    cfg = exp.config
    t0 = time.perf_counter()
    l2d = exp.l2d("calibrated" if cfg.calibration else "raw")
    basis = [exp.episode(_BASIS_STREAM + e) for e in range(cfg.ogd_basis_episodes)]
    contexts = [c for _, ctx in basis for c in ctx]
    # saved once: a resumed run uses the very same basis and G (recomputing them could differ in
    # the last bits and the head's fingerprint would refuse the saved state)
    saved = exp.run_dir / "ogd_basis.npz"
    if saved.exists():
        with np.load(saved, allow_pickle=False) as z:
            feats = LanguageFeatures.from_basis(l2d, z["mean"], z["basis"], float(z["scale"]))
            G = float(z["grad_bound"])
    else:
        feats = LanguageFeatures(l2d, contexts, components=cfg.ogd_components)
    system = TheorySystem(exp.env.A, exp.env.B, exp.env.Q, exp.env.R, cfg.horizon, feats.dim)
    theta0_norm = float(np.linalg.norm(np.asarray(feats.trajectories)[:, : cfg.horizon]))
    ball = ParameterBall(cfg.ogd_radius_scale * theta0_norm)
    if not saved.exists():
        G = max(float(system.gradient_bounds("tailored", ep.w, feats.features(ctx), ball).max()) for ep, ctx in basis)
        atomic_savez(saved, mean=feats.mean, basis=feats.basis, scale=np.array(feats.scale), grad_bound=np.array(G))
    head = AffineHead(feats, exp.mpc, OgdSettings(radius=float(ball.radius), grad_bound=G, step=rule.step))
    return OgdSetup(head, system, ball, G, len(set(contexts)), time.perf_counter() - t0)


def heads_unavailable(exp: Any) -> str | None:
    """Why the heads cannot run on ``exp``'s model (``None``: they can): their features are the
    model's last hidden states, which a served model does not give."""
    from ...l2d.backend import HiddenStateBackend

    backend = exp.l2d("raw").backend
    if isinstance(backend, HiddenStateBackend):
        return None
    return f"the backend {type(backend).__name__} gives no hidden states (the heads' features need a local model)"


def chain(exp: Any) -> list[tuple[str, int]]:
    """The head's episodes in order: warm-up 0..W-1, then evaluation 0..E-1."""
    cfg = exp.config
    return [("warmup", i) for i in range(cfg.max_warmup_episodes)] + [("eval", e) for e in range(cfg.episodes)]


def _path(exp: Any, kind: str, e: int, method: str = METHOD) -> Path:
    return exp.episode_path(method, e) if kind == "eval" else exp.episode_path(f"{method}-warmup", e)


def run_ogd(exp: Any, bar: Any, rule: OgdRule = PAPER) -> OgdSetup:
    """Runs (or resumes) the head's chain of episodes (the head of ``rule``); each finished
    episode's file holds the head's state after it, so a killed run continues from the last
    finished episode."""
    from ...loop import InstructMPC

    cfg = exp.config
    setup = make_head(exp, rule)
    head = setup.head
    st = exp.state.setdefault(rule.state_key, {"chain_done": 0, "warmup_costs": []})
    items = chain(exp)
    done = int(st["chain_done"])
    if done:
        with np.load(_path(exp, *items[done - 1], rule.method), allow_pickle=False) as z:
            head.restore(z)
        bar.update(done)
    loop = InstructMPC(exp.mpc, head, None, episode_length=cfg.T)
    t0 = time.perf_counter()
    for i in range(done, len(items)):
        kind, e = items[i]
        ep, ctx = exp.episode(e, warmup=kind == "warmup")
        res = exp.run_episode(loop, ep, ctx)
        atomic_savez(
            _path(exp, kind, e, rule.method),
            states=res.states,
            inputs=res.inputs,
            probs=res.probs,
            w_hat=res.w_hat,
            **head.state(),
        )
        if kind == "eval":
            exp.state["episodes"].setdefault(rule.method, {})[str(e)] = res.cost
        else:
            st["warmup_costs"].append(res.cost)
        st["chain_done"] = i + 1
        exp._save_state()
        bar.update(1)
    if done < len(items):
        exp.timings[f"{rule.method}_s"] = time.perf_counter() - t0 + setup.seconds
        exp.timings[f"{rule.method}_setup_s"] = setup.seconds
        st["head"] = {
            "features": head.p,
            "components": cfg.ogd_components,
            "basis_contexts": setup.basis_contexts,
            "radius": float(setup.ball.radius),
            "theta0_norm": float(np.linalg.norm(head.theta0)),
            "grad_bound_history": setup.grad_bound_history,
            "updates": int(head.stats["updates"]),
            "projections": int(head.stats["projections"]),
            "update_seconds": float(head.stats["update_seconds"]),
        }
    if "regret" not in st:
        t1 = time.perf_counter()
        st["regret"] = ogd_regret(exp, setup, rule)
        exp.timings["ogd_regret_s" if rule == PAPER else f"{rule.state_key}_regret_s"] = time.perf_counter() - t1
    exp._save_state()
    return setup


def regret_grid(total: int) -> list[int]:
    """The T of ``ogd_regret.csv``: 100, 200, 500, 1000, then every 1000, and the whole chain."""
    grid = [T for T in (100, 200, 500, 1000) if total > T] + list(range(2000, total, 1000))
    return [*grid, total]


def ogd_regret(exp: Any, setup: OgdSetup, rule: OgdRule = PAPER) -> dict[str, Any]:
    """Replays the head's chain through the theory code (module docstring); returns the rows
    of ``ogd_regret.csv`` (column ``step``: the rule) and the checks. The paper rule's bound is
    Theorem 1's with the steps used; the adaptive rule's is
    :func:`~instructmpc.theory.adaptive_regret_bound` on the gradients at the points played."""
    from ...theory import adaptive_regret_bound, hindsight_theta
    from ...theory.bounds import theorem1_bound_with_rates
    from ...theory.chained import (
        gradient_bounds_chained,
        loss_discrepancies_chained,
        regret_quadratic_chained,
        regret_terms_chained,
    )

    cfg = exp.config
    head, system, ball = setup.head, setup.system, setup.ball
    w_list, phi_list, wh_list, costs = [], [], [], []
    for kind, e in chain(exp):
        ep, ctx = exp.episode(e, warmup=kind == "warmup")
        with np.load(_path(exp, kind, e, rule.method), allow_pickle=False) as z:
            wh_list.append(np.array(z["w_hat"]))
            S, U = np.array(z["states"]), np.array(z["inputs"])
        w_list.append(ep.w)
        phi_list.append(head.features.features(ctx))
        costs.append(quadratic_cost(S, U, exp.env.Q, exp.env.R, exp.mpc.P) - exp.mpc.optimal_cost(exp.env.x0(), ep.w))
    W, PHI, WH = np.concatenate(w_list), np.concatenate(phi_list), np.concatenate(wh_list)
    lengths = [len(w) for w in w_list]
    terms = regret_terms_chained(system, W, WH, lengths)
    starts = np.concatenate([[0], np.cumsum(lengths)])
    gap = [float(terms[a:b].sum()) for a, b in itertools.pairwise(starts)]
    identity_err = max(abs(g - c) / max(abs(c), 1e-12) for g, c in zip(gap, costs, strict=True))
    G_t = gradient_bounds_chained(system, "tailored", W, PHI, lengths, ball)
    LD_t = loss_discrepancies_chained(system, "tailored", W, PHI, lengths, ball)
    total = int(starts[-1])
    checks: dict[str, Any] = {}
    if rule == PAPER:
        # the loop's predictions are the Rust chained online loop's on the same data
        replay = system.online(
            "tailored", W, PHI, ball, setup.grad_bound_history, theta0=head.theta0, episode_lengths=lengths
        )
        h_left = np.concatenate([np.minimum(cfg.horizon, n - np.arange(n)) for n in lengths])
        mask = np.arange(cfg.horizon)[None, :] < h_left[:, None]
        rw = np.asarray(replay.w_hat).reshape(WH.shape)
        checks["replay_max_abs_err"] = float(np.abs((rw - WH) * mask[:, :, None]).max())
        checks["mean_norm_grad_over_G"] = float(np.nanmean(np.asarray(replay.grad_norms)) / setup.grad_bound_history)
        eta = np.array([head.learning_rate(t) for t in range(total)])
    else:
        played = played_gradient_norms(head, W, PHI, WH, lengths)
        g0 = float(head.settings.g0 if head.settings.g0 is not None else setup.grad_bound_history)
        # the gradients the head applied (all but the chain's last k − 1) against its accumulator
        acc = float(np.sum(played[: total - (cfg.horizon - 1)] ** 2))
        checks["adaptive_accumulator_rel_err"] = abs(acc - head._step.acc) / max(head._step.acc, 1e-300)
        checks["mean_norm_grad_over_G"] = float(played.mean() / setup.grad_bound_history)
        checks["g0"] = g0
    rows = []
    for T in regret_grid(total):
        quad = regret_quadratic_chained(system, W, PHI, lengths, upto=T)
        best = hindsight_theta(quad, ball)
        realised = float(terms[:T].sum())
        G = float(G_t[:T].max())
        if rule == PAPER:
            b = theorem1_bound_with_rates(eta[:T], cfg.horizon, ball.diameter, G, LD_t[:T])
            parts = (b.distance_term, b.step_term, b.discrepancy_term, b.delay_term, b.total)
        else:
            a = adaptive_regret_bound(ball.diameter, played[:T], cfg.horizon, g0, LD_t[:T])
            parts = (a.distance_term, a.step_term, a.discrepancy_term, a.drift_term + a.pending_term, a.total)
        episode = int(np.searchsorted(starts, T - 1, side="right") - 1)
        rows.append(
            {
                "step": rule.step,
                "episode": episode,
                "T": T,
                "regret": realised - best.value,
                "bound": parts[4],
                "realised_gap": realised,
                "hindsight_gap": best.value,
                "G": G,
                "D": ball.diameter,
                "ld_sum": float(LD_t[:T].sum()),
                "distance_term": parts[0],
                "step_term": parts[1],
                "discrepancy_term": parts[2],
                "delay_term": parts[3],
                "hindsight_active": bool(best.active),
                "hindsight_kkt_residual": best.kkt_residual,
            }
        )
    out: dict[str, Any] = {
        "rows": rows,
        "identity_max_rel_err": identity_err,
        **checks,
        "grad_bound_history": setup.grad_bound_history,
        "grad_bound_run": float(G_t.max()),
        "theta_final_distance_from_theta0": float(np.linalg.norm(head.theta - head.theta0)),
    }
    if rule != PAPER:
        return out
    # references on the evaluation episodes: the fixed heads Θ_0 (the paper's L2D: must equal
    # zero_shot_calibrated) and Θ* (best fixed head in hindsight over the whole chain)
    theta_star = np.asarray(best.theta).reshape(head.shape)
    ref: dict[str, list[float]] = {"theta0": [], "best_fixed_in_hindsight": []}
    for i, (kind, _) in enumerate(chain(exp)):
        if kind != "eval":
            continue
        lo, hi = int(starts[i]), int(starts[i + 1])
        for name, th in (("theta0", head.theta0), ("best_fixed_in_hindsight", theta_star)):
            w_hat = system.model.predict(PHI[lo:hi], th)
            ref[name].append(float(exp.mpc.rollout(exp.env.x0(), W[lo:hi], w_hat).total_cost))
    ref.update(_perfect_features_reference(exp, setup, W, PHI, lengths))
    return {**out, "fixed_head_eval_costs": ref}


def played_gradient_norms(
    head: Any, W: NDArray[np.float64], PHI: NDArray[np.float64], WH: NDArray[np.float64], lengths: list[int]
) -> NDArray[np.float64]:
    """``‖∇_Θ L_t(Θ_t)‖ = ‖φ_t‖ ‖∇_ŵ L_t(ŵ_t)‖`` (S,) at the predictions the head played
    (``WH`` (S, k, n)), each window cut at its episode's end as the head cuts it: the gradients
    the adaptive bound is stated in."""
    out = np.zeros(len(W))
    start = 0
    for n in lengths:
        for t in range(start, start + n):
            h = min(head.k, start + n - t)
            _, g_w = head.core.loss_grad_prediction(head.settings.loss, W[t : t + h], WH[t, :h])
            out[t] = float(np.linalg.norm(PHI[t]) * np.linalg.norm(g_w))
        start += n
    return out


#: step-size multiples of the paper's η measured beside it (outside the paper's choice; Theorem 1's
#: first statement still bounds them)
STEP_SCALES: tuple[float, ...] = (10.0, 100.0)


def _eval_costs(
    exp: Any, system: Any, W: Any, PHI: Any, lengths: list[int], ball: Any, G: float, theta0: Any
) -> list[float]:
    """Evaluation-episode costs of the chained online learner replayed in Rust (step ``D/(G…)``)."""
    run = system.online("tailored", W, PHI, ball, G, theta0=theta0, episode_lengths=lengths)
    w_hat = np.asarray(run.w_hat).reshape(len(W), exp.config.horizon, -1)
    out, start = [], 0
    for (kind, _), n in zip(chain(exp), lengths, strict=True):
        if kind == "eval":
            out.append(float(exp.mpc.rollout(exp.env.x0(), W[start : start + n], w_hat[start : start + n]).total_cost))
        start += n
    return out


def _perfect_features_reference(
    exp: Any, setup: OgdSetup, W: Any, PHI_lm: Any, lengths: list[int]
) -> dict[str, list[float]]:
    """The same learner on perfect features (a one-hot of the scenario each context states, the
    perfect reader's): how far the paper's step moves a head whose features hold everything the
    text says; and both heads with the step multiplied by :data:`STEP_SCALES`.
    ``perfect_reader_theta0`` must equal ``perfect_reader_factored``."""
    from ...theory import ParameterBall, TheorySystem

    cfg = exp.config
    W0 = np.asarray(setup.head.trajectories)  # (S, k, n): Θ_0 of the one-hot head
    S = W0.shape[0]
    system = TheorySystem(exp.env.A, exp.env.B, exp.env.Q, exp.env.R, cfg.horizon, S)
    ball = ParameterBall(cfg.ogd_radius_scale * float(np.linalg.norm(W0)))

    def onehot(ep: Any) -> NDArray[np.float64]:
        idx = [exp.joint_index(lab) for lab in exp.truth(ep)]
        return np.eye(S)[idx]

    basis = [exp.episode(_BASIS_STREAM + e)[0] for e in range(cfg.ogd_basis_episodes)]
    G = max(float(system.gradient_bounds("tailored", ep.w, onehot(ep), ball).max()) for ep in basis)
    PHI = np.concatenate([onehot(exp.episode(e, warmup=kind == "warmup")[0]) for kind, e in chain(exp)])
    out = {"online_head_perfect_features": _eval_costs(exp, system, W, PHI, lengths, ball, G, W0)}
    starts = np.concatenate([[0], np.cumsum(lengths)])
    out["perfect_reader_theta0"] = [
        float(exp.mpc.rollout(exp.env.x0(), W[a:b], system.model.predict(PHI[a:b], W0)).total_cost)
        for (kind, _), a, b in zip(chain(exp), starts[:-1], starts[1:], strict=True)
        if kind == "eval"
    ]
    for c in STEP_SCALES:
        out[f"online_head_step_x{c:g}"] = _eval_costs(
            exp, setup.system, W, PHI_lm, lengths, setup.ball, setup.grad_bound_history / c, setup.head.theta0
        )
        out[f"online_head_perfect_features_step_x{c:g}"] = _eval_costs(exp, system, W, PHI, lengths, ball, G / c, W0)
    return out
