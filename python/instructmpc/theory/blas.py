"""Scoped control of OpenBLAS's thread count.

numpy's bundled OpenBLAS threads every LAPACK call; on a small, shared machine its spinning
worker threads make mid-sized dense solves (an ``eigh`` of a few hundred rows) far slower than
one thread does (``docs/performance.md`` says how to measure it). The theory experiments do
many small dense solves, so they run them with one BLAS thread. This finds the OpenBLAS
libraries already loaded into the process and calls their ``*_set_num_threads*`` entry point;
it is a no-op when none is found (other BLAS, other platforms) and restores the previous count
on exit.
"""

from __future__ import annotations

import ctypes
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

__all__ = ["blas_threads"]

_SET = ("scipy_openblas_set_num_threads64_", "openblas_set_num_threads64_", "openblas_set_num_threads")
_GET = ("scipy_openblas_get_num_threads64_", "openblas_get_num_threads64_", "openblas_get_num_threads")


def _loaded_openblas() -> list[str]:
    maps = Path("/proc/self/maps")
    if not maps.exists():
        return []
    libs = {
        tok
        for line in maps.read_text().splitlines()
        for tok in line.split()
        if "openblas" in tok.lower() and ".so" in tok
    }
    return sorted(libs)


@contextmanager
def blas_threads(count: int = 1) -> Iterator[None]:
    """Runs the block with ``count`` OpenBLAS threads in every loaded OpenBLAS."""
    restore: list[tuple[ctypes._CFuncPtr, int]] = []  # type: ignore[name-defined]
    for path in _loaded_openblas():
        try:
            lib = ctypes.CDLL(path)
        except OSError:
            continue
        setter = next((getattr(lib, n) for n in _SET if hasattr(lib, n)), None)
        getter = next((getattr(lib, n) for n in _GET if hasattr(lib, n)), None)
        if setter is None or getter is None:
            continue
        setter.argtypes = [ctypes.c_int]
        restore.append((setter, int(getter())))
        setter(int(count))
    try:
        yield
    finally:
        for setter, prev in restore:
            setter(prev)
