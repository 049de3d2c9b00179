"""Command line: ``instructmpc <command>`` (also ``python -m instructmpc``).

Commands: ``costs`` (the control core's cost table on the robot plant), and, from
``instructmpc.experiments``, ``robot``, ``energy``, ``regret`` and ``robustness``. Each experiment module
exposes ``register(subparsers)``, which adds its parser and sets ``func``; heavy imports
happen inside the commands, so ``--help`` is instant.
"""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Sequence

from .experiments import costs

__all__ = ["build_parser", "main"]

_EXPERIMENTS = ("robot", "energy", "theory", "robustness", "reading")


def build_parser() -> argparse.ArgumentParser:
    """The parser with every available subcommand."""
    from . import __version__

    parser = argparse.ArgumentParser(prog="instructmpc", description="InstructMPC experiments and tools.")
    parser.add_argument("--version", action="version", version=f"instructmpc {__version__}")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    costs.register(sub)
    for name in _EXPERIMENTS:
        module_name = f"instructmpc.experiments.{name}"
        try:
            module = importlib.import_module(module_name)
        except ModuleNotFoundError as err:
            if err.name != module_name:  # a real missing dependency, not an absent experiment
                raise
            continue
        module.register(sub)
    importlib.import_module("instructmpc.console").register(sub)  # the live operator console
    importlib.import_module("instructmpc.serve_model").register(sub)  # llama-cpp-python's server
    return parser


def _input_error(err: BaseException) -> tuple[str | None, str] | None:
    """``(argument, message)`` if ``err`` is a user-input error of this package, else ``None``.

    Input errors are the package's ``ValueError`` subclasses (one root,
    :class:`~instructmpc.errors.InstructMPCError`), which carry the offending argument in
    ``.argument`` and what is wrong in ``.message``, and :class:`ModelLoadError` (a model path
    that cannot be loaded) and :class:`MissingExtraError` (an optional dependency not installed:
    the message names the extra). Anything else is a bug or an environment failure and keeps its
    traceback.
    """
    from .errors import InstructMPCError, MissingExtraError, ModelLoadError

    if isinstance(err, ModelLoadError):
        return "model", str(err)
    if isinstance(err, MissingExtraError):
        return None, str(err)
    if not (isinstance(err, ValueError) and isinstance(err, InstructMPCError)):
        return None
    return err.argument or None, err.message or str(err)


def _option_name(parser: argparse.ArgumentParser, argument: str) -> str:
    """``--days`` if the command has that option for ``argument`` (``days``), else ``argument``."""
    flag = "--" + argument.replace("_", "-")
    return flag if flag in parser._option_string_actions else argument


def main(argv: Sequence[str] | None = None) -> int:
    """Runs one command; returns the process exit code.

    A user-input error of the package (see :func:`_input_error`) is printed as one line,
    ``instructmpc <command>: error: <argument>: <message>`` on stderr, and gives exit code 2,
    like argparse's own usage errors; other exceptions propagate with their traceback.
    """
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        result = args.func(args)
    except Exception as err:
        found = _input_error(err)
        if found is None:
            raise
        argument, message = found
        command_parser = _command_parsers(parser).get(args.command, parser)
        where = f"{_option_name(command_parser, argument)}: " if argument else ""
        print(f"{command_parser.prog}: error: {where}{' '.join(message.split())}", file=sys.stderr)
        return 2
    return int(result) if isinstance(result, int) else 0


def _command_parsers(parser: argparse.ArgumentParser) -> dict[str, argparse.ArgumentParser]:
    """The subcommands' parsers by name."""
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            return dict(action.choices)
    return {}


if __name__ == "__main__":
    sys.exit(main())
