"""The closed loop's exceptions and warnings; they live in :mod:`instructmpc.errors` (one root,
:class:`~instructmpc.errors.InstructMPCError`) and are re-exported here so old imports keep working."""

from __future__ import annotations

from ..errors import LoopError, LoopInputError, LoopStateError, RunDirMismatchError, TrainingFailedWarning

__all__ = ["LoopError", "LoopInputError", "LoopStateError", "RunDirMismatchError", "TrainingFailedWarning"]
