"""Outputs of the robot experiment: the CSV tables, ``run_info.json`` and the trajectory plot."""

from __future__ import annotations

import json
import warnings
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from ..._durable import atomic_write, atomic_write_text

__all__ = ["plot", "write_outputs"]


def _csv(rows: list[list[Any]]) -> str:
    return (
        "\n".join(
            ",".join("" if v is None else (f"{v:.4f}" if isinstance(v, float) else str(v)) for v in r) for r in rows
        )
        + "\n"
    )


def write_outputs(exp: Any) -> dict[str, Any]:
    """``summary.csv``, ``episodes.csv``, ``heldout.csv``, ``perfect_reader.csv``, ``rounds.csv``,
    ``run_info.json`` and ``trajectories.png`` in ``exp.out``; returns the summary."""
    cfg = exp.config
    rows = []
    for m in exp.methods:
        c = exp.costs(m)
        rows.append(
            {
                "method": m,
                "episodes": len(c),
                "mean_cost": float(c.mean()) if len(c) else float("nan"),
                "std_cost": float(c.std(ddof=1)) if len(c) > 1 else 0.0,
            }
        )
    table: list[list[Any]] = [["method", "episodes", "mean_cost", "std_cost"]] + [
        [r["method"], r["episodes"], r["mean_cost"], r["std_cost"]] for r in rows
    ]
    atomic_write_text(exp.out / "summary.csv", _csv(table))
    eps: list[list[Any]] = [["episode", "seed", *exp.methods]]
    for e in range(cfg.episodes):
        eps.append([e, cfg.seed, *[exp.state["episodes"].get(m, {}).get(str(e)) for m in exp.methods]])
    atomic_write_text(exp.out / "episodes.csv", _csv(eps))
    keys = [
        "contexts",
        "p_true",
        "accuracy",
        "p_true_gust_steps",
        "accuracy_gust_steps",
        "direction_accuracy_gust_steps",
    ]
    held: list[list[Any]] = [["stage", "family_set", *keys]]
    for stage, res in exp.state["heldout"].items():
        for fam, r in res.items():
            held.append([stage, fam, *[r.get(k) for k in keys]])
    atomic_write_text(exp.out / "heldout.csv", _csv(held))
    pr: list[list[Any]] = [["scenario_set", "episodes", "mean_cost", "std_cost"]]
    for sset, costs in exp.state.get("perfect_reader", {}).items():
        c = np.array(costs)
        pr.append([f"perfect_reader_{sset}", len(c), float(c.mean()), float(c.std(ddof=1)) if len(c) > 1 else 0.0])
    atomic_write_text(exp.out / "perfect_reader.csv", _csv(pr))
    loop = exp._loop
    rounds = loop.rounds if loop is not None else []
    rr: list[list[Any]] = [
        [
            "round",
            "pairs_in_store",
            "module",
            "pairs_used",
            "steps",
            "seconds",
            "loss_first",
            "loss_last",
            "reward_accuracy_last",
            "validation",
        ]
    ]
    for r in rounds:
        check = r.get("validation")  # the loop's round validation (docs/loop.md); None: not validated
        verdict = "not validated" if not check else ("rejected" if check["rejected"] else "accepted")
        for mod, m in r["metrics"].items():
            rr.append(
                [
                    r["round"],
                    r["pairs_in_store"],
                    mod,
                    m["pairs_used"],
                    m["steps"],
                    float(m["seconds"]),
                    float(m["loss_first"]),
                    float(m["loss_last"]),
                    float(m["reward_accuracy_last"]),
                    verdict,
                ]
            )
    atomic_write_text(exp.out / "rounds.csv", _csv(rr))
    ogd = exp.state.get("ogd", {})
    regret = ogd.get("regret")
    adaptive = exp.state.get("ogd_adaptive", {})
    regret_rows = [r for st in (ogd, adaptive) for r in st.get("regret", {}).get("rows", [])]
    if regret is not None:
        cols = list(regret_rows[0])
        atomic_write_text(exp.out / "ogd_regret.csv", _csv([cols] + [[_num(r[c]) for c in cols] for r in regret_rows]))
        fixed: list[list[Any]] = [["head", "episodes", "mean_cost", "std_cost"]]
        for name, costs in regret["fixed_head_eval_costs"].items():
            c = np.array(costs)
            fixed.append([name, len(c), float(c.mean()), float(c.std(ddof=1)) if len(c) > 1 else 0.0])
        atomic_write_text(exp.out / "ogd_fixed_heads.csv", _csv(fixed))
    extra = {
        "rounds": rounds,
        "warmup_episodes": exp.state.get("warmup_done", 0),
        "warmup_costs": exp.state.get("warmup_costs", []),
        "pairs_in_store": loop.pairs if loop is not None else 0,
        "ogd": _head_info(ogd),
        "ogd_adaptive": _head_info(adaptive),
        "gates": {m: exp.state[m] for m in ("zero_shot_gated", "instructmpc_gated") if m in exp.state},
        "unavailable": exp.state.get("unavailable", {}),
        "timings": exp.timings,
        "l2d_stats": {name: _stats(l2d) for name, l2d in exp._l2d.items()},
        "config": cfg.to_json(),
    }
    atomic_write_text(exp.out / "run_info.json", json.dumps(extra, indent=1, default=float))
    try:
        plot(exp)
        if regret is not None:
            plot_regret(exp, regret_rows)
    except ImportError as exc:  # matplotlib missing: outputs without the figure
        warnings.warn(f"no plot: {exc}", stacklevel=2)
    return {"summary": rows, **extra}


def _head_info(st: dict[str, Any]) -> dict[str, Any]:
    """A head's state for ``run_info.json``: everything but the regret rows, its checks apart."""
    regret = st.get("regret")
    checks = {k: v for k, v in (regret or {}).items() if k not in ("rows", "fixed_head_eval_costs")}
    return {k: v for k, v in st.items() if k != "regret"} | ({"checks": checks} if regret else {})


def _num(v: Any) -> Any:
    """CSV cell: floats in full precision (regret and bound differ by orders of magnitude)."""
    if isinstance(v, bool):
        return str(v).lower()
    return f"{v:.8g}" if isinstance(v, float) else v


def plot_regret(exp: Any, rows: list[dict[str, Any]]) -> Path:
    """``ogd_regret.png``: the head's measured regret and Theorem 1's bound vs T (log-log)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.4, 4.4))
    for step, color in (("paper", "tab:cyan"), ("adaptive", "tab:orange")):
        sel = [r for r in rows if r.get("step", "paper") == step]
        if not sel:
            continue
        T = np.array([r["T"] for r in sel], dtype=float)
        ax.loglog(T, [r["bound"] for r in sel], "-", color=color, lw=0.8, label=f"bound, {step} step")
        reg = np.array([r["regret"] for r in sel])
        ax.loglog(T[reg > 0], reg[reg > 0], "-o", color=color, ms=3, label=f"regret vs best fixed head, {step} step")
        ax.loglog(T, [r["realised_gap"] for r in sel], ":", color=color, label=f"cost gap to J*, {step} step")
    paper = [r for r in rows if r.get("step", "paper") == "paper"]
    best = [r["hindsight_gap"] for r in paper]
    ax.loglog([r["T"] for r in paper], best, ":", color="grey", label="cost gap to J* (best fixed head)")
    ax.set_xlabel("T (steps, episodes chained)")
    ax.set_ylabel("cost")
    ax.set_title("affine heads: regret and its bound (measured D, G, LD)")
    ax.legend(fontsize=8)
    fig.tight_layout()
    path = atomic_write(exp.out / "ogd_regret.png", lambda fh: fig.savefig(fh, format="png", dpi=110))
    plt.close(fig)
    return path


def _stats(l2d: Any) -> dict[str, Any]:
    mods = getattr(l2d, "modules", {"": l2d})
    return {name or "l2d": dict(m.stats) for name, m in mods.items()}


def plot(exp: Any) -> Path:
    """Average trajectory (plane) with a variance band, a zoom on gusts, error vs time."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Polygon

    cfg = exp.config
    y = exp.env.path()
    colors = {
        "classic": "tab:red",
        "zero_shot": "tab:orange",
        "zero_shot_calibrated": "tab:purple",
        "instructmpc": "tab:blue",
        "instructmpc_ogd": "tab:cyan",
        "oracle": "tab:green",
    }
    fig, axes = plt.subplots(1, 3, figsize=(17, 5.6))
    zoom_pts: list[NDArray[np.float64]] = []
    gust0 = [g for g in exp.env.gust_steps if g < cfg.T]
    zoom_lo, zoom_hi = (max(0, gust0[0] - 3), min(cfg.T, gust0[min(4, len(gust0) - 1)] + 8)) if gust0 else (0, cfg.T)
    for m in colors:  # the gated and adaptive rows are in the tables, not in this figure
        eps = [e for e in range(cfg.episodes) if exp.episode_path(m, e).exists()]
        if not eps:
            continue
        S = np.stack([np.load(exp.episode_path(m, e))["states"] for e in eps])  # (E, T+1, 4)
        pos = S[:, :, :2] + y[None]
        mean = pos.mean(0)
        # variance band: ±1 std of the deviation across the target path (its normal)
        tang = np.gradient(y, axis=0)
        normal = np.stack([-tang[:, 1], tang[:, 0]], axis=1)
        normal /= np.maximum(np.linalg.norm(normal, axis=1, keepdims=True), 1e-9)
        dev = np.einsum("etd,td->et", pos - y[None], normal)
        band = dev.std(0)[:, None] * normal
        err = np.linalg.norm(S[:, :, :2], axis=-1)
        for ax, lo, hi in ((axes[0], 0, cfg.T + 1), (axes[1], zoom_lo, zoom_hi + 1)):
            up, dn = (mean + band)[lo:hi], (mean - band)[lo:hi]
            ax.add_patch(Polygon(np.concatenate([up, dn[::-1]]), closed=True, color=colors[m], alpha=0.12, lw=0))
            ax.plot(mean[lo:hi, 0], mean[lo:hi, 1], color=colors[m], lw=1.6, label=f"{m} (mean of {len(eps)})")
        zoom_pts.append(mean[zoom_lo : zoom_hi + 1])
        tt = np.arange(cfg.T + 1)
        axes[2].plot(tt, err.mean(0), color=colors[m], lw=1.3, label=m)
        axes[2].fill_between(tt, err.mean(0) - err.std(0), err.mean(0) + err.std(0), color=colors[m], alpha=0.15)
    for ax, lo, hi, title in (
        (axes[0], 0, cfg.T + 1, "average trajectory (band: ±1 std across the path)"),
        (
            axes[1],
            zoom_lo,
            zoom_hi + 1,
            f"zoom: steps {zoom_lo}-{zoom_hi} (gusts {', '.join(str(g) for g in gust0[:5])})",
        ),
    ):
        ax.plot(y[lo:hi, 0], y[lo:hi, 1], "k--", lw=1, label="target (astroid)")
        ax.set_aspect("equal", adjustable="datalim")
        ax.set_title(title)
        ax.set_xlabel("east")
        ax.set_ylabel("north")
    pts = np.concatenate([*zoom_pts, y[zoom_lo : zoom_hi + 1]]) if zoom_pts else y
    lo_xy, hi_xy = pts.min(0) - 0.25, pts.max(0) + 0.25
    axes[1].set_xlim(lo_xy[0], hi_xy[0])
    axes[1].set_ylim(lo_xy[1], hi_xy[1])
    axes[0].legend(fontsize=8, loc="upper right")
    for g in gust0:
        axes[2].axvline(g, color="grey", lw=0.5, alpha=0.5)
    axes[2].set_title("tracking error ||p_t - y_t|| (mean ± std); grey: gust steps")
    axes[2].set_xlabel("step t")
    axes[2].legend(fontsize=8)
    fig.tight_layout()
    path = atomic_write(exp.out / "trajectories.png", lambda fh: fig.savefig(fh, format="png", dpi=110))
    plt.close(fig)
    return path
