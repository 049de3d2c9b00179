"""Outputs of the regret experiment: CSV rows, log-log slopes (``summary.json``) and plots."""

from __future__ import annotations

import csv
from collections.abc import Sequence
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from ...theory import LOSSES
from .config import LdRow, RegretRow

__all__ = ["loglog_slope", "plot", "summarize"]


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
