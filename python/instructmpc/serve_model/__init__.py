"""``instructmpc serve-model``: llama-cpp-python's OpenAI-compatible server on a GGUF model.

By default it serves the bundled SmolLM2-135M-Instruct GGUF on ``127.0.0.1:8080``; the L2D
then scores through it with ``model="http://127.0.0.1:8080/v1"``. The server comes with the
``server`` extra (``pip install "instructmpc[server]"``, which builds llama-cpp-python from
source). ``instructmpc serve-model --print-command`` prints the same server as a one-liner
(``python -m llama_cpp.server --model <bundled GGUF> --host 127.0.0.1 --port 8080 ...``).

:class:`LlamaServerProcess` starts, waits for, restarts (e.g. with a LoRA adapter) and stops
such a server from Python; tests and :meth:`ServedBackend.load_adapter` use it.
"""

from __future__ import annotations

import argparse
import contextlib
import importlib.util
import os
import signal
import socket
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, replace
from pathlib import Path
from typing import IO, Any

from .._durable import publish, temp_sibling
from ..errors import InvalidArgumentError
from .foreground import quote_arg, run_foreground

__all__ = [
    "LlamaServerProcess",
    "ServeSettings",
    "dequantized_gguf",
    "free_port",
    "register",
    "run_foreground",
    "server_command",
]


def free_port(host: str = "127.0.0.1") -> int:
    """A TCP port on ``host`` that nothing listens on right now (the OS picks it)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((host, 0))
        return int(s.getsockname()[1])


@dataclass(frozen=True)
class ServeSettings:
    """What :func:`server_command` starts.

    Attributes:
        model: GGUF model file; ``None`` is the bundled SmolLM2-135M-Instruct.
        host: address to listen on (loopback by default: the server has no authentication
            unless ``api_key`` is set).
        port: TCP port; 0 lets :class:`LlamaServerProcess` pick a free one.
        threads: llama.cpp threads for generation and prompt processing; ``None`` leaves the
            server's default (half the cores).
        n_ctx: context window, tokens.
        lora_path: a GGUF LoRA adapter applied at start-up (llama-cpp-python loads LoRA only
            then), or ``None``.
        api_key: bearer token the server requires, or ``None``.
        verbose: let the server print its per-request timings.
        dequantize: serve a float32 copy of the model (:func:`dequantized_gguf`): the local
            backend's exact weights, at about 4x the memory of a 4-bit model.
    """

    model: str | None = None
    host: str = "127.0.0.1"
    port: int = 8080
    threads: int | None = None
    n_ctx: int = 2048
    lora_path: str | None = None
    api_key: str | None = None
    verbose: bool = False
    dequantize: bool = False

    def __post_init__(self) -> None:
        if not isinstance(self.port, int) or not 0 <= self.port < 65536:
            raise InvalidArgumentError("port", f"must be an int in 0..65535 (0: a free one), got {self.port!r}")
        if self.threads is not None and (not isinstance(self.threads, int) or self.threads < 1):
            raise InvalidArgumentError("threads", f"must be None or an int >= 1, got {self.threads!r}")
        if not isinstance(self.n_ctx, int) or self.n_ctx < 64:
            raise InvalidArgumentError("n_ctx", f"must be an int >= 64, got {self.n_ctx!r}")

    @property
    def url(self) -> str:
        """The API base the L2D is given: ``http://HOST:PORT/v1``."""
        host = f"[{self.host}]" if ":" in self.host else self.host
        return f"http://{host}:{self.port}/v1"


def _model_path(model: str | None, dequantize: bool = False) -> str:
    if model is None:
        from ..l2d.hf import bundled_gguf_path

        path = bundled_gguf_path()
    else:
        path = Path(model).expanduser()
        if path.suffix != ".gguf" or not path.is_file():
            from ..l2d.errors import ModelLoadError

            raise ModelLoadError(str(path), "the server needs an existing .gguf model file", argument="model")
    return str(dequantized_gguf(path) if dequantize else path)


def dequantized_gguf(src: str | os.PathLike[str], dst: str | os.PathLike[str] | None = None) -> Path:
    """A float32 copy of a GGUF model: every tensor dequantized, all metadata kept.

    The local backend runs a GGUF's weights dequantized to float32 (that is how transformers
    loads it); a server on this copy computes with the same weights, so its scores match the
    local ones up to float32 rounding instead of differing by the quantized kernels' error.
    Written once (atomically) to ``dst``, default ``cache_dir()/models/<name>.f32.gguf``;
    about 4 bytes per parameter.

    Raises:
        ModelLoadError: the source cannot be read, or a tensor type cannot be dequantized.
    """
    import numpy as np
    from gguf import GGMLQuantizationType, GGUFReader, GGUFValueType, GGUFWriter, LlamaFileType
    from gguf.quants import dequantize

    from ..l2d.errors import ModelLoadError
    from ..l2d.hf import cache_dir

    src = Path(src)
    st = src.stat()
    out = Path(dst) if dst is not None else cache_dir() / "models" / f"{src.stem}-{st.st_size:x}.f32.gguf"
    if out.is_file():
        return out
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = temp_sibling(out)
    try:
        reader = GGUFReader(str(src))
        arch = str(reader.fields["general.architecture"].contents())
        writer = GGUFWriter(str(tmp), arch)
        for key, fld in reader.fields.items():
            if key.startswith("GGUF.") or key in ("general.architecture", "general.file_type"):
                continue  # the writer adds the header and architecture; the file type changes
            vtype = fld.types[0]
            sub = fld.types[1] if vtype == GGUFValueType.ARRAY and len(fld.types) > 1 else None
            writer.add_key_value(key, fld.contents(), vtype, sub_type=sub)
        writer.add_file_type(int(LlamaFileType.ALL_F32))
        for t in reader.tensors:
            if t.tensor_type in (GGMLQuantizationType.F32, GGMLQuantizationType.F16, GGMLQuantizationType.BF16):
                data = np.asarray(t.data, dtype=np.float32)
            else:
                data = dequantize(t.data, t.tensor_type).astype(np.float32)
            writer.add_tensor(t.name, np.ascontiguousarray(data.reshape(tuple(int(d) for d in reversed(t.shape)))))
        writer.write_header_to_file()
        writer.write_kv_data_to_file()
        writer.write_tensors_to_file()
        writer.close()
        publish(tmp, out)
    except ModelLoadError:
        raise
    except Exception as exc:  # gguf raises KeyError/ValueError/NotImplementedError for odd files
        raise ModelLoadError(str(src), f"cannot write a float32 copy ({type(exc).__name__}: {exc})") from exc
    finally:
        if tmp.exists():
            tmp.unlink()
    return out


def server_command(settings: ServeSettings) -> list[str]:
    """The argv that runs llama-cpp-python's server for ``settings`` (this interpreter)."""
    cmd = [
        sys.executable, "-m", "llama_cpp.server",
        "--model", _model_path(settings.model, settings.dequantize),
        "--host", settings.host,
        "--port", str(settings.port),
        "--n_ctx", str(settings.n_ctx),
        "--verbose", str(settings.verbose),
    ]  # fmt: skip
    if settings.threads is not None:
        cmd += ["--n_threads", str(settings.threads), "--n_threads_batch", str(settings.threads)]
    if settings.lora_path is not None:
        cmd += ["--lora_path", str(settings.lora_path)]
    if settings.api_key is not None:
        cmd += ["--api_key", settings.api_key]
    return cmd


def _require_llama_cpp() -> None:
    if importlib.util.find_spec("llama_cpp") is None:
        from ..l2d.errors import ModelLoadError

        raise ModelLoadError(
            "llama_cpp",
            'llama-cpp-python is not installed; `pip install "instructmpc[server]"` builds it (~10-20 min)',
            argument="model",
        )


class LlamaServerProcess:
    """A llama-cpp-python server child process: start, wait until it answers, restart, stop.

    Args:
        settings: what to serve (:class:`ServeSettings`); ``port=0`` picks a free port.
        log_path: file that receives the server's output (default: a temporary file, kept for
            error messages; see :attr:`log_path`).
        ready_timeout: seconds :meth:`start` waits for ``GET /v1/models`` to answer.

    Use as a context manager, or call :meth:`start` / :meth:`stop`.
    """

    def __init__(
        self,
        settings: ServeSettings | None = None,
        *,
        log_path: str | os.PathLike[str] | None = None,
        ready_timeout: float = 120.0,
    ) -> None:
        self.settings = settings if settings is not None else ServeSettings()
        self.ready_timeout = float(ready_timeout)
        if log_path is None:
            fd, name = tempfile.mkstemp(prefix="instructmpc-llama-server-", suffix=".log")
            os.close(fd)
            log_path = name
        self.log_path = Path(log_path)
        self._proc: subprocess.Popen[bytes] | None = None
        self._log: IO[bytes] | None = None

    @property
    def url(self) -> str:
        """``http://HOST:PORT/v1`` of the running server."""
        return self.settings.url

    @property
    def pid(self) -> int | None:
        """The server's process id while it runs."""
        return self._proc.pid if self._proc is not None and self._proc.poll() is None else None

    def log_tail(self, n: int = 2000) -> str:
        """The last ``n`` characters the server printed."""
        try:
            return self.log_path.read_bytes()[-n:].decode("utf-8", errors="replace")
        except OSError:
            return ""

    def start(self) -> LlamaServerProcess:
        """Start the server and wait until it answers; returns ``self``.

        Raises:
            ModelLoadError: llama-cpp-python is missing, or the model file is.
            ServerStartError: the server exited, or did not answer within ``ready_timeout``.
        """
        from ..errors import ServerStartError

        if self._proc is not None and self._proc.poll() is None:
            return self
        _require_llama_cpp()
        if self.settings.port == 0:
            self.settings = replace(self.settings, port=free_port(self.settings.host))
        cmd = server_command(self.settings)
        self._log = open(self.log_path, "ab")  # noqa: SIM115 - kept open for the child's lifetime
        self._proc = subprocess.Popen(
            cmd, stdout=self._log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL, start_new_session=True
        )
        deadline = time.monotonic() + self.ready_timeout
        probe = self.url.rsplit("/v1", 1)[0] + "/v1/models"
        while True:
            code = self._proc.poll()
            if code is not None:
                self._close_log()
                raise ServerStartError(probe, f"the server exited with code {code}: {self.log_tail(800)!r}")
            if self._answers():
                return self
            if time.monotonic() > deadline:
                self.stop()
                raise ServerStartError(probe, f"no answer within {self.ready_timeout:g} s: {self.log_tail(800)!r}")
            time.sleep(0.2)

    def _answers(self) -> bool:
        import http.client

        conn = http.client.HTTPConnection(self.settings.host, self.settings.port, timeout=2.0)
        try:
            headers = {"Authorization": f"Bearer {self.settings.api_key}"} if self.settings.api_key else {}
            conn.request("GET", "/v1/models", headers=headers)
            return conn.getresponse().status == 200
        except OSError:
            return False
        finally:
            conn.close()

    def stop(self, timeout: float = 10.0) -> None:
        """Stop the server (SIGTERM to its process group, SIGKILL after ``timeout`` s)."""
        proc, self._proc = self._proc, None
        if proc is not None and proc.poll() is None:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(proc.pid, signal.SIGTERM)
            try:
                proc.wait(timeout)
            except subprocess.TimeoutExpired:
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(proc.pid, signal.SIGKILL)
                proc.wait()
        self._close_log()

    def kill(self) -> None:
        """SIGKILL the server at once (to test what clients see when a server dies)."""
        proc, self._proc = self._proc, None
        if proc is not None and proc.poll() is None:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
        self._close_log()

    def restart(self, **changes: Any) -> LlamaServerProcess:
        """Stop, apply ``changes`` to :attr:`settings` (e.g. ``lora_path=...``), start again on
        the same port."""
        self.stop()
        if "lora_path" in changes and changes["lora_path"] is not None:
            changes["lora_path"] = str(changes["lora_path"])
        self.settings = replace(self.settings, **changes)
        return self.start()

    def _close_log(self) -> None:
        log, self._log = self._log, None
        if log is not None:
            log.close()

    def __enter__(self) -> LlamaServerProcess:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()


# -- command ------------------------------------------------------------------------------
def register(subparsers: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    """Adds the ``serve-model`` subcommand."""
    p = subparsers.add_parser(
        "serve-model",
        help="serve a GGUF model (default: the bundled SmolLM2-135M) with llama-cpp-python's OpenAI-compatible server",
        description="Runs llama-cpp-python's server in the foreground; point the L2D at it with --model http://HOST:PORT/v1.",
    )
    p.add_argument("--model", default=None, help="GGUF model file (default: the bundled SmolLM2-135M-Instruct)")
    p.add_argument("--host", default="127.0.0.1", help="address to listen on (default 127.0.0.1)")
    p.add_argument("--port", type=int, default=8080)
    p.add_argument("--threads", type=int, default=None, help="llama.cpp threads (default: half the cores)")
    p.add_argument("--n-ctx", type=int, default=2048, help="context window in tokens")
    p.add_argument("--lora", default=None, help="LoRA adapter: a GGUF file, or a peft adapter directory (converted)")
    p.add_argument(
        "--dequantize",
        action="store_true",
        help="serve a float32 copy of the model (the local backend's exact weights)",
    )
    p.add_argument("--print-command", action="store_true", help="print the server's command line and exit")
    p.add_argument(
        "--stop-timeout", type=float, default=10.0, metavar="SECONDS",
        help="on SIGTERM/SIGINT: how long the server has to exit before it is killed (default 10)",
    )  # fmt: skip
    p.add_argument(
        "--bench", type=int, default=None, metavar="N",
        help="instead of serving: start a server on a free port, score N robot contexts cold with it and with the"
        " local backend, print contexts/s and their agreement as JSON",
    )  # fmt: skip
    p.add_argument("--concurrency", type=int, default=4, help="--bench: requests in flight")
    p.set_defaults(func=_run)


def bench(n_contexts: int = 64, *, threads: int | None = 2, concurrency: int = 4) -> dict[str, Any]:
    """Contexts/s of the served backend vs the local one on the same ``n_contexts`` distinct
    robot contexts, each scored cold (empty L2D cache; the served run on a fresh server).

    Returns a JSON-able dict: ``served_ctx_per_s``, ``local_ctx_per_s``, ``max_abs_dp`` (largest
    probability difference), ``top1_agreement``, and the settings.
    """
    import numpy as np

    from ..experiments.robot import application as R
    from ..l2d.core import LanguageToDistribution
    from ..l2d.hf import HFCausalLMBackend
    from ..l2d.served import ServedBackend, ServedSettings

    if not isinstance(n_contexts, int) or n_contexts < 1:
        raise InvalidArgumentError("bench", f"must be a positive int, got {n_contexts!r}")
    env = R.RobotTracking()
    lib = R.build_scenario_library(env, k=10, episodes=200, seed=12345)
    rng = np.random.default_rng(42)
    gen = R.RobotContextGenerator()
    ctx: list[str] = []
    while len(ctx) < n_contexts:
        ctx = list(dict.fromkeys(ctx + gen.contexts(env.episode(rng), rng)))
    ctx = ctx[:n_contexts]
    out: dict[str, Any] = {"contexts": n_contexts, "threads": threads, "concurrency": concurrency}
    out["loadavg_1min"] = os.getloadavg()[0]
    local = LanguageToDistribution(lib, R.ROBOT_TASK, model=HFCausalLMBackend(None, num_threads=threads or "auto"))
    local.probabilities(["warm-up"])  # prefix KV, lazy imports
    local.clear_cache()
    t0 = time.perf_counter()
    p_loc = local.probabilities(ctx)
    out["local_ctx_per_s"] = n_contexts / (time.perf_counter() - t0)
    with LlamaServerProcess(ServeSettings(port=0, threads=threads)) as proc:
        backend = ServedBackend(proc.url, ServedSettings(concurrency=concurrency))
        served = LanguageToDistribution(lib, R.ROBOT_TASK, model=backend)
        backend.probe()
        t0 = time.perf_counter()
        p_srv = served.probabilities(ctx)
        out["served_ctx_per_s"] = n_contexts / (time.perf_counter() - t0)
        out["served_mode"] = backend.mode_for(served.candidates)
        out["served_requests"] = backend.stats["requests"]
        backend.close()
    out["max_abs_dp"] = float(np.abs(p_srv - p_loc).max())
    out["top1_agreement"] = float(np.mean(p_srv.argmax(1) == p_loc.argmax(1)))
    out["loadavg_1min_end"] = os.getloadavg()[0]
    return out


def _run(args: argparse.Namespace) -> int:
    from ..errors import check_real

    check_real("stop_timeout", args.stop_timeout, minimum=0.0)  # before anything starts
    if args.bench is not None:
        import json

        _require_llama_cpp()
        print(json.dumps(bench(args.bench, threads=args.threads or 2, concurrency=args.concurrency), indent=1))
        return 0
    if not args.print_command:  # the missing server first: it names the extra to install
        _require_llama_cpp()
    lora = args.lora
    if lora is not None and Path(lora).is_dir():
        from ..l2d.served.gguf_lora import convert_lora_to_gguf

        lora = str(convert_lora_to_gguf(lora))
    settings = ServeSettings(
        model=args.model,
        host=args.host,
        port=args.port,
        threads=args.threads,
        n_ctx=args.n_ctx,
        lora_path=lora,
        dequantize=args.dequantize,
    )
    cmd = server_command(settings)
    if args.print_command:
        print(" ".join(quote_arg(c) for c in cmd))
        return 0
    return run_foreground(cmd, banner=f"serving {cmd[4]} at {settings.url}", stop_timeout=args.stop_timeout)


# Signals that stop the foreground server: a service manager or `kill` (TERM), Ctrl-C (INT),
# a closed terminal (HUP). The child runs in its own session, so each reaches it once, from here.
