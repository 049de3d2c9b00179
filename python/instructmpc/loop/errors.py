"""Typed errors and warnings of the closed loop (:class:`instructmpc.InstructMPC`).

Input errors derive from :class:`ValueError` (through
:class:`instructmpc.l2d.errors.InvalidArgumentError`) and name the offending argument.
"""

from __future__ import annotations

from ..l2d.errors import InvalidArgumentError, L2DError

__all__ = ["LoopError", "LoopInputError", "LoopStateError", "RunDirMismatchError", "TrainingFailedWarning"]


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


class TrainingFailedWarning(RuntimeWarning):
    """A DPO round failed; control went on with the previous adapter and the pairs are kept."""
