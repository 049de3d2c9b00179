"""``instructmpc serve-model`` stops its llama-cpp-python child when it is stopped itself.

A service manager or ``kill`` sends SIGTERM to the command's pid only; before the fix the child
server kept running and holding the port after the command exited. The server tests start the
real command on a free loopback port with the bundled GGUF; the others run
:func:`~instructmpc.serve_model.run_foreground` on a small Python child.
"""

from __future__ import annotations

import contextlib
import errno
import http.client
import importlib.util
import os
import re
import signal
import socket
import subprocess
import sys
import textwrap
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from instructmpc.serve_model import free_port


def _in_ci() -> bool:
    return os.environ.get("CI", "").strip().lower() not in ("", "0", "false", "no")


def _need_llama_cpp() -> None:
    if importlib.util.find_spec("llama_cpp") is None:
        if _in_ci():
            pytest.fail("CI must run this test, but llama_cpp is not installed (make server)", pytrace=False)
        pytest.skip("llama-cpp-python is not installed (make server)")


def _alive(pid: int) -> bool:
    """Whether ``pid`` runs (a zombie nobody reaped counts as gone: it holds no port)."""
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except (FileNotFoundError, ProcessLookupError, IndexError):
        return False
    return state != "Z"


def _listening(port: int) -> bool:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)  # TIME_WAIT of old requests is no listener
        try:
            s.bind(("127.0.0.1", port))
        except OSError as exc:
            if exc.errno == errno.EADDRINUSE:
                return True
            raise
    return False


def _answers(port: int) -> bool:
    conn = http.client.HTTPConnection("127.0.0.1", port, timeout=2.0)
    try:
        conn.request("GET", "/v1/models")
        return conn.getresponse().status == 200
    except OSError:
        return False
    finally:
        conn.close()


def _wait(predicate: object, timeout: float, what: str) -> None:
    deadline = time.monotonic() + timeout
    while not predicate():  # type: ignore[operator]
        if time.monotonic() > deadline:
            raise AssertionError(f"{what} within {timeout:g} s")
        time.sleep(0.2)


def _env() -> dict[str, str]:
    # the child imports the same instructmpc as the tests (the installed wheel, or PYTHONPATH's)
    return dict(os.environ)


@contextlib.contextmanager
def _serve_model(tmp_path: Path) -> Iterator[tuple[subprocess.Popen[bytes], int, int]]:
    """``python -m instructmpc serve-model`` on a free port, answering: (command, its server's
    pid, port). Whatever the test does, nothing it started is left running."""
    port = free_port()
    log = tmp_path / "serve-model.log"
    with open(log, "wb") as out:
        cmd = [sys.executable, "-m", "instructmpc", "serve-model", "--port", str(port), "--threads", "1"]
        parent = subprocess.Popen(cmd, stdout=out, stderr=subprocess.STDOUT, env=_env(), cwd=tmp_path)
    child: int | None = None
    try:

        def banner() -> bool:
            nonlocal child
            found = re.search(r"server pid (\d+)", log.read_text(errors="replace"))
            if parent.poll() is not None:
                raise AssertionError(f"serve-model exited with {parent.returncode}: {log.read_text()[-2000:]}")
            child = int(found.group(1)) if found else None
            return child is not None

        _wait(banner, 60, "no banner with the server's pid")
        _wait(lambda: _answers(port) or parent.poll() is not None, 180, "the server did not answer")
        assert parent.poll() is None, log.read_text()[-2000:]
        assert child is not None and _alive(child)
        yield parent, child, port
    finally:
        for pid in (parent.pid, child):
            if pid is not None and _alive(pid):
                with contextlib.suppress(ProcessLookupError):
                    os.kill(pid, signal.SIGKILL)
        parent.wait(10)


@pytest.mark.server
@pytest.mark.parametrize(("signum", "code"), [(signal.SIGTERM, 143), (signal.SIGINT, 130)])
def test_stopping_serve_model_stops_its_server(tmp_path: Path, signum: int, code: int) -> None:
    _need_llama_cpp()
    with _serve_model(tmp_path) as (parent, child, port):
        parent.send_signal(signum)  # to the command's pid only, as `kill` or systemd's main-pid stop
        assert parent.wait(30) == code
        assert not _alive(child), "the llama-cpp-python server outlived serve-model"
        assert not _listening(port) and not _answers(port)
        assert "killing it" not in (tmp_path / "serve-model.log").read_text()  # it stopped in time


@pytest.mark.server
def test_killed_serve_model_takes_its_server_along(tmp_path: Path) -> None:
    """SIGKILL cannot be forwarded: the kernel's parent-death signal stops the server."""
    _need_llama_cpp()
    with _serve_model(tmp_path) as (parent, child, port):
        parent.kill()
        assert parent.wait(10) == -signal.SIGKILL
        _wait(lambda: not _alive(child), 30, "the orphaned server did not stop")
        _wait(lambda: not _listening(port), 10, "the port stayed taken")


# -- run_foreground on small children (no server) ---------------------------------------------
def _script(body: str) -> list[str]:
    return [sys.executable, "-c", textwrap.dedent(body)]


def test_child_exit_codes_pass_through() -> None:
    from instructmpc.serve_model import run_foreground

    assert run_foreground(_script("raise SystemExit(3)")) == 3
    assert run_foreground(_script("import os, signal; os.kill(os.getpid(), signal.SIGTERM)")) == 143


def test_a_child_that_ignores_sigterm_is_killed_after_the_timeout(tmp_path: Path) -> None:
    """The command under SIGTERM forwards it; a child that ignores it is SIGKILLed after
    ``--stop-timeout``, and the command still exits 143."""
    ready = tmp_path / "ready"
    pid_file = tmp_path / "pid"
    child = f"""
        import os, signal, time
        signal.signal(signal.SIGTERM, signal.SIG_IGN)
        open({str(pid_file)!r}, "w").write(str(os.getpid()))
        open({str(ready)!r}, "w").close()
        time.sleep(120)
    """
    runner = f"""
        import sys
        from instructmpc.serve_model import run_foreground
        sys.exit(run_foreground({_script(child)!r}, banner="test", stop_timeout=1.0))
    """
    proc = subprocess.Popen(_script(runner), env=_env(), stderr=subprocess.PIPE)
    try:
        _wait(ready.exists, 30, "the child did not start")
        t0 = time.monotonic()
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(20) == 143
        assert 0.9 < time.monotonic() - t0 < 10
        assert not _alive(int(pid_file.read_text()))
        assert proc.stderr is not None
        err = proc.stderr.read().decode()
        assert "server pid" in err and "did not stop within 1 s: killing it" in err
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        if pid_file.exists() and _alive(int(pid_file.read_text())):
            os.kill(int(pid_file.read_text()), signal.SIGKILL)


def test_stop_timeout_is_validated(capsys: pytest.CaptureFixture[str]) -> None:
    from instructmpc.cli import main
    from instructmpc.errors import InvalidArgumentError
    from instructmpc.serve_model import run_foreground

    assert main(["serve-model", "--stop-timeout", "-1"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("instructmpc serve-model: error: --stop-timeout: must be a finite number >= 0")
    assert "\n" not in err

    with pytest.raises(InvalidArgumentError, match="stop_timeout"):
        run_foreground(["true"], stop_timeout=-1.0)
