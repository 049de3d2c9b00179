"""The console's own file in the run directory, ``console.json``.

It holds what the loop's files do not: the wind seed, the next episode index, the finished
episodes' costs and the instruction history. Written atomically (a crash leaves the old file or
the new one), next to the loop's ``loop.json``, ``pairs.jsonl``, ``adapters/``.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from .._durable import atomic_write_text

__all__ = ["CONSOLE_FILE", "SavedConsole", "load_console", "save_console"]

CONSOLE_FILE = "console.json"


@dataclass
class SavedConsole:
    """The content of ``console.json``.

    Attributes:
        seed: the console's wind seed (episode ``e`` uses ``[seed, e]``).
        next_episode: index of the episode the next session starts with.
        episodes: finished episodes (``episode``, ``seed``, ``cost``, ``classic_cost``), oldest first.
        history: instruction entries (see :mod:`.history`), oldest first.
    """

    seed: int
    next_episode: int
    episodes: list[dict[str, Any]] = field(default_factory=list)
    history: list[dict[str, Any]] = field(default_factory=list)


def load_console(run_dir: Path) -> SavedConsole | None:
    """``console.json`` of a previous session in ``run_dir``, or ``None`` if there is none."""
    path = run_dir / CONSOLE_FILE
    if not path.exists():
        return None
    saved = json.loads(path.read_text())
    return SavedConsole(
        seed=int(saved["seed"]),
        next_episode=int(saved["next_episode"]),
        episodes=list(saved.get("episodes", [])),
        history=list(saved.get("history", [])),
    )


def save_console(run_dir: Path, saved: SavedConsole) -> None:
    """Writes ``console.json`` atomically."""
    data = {
        "seed": saved.seed,
        "next_episode": saved.next_episode,
        "episodes": saved.episodes,
        "history": saved.history,
    }
    atomic_write_text(run_dir / CONSOLE_FILE, json.dumps(data, indent=1))
