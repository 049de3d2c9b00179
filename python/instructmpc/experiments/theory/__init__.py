"""``instructmpc regret``: Theorem 1 and Corollary 1 measured (theory mode, ``docs/results-theory.md``).

For each plant (the paper's robot plant and a random open-loop-stable system), each loss
(tailored, MSE, MAE), each horizon rule (``k = ⌈log_{1/ρ} T⌉`` with ρ the spectral radius of
F, or a fixed k) and each T in a log grid from 10² to 10⁴ (or more):

1. sample E episodes of a sticky scenario process with bounded disturbances
   (:mod:`instructmpc.theory.scenarios`), the same episodes for every loss and k;
2. run the affine L2D ``g_θ(c) = Φ(c)θ`` online with the delayed projected update
   ``θ_{t+1} = Π(θ_t − η_t ∇L_{t−k+1}(θ_{t−k+1}))``, ``η_t = D/(G√(2(2k−1)(t+1)))`` (Rust);
3. solve ``θ* = argmin_{θ∈Θ} J(θ)`` in hindsight exactly (a trust-region QP in closed form,
   :func:`instructmpc.theory.hindsight_theta`);
4. measure the regret ``J(θ_{1:T}) − J(θ*)`` as a direct closed-loop cost difference
   (``rollout_batch``) and by the cost-gap identity, and evaluate Theorem 1's bound from its
   formula with G (the sup of the loss gradients over Θ) and LD_t from the same data.

Separately, LD(L_t, ψ_t'Hψ_t) of the tailored loss vs k against Corollary 1's ``C ρ^k``.

Outputs (``--out``, default ``results/theory``): ``regret.csv`` (first columns
``loss,T,k,regret,bound``, one row per plant × rule × loss × T, means over episodes),
``regret_episodes.csv``, ``loss_discrepancy.csv``, ``summary.json`` (log-log slopes) and PNG
plots.
"""

from __future__ import annotations

import argparse
import csv
import json
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from ...errors import InvalidParameterError
from ...theory import (
    LOSSES,
    ParameterBall,
    TheorySystem,
    corollary1_constant,
    hindsight_theta,
    horizon_rule,
    theorem1_bound,
)
from ...theory.blas import blas_threads
from ...theory.scenarios import ScenarioProcess

__all__ = [
    "LdRow",
    "Plant",
    "RegretConfig",
    "RegretRow",
    "loglog_slope",
    "loss_discrepancy_experiment",
    "random_stable_plant",
    "register",
    "regret_experiment",
    "robot_plant",
    "run",
]


@dataclass(frozen=True)
class Plant:
    """An LQ plant (A, B, Q, R) with its scenario process."""

    name: str
    A: NDArray[np.float64]
    B: NDArray[np.float64]
    Q: NDArray[np.float64]
    R: NDArray[np.float64]
    process: ScenarioProcess

    def rho(self) -> float:
        """Spectral radius of the closed loop F = A − BK."""
        sys = TheorySystem(self.A, self.B, self.Q, self.R, 1, self.process.p)
        return float(np.abs(np.linalg.eigvals(sys.F)).max())


def robot_plant() -> Plant:
    """The paper's robot plant (``envs.robot``) with wind scenarios: calm, and a steady wind
    of strength 10 from N, E, S or W (force ``−0.2 Z`` on the velocity), plus ``U(−2, 2)²``
    wind noise — so ``w_t`` acts on the velocity coordinates only and ``‖w_t‖ ≤ 2 + 0.4√2``."""
    from ...envs.robot import RobotTracking

    env = RobotTracking()
    dirs = np.array([[0.0, 0.0], [0.0, 1.0], [1.0, 0.0], [0.0, -1.0], [-1.0, 0.0]])
    means = np.zeros((5, 4))
    means[:, 2:] = -env.dt * 10.0 * dirs
    proc = ScenarioProcess(means=means, noise=env.dt * 2.0, support=(2, 3))
    return Plant("robot", env.A, env.B, env.Q, env.R, proc)


def random_stable_plant(seed: int = 0, n: int = 4, m: int = 2, p: int = 4, spectral_radius: float = 0.95) -> Plant:
    """A random open-loop-stable system: ``A = ρ_A A₀/ρ(A₀)`` with A₀, B Gaussian, Q = I,
    R = I; p scenario means of unit norm in random directions, noise U(−0.3, 0.3)ⁿ."""
    rng = np.random.default_rng(seed)
    A0 = rng.standard_normal((n, n))
    A = spectral_radius * A0 / float(np.abs(np.linalg.eigvals(A0)).max())
    B = rng.standard_normal((n, m))
    mu = rng.standard_normal((p, n))
    mu /= np.linalg.norm(mu, axis=1, keepdims=True)
    proc = ScenarioProcess(means=mu, noise=0.3)
    return Plant(f"random(n={n},m={m},seed={seed})", A, B, np.eye(n), np.eye(m), proc)


@dataclass(frozen=True)
class RegretConfig:
    """The experiment grid. ``radius_scale``: Θ is the ball of radius
    ``radius_scale · W √(p k)`` (it holds every library with ‖θ_{s,j}‖ ≤ W)."""

    T_values: tuple[int, ...] = (100, 316, 1000, 3162, 10000)
    episodes: int = 4
    seed: int = 0
    losses: tuple[str, ...] = LOSSES
    fixed_k: tuple[int, ...] = (1, 4)
    radius_scale: float = 1.0
    ld_k_max: int = 30
    ld_T: int = 2000
    threads: int | None = None

    def __post_init__(self) -> None:
        if not self.T_values or min(self.T_values) < 2:
            raise InvalidParameterError("T_values", f"need T >= 2, got {self.T_values}")
        if self.episodes < 1:
            raise InvalidParameterError("episodes", f"must be >= 1, got {self.episodes}")
        for loss in self.losses:
            if loss not in LOSSES:
                raise InvalidParameterError("losses", f"unknown loss {loss!r}; choose from {LOSSES}")
        if any(k < 1 for k in self.fixed_k):
            raise InvalidParameterError("fixed_k", f"horizons must be >= 1, got {self.fixed_k}")
        if not (np.isfinite(self.radius_scale) and self.radius_scale > 0):
            raise InvalidParameterError("radius_scale", f"must be finite and > 0, got {self.radius_scale}")


@dataclass(frozen=True)
class RegretRow:
    """One (plant, k rule, loss, T) cell, averaged over episodes (``*_max``: worst episode).

    ``regret``/``bound``: means of ``J(θ_{1:T}) − J(θ*)`` and of Theorem 1's bound (first
    statement, the paper's η_t); ``holds``: regret ≤ bound in every episode;
    ``identity_gap``: max |direct cost difference − cost-gap identity| over episodes;
    ``cost_gap``: mean ``J(θ_{1:T}) − J*`` (vs the offline optimum); ``hindsight_gap``: mean
    ``J(θ*) − J*``."""

    loss: str
    T: int
    k: int
    regret: float
    bound: float
    plant: str
    k_rule: str
    episodes: int
    regret_std: float
    regret_max: float
    bound_simplified: float
    max_regret_over_bound: float
    holds: bool
    identity_gap: float
    cost_gap: float
    hindsight_gap: float
    G: float
    D: float
    ld_sum: float
    bound_distance: float
    bound_step: float
    bound_discrepancy: float
    bound_delay: float
    max_grad_norm: float
    seconds: float


@dataclass(frozen=True)
class LdRow:
    """Tailored-loss discrepancy at horizon k: max and mean over t (and episodes) of the exact
    LD_t, Corollary 1's ``C ρ^k`` (Gelfand form) and the paper's literal formula (NaN when
    ‖F‖₂ ≥ 1, where it does not apply)."""

    plant: str
    k: int
    ld_max: float
    ld_mean: float
    c_rho_k: float
    paper_formula: float
    C: float
    rho: float
    C_F: float
    norm_F: float


def _ball(plant: Plant, k: int, scale: float) -> ParameterBall:
    return ParameterBall(scale * plant.process.W * float(np.sqrt(plant.process.p * k)))


def regret_cell(
    plant: Plant, loss: str, k: int, k_rule: str, w: NDArray[np.float64], phi: NDArray[np.float64], config: RegretConfig
) -> tuple[RegretRow, list[dict[str, Any]]]:
    """One cell of the grid on episodes w (E, T, n), phi (E, T, p)."""
    t0 = time.perf_counter()
    E, T, n = w.shape
    sys = TheorySystem(plant.A, plant.B, plant.Q, plant.R, k, plant.process.p)
    ball = _ball(plant, k, config.radius_scale)
    G = max(float(sys.gradient_bounds(loss, w[e], phi[e], ball).max()) for e in range(E))
    res = sys.online(loss, w, phi, ball, G, threads=config.threads)
    max_gn = float(np.nanmax(res.grad_norms))
    if max_gn > G * (1 + 1e-9):
        raise AssertionError(f"gradient norm {max_gn} above the bound G = {G} ({plant.name}, {loss}, k={k})")
    x0 = np.zeros((2, n))
    per: list[dict[str, Any]] = []
    for e in range(E):
        quad = sys.regret_quadratic(w[e], phi[e])
        hs = hindsight_theta(quad, ball)
        wh_star = sys.model.predict(phi[e], hs.theta.reshape(sys.model.shape))
        costs = sys.mpc.rollout_batch(
            x0, np.stack([w[e], w[e]]), np.stack([res.w_hat[e], wh_star]), threads=config.threads
        )
        direct = float(costs[0] - costs[1])
        gap_online = float(sys.mpc.regret_terms(w[e], res.w_hat[e]).sum())
        identity = gap_online - hs.value
        ld = sys.loss_discrepancies(loss, w[e], phi[e], ball)
        b = theorem1_bound(T, k, ball.diameter, G, ld)
        per.append(
            {
                "plant": plant.name,
                "k_rule": k_rule,
                "loss": loss,
                "T": T,
                "k": k,
                "episode": e,
                "regret": direct,
                "regret_identity": identity,
                "bound": b.total,
                "bound_simplified": b.simplified,
                "cost_gap": gap_online,
                "hindsight_gap": hs.value,
                "hindsight_active": hs.active,
                "kkt_residual": hs.kkt_residual,
                "ld_sum": float(ld.sum()),
                "distance": b.distance_term,
                "step": b.step_term,
                "discrepancy": b.discrepancy_term,
                "delay": b.delay_term,
            }
        )
    reg = np.array([r["regret"] for r in per])
    bnd = np.array([r["bound"] for r in per])
    row = RegretRow(
        loss=loss,
        T=T,
        k=k,
        regret=float(reg.mean()),
        bound=float(bnd.mean()),
        plant=plant.name,
        k_rule=k_rule,
        episodes=E,
        regret_std=float(reg.std(ddof=1)) if E > 1 else 0.0,
        regret_max=float(reg.max()),
        bound_simplified=float(np.mean([r["bound_simplified"] for r in per])),
        max_regret_over_bound=float(np.max(reg / bnd)),
        holds=bool(np.all(reg <= bnd)),
        identity_gap=float(max(abs(r["regret"] - r["regret_identity"]) for r in per)),
        cost_gap=float(np.mean([r["cost_gap"] for r in per])),
        hindsight_gap=float(np.mean([r["hindsight_gap"] for r in per])),
        G=G,
        D=ball.diameter,
        ld_sum=float(np.mean([r["ld_sum"] for r in per])),
        bound_distance=float(np.mean([r["distance"] for r in per])),
        bound_step=float(np.mean([r["step"] for r in per])),
        bound_discrepancy=float(np.mean([r["discrepancy"] for r in per])),
        bound_delay=float(np.mean([r["delay"] for r in per])),
        max_grad_norm=max_gn,
        seconds=time.perf_counter() - t0,
    )
    return row, per


def regret_experiment(
    plants: Sequence[Plant], config: RegretConfig, log: bool = True
) -> tuple[list[RegretRow], list[dict[str, Any]]]:
    """The full grid: plants × (rule, fixed k) × losses × T."""
    rows: list[RegretRow] = []
    episodes: list[dict[str, Any]] = []
    for pi, plant in enumerate(plants):
        rho = plant.rho()
        for ti, T in enumerate(config.T_values):
            rng = np.random.default_rng([config.seed, pi, ti])
            sample = plant.process.sample(config.episodes, T, rng)
            ks = [("rule", horizon_rule(T, rho))] + [("fixed", k) for k in config.fixed_k]
            for rule, k in ks:
                for loss in config.losses:
                    row, per = regret_cell(plant, loss, k, rule, sample.w, sample.phi, config)
                    rows.append(row)
                    episodes.extend(per)
                    if log:
                        print(
                            f"{plant.name:24s} {rule:5s} k={k:3d} {loss:8s} T={T:6d} regret={row.regret:11.4g} "
                            f"bound={row.bound:11.4g} holds={row.holds} ({row.seconds:.1f}s)",
                            flush=True,
                        )
    return rows, episodes


def loss_discrepancy_experiment(plant: Plant, config: RegretConfig) -> list[LdRow]:
    """Exact LD_t of the tailored loss for k = 1..ld_k_max on the same episodes, vs Cρ^k."""
    rng = np.random.default_rng([config.seed, 99])
    sample = plant.process.sample(config.episodes, config.ld_T, rng)
    base = TheorySystem(plant.A, plant.B, plant.Q, plant.R, 1, plant.process.p)
    L = float(np.linalg.norm(sample.phi, axis=2).max())
    cst = corollary1_constant(base.P, base.H, base.F, L=L, W=plant.process.W)
    nP = float(np.linalg.norm(base.P, 2))
    nH = float(np.linalg.norm(base.H, 2))
    rows = []
    for k in range(1, config.ld_k_max + 1):
        sys = TheorySystem(plant.A, plant.B, plant.Q, plant.R, k, plant.process.p)
        ball = _ball(plant, k, config.radius_scale)
        lds = np.concatenate(
            [
                sys.loss_discrepancies("tailored", sample.w[e], sample.phi[e], ball)[: config.ld_T - k]
                for e in range(config.episodes)
            ]
        )
        nF = cst.paper_norm_F
        paper = 2 * L * plant.process.W * nP**2 * nH * nF**k / (1 - nF) ** 2 if nF < 1 else float("nan")
        rows.append(
            LdRow(
                plant.name, k, float(lds.max()), float(lds.mean()), float(cst.at(k)), paper, cst.C, cst.rho, cst.C_F, nF
            )
        )
    return rows


def loglog_slope(T: ArrayLike, y: ArrayLike) -> float:
    """Least-squares slope of log y vs log T over the points with y > 0 (NaN if < 2)."""
    t = np.asarray(T, dtype=np.float64)
    v = np.asarray(y, dtype=np.float64)
    ok = v > 0
    if ok.sum() < 2:
        return float("nan")
    return float(np.polyfit(np.log(t[ok]), np.log(v[ok]), 1)[0])


def _write_csv(path: Path, rows: Sequence[Any]) -> None:
    dicts = [asdict(r) if not isinstance(r, dict) else r for r in rows]
    with path.open("w", newline="") as fh:
        wr = csv.DictWriter(fh, fieldnames=list(dicts[0].keys()))
        wr.writeheader()
        wr.writerows(dicts)


def summarize(rows: Sequence[RegretRow], ld_rows: Sequence[LdRow]) -> dict[str, Any]:
    """Log-log slopes of regret (and bound) vs T per plant × rule × loss, and the LD decay."""
    out: dict[str, Any] = {"regret": [], "loss_discrepancy": []}
    keys = sorted({(r.plant, r.k_rule, r.k if r.k_rule == "fixed" else -1, r.loss) for r in rows})
    for plant, rule, kk, loss in keys:
        sel = sorted(
            (
                r
                for r in rows
                if r.plant == plant and r.k_rule == rule and r.loss == loss and (rule == "rule" or r.k == kk)
            ),
            key=lambda r: r.T,
        )
        out["regret"].append(
            {
                "plant": plant,
                "k_rule": rule if rule == "rule" else f"fixed k={kk}",
                "loss": loss,
                "T": [r.T for r in sel],
                "k": [r.k for r in sel],
                "regret": [r.regret for r in sel],
                "bound": [r.bound for r in sel],
                "cost_gap": [r.cost_gap for r in sel],
                "slope_regret": loglog_slope([r.T for r in sel], [r.regret for r in sel]),
                "slope_bound": loglog_slope([r.T for r in sel], [r.bound for r in sel]),
                "slope_cost_gap": loglog_slope([r.T for r in sel], [r.cost_gap for r in sel]),
                "all_hold": all(r.holds for r in sel),
                "max_regret_over_bound": max(r.max_regret_over_bound for r in sel),
                "max_identity_gap": max(r.identity_gap for r in sel),
            }
        )
    for plant in sorted({r.plant for r in ld_rows}):
        lsel = [r for r in ld_rows if r.plant == plant]
        ks = np.array([r.k for r in lsel], dtype=np.float64)
        ld = np.array([r.ld_max for r in lsel])
        ok = ld > 1e-13 * ld.max()
        rate = float(np.exp(np.polyfit(ks[ok], np.log(ld[ok]), 1)[0])) if ok.sum() >= 2 else float("nan")
        out["loss_discrepancy"].append(
            {
                "plant": plant,
                "rho": lsel[0].rho,
                "fitted_rate": rate,
                "C": lsel[0].C,
                "C_F": lsel[0].C_F,
                "norm_F": lsel[0].norm_F,
                "bound_holds": bool(all(r.ld_max <= r.c_rho_k * (1 + 1e-9) for r in lsel)),
            }
        )
    return out


def plot(rows: Sequence[RegretRow], ld_rows: Sequence[LdRow], out: Path) -> list[Path]:
    """regret_vs_T.png, k_rule_vs_fixed.png, loss_discrepancy_vs_k.png."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    plants = list(dict.fromkeys(r.plant for r in rows))
    paths = []
    colors = {"tailored": "C0", "mse": "C1", "mae": "C2"}
    fig, axes = plt.subplots(1, len(plants), figsize=(6 * len(plants), 4.5), squeeze=False)
    for ax, plant in zip(axes[0], plants, strict=True):
        for loss in LOSSES:
            sel = sorted(
                (r for r in rows if r.plant == plant and r.k_rule == "rule" and r.loss == loss), key=lambda r: r.T
            )
            if not sel:
                continue
            T = [r.T for r in sel]
            reg = np.array([r.regret for r in sel])
            ax.plot(
                T,
                np.where(reg > 0, reg, np.nan),
                "o-",
                color=colors[loss],
                label=f"{loss}: regret (slope {loglog_slope(T, reg):.2f})",
            )
            ax.plot(T, [r.bound for r in sel], "--", color=colors[loss], alpha=0.7, label=f"{loss}: Theorem 1 bound")
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel("T")
        ax.set_ylabel("J(θ_1:T) − J(θ*)")
        ax.set_title(f"{plant}, k = ⌈log_(1/ρ) T⌉")
        ax.legend(fontsize=7)
        ax.grid(True, which="both", alpha=0.3)
    fig.tight_layout()
    paths.append(out / "regret_vs_T.png")
    fig.savefig(paths[-1], dpi=120)
    plt.close(fig)

    fig, axes = plt.subplots(2, len(plants), figsize=(6 * len(plants), 8), squeeze=False)
    for col, plant in enumerate(plants):
        rules = sorted({(r.k_rule, r.k if r.k_rule == "fixed" else -1) for r in rows if r.plant == plant})
        for ri, (rule, kk) in enumerate(rules):
            sel = sorted(
                (
                    r
                    for r in rows
                    if r.plant == plant and r.loss == "tailored" and r.k_rule == rule and (rule == "rule" or r.k == kk)
                ),
                key=lambda r: r.T,
            )
            if not sel:
                continue
            T = [r.T for r in sel]
            lab = "k = ⌈log_(1/ρ) T⌉" if rule == "rule" else f"k = {kk}"
            reg = np.array([r.regret for r in sel])
            axes[0, col].plot(
                T,
                np.where(reg > 0, reg, np.nan),
                "o-",
                color=f"C{ri}",
                label=f"{lab}: regret (slope {loglog_slope(T, reg):.2f})",
            )
            axes[0, col].plot(T, [r.bound for r in sel], "--", color=f"C{ri}", alpha=0.7, label=f"{lab}: bound")
            axes[1, col].plot(
                T, [r.cost_gap / r.T for r in sel], "o-", color=f"C{ri}", label=f"{lab}: (J(θ_1:T) − J*)/T"
            )
            axes[1, col].plot(
                T, [r.hindsight_gap / r.T for r in sel], ":", color=f"C{ri}", label=f"{lab}: (J(θ*) − J*)/T"
            )
        for ax in axes[:, col]:
            ax.set_xscale("log")
            ax.grid(True, which="both", alpha=0.3)
            ax.legend(fontsize=7)
            ax.set_xlabel("T")
        axes[0, col].set_yscale("log")
        axes[0, col].set_ylabel("regret (tailored loss)")
        axes[1, col].set_ylabel("cost gap to the offline optimum per step")
        axes[0, col].set_title(f"{plant}: k rule vs fixed k")
    fig.tight_layout()
    paths.append(out / "k_rule_vs_fixed.png")
    fig.savefig(paths[-1], dpi=120)
    plt.close(fig)

    lplants = list(dict.fromkeys(r.plant for r in ld_rows))
    fig, axes = plt.subplots(1, len(lplants), figsize=(6 * len(lplants), 4.5), squeeze=False)
    for ax, plant in zip(axes[0], lplants, strict=True):
        lsel = [r for r in ld_rows if r.plant == plant]
        ks = [r.k for r in lsel]
        ax.semilogy(ks, [r.ld_max for r in lsel], "o-", label="max_t LD_t (exact)")
        ax.semilogy(ks, [r.ld_mean for r in lsel], "s-", ms=3, label="mean_t LD_t")
        ax.semilogy(
            ks, [r.c_rho_k for r in lsel], "k--", label=f"C ρ^k, ρ = ρ(F) = {lsel[0].rho:.3f}, C = {lsel[0].C:.3g}"
        )
        if np.isfinite(lsel[0].paper_formula):
            ax.semilogy(
                ks, [r.paper_formula for r in lsel], "k:", label=f"paper's formula with ‖F‖ = {lsel[0].norm_F:.3f}"
            )
        ax.set_xlabel("horizon k")
        ax.set_ylabel("LD(L_t, ψ_t'Hψ_t)")
        ax.set_title(f"{plant}\ntailored-loss discrepancy (‖F‖₂ = {lsel[0].norm_F:.2f})", fontsize=10)
        ax.legend(fontsize=7)
        ax.grid(True, which="both", alpha=0.3)
    fig.tight_layout()
    paths.append(out / "loss_discrepancy_vs_k.png")
    fig.savefig(paths[-1], dpi=120)
    plt.close(fig)
    return paths


def run(config: RegretConfig, out: Path, plants: Sequence[Plant] | None = None, log: bool = True) -> dict[str, Any]:
    """Runs both experiments, writes the CSVs, summary.json and the plots into ``out``
    (dense numpy solves with one BLAS thread; the Rust batches use ``config.threads``)."""
    with blas_threads(1):
        return _run(config, out, plants, log)


def _run(config: RegretConfig, out: Path, plants: Sequence[Plant] | None, log: bool) -> dict[str, Any]:
    out.mkdir(parents=True, exist_ok=True)
    plants = list(plants) if plants is not None else [robot_plant(), random_stable_plant()]
    t0 = time.perf_counter()
    rows, per = regret_experiment(plants, config, log=log)
    t_regret = time.perf_counter() - t0
    t1 = time.perf_counter()
    ld_rows = [r for p in plants for r in loss_discrepancy_experiment(p, config)]
    t_ld = time.perf_counter() - t1
    _write_csv(out / "regret.csv", rows)
    _write_csv(out / "regret_episodes.csv", per)
    _write_csv(out / "loss_discrepancy.csv", ld_rows)
    summary = summarize(rows, ld_rows)
    summary["config"] = asdict(config)
    summary["plants"] = [
        {"name": p.name, "rho": p.rho(), "W": p.process.W, "p": p.process.p, "n": p.process.n} for p in plants
    ]
    summary["seconds"] = {"regret": t_regret, "loss_discrepancy": t_ld}
    plot(rows, ld_rows, out)
    (out / "summary.json").write_text(json.dumps(summary, indent=1, default=float))
    if log:
        for s in summary["regret"]:
            print(
                f"{s['plant']:24s} {s['k_rule']:10s} {s['loss']:8s} slope(regret)={s['slope_regret']:.3f} "
                f"slope(bound)={s['slope_bound']:.3f} all_hold={s['all_hold']} "
                f"max(regret/bound)={s['max_regret_over_bound']:.3g}"
            )
        for s in summary["loss_discrepancy"]:
            print(
                f"{s['plant']:24s} LD decay rate {s['fitted_rate']:.4f} vs rho {s['rho']:.4f}; "
                f"LD <= C rho^k: {s['bound_holds']}"
            )
        print(f"regret grid {t_regret:.1f}s, LD vs k {t_ld:.1f}s")
    return summary


def _cmd(args: argparse.Namespace) -> int:
    T_values = tuple(round(v) for v in np.logspace(2, np.log10(args.T_max), args.T_points))
    config = RegretConfig(
        T_values=T_values, episodes=args.episodes, seed=args.seed, fixed_k=tuple(args.fixed_k), threads=args.threads
    )
    run(config, Path(args.out))
    return 0


def register(subparsers: Any) -> None:
    """Adds ``regret`` to the CLI."""
    p = subparsers.add_parser(
        "regret",
        help="Theorem 1 measured: regret vs T, bound, loss discrepancy vs k (theory mode)",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--out", default="results/theory", help="output directory (default: results/theory)")
    p.add_argument("--T-max", type=float, default=1e4, help="largest T (default 1e4); T grid is log-spaced from 100")
    p.add_argument("--T-points", type=int, default=5, help="number of T values (default 5)")
    p.add_argument("--episodes", type=int, default=4, help="episodes per cell (default 4)")
    p.add_argument(
        "--fixed-k", type=int, nargs="*", default=[1, 4], help="fixed horizons compared with the k rule (default 1 4)"
    )
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int, default=None, help="rayon threads (default: all cores)")
    p.set_defaults(func=_cmd)
