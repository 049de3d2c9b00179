"""Exception classes of instructmpc.

Every error raised by the Rust core is an instance of one of these; each variant of the Rust
error enum has its own class. Input errors also derive from :class:`ValueError`, so
``except ValueError`` keeps working for callers that do not know this package.
"""

from __future__ import annotations

__all__ = [
    "MpcError",
    "ShapeError",
    "NonFiniteError",
    "NotPositiveDefiniteError",
    "InvalidHorizonError",
    "InvalidParameterError",
    "NumericalOverflowError",
    "NotStabilizableError",
    "ConvergenceError",
    "SolverError",
    "InternalError",
]


class MpcError(Exception):
    """Base class of every error raised by instructmpc's control core."""


class ShapeError(MpcError, ValueError):
    """An array has the wrong number of dimensions or an axis of the wrong length."""


class NonFiniteError(MpcError, ValueError):
    """An array holds NaN or infinity."""


class NotPositiveDefiniteError(MpcError, ValueError):
    """R is not symmetric positive definite, or Q is not symmetric positive semidefinite."""


class InvalidHorizonError(MpcError, ValueError):
    """A prediction horizon below 1."""


class InvalidParameterError(MpcError, ValueError):
    """A parameter outside its admissible range or of the wrong kind."""


class NotStabilizableError(MpcError, ValueError):
    """The Riccati equation has no stabilizing solution for these (A, B, Q, R)."""


class ConvergenceError(MpcError, RuntimeError):
    """An iterative method stopped before reaching its tolerance."""


class SolverError(MpcError, RuntimeError):
    """The QP solver failed; the documented fallback plan was used."""


class InternalError(MpcError, RuntimeError):
    """A bug in the Rust core (a caught panic). Please report it."""


class NumericalOverflowError(MpcError, ValueError):
    """A result overflowed to inf/NaN because the inputs are too large in magnitude."""
