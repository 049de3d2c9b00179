"""Run a server in the foreground of ``instructmpc serve-model``: its own session, the stop
signals (SIGTERM, SIGINT, SIGHUP) forwarded to it, a bounded wait, then a kill, so that stopping
the command never leaves the server holding its port."""

from __future__ import annotations

import contextlib
import os
import signal
import subprocess
import sys
import time
from collections.abc import Callable

__all__ = ["quote_arg", "run_foreground"]

_STOP_SIGNALS = (signal.SIGTERM, signal.SIGINT, signal.SIGHUP)


def run_foreground(cmd: list[str], *, banner: str = "", stop_timeout: float = 10.0) -> int:
    """Run ``cmd`` (the server) as a child until it exits or this process is told to stop.

    SIGTERM, SIGINT and SIGHUP sent to this process are forwarded to the child's process group
    (its own session); the child then has ``stop_timeout`` seconds to exit before it is killed
    (SIGKILL). On Linux the child also gets SIGTERM if this process dies without a chance to
    forward anything (SIGKILL, a crash), so the server never outlives its command and keeps the
    port. ``banner`` (with the child's pid appended) is printed to stderr once it runs.

    Call it from the main thread of a process without other threads (it installs signal
    handlers, and arms the parent-death signal between fork and exec).

    Returns:
        ``128 + N`` when signal N stopped it (the shell's convention: 143 for SIGTERM, 130 for
        Ctrl-C); otherwise the child's exit code (``128 + N`` if signal N killed it).
    """
    from ..errors import check_real

    stop_timeout = check_real("stop_timeout", stop_timeout, minimum=0.0)
    received: list[int] = []
    proc: subprocess.Popen[bytes] | None = None

    def forward(signum: int, _frame: object) -> None:
        received.append(signum)
        if proc is not None and proc.poll() is None:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(proc.pid, signum)

    previous = {s: signal.signal(s, forward) for s in _STOP_SIGNALS}
    try:
        # preexec_fn is unsafe only with other threads running; the command has none
        arm = _parent_death_signal()
        proc = subprocess.Popen(cmd, start_new_session=True, preexec_fn=arm)  # noqa: PLW1509
        if received:  # stopped while the child was being started: it has not seen the signal
            forward(received[-1], None)
        if banner:
            print(f"{banner} (server pid {proc.pid}; Ctrl-C stops)", file=sys.stderr, flush=True)
        stop_by: float | None = None
        while True:
            try:
                code = proc.wait(timeout=0.2)  # a bounded wait: the handler cannot interrupt wait()
                break
            except subprocess.TimeoutExpired:
                pass
            if received and stop_by is None:
                stop_by = time.monotonic() + stop_timeout
            if stop_by is not None and time.monotonic() > stop_by:
                print(f"the server did not stop within {stop_timeout:g} s: killing it", file=sys.stderr, flush=True)
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(proc.pid, signal.SIGKILL)
                code = proc.wait()
                break
    finally:
        if proc is not None and proc.poll() is None:  # an exception here: do not leave it running
            with contextlib.suppress(ProcessLookupError):
                os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
        for s, handler in previous.items():
            signal.signal(s, handler)
    if received:
        return 128 + received[0]
    return code if code >= 0 else 128 - code


def _parent_death_signal() -> Callable[[], None] | None:
    """A ``preexec_fn`` that makes the kernel send the child SIGTERM when this process dies
    (Linux ``prctl(PR_SET_PDEATHSIG)``), or ``None`` elsewhere."""
    if not sys.platform.startswith("linux"):
        return None
    import ctypes

    libc = ctypes.CDLL(None, use_errno=True)  # loaded before the fork: the child only calls it
    parent = os.getpid()

    def arm() -> None:
        libc.prctl(1, int(signal.SIGTERM), 0, 0, 0)  # 1 = PR_SET_PDEATHSIG
        if os.getppid() != parent:  # the parent died before the call: nobody would stop us
            os._exit(1)

    return arm


def quote_arg(arg: str) -> str:
    import shlex

    return shlex.quote(arg)
