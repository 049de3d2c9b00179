"""The operator's instructions: validation, the history and the one waiting for its step.

An entry is a JSON-ready dict: ``id``, ``text`` (as the model will see it), ``episode``,
``received_step``, ``applied_step``, ``status`` (``pending`` -> ``applied``, or ``superseded``
when a newer one arrives before its step), ``time``, and once applied ``applied_episode``.
Not thread-safe: the driver calls it under its lock.
"""

from __future__ import annotations

import time
from collections import deque
from typing import Any

from ..errors import InstructionTooLongError, InvalidArgumentError
from ..l2d.core import sanitize_context

__all__ = ["InstructionHistory", "clean_instruction"]


def clean_instruction(text: Any, limit: int) -> str:
    """The instruction as the L2D will see it (sanitized: see ``l2d.core.sanitize_context``).

    Raises:
        InvalidArgumentError: ``text`` is not a string or is blank.
        InstructionTooLongError: ``text`` is over ``limit`` characters (before sanitizing).
    """
    if not isinstance(text, str):
        raise InvalidArgumentError("text", f"must be a string, got {type(text).__name__}")
    if len(text) > limit:
        raise InstructionTooLongError(len(text), limit)
    clean = sanitize_context(text, limit)
    if not clean:
        raise InvalidArgumentError("text", "is empty (after removing control characters and extra spaces)")
    return clean


class InstructionHistory:
    """The last ``size`` instructions and the pending one (see the module docstring)."""

    def __init__(self, size: int) -> None:
        self._entries: deque[dict[str, Any]] = deque(maxlen=size)
        self._next_id = 1
        self.pending: dict[str, Any] | None = None

    def add(self, text: str, episode: int | None, step: int) -> dict[str, Any]:
        """Records an instruction received during ``step``; it supersedes one still pending.

        Returns:
            the new entry itself (the driver marks it applied later).
        """
        if self.pending is not None:
            self.pending["status"] = "superseded"
        entry = {
            "id": self._next_id,
            "text": text,
            "episode": episode,
            "received_step": step,
            "applied_step": None,
            "status": "pending",
            "time": round(time.time(), 3),
        }
        self._next_id += 1
        self.pending = entry
        self._entries.append(entry)
        return entry

    def take_pending(self) -> dict[str, Any] | None:
        """The pending entry, no longer pending (``None`` if there is none)."""
        entry, self.pending = self.pending, None
        return entry

    @staticmethod
    def mark_applied(entry: dict[str, Any], step: int, episode: int) -> None:
        """The entry took effect at ``step`` of ``episode``."""
        entry.update(status="applied", applied_step=step, applied_episode=episode)

    def restore(self, entries: list[dict[str, Any]]) -> str | None:
        """Takes back a saved history (the console's previous session).

        An instruction still waiting for its step when that session stopped is pending again (it
        applies first now); older waiting ones are superseded.

        Returns:
            the text of the last applied instruction (the context in force then), or ``None``.
        """
        self._entries.extend(entries)
        self._next_id = 1 + max((int(h["id"]) for h in self._entries), default=0)
        waiting = [h for h in self._entries if h.get("status") == "pending"]
        for h in waiting[:-1]:
            h["status"] = "superseded"
        if waiting:
            self.pending = waiting[-1]
        applied = [h for h in self._entries if h.get("applied_step") is not None]
        return str(applied[-1]["text"]) if applied else None

    def entries(self) -> list[dict[str, Any]]:
        """Copies of the entries, oldest first."""
        return [dict(h) for h in self._entries]

    def saved(self) -> list[dict[str, Any]]:
        """The entries as they are saved (the entry dicts themselves, oldest first)."""
        return list(self._entries)
