"""The console's ASGI app (Starlette): the page, its JSON API and the event stream.

Routes:
    ``GET /``                  the page (``static/index.html``; its JS and CSS under ``/static``)
    ``GET /api/state``         the full state (see :meth:`ConsoleDriver.state`)
    ``GET /api/events``        server-sent events: ``state`` (full, on connect), ``step``,
                               ``episode``, ``instruction``, ``applied``, ``ended``,
                               ``controls``, ``status``, ``resync``
    ``POST /api/instruction``  ``{"text": str, "steps": int (optional)}`` -> 202 and the history
                               entry; it applies for ``steps`` steps (default: the horizon k);
                               413 when the text is over the limit (500 characters by
                               default), 422 when blank or ``steps`` is not an int in
                               ``1..max_instruction_steps``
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
from collections.abc import AsyncIterator
from pathlib import Path
from typing import Any

from starlette.applications import Starlette
from starlette.datastructures import MutableHeaders
from starlette.exceptions import HTTPException
from starlette.middleware import Middleware
from starlette.middleware.trustedhost import TrustedHostMiddleware
from starlette.requests import Request
from starlette.responses import FileResponse, JSONResponse, Response, StreamingResponse
from starlette.routing import Mount, Route
from starlette.staticfiles import StaticFiles
from starlette.types import ASGIApp, ExceptionHandler, Message, Receive, Scope, Send

from ..errors import InstructionTooLongError, InvalidArgumentError, TooManySubscribersError
from .broadcast import Broadcaster, encode
from .config import ConsoleConfig
from .driver import ConsoleDriver

__all__ = ["EXCEPTION_HANDLERS", "MAX_BODY_BYTES", "ROUTES", "STATIC_DIR", "create_app"]

STATIC_DIR = Path(__file__).resolve().parent / "static"
#: Largest accepted POST body (bytes).
MAX_BODY_BYTES = 16 * 1024
_KEEPALIVE_S = 15.0
_CSP = (
    "default-src 'none'; script-src 'self'; style-src 'self'; img-src 'self' data:; "
    "connect-src 'self'; base-uri 'none'; form-action 'self'; frame-ancestors 'none'"
)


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


class _Refused(HTTPException):
    """A request refused before it reaches the driver (media type, size, JSON, rate): an HTTP
    status, a message and extra JSON fields of the answer (rendered by :func:`_refused`)."""

    def __init__(self, status_code: int, message: str, headers: dict[str, str] | None = None, **fields: Any) -> None:
        super().__init__(status_code, message, headers)
        self.fields = fields


async def _json_body(request: Request) -> dict[str, Any]:
    """The POST body as a JSON object (``application/json``, at most ``MAX_BODY_BYTES``)."""
    ctype = request.headers.get("content-type", "").split(";")[0].strip().lower()
    if ctype != "application/json":
        raise _Refused(415, "the body must be JSON (Content-Type: application/json)")
    declared = request.headers.get("content-length")
    if declared is not None and declared.isdigit() and int(declared) > MAX_BODY_BYTES:
        raise _Refused(413, f"request body over {MAX_BODY_BYTES} bytes", limit_bytes=MAX_BODY_BYTES)
    body = bytearray()
    async for chunk in request.stream():
        body += chunk
        if len(body) > MAX_BODY_BYTES:
            raise _Refused(413, f"request body over {MAX_BODY_BYTES} bytes", limit_bytes=MAX_BODY_BYTES)
    try:
        data = json.loads(body)
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise _Refused(400, f"invalid JSON: {exc}") from None
    if not isinstance(data, dict):
        raise _Refused(422, "the body must be a JSON object")
    return data


def _limit_rate(request: Request) -> None:
    """Charges the client address's bucket; 429 (with ``Retry-After``) when it is empty."""
    buckets: _TokenBuckets = request.app.state.buckets
    wait = buckets.allow(request.client.host if request.client else "?")
    if wait > 0:
        raise _Refused(
            429, "too many requests", headers={"Retry-After": str(max(1, round(wait)))}, retry_after_s=round(wait, 3)
        )


async def _posted_body(request: Request, required: str) -> dict[str, Any]:
    """A POST's JSON body with field ``required`` in it, after the rate limit (every POST is
    limited)."""
    _limit_rate(request)
    data = await _json_body(request)
    if required not in data:
        raise _Refused(422, f"missing field `{required}`", argument=required)
    return data


async def _posted(request: Request, name: str) -> Any:
    """Field ``name`` of a POST's JSON body (see :func:`_posted_body`)."""
    return (await _posted_body(request, name))[name]


def _driver(request: Request) -> ConsoleDriver:
    driver: ConsoleDriver = request.app.state.driver
    return driver


# -- endpoints ------------------------------------------------------------------------------
async def index(request: Request) -> Response:
    """``GET /``: the page."""
    return FileResponse(STATIC_DIR / "index.html", media_type="text/html; charset=utf-8")


async def state(request: Request) -> Response:
    """``GET /api/state``: the full state."""
    return JSONResponse(_driver(request).state())


async def health(request: Request) -> Response:
    """``GET /api/health``: status, error, step and episode."""
    s = _driver(request).state()
    return JSONResponse({"status": s["status"], "error": s["error"], "t": s["t"], "episode": s["episode"]})


async def instruction(request: Request) -> Response:
    """``POST /api/instruction``: queue an instruction, optionally for ``steps`` steps (202 and
    its history entry)."""
    data = await _posted_body(request, "text")
    entry = _driver(request).submit_instruction(data["text"], data.get("steps"))
    answer = {"accepted": True, "entry": entry, "applies_from_step": entry["received_step"] + 1}
    return JSONResponse({**answer, "applies_for_steps": entry["steps"]}, status_code=202)


async def rate(request: Request) -> Response:
    """``POST /api/rate``: set the control rate."""
    return JSONResponse({"steps_per_second": _driver(request).set_rate(await _posted(request, "steps_per_second"))})


async def pause(request: Request) -> Response:
    """``POST /api/pause``: pause or resume stepping."""
    return JSONResponse({"paused": _driver(request).set_paused(await _posted(request, "paused"))})


async def radar(request: Request) -> Response:
    """``POST /api/radar``: turn the radar relay on or off."""
    return JSONResponse({"enabled": _driver(request).set_radar(await _posted(request, "enabled"))})


async def events(request: Request) -> Response:
    """``GET /api/events``: the server-sent event stream (the full state first, then events)."""
    driver = _driver(request)
    broadcaster: Broadcaster = request.app.state.broadcaster
    sub = broadcaster.subscribe()  # TooManySubscribersError: 503 (exception handler)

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


# -- errors -----------------------------------------------------------------------------------
async def _refused(request: Request, exc: Exception) -> Response:
    assert isinstance(exc, _Refused)
    return JSONResponse({"error": exc.detail, **exc.fields}, status_code=exc.status_code, headers=exc.headers)


async def _too_long(request: Request, exc: Exception) -> Response:
    assert isinstance(exc, InstructionTooLongError)
    body = {"error": str(exc), "argument": exc.argument, "length": exc.length, "limit": exc.limit}
    return JSONResponse(body, status_code=413)


async def _invalid_argument(request: Request, exc: Exception) -> Response:
    assert isinstance(exc, InvalidArgumentError)
    return JSONResponse({"error": str(exc), "argument": exc.argument}, status_code=422)


async def _too_many_streams(request: Request, exc: Exception) -> Response:
    return JSONResponse({"error": str(exc)}, status_code=503)


#: Errors -> answers: the refusals above, then the driver's argument errors (its checks name
#: the argument) and the stream limit. Lookup follows the class hierarchy, so the more specific
#: InstructionTooLongError (an InvalidArgumentError) gets its 413.
EXCEPTION_HANDLERS: dict[Any, ExceptionHandler] = {
    _Refused: _refused,
    InstructionTooLongError: _too_long,
    InvalidArgumentError: _invalid_argument,
    TooManySubscribersError: _too_many_streams,
}

ROUTES = [
    Route("/", index),
    Route("/api/state", state),
    Route("/api/health", health),
    Route("/api/events", events),
    Route("/api/instruction", instruction, methods=["POST"]),
    Route("/api/rate", rate, methods=["POST"]),
    Route("/api/pause", pause, methods=["POST"]),
    Route("/api/radar", radar, methods=["POST"]),
    Mount("/static", StaticFiles(directory=STATIC_DIR), name="static"),
]


@contextlib.asynccontextmanager
async def _lifespan(app: Starlette) -> AsyncIterator[None]:
    """Starts the driver; on shutdown ends the event streams, then stops the driver."""
    driver: ConsoleDriver = app.state.driver
    broadcaster: Broadcaster = app.state.broadcaster
    driver.start()
    try:
        yield
    finally:
        broadcaster.close()
        await asyncio.get_running_loop().run_in_executor(None, driver.stop)


def create_app(config: ConsoleConfig, driver: ConsoleDriver | None = None) -> Starlette:
    """The console app; its lifespan starts the driver and, on shutdown, ends the event
    streams and stops the driver (which closes the loop).

    ``app.state`` holds ``config``, ``driver``, ``broadcaster`` and the POST rate limiter
    ``buckets``; the endpoints read them from there.

    Args:
        config: console settings (limits, allowed hosts).
        driver: the driver to serve; ``None`` builds one from ``config``.
    """
    broadcaster = Broadcaster(max_subscribers=config.max_subscribers)
    if driver is None:
        driver = ConsoleDriver(config, publish=broadcaster.publish)
    else:
        driver.publish = broadcaster.publish
    middleware = [Middleware(_SecurityHeaders), Middleware(TrustedHostMiddleware, allowed_hosts=list(config.hosts()))]
    app = Starlette(routes=ROUTES, middleware=middleware, lifespan=_lifespan, exception_handlers=EXCEPTION_HANDLERS)
    app.state.config = config
    app.state.driver = driver
    app.state.broadcaster = broadcaster
    app.state.buckets = _TokenBuckets(config.instruction_rate, config.instruction_burst)
    return app
