"""The energy experiment's gated rows: each language-model row's loop again, its forecast through
a :class:`~instructmpc.TrustGate` (``zero_shot_gated``, ``zero_shot_scenario_gated``,
``instructmpc_gated``, ``instructmpc_scenario_gated``).

Each gated loop reads the same :class:`~instructmpc.JointL2D` as the row it gates (``learning=False``;
the closed-loop rows' model is the one the learning loop has at the start of the day), so no context
is scored twice. The joint is additive (weather → PV, event → load): one λ for the baseline and
one per module, learned from the mse surrogate (the battery controllers are not LQ). The gates'
states are saved after every day in ``<out>/gates/<row>.npz``, before the day's journal line, so a
resumed run continues them (a day the journal did not record is run again: its gate then sees
that day twice).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from ..._durable import atomic_savez

__all__ = ["GatedLoops"]


class GatedLoops:
    """The gated loops of one pass, by row name, and their saved states.

    Args:
        config: the :class:`~.config.EnergyConfig` (``gate_lam0``, ``gate_step``).
        joint: the JointL2D the loops read.
        controllers: ``{row: controller}`` (a fresh controller per row).
        directory: where the states are saved (``None``: not saved).
    """

    def __init__(self, config: Any, joint: Any, controllers: dict[str, Any], directory: Path | None) -> None:
        from ...loop import InstructMPC, TrustGate

        self.directory = directory
        self.gates: dict[str, Any] = {}
        self.loops: dict[str, Any] = {}
        self.controllers = controllers
        for row, controller in controllers.items():
            gate = TrustGate(config.gate_lam0, step=config.gate_step, per_module=True)
            self.loops[row] = InstructMPC(controller, joint, None, learning=False, gate=gate)
            path = self._path(row)
            if path is not None and path.exists():
                with np.load(path, allow_pickle=False) as z:
                    gate.restore(z)
            self.gates[row] = gate

    def _path(self, row: str) -> Path | None:
        return None if self.directory is None else self.directory / f"{row}.npz"

    def save(self) -> None:
        """Save every gate's state (after a finished day)."""
        for row, gate in self.gates.items():
            path = self._path(row)
            if path is not None:
                path.parent.mkdir(parents=True, exist_ok=True)
                atomic_savez(path, **gate.state())

    def lambdas(self) -> dict[str, dict[str, float]]:
        """``{row: {λ name: value}}`` now."""
        return {row: dict(zip(g.names, (float(v) for v in g.lam), strict=True)) for row, g in self.gates.items()}
