"""One progress helper for the experiments: a tqdm bar on stderr, or a silent stand-in."""

from __future__ import annotations

import sys
from typing import Any

__all__ = ["progress"]


class _NoBar:
    """The part of tqdm's interface the experiments use, doing nothing."""

    n = 0

    def update(self, n: float = 1) -> None: ...

    def set_postfix(self, **kw: Any) -> None: ...

    def set_postfix_str(self, s: str) -> None: ...

    def close(self) -> None: ...

    def __enter__(self) -> _NoBar:
        return self

    def __exit__(self, *exc: object) -> None: ...


def progress(total: float, desc: str, enabled: bool = True) -> Any:
    """A progress bar over ``total`` units on stderr (tqdm), or a no-op when ``enabled`` is
    false or tqdm is not installed."""
    if not enabled:
        return _NoBar()
    try:
        from tqdm import tqdm
    except ImportError:
        return _NoBar()
    return tqdm(total=total, desc=desc, unit="ep", file=sys.stderr, dynamic_ncols=True)
