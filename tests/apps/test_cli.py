"""The command line as a user runs it (a subprocess): typed input errors are one line on
stderr naming the argument, with exit status 2 and no traceback; other errors keep theirs."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from instructmpc.cli import _input_error
from instructmpc.errors import SolverError
from instructmpc.l2d.errors import InvalidArgumentError, ModelLoadError, ScenarioError
from tests.helpers.deps import require


def _run(args: list[str], cwd: Path, timeout: float = 300) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "instructmpc", *args],
        cwd=cwd,
        check=False,  # the exit status is what the tests check
        capture_output=True,
        text=True,
        timeout=timeout,
        stdin=subprocess.DEVNULL,
    )


def _assert_one_line_error(proc: subprocess.CompletedProcess[str], command: str, argument: str) -> str:
    assert proc.returncode == 2, proc.stderr
    assert "Traceback" not in proc.stderr, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1, proc.stderr
    head = f"instructmpc {command}: error: {argument}: "
    assert lines[0].startswith(head), lines[0]
    return lines[0][len(head) :]


def test_config_validation_error_is_one_line_naming_the_option(tmp_path: Path) -> None:
    proc = _run(["regret", "--episodes", "-1", "--out", str(tmp_path / "out")], tmp_path)
    message = _assert_one_line_error(proc, "regret", "--episodes")
    assert "-1" in message
    assert not (tmp_path / "out").exists()  # nothing ran
    proc = _run(["regret", "--fixed-k", "0", "--out", str(tmp_path / "out")], tmp_path)
    _assert_one_line_error(proc, "regret", "--fixed-k")


@pytest.mark.parametrize(
    ("option", "value"), [("--episodes", "-1"), ("--episodes", "0"), ("--seed", "-1"), ("--max-horizon", "-3")]
)
def test_costs_bad_option_is_one_line(tmp_path: Path, option: str, value: str) -> None:
    proc = _run(["costs", option, value, "--out", str(tmp_path / "c.csv")], tmp_path)
    assert value in _assert_one_line_error(proc, "costs", option)
    assert proc.stdout == "" and not (tmp_path / "c.csv").exists()  # rejected before any work


def test_experiment_config_error_and_missing_model_path(tmp_path: Path) -> None:
    require("torch")
    proc = _run(["robot", "--episodes", "-1", "--out", str(tmp_path / "out")], tmp_path)
    assert "-1" in _assert_one_line_error(proc, "robot", "--episodes")
    missing = tmp_path / "no-such-model"
    proc = _run(
        ["robot", "--quick", "--no-progress", "--model", str(missing), "--out", str(tmp_path / "out2")],
        tmp_path,
    )
    message = _assert_one_line_error(proc, "robot", "--model")
    assert str(missing) in message


def test_a_good_command_exits_zero(tmp_path: Path) -> None:
    """``costs`` prints its table; every cost is at least the offline optimum J* (ratio >= 1)."""
    proc = _run(["costs", "--episodes", "2", "--max-horizon", "2", "--out", str(tmp_path / "c.csv")], tmp_path)
    assert proc.returncode == 0, proc.stderr
    rows = [line for line in proc.stdout.splitlines() if line.startswith(("classic", "perfect", "offline"))]
    assert len(rows) == 4  # classic, k = 1, 2, offline optimum
    ratios = [float(line.split()[-1]) for line in rows]
    assert all(r >= 1 - 1e-9 for r in ratios) and ratios[-1] == 1.0
    assert (tmp_path / "c.csv").exists()


def test_which_errors_count_as_input_errors() -> None:
    """Input errors of the package become (argument, message); anything else keeps its traceback."""
    assert _input_error(InvalidArgumentError("days", "must lie in [1, 995], got 0")) == (
        "days",
        "must lie in [1, 995], got 0",
    )
    assert _input_error(ScenarioError("names", "must be unique")) == ("names", "must be unique")
    argument, message = _input_error(ModelLoadError("/m", "no such file or directory")) or (None, "")
    assert argument == "model" and "/m" in message
    assert _input_error(ValueError("days: a bug, not a user error")) is None  # not the package's
    assert _input_error(SolverError("solver failed")) is None  # a runtime failure, not input
    assert _input_error(KeyError("x")) is None
