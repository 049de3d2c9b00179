"""The harness's outputs: ``summary.csv`` (one row per application × case × method),
``episodes.csv`` (every episode's or day's cost), ``run.json`` and the bar plot ``ratios.png``."""

from __future__ import annotations

import io
import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from ..._durable import atomic_write
from ..energy.report import write_csv, write_json
from .cases import BAD_CASES
from .result import METHODS, CaseResult

__all__ = ["EPISODE_HEADER", "SUMMARY_HEADER", "TARGET_RATIO", "episode_rows", "summary_rows", "write_outputs"]

#: The target: with the gate, every bad-text case costs at most this much times classic.
TARGET_RATIO = 1.05
SUMMARY_HEADER = (
    "app",
    "case",
    "method",
    "eval_units",
    "mean_cost",
    "ratio_to_classic",
    "lambda_after_warmup",
    "lambda_end",
    "gate_updates",
    "distinct_texts",
    "case_seconds",
)
EPISODE_HEADER = ("app", "case", "method", "phase", "index", "cost")


def summary_rows(results: Sequence[CaseResult]) -> list[list[Any]]:
    """The rows of ``summary.csv`` (the λ columns are empty but for the gated loop)."""
    rows: list[list[Any]] = []
    for r in results:
        classic = r.mean_cost("classic")
        for m in METHODS:
            gated = m == "gated"
            rows.append([
                r.app, r.case, m, len(r.costs[m]), round(r.mean_cost(m), 6), round(r.mean_cost(m) / classic, 6),
                round(r.lam_after_warmup, 6) if gated else "", round(r.lam_end, 6) if gated else "",
                r.gate_updates if gated else "", r.distinct_texts, round(r.seconds, 1),
            ])  # fmt: skip
    return rows


def episode_rows(results: Sequence[CaseResult]) -> list[list[Any]]:
    """The rows of ``episodes.csv``: the gated loop's warm-up, then every method's evaluation."""
    rows: list[list[Any]] = []
    for r in results:
        rows += [[r.app, r.case, "gated", "warmup", i, round(c, 6)] for i, c in enumerate(r.gated_warmup)]
        for m in METHODS:
            rows += [[r.app, r.case, m, "evaluation", i, round(c, 6)] for i, c in enumerate(r.costs[m])]
    return rows


def plot_ratios(path: Path, results: Sequence[CaseResult]) -> None:
    """Per application, the un-gated and gated loops' evaluation cost over classic's, per case."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    apps = list(dict.fromkeys(r.app for r in results))
    fig, axes = plt.subplots(1, len(apps), figsize=(6.5 * len(apps), 4.2), squeeze=False)
    for ax, app in zip(axes[0], apps, strict=True):
        rs = [r for r in results if r.app == app]
        x = range(len(rs))
        for j, (m, color) in enumerate((("ungated", "tab:orange"), ("gated", "tab:blue"))):
            y = [r.mean_cost(m) / r.mean_cost("classic") for r in rs]
            ax.bar([i + (j - 0.5) * 0.38 for i in x], y, width=0.38, color=color, label=m)
            for i, v in zip(x, y, strict=True):
                ax.text(i + (j - 0.5) * 0.38, v, f"{v:.2f}", ha="center", va="bottom", fontsize=6)
        ax.axhline(1.0, color="k", lw=0.8, label="classic")
        ax.axhline(TARGET_RATIO, color="tab:red", ls="--", lw=0.8, label=f"{TARGET_RATIO} x classic")
        ax.set_xticks(list(x), [r.case + ("*" if r.case in BAD_CASES else "") for r in rs], rotation=30, fontsize=8)
        ax.set_ylabel("evaluation cost / classic")
        ax.set_title(f"{app}: zero-shot loop, {len(rs[0].costs['classic'])} evaluation {_unit(app)}")
        ax.legend(fontsize=7)
        ax.grid(alpha=0.3, axis="y")
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=130)
    plt.close(fig)
    atomic_write(path, lambda fh: fh.write(buf.getvalue()))


def _unit(app: str) -> str:
    return "episodes" if app == "robot" else "days"


def write_outputs(out: Path, results: Sequence[CaseResult], info: dict[str, Any]) -> None:
    """Writes ``summary.csv``, ``episodes.csv``, ``run.json`` and ``ratios.png`` into ``out``."""
    out.mkdir(parents=True, exist_ok=True)
    write_csv(out / "summary.csv", SUMMARY_HEADER, summary_rows(results))
    write_csv(out / "episodes.csv", EPISODE_HEADER, episode_rows(results))
    worst = {
        app: max(
            (r.mean_cost("gated") / r.mean_cost("classic") for r in results if r.app == app and r.case in BAD_CASES),
            default=math.nan,
        )
        for app in dict.fromkeys(r.app for r in results)
    }
    info = {**info, "worst_gated_bad_case_ratio": worst, "target_ratio": TARGET_RATIO}
    write_json(out / "run.json", info)
    plot_ratios(out / "ratios.png", results)
