"""Command line: ``instructmpc <command>`` (also ``python -m instructmpc``).

Commands: ``costs`` (the control core's cost table on the robot plant), and, from
``instructmpc.experiments``, ``robot``, ``energy`` and ``regret``. Each experiment module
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

_EXPERIMENTS = ("robot", "energy", "theory")


def build_parser() -> argparse.ArgumentParser:
    """The parser with every available subcommand."""
    parser = argparse.ArgumentParser(prog="instructmpc", description="InstructMPC experiments and tools.")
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
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Runs one command; returns the process exit code."""
    args = build_parser().parse_args(argv)
    result = args.func(args)
    return int(result) if isinstance(result, int) else 0


if __name__ == "__main__":
    sys.exit(main())
