"""The regret grid and the loss-discrepancy sweep, and :func:`run`, which writes their outputs."""

from __future__ import annotations

import json
import time
from collections.abc import Sequence
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from ...theory import (
    ParameterBall,
    TheorySystem,
    corollary1_constant,
    hindsight_theta,
    horizon_rule,
    theorem1_bound,
)
from ...theory.blas import blas_threads
from .config import LdRow, RegretConfig, RegretRow
from .plants import Plant, random_stable_plant, robot_plant
from .report import _write_csv, plot, summarize

__all__ = ["loss_discrepancy_experiment", "regret_cell", "regret_experiment", "run"]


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
