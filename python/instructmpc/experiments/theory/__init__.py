"""``instructmpc regret``: Theorem 1 and Corollary 1 measured (theory mode, ``docs/results-theory.md``).

- :mod:`.plants`: the robot plant and a random stable system, each with its scenario process;
- :mod:`.config`: the grid (:class:`RegretConfig`) and the result rows;
- :mod:`.runner`: the regret grid, the loss-discrepancy sweep, :func:`run`;
- :mod:`.report`: CSVs, log-log slopes and plots;
- :mod:`.cli`: the command line (its help text describes the experiment in full).
"""

from __future__ import annotations

from .cli import register
from .config import LdRow, RegretConfig, RegretRow
from .plants import Plant, random_stable_plant, robot_plant
from .report import loglog_slope, plot, summarize
from .runner import loss_discrepancy_experiment, regret_cell, regret_experiment, run

__all__ = [
    "LdRow",
    "Plant",
    "RegretConfig",
    "RegretRow",
    "loglog_slope",
    "loss_discrepancy_experiment",
    "plot",
    "random_stable_plant",
    "register",
    "regret_cell",
    "regret_experiment",
    "robot_plant",
    "run",
    "summarize",
]
