"""Typed exceptions and warnings of the L2D module.

Input errors derive from :class:`ValueError` and name the offending argument, so callers
can catch either the specific class or plain ``ValueError``. The constructor convention is the
package's one (see :mod:`instructmpc.errors`): ``Cls(argument, message, *details)``, every
field an attribute (``err.argument``, ``err.message``, ...).
"""

from __future__ import annotations

from ..errors import _StructuredError

__all__ = [
    "InvalidArgumentError",
    "L2DError",
    "ModelLoadError",
    "ScenarioError",
    "ScoringError",
    "ScoringFallbackWarning",
]


class L2DError(_StructuredError):
    """Base class of every error raised by :mod:`instructmpc.l2d`."""


class InvalidArgumentError(L2DError, ValueError):
    """An argument has the wrong type, shape or value: ``InvalidArgumentError(argument, message)``.

    Attributes:
        argument: name of the offending argument.
        message: what is wrong with it.
    """

    def _text(self) -> str:
        return f"invalid argument `{self.argument}`: {self.message}" if self.argument else self.message


class ScenarioError(InvalidArgumentError):
    """A scenario set is malformed (empty, ragged shapes, non-finite, duplicate names)."""


class ModelLoadError(L2DError, OSError):
    """A language model (or tokenizer, or adapter) could not be loaded:
    ``ModelLoadError(path, message, argument=None)`` — the thing that failed is a file, so the
    path takes the first slot; ``argument`` optionally names the argument that gave it.

    Attributes:
        path: the path (or identifier) that failed to load.
        message: why.
        argument: the argument that named the path, if given.
    """

    def __init__(self, path: str, message: str | None = None, argument: str | None = None) -> None:
        self.path = path
        super().__init__(argument, "" if message is None else message)

    def _text(self) -> str:
        return f"could not load language model from {self.path!r}: {self.message}"


class ScoringError(L2DError, RuntimeError):
    """A backend failed to score prompts (raised by backends, caught by the L2D module)."""


class ScoringFallbackWarning(RuntimeWarning):
    """Emitted when scoring failed and the L2D module fell back to its prior."""
