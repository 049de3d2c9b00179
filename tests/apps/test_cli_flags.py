"""Command-line spellings shared by the commands, and the one-line stop when an extra is missing.

A missing package is simulated in this process with ``sys.modules[name] = None`` (what Python
does for an import that must fail); ``tests/system/test_wheel_alone.py`` checks the same with
the real wheel in an empty venv.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import pytest

from instructmpc.cli import build_parser, main
from tests.helpers.deps import require


def _commands() -> dict[str, argparse.ArgumentParser]:
    for action in build_parser()._actions:
        if isinstance(action, argparse._SubParsersAction):
            return dict(action.choices)
    raise AssertionError("no subcommands")


@pytest.mark.parametrize("command", ["robot", "energy"])
@pytest.mark.parametrize("flag", ["--quiet", "--no-progress"])
def test_quiet_and_its_old_spelling_parse_to_one_option(command: str, flag: str) -> None:
    parser = build_parser()
    assert parser.parse_args([command, flag]).quiet is True
    assert parser.parse_args([command]).quiet is False


def test_every_command_spells_it_quiet_and_hides_the_alias() -> None:
    for name, p in _commands().items():
        flags = p._option_string_actions
        if "--no-progress" in flags or "--quiet" in flags:
            assert flags["--quiet"].dest == flags["--no-progress"].dest == "quiet", name
            assert flags["--no-progress"].help == argparse.SUPPRESS, name
            text = p.format_help()
            assert "--quiet" in text and "--no-progress" not in text, name
    assert {"robot", "energy"} <= {n for n, p in _commands().items() if "--quiet" in p._option_string_actions}


ENERGY = ("pandas", "pyarrow", "pvlib", "pvanalytics")


@pytest.mark.parametrize(
    ("argv", "module", "extra", "checked_before"),
    [
        (["robot", "--quick"], "torch", "llm", ()),
        (["energy", "--days", "2"], "pandas", "energy", ()),
        (["energy", "--days", "2"], "matplotlib", "plots", ENERGY),
        (["energy", "--days", "2"], "torch", "llm", (*ENERGY, "matplotlib")),
        (["console", "--port", "0"], "uvicorn", "console", ("starlette",)),
        (["console", "--port", "0"], "torch", "llm", ("starlette", "uvicorn")),
    ],
)
def test_a_missing_extra_is_one_line_naming_it_and_exit_2(
    argv: list[str],
    module: str,
    extra: str,
    checked_before: tuple[str, ...],
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str],
) -> None:
    for name in checked_before:  # the command checks these first: they must be there
        require(name)
    monkeypatch.setitem(sys.modules, module, None)  # `import module` now fails as if not installed
    out = tmp_path / "out"
    args = [*argv, "--out", str(out)] if argv[0] != "console" else [*argv, "--run-dir", str(out)]
    assert main(args) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0, err
    assert err == (
        f"instructmpc {argv[0]}: error: this needs the `{extra}` extra ({module} is not installed): "
        f"pip install 'instructmpc[{extra}]'"
    )
    assert not out.exists()  # stopped before writing anything


def test_energy_without_the_language_model_needs_no_llm_extra(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    require("pvlib")
    monkeypatch.setitem(sys.modules, "torch", None)
    assert main(["energy", "--days", "2", "--no-lm", "--quiet", "--out", str(tmp_path / "out")]) == 0
    assert "classic" in capsys.readouterr().out
