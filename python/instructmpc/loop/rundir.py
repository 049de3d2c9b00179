"""The loop's run directory: what is stored where, durably, and how a run is reopened.

Layout of ``run_dir``::

    loop.json              fingerprint (scenario names + trajectories hash, model, prompt), the
                           loop's settings, episode counter (atomic rewrite)
    pairs.jsonl            preference pairs (one L2D), or pairs-<module>.jsonl (a JointL2D);
                           append-only, fsync per batch
    seen.jsonl             contexts whose pairs were formed (this implementation's "new context"
                           rule); append-only, fsync per batch
    adapters/round-NNNN/   the LoRA adapter after DPO round N, with instructmpc_adapter.json
                           (round metrics); written to a temporary sibling and renamed
    head.npz               an AffineHead's state (Θ, τ, pending gradients; atomic rewrite); a
                           head's run directory holds only this file
    discarded/<stamp>/     what a resume set aside (:mod:`.resume`): an unfinished episode's
                           pairs and seen contexts, the adapters of the rounds trained on them

The rounds done are the complete adapter directories: a crash during a round leaves no
``round-N`` and the round is redone; a crash after the rename keeps it.

At every episode end ``loop.json`` also records where the next episode starts (the seen
contexts and the pairs of each store then: ``episode_start``). On reopening, the episode that
was not finished is taken back to that start (:func:`~instructmpc.loop.resume.discard_unfinished`):
its pairs, the seen contexts it added and the rounds that counted its pairs are moved to
``discarded/``, so that replaying it uses the adapter it started with.

Two kinds with one interface (:class:`RunStorage`): :class:`RunDir` on disk, and
:class:`MemoryRunDir` (``run_dir=None``) that keeps the same things in memory, so that nothing
survives the process. Each file is opened by the learner it belongs to (the DPO learner opens
``loop.json``, the stores and the seen contexts; the head learner reads and writes ``head.npz``).
"""

from __future__ import annotations

import hashlib
import json
import os
import warnings
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any, Protocol

import numpy as np
from numpy.typing import NDArray

from .._durable import atomic_savez, atomic_write_text, fsync_dir
from ..errors import RunDirMismatchError, TornLineWarning
from ..finetune.pairs import PreferencePair
from ..finetune.store import PreferenceStore

if TYPE_CHECKING:
    from ..l2d.core import LanguageToDistribution
    from .resume import Discard

__all__ = [
    "MemoryPairStore",
    "MemoryRunDir",
    "PairStore",
    "RunDir",
    "RunStorage",
    "SeenContexts",
    "fingerprint",
]

_LOOP = "loop.json"
_SEEN = "seen.jsonl"
_FORMAT = "instructmpc.loop/1"
_FINGERPRINT_KEYS = ("scenarios", "trajectories_sha256", "prompt_sha256", "model")


def _hash(a: Any) -> str:
    arr = np.ascontiguousarray(np.round(np.asarray(a, dtype=np.float64), 12) + 0.0)  # + 0.0: -0.0 is 0.0
    return hashlib.sha256(arr.tobytes() + str(arr.shape).encode()).hexdigest()[:16]


def fingerprint(
    modules: Mapping[str, LanguageToDistribution], joint: NDArray[np.float64] | None = None
) -> dict[str, Any]:
    """What must not change between a run and its resumption: per module the scenario names, a
    hash of the scenario trajectories, the prompt prefix and the model's identity (and a hash of
    explicit ``(S, k, n)`` joint trajectories, if any)."""
    out: dict[str, Any] = {}
    for name, m in modules.items():
        backend = m.backend
        out[name] = {
            "scenarios": list(m.names),
            "trajectories_sha256": _hash(m.trajectories),
            "prompt_sha256": hashlib.sha256(m.prefix.encode("utf-8")).hexdigest()[:16],
            "model": str(getattr(backend, "identifier", type(backend).__name__)),
        }
    if joint is not None:
        out["<joint>"] = {"scenarios": [], "trajectories_sha256": _hash(joint), "prompt_sha256": "", "model": ""}
    return out


def _check_fingerprint(where: str, saved: dict[str, Any], now: dict[str, Any]) -> None:
    """Raise :class:`RunDirMismatchError` naming the entries that differ between two fingerprints."""
    if saved == now:
        return
    diff = sorted(
        f"{mod}.{key}"
        for mod in set(saved) | set(now)
        for key in _FINGERPRINT_KEYS
        if saved.get(mod, {}).get(key) != now.get(mod, {}).get(key)
    )
    raise RunDirMismatchError(
        "run_dir",
        f"{where} was written with another scenario set, prompt or model (differs: {', '.join(diff)}); "
        "use a new run_dir",
    )


# -- the pieces both kinds hand out ---------------------------------------------------------
class PairStore(Protocol):
    """An append-only, de-duplicating store of preference pairs
    (:class:`~instructmpc.finetune.PreferenceStore` on disk, :class:`MemoryPairStore` in memory)."""

    def append(self, pairs: Sequence[PreferencePair]) -> int:
        """Add the pairs whose key is new; returns how many were added."""
        ...

    def pairs(self) -> list[PreferencePair]:
        """The stored pairs, oldest first."""
        ...

    def __len__(self) -> int: ...


class SeenContexts(Protocol):
    """The contexts whose preference pairs have been formed (each gives pairs once)."""

    def __contains__(self, context: object) -> bool: ...

    def add(self, contexts: Iterable[str]) -> None:
        """Record contexts (durably, on disk) whose pairs have been formed."""
        ...


class MemoryPairStore:
    """The :class:`~instructmpc.finetune.PreferenceStore` interface without a file (run_dir=None)."""

    def __init__(self) -> None:
        self._pairs: list[PreferencePair] = []
        self._keys: set[str] = set()

    def append(self, pairs: Sequence[PreferencePair]) -> int:
        """Add the pairs whose key is new; returns how many were added."""
        new = [p for p in pairs if p.key not in self._keys]
        self._keys.update(p.key for p in new)
        self._pairs.extend(new)
        return len(new)

    def pairs(self) -> list[PreferencePair]:
        """The stored pairs, oldest first."""
        return list(self._pairs)

    def __len__(self) -> int:
        return len(self._pairs)


class _MemorySeen:
    """:class:`SeenContexts` in memory."""

    def __init__(self) -> None:
        self._seen: set[str] = set()

    def __contains__(self, context: object) -> bool:
        return context in self._seen

    def add(self, contexts: Iterable[str]) -> None:
        self._seen.update(contexts)


class _SeenFile:
    """:class:`SeenContexts` in ``seen.jsonl``: one JSON string a line, appended and fsynced per batch."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self._seen = self._load()

    def __contains__(self, context: object) -> bool:
        return context in self._seen

    def __len__(self) -> int:
        return len(self._seen)

    def _load(self) -> set[str]:
        if not self.path.exists():
            self.path.touch()
            fsync_dir(self.path.parent)
            return set()
        data = self.path.read_bytes()
        out: set[str] = set()
        lines = data.split(b"\n")
        torn = False
        for i, line in enumerate(lines):
            if not line.strip():
                continue
            try:
                out.add(str(json.loads(line)))
            except (json.JSONDecodeError, UnicodeDecodeError):
                if i == len(lines) - 1:  # a torn last line (kill during the write): it is redone
                    torn = True
                    warnings.warn(f"{self.path}: dropped a torn last line", TornLineWarning, stacklevel=6)
                    with open(self.path, "r+b") as fh:
                        fh.truncate(len(data) - len(line))
                        fh.flush()
                        os.fsync(fh.fileno())
                else:
                    raise RunDirMismatchError("run_dir", f"{self.path}: line {i + 1} is not valid JSON") from None
        if not torn and data and not data.endswith(b"\n") and lines[-1].strip():
            with open(self.path, "ab") as fh:  # a valid last line without its newline: complete it
                fh.write(b"\n")
                fh.flush()
                os.fsync(fh.fileno())
        return out

    def add(self, contexts: Iterable[str]) -> None:
        new = [c for c in dict.fromkeys(contexts) if c not in self._seen]
        if not new:
            return
        with open(self.path, "a", encoding="utf-8") as fh:
            fh.write("".join(json.dumps(c, ensure_ascii=False) + "\n" for c in new))
            fh.flush()
            os.fsync(fh.fileno())
        self._seen.update(new)


def _store_file(module: str, modules: Sequence[str]) -> str:
    """``pairs.jsonl`` for a single L2D (module ``""``), ``pairs-<module>.jsonl`` for a JointL2D."""
    return "pairs.jsonl" if list(modules) == [""] else f"pairs-{module}.jsonl"


# -- the interface ---------------------------------------------------------------------------
class RunStorage(Protocol):
    """What the loop and its learners keep of a run: :class:`RunDir` or :class:`MemoryRunDir`."""

    @property
    def path(self) -> Path | None:
        """The directory, or ``None`` in memory."""
        ...

    def open_loop(
        self,
        modules: Mapping[str, LanguageToDistribution],
        settings: dict[str, Any],
        joint: NDArray[np.float64] | None = None,
    ) -> None:
        """Open ``loop.json``: check the :func:`fingerprint` of ``modules`` (and of explicit joint
        trajectories) against the saved one (:class:`RunDirMismatchError` if they differ) and
        record ``settings``; or start it."""
        ...

    @property
    def episodes(self) -> int:
        """Episodes ended, as recorded by :meth:`set_episodes` (0 before :meth:`open_loop`)."""
        ...

    def set_episodes(self, n: int) -> None:
        """Record that ``n`` episodes have ended."""
        ...

    def discard_unfinished(self, modules: Sequence[str]) -> Discard:
        """Take the episode that was not finished back to its start (before the stores and the
        seen contexts are opened): see :func:`~instructmpc.loop.resume.discard_unfinished`."""
        ...

    def pair_stores(self, modules: Sequence[str]) -> dict[str, PairStore]:
        """``{module: store}``, one store per module (``""`` for a single L2D)."""
        ...

    def seen_contexts(self) -> SeenContexts:
        """The contexts whose pairs have been formed."""
        ...

    def adapter_dir(self, round_index: int) -> Path | None:
        """Where round ``round_index``'s adapter goes (``None`` in memory: it is not written)."""
        ...

    def rounds(self) -> list[dict[str, Any]]:
        """Metadata of the finished DPO rounds, in order."""
        ...

    def add_round(self, meta: dict[str, Any]) -> None:
        """Record a finished round (on disk its complete adapter directory is the record)."""
        ...

    def save_arrays(self, name: str, arrays: Mapping[str, NDArray[Any]]) -> None:
        """Store named arrays as ``<name>`` (an ``.npz`` on disk, atomically replaced)."""
        ...

    def load_arrays(self, name: str) -> dict[str, NDArray[Any]] | None:
        """The arrays stored as ``<name>``, or ``None`` if there are none."""
        ...


class RunDir:
    """Durable storage of one closed-loop run (see the module docstring for the layout).

    Args:
        path: the directory (created if missing).
    """

    def __init__(self, path: str | os.PathLike[str]) -> None:
        self._path = Path(path)
        self._path.mkdir(parents=True, exist_ok=True)
        self.meta: dict[str, Any] = {}
        self.adapters = self._path / "adapters"
        # the stores and seen contexts handed out: their sizes mark where the next episode starts
        self._open_stores: dict[str, PreferenceStore] = {}
        self._open_seen: _SeenFile | None = None
        self.last_discard: Discard | None = None

    @property
    def path(self) -> Path:
        """The run directory."""
        return self._path

    # -- loop.json ------------------------------------------------------------------------
    def open_loop(
        self,
        modules: Mapping[str, LanguageToDistribution],
        settings: dict[str, Any],
        joint: NDArray[np.float64] | None = None,
    ) -> None:
        """Open ``loop.json`` (see :meth:`RunStorage.open_loop`)."""
        now = fingerprint(modules, joint)
        meta_path = self._path / _LOOP
        if meta_path.exists():
            meta = json.loads(meta_path.read_text(encoding="utf-8"))
            _check_fingerprint(str(self._path), meta.get("fingerprint", {}), now)
            self.meta = meta
            self.meta["settings"] = settings
        else:
            self.meta = {"format": _FORMAT, "fingerprint": now, "settings": settings, "episodes": 0}
            self.save()

    def save(self) -> None:
        """Rewrite ``loop.json`` atomically."""
        atomic_write_text(self._path / _LOOP, json.dumps(self.meta, indent=1, default=float))

    @property
    def episodes(self) -> int:
        """Episodes ended, from ``loop.json``."""
        return int(self.meta.get("episodes", 0))

    def set_episodes(self, n: int) -> None:
        """Record ``n`` episodes ended in ``loop.json``, with where episode ``n`` starts (the
        number of seen contexts and of pairs in each store handed out): ``episode_start``."""
        self.meta["episodes"] = int(n)
        if self._open_seen is not None:
            self.meta["episode_start"] = {
                "episode": int(n),
                "seen": len(self._open_seen),
                "pairs": {f: len(s) for f, s in self._open_stores.items()},
            }
        self.save()

    def discard_unfinished(self, modules: Sequence[str]) -> Discard:
        """:func:`~instructmpc.loop.resume.discard_unfinished` on this directory's stores; the
        result is also kept as :attr:`last_discard`."""
        from .resume import discard_unfinished

        self.last_discard = discard_unfinished(self, [_store_file(m, modules) for m in modules])
        return self.last_discard

    # -- pairs and seen contexts ----------------------------------------------------------
    def pair_stores(self, modules: Sequence[str]) -> dict[str, PairStore]:
        """One :class:`~instructmpc.finetune.PreferenceStore` per module (``pairs.jsonl``, or
        ``pairs-<module>.jsonl`` for a JointL2D's modules)."""
        files = {m: _store_file(m, modules) for m in modules}
        self._open_stores = {f: PreferenceStore(self._path / f) for f in files.values()}
        return {m: self._open_stores[f] for m, f in files.items()}

    def seen_contexts(self) -> SeenContexts:
        """``seen.jsonl`` (created if missing; a torn last line is dropped with a warning)."""
        self._open_seen = _SeenFile(self._path / _SEEN)
        return self._open_seen

    # -- adapters -------------------------------------------------------------------------
    def adapter_dir(self, round_index: int) -> Path:
        """``adapters/round-NNNN``."""
        return self.adapters / f"round-{round_index:04d}"

    def rounds(self) -> list[dict[str, Any]]:
        """Metadata of the finished rounds (complete adapter directories), in order."""
        from ..l2d.adapters import ADAPTER_META

        if not self.adapters.is_dir():
            return []
        out = []
        for p in sorted(self.adapters.glob("round-[0-9][0-9][0-9][0-9]")):
            meta = p / ADAPTER_META
            if meta.is_file() and (p / "adapter_model.safetensors").is_file():
                out.append(json.loads(meta.read_text(encoding="utf-8")))
        return out

    def add_round(self, meta: dict[str, Any]) -> None:
        """Nothing to write: the round's complete adapter directory is its record."""

    # -- arrays ---------------------------------------------------------------------------
    def save_arrays(self, name: str, arrays: Mapping[str, NDArray[Any]]) -> None:
        """Write ``<path>/<name>`` (an ``.npz``) atomically."""
        atomic_savez(self._path / name, **arrays)

    def load_arrays(self, name: str) -> dict[str, NDArray[Any]] | None:
        """Read ``<path>/<name>``, or ``None`` if it does not exist."""
        f = self._path / name
        if not f.exists():
            return None
        with np.load(f, allow_pickle=False) as z:
            return {key: z[key] for key in z.files}


class MemoryRunDir:
    """:class:`RunDir`'s interface in memory (``run_dir=None``): nothing survives the process."""

    def __init__(self) -> None:
        self.meta: dict[str, Any] = {}
        self._rounds: list[dict[str, Any]] = []
        self._arrays: dict[str, dict[str, NDArray[Any]]] = {}

    @property
    def path(self) -> None:
        """``None``: there is no directory."""
        return None

    def open_loop(
        self,
        modules: Mapping[str, LanguageToDistribution],
        settings: dict[str, Any],
        joint: NDArray[np.float64] | None = None,
    ) -> None:
        """Start the run's metadata: there is nothing to resume, so no fingerprint is taken (it
        would ask a served model for its id)."""
        self.meta = {"format": _FORMAT, "settings": settings, "episodes": 0}

    @property
    def episodes(self) -> int:
        """Episodes ended, as recorded by :meth:`set_episodes`."""
        return int(self.meta.get("episodes", 0))

    def set_episodes(self, n: int) -> None:
        """Record that ``n`` episodes have ended."""
        self.meta["episodes"] = int(n)

    def discard_unfinished(self, modules: Sequence[str]) -> Discard:
        """Nothing to take back: a run in memory never outlives its episode."""
        from .resume import Discard

        return Discard(self.episodes)

    def pair_stores(self, modules: Sequence[str]) -> dict[str, PairStore]:
        """One :class:`MemoryPairStore` per module."""
        return {name: MemoryPairStore() for name in modules}

    def seen_contexts(self) -> SeenContexts:
        """An empty set of seen contexts."""
        return _MemorySeen()

    def adapter_dir(self, round_index: int) -> None:
        """``None``: adapters are not written (the round trains the live model in place)."""
        return None

    def rounds(self) -> list[dict[str, Any]]:
        """Metadata of the rounds recorded by :meth:`add_round`, in order."""
        return list(self._rounds)

    def add_round(self, meta: dict[str, Any]) -> None:
        """Record a finished round's metadata."""
        self._rounds.append(meta)

    def save_arrays(self, name: str, arrays: Mapping[str, NDArray[Any]]) -> None:
        """Keep copies of the arrays under ``name``."""
        self._arrays[name] = {key: np.array(v) for key, v in arrays.items()}

    def load_arrays(self, name: str) -> dict[str, NDArray[Any]] | None:
        """Copies of the arrays kept under ``name``, or ``None``."""
        got = self._arrays.get(name)
        return None if got is None else {key: np.array(v) for key, v in got.items()}
