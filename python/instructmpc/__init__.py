"""instructmpc: model predictive control with language-model disturbance forecasts.

The control core (DARE, closed-form LQ MPC, rollouts, the battery QP) is Rust, in
``instructmpc._core``; the language-to-distribution module (``instructmpc.l2d``), DPO
fine-tuning (``instructmpc.finetune``) and the applications (``instructmpc.envs``,
``instructmpc.experiments``) are Python. Heavy dependencies (torch, transformers, trl) load
only when a language model is used, so ``import instructmpc`` stays fast.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

from . import errors as errors  # the one exceptions namespace: im.errors
from ._core import BatteryMpc, BatteryPlan, BatteryScenarioPlan, LqMpc, RolloutResult, __version__, solve_dare
from .control import perfect_predictions, zero_predictions
from .errors import (
    ConvergenceError,
    InstructMPCError,
    InstructMPCWarning,
    InternalError,
    InvalidArgumentError,
    InvalidHorizonError,
    InvalidParameterError,
    L2DError,
    MpcError,
    NonFiniteError,
    NotPositiveDefiniteError,
    NotStabilizableError,
    NumericalOverflowError,
    ShapeError,
    SolverError,
)

if TYPE_CHECKING:
    from .finetune.dpo import DpoSettings
    from .l2d import LanguageToDistribution, ScenarioLibrary
    from .l2d.joint import JointL2D
    from .loop import AffineHead, Forecast, InstructMPC, OgdSettings, TrustGate

# Names resolved on first use (they pull in the language-model stack lazily).
_LAZY = {
    "LanguageToDistribution": "instructmpc.l2d",
    "ScenarioLibrary": "instructmpc.l2d",
    "InstructMPC": "instructmpc.loop",
    "JointL2D": "instructmpc.l2d.joint",
    "AffineHead": "instructmpc.loop",
    "OgdSettings": "instructmpc.loop",
    "Forecast": "instructmpc.loop",
    "TrustGate": "instructmpc.loop",
    "DpoSettings": "instructmpc.finetune.dpo",
}


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        import importlib

        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'instructmpc' has no attribute {name!r}")


__all__ = [
    "AffineHead",
    "BatteryMpc",
    "BatteryPlan",
    "BatteryScenarioPlan",
    "ConvergenceError",
    "DpoSettings",
    "Forecast",
    "InstructMPC",
    "InstructMPCError",
    "InstructMPCWarning",
    "InternalError",
    "InvalidArgumentError",
    "InvalidHorizonError",
    "InvalidParameterError",
    "JointL2D",
    "L2DError",
    "LanguageToDistribution",
    "LqMpc",
    "MpcError",
    "NonFiniteError",
    "NotPositiveDefiniteError",
    "NotStabilizableError",
    "NumericalOverflowError",
    "OgdSettings",
    "RolloutResult",
    "ScenarioLibrary",
    "ShapeError",
    "SolverError",
    "TrustGate",
    "__version__",
    "perfect_predictions",
    "solve_dare",
    "zero_predictions",
]
