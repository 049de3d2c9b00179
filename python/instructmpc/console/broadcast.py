"""Fan-out of the driver's events to the page's server-sent-event streams.

The driver thread publishes; each stream owns a bounded asyncio queue on the server's event
loop. A slow or stalled client never blocks the driver: when its queue is full its events are
dropped and it is sent one ``resync`` event (the page then re-reads ``/api/state``).
"""

from __future__ import annotations

import asyncio
import json
import threading
from typing import Any

from ..errors import TooManySubscribersError

__all__ = ["Broadcaster", "Subscription", "TooManySubscribersError"]


class Subscription:
    """One client's queue of encoded SSE messages (``None`` ends the stream)."""

    def __init__(self, loop: asyncio.AbstractEventLoop, size: int) -> None:
        self.loop = loop
        self.queue: asyncio.Queue[str | None] = asyncio.Queue(maxsize=size)
        self.lagged = False

    def offer(self, message: str | None) -> None:
        """Runs on the event loop: enqueue, or mark the client as lagging when full."""
        if message is None:
            while self.queue.full():  # make room for the end marker
                self.queue.get_nowait()
            self.queue.put_nowait(None)
            return
        if self.queue.full():
            self.lagged = True
            return
        self.queue.put_nowait(message)


def encode(event: dict[str, Any]) -> str:
    """One SSE message: ``event: <type>`` and the JSON of ``event`` as ``data``."""
    return f"event: {event.get('type', 'message')}\ndata: {json.dumps(event, separators=(',', ':'))}\n\n"


class Broadcaster:
    """Thread-safe publish, per-client bounded queues (see the module docstring).

    Args:
        max_subscribers: simultaneous streams allowed.
        queue_size: messages buffered per stream before it is marked as lagging.
    """

    def __init__(self, max_subscribers: int = 16, queue_size: int = 256) -> None:
        self.max_subscribers = max_subscribers
        self.queue_size = queue_size
        self._subs: set[Subscription] = set()
        self._lock = threading.Lock()
        self._closed = False

    @property
    def closed(self) -> bool:
        """Whether :meth:`close` was called (new streams end at once)."""
        return self._closed

    def __len__(self) -> int:
        with self._lock:
            return len(self._subs)

    def subscribe(self) -> Subscription:
        """A new stream's queue; call from the event loop.

        Raises:
            TooManySubscribersError: ``max_subscribers`` streams are open.
        """
        sub = Subscription(asyncio.get_running_loop(), self.queue_size)
        with self._lock:
            if len(self._subs) >= self.max_subscribers:
                raise TooManySubscribersError(f"at most {self.max_subscribers} event streams")
            self._subs.add(sub)
            closed = self._closed
        if closed:
            sub.offer(None)
        return sub

    def unsubscribe(self, sub: Subscription) -> None:
        """Forget a stream (its client went away)."""
        with self._lock:
            self._subs.discard(sub)

    def publish(self, event: dict[str, Any]) -> None:
        """Send ``event`` to every stream; safe from any thread, never blocks."""
        self._send(encode(event))

    def close(self) -> None:
        """End every stream (server shutdown), so connections close without waiting."""
        self._closed = True
        self._send(None)

    def _send(self, message: str | None) -> None:
        with self._lock:
            subs = list(self._subs)
        for sub in subs:
            try:
                sub.loop.call_soon_threadsafe(sub.offer, message)
            except RuntimeError:  # that client's event loop is closed
                self.unsubscribe(sub)
