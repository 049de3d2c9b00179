"""The L2D module's exceptions and warnings; they live in :mod:`instructmpc.errors` (one root,
:class:`~instructmpc.errors.InstructMPCError`) and are re-exported here so old imports keep working."""

from __future__ import annotations

from ..errors import (
    InvalidArgumentError,
    L2DError,
    ModelLoadError,
    ScenarioError,
    ScoringError,
    ScoringFallbackWarning,
)

__all__ = [
    "InvalidArgumentError",
    "L2DError",
    "ModelLoadError",
    "ScenarioError",
    "ScoringError",
    "ScoringFallbackWarning",
]
