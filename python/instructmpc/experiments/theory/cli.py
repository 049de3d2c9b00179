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
from pathlib import Path
from typing import Any

import numpy as np

from .config import RegretConfig
from .runner import run

__all__ = ["register"]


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
