"""The operator's instructions: validation, the history, the one waiting for its step and the
one in force.

An entry is a JSON-ready dict: ``id``, ``text`` (as the model will see it), ``episode``,
``received_step``, ``steps`` (how many steps it applies for), ``steps_left`` (steps it still
applies for; ``None`` until it takes effect), ``applied_step``, ``status``, ``time``; once
applied also ``applied_episode``, and once no longer in force ``ended_step``/``ended_episode``.

Status: ``pending`` (waiting for its step) -> ``applied`` (in force) -> ``expired`` (its
``steps`` ran out; the feed's context returns) or ``replaced`` (a newer instruction took over
first); a pending one that a newer one overtakes before its step is ``superseded``.
An instruction counts control steps, across episode boundaries.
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
        #: the entry in force (applied, steps left), or ``None``: the feed's context applies
        self.active: dict[str, Any] | None = None

    def add(self, text: str, episode: int | None, step: int, steps: int) -> dict[str, Any]:
        """Records an instruction received during ``step``, to apply for ``steps`` steps; it
        supersedes one still pending.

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
            "steps": steps,
            "steps_left": None,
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

    def for_next_step(self) -> tuple[dict[str, Any] | None, bool]:
        """The instruction the coming step uses and whether it is new: the pending one (taken:
        an instruction sent during the step waits for the next), else the one in force, else
        ``(None, False)`` (the feed)."""
        entry = self.take_pending()
        if entry is not None:
            return entry, True
        return self.active, False

    def step_done(self, entry: dict[str, Any] | None, new: bool, step: int, episode: int) -> list[dict[str, Any]]:
        """Step ``step`` of ``episode`` ran with ``entry`` (from :meth:`for_next_step`): a new
        one takes effect (and replaces the one in force), and its steps left count down.

        Returns:
            the entries that stopped being in force at this step (``replaced``, ``expired``).
        """
        ended: list[dict[str, Any]] = []
        if entry is None:
            return ended
        if new:
            if self.active is not None:
                self._end(self.active, "replaced", step, episode)
                ended.append(self.active)
            entry.update(status="applied", applied_step=step, applied_episode=episode, steps_left=int(entry["steps"]))
            self.active = entry
        entry["steps_left"] = int(entry["steps_left"]) - 1
        if entry["steps_left"] <= 0:  # this was its last step: the feed's context comes back next
            self._end(entry, "expired", step, episode)
            ended.append(entry)
            self.active = None
        return ended

    @staticmethod
    def _end(entry: dict[str, Any], status: str, step: int, episode: int) -> None:
        entry.update(status=status, ended_step=step, ended_episode=episode)

    def restore(self, entries: list[dict[str, Any]], default_steps: int) -> dict[str, Any] | None:
        """Takes back a saved history (the console's previous session).

        An instruction still waiting for its step when that session stopped is pending again (it
        applies first now; for ``default_steps`` if it was saved without a count); older waiting
        ones are superseded. The one in force then is in force again for the steps it had left.

        Returns:
            the entry in force, or ``None`` (the feed's context applies).
        """
        self._entries.extend(entries)
        self._next_id = 1 + max((int(h["id"]) for h in self._entries), default=0)
        waiting = [h for h in self._entries if h.get("status") == "pending"]
        for h in waiting[:-1]:
            h["status"] = "superseded"
        if waiting:
            self.pending = waiting[-1]
            self.pending.setdefault("steps", default_steps)
            self.pending.setdefault("steps_left", None)
        # entries of a console that kept instructions until the next one have no steps count:
        # they do not come back into force
        live = [h for h in self._entries if h.get("status") == "applied" and isinstance(h.get("steps_left"), int)]
        self.active = live[-1] if live and live[-1]["steps_left"] > 0 else None
        return self.active

    def entries(self) -> list[dict[str, Any]]:
        """Copies of the entries, oldest first."""
        return [dict(h) for h in self._entries]

    def saved(self) -> list[dict[str, Any]]:
        """The entries as they are saved (the entry dicts themselves, oldest first)."""
        return list(self._entries)
