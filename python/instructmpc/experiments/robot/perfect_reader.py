"""The perfect reader's costs on the robot's evaluation episodes: the true scenario of each
context with probability 1, through the same loop as the language model's rows (a reference of
what a reader could reach with each scenario set)."""

from __future__ import annotations

from typing import Any

from ...l2d.errors import InvalidArgumentError
from . import application as R

__all__ = ["perfect_reader_costs"]


def perfect_reader_costs(exp: Any, scenario_set: str) -> list[float]:
    """The evaluation episodes' costs of ``exp`` (a :class:`~.runner.RobotExperiment`) with the
    perfect reader on ``scenario_set`` (``"direction"`` or ``"factored"``), ``learning=False``."""
    from ...l2d.reference import PerfectReader
    from ...loop import InstructMPC, JointL2D

    costs = []
    for e in range(exp.config.episodes):
        ep, ctx = exp.episode(e)
        truth = exp.truth(ep, scenario_set)
        table: dict[str, dict[str, str]] = {}
        reader = PerfectReader(table)
        l2d = exp.make_l2d(calibrated=False, backend=reader, scenario_set=scenario_set)
        mods = list(l2d.modules.values()) if isinstance(l2d, JointL2D) else [l2d]
        for i, m in enumerate(mods):
            tab = table.setdefault(m.prefix, {})
            for t, c in enumerate(ctx):
                prev = tab.setdefault(m.suffix(c), m.candidate(truth[t][i]))
                if prev != m.candidate(truth[t][i]) and truth[t][0] != R.CALM:
                    raise InvalidArgumentError("contexts", f"one context states two scenarios: {c!r}")
        reader.truth = table
        loop = InstructMPC(exp.mpc, l2d, None, learning=False, episode_length=exp.config.T)
        costs.append(exp.run_episode(loop, ep, ctx).cost)
    return costs
