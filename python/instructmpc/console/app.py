"""The console's ASGI app (Starlette): the page, its JSON API and the event stream.

Routes:
    ``GET /``                  the page (``static/index.html``; its JS and CSS under ``/static``)
    ``GET /api/state``         the full state (see :meth:`ConsoleDriver.state`)
    ``GET /api/events``        server-sent events: ``state`` (full, on connect), ``step``,
                               ``episode``, ``instruction``, ``applied``, ``controls``, ``status``,
                               ``resync``
    ``POST /api/instruction``  ``{"text": str}`` -> 202 and the history entry; 413 when the text
                               is over the limit (500 characters by default), 422 when blank
    ``POST /api/rate``         ``{"steps_per_second": float}``
    ``POST /api/pause``        ``{"paused": bool}``
    ``POST /api/radar``        ``{"enabled": bool}``: relay the generated weather reports
    ``GET /api/health``        ``{"status": ...}``

POST bodies must be ``application/json`` (so a foreign page cannot post without a CORS
preflight, which this app never grants) and at most 16 KiB. Each client address may send
``config.instruction_rate`` POSTs per second (bursts of ``config.instruction_burst``); beyond
that it gets 429. None of this touches the driver thread, which keeps stepping.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import threading
import time
from collections.abc import AsyncIterator, Awaitable, Callable
from pathlib import Path
from typing import Any

from starlette.applications import Starlette
from starlette.datastructures import MutableHeaders
from starlette.middleware import Middleware
from starlette.middleware.trustedhost import TrustedHostMiddleware
from starlette.requests import Request
from starlette.responses import FileResponse, JSONResponse, Response, StreamingResponse
from starlette.routing import Mount, Route
from starlette.staticfiles import StaticFiles
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from ..errors import InvalidArgumentError
from .broadcast import Broadcaster, TooManySubscribersError, encode
from .config import ConsoleConfig
from .driver import ConsoleDriver, InstructionTooLongError

__all__ = ["MAX_BODY_BYTES", "STATIC_DIR", "create_app"]

STATIC_DIR = Path(__file__).resolve().parent / "static"
#: Largest accepted POST body (bytes).
MAX_BODY_BYTES = 16 * 1024
_KEEPALIVE_S = 15.0
_CSP = (
    "default-src 'none'; script-src 'self'; style-src 'self'; img-src 'self' data:; "
    "connect-src 'self'; base-uri 'none'; form-action 'self'; frame-ancestors 'none'"
)


class _ApiError(Exception):
    def __init__(self, status: int, message: str, **extra: Any) -> None:
        super().__init__(message)
        self.status = status
        self.body = {"error": message, **extra}


class _TokenBuckets:
    """Per-key token buckets: ``rate`` tokens/s, at most ``burst`` stored."""

    def __init__(self, rate: float, burst: int, max_keys: int = 1024) -> None:
        self.rate, self.burst, self.max_keys = rate, float(burst), max_keys
        self._state: dict[str, tuple[float, float]] = {}
        self._lock = threading.Lock()

    def allow(self, key: str) -> float:
        """0 if a request of ``key`` may pass now (and takes a token), else seconds to wait."""
        now = time.monotonic()
        with self._lock:
            tokens, at = self._state.get(key, (self.burst, now))
            tokens = min(self.burst, tokens + (now - at) * self.rate)
            if len(self._state) >= self.max_keys and key not in self._state:
                self._state.clear()  # bounded memory; forgetting buckets only loosens the limit
            if tokens >= 1.0:
                self._state[key] = (tokens - 1.0, now)
                return 0.0
            self._state[key] = (tokens, now)
            return (1.0 - tokens) / self.rate


class _SecurityHeaders:
    """Adds CSP, no-sniff, no-referrer and no-framing headers to every HTTP response."""

    def __init__(self, app: ASGIApp) -> None:
        self.app = app

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return

        async def send_with_headers(message: Message) -> None:
            if message["type"] == "http.response.start":
                h = MutableHeaders(scope=message)
                h.setdefault("content-security-policy", _CSP)
                h.setdefault("x-content-type-options", "nosniff")
                h.setdefault("referrer-policy", "no-referrer")
                h.setdefault("x-frame-options", "DENY")
                h.setdefault("cache-control", "no-store")
            await send(message)

        await self.app(scope, receive, send_with_headers)


async def _json_body(request: Request) -> dict[str, Any]:
    ctype = request.headers.get("content-type", "").split(";")[0].strip().lower()
    if ctype != "application/json":
        raise _ApiError(415, "the body must be JSON (Content-Type: application/json)")
    declared = request.headers.get("content-length")
    if declared is not None and declared.isdigit() and int(declared) > MAX_BODY_BYTES:
        raise _ApiError(413, f"request body over {MAX_BODY_BYTES} bytes", limit_bytes=MAX_BODY_BYTES)
    body = bytearray()
    async for chunk in request.stream():
        body += chunk
        if len(body) > MAX_BODY_BYTES:
            raise _ApiError(413, f"request body over {MAX_BODY_BYTES} bytes", limit_bytes=MAX_BODY_BYTES)
    try:
        data = json.loads(body)
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise _ApiError(400, f"invalid JSON: {exc}") from None
    if not isinstance(data, dict):
        raise _ApiError(422, "the body must be a JSON object")
    return data


def _field(data: dict[str, Any], name: str) -> Any:
    if name not in data:
        raise _ApiError(422, f"missing field `{name}`", argument=name)
    return data[name]


def create_app(config: ConsoleConfig, driver: ConsoleDriver | None = None) -> Starlette:
    """The console app; its lifespan starts the driver and, on shutdown, ends the event
    streams and stops the driver (which closes the loop).

    Args:
        config: console settings (limits, allowed hosts).
        driver: the driver to serve; ``None`` builds one from ``config``.
    """
    broadcaster = Broadcaster(max_subscribers=config.max_subscribers)
    if driver is None:
        driver = ConsoleDriver(config, publish=broadcaster.publish)
    else:
        driver.publish = broadcaster.publish
    buckets = _TokenBuckets(config.instruction_rate, config.instruction_burst)

    def api(
        handler: Callable[[Request], Awaitable[Response]], limited: bool = False
    ) -> Callable[[Request], Awaitable[Response]]:
        async def wrapped(request: Request) -> Response:
            if limited:
                wait = buckets.allow(request.client.host if request.client else "?")
                if wait > 0:
                    return JSONResponse(
                        {"error": "too many requests", "retry_after_s": round(wait, 3)},
                        status_code=429,
                        headers={"Retry-After": str(max(1, round(wait)))},
                    )
            try:
                return await handler(request)
            except _ApiError as err:
                return JSONResponse(err.body, status_code=err.status)
            except InstructionTooLongError as err:
                return JSONResponse(
                    {"error": str(err), "argument": err.argument, "length": err.length, "limit": err.limit},
                    status_code=413,
                )
            except InvalidArgumentError as err:
                return JSONResponse({"error": str(err), "argument": err.argument}, status_code=422)

        return wrapped

    async def index(request: Request) -> Response:
        return FileResponse(STATIC_DIR / "index.html", media_type="text/html; charset=utf-8")

    async def state(request: Request) -> Response:
        return JSONResponse(driver.state())

    async def health(request: Request) -> Response:
        s = driver.state()
        return JSONResponse({"status": s["status"], "error": s["error"], "t": s["t"], "episode": s["episode"]})

    async def instruction(request: Request) -> Response:
        data = await _json_body(request)
        entry = driver.submit_instruction(_field(data, "text"))
        return JSONResponse(
            {"accepted": True, "entry": entry, "applies_from_step": entry["received_step"] + 1}, status_code=202
        )

    async def rate(request: Request) -> Response:
        data = await _json_body(request)
        return JSONResponse({"steps_per_second": driver.set_rate(_field(data, "steps_per_second"))})

    async def pause(request: Request) -> Response:
        data = await _json_body(request)
        return JSONResponse({"paused": driver.set_paused(_field(data, "paused"))})

    async def radar(request: Request) -> Response:
        data = await _json_body(request)
        return JSONResponse({"enabled": driver.set_radar(_field(data, "enabled"))})

    async def events(request: Request) -> Response:
        try:
            sub = broadcaster.subscribe()
        except TooManySubscribersError as err:
            return JSONResponse({"error": str(err)}, status_code=503)

        async def stream() -> AsyncIterator[str]:
            try:
                yield "retry: 2000\n\n"
                yield encode({"type": "state", "state": driver.state()})
                while True:
                    try:
                        msg = await asyncio.wait_for(sub.queue.get(), _KEEPALIVE_S)
                    except asyncio.TimeoutError:
                        yield ": keep-alive\n\n"
                        continue
                    if msg is None:
                        return
                    if sub.lagged:  # events were dropped: the page re-reads the full state
                        sub.lagged = False
                        while not sub.queue.empty():
                            if sub.queue.get_nowait() is None:
                                return
                        yield encode({"type": "resync"})
                        continue
                    yield msg
            finally:
                broadcaster.unsubscribe(sub)

        return StreamingResponse(
            stream(), media_type="text/event-stream", headers={"Cache-Control": "no-store", "X-Accel-Buffering": "no"}
        )

    @contextlib.asynccontextmanager
    async def lifespan(app: Starlette) -> AsyncIterator[None]:
        driver.start()
        try:
            yield
        finally:
            broadcaster.close()
            await asyncio.get_running_loop().run_in_executor(None, driver.stop)

    routes = [
        Route("/", index),
        Route("/api/state", state),
        Route("/api/health", health),
        Route("/api/events", events),
        Route("/api/instruction", api(instruction, limited=True), methods=["POST"]),
        Route("/api/rate", api(rate, limited=True), methods=["POST"]),
        Route("/api/pause", api(pause, limited=True), methods=["POST"]),
        Route("/api/radar", api(radar, limited=True), methods=["POST"]),
        Mount("/static", StaticFiles(directory=STATIC_DIR), name="static"),
    ]
    middleware = [Middleware(_SecurityHeaders), Middleware(TrustedHostMiddleware, allowed_hosts=list(config.hosts()))]
    app = Starlette(routes=routes, middleware=middleware, lifespan=lifespan)
    app.state.driver = driver
    app.state.broadcaster = broadcaster
    return app
