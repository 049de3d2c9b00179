"""Packaging: the public names, the stubs match the extension, `import instructmpc` is fast and
pulls in no torch (the wheel itself: tests/system/test_wheel.py)."""

from __future__ import annotations

import subprocess
import sys
from collections.abc import Callable

import numpy as np
import pytest

import instructmpc as im
from tests.helpers.paths import ROOT


def test_public_names_exist() -> None:
    for name in im.__all__:
        assert getattr(im, name) is not None, name


@pytest.mark.parametrize(
    ("call", "cls", "argument"),
    [
        (lambda: im.perfect_predictions(np.zeros(5), 2), im.ShapeError, "w"),
        (lambda: im.perfect_predictions(np.zeros((5, 2)), 0), im.InvalidHorizonError, "horizon"),
        (lambda: im.perfect_predictions(np.zeros((5, 2)), 2.5), im.InvalidHorizonError, "horizon"),
        (lambda: im.perfect_predictions(np.zeros((5, 2)), float("nan")), im.InvalidHorizonError, "horizon"),
        (lambda: im.zero_predictions(5, -1, 2), im.InvalidHorizonError, "horizon"),
        (lambda: im.zero_predictions(5, 1.5, 2), im.InvalidHorizonError, "horizon"),
    ],
)
def test_prediction_helpers_raise_structured_errors(call: Callable[[], object], cls: type, argument: str) -> None:
    """The Python helpers follow the package's constructor convention: ``.argument`` names the
    input and ``str()`` is ``"<argument>: <message>"``, as for the Rust core's errors."""
    with pytest.raises(cls) as info:
        call()
    err = info.value
    assert isinstance(err, ValueError) and isinstance(err, im.MpcError)
    assert err.argument == argument, str(err)
    assert str(err) == f"{argument}: {err.message}" and not err.message.startswith(f"{argument}:")


def test_horizon_error_value_matches_the_rust_core() -> None:
    """``InvalidHorizonError.value`` is set as the core sets it for ``LqMpc(horizon=0)``."""
    with pytest.raises(im.InvalidHorizonError) as core:
        im.LqMpc(np.eye(1), np.eye(1), np.eye(1), np.eye(1), horizon=0)
    with pytest.raises(im.InvalidHorizonError) as helper:
        im.perfect_predictions(np.zeros((3, 1)), 0)
    assert core.value.value == helper.value.value == 0
    assert core.value.argument == helper.value.argument == "horizon"


def test_import_is_light() -> None:
    heavy = ("torch", "transformers", "trl", "peft", "scipy", "cvxpy")
    code = f"import sys, instructmpc; print([m for m in {heavy!r} if m in sys.modules])"
    out = subprocess.run([sys.executable, "-c", code], check=True, capture_output=True, text=True).stdout.strip()
    assert out == "[]"


def test_stubs_match_extension() -> None:
    out = subprocess.run(
        [sys.executable, "-m", "mypy.stubtest", "instructmpc._core", "--ignore-missing-stub"],
        check=False,  # a mismatch is reported below with stubtest's own output
        capture_output=True,
        text=True,
        cwd=ROOT / "tests",  # so the installed package, not the source tree, is checked
    )
    assert out.returncode == 0, out.stdout + out.stderr
