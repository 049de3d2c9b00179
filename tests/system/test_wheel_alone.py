"""The wheel installed alone (numpy its only dependency): what needs an extra says so in one line.

The wheel is the one ``make build`` wrote into ``dist/`` (or ``$INSTRUCTMPC_WHEEL``); nothing is
built here. Outside CI a missing wheel skips the test; under ``CI`` it fails. The venv is fresh
and sees no other site-packages. numpy comes offline: a numpy wheel from a local wheelhouse
(``$INSTRUCTMPC_WHEELHOUSE``, the project's wheel cache, pip's cache) if one is there, otherwise
this interpreter's own numpy, linked into the venv by a ``.pth`` file (numpy and nothing else,
so the venv has exactly the wheel's dependencies; the test checks that torch & co. are absent).
"""

from __future__ import annotations

import os
import subprocess
import sys
import venv
from pathlib import Path

import pytest

pytestmark = pytest.mark.wheel

ROOT = Path(__file__).resolve().parents[2]
# what the extras bring: none of it may be importable in the venv
EXTRA_MODULES = ("torch", "transformers", "pandas", "pvlib", "matplotlib", "starlette", "uvicorn", "llama_cpp")


def _in_ci() -> bool:
    return os.environ.get("CI", "").strip().lower() not in ("", "0", "false", "no")


def _wheel() -> Path:
    given = os.environ.get("INSTRUCTMPC_WHEEL")
    built = sorted((ROOT / "dist").glob("instructmpc-*.whl"), key=lambda p: p.stat().st_mtime)
    found = [Path(given)] if given else built
    if not found or not found[-1].is_file():
        what = f"no wheel at $INSTRUCTMPC_WHEEL={given}" if given else f"no instructmpc wheel in {ROOT / 'dist'}"
        if _in_ci():
            pytest.fail(f"CI must run this test, but there is {what} (make build writes it)", pytrace=False)
        pytest.skip(f"{what}: `make build` writes it (this test builds nothing)")
    return found[-1]


def _env() -> dict[str, str]:
    """This environment without what would let the venv see other packages."""
    drop = ("PYTHONPATH", "PYTHONHOME", "VIRTUAL_ENV", "PYTHONSTARTUP")
    env = {k: v for k, v in os.environ.items() if k not in drop and not k.startswith("PIP_")}
    return {**env, "PYTHONNOUSERSITE": "1", "PIP_DISABLE_PIP_VERSION_CHECK": "1", "PYTHONWARNINGS": "ignore"}


def _numpy_wheel_dirs() -> list[Path]:
    """Folders that may hold a numpy wheel, offline."""
    dirs = [Path(p) for p in os.environ.get("INSTRUCTMPC_WHEELHOUSE", "").split(os.pathsep) if p]
    dirs.append(Path.home() / ".cache" / "instructmpc" / "wheels")
    pip_cache = subprocess.run(
        [sys.executable, "-m", "pip", "cache", "dir"], capture_output=True, text=True, check=False
    ).stdout.strip()
    if pip_cache:
        dirs.append(Path(pip_cache) / "wheels")
    return sorted({w.parent for d in dirs if d.is_dir() for w in d.rglob("numpy-*.whl")})


def _install_numpy(py: Path, env_dir: Path, env: dict[str, str]) -> str:
    """numpy into the venv, offline; returns how."""
    for d in _numpy_wheel_dirs():
        r = subprocess.run(
            [str(py), "-m", "pip", "install", "-q", "--no-index", "--find-links", str(d), "numpy>=1.24,<3"],
            env=env,
            capture_output=True,
            text=True,
            check=False,
        )
        if r.returncode == 0:
            return f"wheel from {d}"
    import numpy

    src = Path(numpy.__file__).resolve().parent.parent
    linked = env_dir.parent / "numpy-only"
    linked.mkdir()
    names = [n for n in os.listdir(src) if n in ("numpy", "numpy.libs") or n.startswith(f"numpy-{numpy.__version__}.")]
    assert any(n.endswith(".dist-info") for n in names), names  # pip must see it installed
    for name in names:
        (linked / name).symlink_to(src / name)
    site = subprocess.run(
        [str(py), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
        env=env,
        capture_output=True,
        text=True,
        check=True,
    ).stdout.strip()
    (Path(site) / "numpy_only.pth").write_text(f"{linked}\n")
    return f"numpy {numpy.__version__} of {sys.executable}, linked"


@pytest.fixture(scope="module")
def wheel_venv(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict[str, str]]:
    wheel = _wheel()
    base = tmp_path_factory.mktemp("wheel-alone")
    env_dir = base / "venv"
    venv.EnvBuilder(with_pip=True, system_site_packages=False).create(env_dir)
    py = env_dir / "bin" / "python"
    env = _env()
    how = _install_numpy(py, env_dir, env)
    # no index and the wheel's declared dependencies: an install that needed more than numpy fails
    r = subprocess.run(
        [str(py), "-m", "pip", "install", "-q", "--no-index", str(wheel)],
        env=env,
        capture_output=True,
        text=True,
        check=False,
    )
    assert r.returncode == 0, f"{wheel.name} with numpy ({how}) only: {r.stdout}{r.stderr}"
    absent = subprocess.run(
        [str(py), "-c", f"import importlib.util as u; print([m for m in {EXTRA_MODULES!r} if u.find_spec(m)])"],
        env=env,
        capture_output=True,
        text=True,
        check=True,
        cwd=base,
    ).stdout.strip()
    assert absent == "[]", f"the venv sees packages of an extra: {absent}"
    return env_dir, env


def test_robot_quick_without_the_llm_extra_is_one_line_and_exit_2(
    wheel_venv: tuple[Path, dict[str, str]], tmp_path: Path
) -> None:
    env_dir, env = wheel_venv
    out = tmp_path / "out"
    r = subprocess.run(
        [str(env_dir / "bin" / "instructmpc"), "robot", "--quick", "--out", str(out)],
        env=env,
        capture_output=True,
        text=True,
        cwd=tmp_path,
        timeout=120,
        check=False,
    )
    assert r.returncode == 2, r.stdout + r.stderr
    assert r.stdout == ""
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in r.stderr, r.stderr
    assert lines[0].startswith("instructmpc robot: error: ") and "`llm` extra" in lines[0], lines[0]
    assert "pip install 'instructmpc[llm]'" in lines[0]
    assert not out.exists()  # stopped before writing anything


def test_the_l2d_without_the_llm_extra_raises_the_typed_import_error(
    wheel_venv: tuple[Path, dict[str, str]], tmp_path: Path
) -> None:
    env_dir, env = wheel_venv
    code = """
import numpy as np
import instructmpc as im
from instructmpc.errors import InstructMPCError, MissingExtraError
try:
    im.LanguageToDistribution({"calm": np.zeros((3, 2)), "gust": np.ones((3, 2))}, "Forecast of the wind")
except ImportError as exc:
    assert type(exc) is MissingExtraError and isinstance(exc, InstructMPCError), type(exc).__mro__
    print(exc.extra, exc.name, exc)
else:
    raise SystemExit("no error without torch")
"""
    r = subprocess.run(
        [str(env_dir / "bin" / "python"), "-c", code],
        env=env,
        capture_output=True,
        text=True,
        cwd=tmp_path,
        check=False,
    )
    assert r.returncode == 0, r.stdout + r.stderr
    extra, name, message = r.stdout.strip().split(" ", 2)
    assert (extra, name) == ("llm", "torch")
    assert message == "this needs the `llm` extra (torch is not installed): pip install 'instructmpc[llm]'"
