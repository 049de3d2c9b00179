"""The control core's cost table on the paper's robot-tracking plant.

Classic MPC (predictions w_hat = 0, i.e. LQR), MPC with perfect predictions for horizons
k = 1..10, and the offline optimum J*, averaged over episodes of the paper's wind (gusts
U(-45, 45) at the ten gust steps, U(-2, 2) otherwise). All episodes of one method cross into
Rust in a single ``rollout_batch`` call.
"""

from __future__ import annotations

import argparse
import csv
import numbers
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .._core import LqMpc
from ..control import perfect_predictions
from ..envs.robot import RobotTracking
from ..l2d.errors import InvalidArgumentError

__all__ = ["CostRow", "CostTableConfig", "cost_table", "register"]


@dataclass(frozen=True)
class CostTableConfig:
    """Episodes of T steps (seeded), horizons 1..max_horizon (0: only classic MPC and J*).

    Raises:
        InvalidArgumentError: ``episodes`` or ``T`` below 1, ``seed`` or ``max_horizon`` below 0.
    """

    episodes: int = 20
    seed: int = 0
    max_horizon: int = 10
    T: int = 240

    def __post_init__(self) -> None:
        # Checked here, not deep in numpy: -1 episodes would otherwise end in np.stack's
        # "need at least one array", and a negative max_horizon would silently mean 0.
        for name, low in (("episodes", 1), ("seed", 0), ("max_horizon", 0), ("T", 1)):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, numbers.Integral) or value < low:
                raise InvalidArgumentError(name, f"must be an integer >= {low}, got {value!r}")


@dataclass(frozen=True)
class CostRow:
    """One method's row: total cost over an episode (mean, sample std over episodes) and the
    mean's ratio to the mean offline optimum J*; ``horizon`` is k (0 for classic, T for J*)."""

    method: str
    horizon: int
    mean_cost: float
    std_cost: float
    ratio_to_optimum: float


def cost_table(config: CostTableConfig = CostTableConfig()) -> list[CostRow]:
    """Mean and standard deviation of the total cost per method (costs in the paper's units)."""
    env = RobotTracking(T=config.T)
    rng = np.random.default_rng(config.seed)
    w = np.stack([env.episode(rng).w for _ in range(config.episodes)])  # (E, T, 4)
    x0 = np.zeros((config.episodes, 4))
    base = LqMpc(env.A, env.B, env.Q, env.R, horizon=1)
    j_star = np.array([base.optimal_cost(x0[e], w[e]) for e in range(config.episodes)])
    j_mean = float(j_star.mean())

    def row(method: str, k: int, costs: np.ndarray) -> CostRow:
        return CostRow(
            method,
            k,
            float(costs.mean()),
            float(costs.std(ddof=1)) if len(costs) > 1 else 0.0,
            float(costs.mean()) / j_mean,
        )

    rows = [row("classic (w_hat = 0)", 0, base.rollout_batch(x0, w, np.zeros((config.episodes, config.T, 1, 4))))]
    for k in range(1, config.max_horizon + 1):
        mpc = LqMpc(env.A, env.B, env.Q, env.R, horizon=k)
        w_hat = np.stack([perfect_predictions(w[e], k) for e in range(config.episodes)])
        rows.append(row("perfect predictions", k, mpc.rollout_batch(x0, w, w_hat)))
    rows.append(row("offline optimum J*", config.T, j_star))
    return rows


def format_table(rows: list[CostRow]) -> str:
    """The rows as an aligned text table (one line per method, header first)."""
    lines = [f"{'method':<22}{'k':>5}{'mean cost':>14}{'std':>12}{'/ J*':>9}"]
    for r in rows:
        k = "-" if r.method.startswith("classic") else ("T" if r.method.startswith("offline") else str(r.horizon))
        lines.append(f"{r.method:<22}{k:>5}{r.mean_cost:>14.2f}{r.std_cost:>12.2f}{r.ratio_to_optimum:>9.3f}")
    return "\n".join(lines)


def _run(args: argparse.Namespace) -> int:
    config = CostTableConfig(episodes=args.episodes, seed=args.seed, max_horizon=args.max_horizon)
    rows = cost_table(config)
    print(f"Robot tracking, {config.episodes} episodes of T = {config.T} steps (seed {config.seed}):")
    print(format_table(rows))
    if args.out:
        out = Path(args.out)
        out.parent.mkdir(parents=True, exist_ok=True)
        tmp = out.with_suffix(out.suffix + ".tmp")
        with tmp.open("w", newline="") as f:
            writer = csv.writer(f)
            writer.writerow(["method", "horizon", "mean_cost", "std_cost", "ratio_to_optimum"])
            for r in rows:
                writer.writerow([r.method, r.horizon, r.mean_cost, r.std_cost, r.ratio_to_optimum])
        tmp.replace(out)
    return 0


def register(subparsers: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    """Adds the ``costs`` subcommand."""
    p = subparsers.add_parser("costs", help="cost table of the control core on the robot plant (no language model)")
    p.add_argument("--episodes", type=int, default=20)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--max-horizon", type=int, default=10)
    p.add_argument("--out", default=None, help="optional CSV path")
    p.set_defaults(func=_run)
