"""Append-only JSONL store of preference pairs, durable per batch (flush + fsync)."""

from __future__ import annotations

import json
import os
from collections.abc import Iterable, Iterator
from pathlib import Path

from .._durable import fsync_dir
from ..l2d.errors import InvalidArgumentError
from .pairs import PreferencePair

__all__ = ["PreferenceStore"]


class PreferenceStore:
    """Preference pairs in a JSONL file, one pair per line.

    :meth:`append` writes a batch, flushes and fsyncs before returning, so an acknowledged pair
    survives a crash. On opening, a torn last line (a crash in the middle of a write) is cut
    off; pairs already present (same :attr:`PreferencePair.key`) are skipped on append, so
    replaying an interrupted episode after ``--resume`` adds no duplicates.
    """

    def __init__(self, path: str | os.PathLike[str]) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._pairs: list[PreferencePair] = []
        self._keys: set[str] = set()
        if self.path.exists():
            self._load()
        else:
            self.path.touch()
            fsync_dir(self.path.parent)

    def _load(self) -> None:
        data = self.path.read_bytes()
        good_end = data.rfind(b"\n") + 1
        if good_end < len(data):  # torn write: drop the partial line
            with open(self.path, "r+b") as fh:
                fh.truncate(good_end)
                fh.flush()
                os.fsync(fh.fileno())
        for lineno, line in enumerate(data[:good_end].splitlines(), 1):
            if not line.strip():
                continue
            try:
                pair = PreferencePair.from_json(json.loads(line))
            except (json.JSONDecodeError, TypeError) as exc:
                raise InvalidArgumentError("path", f"{self.path}:{lineno} is not a preference pair: {exc}") from exc
            if pair.key not in self._keys:
                self._keys.add(pair.key)
                self._pairs.append(pair)

    def append(self, pairs: Iterable[PreferencePair]) -> int:
        """Durably append the pairs not already stored; returns how many were added."""
        new = []
        for p in pairs:
            if p.key not in self._keys:
                self._keys.add(p.key)
                new.append(p)
        if not new:
            return 0
        payload = "".join(json.dumps(p.to_json(), ensure_ascii=False) + "\n" for p in new)
        with open(self.path, "a", encoding="utf-8") as fh:
            fh.write(payload)
            fh.flush()
            os.fsync(fh.fileno())
        self._pairs.extend(new)
        return len(new)

    def __len__(self) -> int:
        return len(self._pairs)

    def __iter__(self) -> Iterator[PreferencePair]:
        return iter(list(self._pairs))

    def pairs(self) -> list[PreferencePair]:
        """All stored pairs, in insertion order."""
        return list(self._pairs)
