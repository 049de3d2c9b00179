"""The operator console: a live web page where a person types instructions for the robot
closed loop and watches the controller use them (``instructmpc console``; docs/console.md).

Importing this package is light: Starlette and uvicorn load only in :func:`create_app` and
:func:`serve` (the ``console`` extra).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from .config import MAX_INSTRUCTION_CHARS, ConsoleConfig
from .driver import ConsoleDriver, InstructionTooLongError
from .server import register, serve

if TYPE_CHECKING:
    from starlette.applications import Starlette

__all__ = [
    "MAX_INSTRUCTION_CHARS",
    "ConsoleConfig",
    "ConsoleDriver",
    "InstructionTooLongError",
    "create_app",
    "register",
    "serve",
]


def create_app(config: ConsoleConfig, driver: ConsoleDriver | None = None) -> Starlette:
    """The console's ASGI app (see :func:`instructmpc.console.app.create_app`)."""
    from .app import create_app as _create

    return _create(config, driver)
