"""JSON over HTTP for the served backend: one keep-alive connection per worker thread of a
bounded pool, retries of transient failures with exponential back-off, typed errors.

Only the standard library is used (``http.client``, ``concurrent.futures``).
"""

from __future__ import annotations

import http.client
import json
import os
import random
import threading
import time
import urllib.parse
from collections.abc import Callable, Sequence
from concurrent.futures import FIRST_EXCEPTION, Future, ThreadPoolExecutor, wait
from typing import Any

from ...errors import (
    MalformedResponseError,
    ServerError,
    ServerHTTPError,
    ServerTimeoutError,
    ServerUnreachableError,
)
from .settings import API_KEY_ENV, ServedSettings

__all__ = ["TRANSIENT_STATUS", "HttpTransport", "JobPool"]

#: HTTP statuses retried as transient (a proxy or a server restarting).
TRANSIENT_STATUS = frozenset({502, 503, 504})


class HttpTransport:
    """JSON over HTTP/1.1 to one server root, with one keep-alive connection per thread.

    Args:
        root: the server root, ``http(s)://HOST:PORT[/path]`` (without ``/v1``).
        settings: time-out, retries and back-off, API key.
    """

    def __init__(self, root: str, settings: ServedSettings) -> None:
        parts = urllib.parse.urlsplit(root)
        self.scheme = parts.scheme.lower()
        self.host = parts.hostname or ""
        self.port = parts.port
        self.root_path = parts.path.rstrip("/")
        self.settings = settings
        key = settings.api_key if settings.api_key is not None else os.environ.get(API_KEY_ENV)
        self._headers = {"Content-Type": "application/json", "Accept": "application/json"}
        if key:
            self._headers["Authorization"] = f"Bearer {key}"
        self._local = threading.local()
        self._base = f"{self.scheme}://{parts.netloc}"

    def url(self, path: str) -> str:
        """The full URL of ``path`` (from the server root), as the errors name it."""
        return f"{self._base}{self.root_path}{path}"

    def _connection(self) -> tuple[http.client.HTTPConnection, bool]:
        """This thread's connection and whether it was used before (may have gone stale)."""
        conn = getattr(self._local, "conn", None)
        if conn is not None:
            return conn, True
        cls = http.client.HTTPSConnection if self.scheme == "https" else http.client.HTTPConnection
        conn = cls(self.host, self.port, timeout=self.settings.timeout)
        self._local.conn = conn
        return conn, False

    def _drop(self) -> None:
        conn = getattr(self._local, "conn", None)
        self._local.conn = None
        if conn is not None:
            conn.close()

    def close(self) -> None:
        """Close this thread's connection (other threads' close when they end)."""
        self._drop()

    def call(self, method: str, path: str, payload: Any = None) -> Any:
        """``method path`` with a JSON body; returns the decoded JSON answer.

        Transient failures (connection reset, time-out, HTTP 502/503/504) are retried up to
        ``settings.max_retries`` times; the error raised after the last one says how many.

        Raises:
            ServerUnreachableError, ServerTimeoutError, ServerHTTPError, MalformedResponseError.
        """
        url = self.url(path)
        body = None if payload is None else json.dumps(payload).encode("utf-8")
        s = self.settings
        attempt = 0
        while True:
            conn, reused = self._connection()
            # a transient failure's error: (class, reason, details); built once the retries are spent
            transient: tuple[type[ServerError], str, tuple[Any, ...]]
            try:
                conn.request(method, self.root_path + path, body=body, headers=self._headers)
                resp = conn.getresponse()
                data = resp.read()
                status = resp.status
                if resp.will_close:
                    self._drop()
            except ConnectionRefusedError as exc:
                self._drop()
                raise ServerUnreachableError(url, f"connection refused ({exc.strerror or exc})") from exc
            except TimeoutError as exc:  # socket.timeout is an alias
                self._drop()
                transient = (ServerTimeoutError, f"no answer within {s.timeout:g} s", ())
                cause: BaseException = exc
            except (
                ConnectionResetError,
                ConnectionAbortedError,
                BrokenPipeError,
                http.client.RemoteDisconnected,
            ) as exc:
                self._drop()
                if reused:  # a keep-alive connection the server had closed: reconnect at once
                    reused = False
                    continue
                transient = (ServerUnreachableError, f"connection reset ({type(exc).__name__}: {exc})", ())
                cause = exc
            except http.client.HTTPException as exc:
                self._drop()
                raise MalformedResponseError(url, f"not a valid HTTP answer ({type(exc).__name__}: {exc})") from exc
            except OSError as exc:  # DNS failure, no route to host, ...
                self._drop()
                raise ServerUnreachableError(url, f"{type(exc).__name__}: {exc}") from exc
            else:
                if status in TRANSIENT_STATUS:
                    transient = (ServerHTTPError, f"HTTP {status}", (status, _snippet(data)))
                    cause = ServerHTTPError(url, f"HTTP {status}", status, _snippet(data))
                elif status >= 400:
                    raise ServerHTTPError(url, f"HTTP {status}: {_snippet(data)}", status, _snippet(data))
                else:
                    try:
                        return json.loads(data)
                    except (ValueError, UnicodeDecodeError) as exc:
                        raise MalformedResponseError(url, f"the answer is not JSON: {_snippet(data)!r}") from exc
            if attempt >= s.max_retries:
                cls, reason, details = transient
                more = f", after {attempt} retr{'y' if attempt == 1 else 'ies'}" if attempt else ""
                raise cls(url, reason + more, *details) from cause
            delay = min(s.max_backoff, s.backoff * 2**attempt) * (1.0 + 0.25 * random.random())
            attempt += 1
            time.sleep(delay)


def _snippet(data: bytes, n: int = 300) -> str:
    """The start of an answer's body, as text (for error messages)."""
    return data[:n].decode("utf-8", errors="replace").strip()


class JobPool:
    """A bounded pool of worker threads (each keeps its own keep-alive connection).

    Args:
        concurrency: jobs in flight at once; 1 runs them in the caller's thread.
    """

    def __init__(self, concurrency: int) -> None:
        self.concurrency = concurrency
        self._pool: ThreadPoolExecutor | None = None

    def run(self, jobs: Sequence[Callable[[], None]]) -> None:
        """Run ``jobs``; the first failure is raised (after the in-flight jobs finished), the
        jobs not yet started are cancelled."""
        if len(jobs) <= 1 or self.concurrency == 1:
            for job in jobs:
                job()
            return
        if self._pool is None:
            self._pool = ThreadPoolExecutor(max_workers=self.concurrency, thread_name_prefix="instructmpc-served")
        futures: list[Future[None]] = [self._pool.submit(job) for job in jobs]
        _, pending = wait(futures, return_when=FIRST_EXCEPTION)
        for f in pending:
            f.cancel()
        for f in futures:
            if f.done() and not f.cancelled() and f.exception() is not None:
                wait(pending)  # let in-flight requests finish before the caller moves on
                raise f.exception()  # type: ignore[misc]

    def close(self, on_worker: Callable[[], None] | None = None) -> None:
        """Stop the worker threads, after running ``on_worker`` on one of them (e.g. closing
        its connection); the others' connections close with their threads."""
        pool, self._pool = self._pool, None
        if pool is not None:
            if on_worker is not None:
                pool.submit(on_worker)
            pool.shutdown(wait=True)

    def __del__(self) -> None:  # pragma: no cover - interpreter shutdown order varies
        pool = getattr(self, "_pool", None)
        if pool is not None:
            pool.shutdown(wait=False)
