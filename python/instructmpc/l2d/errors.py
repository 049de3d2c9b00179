"""Typed exceptions and warnings of the L2D module.

Input errors derive from :class:`ValueError` and name the offending argument, so callers
can catch either the specific class or plain ``ValueError``.
"""

from __future__ import annotations

__all__ = [
    "L2DError",
    "InvalidArgumentError",
    "ScenarioError",
    "ModelLoadError",
    "ScoringError",
    "ScoringFallbackWarning",
]


class L2DError(Exception):
    """Base class of every error raised by :mod:`instructmpc.l2d`."""


class InvalidArgumentError(L2DError, ValueError):
    """An argument has the wrong type, shape or value.

    Attributes:
        argument: name of the offending argument.
    """

    def __init__(self, argument: str, message: str) -> None:
        self.argument = argument
        super().__init__(f"invalid argument `{argument}`: {message}")


class ScenarioError(InvalidArgumentError):
    """A scenario set is malformed (empty, ragged shapes, non-finite, duplicate names)."""


class ModelLoadError(L2DError, OSError):
    """A language model (or tokenizer, or adapter) could not be loaded.

    Attributes:
        path: the path (or identifier) that failed to load.
    """

    def __init__(self, path: str, reason: str) -> None:
        self.path = path
        super().__init__(f"could not load language model from {path!r}: {reason}")


class ScoringError(L2DError, RuntimeError):
    """A backend failed to score prompts (raised by backends, caught by the L2D module)."""


class ScoringFallbackWarning(RuntimeWarning):
    """Emitted when scoring failed and the L2D module fell back to its prior."""
