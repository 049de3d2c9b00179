"""Language-to-Distribution (L2D): scenario library, scoring backends, the L2D module.

Importing this package is cheap: torch and transformers are imported only when a Hugging Face
backend is created.
"""

from .backend import (
    AdapterTarget,
    ChannelBackend,
    HiddenStateBackend,
    ScoringBackend,
    TrainableBackend,
    is_served,
    is_server_url,
    resolve_backend,
)
from .core import LanguageToDistribution, sanitize_context
from .errors import (
    InvalidArgumentError,
    L2DError,
    ModelLoadError,
    ScenarioError,
    ScoringError,
    ScoringFallbackWarning,
)
from .features import LanguageFeatures
from .scenarios import ScenarioLibrary

__all__ = [
    "AdapterTarget",
    "ChannelBackend",
    "HFCausalLMBackend",
    "HiddenStateBackend",
    "InvalidArgumentError",
    "L2DError",
    "LanguageFeatures",
    "LanguageToDistribution",
    "ModelLoadError",
    "ScenarioError",
    "ScenarioLibrary",
    "ScoringBackend",
    "ScoringError",
    "ScoringFallbackWarning",
    "TrainableBackend",
    "is_served",
    "is_server_url",
    "resolve_backend",
    "sanitize_context",
]


def __getattr__(name: str) -> object:
    if name == "HFCausalLMBackend":
        from .hf import HFCausalLMBackend

        return HFCausalLMBackend
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
