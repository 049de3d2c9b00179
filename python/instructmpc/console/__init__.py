"""The operator console: a live web page where a person types instructions for the robot
closed loop and watches the controller use them (``instructmpc console``; docs/console.md).

Rooms: ``config`` (settings, default run directory), ``apps`` / ``robot_app`` (the plant behind
a protocol), ``simulation`` (the plant and its classic shadow), ``history`` (instructions),
``snapshots`` (the live state and its JSON), ``persistence`` (``console.json``), ``driver`` (the
thread), ``broadcast`` (event fan-out), ``app`` (the Starlette app), ``server`` (the CLI).

Importing this package is light: Starlette and uvicorn load only in :func:`create_app` and
:func:`serve` (the ``console`` extra).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from ..errors import InstructionTooLongError
from .config import MAX_INSTRUCTION_CHARS, ConsoleConfig, default_run_dir
from .driver import ConsoleDriver
from .server import register, serve

if TYPE_CHECKING:
    from starlette.applications import Starlette

__all__ = [
    "MAX_INSTRUCTION_CHARS",
    "ConsoleConfig",
    "ConsoleDriver",
    "InstructionTooLongError",
    "create_app",
    "default_run_dir",
    "register",
    "serve",
]


def create_app(config: ConsoleConfig, driver: ConsoleDriver | None = None) -> Starlette:
    """The console's ASGI app (see :func:`instructmpc.console.app.create_app`)."""
    from .app import create_app as _create

    return _create(config, driver)
