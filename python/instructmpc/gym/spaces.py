"""The spaces the two environments share: the context as text, and the checked action.

- :func:`context_space`: ``gymnasium.spaces.Text(max_length=2000, min_length=0, charset=...)``
  whose charset (:func:`context_charset`) is the space plus every assigned Unicode letter, mark,
  number, punctuation and symbol (categories L, M, N, P, S: 144,516 characters in Python 3.11's
  Unicode 14), so any text a generator or a person writes fits once :func:`clean_context` has
  made it what the language model reads anyway.
- :func:`clean_context`: the L2D's own :func:`~instructmpc.l2d.core.sanitize_context` (control
  and format characters become spaces, whitespace runs collapse to one space, at most 2,000
  characters), then any character still outside the charset (an unassigned code point) becomes
  U+FFFD. Every generator text of both applications is unchanged by it (``tests/apps/test_gym.py``).
- :func:`check_action`: an action as a float64 vector of the space's shape; a finite action
  outside the bounds is clipped to them (reported), anything else raises a typed error.
"""

from __future__ import annotations

import copy
import functools
import sys
import unicodedata
from typing import Any

import numpy as np
from gymnasium import spaces
from numpy.typing import NDArray

from ..errors import InvalidArgumentError, NonFiniteError, ShapeError
from ..l2d.core import sanitize_context

__all__ = ["MAX_CONTEXT_CHARS", "check_action", "clean_context", "context_charset", "context_space"]

#: Longest context (characters): the L2D's own cut (``sanitize_context``'s default).
MAX_CONTEXT_CHARS = 2000
_REPLACEMENT = "\ufffd"


@functools.cache
def context_charset() -> frozenset[str]:
    """The space character and every code point of Unicode category L, M, N, P or S."""
    return frozenset(
        c for c in map(chr, range(sys.maxunicode + 1)) if unicodedata.category(c)[0] in "LMNPS"
    ) | frozenset(" ")


@functools.cache
def _template() -> spaces.Text:
    # Text() sorts the charset and indexes every character (about 0.6 s for 144k characters):
    # built once per process, each environment gets a shallow copy with its own generator.
    return spaces.Text(MAX_CONTEXT_CHARS, min_length=0, charset=context_charset())


def context_space() -> spaces.Text:
    """A fresh ``Text(max_length=2000, min_length=0)`` over :func:`context_charset` (its own RNG;
    the read-only character tables are shared between copies)."""
    space = copy.copy(_template())
    space._np_random = None  # type: ignore[assignment]  # unseeded: Space.np_random makes one on use
    return space


def clean_context(text: object, argument: str = "context") -> str:
    """``text`` as the language model will read it, inside :func:`context_space`.

    Raises:
        InvalidArgumentError: ``text`` is not a ``str``.
    """
    if not isinstance(text, str):
        raise InvalidArgumentError(argument, f"must be a str, got {type(text).__name__}")
    cleaned = sanitize_context(text, MAX_CONTEXT_CHARS)
    charset = context_charset()
    if all(c in charset for c in cleaned):
        return cleaned
    return "".join(c if c in charset else _REPLACEMENT for c in cleaned)


def check_action(action: Any, space: spaces.Box) -> tuple[NDArray[np.float64], bool]:
    """``(action as a float64 array of space.shape, clipped)``.

    A finite action outside ``[space.low, space.high]`` is clipped to the bounds and ``clipped``
    is ``True`` (Gymnasium leaves out-of-space actions to the environment; this one documents
    clipping, as ``gymnasium.wrappers.ClipAction`` would do).

    Raises:
        InvalidArgumentError: not real numbers (a string, ``None``, a dict, complex numbers...).
        ShapeError: not of ``space.shape`` (no broadcasting: a scalar is not a vector).
        NonFiniteError: NaN or infinity (``index``: the first one, flat).
    """
    try:
        raw = np.asarray(action)
    except (TypeError, ValueError) as exc:  # ragged nested sequences
        raise InvalidArgumentError("action", f"expected {space.shape} numbers, got {action!r}") from exc
    if raw.dtype.kind not in "biuf":  # strings, None, dicts, complex numbers: no silent conversion
        raise InvalidArgumentError("action", f"expected {space.shape} real numbers, got {action!r}")
    a = np.array(raw, dtype=np.float64)  # a copy: the caller's array is never kept
    if a.shape != space.shape:
        raise ShapeError("action", f"expected shape {space.shape}, got {a.shape}")
    bad = np.flatnonzero(~np.isfinite(a))
    if bad.size:
        raise NonFiniteError("action", f"entry {int(bad[0])} is {a.flat[bad[0]]}", int(bad[0]))
    low, high = space.low, space.high
    clipped = bool(np.any(a < low) or np.any(a > high))
    if clipped:
        np.clip(a, low, high, out=a)
    return a, clipped
