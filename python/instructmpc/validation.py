"""Small validation helpers: an argument checked, or a typed error naming it.

``check_int`` / ``check_real`` / ``check_bool`` replace the hand-written "a positive int, not a
bool" checks; ``require_extra`` imports an optional dependency or raises
:class:`~instructmpc.errors.MissingExtraError` naming the extra that brings it. All are also
exported from :mod:`instructmpc.errors`.
"""

from __future__ import annotations

import numbers
from typing import Any

from .errors import InvalidArgumentError, MissingExtraError, _StructuredError

__all__ = ["check_bool", "check_int", "check_real", "require_extra"]


def require_extra(module: str, extra: str) -> Any:
    """Import ``module`` and return it, or raise :class:`MissingExtraError` naming ``extra``.

    Only a missing ``module`` itself (or its own top-level package) becomes the typed error; a
    broken install that fails deeper keeps its own ``ModuleNotFoundError``.
    """
    import importlib

    try:
        return importlib.import_module(module)
    except ModuleNotFoundError as exc:
        if exc.name is not None and module.split(".")[0] == exc.name.split(".")[0]:
            raise MissingExtraError(module.split(".")[0], extra) from exc
        raise


def check_int(
    argument: str,
    value: object,
    *,
    minimum: int | None = 1,
    maximum: int | None = None,
    allow_none: bool = False,
    error: type[_StructuredError] = InvalidArgumentError,
) -> int | None:
    """``value`` as an ``int`` if it is a whole number (not a ``bool``) in ``[minimum, maximum]``.

    Raises ``error(argument, message)`` otherwise; ``None`` passes only with ``allow_none``.
    numpy integers are accepted (and returned as ``int``).
    """
    if value is None and allow_none:
        return None
    ok = isinstance(value, numbers.Integral) and not isinstance(value, bool)
    if ok:
        v = int(value)  # type: ignore[call-overload]
        ok = (minimum is None or v >= minimum) and (maximum is None or v <= maximum)
    if not ok:
        raise error(argument, f"must be {_range_words('an int', minimum, maximum, allow_none)}, got {value!r}")
    return v


def check_real(
    argument: str,
    value: object,
    *,
    minimum: float | None = None,
    maximum: float | None = None,
    strict_minimum: bool = False,
    error: type[_StructuredError] = InvalidArgumentError,
) -> float:
    """``value`` as a finite ``float`` (an int or float, not a ``bool``) in the given range.

    ``strict_minimum`` makes the lower bound exclusive (``> minimum``). Raises
    ``error(argument, message)`` otherwise (NaN and ±inf included).
    """
    ok = isinstance(value, numbers.Real) and not isinstance(value, bool)
    if ok:
        v = float(value)  # type: ignore[arg-type]
        ok = v == v and v not in (float("inf"), float("-inf"))
        if ok and minimum is not None:
            ok = v > minimum if strict_minimum else v >= minimum
        if ok and maximum is not None:
            ok = v <= maximum
    if not ok:
        low = None if minimum is None else (f"> {minimum}" if strict_minimum else f">= {minimum}")
        high = None if maximum is None else f"<= {maximum}"
        bounds = " and ".join(b for b in (low, high) if b)
        raise error(argument, f"must be a finite number{' ' + bounds if bounds else ''}, got {value!r}")
    return v


def check_bool(argument: str, value: object, *, error: type[_StructuredError] = InvalidArgumentError) -> bool:
    """``value`` if it is a ``bool``; ``error(argument, message)`` otherwise (no truthiness)."""
    if not isinstance(value, bool):
        raise error(argument, f"must be True or False, got {value!r}")
    return value


def _range_words(kind: str, minimum: int | None, maximum: int | None, allow_none: bool) -> str:
    """``'an int >= 1'``, ``'None or an int in 0..65535'``, ... for the messages of :func:`check_int`."""
    if minimum is not None and maximum is not None:
        words = f"{kind} in {minimum}..{maximum}"
    elif minimum is not None:
        words = f"{kind} >= {minimum}"
    elif maximum is not None:
        words = f"{kind} <= {maximum}"
    else:
        words = kind
    return f"None or {words}" if allow_none else words
