"""The benchmark's outputs: metric rows (``reading.csv``), per-family accuracies
(``families.csv``), the probabilities (``probabilities.npz``) and the plot (``reading.png``)."""

from __future__ import annotations

import csv
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from ...l2d.evaluation import accuracy, reading_scores
from .benchmarks import AppBenchmark

__all__ = ["COLUMNS", "family_rows", "plot", "probability_arrays", "reading_rows", "write_csv"]

#: ``reading.csv``'s columns. ``accuracy``, ``log_loss``, ``brier`` and ``ece`` are over the
#: module's labelled contexts (timing, strength: the gust contexts); ``gust_accuracy`` over the
#: robot's gust contexts; ``calm_accuracy`` over the contexts that must read as calm (robot
#: direction and joint: argmax ``calm``; energy event and joint: ``normal``); empty where the
#: module has no such contexts.
COLUMNS: tuple[str, ...] = (
    "app",
    "model",
    "reader",
    "module",
    "contexts",
    "accuracy",
    "gust_contexts",
    "gust_accuracy",
    "calm_contexts",
    "calm_accuracy",
    "log_loss",
    "brier",
    "ece",
)

Readings = Mapping[tuple[str, str, str], Mapping[str, NDArray[np.float64]]]


def _module_table(probs: Mapping[str, NDArray[np.float64]], bench: AppBenchmark) -> dict[str, tuple[Any, Any]]:
    """``{module or "joint": (probabilities, truth)}`` of one reading."""
    table: dict[str, tuple[Any, Any]] = {m.name: (probs[m.name], bench.truth[m.name]) for m in bench.modules}
    table["joint"] = (bench.joint(probs), bench.joint_truth)
    return table


def _sub_accuracy(p: NDArray[np.float64], y: NDArray[np.int64], mask: NDArray[np.bool_]) -> tuple[Any, Any]:
    """``(contexts, accuracy)`` over ``mask`` (``("", "")`` if empty)."""
    return (int(mask.sum()), accuracy(p[mask], y[mask])) if mask.any() else ("", "")


def reading_rows(readings: Readings, benches: Mapping[str, AppBenchmark]) -> list[dict[str, Any]]:
    """One row per model × application × reader × module (and the joint), in :data:`COLUMNS`."""
    rows: list[dict[str, Any]] = []
    for (model, app, reader), probs in readings.items():
        bench = benches[app]
        for module, (p, y) in _module_table(probs, bench).items():
            has = y >= 0
            scores = reading_scores(p[has], y[has])
            gust = _sub_accuracy(p, y, has & bench.gust)
            calm = _sub_accuracy(p, y, has & bench.calm & (module in (bench.calm_module, "joint")))
            rows.append(
                {
                    "app": app,
                    "model": model,
                    "reader": reader,
                    "module": module,
                    "contexts": int(scores["contexts"]),
                    "accuracy": scores["accuracy"],
                    "gust_contexts": gust[0],
                    "gust_accuracy": gust[1],
                    "calm_contexts": calm[0],
                    "calm_accuracy": calm[1],
                    "log_loss": scores["log_loss"],
                    "brier": scores["brier"],
                    "ece": scores["ece"],
                }
            )
    return rows


def family_rows(readings: Readings, benches: Mapping[str, AppBenchmark]) -> list[dict[str, Any]]:
    """Accuracy per paraphrase family: one row per model × application × reader × family × module."""
    rows: list[dict[str, Any]] = []
    for (model, app, reader), probs in readings.items():
        bench = benches[app]
        fam = np.array(bench.families)
        for module, (p, y) in _module_table(probs, bench).items():
            for f in dict.fromkeys(bench.families):
                mask = (fam == f) & (y >= 0)
                if mask.any():
                    rows.append(
                        {
                            "app": app,
                            "model": model,
                            "reader": reader,
                            "family": f,
                            "module": module,
                            "contexts": int(mask.sum()),
                            "accuracy": accuracy(p[mask], y[mask]),
                        }
                    )
    return rows


def probability_arrays(readings: Readings, benches: Mapping[str, AppBenchmark]) -> dict[str, NDArray[Any]]:
    """``probabilities.npz``'s arrays: ``"<model>|<app>|<reader>|<module>"`` ``(N, S)``, and per
    application its texts (``"<app>|texts"``) and each module's truth (``"<app>|truth|<module>"``)."""
    arrays: dict[str, NDArray[Any]] = {}
    for (model, app, reader), probs in readings.items():
        for module, p in probs.items():
            arrays[f"{model}|{app}|{reader}|{module}"] = p
    for app, bench in benches.items():
        arrays[f"{app}|texts"] = np.array(bench.texts)
        for module, y in bench.truth.items():
            arrays[f"{app}|truth|{module}"] = y
    return arrays


def _fmt(v: Any) -> Any:
    return f"{v:.4f}" if isinstance(v, float) else v


def write_csv(path: Path, rows: Sequence[Mapping[str, Any]]) -> None:
    """``rows`` as a CSV (floats with 4 decimals)."""
    with path.open("w", newline="") as fh:
        wr = csv.DictWriter(fh, fieldnames=list(rows[0].keys()))
        wr.writeheader()
        wr.writerows({k: _fmt(v) for k, v in r.items()} for r in rows)


#: The bars of each application's panel: (module, column, legend).
_BARS = {
    "robot": (
        ("direction", "gust_accuracy", "direction at gust steps"),
        ("direction", "calm_accuracy", "calm contexts read calm"),
        ("joint", "gust_accuracy", "joint at gust steps"),
    ),
    "energy": (
        ("weather", "accuracy", "weather"),
        ("event", "accuracy", "event"),
        ("joint", "accuracy", "joint"),
    ),
}


def plot(rows: Sequence[Mapping[str, Any]], path: Path) -> None:
    """``reading.png``: per application, the accuracies of :data:`_BARS` of every model × reader."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    apps = [a for a in _BARS if any(r["app"] == a for r in rows)]
    fig, axes = plt.subplots(len(apps), 1, figsize=(11, 4.2 * len(apps)), squeeze=False)
    for ax, app in zip(axes[:, 0], apps, strict=True):
        keyed = {(r["model"], r["reader"], r["module"]): r for r in rows if r["app"] == app}
        groups = list(dict.fromkeys((m, rd) for m, rd, _ in keyed))
        x = np.arange(len(groups))
        width = 0.8 / len(_BARS[app])
        for j, (module, col, legend) in enumerate(_BARS[app]):
            vals = [keyed[(m, rd, module)][col] for m, rd in groups]
            ax.bar(x + (j - 1) * width, [v if v != "" else 0.0 for v in vals], width, label=legend)
        ax.set_xticks(x)
        ax.set_xticklabels([f"{rd}\n{m[:14]}" for m, rd in groups], fontsize=7)
        ax.set_ylim(0, 1)
        ax.set_ylabel("accuracy")
        ax.set_title(f"{app}: held-out paraphrase families")
        ax.legend(fontsize=8, loc="upper right")
        ax.grid(axis="y", alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
