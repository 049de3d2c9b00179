"""Optional dependencies of the tests: skipped when missing on a developer's machine, a failure
under CI, where everything must be installed (a missing package must not silently skip tests).

``pytest.importorskip`` at module level skips a whole file without a word in CI; use
:func:`require` instead (in a test, a fixture, or at module level before the imports that need it).
"""

from __future__ import annotations

import importlib
import os
from types import ModuleType
from typing import NoReturn

import pytest

__all__ = ["in_ci", "require", "unavailable"]


def in_ci() -> bool:
    """Whether ``$CI`` is set to something true (``CI=true``, ``CI=1``); ``""``, ``0``, ``false``
    and ``no`` count as unset."""
    return os.environ.get("CI", "").strip().lower() not in ("", "0", "false", "no")


def unavailable(what: str) -> NoReturn:
    """Something a test needs is missing: fail under CI, skip otherwise (the whole module when
    called at module level)."""
    if in_ci():
        pytest.fail(f"CI must run this test, but {what}", pytrace=False)
    pytest.skip(what, allow_module_level=True)


def require(name: str, hint: str = "") -> ModuleType:
    """Import and return module ``name``; if it cannot be imported, :func:`unavailable`.

    Args:
        name: a module name, e.g. ``"torch"`` or ``"starlette.testclient"``.
        hint: how to install it (added to the message), e.g. ``"make server"``.
    """
    try:
        return importlib.import_module(name)
    except ImportError as exc:
        unavailable(f"{name} cannot be imported ({exc})" + (f"; {hint}" if hint else ""))
