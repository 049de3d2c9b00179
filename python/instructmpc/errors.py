"""Every exception and warning class of instructmpc, and the small validation helpers.

One root: :class:`InstructMPCError`. Below it :class:`MpcError` (the Rust control core and the
numeric Python helpers; each variant of the Rust error enum has its own class) and
:class:`L2DError` (language model, scoring, served models, the closed loop, the console). Input
errors also derive from :class:`ValueError`, so ``except ValueError`` keeps working for callers
that do not know this package. Warnings derive from :class:`InstructMPCWarning`.

One constructor convention for every error class::

    Cls(argument, message, *details)

``argument`` names the offending argument (``None`` when there is none), ``message`` says what
is wrong with it, and ``details`` are the class's own structured fields (``index`` of
:class:`NonFiniteError`, ``residual`` of :class:`NotStabilizableError`, ...), positional or by
keyword. All of them become attributes (``err.argument``, ``err.message``, ``err.index``, ...).
The one-string form ``Cls(message)`` is accepted too and gives ``argument = None``. (The served
model's errors take ``(url, reason)`` and :class:`ModelLoadError` ``(path, message)``: what failed
there is a URL or a file, not an argument.)

The old homes (``instructmpc.l2d.errors``, ``instructmpc.loop.errors``, ...) re-export these.
"""

from __future__ import annotations

from typing import Any

__all__ = [
    "AdapterFallbackWarning",
    "AdapterUnsupportedError",
    "CandidateMissingError",
    "ConvergenceError",
    "InstructMPCError",
    "InstructMPCWarning",
    "InstructionTooLongError",
    "InternalError",
    "InvalidArgumentError",
    "InvalidHorizonError",
    "InvalidParameterError",
    "L2DError",
    "LoopError",
    "LoopInputError",
    "LoopStateError",
    "MalformedResponseError",
    "MissingExtraError",
    "ModelLoadError",
    "MpcError",
    "NonFiniteError",
    "NotPositiveDefiniteError",
    "NotStabilizableError",
    "NumericalOverflowError",
    "OutputDirError",
    "RunDirMismatchError",
    "ScenarioError",
    "ScoringError",
    "ScoringFallbackWarning",
    "ServerCapabilityError",
    "ServerError",
    "ServerHTTPError",
    "ServerStartError",
    "ServerTimeoutError",
    "ServerUnreachableError",
    "ShapeError",
    "SolverError",
    "SuffixTruncatedWarning",
    "TooManySubscribersError",
    "TornLineWarning",
    "TrainingFailedWarning",
    "UnfinishedEpisodeWarning",
    "check_bool",
    "check_int",
    "check_real",
    "require_extra",
]


class _StructuredError(Exception):
    """The ``Cls(argument, message)`` constructor and the ``argument`` / ``message`` attributes
    that every error class of the package shares.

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


class InstructMPCError(_StructuredError):
    """The root of every error raised by instructmpc: ``except im.InstructMPCError`` catches them all."""


class InstructMPCWarning(Warning):
    """The root of every warning instructmpc emits (each also derives from the builtin category
    it had before: ``RuntimeWarning`` or ``UserWarning``)."""


# -- the control core ---------------------------------------------------------------------
class MpcError(InstructMPCError):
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


# -- language model and scoring -----------------------------------------------------------
class L2DError(InstructMPCError):
    """Base class of every error raised by :mod:`instructmpc.l2d` (and, by today's edges, of the
    loop's and the served model's errors)."""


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


class ScoringFallbackWarning(InstructMPCWarning, RuntimeWarning):
    """Emitted when scoring failed and the L2D module fell back to its prior."""


class SuffixTruncatedWarning(InstructMPCWarning, UserWarning):
    """A prompt suffix (the context part) was longer than ``max_suffix_tokens``: its first tokens
    were dropped before scoring. Emitted once per distinct suffix."""


# -- served models --------------------------------------------------------------------------
class ServerError(ScoringError):
    """A served model could not score: ``ServerError(url, reason)``.

    Attributes:
        url: the URL of the request that failed.
        reason: what went wrong, in words.
    """

    def __init__(self, url: str, reason: str) -> None:
        self.url = url
        self.reason = reason
        text = f"{reason} ({url})"
        super().__init__(None, text)  # the package's (argument, message) convention
        self.message = text
        self.args = (text,)

    def __reduce__(self) -> tuple[Any, ...]:
        # Rebuilt through the constructor: the OSError-derived subclasses cannot be created
        # with a bare __new__ (the package's generic unpickler).
        return (type(self), self._ctor_args())

    def _ctor_args(self) -> tuple[Any, ...]:
        return (self.url, self.reason)


class ServerUnreachableError(ServerError, ConnectionError):
    """No answer: connection refused, host not found, or the connection kept being reset."""


class ServerStartError(ServerUnreachableError):
    """A server this process started exited or did not answer in time."""


class ServerTimeoutError(ServerError, TimeoutError):
    """The server did not answer within the time-out (after the retries)."""


class ServerHTTPError(ServerError):
    """The server answered with an HTTP error status.

    Attributes:
        status: the HTTP status code (4xx, 5xx).
        body: the start of the answer's body (what the server said).
    """

    def __init__(self, url: str, reason: str, status: int, body: str = "") -> None:
        self.status = status
        self.body = body
        super().__init__(url, reason)

    def _ctor_args(self) -> tuple[Any, ...]:
        return (self.url, self.reason, self.status, self.body)


class MalformedResponseError(ServerError):
    """The answer is not what the completions API promises (not JSON, fields missing, wrong
    types, non-finite or positive log-probabilities, tokens that do not spell the candidate)."""


class CandidateMissingError(MalformedResponseError):
    """A candidate's log-probability is not in the answer (e.g. not among the top-N tokens).

    Attributes:
        candidate: the candidate continuation (e.g. ``" calm"``).
    """

    def __init__(self, url: str, reason: str, candidate: str) -> None:
        self.candidate = candidate
        super().__init__(url, reason)

    def _ctor_args(self) -> tuple[Any, ...]:
        return (self.url, self.reason, self.candidate)


class ServerCapabilityError(ServerError):
    """The server cannot do what is asked (e.g. multi-token candidates on a server without
    ``echo``)."""


class AdapterUnsupportedError(ServerCapabilityError):
    """A fine-tuned adapter cannot be put on this server; scoring must stay local."""


class AdapterFallbackWarning(InstructMPCWarning, UserWarning):
    """A fine-tuned adapter could not be put on the server: the L2D now scores locally."""


# -- preference store and the closed loop --------------------------------------------------
class TornLineWarning(InstructMPCWarning, RuntimeWarning):
    """Emitted when a store is opened whose last line was torn by a crash and is dropped."""


class LoopError(L2DError):
    """Base class of the errors raised by the closed loop."""


class LoopInputError(LoopError, InvalidArgumentError):
    """A bad argument to :meth:`~instructmpc.InstructMPC.act` or :meth:`~instructmpc.InstructMPC.observe`
    (wrong shape, NaN/inf, a context that is not a ``str``)."""


class LoopStateError(LoopError, InvalidArgumentError):
    """A call out of order, e.g. ``observe`` without a preceding ``act``."""


class RunDirMismatchError(LoopError, InvalidArgumentError):
    """A run directory was written with another scenario set, model or prompt than the loop
    reopening it: resuming would silently mix two experiments."""


class TrainingFailedWarning(InstructMPCWarning, RuntimeWarning):
    """A DPO round failed; control went on with the previous adapter and the pairs are kept."""


class UnfinishedEpisodeWarning(InstructMPCWarning, UserWarning):
    """A reopened run directory stopped in mid-episode: that episode's pairs and the rounds trained
    on them were moved to ``run_dir/discarded/`` (the episode restarts from its start state)."""


# -- applications and tools ----------------------------------------------------------------
class OutputDirError(InvalidArgumentError):
    """``--out`` holds a run and neither ``--overwrite`` nor ``--resume`` was given, or
    ``--resume`` does not match the run there."""


class InstructionTooLongError(InvalidArgumentError):
    """An instruction exceeds the console's length limit.

    Attributes:
        length: characters sent.
        limit: the limit (characters).
    """

    def __init__(self, length: int, limit: int) -> None:
        self.length = length
        self.limit = limit
        super().__init__("text", f"instruction of {length} characters exceeds the limit of {limit}")


class TooManySubscribersError(InstructMPCError, RuntimeError):
    """The limit of simultaneous event streams is reached."""


class MissingExtraError(InstructMPCError, ImportError):
    """An optional dependency is not installed: ``MissingExtraError(module, extra)``.

    The message names the extra that brings it (``pip install 'instructmpc[llm]'``); the CLI
    prints it as one line and exits 2.

    Attributes:
        module: the top-level module that failed to import (``"torch"``); also ``.name``.
        extra: the extra of ``instructmpc`` that installs it (``"llm"``).
    """

    def __init__(self, module: str, extra: str) -> None:
        self.module = module
        self.extra = extra
        super().__init__(
            None, f"this needs the `{extra}` extra ({module} is not installed): pip install 'instructmpc[{extra}]'"
        )
        self.name = module

    def __reduce__(self) -> tuple[Any, ...]:
        return (type(self), (self.module, self.extra))


# The validation helpers live in instructmpc.validation (errors.py holds the classes); they are
# re-exported here so `instructmpc.errors` names everything a caller needs to raise or check.
from .validation import check_bool, check_int, check_real, require_extra  # noqa: E402
