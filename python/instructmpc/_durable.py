"""Durable file writes shared by the package: a crash leaves either the old file or the new
one, never a torn one (temporary sibling, flush + fsync, atomic rename, fsync of the folder)."""

from __future__ import annotations

import os
from collections.abc import Callable
from pathlib import Path
from typing import IO, Any

import numpy as np

__all__ = ["atomic_savez", "atomic_write", "atomic_write_text", "fsync_dir", "fsync_tree", "publish", "temp_sibling"]


def fsync_dir(path: str | os.PathLike[str]) -> None:
    """fsync a directory, so that a rename or a new file inside it survives a crash."""
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:  # pragma: no cover - platforms without directory fds
        return
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def fsync_tree(root: str | os.PathLike[str]) -> None:
    """fsync every file below ``root``, then ``root`` itself (before renaming it into place)."""
    for dirpath, _dirs, files in os.walk(root):
        for f in files:
            with open(Path(dirpath) / f, "rb") as fh:
                os.fsync(fh.fileno())
    fsync_dir(root)


def temp_sibling(path: str | os.PathLike[str]) -> Path:
    """A temporary name beside ``path`` (same folder, so the final rename is atomic)."""
    p = Path(path)
    return p.with_name(f".{p.name}.tmp-{os.getpid()}")


def publish(tmp: str | os.PathLike[str], path: str | os.PathLike[str]) -> Path:
    """Move a fully written temporary file into place: fsync it, rename it over ``path``
    atomically, fsync the folder. For writers that need a file name rather than a handle."""
    with open(tmp, "rb") as fh:
        os.fsync(fh.fileno())
    os.replace(tmp, path)
    fsync_dir(Path(path).parent)
    return Path(path)


def atomic_write(path: str | os.PathLike[str], write: Callable[[IO[bytes]], Any]) -> Path:
    """Replace ``path`` atomically with what ``write`` writes to the binary file it is given."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = temp_sibling(path)
    try:
        with open(tmp, "wb") as fh:
            write(fh)
            fh.flush()
        publish(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()
    return path


def atomic_write_text(path: str | os.PathLike[str], text: str) -> Path:
    """Replace ``path`` atomically with ``text`` (UTF-8)."""
    return atomic_write(path, lambda fh: fh.write(text.encode("utf-8")))


def atomic_savez(path: str | os.PathLike[str], **arrays: Any) -> Path:
    """Replace ``path`` atomically with an uncompressed ``.npz`` of ``arrays``."""
    return atomic_write(path, lambda fh: np.savez(fh, **arrays))
