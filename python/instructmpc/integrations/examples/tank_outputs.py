"""The tank example's output files: ``summary.csv``, ``episodes.csv``, ``reader.csv`` (and
``reader_channel.csv``), ``gate.csv``, ``run.json`` and ``tank.png``."""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import asdict
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from ..._durable import atomic_write, atomic_write_text
from ..do_mpc import import_do_mpc
from . import tank_events as ev
from .tank_plant import H_REF

if TYPE_CHECKING:
    from .tank import TankResult

__all__ = ["reader_rows", "summary_rows", "write_outputs"]


def _csv(rows: Sequence[Sequence[Any]]) -> str:
    fmt = [[f"{v:.6g}" if isinstance(v, float) else str(v) for v in r] for r in rows]
    return "\n".join(",".join(r) for r in fmt) + "\n"


def summary_rows(res: TankResult) -> list[list[Any]]:
    """The rows of ``summary.csv`` (header first); ``l2d_ms_per_step`` is the method's reader's
    time per message (one message per call, as online; 0 for the methods without a reader)."""
    zero = float(res.costs["zero"].sum()) if "zero" in res.costs else float("nan")
    rows: list[list[Any]] = [
        [
            "method",
            "episodes",
            "steps",
            "cost",
            "cost_vs_zero",
            "max_level_m",
            "min_level_m",
            "bridge_ms_per_step",
            "solve_ms_per_step",
            "l2d_ms_per_step",
        ]
    ]
    for m in res.config.methods:
        c = float(res.costs[m].sum())
        reader = res.reader_of(m)
        rows.append(
            [
                m,
                res.config.episodes,
                res.config.episodes * res.config.T,
                c,
                c / zero,
                float(res.levels[m].max()),
                float(res.levels[m].min()),
                1e3 * res.timings[m]["bridge"],
                1e3 * res.timings[m]["solve"],
                1e3 * res.l2d_seconds[reader] if reader else 0.0,
            ]
        )
    return rows


def reader_rows(res: TankResult, reader: str) -> list[list[Any]]:
    """The rows of ``reader.csv`` (``reader="direct"``) or ``reader_channel.csv``: per true
    scenario, the messages, the fraction read right and the mean probability of the truth."""
    assert res.library is not None
    names = res.library.names
    P = res.probabilities[reader].reshape(-1, len(names))
    truth = [ev.label(ph, res.config.scenarios) for e in res.episodes for ph in e.phases]
    rows: list[list[Any]] = [["true_scenario", "messages", "read_right", "mean_p_true"]]
    for i, n in enumerate(names):
        idx = [j for j, x in enumerate(truth) if x == n]
        if idx:
            rows.append([n, len(idx), float(np.mean(P[idx].argmax(1) == i)), float(P[idx, i].mean())])
    p_true = float(np.mean([P[j, names.index(x)] for j, x in enumerate(truth)]))
    rows.append(["all", len(truth), res.accuracy(reader), p_true])
    return rows


def gate_rows(res: TankResult) -> list[list[Any]]:
    """The rows of ``gate.csv``: per gated method and episode (in the order the gate saw them),
    λ at its first and last step, its mean and minimum, and the gate's updates so far."""
    rows: list[list[Any]] = [
        ["method", "episode", "lambda_first", "lambda_last", "lambda_mean", "lambda_min", "updates"]
    ]
    for method, lam in res.lambdas.items():
        for e in range(lam.shape[0]):
            first, last, mean, low = (float(v) for v in (lam[e, 0], lam[e, -1], lam[e].mean(), lam[e].min()))
            rows.append([method, e, first, last, mean, low, res.gate_updates[method][e]])
    return rows


def write_outputs(res: TankResult, out: str | Path, *, plot: bool = True) -> Path:
    """The example's files in ``out`` (created; files there are replaced)."""
    import casadi

    do_mpc = import_do_mpc()
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_text(out / "summary.csv", _csv(summary_rows(res)))
    eps: list[list[Any]] = [["episode", *res.config.methods]]
    eps += [[e, *(float(res.costs[m][e]) for m in res.config.methods)] for e in range(res.config.episodes)]
    atomic_write_text(out / "episodes.csv", _csv(eps))
    for reader, name in (("direct", "reader.csv"), ("channel", "reader_channel.csv")):
        if reader in res.probabilities and res.library is not None:
            atomic_write_text(out / name, _csv(reader_rows(res, reader)))
    if res.lambdas:
        atomic_write_text(out / "gate.csv", _csv(gate_rows(res)))
    info = {
        "config": asdict(res.config),
        "model": res.model,
        "readers": res.readers,
        "gate": res.gate,
        "scenarios": {n: res.library[n][:, 0].round(4).tolist() for n in res.library.names} if res.library else {},
        "versions": {"do_mpc": do_mpc.__version__, "casadi": str(getattr(casadi, "__version__", "?"))},
        "load_average": res.load_average,
        "seconds": res.seconds,
        "command": "python -m instructmpc.integrations.examples.tank",
    }
    atomic_write_text(out / "run.json", json.dumps(info, indent=2) + "\n")
    if plot:
        _plot(res, out / "tank.png")
    return out


def _plot(res: TankResult, path: Path) -> None:
    """Episode 0: inflow and the readers' one-step forecasts (and the gate's λ), the level and the
    pump flow per method."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ep = res.episodes[0]
    t = np.arange(1, ep.T + 1)
    fig, ax = plt.subplots(3, 1, figsize=(9, 7.5), sharex=True)
    ax[0].step(t, ep.inflow, where="pre", color="k", label="true inflow")
    if res.library is not None:
        for i, (reader, P) in enumerate(res.probabilities.items()):
            mean = P[0] @ res.library.trajectories[:, :, 0]  # (T, k)
            ax[0].step(t, mean[:, 0], where="pre", color=f"C{i + 1}", label=f"{reader} reader (this minute)")
    if res.lambdas:
        twin = ax[0].twinx()
        for j, (method, lam) in enumerate(res.lambdas.items()):
            twin.plot(t, lam[0], color="grey", ls=(":", "-.")[j % 2], label=f"λ of {method}")
        twin.set_ylim(-0.05, 1.05)
        twin.set_ylabel("gate λ")
        twin.legend(fontsize=8, loc="lower right")
    ax[0].set_ylabel("inflow d (m³/min)")
    ax[0].legend(fontsize=8, loc="upper right")
    for m in res.config.methods:
        ls = "--" if m in ("oracle", "perfect_reader") else "-"
        c = float(res.costs[m][0])
        ax[1].plot(t, res.levels[m][0], ls=ls, label=f"{m} (cost {c:.2f})")
        ax[2].step(t, res.flows[m][0], where="pre", ls=ls, label=m)
    ax[1].axhline(H_REF, color="grey", lw=0.5)
    ax[1].set_ylabel("level h (m)")
    ax[1].legend(fontsize=7, loc="upper right", ncol=2)
    ax[2].set_ylabel("pump q (m³/min)")
    ax[2].set_xlabel("minute")
    fig.suptitle("do-mpc tank MPC: inflow forecast from the operator's messages (episode 0)")
    fig.tight_layout()

    def write(f: Any) -> None:
        fig.savefig(f, format="png", dpi=110)

    atomic_write(path, write)
    plt.close(fig)
