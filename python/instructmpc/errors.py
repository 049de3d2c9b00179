"""Exception classes of instructmpc.

Every error raised by the Rust core is an instance of one of these; each variant of the Rust
error enum has its own class. Input errors also derive from :class:`ValueError`, so
``except ValueError`` keeps working for callers that do not know this package.

One constructor convention for every error class of the package (this module and
:mod:`instructmpc.l2d.errors`)::

    Cls(argument, message, *details)

``argument`` names the offending argument (``None`` when there is none), ``message`` says what
is wrong with it, and ``details`` are the class's own structured fields (``index`` of
:class:`NonFiniteError`, ``residual`` of :class:`NotStabilizableError`, ...), positional or by
keyword. All of them become attributes (``err.argument``, ``err.message``, ``err.index``, ...).
The one-string form ``Cls(message)`` is accepted too and gives ``argument = None``.
"""

from __future__ import annotations

from typing import Any

__all__ = [
    "ConvergenceError",
    "InternalError",
    "InvalidHorizonError",
    "InvalidParameterError",
    "MpcError",
    "NonFiniteError",
    "NotPositiveDefiniteError",
    "NotStabilizableError",
    "NumericalOverflowError",
    "ShapeError",
    "SolverError",
]


class _StructuredError(Exception):
    """Shared base of :class:`MpcError` and :class:`instructmpc.l2d.errors.L2DError`: the
    ``Cls(argument, message)`` constructor and the ``argument`` / ``message`` attributes.

    Attributes:
        argument: name of the offending argument, or ``None``.
        message: what is wrong, without the argument's name.
    """

    argument: str | None
    message: str

    def __init__(self, argument: str | None, message: str | None = None) -> None:
        if message is None:  # the one-string form Cls(message)
            argument, message = None, "" if argument is None else str(argument)
        self.argument = argument
        self.message = message
        super().__init__(self._text())

    def _text(self) -> str:
        """The ``str()`` of the error (computed once, stored as ``args[0]``)."""
        return f"{self.argument}: {self.message}" if self.argument else self.message

    def __reduce__(self) -> tuple[Any, ...]:
        # Rebuild through the constructor with the stored fields (pickling across processes).
        return (_rebuild, (type(self), dict(self.__dict__)))


def _rebuild(cls: type[_StructuredError], state: dict[str, Any]) -> _StructuredError:
    """Unpickling helper of :class:`_StructuredError`: the instance without ``__init__``, its
    fields and ``args`` restored."""
    err = cls.__new__(cls)
    err.__dict__.update(state)
    Exception.__init__(err, err._text())
    return err


class MpcError(_StructuredError):
    """Base class of every error raised by instructmpc's control core."""


class ShapeError(MpcError, ValueError):
    """An array has the wrong number of dimensions or an axis of the wrong length."""


class NonFiniteError(MpcError, ValueError):
    """An array holds NaN or infinity.

    Attributes:
        index: flat (C-order) index of the first non-finite entry, if known.
    """

    def __init__(self, argument: str | None, message: str | None = None, index: int | None = None) -> None:
        self.index = index
        super().__init__(argument, message)


class NotPositiveDefiniteError(MpcError, ValueError):
    """R is not symmetric positive definite, or Q is not symmetric positive semidefinite."""


class InvalidHorizonError(MpcError, ValueError):
    """A prediction horizon below 1.

    Attributes:
        value: the rejected horizon, if known.
    """

    def __init__(self, argument: str | None, message: str | None = None, value: int | None = None) -> None:
        self.value = value
        super().__init__(argument, message)


class InvalidParameterError(MpcError, ValueError):
    """A parameter outside its admissible range or of the wrong kind."""


class NotStabilizableError(MpcError, ValueError):
    """The Riccati equation has no stabilizing solution for these (A, B, Q, R).

    Attributes:
        residual: relative residual of the best candidate solution, if one was computed.
        spectral_radius: spectral radius of A - BK at that candidate (>= 1: not stabilizing).
    """

    def __init__(
        self,
        argument: str | None,
        message: str | None = None,
        residual: float | None = None,
        spectral_radius: float | None = None,
    ) -> None:
        self.residual = residual
        self.spectral_radius = spectral_radius
        super().__init__(argument, message)


class ConvergenceError(MpcError, RuntimeError):
    """An iterative method stopped before reaching its tolerance.

    Attributes:
        iterations: iterations done, if known.
        residual: the last relative change (the convergence measure), if known.
    """

    def __init__(
        self,
        argument: str | None,
        message: str | None = None,
        iterations: int | None = None,
        residual: float | None = None,
    ) -> None:
        self.iterations = iterations
        self.residual = residual
        super().__init__(argument, message)


class SolverError(MpcError, RuntimeError):
    """The QP solver failed; the documented fallback plan was used.

    Attributes:
        status: the solver's own status string, if known.
    """

    def __init__(self, argument: str | None, message: str | None = None, status: str | None = None) -> None:
        self.status = status
        super().__init__(argument, message)


class InternalError(MpcError, RuntimeError):
    """A bug in the Rust core (a caught panic). Please report it."""


class NumericalOverflowError(MpcError, ValueError):
    """A result overflowed to inf/NaN because the inputs are too large in magnitude."""
