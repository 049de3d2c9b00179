"""Append-only JSONL store of preference pairs, durable per batch (flush + fsync)."""

from __future__ import annotations

import json
import os
import warnings
from collections.abc import Iterable, Iterator
from pathlib import Path

from .._durable import fsync_dir
from ..errors import InvalidArgumentError, TornLineWarning
from .pairs import PreferencePair

__all__ = ["PreferenceStore", "TornLineWarning"]


class PreferenceStore:
    """Preference pairs in a JSONL file, one pair per line.

    :meth:`append` writes a batch, flushes and fsyncs before returning, so an acknowledged pair
    survives a crash. On opening, a last line that lacks its newline is kept if it parses as a
    pair (the newline is added) and dropped with a :class:`TornLineWarning` if it does not (a
    crash in the middle of a write); any other unparseable line raises. Pairs already present
    (same :attr:`PreferencePair.key`) are skipped on append, so replaying an interrupted
    episode after ``--resume`` adds no duplicates.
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
        # Complete lines first: a bad one raises before the file is touched.
        loaded = [self._parse(line, i) for i, line in enumerate(data[:good_end].splitlines(), 1) if line.strip()]
        tail = data[good_end:]
        if tail.strip():
            # A last line without its newline is either complete (the crash hit between the
            # record and its newline) or torn mid-record. A prefix of a JSON object never
            # parses, so parsing tells the two apart.
            try:
                loaded.append(self._parse(tail, data.count(b"\n") + 1))
            except InvalidArgumentError as exc:
                warnings.warn(
                    f"{self.path}: dropping a torn last line ({len(tail)} bytes, a crash during a write): {exc}",
                    TornLineWarning,
                    stacklevel=3,
                )
                self._rewrite_tail(good_end, b"")
            else:
                self._rewrite_tail(len(data), b"\n")  # so the next append starts a line of its own
        elif tail:  # only whitespace after the last newline: no record
            self._rewrite_tail(good_end, b"")
        for pair in loaded:
            if pair.key not in self._keys:
                self._keys.add(pair.key)
                self._pairs.append(pair)

    def _parse(self, line: bytes, lineno: int) -> PreferencePair:
        """One JSONL line as a pair; :class:`InvalidArgumentError` naming ``path:line`` otherwise."""
        try:
            return PreferencePair.from_json(json.loads(line))
        except (json.JSONDecodeError, UnicodeDecodeError, TypeError, KeyError, ValueError) as exc:
            raise InvalidArgumentError("path", f"{self.path}:{lineno} is not a preference pair: {exc}") from exc

    def _rewrite_tail(self, keep: int, extra: bytes) -> None:
        """Keep the first ``keep`` bytes of the file, then append ``extra``; durable on return."""
        with open(self.path, "r+b") as fh:
            fh.truncate(keep)
            fh.seek(keep)
            fh.write(extra)
            fh.flush()
            os.fsync(fh.fileno())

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
