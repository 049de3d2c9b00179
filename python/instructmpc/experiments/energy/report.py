"""Outputs of the energy experiment: CSV tables, ``run.json``, probabilities and plots, every file
written atomically (``instructmpc._durable``)."""

from __future__ import annotations

import csv
import io
import itertools
import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from ..._durable import atomic_savez, atomic_write, atomic_write_text
from .config import METHODS
from .contexts import EVENT_NAMES, WEATHER
from .data import EnergyData
from .simulate import DayResult

__all__ = [
    "breakdown_rows",
    "plot_cumulative_savings",
    "plot_daily_costs",
    "summary_rows",
    "write_csv",
    "write_json",
]

COLORS = {
    "classic": "tab:gray",
    "prior": "tab:olive",
    "zero_shot": "tab:cyan",
    "zero_shot_scenario": "tab:blue",
    "instructmpc": "tab:orange",
    "instructmpc_scenario": "tab:red",
    "oracle": "tab:green",
}


def write_csv(path: Path, header: Sequence[str], rows: Sequence[Sequence[Any]]) -> None:
    """Atomically write a CSV file with ``header`` and ``rows``."""
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(list(header))
    w.writerows([list(r) for r in rows])
    atomic_write_text(path, buf.getvalue())


def write_json(path: Path, obj: Any) -> None:
    """Atomically write ``obj`` as indented JSON."""
    atomic_write_text(path, json.dumps(obj, indent=2, default=float) + "\n")


def write_npz(path: Path, **arrays: Any) -> None:
    """Atomically write an ``.npz``."""
    atomic_savez(path, **arrays)


def summary_rows(results: dict[str, list[DayResult]], order: Sequence[str]) -> list[dict[str, Any]]:
    """``method, days, total_cost, reduction_pct`` (vs ``classic``) per method in ``order``."""
    base = sum(r.cost for r in results["classic"])
    rows = []
    for m in order:
        total = sum(r.cost for r in results[m])
        rows.append(
            {
                "method": m,
                "days": len(results[m]),
                "total_cost": round(total, 4),
                "reduction_pct": round(100.0 * (base - total) / base, 3),
            }
        )
    return rows


def breakdown_rows(
    data: EnergyData, days: Sequence[int], results: dict[str, list[DayResult]], order: Sequence[str], n_blocks: int = 4
) -> list[list[Any]]:
    """Total cost per group of days and method: all, per weather class, per event, forecast
    sentence right/wrong, and ``n_blocks`` consecutive blocks of the run (learning over time)."""
    groups: list[tuple[str, list[int]]] = [("all", list(range(len(days))))]
    groups += [(f"weather={w}", [i for i, d in enumerate(days) if data.weather[d] == w]) for w in WEATHER]
    groups += [(f"event={e}", [i for i, d in enumerate(days) if data.events[d] == e]) for e in EVENT_NAMES]
    right = [i for i, d in enumerate(days) if data.contexts[d].forecast_weather == data.weather[d]]
    groups += [("forecast right", right), ("forecast wrong", sorted(set(range(len(days))) - set(right)))]
    edges = np.linspace(0, len(days), n_blocks + 1).astype(int)
    groups += [(f"days {a}-{b - 1}", list(range(a, b))) for a, b in itertools.pairwise(edges) if b > a]
    return [[g, len(idx)] + [round(sum(results[m][i].cost for i in idx), 2) for m in order] for g, idx in groups]


def _pyplot() -> Any:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _style(method: str) -> dict[str, Any]:
    """A gated row is drawn dashed in the colour of the row it gates."""
    gated = method.endswith("_gated")
    return {"color": COLORS.get(method.removesuffix("_gated")), "ls": "--" if gated else "-"}


def _save(fig: Any, path: Path) -> None:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=130)
    atomic_write(path, lambda fh: fh.write(buf.getvalue()))


def plot_daily_costs(path: Path, costs: dict[str, list[float]], rounds_at: Sequence[int] = ()) -> None:
    """Daily cost (CNY) of every method over the run; dashed lines at the days after DPO rounds.
    A 7-day moving average keeps 500 days readable."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(12, 4.2))
    n = len(next(iter(costs.values())))
    k = 7 if n >= 28 else 1
    for m, c in costs.items():
        y = np.convolve(c, np.ones(k) / k, mode="valid")
        ax.plot(np.arange(len(y)) + (k - 1), y, label=f"{m} ({sum(c):.0f} CNY)", lw=1.0, **_style(m))
    for r in rounds_at:
        ax.axvline(r - 0.5, color="k", ls=":", lw=0.5, alpha=0.5)
    ax.set_xlabel("experiment day (calendar order)" + ("; dotted: DPO rounds" if rounds_at else ""))
    ax.set_ylabel(f"cost (CNY/day{', 7-day mean' if k > 1 else ''})")
    ax.set_title(f"Daily electricity cost over {n} days")
    ax.legend(ncol=4, fontsize=8, loc="upper right")
    ax.grid(alpha=0.3)
    fig.tight_layout()
    _save(fig, path)
    plt.close(fig)


def plot_cumulative_savings(path: Path, costs: dict[str, list[float]], rounds_at: Sequence[int] = ()) -> None:
    """CNY saved against ``classic``, accumulated over the days, per method."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(10, 4.8))
    base = np.asarray(costs["classic"])
    for m, c in costs.items():
        if m == "classic":
            continue
        s = np.cumsum(base - np.asarray(c))
        ax.plot(np.arange(1, len(s) + 1), s, label=f"{m}: {s[-1]:+.0f} CNY", lw=1.4, **_style(m))
    ax.axhline(0, color="k", lw=0.6)
    for r in rounds_at:
        ax.axvline(r + 0.5, color="k", ls=":", lw=0.5, alpha=0.5)
    ax.set_xlabel("experiment day (calendar order)" + ("; dotted: DPO rounds" if rounds_at else ""))
    ax.set_ylabel("cumulative CNY saved vs classic")
    ax.set_title("Savings against classic MPC (ŵ = 0), accumulated")
    ax.legend(fontsize=8, loc="upper left")
    ax.grid(alpha=0.3)
    fig.tight_layout()
    _save(fig, path)
    plt.close(fig)


def method_order(results: dict[str, Any]) -> list[str]:
    """The methods present, in :data:`METHODS` order."""
    return [m for m in METHODS if m in results]


def probs_array(rows: Sequence[Sequence[float]]) -> NDArray[np.float64]:
    return np.asarray(rows, dtype=np.float64)
