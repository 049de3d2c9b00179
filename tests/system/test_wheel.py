"""The abi3 wheel (the one in dist/, else built with maturin) installs into a fresh venv and works."""

from __future__ import annotations

import os
import subprocess
import sys
import venv
from pathlib import Path

import pytest

from tests.helpers.paths import ROOT

pytestmark = [pytest.mark.wheel, pytest.mark.slow]  # maturin builds the wheel when dist/ has none (minutes)


def _wheel(tmp_path: Path) -> Path:
    built = sorted((ROOT / "dist").glob("instructmpc-*-abi3-*.whl"))
    if built:
        return built[-1]
    subprocess.run(
        [sys.executable, "-m", "maturin", "build", "--release", "--quiet", "--out", str(tmp_path / "dist")],
        cwd=ROOT,
        check=True,
    )
    return sorted((tmp_path / "dist").glob("instructmpc-*.whl"))[-1]


def test_wheel_installs_into_fresh_venv(tmp_path: Path) -> None:
    wheel = _wheel(tmp_path)
    assert "abi3" in wheel.name
    env_dir = tmp_path / "venv"
    venv.EnvBuilder(with_pip=True).create(env_dir)
    py = env_dir / "bin" / "python"
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "VIRTUAL_ENV")}
    subprocess.run([str(py), "-m", "pip", "install", "-q", str(wheel)], check=True, env=env)
    code = (
        "import numpy as np, instructmpc as im;"
        "P = im.solve_dare(np.eye(1), np.eye(1), np.eye(1), np.eye(1));"
        "assert abs(P[0,0] - (1 + 5 ** 0.5) / 2) < 1e-12, P;"
        "print(im.__file__)"
    )
    out = subprocess.run(
        [str(py), "-c", code], check=True, capture_output=True, text=True, env=env, cwd=tmp_path
    ).stdout
    assert str(env_dir) in out
